//! Robot state, LiDAR scans and mission events leave the process here:
//! published over iceoryx2 and recorded, from threads other than the
//! control cycle.
//!
//! The cycle hands its state to [`Telemetry::update`], which queues a
//! `RobotState` every `1 / pipeline.state_rate_hz` of *cycle* time and
//! every LiDAR datagram it read, into fixed-capacity lock-free queues (no
//! allocation; a full queue drops and counts, except in lockstep, where the
//! cycle waits for room so that the recording is the same in every run).
//! The telemetry thread ([`Telemetry::spawn`]) publishes them as
//! `RobotState` and `LidarScanMsg` and records them. Mission events come
//! from the logger thread through [`EventSink`]; the frames' step tag is
//! set in the cycle ([`crate::sensors::frame_tags`]).
//!
//! ```
//! use mobiscan_rt_control::report::Event;
//! use mobiscan_rt_control::telemetry::mission_event;
//! use mobiscan_shared::frame::event_kind;
//! let e = mission_event(&Event::StepDone(3), 42).unwrap();
//! assert_eq!((e.kind, e.value, e.host_time_ns), (event_kind::STEP_DONE, 3, 42));
//! assert!(mission_event(&Event::FaultsCleared, 0).is_none());
//! ```

use crate::controller::{Controller, LidarBuf, Phase};
use crate::recorder::{RecMsg, RecorderTx};
use crate::report::Event;
use crossbeam::queue::ArrayQueue;
use iceoryx2::port::publisher::Publisher;
use mobiscan_shared::frame::{LidarScanMsg, MissionEvent, RobotState, event_kind};
use mobiscan_shared::ipc::{self, Ipc};
use mobiscan_shared::lidar::LidarScan;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// Robot states the cycle has queued and the telemetry thread not yet sent.
pub const STATE_QUEUE: usize = 256;
/// LiDAR scans likewise.
pub const SCAN_QUEUE: usize = 32;

/// The hand-over point between the cycle and the telemetry thread: two
/// fixed-capacity lock-free queues, filled by the cycle at
/// `pipeline.state_rate_hz` *of the cycle's clock* (so a lockstep run,
/// faster or slower than real time, records the same states at the same
/// simulated instants) and drained by the telemetry thread.
#[derive(Debug)]
pub struct Telemetry {
    period_ns: u64,
    next_state_ns: AtomicU64,
    states: ArrayQueue<RobotState>,
    scans: ArrayQueue<(u64, LidarBuf)>,
    wait_when_full: bool,
    dropped: AtomicU64,
}

impl Default for Telemetry {
    fn default() -> Self {
        Self::new(50.0, false)
    }
}

fn phase_code(p: Phase) -> u32 {
    match p {
        Phase::BusBringup => 0,
        Phase::Enabling => 1,
        Phase::Running => 2,
        Phase::Done => 3,
        Phase::Stopping => 4,
        Phase::Stopped => 5,
    }
}

impl Telemetry {
    /// States at `rate_hz` of cycle time. `wait_when_full`: in lockstep the
    /// cycle waits (at most a second) for room instead of dropping, so the
    /// recorded log is the same in every run; on the robot a full queue
    /// drops (counted) and the cycle never waits.
    pub fn new(rate_hz: f64, wait_when_full: bool) -> Self {
        Self {
            period_ns: (1e9 / rate_hz.clamp(0.1, 1000.0)) as u64,
            next_state_ns: AtomicU64::new(0),
            states: ArrayQueue::new(STATE_QUEUE),
            scans: ArrayQueue::new(SCAN_QUEUE),
            wait_when_full,
            dropped: AtomicU64::new(0),
        }
    }

    /// States and scans the queues refused (telemetry thread behind).
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    fn push<T>(&self, q: &ArrayQueue<T>, mut v: T) {
        let start = std::time::Instant::now();
        loop {
            match q.push(v) {
                Ok(()) => return,
                Err(back) if self.wait_when_full && start.elapsed() < Duration::from_secs(1) => {
                    v = back;
                    std::thread::yield_now();
                }
                Err(_) => {
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                    return;
                }
            }
        }
    }

    /// Called by the cycle after its update: never allocates; waits only
    /// in lockstep (see [`Self::new`]).
    pub fn update(&self, cycle: u64, now_ns: u64, c: &Controller, lidar: &[LidarBuf]) {
        for d in lidar.iter().filter(|d| !d.is_empty()) {
            // The cycle time at which the cycle read the scan: on the same
            // clock as the states' `host_time_ns`, so a subscriber can place
            // the scan at the base pose of its time (in lockstep that clock
            // is the simulated one, not the host's).
            self.push(&self.scans, (now_ns, d.clone()));
        }
        if now_ns < self.next_state_ns.load(Ordering::Relaxed) {
            return;
        }
        // Due on the period's grid; a late cycle takes the next slot.
        let next = (now_ns / self.period_ns + 1) * self.period_ns;
        self.next_state_ns.store(next, Ordering::Relaxed);
        let p = c.pose();
        self.push(
            &self.states,
            RobotState {
                host_time_ns: now_ns,
                cycle,
                world_from_base: [p.x, p.y, p.theta],
                arm_joints: c.arm_joints().unwrap_or([f64::NAN; 6]),
                phase: phase_code(c.phase()),
                steps_done: c.steps_done() as u32,
            },
        );
    }

    /// Starts the telemetry thread: every queued state and LiDAR scan, to
    /// iceoryx2 (when `publish`) and the recorder.
    ///
    /// # Errors
    /// The node, services or publishers could not be created, or the
    /// thread not spawned.
    pub fn spawn(
        self: Arc<Self>,
        publish: bool,
        recorder: Option<RecorderTx>,
        stop: Arc<AtomicBool>,
    ) -> anyhow::Result<std::thread::JoinHandle<()>> {
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
        let h = std::thread::Builder::new()
            .name("rt-telemetry".into())
            .spawn(move || {
                let pubs = match publishers(publish) {
                    Ok(p) => {
                        let _ = ready_tx.send(Ok(()));
                        p
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(format!("{e:#}")));
                        return;
                    }
                };
                let mut rec = recorder;
                loop {
                    let stopping = stop.load(Ordering::Relaxed);
                    let mut idle = true;
                    while let Some(state) = self.states.pop() {
                        idle = false;
                        if let Some((_, sp, _)) = &pubs {
                            let _ = sp.send_copy(state);
                        }
                        if let Some(r) = &mut rec {
                            r.send(RecMsg::State(state));
                        }
                    }
                    while let Some((host_ns, raw)) = self.scans.pop() {
                        idle = false;
                        let Ok(scan) = LidarScan::decode(&raw) else {
                            continue;
                        };
                        let mut m = LidarScanMsg {
                            host_time_ns: host_ns,
                            stamp_ns: scan.stamp_ns,
                            seq: scan.seq,
                            count: u32::from(scan.count),
                            angle_min: scan.angle_min,
                            angle_increment: scan.angle_increment,
                            range_max: scan.range_max,
                            ..LidarScanMsg::default()
                        };
                        let n = m.ranges_mm.len().min(scan.ranges_mm.len());
                        m.ranges_mm[..n].copy_from_slice(&scan.ranges_mm[..n]);
                        if let Some((_, _, lp)) = &pubs {
                            let _ = lp.send_copy(m);
                        }
                        if let Some(r) = &mut rec {
                            r.send(RecMsg::Lidar(Box::new(m)));
                        }
                    }
                    if stopping {
                        // Drained after the stop: the run's last states are out.
                        break;
                    }
                    if idle {
                        std::thread::sleep(Duration::from_millis(2));
                    }
                }
            })?;
        match ready_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(())) => Ok(h),
            Ok(Err(e)) => anyhow::bail!("telemetry publishers: {e}"),
            Err(_) => anyhow::bail!("telemetry publishers did not start"),
        }
    }
}

type Pubs = (
    iceoryx2::node::Node<Ipc>,
    Publisher<Ipc, RobotState, ()>,
    Publisher<Ipc, LidarScanMsg, ()>,
);

fn publishers(publish: bool) -> anyhow::Result<Option<Pubs>> {
    if !publish {
        return Ok(None);
    }
    let node = ipc::node("rt-control-telemetry")?;
    let sp = ipc::state_service(&node)?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("state publisher: {e}"))?;
    let lp = ipc::lidar_service(&node)?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("lidar publisher: {e}"))?;
    Ok(Some((node, sp, lp)))
}

/// The project's mission event for a controller event, if it is one.
pub fn mission_event(e: &Event, host_time_ns: u64) -> Option<MissionEvent> {
    let (kind, value) = match *e {
        Event::StepStarted(i) => (event_kind::STEP_STARTED, i),
        Event::StepDone(i) => (event_kind::STEP_DONE, i),
        Event::Milestone("mission complete", v) => (event_kind::MISSION_COMPLETE, v),
        Event::FaultLatched(r) => (event_kind::FAULT, r.fault as u32),
        Event::StopComplete(_) => (event_kind::STOPPED, 0),
        _ => return None,
    };
    Some(MissionEvent {
        host_time_ns,
        kind,
        value,
    })
}

/// Where the logger thread sends mission events: iceoryx2 and the
/// recorder (the frames' step tag is set by the cycle, [`crate::sensors::frame_tags`]).
#[derive(Debug)]
pub struct EventSink {
    publisher: Option<(iceoryx2::node::Node<Ipc>, Publisher<Ipc, MissionEvent, ()>)>,
    recorder: Option<RecorderTx>,
    /// Events published.
    pub published: u64,
}

impl EventSink {
    /// Creates the sink (on the thread that will use it: iceoryx2 ports
    /// stay on their thread).
    ///
    /// # Errors
    /// The node, service or publisher could not be created.
    pub fn new(publish: bool, recorder: Option<RecorderTx>) -> anyhow::Result<Self> {
        let publisher = if publish {
            let node = ipc::node("rt-control-events")?;
            let p = ipc::events_service(&node)?
                .publisher_builder()
                .create()
                .map_err(|e| anyhow::anyhow!("events publisher: {e}"))?;
            Some((node, p))
        } else {
            None
        };
        Ok(Self {
            publisher,
            recorder,
            published: 0,
        })
    }

    /// Handles one controller event.
    pub fn handle(&mut self, e: &Event, host_time_ns: u64) {
        let Some(m) = mission_event(e, host_time_ns) else {
            return;
        };
        if let Some((_, p)) = &self.publisher
            && p.send_copy(m).is_ok()
        {
            self.published += 1;
        }
        if let Some(r) = &mut self.recorder {
            r.send(RecMsg::Event(m));
        }
    }
}
