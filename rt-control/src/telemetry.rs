//! Robot state, LiDAR scans and mission events leave the process here:
//! published over iceoryx2 and recorded, from threads other than the
//! control cycle.
//!
//! The cycle hands its state to [`Telemetry::update`], which only
//! `try_lock`s a preallocated snapshot (never waits: if the telemetry
//! thread holds the lock, that cycle's update is skipped) and copies the
//! newest LiDAR datagram into a fixed buffer: no allocation, no blocking.
//! The telemetry thread ([`Telemetry::spawn`]) publishes `RobotState` at
//! `pipeline.state_rate_hz` and every new LiDAR scan as `LidarScanMsg`.
//! Mission events come from the logger thread through [`EventSink`].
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
use crate::sensors::SensorCounters;
use iceoryx2::port::publisher::Publisher;
use mobiscan_shared::frame::{LidarScanMsg, MissionEvent, NO_STEP, RobotState, event_kind};
use mobiscan_shared::ipc::{self, Ipc};
use mobiscan_shared::lidar::LidarScan;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Debug, Default)]
struct Snapshot {
    state: RobotState,
    state_seq: u64,
    lidar: LidarBuf,
    lidar_seq: u64,
    /// The cycle time at which the cycle read `lidar`: on the same clock
    /// as `state.host_time_ns`, so a subscriber can place the scan at the
    /// base pose of its time (in lockstep that clock is the simulated one,
    /// not the host's).
    lidar_host_ns: u64,
}

/// The hand-over point between the cycle and the telemetry thread.
#[derive(Debug, Default)]
pub struct Telemetry {
    slot: Mutex<Snapshot>,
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
    /// Called by the cycle after its update: never blocks, never allocates.
    pub fn update(&self, cycle: u64, now_ns: u64, c: &Controller, lidar: &[LidarBuf]) {
        let Ok(mut s) = self.slot.try_lock() else {
            return;
        };
        let p = c.pose();
        s.state = RobotState {
            host_time_ns: now_ns,
            cycle,
            world_from_base: [p.x, p.y, p.theta],
            arm_joints: c.arm_joints().unwrap_or([f64::NAN; 6]),
            phase: phase_code(c.phase()),
            steps_done: c.steps_done() as u32,
        };
        s.state_seq += 1;
        if let Some(d) = lidar.iter().rev().find(|d| !d.is_empty()) {
            s.lidar.clear();
            let _ = s.lidar.extend_from_slice(d);
            s.lidar_seq += 1;
            s.lidar_host_ns = now_ns;
        }
    }

    /// Starts the telemetry thread: state at `rate_hz`, each new LiDAR
    /// scan, to iceoryx2 (when `publish`) and the recorder.
    ///
    /// # Errors
    /// The node, services or publishers could not be created, or the
    /// thread not spawned.
    pub fn spawn(
        self: Arc<Self>,
        rate_hz: f64,
        publish: bool,
        recorder: Option<RecorderTx>,
        stop: Arc<AtomicBool>,
    ) -> anyhow::Result<std::thread::JoinHandle<()>> {
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
        let period = Duration::from_secs_f64(1.0 / rate_hz.clamp(0.1, 1000.0));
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
                let (mut state_seen, mut lidar_seen) = (0u64, 0u64);
                let mut lidar = LidarBuf::new();
                let mut lidar_host_ns = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(period);
                    let (state, new_state, new_lidar) = match self.slot.lock() {
                        Ok(s) => {
                            let new_lidar = s.lidar_seq != lidar_seen;
                            if new_lidar {
                                lidar.clear();
                                let _ = lidar.extend_from_slice(&s.lidar);
                                lidar_seen = s.lidar_seq;
                                lidar_host_ns = s.lidar_host_ns;
                            }
                            let new_state = s.state_seq != state_seen;
                            state_seen = s.state_seq;
                            (s.state, new_state, new_lidar)
                        }
                        Err(_) => break,
                    };
                    if new_state {
                        if let Some((_, sp, _)) = &pubs {
                            let _ = sp.send_copy(state);
                        }
                        if let Some(r) = &mut rec {
                            r.send(RecMsg::State(state));
                        }
                    }
                    if new_lidar && let Ok(scan) = LidarScan::decode(&lidar) {
                        let mut m = LidarScanMsg {
                            host_time_ns: lidar_host_ns,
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
        Event::StepStarted(i) => (event_kind::STEP_STARTED, u32::from(i)),
        Event::StepDone(i) => (event_kind::STEP_DONE, u32::from(i)),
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

/// Where the logger thread sends mission events: iceoryx2, the recorder,
/// and the step index frames are tagged with.
#[derive(Debug)]
pub struct EventSink {
    publisher: Option<(iceoryx2::node::Node<Ipc>, Publisher<Ipc, MissionEvent, ()>)>,
    recorder: Option<RecorderTx>,
    counters: Option<Arc<SensorCounters>>,
    /// Events published.
    pub published: u64,
}

impl EventSink {
    /// Creates the sink (on the thread that will use it: iceoryx2 ports
    /// stay on their thread).
    ///
    /// # Errors
    /// The node, service or publisher could not be created.
    pub fn new(
        publish: bool,
        recorder: Option<RecorderTx>,
        counters: Option<Arc<SensorCounters>>,
    ) -> anyhow::Result<Self> {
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
            counters,
            published: 0,
        })
    }

    /// Handles one controller event.
    pub fn handle(&mut self, e: &Event, host_time_ns: u64) {
        if let Some(c) = &self.counters {
            match *e {
                Event::StepStarted(i) => {
                    // A plan tags frames with the station (or switches the
                    // scanner off); plain steps tag them with the step.
                    let tag = c.plan_tags.get().map_or(u32::from(i), |tags| {
                        tags.get(usize::from(i)).copied().unwrap_or(NO_STEP)
                    });
                    c.step.store(tag, Ordering::Relaxed);
                }
                Event::StepDone(_) => c.step.store(NO_STEP, Ordering::Relaxed),
                // Before the event is published: no frame accepted from
                // now on belongs to the mission that is complete.
                Event::Milestone("mission complete", _) => {
                    c.mission_over.store(true, Ordering::Release);
                }
                _ => {}
            }
        }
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
