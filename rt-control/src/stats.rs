//! Cycle-time statistics without allocation: a fixed log-linear histogram
//! of nanosecond samples (≤ 1.6 % relative bucket width up to ~1 s), with
//! p50/p99/p99.9/max.
//!
//! ```
//! use mobiscan_rt_control::stats::Histogram;
//! let mut h = Histogram::new();
//! for v in 1..=1000u64 { h.record(v * 1000); }
//! let s = h.summary();
//! assert_eq!(s.count, 1000);
//! assert!((s.p50_ns as f64 - 500_000.0).abs() / 500_000.0 < 0.02);
//! assert_eq!(s.max_ns, 1_000_000);
//! ```

/// Sub-buckets per power of two.
const SUB: usize = 64;
/// Powers of two covered (2^0 .. 2^40 ns ≈ 18 min).
const OCTAVES: usize = 40;

/// A fixed-size latency histogram.
#[derive(Debug, Clone)]
pub struct Histogram {
    buckets: [u32; SUB * OCTAVES],
    count: u64,
    max: u64,
    min: u64,
    sum: u128,
}

/// Percentile summary (ns).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p999_ns: u64,
    /// Maximum.
    pub max_ns: u64,
    /// Minimum.
    pub min_ns: u64,
    /// Mean.
    pub mean_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

fn bucket_of(v: u64) -> usize {
    if v < SUB as u64 {
        return v as usize;
    }
    let octave = 63 - v.leading_zeros() as usize; // >= 6
    let shift = octave - 6;
    let sub = ((v >> shift) as usize) - SUB; // 0..SUB
    let idx = (octave - 5) * SUB + sub;
    idx.min(SUB * OCTAVES - 1)
}

fn bucket_upper(idx: usize) -> u64 {
    if idx < SUB {
        return idx as u64;
    }
    let octave = idx / SUB + 5;
    let sub = idx % SUB;
    let shift = octave - 6;
    (((SUB + sub + 1) as u64) << shift) - 1
}

impl Histogram {
    /// An empty histogram.
    pub const fn new() -> Self {
        Self {
            buckets: [0; SUB * OCTAVES],
            count: 0,
            max: 0,
            min: u64::MAX,
            sum: 0,
        }
    }

    /// Adds a sample.
    pub fn record(&mut self, v: u64) {
        let b = &mut self.buckets[bucket_of(v)];
        *b = b.saturating_add(1);
        self.count += 1;
        self.max = self.max.max(v);
        self.min = self.min.min(v);
        self.sum += u128::from(v);
    }

    /// Clears all samples.
    pub fn clear(&mut self) {
        *self = Self::new();
    }

    fn quantile(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0u64;
        for (i, &c) in self.buckets.iter().enumerate() {
            seen += u64::from(c);
            if seen >= rank {
                return bucket_upper(i).min(self.max).max(self.min);
            }
        }
        self.max
    }

    /// p50, p99, p99.9, max.
    pub fn summary(&self) -> Summary {
        Summary {
            count: self.count,
            p50_ns: self.quantile(0.5),
            p99_ns: self.quantile(0.99),
            p999_ns: self.quantile(0.999),
            max_ns: self.max,
            min_ns: if self.count == 0 { 0 } else { self.min },
            mean_ns: if self.count == 0 {
                0
            } else {
                (self.sum / u128::from(self.count)) as u64
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_monotone_and_tight() {
        let mut last = 0;
        for v in [
            0u64,
            1,
            63,
            64,
            65,
            127,
            128,
            1000,
            2_000_000,
            5_000_000_000,
        ] {
            let b = bucket_of(v);
            assert!(b >= last);
            last = b;
            let up = bucket_upper(b);
            assert!(up >= v, "{v} -> {up}");
            assert!(up as f64 <= v as f64 * 1.032 + 1.0, "{v} -> {up}");
        }
    }

    #[test]
    fn percentiles() {
        let mut h = Histogram::new();
        for _ in 0..999 {
            h.record(100_000);
        }
        h.record(50_000_000);
        let s = h.summary();
        assert!(s.p99_ns <= 102_000 && s.p99_ns >= 100_000);
        assert_eq!(s.max_ns, 50_000_000);
        assert_eq!(s.p999_ns, s.p99_ns);
        assert_eq!(Histogram::new().summary().count, 0);
    }
}
