//! Online mapping of a device clock to the host clock.
//!
//! Every datagram gives a pair (device stamp `d`, host receive time `h`).
//! `h − d = offset(d) + latency`, with latency ≥ its fixed part and
//! otherwise positive noise, so the *minimum* of `h − d` over a window is
//! the best observation of `offset + fixed latency`. [`ClockMap`] keeps the
//! minima of the last windows, fits a line through them (offset and drift),
//! and maps `d ↦ d + offset(d) − fixed_latency`. Fixed capacity, no heap:
//! usable on a receiver thread of a real-time process.
//!
//! A device clock that jumps (stamps going backwards, or observations far
//! below the fitted minimum, or persistently far above it) resets the
//! estimate; until enough windows are seen again the map is not settled
//! and frames stamped with it must not be fused.
//!
//! ```
//! use mobiscan_shared::timesync::{ClockMap, ClockMapConfig, Observation};
//! let mut m = ClockMap::new(ClockMapConfig { window_ns: 100_000_000, ..ClockMapConfig::default() });
//! // Device clock 5 s behind the host, 20 ppm fast, 1 ms transport latency.
//! for i in 0..2000u64 {
//!     let host = 10_000_000_000 + i * 1_000_000;
//!     let device = ((host - 5_000_000_000) as f64 * (1.0 + 20e-6)) as u64;
//!     assert_ne!(m.observe(device, host + 1_000_000), Observation::ClockJump);
//! }
//! assert!(m.settled());
//! let d = ((12_000_000_000u64 - 5_000_000_000) as f64 * (1.0 + 20e-6)) as u64;
//! let h = m.to_host(d, 1_000_000).unwrap();
//! assert!((h as i64 - 12_000_000_000i64).abs() < 10_000, "{h}");
//! ```

/// Most windows kept for the fit.
pub const MAX_WINDOWS: usize = 64;

/// Settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockMapConfig {
    /// Length of one min-filter window, device ns.
    pub window_ns: u64,
    /// Windows used in the fit (≤ [`MAX_WINDOWS`]).
    pub windows: usize,
    /// Completed windows needed before the map is settled (≥ 1).
    pub min_windows: usize,
    /// An observation this far below the fitted minimum is a clock jump, ns.
    pub jump_below_ns: i64,
    /// Observations persistently this far above the fit are a clock jump, ns.
    pub jump_above_ns: i64,
    /// How many consecutive far-above observations make a jump.
    pub jump_above_count: u32,
}

impl Default for ClockMapConfig {
    fn default() -> Self {
        Self {
            window_ns: 250_000_000,
            windows: 32,
            // Two windows fix the drift badly (a start-up delay in one of
            // them tilts the line by milliseconds per second): four.
            min_windows: 4,
            jump_below_ns: 2_000_000,
            jump_above_ns: 50_000_000,
            jump_above_count: 20,
        }
    }
}

/// What an observation did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Observation {
    /// Taken into the estimate.
    Ok,
    /// The device clock jumped: the estimate was reset.
    ClockJump,
}

/// The online clock map.
#[derive(Debug, Clone)]
pub struct ClockMap {
    cfg: ClockMapConfig,
    win_start: Option<u64>,
    win_min: i64,
    win_min_dev: u64,
    // Completed windows: (device ns, min offset ns), ring.
    pts: [(u64, i64); MAX_WINDOWS],
    n: usize,
    head: usize,
    fit: Option<Fit>,
    last_dev: Option<u64>,
    above: u32,
    jumps: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Fit {
    ref_dev: u64,
    a: f64,
    b: f64,
}

impl Fit {
    fn offset(&self, d: u64) -> f64 {
        self.a + self.b * (d as f64 - self.ref_dev as f64)
    }
}

impl ClockMap {
    /// A map with no observations.
    pub fn new(cfg: ClockMapConfig) -> Self {
        let cfg = ClockMapConfig {
            windows: cfg.windows.clamp(1, MAX_WINDOWS),
            min_windows: cfg.min_windows.clamp(1, MAX_WINDOWS),
            window_ns: cfg.window_ns.max(1),
            ..cfg
        };
        Self {
            cfg,
            win_start: None,
            win_min: i64::MAX,
            win_min_dev: 0,
            pts: [(0, 0); MAX_WINDOWS],
            n: 0,
            head: 0,
            fit: None,
            last_dev: None,
            above: 0,
            jumps: 0,
        }
    }

    /// Clock jumps detected so far.
    pub fn jumps(&self) -> u64 {
        self.jumps
    }

    /// Whether enough windows were seen since start or the last jump.
    pub fn settled(&self) -> bool {
        self.n >= self.cfg.min_windows && self.fit.is_some()
    }

    /// Estimated drift of the device clock against the host (host ns per
    /// device ns − 1), when fitted.
    pub fn drift(&self) -> Option<f64> {
        self.fit.map(|f| f.b)
    }

    fn reset(&mut self) {
        self.win_start = None;
        self.win_min = i64::MAX;
        self.n = 0;
        self.head = 0;
        self.fit = None;
        self.above = 0;
        self.jumps += 1;
    }

    /// Takes one (device stamp, host receive time) pair.
    pub fn observe(&mut self, device_ns: u64, host_ns: u64) -> Observation {
        let off = host_ns as i64 - device_ns as i64;
        if self.last_dev.is_some_and(|l| device_ns < l) {
            self.reset();
            self.last_dev = Some(device_ns);
            self.start_window(device_ns, off);
            return Observation::ClockJump;
        }
        self.last_dev = Some(device_ns);
        if let Some(f) = self.fit {
            let r = off as f64 - f.offset(device_ns);
            // Before the map is settled a lower observation is just a
            // better minimum (start-up latencies are long), not a jump.
            if r < -(self.cfg.jump_below_ns as f64) && self.settled() {
                self.reset();
                self.start_window(device_ns, off);
                return Observation::ClockJump;
            }
            if r > self.cfg.jump_above_ns as f64 {
                self.above += 1;
                if self.above >= self.cfg.jump_above_count {
                    self.reset();
                    self.start_window(device_ns, off);
                    return Observation::ClockJump;
                }
                return Observation::Ok;
            }
            self.above = 0;
        }
        match self.win_start {
            None => self.start_window(device_ns, off),
            Some(s) if device_ns.saturating_sub(s) >= self.cfg.window_ns => {
                self.close_window();
                self.start_window(device_ns, off);
            }
            Some(_) => {
                if off < self.win_min {
                    self.win_min = off;
                    self.win_min_dev = device_ns;
                }
            }
        }
        if self.fit.is_none() {
            // Before the first window closes: a provisional map from the
            // running minimum (not settled).
            self.fit = Some(Fit {
                ref_dev: self.win_min_dev,
                a: self.win_min as f64,
                b: 0.0,
            });
        } else if self.n == 0
            && let Some(f) = &mut self.fit
        {
            f.a = f.a.min(self.win_min as f64);
        }
        Observation::Ok
    }

    fn start_window(&mut self, d: u64, off: i64) {
        self.win_start = Some(d);
        self.win_min = off;
        self.win_min_dev = d;
        if self.fit.is_none() {
            self.fit = Some(Fit {
                ref_dev: d,
                a: off as f64,
                b: 0.0,
            });
        }
    }

    fn close_window(&mut self) {
        let cap = self.cfg.windows;
        self.pts[self.head] = (self.win_min_dev, self.win_min);
        self.head = (self.head + 1) % cap;
        self.n = (self.n + 1).min(cap);
        self.refit();
    }

    fn refit(&mut self) {
        let cap = self.cfg.windows;
        let n = self.n;
        if n == 0 {
            return;
        }
        let newest = self.pts[(self.head + cap - 1) % cap];
        let ref_dev = newest.0;
        if n == 1 {
            self.fit = Some(Fit {
                ref_dev,
                a: newest.1 as f64,
                b: 0.0,
            });
            return;
        }
        let (mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..n {
            let (d, o) = self.pts[(self.head + cap - 1 - k) % cap];
            let x = d as f64 - ref_dev as f64;
            let y = (o - newest.1) as f64;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let nf = n as f64;
        let den = nf * sxx - sx * sx;
        let b = if den.abs() > 1e-9 {
            (nf * sxy - sx * sy) / den
        } else {
            0.0
        };
        let a = (sy - b * sx) / nf;
        // Minima sit on the lower envelope: shift the line down to the
        // lowest minimum so it stays a lower bound.
        let mut shift = 0.0f64;
        for k in 0..n {
            let (d, o) = self.pts[(self.head + cap - 1 - k) % cap];
            let x = d as f64 - ref_dev as f64;
            let r = (o - newest.1) as f64 - (a + b * x);
            shift = shift.min(r);
        }
        self.fit = Some(Fit {
            ref_dev,
            a: newest.1 as f64 + a + shift,
            b,
        });
    }

    /// Host time of a device stamp, minus the sender's known fixed latency
    /// (ns); `None` before any observation.
    pub fn to_host(&self, device_ns: u64, fixed_latency_ns: u64) -> Option<u64> {
        let f = self.fit?;
        let h = device_ns as f64 + f.offset(device_ns) - fixed_latency_ns as f64;
        (h.is_finite() && h >= 0.0).then_some(h as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jitter(i: u64) -> u64 {
        // Deterministic positive latency noise, 0..400 µs, 0 now and then.
        let x = i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
        if i.is_multiple_of(17) { 0 } else { x % 400_000 }
    }

    #[test]
    fn tracks_offset_and_drift_and_detects_jumps() {
        let mut m = ClockMap::new(ClockMapConfig::default());
        let dev = |h: u64, jump: i64| -> u64 {
            ((h as f64 - 3.0e9) * (1.0 - 50e-6)) as u64 + (jump as u64)
        };
        let lat = 2_000_000u64;
        for i in 0..10_000u64 {
            let h = 4_000_000_000 + i * 1_000_000;
            assert_eq!(m.observe(dev(h, 0), h + lat + jitter(i)), Observation::Ok);
        }
        assert!(m.settled());
        assert!((m.drift().unwrap() - 50e-6).abs() < 5e-6, "{:?}", m.drift());
        for i in [0u64, 5_000, 9_999] {
            let h = 4_000_000_000 + i * 1_000_000;
            let est = m.to_host(dev(h, 0), lat).unwrap() as i64;
            assert!((est - h as i64).abs() < 30_000, "{i}: {}", est - h as i64);
        }
        // The device clock jumps forward by 1 s: detected, unsettled.
        let h = 4_000_000_000 + 10_000 * 1_000_000;
        assert_eq!(
            m.observe(dev(h, 1_000_000_000), h + lat),
            Observation::ClockJump
        );
        assert!(!m.settled());
        assert_eq!(m.jumps(), 1);
        for i in 10_001..12_000u64 {
            let h = 4_000_000_000 + i * 1_000_000;
            m.observe(dev(h, 1_000_000_000), h + lat + jitter(i));
        }
        assert!(m.settled());
        let h = 4_000_000_000 + 11_000 * 1_000_000;
        let est = m.to_host(dev(h, 1_000_000_000), lat).unwrap() as i64;
        assert!((est - h as i64).abs() < 50_000);
        // Stamps going backwards: a jump too.
        assert_eq!(m.observe(1, h), Observation::ClockJump);
        assert_eq!(m.jumps(), 2);
    }
}
