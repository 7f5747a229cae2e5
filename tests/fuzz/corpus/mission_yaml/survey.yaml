scans:
  - base_pose: [0, 0, 0]
    angle_min: -1.5
    angle_increment: 0.01
    range_max: 30
    ranges: [1.0, 2.5, 0, 3]
