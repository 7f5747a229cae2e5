# mobiscan robot configuration for parts up to ~2.3 m tall (the 20 m blade,
# config/missions/blade-20m.yaml): the omnidirectional base of
# robot-omni.yaml carrying a larger six-axis arm (0.70 m upper arm, 0.65 m
# forearm: about 1.4 m reach, the class of a KUKA KR 10 R1420) on a 0.25 m
# riser, so the arm reaches from a blade's trailing edge near the floor to
# its leading edge at 2.2 m. Everything else is robot-omni.yaml's.
# Units: metres, radians, seconds unless a key says ms. Unknown keys are errors.

cycle:
  period_ms: 2.0              # control period (500 Hz)
  late_cycle_stop_ms: 250.0   # one cycle this late -> controlled stop
  max_extrapolation_cycles: 25  # missing drive feedback bridged before a stop
  rt_priority: 80             # SCHED_FIFO priority; 0 = do not try
  cpu: 1                      # pin the cycle thread (omit for no pinning)
  helper_cpus: [0]            # every other rt-control thread (receivers, janitor, recorder): off the cycle's CPU
  receiver_priority: 60       # SCHED_FIFO of the tracker/scanner receivers (< rt_priority; 0 = normal scheduling)
  lock_memory: true           # mlockall(MCL_CURRENT | MCL_FUTURE)

can:
  backend: sim                # socketcan | sim | candump-replay
  interface: can0             # socketcan interface
  sim_socket: /run/mobiscan/can-rt.sock    # sim bus: our end
  sim_peer: /run/mobiscan/can-sim.sock     # sim bus: the simulator's end
  # replay_file: bus.log      # candump -L log for candump-replay
  heartbeat_producer_ms: 50   # written to every node's 0x1017
  heartbeat_timeout_ms: 200   # consumer timeout
  sdo_timeout_ms: 50
  sdo_retries: 2
  bringup_timeout_ms: 5000
  estop_node: 16              # E-stop input module, TPDO1 bit 0 = circuit closed

base:
  kinematics: mecanum         # differential | mecanum
  wheel_radius: 0.1
  half_length: 0.3            # mecanum: wheel axle to base centre along x
  half_width: 0.25            # mecanum: wheel to base centre along y
  wheels:
    - { name: front-left, node: 1, role: front-left }
    - { name: front-right, node: 2, role: front-right, invert: true }
    - { name: rear-left, node: 3, role: rear-left }
    - { name: rear-right, node: 4, role: rear-right, invert: true }
  encoder_counts_per_rev: 4096
  gear_ratio: 20.0
  velocity_mode: csv          # csv | profile-velocity
  limits:
    max_linear_speed: 0.8
    max_angular_speed: 1.0
    max_linear_accel: 0.8
    max_angular_accel: 2.0
    stop_decel: 2.0
    max_wheel_speed: 15.0     # rad/s at the wheel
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
  timeout_ms: 40              # no valid state this long -> serial timeout fault
  ack_timeout_ms: 10          # reliable command resent after this
  max_retries: 3
  max_tracking_error: 0.1     # rad, commanded vs measured
  setpoint_watchdog_ms: 60    # the arm controller stops without a setpoint this long (set in the controller)
  state_latency_ms: 2.0       # joints measured (the state's time stamp) -> read by rt-control, fixed part (the lockstep simulator: one cycle)
  dh:                         # standard DH: Rz(q+offset) Tz(d) Tx(a) Rx(alpha)
    - { a: 0.025, alpha: -1.5707963267948966, d: 0.400 }
    - { a: 0.70, alpha: 0.0, d: 0.0, offset: -1.5707963267948966 }
    - { a: 0.035, alpha: -1.5707963267948966, d: 0.0 }
    - { a: 0.0, alpha: 1.5707963267948966, d: 0.650 }
    - { a: 0.0, alpha: -1.5707963267948966, d: 0.0 }
    - { a: 0.0, alpha: 0.0, d: 0.080 }
  limits:
    min: [-2.9, -2.0, -2.0, -3.0, -2.0, -3.0]
    max: [2.9, 2.0, 2.6, 3.0, 2.0, 3.0]
    max_velocity: [2.0, 2.0, 2.0, 3.0, 3.0, 3.0]
    max_acceleration: [8.0, 8.0, 8.0, 12.0, 12.0, 12.0]
  cartesian:
    max_linear_speed: 0.4     # robot.yaml: 0.25 (this arm scans at 0.4 m/s)
    max_linear_accel: 2.0     # robot.yaml: 1.0
    max_angular_speed: 1.0

lidar:
  udp_bind: 127.0.0.1:7501
  base_from_lidar: [0.45, 0.0, 0.0]   # x, y, yaw
  timeout_ms: 300
  min_range: 0.05

safety:
  protective_margin: 0.15     # footprint inflation, m
  reaction_time: 0.1          # s; field grows by v*t + v^2/(2*stop_decel)
  warning_margin: 0.5
  warning_time: 1.0
  warning_speed_scale: 0.3
  min_points: 2

# Tracker, line scanner, mounting and hand-eye (docs/frames.md).
# Poses are [x, y, z, roll, pitch, yaw] (m, rad).
sensors:
  tracker:
    udp_bind: 127.0.0.1:7502  # tracker pose datagrams (MST1, ~1 kHz)
    latency_ms: 2.0           # fixed transport latency (datasheet)
    world_from_tracker: [3.0, -2.0, 2.5, 0.0, 0.0, 2.0]
    localise_base: true       # at each station, take the tracker's base pose into odometry
    localise_max_correction_m: 0.25  # ... unless it is further than this from odometry
  scanner:
    udp_bind: 127.0.0.1:7503  # profile datagrams (MSP1, ~300 Hz x ~4000 points)
    latency_ms: 6.0           # exposure midpoint -> datagram, fixed part (profile processing)
    max_pose_gap_ms: 5.0      # bracketing tracker samples further apart: pose lost
    max_wait_ms: 40.0         # a frame waits this long for a later tracker sample
    max_extrapolation_ms: 5.0 # then it is extrapolated (flagged, never fused)
  base_from_arm: [0.2, 0.0, 0.75, 0.0, 0.0, 0.0]
  flange_from_scanner: [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]
  marker_from_scanner: [0.0, 0.06, -0.03, 0.0, 0.0, 0.0]   # hand-eye (processing handeye)
  clock_window_ms: 250.0      # device-clock min-filter window

# Shared-memory hand-off (iceoryx2) and fusion in `processing serve`.
pipeline:
  publish: true
  state_rate_hz: 50.0
  voxel_m: 0.002
  min_range_m: 0.05
  max_range_m: 1.0
  isolated_jump_m: 0.004      # a point this far from both profile neighbours is dust
  workers: 2
  queue_depth: 64
  out_dir: fused
  map_check: true            # judge each frame against the sweeps before it; reject mis-posed ones
  map_check_max_offset_m: 0.0003  # median distance to that surface above which a frame is mis-posed
  pose_check: true       # check each frame's tracker pose against the arm's joints on its station's base
  pose_check_max_offset_m: 0.0003  # how far the two poses may put the frame's line apart
  close_seams: false              # at mission end, ICP every station to its overlapping neighbours (one pose graph, tracker prior) and fuse again: for tracker relocations; off: biased along smooth spans (see seams.rs)

# MCAP recording (`rt-control run --record LOG.mcap`).
recording:
  chunk_bytes: 4194304        # a crash loses at most the chunk in progress
  flush_ms: 500               # ... and at most this much time
  queue: 512                  # messages queued to the recorder thread before drops
  compress: false             # zstd chunks (this build writes uncompressed chunks)
