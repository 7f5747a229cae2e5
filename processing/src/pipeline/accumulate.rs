//! The accumulate stage: frames back in validated order, gathered sweep by
//! sweep, each sweep's frames judged (pose check, frame-to-map check)
//! before they join the voxel map and their station's map.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::time::Instant;

use crossbeam::channel::{self, Receiver, Sender};
use mobiscan_shared::clock::monotonic_ns;
use mobiscan_shared::frame::NO_STEP;

use super::map_check::{MapCheck, MapCheckParams, Verdict as MapVerdict};
use super::pose_check::{ArmPose, PoseCheck, PoseCheckParams};
use super::stats::PipelineStats;
use super::voxel::{VoxelMap, VoxelPoint};
use super::{Transformed, elapsed_ns};

pub(super) struct Accumulated {
    pub(super) map: VoxelMap,
    pub(super) stations: BTreeMap<u32, VoxelMap>,
    pub(super) fused_ids: Vec<u64>,
}

/// One frame of the sweep in progress: where its points are in the sweep
/// buffer and what the checks said of it so far.
pub(super) struct SweepFrame {
    frame_id: u64,
    start: usize,
    len: usize,
    host_time_ns: u64,
    map_verdict: MapVerdict,
    arm: Option<ArmPose>,
    /// The frame's index in the pose check's station evidence.
    evidence: Option<usize>,
}

/// The accumulate stage's state: the map, the current sweep's frames (held
/// back from the map until the sweep ends, so that each of its frames is
/// judged against the sweeps before it, not against itself, and against
/// its station's agreement of tracker and arm), the checks.
pub(super) struct Accumulator {
    map: VoxelMap,
    stations: BTreeMap<u32, VoxelMap>,
    stations_on: bool,
    voxel_m: f64,
    fused_ids: Vec<u64>,
    sweep: Vec<VoxelPoint>,
    sweep_frames: Vec<SweepFrame>,
    sweep_station: u32,
    last_host_ns: Option<u64>,
    check: MapCheck,
    pose_check: PoseCheck,
    /// Point buffers done with, for the transform stage's pool.
    spent: Vec<Vec<VoxelPoint>>,
}

impl Accumulator {
    pub(super) fn new(
        voxel_m: f64,
        stations_on: bool,
        check: MapCheckParams,
        pose_check: PoseCheckParams,
    ) -> Self {
        Self {
            map: VoxelMap::new(voxel_m),
            stations: BTreeMap::new(),
            stations_on,
            voxel_m,
            fused_ids: Vec::new(),
            sweep: Vec::with_capacity(1 << 20),
            sweep_frames: Vec::new(),
            sweep_station: NO_STEP,
            last_host_ns: None,
            check: MapCheck::new(check),
            pose_check: PoseCheck::new(pose_check),
            spent: Vec::new(),
        }
    }

    /// One frame, in order.
    fn take(&mut self, tf: Transformed, stats: &PipelineStats) {
        let new_sweep = tf.station != self.sweep_station
            || self
                .last_host_ns
                .is_some_and(|t| tf.host_time_ns.abs_diff(t) > self.check.params().sweep_gap_ns);
        if new_sweep {
            self.commit_sweep(stats);
            self.sweep_station = tf.station;
        }
        self.last_host_ns = Some(tf.host_time_ns);
        let map_verdict = if self.check.params().enabled {
            self.check.judge(&self.map, &tf.points)
        } else {
            MapVerdict::Unchecked
        };
        self.sweep_frames.push(SweepFrame {
            frame_id: tf.frame_id,
            start: self.sweep.len(),
            len: tf.points.len(),
            host_time_ns: tf.host_time_ns,
            map_verdict,
            arm: tf.arm,
            evidence: None,
        });
        self.sweep.extend_from_slice(&tf.points);
        self.spent.push(tf.points);
    }

    /// The current sweep goes into the map: first its frames join their
    /// station's evidence of where the base stands, then each frame the
    /// pose check or the map check rejects is left out and counted.
    fn commit_sweep(&mut self, stats: &PipelineStats) {
        let station = self.sweep_station;
        let pose_on = self.pose_check.params().enabled && station != NO_STEP;
        let mut reference = None;
        if pose_on {
            for f in &mut self.sweep_frames {
                if let Some(arm) = &f.arm {
                    f.evidence = Some(self.pose_check.observe(station, f.host_time_ns, arm));
                }
            }
            reference = self.pose_check.reference();
            if let Some(r) = &reference {
                stats.note_pose_lag(r.lag_s);
            }
        }
        let max_pose_offset_m = self.pose_check.params().max_offset_m;
        let voxel_m = self.voxel_m;
        let mut station_map = (self.stations_on && station != NO_STEP).then(|| {
            self.stations
                .entry(station)
                .or_insert_with(|| VoxelMap::new(voxel_m))
        });
        for f in self.sweep_frames.drain(..) {
            let pose_offset_m = match (&reference, &f.arm, f.evidence) {
                (Some(r), Some(arm), Some(k)) => Some(self.pose_check.offset_m(r, k, arm)),
                _ => None,
            };
            // Each frame is counted once: the map check's figures are of
            // the frames the pose check passed.
            match pose_offset_m {
                Some(off) if off > max_pose_offset_m => {
                    stats.note_pose_rejected(off);
                    continue;
                }
                Some(off) => stats.note_pose_agrees(off),
                None => {
                    stats.frames_pose_unchecked.fetch_add(1, Ordering::Relaxed);
                }
            }
            match f.map_verdict {
                MapVerdict::Misposed { offset_m } => {
                    stats.note_misposed(offset_m);
                    continue;
                }
                MapVerdict::Consistent { offset_m } => stats.note_on_map(offset_m),
                MapVerdict::Unchecked => {
                    stats.frames_unchecked.fetch_add(1, Ordering::Relaxed);
                }
            }
            let Some(points) = self.sweep.get(f.start..f.start + f.len) else {
                continue;
            };
            self.map.extend(points);
            if let Some(m) = station_map.as_deref_mut() {
                m.extend(points);
            }
            self.fused_ids.push(f.frame_id);
            stats.frames_fused.fetch_add(1, Ordering::Relaxed);
            stats
                .points_fused
                .fetch_add(points.len() as u64, Ordering::Relaxed);
        }
        self.sweep.clear();
    }

    fn finish(mut self, stats: &PipelineStats) -> Accumulated {
        self.commit_sweep(stats);
        self.fused_ids.sort_unstable();
        Accumulated {
            map: self.map,
            stations: self.stations,
            fused_ids: self.fused_ids,
        }
    }
}

/// Runs until `input` closes; returns the fused maps. `buffers` takes the
/// transform stage's point buffers back once their points are copied.
/// `latency` records each frame's age on arrival (host clock only).
pub(super) fn run(
    input: Receiver<Transformed>,
    buffers: &Sender<Vec<VoxelPoint>>,
    mut acc: Accumulator,
    latency: bool,
    stats: &PipelineStats,
) -> Accumulated {
    // Frames in validated order: the frame-to-map check judges
    // each against the sweeps before it, the same in every run.
    let mut reorder: BTreeMap<u64, Transformed> = BTreeMap::new();
    // A frame held back for its predecessors must not keep a
    // pool buffer: the predecessor may still need one in
    // transform, and with every buffer parked here the stages
    // would wait on each other for ever. Held frames move into
    // spare buffers instead, which are reused, so the spares
    // grow only to the widest reordering seen.
    let mut spares: Vec<Vec<VoxelPoint>> = Vec::new();
    let mut next_seq = 0u64;
    for mut tf in input {
        let t = Instant::now();
        if latency && tf.host_time_ns != 0 {
            // Only on the host's clock: a lockstep run stamps
            // simulated time, which no wall-clock latency is
            // measured against.
            let now = monotonic_ns();
            if tf.host_time_ns <= now && now - tf.host_time_ns < 60_000_000_000 {
                stats.latency.record_ns(now - tf.host_time_ns);
            }
        }
        if tf.seq != next_seq {
            let mut spare = spares.pop().unwrap_or_default();
            spare.clear();
            spare.extend_from_slice(&tf.points);
            let pooled = std::mem::replace(&mut tf.points, spare);
            if let Err(channel::TrySendError::Full(b)) = buffers.try_send(pooled) {
                spares.push(b);
            }
        }
        reorder.insert(tf.seq, tf);
        while let Some(tf) = reorder.remove(&next_seq) {
            next_seq += 1;
            acc.take(tf, stats);
        }
        stats.accumulate.done(elapsed_ns(t));
        // Buffers go back to the pool once their points are
        // copied into the sweep; a spare finds the pool full
        // and waits for the next held frame.
        for b in acc.spent.drain(..) {
            if let Err(channel::TrySendError::Full(b)) = buffers.try_send(b) {
                spares.push(b);
            }
        }
    }
    // Frames whose predecessors never came (a stage ended
    // early): in order all the same.
    for (_, tf) in std::mem::take(&mut reorder) {
        acc.take(tf, stats);
    }
    acc.finish(stats)
}
