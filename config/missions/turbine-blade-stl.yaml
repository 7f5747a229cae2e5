# Second example: the turbine-blade STL from the test data
# (cad_models/jigsaw_blade.stl, 0.05 x 0.09 x 0.06 model units), scaled to
# about 0.5 x 0.9 x 0.6 m and standing on a stand in the middle of the cell.
# `data:` paths resolve against $MOBISCAN_DATA (default ../shared/data);
# other relative paths against this file's folder. Schema: docs/planning.md.
name: turbine-blade-stl

part:
  model: { file: "data:cad_models/jigsaw_blade.stl" }
  scale: 10.0
  pose: [2.0, 0.0, 0.9, 0.0, 0.0, 0.0]

tolerances:
  surface: 0.0005
  placement: 0.03

scanner:
  standoff: 0.30
  line_length: 0.20
  depth_of_field: 0.16
  max_incidence_deg: 60   # beyond this the scanner starts to lose returns
  point_spacing: 0.001
  sweep_length: 0.30
  sweep_speed: 0.15

robot:
  config: ../robot-omni.yaml

cell:
  min: [-1.5, -3.0]
  max: [5.5, 3.0]
  start: [-0.5, -2.0, 0.0]
  obstacles:
    - { x: 4.6, y: 2.2, r: 0.25 }

planning:
  coverage_target: 0.85
  overlap: 0.15
  samples: 4000

outputs:
  plan: turbine-blade-stl.plan.yaml
  dir: out/turbine-blade-stl
