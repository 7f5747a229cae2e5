//! Time for the receiver threads, and the lockstep handshake that makes a
//! simulated run take the same decisions on any host.
//!
//! On the robot the receivers stamp datagrams with the host's
//! `CLOCK_MONOTONIC` and decide frames whenever they get to them
//! ([`ReceiveClock::Monotonic`]). In lockstep with the simulator
//! ([`ReceiveClock::Lockstep`]) the tracker and scanner streams are part of
//! the tick: the simulator sends every datagram due by the tick's time
//! before it answers, and the lockstep clock does not start the next cycle
//! until
//!
//! 1. the tracker thread has taken in every tracker datagram of the tick
//!    (each stamped with the tick's time: nothing depends on when the
//!    thread was scheduled),
//! 2. then the scanner thread has taken in every profile of the tick and
//!    made its one decision pass at the tick's time, with the whole tick's
//!    tracker samples in the history.
//!
//! So every frame is stamped from the same samples, decided at the same
//! instant and published in the same order in every run, however slow or
//! loaded the host is: the simulation then runs slower, never differently.
//!
//! ```
//! use mobiscan_rt_control::sensors::gate::{ReceiveClock, SensorGate};
//! use std::sync::Arc;
//! use std::time::Duration;
//! let gate = Arc::new(SensorGate::default());
//! gate.start(1_000, 5, 7);
//! let clock = ReceiveClock::Lockstep(gate.clone());
//! gate.begin_tick(3_000);
//! assert_eq!(clock.received_ns(), 3_000);
//! // The simulator sent one tracker datagram and no profile in this tick.
//! gate.tracker_taken();
//! let scanner = std::thread::spawn({
//!     let gate = gate.clone();
//!     move || loop {
//!         if let Some(t) = gate.scanner_pass_due() {
//!             gate.scanner_pass_done(t);
//!             return t;
//!         }
//!         std::thread::yield_now();
//!     }
//! });
//! gate.end_tick(3_000, 6, 7, Duration::from_secs(5)).unwrap();
//! assert_eq!(scanner.join().unwrap(), 3_000);
//! assert_eq!(clock.decision_ns(), 3_000);
//! ```

use crate::clock::Clock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

/// Where the receiver threads take their time from.
#[derive(Debug, Clone)]
pub enum ReceiveClock {
    /// The host's `CLOCK_MONOTONIC` (the robot, free-running simulations).
    Monotonic,
    /// The lockstep tick's simulated time.
    Lockstep(Arc<SensorGate>),
}

impl ReceiveClock {
    /// The receive time of a datagram taken in now.
    pub fn received_ns(&self) -> u64 {
        match self {
            Self::Monotonic => crate::clock::MonotonicClock.now(),
            Self::Lockstep(g) => g.delivery_ns.load(Ordering::Acquire),
        }
    }

    /// The time a held frame is decided at now.
    pub fn decision_ns(&self) -> u64 {
        match self {
            Self::Monotonic => crate::clock::MonotonicClock.now(),
            Self::Lockstep(g) => g.settled_ns.load(Ordering::Acquire),
        }
    }

    /// The gate, in lockstep.
    pub fn gate(&self) -> Option<&SensorGate> {
        match self {
            Self::Monotonic => None,
            Self::Lockstep(g) => Some(g),
        }
    }
}

/// The receivers did not take in a tick's datagrams in time.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "lockstep: the {stream} receiver took in {taken} of {expected} datagrams of the tick at {tick_ns} ns within {waited:?}"
)]
pub struct GateTimeout {
    /// `tracker` or `scanner`.
    pub stream: &'static str,
    /// Datagrams taken in since the run started.
    pub taken: u64,
    /// Datagrams the simulator sent since the run started.
    pub expected: u64,
    /// The tick.
    pub tick_ns: u64,
    /// How long the clock waited.
    pub waited: Duration,
}

/// The lockstep handshake between the clock and the receiver threads (all
/// counts since this controller's start; relaxed counters, acquire/release
/// on the times that publish them).
#[derive(Debug, Default)]
pub struct SensorGate {
    delivery_ns: AtomicU64,
    settled_ns: AtomicU64,
    tracker_base: AtomicU64,
    scanner_base: AtomicU64,
    tracker_taken: AtomicU64,
    scanner_taken: AtomicU64,
    scanner_expected: AtomicU64,
    scanner_decided_ns: AtomicU64,
    ticks: AtomicU64,
    scanner_thread: OnceLock<std::thread::Thread>,
}

impl SensorGate {
    /// The run starts at `now_ns`, after the simulator had sent this many
    /// tracker and scanner datagrams (to earlier runs).
    pub fn start(&self, now_ns: u64, tracker_sent: u64, scanner_sent: u64) {
        self.tracker_base.store(tracker_sent, Ordering::Relaxed);
        self.scanner_base.store(scanner_sent, Ordering::Relaxed);
        self.delivery_ns.store(now_ns, Ordering::Release);
        self.scanner_decided_ns.store(now_ns, Ordering::Release);
        self.settled_ns.store(now_ns, Ordering::Release);
    }

    /// Before the tick to `tick_ns` is sent: what arrives now arrives then.
    pub fn begin_tick(&self, tick_ns: u64) {
        self.delivery_ns.store(tick_ns, Ordering::Release);
    }

    /// After the simulator answered the tick to `tick_ns` with its totals:
    /// waits until the tracker thread has taken in its datagrams, releases
    /// the scanner thread's decision pass, and waits for it.
    ///
    /// # Errors
    /// A stream fell short within `timeout` (a datagram lost on loopback,
    /// or a receiver thread stuck).
    pub fn end_tick(
        &self,
        tick_ns: u64,
        tracker_sent: u64,
        scanner_sent: u64,
        timeout: Duration,
    ) -> Result<(), GateTimeout> {
        let start = Instant::now();
        let tracker_expected =
            tracker_sent.saturating_sub(self.tracker_base.load(Ordering::Relaxed));
        wait_until(start, timeout, || {
            self.tracker_taken.load(Ordering::Acquire) >= tracker_expected
        })
        .map_err(|waited| GateTimeout {
            stream: "tracker",
            taken: self.tracker_taken.load(Ordering::Relaxed),
            expected: tracker_expected,
            tick_ns,
            waited,
        })?;
        let scanner_expected =
            scanner_sent.saturating_sub(self.scanner_base.load(Ordering::Relaxed));
        self.scanner_expected
            .store(scanner_expected, Ordering::Relaxed);
        self.settled_ns.store(tick_ns, Ordering::Release);
        self.ticks.fetch_add(1, Ordering::Relaxed);
        if let Some(t) = self.scanner_thread.get() {
            t.unpark();
        }
        wait_until(start, timeout, || {
            self.scanner_decided_ns.load(Ordering::Acquire) >= tick_ns
        })
        .map_err(|waited| GateTimeout {
            stream: "scanner",
            taken: self.scanner_taken.load(Ordering::Relaxed),
            expected: scanner_expected,
            tick_ns,
            waited,
        })
    }

    /// Called on the scanner thread: [`Self::end_tick`] wakes it for its
    /// pass.
    pub fn register_scanner(&self) {
        let _ = self.scanner_thread.set(std::thread::current());
    }

    /// The tracker thread took in one datagram (after it is in the history).
    pub fn tracker_taken(&self) {
        self.tracker_taken.fetch_add(1, Ordering::Release);
    }

    /// The scanner thread took in one datagram.
    pub fn scanner_taken(&self) {
        self.scanner_taken.fetch_add(1, Ordering::Relaxed);
    }

    /// The tick time the scanner thread should make its decision pass at
    /// now: the settled tick, once every profile of it has been taken in.
    pub fn scanner_pass_due(&self) -> Option<u64> {
        let settled = self.settled_ns.load(Ordering::Acquire);
        let decided = self.scanner_decided_ns.load(Ordering::Relaxed);
        let complete = self.scanner_taken.load(Ordering::Relaxed)
            >= self.scanner_expected.load(Ordering::Relaxed);
        (settled > decided && complete).then_some(settled)
    }

    /// The scanner thread's pass at `tick_ns` is done (frames sent).
    pub fn scanner_pass_done(&self, tick_ns: u64) {
        self.scanner_decided_ns.store(tick_ns, Ordering::Release);
    }

    /// Ticks completed.
    pub fn ticks(&self) -> u64 {
        self.ticks.load(Ordering::Relaxed)
    }
}

/// Spins, then yields, then naps until `done` or the timeout (the
/// datagrams are already in the sockets' queues when the simulator
/// answers: the receivers usually need microseconds).
fn wait_until(start: Instant, timeout: Duration, done: impl Fn() -> bool) -> Result<(), Duration> {
    let mut spins = 0u32;
    loop {
        if done() {
            return Ok(());
        }
        let waited = start.elapsed();
        if waited > timeout {
            return Err(waited);
        }
        spins += 1;
        if spins < 64 {
            std::hint::spin_loop();
        } else if spins < 256 {
            std::thread::yield_now();
        } else {
            std::thread::sleep(Duration::from_micros(50));
        }
    }
}
