//! Pipeline counters shared by the stage threads (atomics, no locks) and a
//! fixed-size latency histogram.
//!
//! ```
//! use mobiscan_processing::pipeline::stats::LatencyHistogram;
//! let h = LatencyHistogram::new();
//! for us in 1..=1000 {
//!     h.record_ns(us * 1000);
//! }
//! let p50 = h.quantile_ms(0.5).unwrap();
//! assert!((p50 - 0.5).abs() < 0.02, "{p50}");
//! ```

use std::sync::atomic::{AtomicU64, Ordering};

use serde_json::{Value, json};

use super::validate::Rejection;

/// Sub-buckets per power of two (≈1.1 % relative resolution).
const SUB: usize = 64;
/// Powers of two covered, from 1 µs (2⁰) to ~2⁴⁰ µs.
const OCTAVES: usize = 40;

/// A log-linear histogram of latencies in microseconds (fixed memory).
#[derive(Debug)]
pub struct LatencyHistogram {
    buckets: Vec<AtomicU64>,
    count: AtomicU64,
    max_ns: AtomicU64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// Empty.
    pub fn new() -> Self {
        Self {
            buckets: (0..SUB * OCTAVES).map(|_| AtomicU64::new(0)).collect(),
            count: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
        }
    }

    fn bucket(us: u64) -> usize {
        if us < SUB as u64 {
            return us as usize;
        }
        let octave = 63 - us.leading_zeros() as usize; // >= 6
        let shift = octave - 6;
        let sub = ((us >> shift) as usize) - SUB; // 0..SUB
        ((octave - 5) * SUB + sub).min(SUB * OCTAVES - 1)
    }

    fn lower_us(bucket: usize) -> f64 {
        if bucket < SUB {
            return bucket as f64;
        }
        let octave = bucket / SUB + 5;
        let sub = bucket % SUB;
        ((SUB + sub) as f64) * 2f64.powi(octave as i32 - 6)
    }

    /// Records one latency.
    pub fn record_ns(&self, ns: u64) {
        let b = Self::bucket(ns / 1000);
        self.buckets[b].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    /// The `q` quantile in ms (bucket midpoint), `None` when empty.
    pub fn quantile_ms(&self, q: f64) -> Option<f64> {
        let n = self.count();
        if n == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * n as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, b) in self.buckets.iter().enumerate() {
            seen += b.load(Ordering::Relaxed);
            if seen >= rank {
                let lo = Self::lower_us(i);
                let hi = Self::lower_us(i + 1);
                return Some((lo + hi) / 2.0 / 1000.0);
            }
        }
        Some(self.max_ns.load(Ordering::Relaxed) as f64 / 1e6)
    }

    /// Largest latency recorded, ms.
    pub fn max_ms(&self) -> f64 {
        self.max_ns.load(Ordering::Relaxed) as f64 / 1e6
    }
}

/// One stage's counters.
#[derive(Debug, Default)]
pub struct StageStats {
    /// Items the stage finished.
    pub items: AtomicU64,
    /// Time spent working (not waiting), ns.
    pub busy_ns: AtomicU64,
    /// Deepest its input queue was seen when an item was put in.
    pub queue_depth_max: AtomicU64,
    /// Input queue depth when last sampled.
    pub queue_depth: AtomicU64,
}

impl StageStats {
    /// Notes the input queue depth after a send.
    pub fn note_depth(&self, depth: usize) {
        self.queue_depth.store(depth as u64, Ordering::Relaxed);
        self.queue_depth_max
            .fetch_max(depth as u64, Ordering::Relaxed);
    }

    /// Counts one item and its work time.
    pub fn done(&self, busy_ns: u64) {
        self.items.fetch_add(1, Ordering::Relaxed);
        self.busy_ns.fetch_add(busy_ns, Ordering::Relaxed);
    }

    fn json(&self, capacity: usize) -> Value {
        json!({
            "items": self.items.load(Ordering::Relaxed),
            "busy_s": self.busy_ns.load(Ordering::Relaxed) as f64 / 1e9,
            "queue_capacity": capacity,
            "queue_depth": self.queue_depth.load(Ordering::Relaxed),
            "queue_depth_max": self.queue_depth_max.load(Ordering::Relaxed),
        })
    }
}

/// Keeps the smallest |`m`| seen in `a`, in nm: at least 1 nm, since 0
/// means "none" in the summary.
fn note_smallest_nm(a: &AtomicU64, m: f64) {
    let nm = ((m.abs() * 1e9) as u64).max(1);
    let _ = a.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |cur| {
        (cur == 0 || nm < cur).then_some(nm)
    });
}

/// All pipeline counters.
#[derive(Debug, Default)]
pub struct PipelineStats {
    /// Frames handed to the pipeline.
    pub frames_in: AtomicU64,
    /// Frames that passed validation.
    pub frames_valid: AtomicU64,
    /// Frames accumulated into the map.
    pub frames_fused: AtomicU64,
    /// Frames the frame-to-map check found on the map (of those the pose
    /// check passed or could not judge; likewise the next two).
    pub frames_on_map: AtomicU64,
    /// Frames the check rejected: off the surface earlier sweeps agree on.
    pub frames_misposed: AtomicU64,
    /// Frames with too little overlap with earlier sweeps to judge.
    pub frames_unchecked: AtomicU64,
    /// Largest offset from the map a consistent frame had, nm.
    pub map_offset_max_consistent_nm: AtomicU64,
    /// Smallest offset a rejected frame had, nm (0: none).
    pub map_offset_min_misposed_nm: AtomicU64,
    /// Frames whose tracker pose agreed with the arm's on the station's base.
    pub frames_pose_agree: AtomicU64,
    /// Frames the pose check rejected: the tracker's pose disagreed with
    /// the arm's.
    pub frames_pose_rejected: AtomicU64,
    /// Frames the pose check could not judge (no arm pose, too few frames
    /// in the station, outside a station).
    pub frames_pose_unchecked: AtomicU64,
    /// Largest tracker-to-arm offset of an accepted frame, nm.
    pub pose_offset_max_agree_nm: AtomicU64,
    /// Smallest tracker-to-arm offset of a rejected frame, nm (0: none).
    pub pose_offset_min_rejected_nm: AtomicU64,
    /// Largest |lag| between the tracker's stamps and the arm's that any
    /// station's pose check fitted, ns.
    pub pose_lag_max_abs_ns: AtomicU64,
    /// Rejected frames by [`Rejection::index`].
    pub rejected: [AtomicU64; 8],
    /// Valid frames that arrived with an id below the newest.
    pub out_of_order: AtomicU64,
    /// Frame ids never seen (gaps in the id sequence).
    pub missing_ids: AtomicU64,
    /// Frames flagged `SEQ_GAP` by rt-control (scanner sequence gaps).
    pub scanner_gaps: AtomicU64,
    /// Frames flagged `TRUNCATED`.
    pub truncated: AtomicU64,
    /// Mission events seen.
    pub events: AtomicU64,
    /// Points in every frame received (valid or not): the throughput.
    pub points_received: AtomicU64,
    /// Points in valid frames.
    pub points_in: AtomicU64,
    /// Points dropped: no return / non-finite.
    pub points_invalid: AtomicU64,
    /// Points dropped by the range gate.
    pub points_range: AtomicU64,
    /// Points dropped as weak.
    pub points_weak: AtomicU64,
    /// Points dropped by the line test.
    pub points_isolated: AtomicU64,
    /// Points beyond the map's key range.
    pub points_out_of_map: AtomicU64,
    /// Points accumulated.
    pub points_fused: AtomicU64,
    /// Receive (hand-off to the pipeline).
    pub receive: StageStats,
    /// Validate.
    pub validate: StageStats,
    /// Filter.
    pub filter: StageStats,
    /// Transform.
    pub transform: StageStats,
    /// Accumulate.
    pub accumulate: StageStats,
    /// Exposure midpoint (host clock) to accumulated.
    pub latency: LatencyHistogram,
}

impl PipelineStats {
    /// Notes a frame the map check passed, `offset_m` from the map.
    pub fn note_on_map(&self, offset_m: f64) {
        self.frames_on_map.fetch_add(1, Ordering::Relaxed);
        let nm = (offset_m.abs() * 1e9) as u64;
        self.map_offset_max_consistent_nm
            .fetch_max(nm, Ordering::Relaxed);
    }

    /// Notes a frame the map check rejected, `offset_m` from the map.
    pub fn note_misposed(&self, offset_m: f64) {
        self.frames_misposed.fetch_add(1, Ordering::Relaxed);
        note_smallest_nm(&self.map_offset_min_misposed_nm, offset_m);
    }

    /// Notes a frame whose tracker and arm poses agreed within the bound.
    pub fn note_pose_agrees(&self, offset_m: f64) {
        self.frames_pose_agree.fetch_add(1, Ordering::Relaxed);
        self.pose_offset_max_agree_nm
            .fetch_max((offset_m.abs() * 1e9) as u64, Ordering::Relaxed);
    }

    /// Notes the lag a station's pose check fitted, s.
    pub fn note_pose_lag(&self, lag_s: f64) {
        self.pose_lag_max_abs_ns
            .fetch_max((lag_s.abs() * 1e9) as u64, Ordering::Relaxed);
    }

    /// Notes a frame the pose check rejected, `offset_m` between its poses.
    pub fn note_pose_rejected(&self, offset_m: f64) {
        self.frames_pose_rejected.fetch_add(1, Ordering::Relaxed);
        note_smallest_nm(&self.pose_offset_min_rejected_nm, offset_m);
    }

    /// Counts a rejection.
    pub fn reject(&self, why: Rejection) {
        self.rejected[why.index()].fetch_add(1, Ordering::Relaxed);
    }

    /// Frames rejected for any reason.
    pub fn rejected_total(&self) -> u64 {
        self.rejected
            .iter()
            .map(|r| r.load(Ordering::Relaxed))
            .sum()
    }

    /// The summary object (`capacities`: receive, validate, filter,
    /// transform, accumulate input queue capacities).
    pub fn json(&self, capacities: [usize; 5]) -> Value {
        let ld = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let rejected: serde_json::Map<String, Value> = Rejection::ALL
            .iter()
            .map(|r| (r.name().to_string(), json!(ld(&self.rejected[r.index()]))))
            .collect();
        json!({
            "frames": {
                "received": ld(&self.frames_in),
                "valid": ld(&self.frames_valid),
                "fused": ld(&self.frames_fused),
                "rejected": self.rejected_total(),
                "rejected_by_reason": rejected,
                "out_of_order": ld(&self.out_of_order),
                "missing_ids": ld(&self.missing_ids),
                "scanner_seq_gaps": ld(&self.scanner_gaps),
                "truncated": ld(&self.truncated),
            },
            "map_check": {
                "on_map": ld(&self.frames_on_map),
                "misposed_rejected": ld(&self.frames_misposed),
                "unchecked": ld(&self.frames_unchecked),
                "max_offset_on_map_mm": ld(&self.map_offset_max_consistent_nm) as f64 * 1e-6,
                "min_offset_rejected_mm": match ld(&self.map_offset_min_misposed_nm) {
                    0 => Value::Null,
                    nm => json!(nm as f64 * 1e-6),
                },
            },
            "pose_check": {
                "agree": ld(&self.frames_pose_agree),
                "rejected": ld(&self.frames_pose_rejected),
                "unchecked": ld(&self.frames_pose_unchecked),
                "max_offset_agree_mm": ld(&self.pose_offset_max_agree_nm) as f64 * 1e-6,
                "max_abs_lag_ms": ld(&self.pose_lag_max_abs_ns) as f64 * 1e-6,
                "min_offset_rejected_mm": match ld(&self.pose_offset_min_rejected_nm) {
                    0 => Value::Null,
                    nm => json!(nm as f64 * 1e-6),
                },
            },
            "events": ld(&self.events),
            "points": {
                "received": ld(&self.points_received),
                "in_valid_frames": ld(&self.points_in),
                "dropped_invalid": ld(&self.points_invalid),
                "dropped_range": ld(&self.points_range),
                "dropped_weak": ld(&self.points_weak),
                "dropped_isolated": ld(&self.points_isolated),
                "dropped_out_of_map": ld(&self.points_out_of_map),
                "fused": ld(&self.points_fused),
            },
            "stages": {
                "receive": self.receive.json(capacities[0]),
                "validate": self.validate.json(capacities[1]),
                "filter": self.filter.json(capacities[2]),
                "transform": self.transform.json(capacities[3]),
                "accumulate": self.accumulate.json(capacities[4]),
            },
            "latency_ms": {
                "samples": self.latency.count(),
                "p50": self.latency.quantile_ms(0.5),
                "p99": self.latency.quantile_ms(0.99),
                "max": self.latency.max_ms(),
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_monotone_and_tight() {
        let mut prev = 0;
        for us in 0..2_000_000u64 {
            let b = LatencyHistogram::bucket(us);
            assert!(b >= prev);
            assert!(LatencyHistogram::lower_us(b) <= us as f64);
            assert!(LatencyHistogram::lower_us(b + 1) > us as f64);
            prev = b;
        }
        let h = LatencyHistogram::new();
        assert_eq!(h.quantile_ms(0.5), None);
        for _ in 0..99 {
            h.record_ns(1_000_000);
        }
        h.record_ns(50_000_000);
        let p50 = h.quantile_ms(0.5).unwrap();
        assert!((p50 - 1.0).abs() < 0.02, "{p50}");
        let p100 = h.quantile_ms(1.0).unwrap();
        assert!((p100 - 50.0).abs() < 0.6, "{p100}");
        assert_eq!(h.max_ms(), 50.0);
    }
}
