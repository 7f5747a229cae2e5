# A 20 m wind-turbine blade: the built-in blade at full size (root chord
# 1.8 m tapering to 0.5 m, 16 deg of twist), lying with its span along
# world x and its chord upright on stands, scanned from both sides in a
# 28 m cell. Schema: docs/planning.md. Units: metres, radians, seconds
# unless a key says otherwise.
name: blade-20m

part:
  model:
    blade:
      span: 20.0
      chord: [1.8, 0.5]
      twist_deg: [16.0, 0.0]
      thickness: [0.24, 0.15]
      section_spacing: 0.05
  scale: 1.0
  # pitch +90 deg: span onto world x, chord downwards from the quarter-chord
  # pitch axis, so the blade spans x 1..21 and z 0.45..2.2 at the root.
  pose: [1.0, 0.0, 1.75, 0.0, 1.5707963267948966, 0.0]

tolerances:
  surface: 0.0005
  placement: 0.03

scanner:
  standoff: 0.30
  line_length: 0.20
  depth_of_field: 0.16
  max_incidence_deg: 60
  point_spacing: 0.001
  sweep_length: 0.30
  sweep_speed: 0.4
  body_radius: 0.05

robot:
  config: ../robot-omni-xl.yaml   # a larger arm on a riser: the root is 1.8 m tall
  link_radius: 0.05
  clearance: 0.02
  settle_s: 1.0
  home: [0.0, -0.6, 1.2, 0.0, 0.9, 0.0]

cell:
  min: [-2.0, -4.0]
  max: [24.0, 4.0]
  start: [-1.0, -3.0, 0.0]
  obstacles:
    - { x: 23.0, y: 3.2, r: 0.3 }
    - { x: -1.5, y: 3.3, r: 0.3 }

# The laser tracker: it follows the scanner within 10 m (the 6-DoF range of
# an AT960-MR with a T-Scan) while neither the blade nor the base is in the
# way, so the planner places it and moves it along the blade; at every
# station it measures the cell's reference targets, 28 monuments on stands
# along both long edges of the cell (alternately 0.5 m and 2.2 m high).
tracker:
  range: 10.0
  min_range: 1.5
  height: 1.7
  candidate_spacing: 1.0
  keep_out: 1.0
  min_targets: 6
  relocation_s: 600
  targets:
    - [-2.0, -4.0, 0.5]
    - [-1.0, -4.0, 2.2]
    - [0.0, -4.0, 0.5]
    - [1.0, -4.0, 2.2]
    - [2.0, -4.0, 0.5]
    - [3.0, -4.0, 2.2]
    - [4.0, -4.0, 0.5]
    - [5.0, -4.0, 2.2]
    - [6.0, -4.0, 0.5]
    - [7.0, -4.0, 2.2]
    - [8.0, -4.0, 0.5]
    - [9.0, -4.0, 2.2]
    - [10.0, -4.0, 0.5]
    - [11.0, -4.0, 2.2]
    - [12.0, -4.0, 0.5]
    - [13.0, -4.0, 2.2]
    - [14.0, -4.0, 0.5]
    - [15.0, -4.0, 2.2]
    - [16.0, -4.0, 0.5]
    - [17.0, -4.0, 2.2]
    - [18.0, -4.0, 0.5]
    - [19.0, -4.0, 2.2]
    - [20.0, -4.0, 0.5]
    - [21.0, -4.0, 2.2]
    - [22.0, -4.0, 0.5]
    - [23.0, -4.0, 2.2]
    - [24.0, -4.0, 0.5]
    - [-2.0, 4.0, 0.5]
    - [-1.0, 4.0, 2.2]
    - [0.0, 4.0, 0.5]
    - [1.0, 4.0, 2.2]
    - [2.0, 4.0, 0.5]
    - [3.0, 4.0, 2.2]
    - [4.0, 4.0, 0.5]
    - [5.0, 4.0, 2.2]
    - [6.0, 4.0, 0.5]
    - [7.0, 4.0, 2.2]
    - [8.0, 4.0, 0.5]
    - [9.0, 4.0, 2.2]
    - [10.0, 4.0, 0.5]
    - [11.0, 4.0, 2.2]
    - [12.0, 4.0, 0.5]
    - [13.0, 4.0, 2.2]
    - [14.0, 4.0, 0.5]
    - [15.0, 4.0, 2.2]
    - [16.0, 4.0, 0.5]
    - [17.0, 4.0, 2.2]
    - [18.0, 4.0, 0.5]
    - [19.0, 4.0, 2.2]
    - [20.0, 4.0, 0.5]
    - [21.0, 4.0, 2.2]
    - [22.0, 4.0, 0.5]
    - [23.0, 4.0, 2.2]
    - [24.0, 4.0, 0.5]

survey:
  resolution: 0.05
  spacing: 0.5

planning:
  coverage_target: 0.985
  overlap: 0.15
  samples: 40000
  tilt_deg: 30
  station_spacing: 0.25
  seed: 1

outputs:
  plan: blade-20m.plan.yaml
  dir: out/blade-20m
