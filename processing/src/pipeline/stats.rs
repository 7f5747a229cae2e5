//! Pipeline counters shared by the stage threads (atomics, no locks); the
//! frame latency is a [`mobiscan_shared::histogram::AtomicHistogram`].
//!
//! ```
//! use mobiscan_processing::pipeline::stats::PipelineStats;
//! let stats = PipelineStats::default();
//! stats.latency.record_ns(2_000_000);
//! assert_eq!(stats.latency.count(), 1);
//! ```

use std::sync::atomic::{AtomicU64, Ordering};

use mobiscan_shared::histogram::AtomicHistogram;
use serde_json::{Value, json};

use super::validate::Rejection;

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
    pub latency: AtomicHistogram,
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
