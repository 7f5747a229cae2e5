//! The bridge to rt-control: one thread owns the iceoryx2 client port
//! (ports stay on the thread that made them), forwards the page's commands
//! and polls rt-control's status into the live state.

use super::state::{CommandAck, LiveState};
use mobiscan_shared::command::{
    CommandKind, OperatorRequest, OperatorResponse, command_service, pause, phase,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

/// How long rt-control may take to answer one request.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(2);

/// A command for the bridge thread and where to send its answer.
#[derive(Debug)]
pub struct Job {
    /// What to send.
    pub kind: CommandKind,
    /// The answer (or why there is none).
    pub reply: SyncSender<Result<OperatorResponse, String>>,
}

/// The bridge thread; stops and joins on drop.
#[derive(Debug)]
pub struct Bridge {
    jobs: SyncSender<Job>,
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Bridge {
    /// Starts the bridge on `service`, polling status every `poll`.
    ///
    /// # Errors
    /// The iceoryx2 node, service or client could not be opened (message).
    pub fn spawn(service: &str, state: Arc<LiveState>, poll: Duration) -> Result<Self, String> {
        let (jobs, rx) = std::sync::mpsc::sync_channel::<Job>(8);
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
        let stop = Arc::new(AtomicBool::new(false));
        let stop_flag = stop.clone();
        let name = service.to_string();
        let handle = std::thread::Builder::new()
            .name("operator-cmd".into())
            .spawn(move || run(&name, &state, &rx, &stop_flag, poll, &ready_tx))
            .map_err(|e| format!("cannot start the command thread: {e}"))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                jobs,
                stop,
                handle: Some(handle),
            }),
            Ok(Err(e)) => {
                let _ = handle.join();
                Err(e)
            }
            Err(_) => {
                let _ = handle.join();
                Err("the command thread ended before it was ready".into())
            }
        }
    }

    /// Queues a command without waiting (`Err` when the queue is full).
    ///
    /// # Errors
    /// The job back when the bridge is busy or gone.
    pub fn submit(&self, job: Job) -> Result<(), Job> {
        self.jobs.try_send(job).map_err(|e| match e {
            std::sync::mpsc::TrySendError::Full(j)
            | std::sync::mpsc::TrySendError::Disconnected(j) => j,
        })
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn run(
    name: &str,
    state: &LiveState,
    jobs: &Receiver<Job>,
    stop: &AtomicBool,
    poll: Duration,
    ready: &SyncSender<Result<(), String>>,
) {
    let opened = mobiscan_shared::ipc::node("mobiscan-operator-page")
        .map_err(|e| e.to_string())
        .and_then(|node| {
            let service = command_service(&node, name).map_err(|e| e.to_string())?;
            let client = service
                .client_builder()
                .create()
                .map_err(|e| format!("command client port: {e}"))?;
            Ok((node, service, client))
        });
    let (_node, _service, client) = match opened {
        Ok(parts) => {
            let _ = ready.send(Ok(()));
            parts
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let mut seq = 0u64;
    let mut exchange = |kind: CommandKind| -> Result<OperatorResponse, String> {
        seq += 1;
        let pending = client
            .send_copy(OperatorRequest::new(kind, seq))
            .map_err(|e| format!("cannot send to rt-control: {e}"))?;
        let start = Instant::now();
        loop {
            match pending.receive() {
                Ok(Some(answer)) => return Ok(*answer.payload()),
                Ok(None) => {}
                Err(e) => return Err(format!("rt-control's answer was lost: {e}")),
            }
            if pending.number_of_server_connections() == 0 {
                return Err("rt-control is not running (no command server)".into());
            }
            if start.elapsed() > ANSWER_TIMEOUT {
                return Err(format!(
                    "rt-control did not answer within {ANSWER_TIMEOUT:?}"
                ));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    };
    let mut last_status: Option<Instant> = None;
    while !stop.load(Ordering::Relaxed) {
        match jobs.recv_timeout(poll.min(Duration::from_millis(100))) {
            Ok(job) => {
                let answer = exchange(job.kind);
                if let Ok(a) = &answer {
                    apply_status(state, a);
                }
                // The HTTP side may have given up already: nothing to do then.
                let _ = job.reply.try_send(answer);
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if last_status.is_none_or(|t| t.elapsed() >= poll) {
            last_status = Some(Instant::now());
            match exchange(CommandKind::Status) {
                Ok(a) => apply_status(state, &a),
                Err(e) => state.update(|s| {
                    s.mission.rt_connected = false;
                    s.mission.rt_message = e;
                }),
            }
        }
    }
}

/// Name of a [`pause`] code.
pub fn pause_name(code: u32) -> &'static str {
    match code {
        pause::NONE => "none",
        pause::STOPPING => "stopping",
        pause::HELD => "held",
        _ => "unknown",
    }
}

fn apply_status(state: &LiveState, a: &OperatorResponse) {
    state.update(|s| {
        s.mission.rt_connected = true;
        s.mission.rt_message.clear();
        s.mission.phase = phase::name(a.phase).to_string();
        s.mission.pause = pause_name(a.pause).to_string();
        s.mission.faulted = a.is_faulted();
        s.mission.steps_done = a.steps_done;
        s.mission.steps_total = a.steps_total;
        s.mission.elapsed_s = a.mission_s;
        s.mission.paused_s = a.paused_s;
        s.counters.cycles = a.cycles;
        s.counters.cycle_overruns = a.overruns;
        s.counters.faults = u64::from(a.faults);
        s.world_from_base = a.world_from_base;
    });
    state.refresh_stations();
}

/// The acknowledgement the page shows for `kind` answered by `a`.
pub fn ack(kind: CommandKind, a: &OperatorResponse) -> CommandAck {
    CommandAck {
        command: kind.name().to_string(),
        accepted: a.is_accepted(),
        message: a.reason().to_string(),
        phase: phase::name(a.phase).to_string(),
        seq: a.seq,
    }
}

/// A token bucket: `burst` commands at once, refilled at `per_second`.
#[derive(Debug)]
pub struct RateLimit {
    per_second: f64,
    burst: f64,
    bucket: Mutex<(f64, Instant)>,
}

impl RateLimit {
    /// A full bucket.
    pub fn new(per_second: f64, burst: u32) -> Self {
        let burst = f64::from(burst.max(1));
        Self {
            per_second: per_second.max(0.0),
            burst,
            bucket: Mutex::new((burst, Instant::now())),
        }
    }

    /// Takes one token if there is one.
    pub fn try_take(&self) -> bool {
        let mut b = self.bucket.lock().unwrap_or_else(PoisonError::into_inner);
        let now = Instant::now();
        let refill = now.duration_since(b.1).as_secs_f64() * self.per_second;
        b.0 = (b.0 + refill).min(self.burst);
        b.1 = now;
        if b.0 >= 1.0 {
            b.0 -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limit_allows_a_burst_then_refuses() {
        let r = RateLimit::new(0.0, 3);
        assert!(r.try_take() && r.try_take() && r.try_take());
        assert!(!r.try_take());
    }
}
