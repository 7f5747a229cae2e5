//! Latency histograms with fixed memory: log-linear buckets of nanosecond
//! samples, 64 per power of two (at most 1.6 % relative width), from 1 ns
//! to 2⁴⁰ ns (about 18 minutes; larger samples land in the last bucket).
//!
//! Two owners, one bucket layout:
//! - [`Histogram`]: a plain array owned by one thread. rt-control's cycle
//!   records its wake-up latency and execution time into it; it never
//!   allocates, so it may live in the real-time path.
//! - [`AtomicHistogram`]: relaxed atomics, recorded into by several
//!   threads at once (processing's pipeline stages) and read while they run.
//!
//! A quantile is reported as the upper edge of the bucket that holds it,
//! clamped to the smallest and largest sample seen: never below the true
//! value, at most one bucket width above it.
//!
//! ```
//! use mobiscan_shared::histogram::{AtomicHistogram, Histogram};
//! let mut h = Histogram::new();
//! for v in 1..=1000u64 { h.record(v * 1000); }
//! let s = h.summary();
//! assert_eq!(s.count, 1000);
//! assert!((s.p50_ns as f64 - 500_000.0).abs() / 500_000.0 < 0.02);
//! assert_eq!(s.max_ns, 1_000_000);
//!
//! let shared = AtomicHistogram::new();
//! for us in 1..=1000 { shared.record_ns(us * 1000); }
//! let p50 = shared.quantile_ns(0.5).unwrap();
//! assert!((p50 as f64 - 500_000.0).abs() / 500_000.0 < 0.02, "{p50}");
//! ```

use std::sync::atomic::{AtomicU64, Ordering};

/// Sub-buckets per power of two.
const SUB: usize = 64;
/// Powers of two covered (2⁰ .. 2⁴⁰ ns).
const OCTAVES: usize = 40;
/// Buckets in all.
const BUCKETS: usize = SUB * OCTAVES;

fn bucket_of(v: u64) -> usize {
    if v < SUB as u64 {
        return v as usize;
    }
    let octave = 63 - v.leading_zeros() as usize; // >= 6
    let shift = octave - 6;
    let sub = ((v >> shift) as usize) - SUB; // 0..SUB
    ((octave - 5) * SUB + sub).min(BUCKETS - 1)
}

/// The largest value bucket `idx` holds.
fn bucket_upper(idx: usize) -> u64 {
    if idx < SUB {
        return idx as u64;
    }
    let octave = idx / SUB + 5;
    let sub = idx % SUB;
    let shift = octave - 6;
    (((SUB + sub + 1) as u64) << shift) - 1
}

/// The bucket in which the `q` quantile of `count` samples falls, from the
/// bucket counts in order.
fn quantile_bucket(counts: impl Iterator<Item = u64>, count: u64, q: f64) -> Option<usize> {
    if count == 0 {
        return None;
    }
    let rank = ((q.clamp(0.0, 1.0) * count as f64).ceil() as u64).clamp(1, count);
    let mut seen = 0u64;
    for (i, c) in counts.enumerate() {
        seen += c;
        if seen >= rank {
            return Some(i);
        }
    }
    None
}

/// A fixed-size latency histogram owned by one thread (no allocation).
#[derive(Debug, Clone)]
pub struct Histogram {
    buckets: [u32; BUCKETS],
    count: u64,
    max: u64,
    min: u64,
    sum: u128,
}

/// Percentile summary (ns).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[cfg_attr(feature = "config", derive(serde::Serialize))]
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

impl Histogram {
    /// An empty histogram.
    pub const fn new() -> Self {
        Self {
            buckets: [0; BUCKETS],
            count: 0,
            max: 0,
            min: u64::MAX,
            sum: 0,
        }
    }

    /// Adds a sample, ns.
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
        match quantile_bucket(self.buckets.iter().map(|&c| u64::from(c)), self.count, q) {
            Some(i) => bucket_upper(i).min(self.max).max(self.min),
            None if self.count == 0 => 0,
            None => self.max,
        }
    }

    /// p50, p99, p99.9, max, min, mean.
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

/// A latency histogram several threads record into at once (relaxed
/// atomics; its buckets are allocated once, by [`AtomicHistogram::new`]).
#[derive(Debug)]
pub struct AtomicHistogram {
    buckets: Vec<AtomicU64>,
    count: AtomicU64,
    max_ns: AtomicU64,
    min_ns: AtomicU64,
}

impl Default for AtomicHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl AtomicHistogram {
    /// Empty.
    pub fn new() -> Self {
        Self {
            buckets: (0..BUCKETS).map(|_| AtomicU64::new(0)).collect(),
            count: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
            min_ns: AtomicU64::new(u64::MAX),
        }
    }

    /// Records one sample, ns.
    pub fn record_ns(&self, ns: u64) {
        if let Some(b) = self.buckets.get(bucket_of(ns)) {
            b.fetch_add(1, Ordering::Relaxed);
        }
        self.count.fetch_add(1, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
        self.min_ns.fetch_min(ns, Ordering::Relaxed);
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    /// The `q` quantile, ns; `None` when empty.
    pub fn quantile_ns(&self, q: f64) -> Option<u64> {
        let count = self.count();
        let max = self.max_ns.load(Ordering::Relaxed);
        let min = self.min_ns.load(Ordering::Relaxed);
        let counts = self.buckets.iter().map(|b| b.load(Ordering::Relaxed));
        // Counts are read while others record: a bucket may run ahead of
        // `count`, never behind it by more than the records in flight.
        match quantile_bucket(counts, count, q) {
            Some(i) => Some(bucket_upper(i).min(max).max(min)),
            None if count == 0 => None,
            None => Some(max),
        }
    }

    /// The `q` quantile in ms; `None` when empty.
    pub fn quantile_ms(&self, q: f64) -> Option<f64> {
        self.quantile_ns(q).map(|ns| ns as f64 / 1e6)
    }

    /// Largest sample, ms (0 when empty).
    pub fn max_ms(&self) -> f64 {
        self.max_ns.load(Ordering::Relaxed) as f64 / 1e6
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_monotone_and_tight() {
        let mut last = 0;
        for v in (0..2_000_000u64).chain([5_000_000_000, u64::MAX]) {
            let b = bucket_of(v);
            assert!(b >= last);
            last = b;
            let up = bucket_upper(b);
            if b < BUCKETS - 1 {
                assert!(up >= v, "{v} -> {up}");
                assert!(up as f64 <= v as f64 * 1.032 + 1.0, "{v} -> {up}");
            }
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

    #[test]
    fn the_shared_histogram_agrees_with_the_owned_one() {
        let shared = AtomicHistogram::new();
        assert_eq!(shared.quantile_ms(0.5), None);
        let mut owned = Histogram::new();
        for _ in 0..99 {
            shared.record_ns(1_000_000);
            owned.record(1_000_000);
        }
        shared.record_ns(50_000_000);
        owned.record(50_000_000);
        let s = owned.summary();
        assert_eq!(shared.quantile_ns(0.5), Some(s.p50_ns));
        assert_eq!(shared.quantile_ns(0.99), Some(s.p99_ns));
        assert_eq!(shared.quantile_ns(1.0), Some(50_000_000));
        assert_eq!(shared.max_ms(), 50.0);
        let p50 = shared.quantile_ms(0.5).unwrap_or_default();
        assert!((p50 - 1.0).abs() < 0.02, "{p50}");
    }
}
