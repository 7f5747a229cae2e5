//! Injected clocks: all control logic reads time from a [`Clock`], so a run
//! on a [`SimClock`] (or the lockstep clock) is deterministic.
//!
//! ```
//! use mobiscan_rt_control::clock::{Clock, SimClock};
//! let mut clock = SimClock::new(0);
//! clock.sleep_until(2_000_000).unwrap();
//! assert_eq!(clock.now(), 2_000_000);
//! ```

/// Why a clock could not sleep.
#[derive(Debug, thiserror::Error)]
pub enum SleepError {
    /// `clock_nanosleep` failed with this errno.
    #[error("clock_nanosleep failed: errno {0}")]
    Os(i32),
    /// The lockstep peer did not answer.
    #[error("lockstep peer: {0}")]
    Lockstep(String),
}

/// A monotonic time source that can sleep to an absolute deadline.
pub trait Clock {
    /// Current time, ns since an arbitrary epoch.
    fn now(&self) -> u64;
    /// Sleeps until `deadline_ns` (returns at once if it has passed).
    ///
    /// # Errors
    /// [`SleepError`].
    fn sleep_until(&mut self, deadline_ns: u64) -> Result<(), SleepError>;
}

/// `CLOCK_MONOTONIC`, sleeping with `clock_nanosleep(TIMER_ABSTIME)`.
#[derive(Debug, Default, Clone, Copy)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now(&self) -> u64 {
        mobiscan_shared::clock::monotonic_ns()
    }

    fn sleep_until(&mut self, deadline_ns: u64) -> Result<(), SleepError> {
        let ts = libc::timespec {
            tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: `ts` is a valid timespec; the remainder pointer may be
            // null with TIMER_ABSTIME.
            let rc = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            match rc {
                0 => return Ok(()),
                libc::EINTR => continue,
                e => return Err(SleepError::Os(e)),
            }
        }
    }
}

/// A simulated clock: `sleep_until` jumps to the deadline.
#[derive(Debug, Clone, Copy)]
pub struct SimClock {
    now: u64,
}

impl SimClock {
    /// Starts at `now` ns.
    pub fn new(now: u64) -> Self {
        Self { now }
    }

    /// Moves time forward by `dt` ns (e.g. to simulate a late cycle).
    pub fn advance(&mut self, dt: u64) {
        self.now += dt;
    }
}

impl Clock for SimClock {
    fn now(&self) -> u64 {
        self.now
    }

    fn sleep_until(&mut self, deadline_ns: u64) -> Result<(), SleepError> {
        self.now = self.now.max(deadline_ns);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_sleeps_to_absolute_deadline() {
        let mut c = MonotonicClock;
        let t0 = c.now();
        c.sleep_until(t0 + 1_000_000).unwrap();
        assert!(c.now() >= t0 + 1_000_000);
        // A past deadline returns at once.
        c.sleep_until(t0).unwrap();
    }

    #[test]
    fn sim_clock_never_goes_back() {
        let mut c = SimClock::new(10);
        c.sleep_until(5).unwrap();
        assert_eq!(c.now(), 10);
        c.advance(5);
        assert_eq!(c.now(), 15);
    }
}
