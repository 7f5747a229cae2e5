//! Operator commands (pause, resume, abort, status) from processing's
//! operator page, served over iceoryx2 request-response
//! ([`mobiscan_shared::command`]).
//!
//! A non-real-time thread ([`CommandServer`]) owns the iceoryx2 server
//! port. It checks each request against the newest snapshot the cycle
//! published, answers at once (accepted or refused with a reason, plus the
//! phase and progress), and hands accepted commands to the cycle through
//! [`CommandLink`]: a fixed-capacity lock-free queue created at start-up
//! and a set of atomics. The cycle never waits on this thread: it drains
//! the queue into its command list and stores the snapshot, without
//! allocating.
//!
//! ```
//! use mobiscan_rt_control::controller::Command;
//! use mobiscan_rt_control::command_server::CommandLink;
//! use mobiscan_shared::command::{CommandKind, OperatorRequest, phase};
//! let link = CommandLink::new();
//! // Before the mission runs, a pause is refused and nothing reaches the cycle.
//! let answer = link.handle(&OperatorRequest::new(CommandKind::Pause, 1));
//! assert!(!answer.is_accepted());
//! assert_eq!(link.take(), None);
//! // While running it is accepted and queued for the next cycle.
//! link.store_phase_for_test(phase::RUNNING);
//! let answer = link.handle(&OperatorRequest::new(CommandKind::Pause, 2));
//! assert!(answer.is_accepted(), "{}", answer.reason());
//! assert_eq!(link.take(), Some(Command::Pause));
//! ```

use crate::controller::{Command, Controller, Phase};
use mobiscan_shared::command::{CommandKind, OperatorRequest, OperatorResponse, pause, phase};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

/// Commands waiting for the cycle (a few are plenty: the cycle drains them
/// every period).
const QUEUE: usize = 8;

/// The hand-over between the operator thread and the control cycle.
#[derive(Debug)]
pub struct CommandLink {
    queue: crossbeam::queue::ArrayQueue<Command>,
    phase: AtomicU32,
    pause: AtomicU32,
    steps_done: AtomicU32,
    steps_total: AtomicU32,
    faults: AtomicU32,
    cycles: AtomicU64,
    overruns: AtomicU64,
    now_ns: AtomicU64,
    /// Mission clock: time running, and of it time paused (ns). Written by
    /// the cycle only (single writer), read by the operator thread.
    mission_ns: AtomicU64,
    paused_ns: AtomicU64,
    pose: [AtomicU64; 3],
}

impl Default for CommandLink {
    fn default() -> Self {
        Self::new()
    }
}

/// `Phase` as its wire code (the same codes as `RobotState::phase`).
pub fn phase_code(p: Phase) -> u32 {
    match p {
        Phase::BusBringup => phase::BUS_BRINGUP,
        Phase::Enabling => phase::ENABLING,
        Phase::Running => phase::RUNNING,
        Phase::Done => phase::DONE,
        Phase::Stopping => phase::STOPPING,
        Phase::Stopped => phase::STOPPED,
    }
}

impl CommandLink {
    /// An empty link (phase bring-up, nothing queued).
    pub fn new() -> Self {
        Self {
            queue: crossbeam::queue::ArrayQueue::new(QUEUE),
            phase: AtomicU32::new(phase::BUS_BRINGUP),
            pause: AtomicU32::new(pause::NONE),
            steps_done: AtomicU32::new(0),
            steps_total: AtomicU32::new(0),
            faults: AtomicU32::new(0),
            cycles: AtomicU64::new(0),
            overruns: AtomicU64::new(0),
            now_ns: AtomicU64::new(0),
            mission_ns: AtomicU64::new(0),
            paused_ns: AtomicU64::new(0),
            pose: [AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0)],
        }
    }

    /// The next command for the cycle (lock-free, never blocks).
    pub fn take(&self) -> Option<Command> {
        self.queue.pop()
    }

    /// Stores the cycle's state (called by the executive after every
    /// cycle; atomics only, no allocation).
    pub fn publish(&self, cycles: u64, now_ns: u64, overruns: u64, c: &Controller) {
        let code = phase_code(c.phase());
        let p = c.pose();
        self.pose[0].store(p.x.to_bits(), Ordering::Relaxed);
        self.pose[1].store(p.y.to_bits(), Ordering::Relaxed);
        self.pose[2].store(p.theta.to_bits(), Ordering::Relaxed);
        let pause_code = pause_code(code, c.pause_requested(), c.held());
        self.tick_clock(now_ns, code, pause_code);
        self.pause.store(pause_code, Ordering::Relaxed);
        self.steps_done
            .store(c.steps_done() as u32, Ordering::Relaxed);
        self.steps_total
            .store(c.steps_total() as u32, Ordering::Relaxed);
        self.faults
            .store(c.report().latched().count() as u32, Ordering::Relaxed);
        self.cycles.store(cycles, Ordering::Relaxed);
        self.overruns.store(overruns, Ordering::Relaxed);
        // The phase last: a reader that sees it sees the rest of the cycle.
        self.phase.store(code, Ordering::Release);
    }

    /// Advances the mission clock to `now_ns`: the time since the previous
    /// cycle counts only while running (the clock stops at done or stopped),
    /// and also as paused while `pause_code` is not [`pause::NONE`], so the
    /// estimate of the time remaining does not grow while the robot holds.
    /// Single writer (the cycle), atomics only.
    pub fn tick_clock(&self, now_ns: u64, phase_code: u32, pause_code: u32) {
        let previous = self.now_ns.swap(now_ns, Ordering::Relaxed);
        if phase_code != phase::RUNNING || previous == 0 {
            return;
        }
        let dt = now_ns.saturating_sub(previous);
        self.mission_ns.fetch_add(dt, Ordering::Relaxed);
        if pause_code != pause::NONE {
            self.paused_ns.fetch_add(dt, Ordering::Relaxed);
        }
    }

    /// Sets the phase as the cycle would (for examples and tests without a
    /// controller).
    pub fn store_phase_for_test(&self, code: u32) {
        self.phase.store(code, Ordering::Release);
    }

    /// The newest snapshot as a response skeleton (accepted = 0, no reason).
    pub fn snapshot(&self, seq: u64) -> OperatorResponse {
        let code = self.phase.load(Ordering::Acquire);
        OperatorResponse {
            seq,
            cycles: self.cycles.load(Ordering::Relaxed),
            overruns: self.overruns.load(Ordering::Relaxed),
            mission_s: self.mission_ns.load(Ordering::Relaxed) as f64 * 1e-9,
            paused_s: self.paused_ns.load(Ordering::Relaxed) as f64 * 1e-9,
            world_from_base: [0, 1, 2]
                .map(|i| f64::from_bits(self.pose[i].load(Ordering::Relaxed))),
            phase: code,
            pause: self.pause.load(Ordering::Relaxed),
            steps_done: self.steps_done.load(Ordering::Relaxed),
            steps_total: self.steps_total.load(Ordering::Relaxed),
            faults: self.faults.load(Ordering::Relaxed),
            ..OperatorResponse::default()
        }
    }

    /// Checks `request` against the newest snapshot, queues an accepted
    /// command for the cycle, and returns the answer.
    pub fn handle(&self, request: &OperatorRequest) -> OperatorResponse {
        let mut answer = self.snapshot(request.seq);
        let Some(kind) = request.kind() else {
            answer.set_reason(&format!(
                "unknown command code {} (status, pause, resume, abort)",
                request.kind
            ));
            return answer;
        };
        let decision = decide(kind, answer.phase, answer.pause);
        match decision {
            Ok(None) => {
                answer.accepted = 1;
                if answer.is_faulted() {
                    answer.set_reason(&format!("faulted: {} latched", answer.faults));
                } else {
                    answer.set_reason("status");
                }
            }
            Ok(Some((command, note))) => {
                if self.queue.push(command).is_ok() {
                    answer.accepted = 1;
                    answer.set_reason(note);
                } else {
                    answer.set_reason("command queue full: try again");
                }
            }
            Err(reason) => answer.set_reason(&reason),
        }
        answer
    }
}

/// The pause state to report. Only a running mission is paused: after a
/// fault (or an abort) the controller still remembers the pause request, but
/// the robot is stopping or stopped for another reason, and reporting `held`
/// then would hide the fault.
pub fn pause_code(phase_code: u32, requested: bool, held: bool) -> u32 {
    if phase_code != phase::RUNNING || !requested {
        pause::NONE
    } else if held {
        pause::HELD
    } else {
        pause::STOPPING
    }
}

/// What `kind` does in `phase_code`/`pause_code`: nothing (status), a
/// command for the cycle with a note, or a refusal with the reason.
fn decide(
    kind: CommandKind,
    phase_code: u32,
    pause_code: u32,
) -> Result<Option<(Command, &'static str)>, String> {
    let running = phase_code == phase::RUNNING;
    let not_running = || format!("no mission is running (phase {})", phase::name(phase_code));
    match kind {
        CommandKind::Status => Ok(None),
        CommandKind::Pause if !running => Err(not_running()),
        CommandKind::Pause if pause_code != pause::NONE => Err("already paused".into()),
        CommandKind::Pause => Ok(Some((
            Command::Pause,
            "pausing: controlled stop, then hold",
        ))),
        CommandKind::Resume if !running => Err(not_running()),
        CommandKind::Resume if pause_code == pause::NONE => Err("not paused".into()),
        CommandKind::Resume => Ok(Some((Command::Resume, "resuming"))),
        CommandKind::Abort if running || phase_code == phase::ENABLING => Ok(Some((
            Command::Abort,
            "aborting: controlled stop, mission ends",
        ))),
        CommandKind::Abort => Err(not_running()),
    }
}

/// Why the operator server could not start.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    /// The iceoryx2 node, service or server port could not be opened.
    #[error("operator command service {service}: {msg}")]
    Service {
        /// The service name.
        service: String,
        /// The cause.
        msg: String,
    },
    /// The thread could not be spawned.
    #[error("operator thread: {0}")]
    Thread(#[from] std::io::Error),
}

/// The thread that serves the command service; stops and joins on drop.
#[derive(Debug)]
pub struct CommandServer {
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl CommandServer {
    /// Opens the command service `service` (normally
    /// [`mobiscan_shared::command::service_name`]) and serves it for `link`
    /// on its own thread.
    ///
    /// # Errors
    /// [`SpawnError`] when the service or the thread cannot be created.
    pub fn spawn(link: Arc<CommandLink>, service: &str) -> Result<Self, SpawnError> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
        let name = service.to_string();
        let stop_flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("rt-operator".into())
            .spawn(move || serve(&link, &name, &stop_flag, &ready_tx))?;
        let service_error = |msg: String| SpawnError::Service {
            service: service.to_string(),
            msg,
        };
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                stop,
                handle: Some(handle),
            }),
            Ok(Err(msg)) => {
                let _ = handle.join();
                Err(service_error(msg))
            }
            Err(_) => {
                let _ = handle.join();
                Err(service_error("the thread ended before it was ready".into()))
            }
        }
    }
}

impl Drop for CommandServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn serve(
    link: &CommandLink,
    name: &str,
    stop: &AtomicBool,
    ready: &std::sync::mpsc::SyncSender<Result<(), String>>,
) {
    let opened = mobiscan_shared::ipc::node("mobiscan-rt-operator")
        .map_err(|e| e.to_string())
        .and_then(|node| {
            let service = mobiscan_shared::command::command_service(&node, name)
                .map_err(|e| e.to_string())?;
            let server = service
                .server_builder()
                .create()
                .map_err(|e| format!("server port: {e}"))?;
            Ok((node, service, server))
        });
    let (_node, _service, server) = match opened {
        Ok(parts) => {
            let _ = ready.send(Ok(()));
            parts
        }
        Err(msg) => {
            let _ = ready.send(Err(msg));
            return;
        }
    };
    let mut receive_errors = 0u64;
    while !stop.load(Ordering::Relaxed) {
        loop {
            match server.receive() {
                Ok(Some(request)) => {
                    let answer = link.handle(request.payload());
                    log_answer(request.payload(), &answer);
                    if let Err(e) = request.send_copy(answer) {
                        tracing::warn!("operator: cannot answer request {}: {e}", answer.seq);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    receive_errors += 1;
                    if receive_errors == 1 || receive_errors.is_power_of_two() {
                        tracing::warn!("operator: receive failed ({receive_errors} times): {e}");
                    }
                    break;
                }
            }
        }
        // Not a real-time thread: a short poll keeps the answer latency far
        // below a person's reaction time at no measurable cost.
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn log_answer(request: &OperatorRequest, answer: &OperatorResponse) {
    let kind = request.kind().map_or("unknown", CommandKind::name);
    if kind == "status" {
        return;
    }
    if answer.is_accepted() {
        tracing::info!("operator {kind} (#{}): {}", request.seq, answer.reason());
    } else {
        tracing::warn!(
            "operator {kind} (#{}) refused: {}",
            request.seq,
            answer.reason()
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decisions_per_phase() {
        use CommandKind::*;
        for p in [
            phase::BUS_BRINGUP,
            phase::DONE,
            phase::STOPPING,
            phase::STOPPED,
        ] {
            for k in [Pause, Resume, Abort] {
                let e = decide(k, p, pause::NONE).unwrap_err();
                assert!(e.contains("no mission is running"), "{k:?} {p}: {e}");
            }
            assert_eq!(decide(Status, p, pause::NONE), Ok(None));
        }
        let running = phase::RUNNING;
        assert_eq!(
            decide(Pause, running, pause::NONE).unwrap().unwrap().0,
            Command::Pause
        );
        assert!(decide(Pause, running, pause::HELD).is_err());
        assert!(decide(Resume, running, pause::NONE).is_err());
        assert_eq!(
            decide(Resume, running, pause::STOPPING).unwrap().unwrap().0,
            Command::Resume
        );
        assert_eq!(
            decide(Abort, phase::ENABLING, pause::NONE)
                .unwrap()
                .unwrap()
                .0,
            Command::Abort
        );
        assert!(decide(Pause, phase::ENABLING, pause::NONE).is_err());
    }

    #[test]
    fn a_fault_while_held_is_reported_as_faulted_not_held() {
        assert_eq!(pause_code(phase::RUNNING, true, true), pause::HELD);
        assert_eq!(pause_code(phase::RUNNING, true, false), pause::STOPPING);
        assert_eq!(pause_code(phase::RUNNING, false, true), pause::NONE);
        // The fault stops the robot: the controller keeps the pause
        // request, the report must not say held.
        for p in [phase::STOPPING, phase::STOPPED, phase::DONE] {
            assert_eq!(pause_code(p, true, true), pause::NONE, "phase {p}");
        }
        let link = CommandLink::new();
        link.faults.store(2, Ordering::Relaxed);
        link.pause
            .store(pause_code(phase::STOPPED, true, true), Ordering::Relaxed);
        link.store_phase_for_test(phase::STOPPED);
        let a = link.handle(&OperatorRequest::new(CommandKind::Status, 1));
        assert!(a.is_faulted());
        assert_eq!(a.pause, pause::NONE);
        assert!(a.reason().starts_with("faulted"), "{}", a.reason());
    }

    #[test]
    fn the_mission_clock_leaves_paused_time_out_of_the_active_time() {
        let link = CommandLink::new();
        let s = 1_000_000_000u64;
        link.tick_clock(s, phase::ENABLING, pause::NONE);
        // 10 s running, 5 s held, 3 s stopping after resume is not paused.
        for t in 1..=10 {
            link.tick_clock(s + t * s, phase::RUNNING, pause::NONE);
        }
        for t in 11..=15 {
            link.tick_clock(s + t * s, phase::RUNNING, pause::HELD);
        }
        for t in 16..=18 {
            link.tick_clock(s + t * s, phase::RUNNING, pause::NONE);
        }
        // Done: the clock stops.
        link.tick_clock(s + 100 * s, phase::DONE, pause::NONE);
        let a = link.snapshot(1);
        assert!((a.mission_s - 18.0).abs() < 1e-9, "{}", a.mission_s);
        assert!((a.paused_s - 5.0).abs() < 1e-9, "{}", a.paused_s);
        assert!((a.active_s() - 13.0).abs() < 1e-9);
    }

    #[test]
    fn unknown_code_and_full_queue_are_refused() {
        let link = CommandLink::new();
        let bad = OperatorRequest {
            seq: 3,
            kind: 77,
            reserved: 0,
        };
        let a = link.handle(&bad);
        assert!(!a.is_accepted());
        assert!(
            a.reason().contains("unknown command code 77"),
            "{}",
            a.reason()
        );
        assert_eq!(a.seq, 3);
        link.store_phase_for_test(phase::RUNNING);
        for i in 0..QUEUE {
            // Abort stays acceptable while running, so it fills the queue.
            assert!(
                link.handle(&OperatorRequest::new(CommandKind::Abort, i as u64))
                    .is_accepted()
            );
        }
        let a = link.handle(&OperatorRequest::new(CommandKind::Abort, 99));
        assert!(!a.is_accepted());
        assert!(a.reason().contains("queue full"));
        assert_eq!(link.take(), Some(Command::Abort));
    }
}
