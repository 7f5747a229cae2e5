//! Lockstep with the simulator: a [`Clock`] whose `sleep_until` asks the
//! simulator to advance its world to the deadline (see
//! `mobiscan_shared::lockstep`), and an [`ArmLink`] wrapper that counts
//! bytes so that both ends see every pty byte of a tick before going on.
//! With the sensors on, the clock also holds the next cycle until the
//! tracker and scanner receivers have taken in the tick's datagrams and
//! decided its frames ([`crate::sensors::gate`]). The clock starts at the
//! simulator's time (a `Hello` at start-up), so one simulator serves
//! several runs in a row. Simulation only: here the read phase may wait
//! (bounded) for bytes the simulator has already written.
//!
//! ```no_run
//! use mobiscan_rt_control::lockstep::{LockstepClock, LockstepCounters};
//! use std::sync::Arc;
//! let counters = Arc::new(LockstepCounters::default());
//! let clock = LockstepClock::builder("/tmp/sim/lockstep-rt.sock", "/tmp/sim/lockstep-sim.sock", counters).create().unwrap();
//! ```

use crate::arm::{ArmLink, LinkError};
use crate::clock::{Clock, SleepError};
use crate::sensors::gate::SensorGate;
use mobiscan_shared::lockstep::{LEN, LockstepMsg};
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Byte counters shared by the clock and the link wrapper.
#[derive(Debug, Default)]
pub struct LockstepCounters {
    host_tx: AtomicU64,
    sim_tx: AtomicU64,
}

/// Builder for [`LockstepClock`].
#[derive(Debug)]
pub struct LockstepClockBuilder {
    local: PathBuf,
    peer: PathBuf,
    counters: Arc<LockstepCounters>,
    timeout: Duration,
    sensors: Option<Arc<SensorGate>>,
    paced: bool,
}

/// How long a tick may wait for the receivers (longer than the frames
/// publisher's lockstep backpressure wait).
pub const SENSOR_TICK_TIMEOUT: Duration = Duration::from_secs(60);

impl LockstepClockBuilder {
    /// How long to wait for the simulator per tick (default 10 s).
    pub fn timeout(mut self, t: Duration) -> Self {
        self.timeout = t;
        self
    }

    /// Simulated time runs no faster than the wall clock (it still runs
    /// slower when the host stalls). For a person or a browser watching
    /// the mission live; what the mission computes is the same either way,
    /// only operator commands land at other simulated instants.
    pub fn paced(mut self, paced: bool) -> Self {
        self.paced = paced;
        self
    }

    /// Ticks also wait for the sensor receivers behind `gate`.
    pub fn sensors(mut self, gate: Arc<SensorGate>) -> Self {
        self.sensors = Some(gate);
        self
    }

    /// Binds the local socket and asks the simulator for its time.
    ///
    /// # Errors
    /// Socket errors, or no answer from the simulator within the timeout.
    pub fn create(self) -> Result<LockstepClock, SleepError> {
        let io = |e: std::io::Error| SleepError::Lockstep(e.to_string());
        if self.local.exists() {
            std::fs::remove_file(&self.local).map_err(io)?;
        }
        let sock = UnixDatagram::bind(&self.local).map_err(io)?;
        sock.set_read_timeout(Some(Duration::from_millis(100)))
            .map_err(io)?;
        let mut clock = LockstepClock {
            sock,
            local: self.local,
            peer: self.peer,
            counters: self.counters,
            now: 0,
            cycle: 0,
            timeout: self.timeout,
            sensors: self.sensors,
            pace: None,
        };
        let LockstepMsg::Now {
            now_ns,
            tracker_sent,
            scanner_sent,
            ..
        } = clock.exchange(&LockstepMsg::Hello, |m| {
            matches!(m, LockstepMsg::Now { .. })
        })?
        else {
            return Err(SleepError::Lockstep("no time from the simulator".into()));
        };
        clock.now = now_ns;
        if self.paced {
            clock.pace = Some((Instant::now(), now_ns));
        }
        if let Some(g) = &clock.sensors {
            g.start(now_ns, tracker_sent, scanner_sent);
        }
        Ok(clock)
    }
}

/// The lockstep clock (starts at 0 ns).
#[derive(Debug)]
pub struct LockstepClock {
    sock: UnixDatagram,
    local: PathBuf,
    peer: PathBuf,
    counters: Arc<LockstepCounters>,
    now: u64,
    cycle: u64,
    timeout: Duration,
    sensors: Option<Arc<SensorGate>>,
    /// With pacing: the wall-clock instant and simulated time of the start.
    pace: Option<(Instant, u64)>,
}

impl LockstepClock {
    /// Starts a builder.
    pub fn builder(
        local: impl Into<PathBuf>,
        peer: impl Into<PathBuf>,
        counters: Arc<LockstepCounters>,
    ) -> LockstepClockBuilder {
        LockstepClockBuilder {
            local: local.into(),
            peer: peer.into(),
            counters,
            timeout: Duration::from_secs(10),
            sensors: None,
            paced: false,
        }
    }

    /// Sends `msg` (retrying while the simulator's socket is not there
    /// yet) and waits for the answer `want` accepts.
    fn exchange(
        &self,
        msg: &LockstepMsg,
        want: impl Fn(&LockstepMsg) -> bool,
    ) -> Result<LockstepMsg, SleepError> {
        let start = Instant::now();
        loop {
            match self.sock.send_to(&msg.encode(), &self.peer) {
                Ok(_) => break,
                Err(_) if start.elapsed() < self.timeout => {
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(e) => return Err(SleepError::Lockstep(format!("cannot reach simulator: {e}"))),
            }
        }
        let mut buf = [0u8; LEN + 1];
        loop {
            if start.elapsed() > self.timeout {
                return Err(SleepError::Lockstep(format!(
                    "no answer to {msg:?} within {:?}",
                    self.timeout
                )));
            }
            match self.sock.recv(&mut buf) {
                Ok(n) => {
                    if let Some(m) = LockstepMsg::decode(&buf[..n])
                        && want(&m)
                    {
                        return Ok(m);
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(e) => return Err(SleepError::Lockstep(e.to_string())),
            }
        }
    }

    /// Tells the simulator the run is over.
    pub fn quit(&self) {
        let _ = self.sock.send_to(&LockstepMsg::Quit.encode(), &self.peer);
    }
}

impl Drop for LockstepClock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.local);
    }
}

impl Clock for LockstepClock {
    fn now(&self) -> u64 {
        self.now
    }

    fn sleep_until(&mut self, deadline_ns: u64) -> Result<(), SleepError> {
        let target = deadline_ns.max(self.now);
        if let Some((wall_start, sim_start)) = self.pace {
            let due = wall_start + Duration::from_nanos(target.saturating_sub(sim_start));
            if let Some(ahead) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(ahead);
            }
        }
        let tick = LockstepMsg::Tick {
            cycle: self.cycle,
            now_ns: target,
            host_arm_tx: self.counters.host_tx.load(Ordering::Relaxed),
        };
        if let Some(g) = &self.sensors {
            g.begin_tick(target);
        }
        let cycle = self.cycle;
        let done = self.exchange(
            &tick,
            |m| matches!(m, LockstepMsg::TickDone { cycle: c, .. } if *c == cycle),
        )?;
        if let LockstepMsg::TickDone {
            sim_arm_tx,
            tracker_sent,
            scanner_sent,
            ..
        } = done
        {
            self.counters.sim_tx.store(sim_arm_tx, Ordering::Relaxed);
            if let Some(g) = &self.sensors {
                g.end_tick(target, tracker_sent, scanner_sent, SENSOR_TICK_TIMEOUT)
                    .map_err(|e| SleepError::Lockstep(e.to_string()))?;
            }
        }
        self.cycle += 1;
        self.now = target;
        Ok(())
    }
}

/// Counts arm bytes; reads wait (bounded) for bytes the simulator reported.
#[derive(Debug)]
pub struct LockstepLink<L> {
    inner: L,
    counters: Arc<LockstepCounters>,
    rx_total: u64,
    wait: Duration,
}

impl<L: ArmLink> LockstepLink<L> {
    /// Wraps a link.
    pub fn new(inner: L, counters: Arc<LockstepCounters>) -> Self {
        Self {
            inner,
            counters,
            rx_total: 0,
            wait: Duration::from_secs(2),
        }
    }
}

impl<L: ArmLink> ArmLink for LockstepLink<L> {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, LinkError> {
        let start = Instant::now();
        loop {
            let n = self.inner.read(buf)?;
            self.rx_total += n as u64;
            if n > 0
                || self.rx_total >= self.counters.sim_tx.load(Ordering::Relaxed)
                || start.elapsed() > self.wait
            {
                return Ok(n);
            }
            std::thread::sleep(Duration::from_micros(50));
        }
    }

    fn write(&mut self, bytes: &[u8]) -> Result<usize, LinkError> {
        let n = self.inner.write(bytes)?;
        self.counters.host_tx.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}
