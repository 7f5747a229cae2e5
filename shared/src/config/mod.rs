//! The robot configuration (`config/robot.yaml`), shared by rt-control and
//! the simulator, validated on load with errors that name the key.
//!
//! Unknown keys are errors (a typo must not silently fall back to a
//! default). Type and missing-key errors carry the key path
//! (`base.wheels[1].node`) and the YAML line/column; semantic checks name
//! the key they reject.
//!
//! ```
//! use mobiscan_shared::config::RobotConfig;
//! let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
//! assert_eq!(cfg.cycle.period_ms, 2.0);
//! let err = RobotConfig::from_yaml_str("cycle: {period_ms: fast}", "bad.yaml").unwrap_err();
//! assert!(err.to_string().contains("cycle.period_ms"));
//! ```

use serde::Deserialize;
use std::path::Path;

use crate::kinematics::{Arm, ArmBuildError, DhLink, JointLimits};
use crate::mobile::BaseKinematics;

mod validate;

pub(crate) use validate::Checks;

/// A configuration that did not load.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: {cause}")]
    Io {
        /// File name.
        file: String,
        /// The I/O error (shown in the message, not chained).
        cause: std::io::Error,
    },
    /// YAML syntax, a wrong type, a missing or unknown key.
    #[error("{file}: key `{key}`: {message}")]
    Parse {
        /// File name.
        file: String,
        /// Dotted key path.
        key: String,
        /// What is wrong (with line/column where known).
        message: String,
    },
    /// A value that parses but is not acceptable.
    #[error("{file}: key `{key}`: {message}")]
    Invalid {
        /// File name.
        file: String,
        /// Dotted key path.
        key: String,
        /// What is wrong.
        message: String,
    },
}

impl ConfigError {
    /// The key the error names.
    pub fn key(&self) -> Option<&str> {
        match self {
            Self::Io { .. } => None,
            Self::Parse { key, .. } | Self::Invalid { key, .. } => Some(key),
        }
    }
}

/// Largest YAML file shared loads (robot configuration, missions, plans,
/// survey logs). The largest real one, a plan for a 20 m blade, is well
/// under a megabyte; a bigger file is a mistake, not a plan.
pub const MAX_YAML_BYTES: usize = 16 << 20;

/// Deepest nesting of sequences and mappings accepted. The deepest schema
/// (`planning.hints[i].pose`) nests five levels; the margin is for flow
/// style and future keys, the cap stops stack exhaustion.
pub const MAX_YAML_DEPTH: usize = 32;

/// Most alias (`*name`) uses in one file; configuration rarely needs any.
pub const MAX_YAML_ALIASES: usize = 1_000;

/// Most parser events replayed through aliases in one file. Bounds the
/// expansion of "billion laughs" bombs, where each alias refers to a list
/// of aliases, to this many events instead of exponentially many.
pub const MAX_YAML_REPLAYED_EVENTS: usize = 100_000;

/// Parser options for every YAML file shared loads: the budgets above, on
/// top of serde-saphyr's own defaults (events, nodes, scalar bytes).
pub fn yaml_options() -> serde_saphyr::Options {
    serde_saphyr::options! {
        budget: serde_saphyr::budget! {
            max_reader_input_bytes: Some(MAX_YAML_BYTES),
            max_depth: MAX_YAML_DEPTH,
            max_aliases: MAX_YAML_ALIASES,
            max_total_scalar_bytes: MAX_YAML_BYTES,
        },
        alias_limits: serde_saphyr::alias_limits! {
            max_total_replayed_events: MAX_YAML_REPLAYED_EVENTS,
            max_replay_stack_depth: MAX_YAML_DEPTH,
        },
    }
}

/// Deserialises YAML (the robot configuration, a mission, a plan, a survey
/// log), reporting the key path of the first error.
pub(crate) fn parse_yaml<T: serde::de::DeserializeOwned>(
    text: &str,
    file: &str,
) -> Result<T, ConfigError> {
    check_yaml_size(text, file)?;
    let mut failed_path: Option<String> = None;
    let parsed: Result<T, serde_saphyr::Error> =
        serde_saphyr::with_deserializer_from_str_with_options(text, yaml_options(), |de| {
            serde_path_to_error::deserialize::<_, T>(de).map_err(|e| {
                failed_path = Some(e.path().to_string());
                e.into_inner()
            })
        });
    parsed.map_err(|e| ConfigError::Parse {
        file: file.to_string(),
        key: failed_path
            .filter(|p| p != ".")
            .unwrap_or_else(|| "(document)".into()),
        message: e
            .to_string()
            .lines()
            .next()
            .unwrap_or("parse error")
            .to_string(),
    })
}

/// Refuses YAML text longer than [`MAX_YAML_BYTES`] before parsing it.
pub(crate) fn check_yaml_size(text: &str, file: &str) -> Result<(), ConfigError> {
    if text.len() > MAX_YAML_BYTES {
        return Err(ConfigError::Parse {
            file: file.to_string(),
            key: "(document)".into(),
            message: format!(
                "{} bytes, more than the {MAX_YAML_BYTES} a YAML file may hold",
                text.len()
            ),
        });
    }
    Ok(())
}

/// Reads a YAML file, never more than [`MAX_YAML_BYTES`] (plus one, to
/// tell that it is too long) whatever the file's size.
pub(crate) fn read_yaml_file(path: &Path) -> Result<String, ConfigError> {
    use std::io::Read;
    let file = path.display().to_string();
    let io = |cause| ConfigError::Io {
        file: file.clone(),
        cause,
    };
    let mut text = String::new();
    std::fs::File::open(path)
        .map_err(io)?
        .take(MAX_YAML_BYTES as u64 + 1)
        .read_to_string(&mut text)
        .map_err(io)?;
    check_yaml_size(&text, &file)?;
    Ok(text)
}

/// Whole-robot configuration.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Cycle executive.
    pub cycle: CycleConfig,
    /// CAN bus and CANopen.
    pub can: CanConfig,
    /// Mobile base.
    pub base: BaseConfig,
    /// Arm.
    pub arm: ArmConfig,
    /// 2D LiDAR.
    pub lidar: LidarConfig,
    /// Safety functions.
    pub safety: SafetyConfig,
    /// Tracker, line scanner, mounting and hand-eye (optional section).
    #[serde(default)]
    pub sensors: SensorsConfig,
    /// Shared-memory hand-off and fusion in processing (optional section).
    #[serde(default)]
    pub pipeline: PipelineConfig,
    /// MCAP recording (optional section).
    #[serde(default)]
    pub recording: RecordingConfig,
}

/// A pose as `[x, y, z, roll, pitch, yaw]` (m, rad; fixed axes x, y, z).
pub type PoseXyzRpy = [f64; 6];

/// Tracker and line scanner.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SensorsConfig {
    /// Optical tracker.
    pub tracker: TrackerConfig,
    /// Laser line scanner.
    pub scanner: ScannerConfig,
    /// Arm base on the mobile base (`base_from_arm`).
    pub base_from_arm: PoseXyzRpy,
    /// Scanner on the flange (`flange_from_scanner`, the simulator's mount).
    pub flange_from_scanner: PoseXyzRpy,
    /// Hand-eye: scanner in the tracker marker frame (`marker_from_scanner`).
    pub marker_from_scanner: PoseXyzRpy,
    /// Clock map min-filter window, ms.
    pub clock_window_ms: f64,
}

impl Default for SensorsConfig {
    fn default() -> Self {
        Self {
            tracker: TrackerConfig::default(),
            scanner: ScannerConfig::default(),
            base_from_arm: [0.2, 0.0, 0.5, 0.0, 0.0, 0.0],
            flange_from_scanner: [0.0, 0.0, 0.05, 0.0, 0.0, 0.0],
            marker_from_scanner: [0.0, 0.06, -0.03, 0.0, 0.0, 0.0],
            clock_window_ms: 250.0,
        }
    }
}

/// Optical tracker.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// Receive tracker datagrams here (empty: no tracker).
    pub udp_bind: String,
    /// Fixed transport latency (datasheet), ms.
    pub latency_ms: f64,
    /// The tracker in the cell (`world_from_tracker`).
    pub world_from_tracker: PoseXyzRpy,
    /// At each station, once the base stands still, take the base pose the
    /// tracker measures (the scanner's pose through the arm's forward
    /// kinematics, projected to the floor) into odometry and finish the
    /// approach from there, so the sweeps start where the plan put them
    /// however far the wheels have drifted.
    pub localise_base: bool,
    /// A tracker base pose further than this from odometry is not taken, m.
    pub localise_max_correction_m: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            udp_bind: "127.0.0.1:7502".into(),
            latency_ms: 2.0,
            world_from_tracker: [3.0, -2.0, 2.5, 0.0, 0.0, 2.0],
            localise_base: true,
            localise_max_correction_m: 0.25,
        }
    }
}

/// Laser line scanner.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ScannerConfig {
    /// Receive profile datagrams here (empty: no scanner).
    pub udp_bind: String,
    /// Fixed latency from exposure midpoint to datagram (datasheet), ms.
    pub latency_ms: f64,
    /// Bracketing tracker samples further apart than this: pose lost, ms.
    pub max_pose_gap_ms: f64,
    /// How long a frame may wait for a tracker sample after its exposure, ms.
    pub max_wait_ms: f64,
    /// Extrapolation beyond the newest sample allowed (then flagged, never fused), ms.
    pub max_extrapolation_ms: f64,
}

impl Default for ScannerConfig {
    fn default() -> Self {
        Self {
            udp_bind: "127.0.0.1:7503".into(),
            latency_ms: 6.0,
            max_pose_gap_ms: 5.0,
            max_wait_ms: 40.0,
            max_extrapolation_ms: 5.0,
        }
    }
}

/// Shared-memory hand-off and the processing pipeline.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Publish frames, state and events over iceoryx2.
    pub publish: bool,
    /// Robot state publication rate, Hz.
    pub state_rate_hz: f64,
    /// Fusion voxel edge, m.
    pub voxel_m: f64,
    /// Points nearer than this to the scanner are dropped, m.
    pub min_range_m: f64,
    /// Points farther than this from the scanner are dropped, m.
    pub max_range_m: f64,
    /// A point farther than this from both profile neighbours is dust, m.
    pub isolated_jump_m: f64,
    /// Filter worker threads in processing.
    pub workers: usize,
    /// Queue depth between pipeline stages, frames.
    pub queue_depth: usize,
    /// Where `processing serve` writes the fused cloud.
    pub out_dir: String,
    /// Judge every frame against the surface the sweeps before it measured
    /// and reject the mis-posed ones (tracker glitches, clock steps).
    pub map_check: bool,
    /// A frame whose median distance to that surface exceeds this is
    /// rejected, m (the simulated scanner's noise is 0.03 mm).
    pub map_check_max_offset_m: f64,
    /// Check every frame's tracker pose against the arm's forward
    /// kinematics on its station's base and reject those that disagree
    /// (catches a mis-posed sweep that is first to cover its patch). Off
    /// by default: in free-running runs with fast joint moves it has
    /// rejected good frames (see the README's known limits); on in the
    /// lockstep demo's robot, `config/robot-omni.yaml`.
    pub pose_check: bool,
    /// A frame whose two poses put its laser line this far apart is
    /// rejected, m (bounded by the arm's accuracy over a station's reach).
    pub pose_check_max_offset_m: f64,
    /// At mission end, register every station's cloud to its overlapping
    /// neighbours (ICP from the tracker poses, one pose graph with the
    /// tracker placement as a prior) and move each by its correction
    /// before the final fusion: closes the seams a tracker relocation or
    /// drift leaves. Off by default: on the smooth single-tracker demo
    /// blade ICP's estimate along the span from partial overlaps moves
    /// stations the tracker placed right (`processing/src/pipeline/seams.rs`).
    pub close_seams: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            publish: true,
            state_rate_hz: 50.0,
            voxel_m: 0.002,
            min_range_m: 0.05,
            max_range_m: 1.0,
            isolated_jump_m: 0.004,
            workers: 2,
            queue_depth: 64,
            out_dir: "fused".into(),
            map_check: true,
            map_check_max_offset_m: 3e-4,
            pose_check: false,
            pose_check_max_offset_m: 3e-4,
            close_seams: false,
        }
    }
}

/// MCAP recording (`rt-control run --record`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingConfig {
    /// Chunk size, bytes (a crash loses at most the chunk in progress).
    pub chunk_bytes: u64,
    /// Close the chunk in progress at least this often, ms.
    pub flush_ms: u64,
    /// Messages queued to the recorder before drops are counted.
    pub queue: usize,
    /// zstd-compress chunks (not built in: rt-control records uncompressed and warns).
    pub compress: bool,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self {
            chunk_bytes: 4 << 20,
            flush_ms: 500,
            queue: 512,
            compress: false,
        }
    }
}

/// Cycle executive settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CycleConfig {
    /// Control period, ms (default 2).
    #[serde(default = "default_period")]
    pub period_ms: f64,
    /// A single cycle this late (ms) triggers a controlled stop.
    #[serde(default = "default_late_stop")]
    pub late_cycle_stop_ms: f64,
    /// Cycles of missing drive feedback bridged by extrapolation before a
    /// controlled stop.
    #[serde(default = "default_extrapolation")]
    pub max_extrapolation_cycles: u32,
    /// SCHED_FIFO priority (1..=99); 0 disables the attempt.
    #[serde(default = "default_priority")]
    pub rt_priority: i32,
    /// CPU to pin the cycle thread to (none: no pinning).
    #[serde(default)]
    pub cpu: Option<usize>,
    /// CPUs for every other rt-control thread (tracker and scanner
    /// receivers, iceoryx2 janitor, recorder, telemetry, logger), so they
    /// never run on the cycle's CPU (none: they may run anywhere). Where
    /// the placement is not permitted rt-control warns and runs unpinned.
    #[serde(default)]
    pub helper_cpus: Option<Vec<usize>>,
    /// SCHED_FIFO priority of the tracker and scanner receiver threads,
    /// below `rt_priority` so they never hold up the cycle; 0 (the
    /// default): normal scheduling.
    #[serde(default)]
    pub receiver_priority: i32,
    /// Try `mlockall`.
    #[serde(default = "default_true")]
    pub lock_memory: bool,
}

/// CAN backend choice.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum CanBackendKind {
    /// Linux SocketCAN.
    Socketcan,
    /// The simulated bus (16-byte can_frame over Unix datagrams).
    Sim,
    /// Replay of a `candump -L` log.
    CandumpReplay,
}

/// CiA 402 velocity mode.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum VelocityMode {
    /// Cyclic synchronous velocity (mode 9).
    Csv,
    /// Profile velocity (mode 3).
    ProfileVelocity,
}

/// CAN and CANopen settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CanConfig {
    /// Which backend carries frames.
    pub backend: CanBackendKind,
    /// SocketCAN interface name.
    #[serde(default = "default_iface")]
    pub interface: String,
    /// Simulated bus: our socket path.
    #[serde(default = "default_sim_local")]
    pub sim_socket: String,
    /// Simulated bus: the simulator's socket path.
    #[serde(default = "default_sim_peer")]
    pub sim_peer: String,
    /// candump-replay: the log file.
    #[serde(default)]
    pub replay_file: Option<String>,
    /// Heartbeat producer time written to every node (ms).
    #[serde(default = "default_hb_producer")]
    pub heartbeat_producer_ms: u16,
    /// Heartbeat consumer timeout (ms).
    #[serde(default = "default_hb_timeout")]
    pub heartbeat_timeout_ms: u32,
    /// SDO response timeout (ms).
    #[serde(default = "default_sdo_timeout")]
    pub sdo_timeout_ms: u32,
    /// SDO retries after a timeout.
    #[serde(default = "default_sdo_retries")]
    pub sdo_retries: u8,
    /// Time allowed for bring-up (boot-up to operation enabled), ms.
    #[serde(default = "default_bringup")]
    pub bringup_timeout_ms: u32,
    /// Node id of the E-stop input module (TPDO1 bit 0 = circuit closed).
    pub estop_node: u8,
}

/// One wheel drive.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WheelConfig {
    /// Human name.
    pub name: String,
    /// CANopen node id.
    pub node: u8,
    /// Kinematic role.
    pub role: WheelRole,
    /// Mounted mirrored: drive velocity sign is flipped.
    #[serde(default)]
    pub invert: bool,
}

/// Wheel role.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum WheelRole {
    /// Differential left.
    Left,
    /// Differential right.
    Right,
    /// Mecanum front left.
    FrontLeft,
    /// Mecanum front right.
    FrontRight,
    /// Mecanum rear left.
    RearLeft,
    /// Mecanum rear right.
    RearRight,
}

impl WheelRole {
    /// Index into a wheel-speed array ([`crate::mobile::wheel`]).
    pub fn index(self) -> usize {
        match self {
            Self::Left | Self::FrontLeft => 0,
            Self::Right | Self::FrontRight => 1,
            Self::RearLeft => 2,
            Self::RearRight => 3,
        }
    }
}

/// Base kinematic model name.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum KinematicsKind {
    /// Differential drive.
    Differential,
    /// Mecanum.
    Mecanum,
}

/// Mobile base settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BaseConfig {
    /// Model.
    pub kinematics: KinematicsKind,
    /// Wheel radius, m.
    pub wheel_radius: f64,
    /// Differential: distance between wheel centres, m.
    #[serde(default)]
    pub track_width: f64,
    /// Mecanum: half wheelbase, m.
    #[serde(default)]
    pub half_length: f64,
    /// Mecanum: half track, m.
    #[serde(default)]
    pub half_width: f64,
    /// The drives.
    pub wheels: Vec<WheelConfig>,
    /// Encoder increments per motor revolution.
    pub encoder_counts_per_rev: u32,
    /// Motor revolutions per wheel revolution.
    pub gear_ratio: f64,
    /// CiA 402 velocity mode.
    #[serde(default = "default_mode")]
    pub velocity_mode: VelocityMode,
    /// Motion limits.
    pub limits: BaseLimits,
    /// Pose controller gains and tolerances.
    pub controller: BaseControllerConfig,
    /// Rectangular footprint centred on the base origin.
    pub footprint: Footprint,
}

/// Base motion limits.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BaseLimits {
    /// m/s.
    pub max_linear_speed: f64,
    /// rad/s.
    pub max_angular_speed: f64,
    /// m/s².
    pub max_linear_accel: f64,
    /// rad/s².
    pub max_angular_accel: f64,
    /// Controlled-stop deceleration, m/s² (also used rad/s² for rotation).
    pub stop_decel: f64,
    /// Wheel speed limit, rad/s.
    pub max_wheel_speed: f64,
}

/// Base pose controller.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BaseControllerConfig {
    /// Gain on distance to goal (1/s).
    pub k_rho: f64,
    /// Gain on heading error to the goal direction (1/s).
    pub k_alpha: f64,
    /// Gain on final heading error (1/s).
    pub k_theta: f64,
    /// Position tolerance, m.
    pub position_tolerance: f64,
    /// Heading tolerance, rad.
    pub heading_tolerance: f64,
}

/// Footprint rectangle.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Footprint {
    /// Along x, m.
    pub length: f64,
    /// Along y, m.
    pub width: f64,
}

/// One DH row.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DhRow {
    /// m.
    pub a: f64,
    /// rad.
    pub alpha: f64,
    /// m.
    pub d: f64,
    /// rad.
    #[serde(default)]
    pub offset: f64,
}

/// Arm joint limits.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ArmLimitsConfig {
    /// rad.
    pub min: [f64; 6],
    /// rad.
    pub max: [f64; 6],
    /// rad/s.
    pub max_velocity: [f64; 6],
    /// rad/s².
    pub max_acceleration: [f64; 6],
}

/// Cartesian motion limits.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CartesianLimits {
    /// m/s.
    pub max_linear_speed: f64,
    /// m/s².
    pub max_linear_accel: f64,
    /// rad/s.
    pub max_angular_speed: f64,
}

/// Arm settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// Serial device path.
    pub device: String,
    /// Baud rate.
    pub baud: u32,
    /// No valid state for this long (ms) → serial timeout fault.
    pub timeout_ms: u32,
    /// A reliable command unacknowledged for this long (ms) is resent.
    pub ack_timeout_ms: u32,
    /// Resends before giving up.
    pub max_retries: u8,
    /// DH table, six rows.
    pub dh: Vec<DhRow>,
    /// Joint limits.
    pub limits: ArmLimitsConfig,
    /// Cartesian limits.
    pub cartesian: CartesianLimits,
    /// Largest accepted distance between commanded and measured joints (rad)
    /// before a tracking fault.
    #[serde(default = "default_tracking")]
    pub max_tracking_error: f64,
    /// The arm controller's own setpoint watchdog (ms): it stops the arm
    /// when no setpoint arrived for this long. Set in the controller, not
    /// by rt-control, which streams one setpoint per cycle; stated here so
    /// that the configuration is checked against the cycle period and the
    /// simulator's arm behaves like the real one.
    #[serde(default = "default_setpoint_watchdog")]
    pub setpoint_watchdog_ms: u32,
    /// Fixed part of the time from the arm controller measuring its joints
    /// (the `time_us` stamp of its state) to rt-control reading the state,
    /// ms: the serial frame's transfer and the controller's own delay. Only
    /// the fixed part: the arm's clock is mapped to the host's like the
    /// tracker's, so read jitter does not enter the stamp.
    #[serde(default = "default_arm_state_latency")]
    pub state_latency_ms: f64,
}

/// LiDAR settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LidarConfig {
    /// UDP address rt-control binds for scans.
    pub udp_bind: String,
    /// LiDAR pose on the base: x, y (m), yaw (rad).
    pub base_from_lidar: [f64; 3],
    /// No scan for this long (ms) → fault.
    pub timeout_ms: u32,
    /// Returns closer than this are ignored (the robot's own structure), m.
    #[serde(default = "default_min_range")]
    pub min_range: f64,
}

/// Safety settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Protective field: footprint inflated by this margin, m.
    pub protective_margin: f64,
    /// Reaction time used to stretch the field with speed, s.
    pub reaction_time: f64,
    /// Warning field: extra margin beyond the protective field, m.
    pub warning_margin: f64,
    /// Warning field: extra look-ahead time, s.
    pub warning_time: f64,
    /// Speed scale while something is in the warning field (0..1].
    pub warning_speed_scale: f64,
    /// Returns inside a field needed before it triggers (noise rejection).
    #[serde(default = "default_min_points")]
    pub min_points: u16,
}

fn default_period() -> f64 {
    2.0
}
fn default_late_stop() -> f64 {
    250.0
}
fn default_extrapolation() -> u32 {
    25
}
fn default_priority() -> i32 {
    80
}
fn default_true() -> bool {
    true
}
fn default_iface() -> String {
    "can0".into()
}
fn default_sim_local() -> String {
    "/run/mobiscan/can-rt.sock".into()
}
fn default_sim_peer() -> String {
    "/run/mobiscan/can-sim.sock".into()
}
fn default_hb_producer() -> u16 {
    50
}
fn default_hb_timeout() -> u32 {
    200
}
fn default_sdo_timeout() -> u32 {
    50
}
fn default_sdo_retries() -> u8 {
    2
}
fn default_bringup() -> u32 {
    5000
}
fn default_mode() -> VelocityMode {
    VelocityMode::Csv
}
fn default_tracking() -> f64 {
    0.1
}
fn default_setpoint_watchdog() -> u32 {
    60
}
fn default_arm_state_latency() -> f64 {
    2.0
}
fn default_min_range() -> f64 {
    0.05
}
fn default_min_points() -> u16 {
    2
}

impl RobotConfig {
    /// The checked-in example (`config/robot.yaml` content at build time).
    pub const EXAMPLE_YAML: &'static str = include_str!("../../../config/robot.yaml");

    /// Loads and validates a file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = read_yaml_file(path)?;
        Self::from_yaml_str(&text, &path.display().to_string())
    }

    /// Parses and validates YAML text; `file` names it in errors.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn from_yaml_str(text: &str, file: &str) -> Result<Self, ConfigError> {
        let cfg: Self = parse_yaml(text, file)?;
        cfg.validate(file)?;
        Ok(cfg)
    }

    /// The base kinematic model.
    pub fn base_kinematics(&self) -> BaseKinematics {
        let b = &self.base;
        match b.kinematics {
            KinematicsKind::Differential => BaseKinematics::Differential {
                wheel_radius: b.wheel_radius,
                track_width: b.track_width,
            },
            KinematicsKind::Mecanum => BaseKinematics::Mecanum {
                wheel_radius: b.wheel_radius,
                half_length: b.half_length,
                half_width: b.half_width,
            },
        }
    }

    /// The arm model.
    ///
    /// # Errors
    /// [`ArmBuildError`] (also reported by validation).
    pub fn arm_model(&self) -> Result<Arm, ArmBuildError> {
        let mut links = [DhLink {
            a: 0.0,
            alpha: 0.0,
            d: 0.0,
            theta_offset: 0.0,
        }; 6];
        for (l, r) in links.iter_mut().zip(&self.arm.dh) {
            *l = DhLink {
                a: r.a,
                alpha: r.alpha,
                d: r.d,
                theta_offset: r.offset,
            };
        }
        let lim = &self.arm.limits;
        Arm::builder()
            .links(links)
            .limits(JointLimits {
                min: lim.min,
                max: lim.max,
                velocity: lim.max_velocity,
                acceleration: lim.max_acceleration,
            })
            .create()
    }

    /// Encoder increments per wheel radian.
    pub fn counts_per_wheel_rad(&self) -> f64 {
        f64::from(self.base.encoder_counts_per_rev) * self.base.gear_ratio / core::f64::consts::TAU
    }

    /// `world_from_tracker`.
    pub fn world_from_tracker(&self) -> crate::pose::Pose3 {
        crate::pose::Pose3::from_xyz_rpy(self.sensors.tracker.world_from_tracker)
    }

    /// `marker_from_scanner` (hand-eye).
    pub fn marker_from_scanner(&self) -> crate::pose::Pose3 {
        crate::pose::Pose3::from_xyz_rpy(self.sensors.marker_from_scanner)
    }

    /// `base_from_arm` (the arm's mount on the base).
    pub fn base_from_arm(&self) -> crate::pose::Pose3 {
        crate::pose::Pose3::from_xyz_rpy(self.sensors.base_from_arm)
    }

    /// `flange_from_scanner` (the scanner's mount on the flange).
    pub fn flange_from_scanner(&self) -> crate::pose::Pose3 {
        crate::pose::Pose3::from_xyz_rpy(self.sensors.flange_from_scanner)
    }

    /// Cycle period in nanoseconds.
    pub fn period_ns(&self) -> u64 {
        (self.cycle.period_ms * 1e6).round() as u64
    }
}

/// The floors [`raise_to_floors`] applies for free-running tests of the
/// real processes against the simulator on a loaded 2-core machine: serial,
/// LiDAR, the drive heartbeat and the arm's setpoint watchdog at least 3 s,
/// SDO 0.5 s, feedback extrapolation 1500 cycles, the late-cycle stop 3 s.
/// (A CI run on a shared VM saw the simulator silent for over a second while
/// nothing of its own was busy; the timeouts themselves are tested in
/// lockstep with the real values.)
pub const SHARED_MACHINE_FLOORS: &[(&str, f64)] = &[
    ("timeout_ms", 3000.0),
    ("heartbeat_timeout_ms", 3000.0),
    ("sdo_timeout_ms", 500.0),
    ("max_extrapolation_cycles", 1500.0),
    ("late_cycle_stop_ms", 3000.0),
    ("setpoint_watchdog_ms", 3000.0),
];

/// The configuration text with the listed keys raised to at least their
/// floor, layout and comments kept (a raised value says what it was).
///
/// For running the real robot configuration against the simulator on a
/// shared machine, whose scheduler stalls processes by tens or hundreds of
/// milliseconds where a robot's dedicated hardware does not: communication
/// watchdogs (`timeout_ms`, `heartbeat_timeout_ms`, ...) are widened so a
/// stall is not mistaken for a dead device. Keys match at any depth by
/// name; values that are not numbers are left alone.
///
/// ```
/// use mobiscan_shared::config::raise_to_floors;
/// let yaml = "arm:\n  timeout_ms: 50 # serial\ncan:\n  heartbeat_timeout_ms: 800\n";
/// let widened = raise_to_floors(yaml, &[("timeout_ms", 250.0), ("heartbeat_timeout_ms", 500.0)]);
/// assert_eq!(widened, "arm:\n  timeout_ms: 250  # raised from 50 for the simulator; serial\ncan:\n  heartbeat_timeout_ms: 800\n");
/// ```
pub fn raise_to_floors(yaml: &str, floors: &[(&str, f64)]) -> String {
    let mut out = String::with_capacity(yaml.len() + 64);
    for line in yaml.lines() {
        let trimmed = line.trim_start();
        let indent = &line[..line.len() - trimmed.len()];
        let mut kept = true;
        for (key, floor) in floors {
            let Some(rest) = trimmed.strip_prefix(key).and_then(|r| r.strip_prefix(':')) else {
                continue;
            };
            let (value, comment) = rest.split_once('#').unwrap_or((rest, ""));
            let value = value.trim();
            if let Ok(v) = value.parse::<f64>()
                && v < *floor
            {
                let comment = comment.trim();
                let sep = if comment.is_empty() { "" } else { "; " };
                // `{floor}` prints 2000.0 as "2000": integer keys stay integers.
                out.push_str(&format!(
                    "{indent}{key}: {floor}  # raised from {value} for the simulator{sep}{comment}"
                ));
                kept = false;
                break;
            }
        }
        if kept {
            out.push_str(line);
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> String {
        RobotConfig::EXAMPLE_YAML.to_string()
    }

    #[test]
    fn example_loads() {
        let c = RobotConfig::from_yaml_str(&example(), "robot.yaml").unwrap();
        assert_eq!(c.base.wheels.len(), 2);
        assert!(c.arm_model().unwrap().has_analytic_ik());
    }

    #[test]
    fn wrong_type_names_the_key_and_line() {
        let text = example().replace("heartbeat_timeout_ms: 200", "heartbeat_timeout_ms: soon");
        let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
        let s = e.to_string();
        assert!(s.contains("can.heartbeat_timeout_ms"), "{s}");
        assert!(s.contains("line"), "{s}");
    }

    #[test]
    fn missing_key_is_named() {
        let text: String = example()
            .lines()
            .filter(|l| !l.trim_start().starts_with("estop_node:"))
            .map(|l| format!("{l}\n"))
            .collect();
        let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
        assert!(e.to_string().contains("estop_node"), "{e}");
    }

    #[test]
    fn unknown_key_is_an_error() {
        let text = example().replace("  estop_node: 16", "  estop_nod: 3\n  estop_node: 16");
        let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
        assert!(e.to_string().contains("estop_nod"), "{e}");
    }

    #[test]
    fn thread_placement_is_checked() {
        let c = RobotConfig::from_yaml_str(&example(), "robot.yaml").unwrap();
        assert_eq!(c.cycle.helper_cpus, Some(vec![0]));
        assert_eq!(c.cycle.cpu, Some(1));
        let line = |l: &str| {
            example()
                .lines()
                .map(|x| {
                    if x.trim_start()
                        .starts_with(l.split(':').next().unwrap_or_default())
                    {
                        format!("  {l}\n")
                    } else {
                        format!("{x}\n")
                    }
                })
                .collect::<String>()
        };
        for (text, key) in [
            (line("receiver_priority: 80"), "cycle.receiver_priority"),
            (line("receiver_priority: 100"), "cycle.receiver_priority"),
            (line("helper_cpus: []"), "cycle.helper_cpus"),
            (line("helper_cpus: [0, 4096]"), "cycle.helper_cpus"),
            (line("cpu: 5000"), "cycle.cpu"),
            (line("helper_cpus: [0, 1]"), "cycle.helper_cpus"),
            (line("cpu: 0"), "cycle.helper_cpus"),
            (
                example().replace("  cpu: 1", "  # no cycle CPU"),
                "cycle.helper_cpus",
            ),
        ] {
            let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
            assert_eq!(e.key(), Some(key), "{e}");
            assert!(e.to_string().contains("robot.yaml"), "{e}");
        }
        let c = RobotConfig::from_yaml_str(&line("receiver_priority: 79"), "robot.yaml").unwrap();
        assert_eq!(c.cycle.receiver_priority, 79);
    }

    #[test]
    fn sensor_sections_are_optional_and_checked() {
        let text: String = example()
            .split("\nsensors:")
            .next()
            .unwrap_or_default()
            .to_string();
        let c = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap();
        assert_eq!(c.sensors, SensorsConfig::default());
        let text = example().replace("max_pose_gap_ms: 5.0", "max_pose_gap_ms: -5.0");
        let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
        assert_eq!(e.key(), Some("sensors.scanner.max_pose_gap_ms"), "{e}");
        let text = example().replace("voxel_m: 0.002", "voxel_mm: 2");
        let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
        assert!(e.to_string().contains("voxel_mm"), "{e}");
    }

    #[test]
    fn semantic_errors_name_the_key() {
        let text = example().replace("period_ms: 2.0", "period_ms: -1.0");
        let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
        assert_eq!(e.key(), Some("cycle.period_ms"));
        let text = example().replace("node: 2", "node: 1");
        let e = RobotConfig::from_yaml_str(&text, "robot.yaml").unwrap_err();
        assert_eq!(e.key(), Some("base.wheels[1].node"), "{e}");
        let e = RobotConfig::from_yaml_str("[1, 2", "x.yaml").unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }));
    }
}
