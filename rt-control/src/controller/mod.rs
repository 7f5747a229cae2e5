//! The deterministic control logic: one [`Controller::step`] per cycle,
//! from the cycle's inputs (received CAN frames, arm bytes, LiDAR
//! datagrams, operator commands, the injected time) to its outputs (CAN
//! frames, arm bytes). It performs no I/O, reads no clock and allocates
//! nothing, so a recorded run replays to bit-identical outputs.
//!
//! Each step: read (decode inputs, update drive/arm/LiDAR state) →
//! update (monitor faults, odometry, mission, safety stop) → write (RPDOs,
//! SYNC, the arm frame). [`Controller::step`] (here) runs the three
//! phases; each phase's methods have a file of their own:
//!
//! - `read.rs`: drive TPDOs, fault monitoring, odometry.
//! - `update.rs`: stopping and resetting, the mission state machine, base
//!   localisation, the arm's motions.
//! - `write.rs`: RPDOs, SYNC and the arm's frame, within the speed limits.
//!
//! ```
//! use mobiscan_rt_control::controller::{Controller, CycleInput, CycleOutput};
//! use mobiscan_shared::config::RobotConfig;
//! let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
//! let mut c = Controller::new(&cfg, Default::default()).unwrap();
//! let mut out = CycleOutput::default();
//! c.step(&CycleInput { cycle: 0, now_ns: 0, ..CycleInput::EMPTY }, &mut out);
//! assert_eq!(out.can[0].data(), &[0x82, 0x00]); // NMT reset communication
//! ```

#![allow(clippy::needless_range_loop)] // per-joint maths reads best with indices

use crate::arm::client::{ArmClient, ArmClientConfig, ArmTx};
use crate::base::{PoseController, PoseControllerConfig, TrackLimits, TwistShaper, WheelTrack};
use crate::drive::{Drive402, DriveRequest};
use crate::master::{BusPhase, Master, MasterConfig, NodeRole, Routed, TxQueue};
use crate::report::{BadInput, Event, Fault, Report};
use crate::safety::{FieldCheck, Fields};
use heapless::Vec as HVec;
use mobiscan_shared::arm_protocol::{ArmMode, JointTarget, Message, rad_to_urad, urad_to_rad};
use mobiscan_shared::canopen::{CanFrame, can_err, od402, sync};
use mobiscan_shared::config::{RobotConfig, VelocityMode};
use mobiscan_shared::kinematics::{Arm, CartesianLine, DOF, JointMove, Joints};
use mobiscan_shared::lidar::{LidarScan, MAX_DATAGRAM};
use mobiscan_shared::mobile::{BaseKinematics, Odometry, Pose2, Twist2};
use nalgebra::{Isometry3, Translation3, Vector3};

mod read;
mod update;
mod write;

/// Most CAN frames taken per cycle.
pub const MAX_CAN_RX: usize = 64;
/// Most LiDAR datagrams taken per cycle.
pub const MAX_LIDAR_RX: usize = 4;
/// Most arm bytes taken per cycle.
pub const MAX_ARM_RX: usize = 1024;
/// Most drives.
pub const MAX_DRIVES: usize = 8;
/// Time for an operator pause to slow the path clocks from full speed to
/// rest (and for a resume to bring them back), s.
pub const PAUSE_RAMP_S: f64 = 0.5;

/// One received CAN item.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RxCan {
    /// A valid frame.
    Frame(CanFrame),
    /// Bytes that were not a valid frame.
    Malformed,
    /// An error frame from the CAN controller, with its class bits
    /// ([`mobiscan_shared::canopen::can_err`]).
    ErrorFrame(u32),
    /// The backend reported a receive error.
    RecvError,
}

/// A LiDAR datagram buffer.
pub type LidarBuf = HVec<u8, MAX_DATAGRAM>;

/// Operator commands (control socket).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Clear latched faults if their causes are gone.
    Reset,
    /// End the run: controlled stop, drives off, then exit.
    Quit,
    /// Operator pause: slow base and arm to rest along the path, then hold.
    Pause,
    /// Operator resume after a pause.
    Resume,
    /// Operator abort: controlled stop; the mission ends.
    Abort,
    /// A command that did not parse (counted).
    Invalid,
}

impl Command {
    /// Parses a control-socket datagram.
    pub fn parse(b: &[u8]) -> Self {
        match core::str::from_utf8(b).map(str::trim) {
            Ok("reset") => Self::Reset,
            Ok("quit") => Self::Quit,
            Ok("pause") => Self::Pause,
            Ok("resume") => Self::Resume,
            Ok("abort") => Self::Abort,
            _ => Self::Invalid,
        }
    }

    /// Trace code.
    pub fn code(self) -> u8 {
        match self {
            Self::Reset => 1,
            Self::Quit => 2,
            Self::Pause => 3,
            Self::Resume => 4,
            Self::Abort => 5,
            Self::Invalid => 0,
        }
    }

    /// From a trace code.
    pub fn from_code(c: u8) -> Self {
        match c {
            1 => Self::Reset,
            2 => Self::Quit,
            3 => Self::Pause,
            4 => Self::Resume,
            5 => Self::Abort,
            _ => Self::Invalid,
        }
    }
}

/// Everything one cycle reads.
#[derive(Debug, Clone, Copy)]
pub struct CycleInput<'a> {
    /// Cycle index.
    pub cycle: u64,
    /// Injected time, ns.
    pub now_ns: u64,
    /// How late the cycle started against its deadline, ns.
    pub late_ns: u64,
    /// CAN receptions in order.
    pub can: &'a [RxCan],
    /// Arm bytes in order.
    pub arm: &'a [u8],
    /// The arm link reported an error this cycle (or the last write was short).
    pub arm_error: bool,
    /// CAN frames the previous cycle failed to send.
    pub can_send_errors: u32,
    /// LiDAR datagrams in order.
    pub lidar: &'a [LidarBuf],
    /// Operator commands.
    pub commands: &'a [Command],
    /// The newest tracker pose of the scanner, when a new one came in
    /// since the last cycle (see [`TrackerFix`]).
    pub tracker: Option<TrackerFix>,
}

/// The scanner's pose in the world as the tracker measured it
/// (`world_from_tracker · tracker_from_marker · marker_from_scanner`), at
/// `host_ns` on the controller's clock: the base localises itself from it
/// at each station (`sensors.tracker.localise_base`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrackerFix {
    /// When the tracker measured it, ns (the cycle's clock).
    pub host_ns: u64,
    /// `world_from_scanner`.
    pub world_from_scanner: mobiscan_shared::pose::Pose3,
}

impl CycleInput<'static> {
    /// No inputs at time 0.
    pub const EMPTY: Self = Self {
        cycle: 0,
        now_ns: 0,
        late_ns: 0,
        can: &[],
        arm: &[],
        arm_error: false,
        can_send_errors: 0,
        lidar: &[],
        commands: &[],
        tracker: None,
    };
}

/// Everything one cycle writes.
#[derive(Debug, Clone, Default)]
pub struct CycleOutput {
    /// CAN frames, in send order.
    pub can: TxQueue,
    /// Arm bytes.
    pub arm: ArmTx,
}

impl CycleOutput {
    /// FNV-1a 64 over the outputs (frames as Linux `can_frame`s, then arm bytes).
    pub fn hash(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |b: u8| {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01B3);
        };
        for f in &self.can {
            f.to_linux_bytes().iter().for_each(|b| eat(*b));
        }
        eat(0xFF);
        self.arm.iter().for_each(|b| eat(*b));
        h
    }
}

/// A mission step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step {
    /// Drive the base to a world pose.
    Base(Pose2),
    /// Joint-space move of the arm.
    ArmJoints(Joints),
    /// Cartesian line of the flange to a position in the arm base frame,
    /// keeping the orientation.
    ArmLine([f64; 3]),
    /// Hold for this many seconds.
    Wait(f64),
}

/// Most mission steps a run holds: the planner's bound
/// ([`mobiscan_shared::plan::MAX_MISSION_STEPS`]), so a plan the planner
/// writes always runs. The steps are one allocation made before the first
/// cycle; the cycle only indexes them.
pub const MAX_STEPS: usize = mobiscan_shared::plan::MAX_MISSION_STEPS;

/// Run options not in the robot config.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// The mission (at most [`MAX_STEPS`]; made before the run, never
    /// grown during it).
    pub steps: Vec<Step>,
    /// Finish the run once the mission is done (or stopped on a fault).
    pub exit_when_done: bool,
    /// Initial base pose.
    pub initial_pose: Pose2,
    /// Operator commands scripted at times (ns since the first cycle).
    pub scripted: HVec<(u64, Command), 8>,
}

/// Controller life-cycle phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// CANopen bring-up.
    BusBringup,
    /// CiA 402 enable sequence and arm enable.
    Enabling,
    /// Executing the mission.
    Running,
    /// Mission complete, holding.
    Done,
    /// Controlled stop in progress.
    Stopping,
    /// Stopped with latched faults; waiting for a reset.
    Stopped,
}

#[derive(Debug, Clone, Copy)]
/// The arm move in progress; `t` is its own clock (s), advanced by at most
/// two periods per cycle so that a late cycle slows the path down instead
/// of jumping along it.
enum ArmMotion {
    Hold,
    Joint { mv: JointMove, t: f64 },
    Line { line: CartesianLine, t: f64 },
}

#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
/// Measured figures for the summary.
pub struct Metrics {
    /// Largest distance of the measured flange from the commanded line, m.
    pub arm_line_max_deviation_m: f64,
    /// Distance of the measured flange from the line's end when it finished, m.
    pub arm_line_final_error_m: f64,
    /// Cartesian lines completed.
    pub arm_lines_done: u32,
    /// Base goals reached.
    pub base_goals_done: u32,
    /// Base position error (odometry) at the last goal, m.
    pub base_goal_error_m: f64,
    /// Cycles from fault detection to standstill, last stop.
    pub stop_cycles: Option<u64>,
    /// Cycles a stop may take before `StopOverrun`.
    pub stop_bound_cycles: u64,
    /// Largest commanded wheel speed, rad/s.
    pub max_wheel_cmd_rad_s: f64,
    /// Cycles that arrived late by more than a period.
    pub late_cycles: u64,
    /// Stations where odometry took the tracker's base pose.
    pub base_localisations: u32,
    /// Largest such correction, m.
    pub base_localisation_max_m: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct StopState {
    active: bool,
    started_cycle: u64,
    done: bool,
    quick: bool,
    arm_stop_sent: bool,
}

#[derive(Debug, Clone, Copy)]
struct Derived {
    dt: f64,
    late_stop_ns: u64,
    max_extrapolation: u32,
    counts_per_rad: f64,
    max_wheel_speed: f64,
    lin_accel: f64,
    ang_accel: f64,
    stop_decel: f64,
    max_linear: f64,
    max_angular: f64,
    warning_scale: f64,
    min_points: u16,
    lidar_timeout_ns: u64,
    estop_timeout_ns: u64,
    max_tracking: f64,
    cart_v: f64,
    cart_a: f64,
    cart_w: f64,
    estop_node: u8,
    stop_bound: u64,
    /// Base localisation at stations: the largest correction taken, m
    /// (`None`: off).
    localise_max_m: Option<f64>,
    /// `base_from_arm · … · flange_from_scanner` ends, for localisation.
    base_from_arm: Isometry3<f64>,
    flange_from_scanner: Isometry3<f64>,
}

/// A fix must be taken this long after the base came to rest (the wheels
/// settle, the tracker's latency passes), ns.
const LOCALISE_SETTLE_NS: u64 = 150_000_000;
/// Without a fix this long after coming to rest, the station goes on
/// without one (marker hidden), ns.
const LOCALISE_WAIT_NS: u64 = 1_000_000_000;
/// Fixes taken per station at most (each may move the base again).
const LOCALISE_ATTEMPTS: u8 = 3;

/// Where the localisation of a base step stands.
#[derive(Debug, Clone, Copy, Default)]
struct Localising {
    rest_since: Option<u64>,
    attempts: u8,
}

/// The controller.
#[derive(Debug, Clone)]
pub struct Controller {
    d: Derived,
    opts_exit: bool,
    master: Master,
    drives: HVec<Drive402, MAX_DRIVES>,
    roles: HVec<usize, MAX_DRIVES>,
    tracks: HVec<WheelTrack, MAX_DRIVES>,
    kin: BaseKinematics,
    odo: Odometry,
    shaper: TwistShaper,
    pose_ctl: PoseController,
    fields: Fields,
    scan: LidarScan,
    last_scan_ns: Option<u64>,
    field: FieldCheck,
    estop_ok: bool,
    estop_ns: Option<u64>,
    arm_model: Arm,
    arm: ArmClient,
    arm_enabled: bool,
    q_cmd: Joints,
    v_cmd: Joints,
    q_meas: Option<Joints>,
    motion: ArmMotion,
    last_fix: Option<TrackerFix>,
    localising: Localising,
    steps: Vec<Step>,
    step_idx: usize,
    step_started: bool,
    step_t0: u64,
    phase: Phase,
    stop: StopState,
    done_cycles: u64,
    finished: bool,
    report: Report,
    metrics: Metrics,
    cycles: u64,
    wheel_cmd: [f64; MAX_DRIVES],
    scripted: HVec<(u64, Command), 8>,
    next_scripted: usize,
    t0: Option<u64>,
    prev_now: Option<u64>,
    cycle_dt: f64,
    quit_requested: bool,
    /// Operator pause (see [`crate::command_server`]): `pace` scales the path
    /// clocks, ramping to 0 while paused and back to 1 on resume.
    paused: bool,
    pace: f64,
    abort_requested: bool,
}

/// Why a controller could not be built from the configuration.
#[derive(Debug, thiserror::Error)]
pub enum CreateError {
    /// The arm model is invalid.
    #[error("arm model: {0}")]
    Arm(#[from] mobiscan_shared::kinematics::ArmBuildError),
    /// More drives than supported.
    #[error("at most {MAX_DRIVES} drives are supported")]
    TooManyDrives,
}

fn ns(ms: f64) -> u64 {
    (ms * 1e6).max(0.0) as u64
}

impl Derived {
    /// The per-cycle constants from the configuration.
    fn from_config(cfg: &RobotConfig, counts_per_rad: f64) -> Self {
        let l = &cfg.base.limits;
        let dt = cfg.cycle.period_ms * 1e-3;
        let stop_bound =
            ((l.max_linear_speed / l.stop_decel).max(l.max_angular_speed / l.stop_decel) / dt)
                .ceil() as u64
                + (0.5 / dt).ceil() as u64;
        Self {
            dt,
            late_stop_ns: ns(cfg.cycle.late_cycle_stop_ms),
            max_extrapolation: cfg.cycle.max_extrapolation_cycles,
            counts_per_rad,
            max_wheel_speed: l.max_wheel_speed,
            lin_accel: l.max_linear_accel,
            ang_accel: l.max_angular_accel,
            stop_decel: l.stop_decel,
            max_linear: l.max_linear_speed,
            max_angular: l.max_angular_speed,
            warning_scale: cfg.safety.warning_speed_scale,
            min_points: cfg.safety.min_points.max(1),
            lidar_timeout_ns: ns(f64::from(cfg.lidar.timeout_ms)),
            estop_timeout_ns: ns(f64::from(cfg.can.heartbeat_timeout_ms)),
            max_tracking: cfg.arm.max_tracking_error,
            cart_v: cfg.arm.cartesian.max_linear_speed,
            cart_a: cfg.arm.cartesian.max_linear_accel,
            cart_w: cfg.arm.cartesian.max_angular_speed,
            estop_node: cfg.can.estop_node,
            stop_bound,
            localise_max_m: cfg
                .sensors
                .tracker
                .localise_base
                .then_some(cfg.sensors.tracker.localise_max_correction_m),
            base_from_arm: cfg.base_from_arm().to_isometry(),
            flange_from_scanner: cfg.flange_from_scanner().to_isometry(),
        }
    }
}

impl Controller {
    /// Builds the controller from a validated configuration.
    ///
    /// # Errors
    /// [`CreateError`].
    pub fn new(cfg: &RobotConfig, opts: RunOptions) -> Result<Self, CreateError> {
        let arm_model = cfg.arm_model()?;
        if cfg.base.wheels.len() > MAX_DRIVES {
            return Err(CreateError::TooManyDrives);
        }
        let mut nodes = HVec::new();
        let mut drives = HVec::new();
        let mut roles = HVec::new();
        let mut tracks = HVec::new();
        for w in &cfg.base.wheels {
            let _ = nodes.push((w.node, NodeRole::Drive));
            let _ = drives.push(Drive402::new(w.node, w.invert));
            let _ = roles.push(w.role.index());
            let _ = tracks.push(WheelTrack::default());
        }
        let _ = nodes.push((cfg.can.estop_node, NodeRole::EStop));
        let counts_per_rad = cfg.counts_per_wheel_rad();
        let l = &cfg.base.limits;
        let mcfg = MasterConfig {
            nodes,
            heartbeat_producer_ms: cfg.can.heartbeat_producer_ms,
            heartbeat_timeout_ns: ns(f64::from(cfg.can.heartbeat_timeout_ms)),
            sdo_timeout_ns: ns(f64::from(cfg.can.sdo_timeout_ms)),
            sdo_retries: cfg.can.sdo_retries,
            bringup_timeout_ns: ns(f64::from(cfg.can.bringup_timeout_ms)),
            mode: match cfg.base.velocity_mode {
                VelocityMode::Csv => od402::MODE_CSV,
                VelocityMode::ProfileVelocity => od402::MODE_PROFILE_VELOCITY,
            },
            profile_accel: (l.max_linear_accel / cfg.base.wheel_radius * counts_per_rad) as u32,
        };
        let kin = cfg.base_kinematics();
        let c = &cfg.base.controller;
        let d = Derived::from_config(cfg, counts_per_rad);
        let stop_bound = d.stop_bound;
        let pose_ctl = PoseController::new(
            PoseControllerConfig {
                k_rho: c.k_rho,
                k_alpha: c.k_alpha,
                k_theta: c.k_theta,
                position_tolerance: c.position_tolerance,
                heading_tolerance: c.heading_tolerance,
                max_linear: l.max_linear_speed,
                max_angular: l.max_angular_speed,
                max_linear_accel: l.max_linear_accel,
                max_angular_accel: l.max_angular_accel,
            },
            kin.holonomic(),
        );
        let s = &cfg.safety;
        let fields = Fields {
            half_length: cfg.base.footprint.length / 2.0,
            half_width: cfg.base.footprint.width / 2.0,
            protective_margin: s.protective_margin,
            reaction_time: s.reaction_time,
            stop_decel: l.stop_decel,
            warning_margin: s.warning_margin,
            warning_time: s.warning_time,
            min_range: cfg.lidar.min_range,
            base_from_lidar: cfg.lidar.base_from_lidar,
        };
        let arm = ArmClient::new(ArmClientConfig {
            timeout_ns: ns(f64::from(cfg.arm.timeout_ms)),
            ack_timeout_ns: ns(f64::from(cfg.arm.ack_timeout_ms)),
            max_retries: cfg.arm.max_retries,
            state_latency_ns: ns(cfg.arm.state_latency_ms),
        });
        Ok(Self {
            d,
            opts_exit: opts.exit_when_done,
            master: Master::new(mcfg),
            drives,
            roles,
            tracks,
            kin,
            odo: Odometry::new(kin, opts.initial_pose),
            shaper: TwistShaper::default(),
            pose_ctl,
            fields,
            scan: LidarScan::empty(),
            last_scan_ns: None,
            field: FieldCheck::default(),
            estop_ok: false,
            estop_ns: None,
            arm_model,
            arm,
            arm_enabled: false,
            q_cmd: [0.0; DOF],
            v_cmd: [0.0; DOF],
            q_meas: None,
            motion: ArmMotion::Hold,
            last_fix: None,
            localising: Localising::default(),
            steps: opts.steps,
            step_idx: 0,
            step_started: false,
            step_t0: 0,
            phase: Phase::BusBringup,
            stop: StopState::default(),
            done_cycles: 0,
            finished: false,
            report: Report::new(),
            metrics: Metrics {
                stop_bound_cycles: stop_bound,
                ..Metrics::default()
            },
            cycles: 0,
            wheel_cmd: [0.0; MAX_DRIVES],
            scripted: {
                let mut v = opts.scripted;
                v.sort_unstable_by_key(|(t, _)| *t);
                v
            },
            next_scripted: 0,
            t0: None,
            prev_now: None,
            cycle_dt: d.dt,
            quit_requested: false,
            paused: false,
            pace: 1.0,
            abort_requested: false,
        })
    }

    /// Whether the run should end.
    pub fn finished(&self) -> bool {
        self.finished
    }

    /// Current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Faults, counters, events.
    pub fn report(&self) -> &Report {
        &self.report
    }

    /// Takes this cycle's events (for the logger).
    pub fn take_events(&mut self) -> HVec<Event, 32> {
        self.report.take_events()
    }

    /// Odometry estimate of `world_from_base`.
    pub fn pose(&self) -> Pose2 {
        self.odo.pose()
    }

    /// Measured arm joints.
    pub fn arm_joints(&self) -> Option<Joints> {
        self.q_meas
    }

    /// The scanner's pose on the base by forward kinematics of the measured
    /// joints, `base_from_arm · base_from_flange(q) · flange_from_scanner`,
    /// with the time the arm measured them (host clock): `None` until the
    /// arm's clock map has settled. Six link products, no allocation.
    pub fn measured_base_from_scanner(&self) -> Option<(u64, Isometry3<f64>)> {
        let q = self.q_meas?;
        let at = self.arm.state_measured_ns()?;
        Some((
            at,
            self.d.base_from_arm * self.arm_model.base_from_flange(&q) * self.d.flange_from_scanner,
        ))
    }

    /// Figures for the summary.
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// CANopen bring-up phase.
    pub fn bus_phase(&self) -> BusPhase {
        self.master.phase()
    }

    /// Drive states (node, statusword).
    pub fn drive_states(&self) -> impl Iterator<Item = (u8, Option<u16>)> + '_ {
        self.drives.iter().map(|d| (d.node(), d.statusword()))
    }

    /// Arm client (for statistics).
    pub fn arm_client(&self) -> &ArmClient {
        &self.arm
    }

    /// Mission steps completed.
    pub fn steps_done(&self) -> usize {
        self.step_idx
    }

    /// Mission steps in total.
    pub fn steps_total(&self) -> usize {
        self.steps.len()
    }

    /// The operator paused the mission (it may still be slowing down).
    pub fn pause_requested(&self) -> bool {
        self.paused
    }

    /// Paused and at rest: path clocks stopped and the base standing still.
    pub fn held(&self) -> bool {
        self.paused && self.pace == 0.0 && self.shaper.at_rest()
    }

    /// Runs one cycle.
    pub fn step(&mut self, inp: &CycleInput<'_>, out: &mut CycleOutput) {
        out.can.clear();
        out.arm.clear();
        let now = inp.now_ns;
        let cycle = inp.cycle;
        self.cycles = cycle + 1;
        let mut reset = false;
        let t0 = *self.t0.get_or_insert(now);
        // Time since the last cycle for path clocks, bounded to two periods.
        self.cycle_dt = self.prev_now.map_or(self.d.dt, |p| {
            (now.saturating_sub(p) as f64 * 1e-9).clamp(1e-6, 2.0 * self.d.dt)
        });
        self.prev_now = Some(now);
        let mut scripted: HVec<Command, 8> = HVec::new();
        while let Some((t, c)) = self.scripted.get(self.next_scripted) {
            if now.saturating_sub(t0) < *t {
                break;
            }
            let _ = scripted.push(*c);
            self.next_scripted += 1;
        }
        for c in inp.commands.iter().chain(scripted.iter()) {
            match c {
                Command::Reset => reset = true,
                Command::Quit => self.quit_requested = true,
                Command::Pause => self.paused = self.phase == Phase::Running,
                Command::Resume => self.paused = false,
                Command::Abort => self.abort_requested = true,
                Command::Invalid => self.report.bad_input(BadInput::BadCommand, 0),
            }
        }
        // ---- read
        if inp.late_ns > (self.d.dt * 1e9) as u64 {
            self.metrics.late_cycles += 1;
        }
        if inp.late_ns > self.d.late_stop_ns {
            self.report
                .latch(Fault::LateCycle, cycle, (inp.late_ns / 1_000_000) as u32);
        }
        let mut tx = TxQueue::new();
        for rx in inp.can {
            match rx {
                RxCan::Malformed => self.report.bad_input(BadInput::MalformedCanFrame, 0),
                RxCan::ErrorFrame(class) => {
                    let class = *class;
                    self.report.bad_input(BadInput::CanErrorFrame, class);
                    // Bus off: nothing this process sends reaches the drives
                    // until the controller restarts. Stop now, not when the
                    // heartbeats time out (the drives' own RPDO watchdogs
                    // stop them meanwhile); the latch outlives the restart.
                    if class & can_err::BUSOFF != 0 {
                        self.report.latch(Fault::CanBusOff, cycle, class);
                    }
                }
                RxCan::RecvError => self.report.bad_input(BadInput::CanRecvError, 0),
                RxCan::Frame(f) => {
                    if let Routed::Tpdo { pdo, node } =
                        self.master
                            .on_frame(f, now, cycle, &mut tx, &mut self.report)
                    {
                        self.on_tpdo(pdo, node, f, now);
                    }
                }
            }
        }
        for _ in 0..inp.can_send_errors.min(64) {
            self.report.bad_input(BadInput::CanSendError, 0);
        }
        if inp.arm_error {
            self.report.bad_input(BadInput::SerialIo, 0);
        }
        self.arm.on_bytes(inp.arm, now, cycle, &mut self.report);
        if let Some(s) = self.arm.state() {
            let mut q = [0.0; DOF];
            for (qi, u) in q.iter_mut().zip(&s.position_urad) {
                *qi = urad_to_rad(*u);
            }
            self.q_meas = Some(q);
        }
        for d in inp.lidar {
            match self.scan.decode_into(d) {
                Ok(()) => {
                    self.last_scan_ns = Some(now);
                    let v = self.shaper.current();
                    let moving = self.phase_moves_base();
                    let (vx, vy) = if moving { (v.vx, v.vy) } else { (0.0, 0.0) };
                    self.field = self.fields.check(&self.scan, vx, vy);
                    if moving && self.field.protective >= self.d.min_points {
                        self.report.latch(
                            Fault::ProtectiveField,
                            cycle,
                            u32::from(self.field.protective),
                        );
                    }
                }
                Err(_) => self.report.bad_input(BadInput::BadLidar, d.len() as u32),
            }
        }
        self.master.poll(now, cycle, &mut tx, &mut self.report);
        if let Some(f) = inp.tracker {
            self.last_fix = Some(f);
        }
        // ---- update
        self.monitor(now, cycle);
        self.update_odometry(now);
        if reset {
            self.try_reset(now);
        }
        // Path clocks ramp over PAUSE_RAMP_S: a pause is a smooth stop along
        // the path, not a jump of the set-point.
        let pace_target = if self.paused { 0.0 } else { 1.0 };
        let pace_step = self.cycle_dt / PAUSE_RAMP_S;
        self.pace = if self.pace < pace_target {
            (self.pace + pace_step).min(pace_target)
        } else {
            (self.pace - pace_step).max(pace_target)
        };
        let stop_wanted = self.report.any_fault() || self.quit_requested || self.abort_requested;
        if stop_wanted && !self.stop.active {
            if self.master.operational() {
                self.begin_stop(cycle);
            } else if self.quit_requested {
                // Nothing is powered: end at once.
                self.finished = true;
            }
        }
        let target = self.advance(now, cycle);
        // ---- write
        self.write_outputs(&target, now, cycle, &mut tx, out);
        for f in tx {
            if out.can.push(f).is_err() {
                self.report.bad_input(BadInput::CanSendError, f.id);
            }
        }
    }

    fn phase_moves_base(&self) -> bool {
        matches!(self.phase, Phase::Running | Phase::Stopping)
    }
}

/// `twist` brought within the speed limits. A differential base is scaled
/// down uniformly so it keeps its path curvature; a holonomic one has its
/// translation and rotation capped independently (it turns while it
/// drives, and a turn must not slow the drive).
fn cap_twist(twist: Twist2, max_linear: f64, max_angular: f64, holonomic: bool) -> Twist2 {
    let linear = twist.vx.hypot(twist.vy);
    let linear_factor = if linear > max_linear {
        max_linear / linear
    } else {
        1.0
    };
    let angular_factor = if twist.wz.abs() > max_angular {
        max_angular / twist.wz.abs()
    } else {
        1.0
    };
    let (linear_factor, angular_factor) = if holonomic {
        (linear_factor, angular_factor)
    } else {
        let both = linear_factor.min(angular_factor);
        (both, both)
    };
    Twist2 {
        vx: twist.vx * linear_factor,
        vy: twist.vy * linear_factor,
        wz: twist.wz * angular_factor,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> RobotConfig {
        RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap()
    }

    #[test]
    fn warning_cap_limits_speed_but_keeps_slow_commands_and_curvature() {
        let fast = Twist2 {
            vx: 0.8,
            vy: 0.0,
            wz: 0.4,
        };
        let capped = cap_twist(fast, 0.24, 0.3, false);
        assert!((capped.vx - 0.24).abs() < 1e-12);
        // Same curvature (w / v) as commanded.
        assert!((capped.wz / capped.vx - 0.5).abs() < 1e-12);
        // A command already under the cap (the final approach) is untouched.
        let slow = Twist2 {
            vx: 0.05,
            vy: 0.0,
            wz: 0.1,
        };
        assert_eq!(cap_twist(slow, 0.24, 0.3, false), slow);
        assert_eq!(cap_twist(slow, 0.24, 0.3, true), slow);
        // A fast turn in place is held at the angular cap.
        let turn = Twist2 {
            vx: 0.0,
            vy: 0.0,
            wz: -1.0,
        };
        assert!((cap_twist(turn, 0.24, 0.3, false).wz + 0.3).abs() < 1e-12);
        // Holonomic: the turn is capped without slowing the drive, and the
        // drive is capped by its speed over ground (not per axis).
        let omni = Twist2 {
            vx: 0.6,
            vy: 0.8,
            wz: 1.0,
        };
        let capped = cap_twist(omni, 0.24, 0.3, true);
        assert!((capped.vx.hypot(capped.vy) - 0.24).abs() < 1e-12);
        assert!((capped.vy / capped.vx - 0.8 / 0.6).abs() < 1e-12);
        assert!((capped.wz - 0.3).abs() < 1e-12);
    }

    #[test]
    fn bad_inputs_are_counted_and_never_move_anything() {
        let mut c = Controller::new(&cfg(), RunOptions::default()).unwrap();
        let mut out = CycleOutput::default();
        let junk = [
            RxCan::Malformed,
            RxCan::RecvError,
            RxCan::Frame(CanFrame::new(0x72A, [0x05, 0, 0, 0, 0, 0, 0, 0], 1)), // heartbeat from unknown node 42
            RxCan::Frame(CanFrame::new(0x181, [0; 8], 3)), // TPDO before operational
            RxCan::Frame(CanFrame::new(0x581, [0xFF; 8], 8)), // stray SDO response
        ];
        let garbage = [0x55u8, 0x00, 0x13, 0x37, 0x00, 0xAA];
        let mut bad_lidar = LidarBuf::new();
        bad_lidar.extend_from_slice(b"MSL1garbage").unwrap();
        let lidar = [bad_lidar];
        let cmds = [Command::Invalid];
        for cycle in 0..10u64 {
            let inp = CycleInput {
                cycle,
                now_ns: cycle * 2_000_000,
                late_ns: 0,
                can: &junk,
                arm: &garbage,
                arm_error: false,
                can_send_errors: 0,
                lidar: &lidar,
                commands: &cmds,
                tracker: None,
            };
            c.step(&inp, &mut out);
            // No RPDO (0x200..0x27F) is ever sent before bring-up.
            assert!(out.can.iter().all(|f| !(0x200..0x280).contains(&f.id)));
        }
        let r = c.report();
        for k in [
            BadInput::MalformedCanFrame,
            BadInput::CanRecvError,
            BadInput::UnexpectedNode,
            BadInput::IgnoredCan,
            BadInput::BadLidar,
            BadInput::BadCommand,
            BadInput::SerialFraming,
        ] {
            assert!(r.counters.get(k) >= 10, "{k:?}: {}", r.counters.get(k));
        }
        assert_eq!(c.phase(), Phase::BusBringup);
    }

    #[test]
    fn command_parsing() {
        assert_eq!(Command::parse(b"reset\n"), Command::Reset);
        assert_eq!(Command::parse(b"quit"), Command::Quit);
        assert_eq!(Command::parse(&[0xFF, 0xFE]), Command::Invalid);
        for c in [Command::Reset, Command::Quit, Command::Invalid] {
            assert_eq!(Command::from_code(c.code()), c);
        }
    }
}
