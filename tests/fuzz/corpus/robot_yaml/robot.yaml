
cycle:
  period_ms: 2.0
  late_cycle_stop_ms: 250.0
  max_extrapolation_cycles: 25
  rt_priority: 80
  cpu: 1
  lock_memory: true

can:
  backend: sim
  interface: can0
  sim_socket: /run/mobiscan/can-rt.sock
  sim_peer: /run/mobiscan/can-sim.sock
  heartbeat_producer_ms: 50
  heartbeat_timeout_ms: 200
  sdo_timeout_ms: 50
  sdo_retries: 2
  bringup_timeout_ms: 5000
  estop_node: 16

base:
  kinematics: differential
  wheel_radius: 0.1
  track_width: 0.5
  wheels:
    - { name: left, node: 1, role: left }
    - { name: right, node: 2, role: right, invert: true }
  encoder_counts_per_rev: 4096
  gear_ratio: 20.0
  velocity_mode: csv
  limits:
    max_linear_speed: 0.8
    max_angular_speed: 1.0
    max_linear_accel: 0.8
    max_angular_accel: 2.0
    stop_decel: 2.0
    max_wheel_speed: 15.0
  controller:
    k_rho: 1.2
    k_alpha: 4.0
    k_theta: 3.0
    position_tolerance: 0.01
    heading_tolerance: 0.01
  footprint: { length: 1.0, width: 0.7 }

arm:
  device: /dev/ttyUSB0
  baud: 1000000
  timeout_ms: 40
  ack_timeout_ms: 10
  max_retries: 3
  max_tracking_error: 0.1
  dh:
    - { a: 0.025, alpha: -1.5707963267948966, d: 0.400 }
    - { a: 0.455, alpha: 0.0, d: 0.0, offset: -1.5707963267948966 }
    - { a: 0.035, alpha: -1.5707963267948966, d: 0.0 }
    - { a: 0.0, alpha: 1.5707963267948966, d: 0.420 }
    - { a: 0.0, alpha: -1.5707963267948966, d: 0.0 }
    - { a: 0.0, alpha: 0.0, d: 0.080 }
  limits:
    min: [-2.9, -2.0, -2.0, -3.0, -2.0, -3.0]
    max: [2.9, 2.0, 2.6, 3.0, 2.0, 3.0]
    max_velocity: [2.0, 2.0, 2.0, 3.0, 3.0, 3.0]
    max_acceleration: [8.0, 8.0, 8.0, 12.0, 12.0, 12.0]
  cartesian:
    max_linear_speed: 0.25
    max_linear_accel: 1.0
    max_angular_speed: 1.0

lidar:
  udp_bind: 127.0.0.1:7501
  base_from_lidar: [0.45, 0.0, 0.0]
  timeout_ms: 300
  min_range: 0.05

safety:
  protective_margin: 0.15
  reaction_time: 0.1
  warning_margin: 0.5
  warning_time: 1.0
  warning_speed_scale: 0.3
  min_points: 2

sensors:
  tracker:
    udp_bind: 127.0.0.1:7502
    latency_ms: 2.0
    world_from_tracker: [3.0, -2.0, 2.5, 0.0, 0.0, 2.0]
  scanner:
    udp_bind: 127.0.0.1:7503
    latency_ms: 6.0
    max_pose_gap_ms: 5.0
    max_wait_ms: 40.0
    max_extrapolation_ms: 5.0
  base_from_arm: [0.2, 0.0, 0.5, 0.0, 0.0, 0.0]
  flange_from_scanner: [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]
  marker_from_scanner: [0.0, 0.06, -0.03, 0.0, 0.0, 0.0]
  clock_window_ms: 250.0

pipeline:
  publish: true
  state_rate_hz: 50.0
  voxel_m: 0.002
  min_range_m: 0.05
  max_range_m: 1.0
  isolated_jump_m: 0.004
  workers: 2
  queue_depth: 64
  out_dir: fused

recording:
  chunk_bytes: 4194304
  flush_ms: 500
  queue: 512
  compress: false
