# The demo mission: the built-in 2 m wind-turbine blade section (NACA
# profiles, twist, taper), lying with its span along world x and its chord
# upright, scanned from both sides. Schema: docs/planning.md.
# Units: metres, radians, seconds unless a key says otherwise.
name: default-blade

part:
  model: { builtin: blade }
  scale: 1.0
  # world_from_part [x, y, z, roll, pitch, yaw]: pitch +90 deg turns the span
  # (model z) onto world x and the chord (model x) downwards, so the blade
  # spans x 1..3 and z 0.5..1.3 on its stands.
  pose: [1.0, 0.0, 1.1, 0.0, 1.5707963267948966, 0.0]

tolerances:
  surface: 0.0005      # allowed deviation for the inspection
  placement: 0.03      # the real part sits within this of part.pose

scanner:
  standoff: 0.30       # scanner origin to the middle of the measuring range
  line_length: 0.20    # laser line at the stand-off
  depth_of_field: 0.16
  max_incidence_deg: 60   # beyond this the scanner starts to lose returns
  point_spacing: 0.001
  sweep_length: 0.30   # one line-scan pass
  sweep_speed: 0.4    # the arm's Cartesian limit; 1.3 mm between profiles at 300 Hz
  body_radius: 0.05

robot:
  config: ../robot-omni.yaml   # arm model, base, footprint, mounting (relative to this file)
  link_radius: 0.05
  clearance: 0.02
  settle_s: 1.0
  home: [0.0, -0.6, 1.2, 0.0, 0.9, 0.0]

cell:
  min: [-1.5, -3.0]
  max: [5.5, 3.0]
  start: [-0.5, -2.0, 0.0]
  obstacles:               # seen by the (simulated) LiDAR survey
    - { x: 4.6, y: 2.2, r: 0.25 }
    - { x: -0.8, y: 2.3, r: 0.3 }

survey:
  resolution: 0.05
  spacing: 0.5

planning:
  coverage_target: 0.985
  overlap: 0.15
  samples: 4000
  tilt_deg: 30
  station_spacing: 0.25
  seed: 1

outputs:
  plan: default-blade.plan.yaml
  dir: out/default-blade
