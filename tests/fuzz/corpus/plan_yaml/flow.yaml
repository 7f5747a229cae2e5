version: 1
mission: example
robot_config: config/robot.yaml
joint_limits: { min: [-2.9, -2.0, -2.0, -3.0, -2.0, -3.0], max: [2.9, 2.0, 2.6, 3.0, 2.0, 3.0] }
start: [0.0, 0.0, 0.0]
home: [0.0, -0.6, 1.2, 0.0, 0.9, 0.0]
summary: { views: 2, stations: 2, predicted_coverage: 0.5, coverage_target: 0.98, min_view_overlap: 0.2, base_path_length_m: 2.0, sweep_length_m: 0.6, predicted_time_s: 40.0 }
stations:
  - id: 0
    pose: [1.0, 0.0, 0.0]
    base_path: [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    settle_s: 2.0
    sweeps:
      - view: 4
        joints: [[0.0, 0.1, 0.5, 0.0, 0.9, 0.0], [0.1, 0.1, 0.5, 0.0, 0.9, 0.1]]
        flange_end_in_arm: [0.5, 0.05, 0.3]
        world_from_scanner_start: [2.0, 0.0, 0.8, 0.0, 1.57, 0.0]
        world_from_scanner_end: [2.0, 0.3, 0.8, 0.0, 1.57, 0.0]
        speed_m_s: 0.05
        coverage: 0.25
  - {id: 1, pose: [1, 1, 0]}
  - id: 2
    pose: [1.0, 1.0, 0.0]
    base_path: [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]
    settle_s: 2.0
    sweeps:
      - view: 9
        joints: [[0.0, 0.1, 0.5, 0.0, 0.9, 0.0], [-0.1, 0.1, 0.5, 0.0, 0.9, -0.1]]
        flange_end_in_arm: [0.5, -0.05, 0.3]
        world_from_scanner_start: [2.0, 1.0, 0.8, 0.0, 1.57, 0.0]
        world_from_scanner_end: [2.0, 1.3, 0.8, 0.0, 1.57, 0.0]
        speed_m_s: 0.05
        coverage: 0.25
