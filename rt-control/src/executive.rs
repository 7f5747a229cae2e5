//! The cycle executive: sleeps to absolute deadlines on the injected
//! [`Clock`], runs read → update → write, counts overruns (cycles that
//! start a period or more late; missed deadlines are skipped, not
//! replayed in a burst), keeps wake-up latency and execution-time
//! histograms, accounts allocations inside the cycle, records the trace
//! and hands events, each with its cycle's time, to a logger thread
//! through a bounded channel. A step change retags the scanner frames in
//! the cycle itself ([`ExecutiveBuilder::frame_tags`]), not later on the
//! logger thread, so every frame carries the step of the cycle it was
//! received after, in real time and in lockstep alike.
//!
//! ```
//! use mobiscan_rt_control::arm::MemoryLink;
//! use mobiscan_rt_control::can::replay::ReplayBus;
//! use mobiscan_rt_control::clock::SimClock;
//! use mobiscan_rt_control::controller::{Controller, RunOptions};
//! use mobiscan_rt_control::executive::{Executive, ExecutiveConfig};
//! use mobiscan_shared::config::RobotConfig;
//! let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
//! let controller = Controller::new(&cfg, RunOptions::default()).unwrap();
//! let bus = ReplayBus::builder().create().unwrap();
//! let mut exec = Executive::builder(controller, bus, MemoryLink::default(), SimClock::new(0))
//!     .config(ExecutiveConfig { period_ns: 2_000_000, max_cycles: Some(100), ..ExecutiveConfig::default() })
//!     .create();
//! let (tx, _rx) = std::sync::mpsc::sync_channel(1024);
//! let summary = exec.run(&tx).unwrap();
//! assert_eq!(summary.cycles, 100);
//! assert_eq!(summary.overruns, 0);
//! ```

use crate::alloc_count::{CycleScope, cycle_allocations};
use crate::arm::{ArmLink, LinkError};
use crate::can::{CanBus, RecvError};
use crate::clock::{Clock, SleepError};
use crate::controller::{
    Command, Controller, CycleInput, CycleOutput, LidarBuf, MAX_ARM_RX, MAX_CAN_RX, MAX_LIDAR_RX,
    RxCan,
};
use crate::report::Event;

/// A controller event and the cycle time it happened at.
pub type TimedEvent = (u64, Event);

/// The tracker receiver's pose history as a cycle input: each cycle, the
/// newest visible sample of a settled clock that the controller has not
/// seen yet, as `world_from_scanner`. A lock-free read of a fixed ring and
/// two `f64` pose products: no allocation, no waiting.
#[derive(Debug)]
pub struct TrackerSource {
    history: std::sync::Arc<crate::sensors::history::PoseHistory>,
    world_from_tracker: nalgebra::Isometry3<f64>,
    marker_from_scanner: nalgebra::Isometry3<f64>,
    last_ns: u64,
}

impl TrackerSource {
    /// Reads `history` through the cell's `world_from_tracker` and the
    /// hand-eye `marker_from_scanner`.
    pub fn new(
        history: std::sync::Arc<crate::sensors::history::PoseHistory>,
        world_from_tracker: &mobiscan_shared::pose::Pose3,
        marker_from_scanner: &mobiscan_shared::pose::Pose3,
    ) -> Self {
        Self {
            history,
            world_from_tracker: world_from_tracker.to_isometry(),
            marker_from_scanner: marker_from_scanner.to_isometry(),
            last_ns: 0,
        }
    }

    /// The newest fix not handed out yet.
    pub fn poll(&mut self) -> Option<crate::controller::TrackerFix> {
        let s = self.history.latest()?;
        if !(s.visible && s.settled) || s.host_ns <= self.last_ns {
            return None;
        }
        self.last_ns = s.host_ns;
        let world_from_scanner = self.world_from_tracker
            * s.tracker_from_marker.to_isometry()
            * self.marker_from_scanner;
        Some(crate::controller::TrackerFix {
            host_ns: s.host_ns,
            world_from_scanner: mobiscan_shared::pose::Pose3::from_isometry(&world_from_scanner),
        })
    }
}
use crate::trace::TraceWriter;
use heapless::Vec as HVec;
use mobiscan_shared::canopen::FrameError;
use mobiscan_shared::histogram::{Histogram, Summary};
use std::net::UdpSocket;
use std::os::unix::net::UnixDatagram;
use std::sync::atomic::Ordering;
use std::sync::mpsc::SyncSender;

/// Executive settings.
#[derive(Debug, Clone, Copy)]
pub struct ExecutiveConfig {
    /// Cycle period, ns.
    pub period_ns: u64,
    /// Stop after this many cycles.
    pub max_cycles: Option<u64>,
}

impl Default for ExecutiveConfig {
    fn default() -> Self {
        Self {
            period_ns: 2_000_000,
            max_cycles: None,
        }
    }
}

/// Figures from a run.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct RunSummary {
    /// Cycles executed.
    pub cycles: u64,
    /// Wake-up latency (actual start − deadline).
    pub wake_latency: Summary,
    /// Wall-clock time from wake-up to the end of the write phase.
    pub exec_time: Summary,
    /// Cycles that started a full period or more late.
    pub overruns: u64,
    /// Deadlines skipped because of late cycles.
    pub skipped_deadlines: u64,
    /// Heap allocations inside the cycle (needs the counting allocator).
    pub cycle_allocations: u64,
    /// Events dropped because the logger fell behind.
    pub dropped_events: u64,
    /// The trace buffer filled up.
    pub trace_truncated: bool,
}

/// Builder for [`Executive`].
#[derive(Debug)]
pub struct ExecutiveBuilder<B, L, C> {
    exec: Executive<B, L, C>,
}

impl<B: CanBus, L: ArmLink, C: Clock> ExecutiveBuilder<B, L, C> {
    /// Timing settings.
    pub fn config(mut self, cfg: ExecutiveConfig) -> Self {
        self.exec.cfg = cfg;
        self
    }

    /// LiDAR datagrams arrive on this (non-blocking) socket.
    pub fn lidar(mut self, sock: UdpSocket) -> Self {
        self.exec.lidar = Some(sock);
        self
    }

    /// Operator commands arrive on this (non-blocking) socket.
    pub fn control(mut self, sock: UnixDatagram) -> Self {
        self.exec.ctl = Some(sock);
        self
    }

    /// Records a trace into this writer.
    pub fn trace(mut self, t: TraceWriter) -> Self {
        self.exec.trace = Some(t);
        self
    }

    /// Reads the newest tracker sample each cycle (lock-free) and hands it
    /// to the controller as a [`crate::controller::TrackerFix`], for base
    /// localisation at stations.
    pub fn tracker(mut self, source: TrackerSource) -> Self {
        self.exec.tracker = Some(source);
        self
    }

    /// Pushes the arm's forward kinematics of every new arm state into
    /// `history` (lock-free), for the scanner thread to stamp frames with a
    /// second pose beside the tracker's.
    pub fn arm_poses(
        mut self,
        history: std::sync::Arc<crate::sensors::history::ArmHistory>,
    ) -> Self {
        self.exec.arm_poses = Some(history);
        self
    }

    /// Tags scanner frames with the mission step through `tags` (a
    /// relaxed atomic store per event; see [`crate::sensors::frame_tags`]).
    pub fn frame_tags(
        mut self,
        tags: std::sync::Arc<crate::sensors::frame_tags::FrameTags>,
    ) -> Self {
        self.exec.frame_tags = Some(tags);
        self
    }

    /// Hands each cycle's state and newest LiDAR scan to this telemetry
    /// slot (non-blocking; see [`crate::telemetry`]).
    pub fn telemetry(mut self, t: std::sync::Arc<crate::telemetry::Telemetry>) -> Self {
        self.exec.telemetry = Some(t);
        self
    }

    /// Takes operator commands from, and publishes each cycle's state to,
    /// this link (lock-free; see [`crate::command_server`]).
    pub fn operator(mut self, link: std::sync::Arc<crate::command_server::CommandLink>) -> Self {
        self.exec.operator = Some(link);
        self
    }

    /// Stores the number of completed cycles here after every cycle (one
    /// relaxed store), for a supervisor outside the real-time path such as
    /// the systemd watchdog thread ([`mobiscan_shared::systemd::Watchdog`]).
    pub fn progress(mut self, cycles: std::sync::Arc<std::sync::atomic::AtomicU64>) -> Self {
        self.exec.progress = Some(cycles);
        self
    }

    /// The executive.
    pub fn create(self) -> Executive<B, L, C> {
        self.exec
    }
}

/// The cycle executive.
#[derive(Debug)]
pub struct Executive<B, L, C> {
    controller: Controller,
    bus: B,
    link: L,
    clock: C,
    lidar: Option<UdpSocket>,
    ctl: Option<UnixDatagram>,
    trace: Option<TraceWriter>,
    telemetry: Option<std::sync::Arc<crate::telemetry::Telemetry>>,
    frame_tags: Option<std::sync::Arc<crate::sensors::frame_tags::FrameTags>>,
    tracker: Option<TrackerSource>,
    arm_poses: Option<std::sync::Arc<crate::sensors::history::ArmHistory>>,
    cfg: ExecutiveConfig,
    operator: Option<std::sync::Arc<crate::command_server::CommandLink>>,
    progress: Option<std::sync::Arc<std::sync::atomic::AtomicU64>>,
}

/// Why the run ended abnormally.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The clock failed (e.g. the lockstep peer vanished).
    #[error("clock: {0}")]
    Clock(#[from] SleepError),
}

impl<B: CanBus, L: ArmLink, C: Clock> Executive<B, L, C> {
    /// Starts a builder.
    pub fn builder(controller: Controller, bus: B, link: L, clock: C) -> ExecutiveBuilder<B, L, C> {
        ExecutiveBuilder {
            exec: Self {
                controller,
                bus,
                link,
                clock,
                lidar: None,
                ctl: None,
                trace: None,
                telemetry: None,
                frame_tags: None,
                tracker: None,
                arm_poses: None,
                cfg: ExecutiveConfig::default(),
                operator: None,
                progress: None,
            },
        }
    }

    /// The controller (for the final summary).
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    /// Takes the recorded trace.
    pub fn take_trace(&mut self) -> Option<TraceWriter> {
        self.trace.take()
    }

    /// Runs until the controller finishes or `max_cycles`.
    ///
    /// # Errors
    /// [`RunError`] when the clock fails.
    pub fn run(&mut self, events: &SyncSender<TimedEvent>) -> Result<RunSummary, RunError> {
        let period = self.cfg.period_ns.max(1);
        let mut wake = Histogram::new();
        let mut exec = Histogram::new();
        let mut overruns = 0u64;
        let mut skipped = 0u64;
        let mut dropped = 0u64;
        let allocs_before = cycle_allocations();
        let mut can_rx: HVec<RxCan, MAX_CAN_RX> = HVec::new();
        let mut arm_rx = [0u8; MAX_ARM_RX];
        let mut lidar_rx: HVec<LidarBuf, MAX_LIDAR_RX> = HVec::new();
        let mut cmds: HVec<Command, 4> = HVec::new();
        let mut out = CycleOutput::default();
        let mut send_errors = 0u32;
        let mut arm_short = false;
        let mut arm_pose_ns = None;
        // Execution time is measured on the wall clock (observation only;
        // the controller never sees it), so it is meaningful in lockstep too.
        let wall = crate::clock::MonotonicClock;
        let mut next = self.clock.now();
        let mut cycle = 0u64;
        loop {
            if cycle > 0 {
                self.clock.sleep_until(next)?;
            }
            let woke = self.clock.now();
            let wall_start = wall.now();
            let late = woke.saturating_sub(next);
            wake.record(late);
            if late >= period {
                overruns += 1;
                let missed = late / period;
                skipped += missed;
                next += missed * period;
            }
            {
                let _scope = CycleScope::enter();
                // ---- read
                self.bus.begin_cycle(woke);
                self.read_can(&mut can_rx);
                let (arm_len, arm_error) =
                    self.read_arm(&mut arm_rx, core::mem::take(&mut arm_short));
                self.read_lidar(&mut lidar_rx);
                self.read_commands(&mut cmds);
                let input = CycleInput {
                    cycle,
                    now_ns: woke,
                    late_ns: late,
                    can: &can_rx,
                    arm: &arm_rx[..arm_len],
                    arm_error,
                    can_send_errors: core::mem::take(&mut send_errors),
                    lidar: &lidar_rx,
                    commands: &cmds,
                    tracker: self.tracker.as_mut().and_then(TrackerSource::poll),
                };
                // ---- update
                self.controller.step(&input, &mut out);
                // ---- write
                self.write_outputs(&out, &mut send_errors, &mut arm_short);
                self.publish_arm_pose(&mut arm_pose_ns);
                if let Some(t) = &mut self.trace {
                    t.record(&input, out.hash());
                }
                if let Some(op) = &self.operator {
                    op.publish(cycle + 1, woke, overruns, &self.controller);
                }
                if let Some(t) = &self.telemetry {
                    t.update(cycle, woke, &self.controller, &lidar_rx);
                }
            }
            exec.record(wall.now().saturating_sub(wall_start));
            for e in self.controller.take_events() {
                if let Some(tags) = &self.frame_tags {
                    tags.on_event(&e);
                }
                if events.try_send((woke, e)).is_err() {
                    dropped += 1;
                }
            }
            cycle += 1;
            if let Some(p) = &self.progress {
                p.store(cycle, Ordering::Relaxed);
            }
            if self.controller.finished() || self.cfg.max_cycles.is_some_and(|m| cycle >= m) {
                break;
            }
            next += period;
        }
        Ok(RunSummary {
            cycles: cycle,
            wake_latency: wake.summary(),
            exec_time: exec.summary(),
            overruns,
            skipped_deadlines: skipped,
            cycle_allocations: cycle_allocations() - allocs_before,
            dropped_events: dropped + self.controller.report().dropped_events(),
            trace_truncated: self.trace.as_ref().is_some_and(TraceWriter::truncated),
        })
    }

    // ---- read: everything a cycle takes in, without waiting.

    /// The CAN frames (and error frames) received since the last cycle.
    fn read_can(&mut self, can_rx: &mut HVec<RxCan, MAX_CAN_RX>) {
        can_rx.clear();
        while !can_rx.is_full() {
            match self.bus.recv() {
                Ok(Some(f)) => {
                    let _ = can_rx.push(RxCan::Frame(f));
                }
                Ok(None) => break,
                Err(RecvError::Malformed(FrameError::ErrorFrame(class))) => {
                    let _ = can_rx.push(RxCan::ErrorFrame(class));
                }
                Err(RecvError::Malformed(_)) => {
                    let _ = can_rx.push(RxCan::Malformed);
                }
                Err(RecvError::Io(_)) => {
                    let _ = can_rx.push(RxCan::RecvError);
                    break;
                }
            }
        }
    }

    /// The arm bytes received since the last cycle into `arm_rx`: how many,
    /// and whether the link failed (now, or on the last cycle's write).
    fn read_arm(
        &mut self,
        arm_rx: &mut [u8; MAX_ARM_RX],
        link_failed_last_cycle: bool,
    ) -> (usize, bool) {
        let mut arm_len = 0usize;
        let mut arm_error = link_failed_last_cycle;
        while arm_len < arm_rx.len() {
            match self.link.read(&mut arm_rx[arm_len..]) {
                Ok(0) => break,
                Ok(n) => arm_len += n,
                Err(LinkError::Disconnected | LinkError::Io(_)) => {
                    arm_error = true;
                    break;
                }
            }
        }
        (arm_len, arm_error)
    }

    /// The LiDAR datagrams received since the last cycle.
    fn read_lidar(&self, lidar_rx: &mut HVec<LidarBuf, MAX_LIDAR_RX>) {
        lidar_rx.clear();
        if let Some(sock) = &self.lidar {
            let mut buf = [0u8; mobiscan_shared::lidar::MAX_DATAGRAM + 1];
            while !lidar_rx.is_full() {
                match sock.recv(&mut buf) {
                    Ok(n) => {
                        let mut d = LidarBuf::new();
                        // Oversized datagrams become an invalid (empty) one.
                        let _ = d.extend_from_slice(&buf[..n.min(d.capacity())]);
                        if n > d.capacity() {
                            d.clear();
                        }
                        let _ = lidar_rx.push(d);
                    }
                    Err(_) => break,
                }
            }
        }
    }

    /// Commands: a pending SIGTERM/SIGINT, the control socket's, the
    /// operator's.
    fn read_commands(&self, cmds: &mut HVec<Command, 4>) {
        cmds.clear();
        if mobiscan_shared::signals::take_termination_request() {
            let _ = cmds.push(Command::Quit);
        }
        if let Some(sock) = &self.ctl {
            let mut buf = [0u8; 64];
            while !cmds.is_full() {
                match sock.recv(&mut buf) {
                    Ok(n) => {
                        let _ = cmds.push(Command::parse(&buf[..n]));
                    }
                    Err(_) => break,
                }
            }
        }
        if let Some(op) = &self.operator {
            while !cmds.is_full() {
                let Some(c) = op.take() else { break };
                let _ = cmds.push(c);
            }
        }
    }

    // ---- write

    /// The cycle's CAN frames and arm bytes; failures are counted for the
    /// next cycle's input.
    fn write_outputs(&mut self, out: &CycleOutput, send_errors: &mut u32, arm_short: &mut bool) {
        for f in &out.can {
            if self.bus.send(f).is_err() {
                *send_errors += 1;
            }
        }
        *send_errors += self.bus.flush() as u32;
        if !out.arm.is_empty() {
            match self.link.write(&out.arm) {
                Ok(n) if n == out.arm.len() => {}
                _ => *arm_short = true,
            }
        }
    }

    /// The arm's measured pose, once per new arm state, for the scanner
    /// thread's frames.
    fn publish_arm_pose(&self, last_ns: &mut Option<u64>) {
        if let Some(h) = &self.arm_poses
            && let Some((at, base_from_scanner)) = self.controller.measured_base_from_scanner()
            && *last_ns != Some(at)
        {
            *last_ns = Some(at);
            h.push(&crate::sensors::history::ArmSample {
                host_ns: at,
                base_from_scanner: mobiscan_shared::pose::Pose3::from_isometry(&base_from_scanner),
            });
        }
    }
}
