//! The frame pipeline of `processing serve` and `processing replay`:
//! validate → per-frame filtering → transform to world → accumulate into a
//! voxel-hashed map, each stage its own thread(s) on crossbeam bounded
//! channels, with per-stage counters and queue depths.
//!
//! One file per stage, each a `run(input, output, …, stats)` loop on its
//! own thread(s); this file only builds the queues and buffer pools and
//! wires them:
//!
//! - [`validate`]: header and point checks, ids, the validated order.
//! - [`filter`]: per-point masks (range, intensity, isolated points).
//! - `transform`: kept points to the world, voxel-keyed.
//! - `accumulate`: validated order again, sweeps, the [`pose_check`] and
//!   the [`map_check`], fusion into the [`voxel`] map.
//! - [`output`]: the files of a finished pipeline; [`ipc`]: the live
//!   frame source; [`stats`]: the counters every stage writes; [`tap`]:
//!   what the live view gets of each frame (the transform stage's world
//!   points, thinned, never waited for); [`seams`]: the stations registered
//!   to each other at mission end before the final fusion.
//!
//! The pipeline is generic over where frames come from ([`FrameData`]): a
//! live iceoryx2 sample is processed in place, straight from shared memory,
//! and released as soon as the transform stage is done with it; a replayed
//! frame from a log is an [`OwnedFrame`]. Everything after the source is the
//! same code, and fusion is exact integer accumulation
//! ([`voxel`]), so live and replay fuse the same frames to the same bits.
//!
//! Back-pressure: every queue is bounded. When the pipeline falls behind,
//! [`Pipeline::submit`] blocks the caller (the receive loop), the iceoryx2
//! subscriber queue fills, and the publisher in rt-control discards and
//! counts the frames it cannot deliver: rt-control never waits for us.
//!
//! Where a stall is absorbed: in the subscriber queue, in shared memory
//! ([`service::FRAMES_SUBSCRIBER_BUFFER`], 512 frames, 1.7 s at 300 Hz),
//! not in these stages. The stages hold live samples in place, and every
//! sample held counts against the subscriber's borrow limit
//! ([`service::FRAMES_MAX_BORROWED`], 32), which iceoryx2 reserves in the
//! publisher's pool for every possible subscriber; deeper stage queues
//! would cost that pool three times what they hold and absorb nothing the
//! subscriber queue does not. So the sample queues are sized from the
//! borrow limit ([`PipelineParams::from_config`]) and a stall of serve of
//! up to ~1.8 s (queue + borrowed) loses no frame.
//!
//! ```
//! use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
//! use mobiscan_shared::frame::{FrameHeader, ScanPoint, flags};
//! use mobiscan_shared::pose::Pose3;
//! let pipeline = Pipeline::try_start(&PipelineParams::default()).unwrap();
//! for id in 0..10u64 {
//!     let points: Vec<ScanPoint> = (0..100)
//!         .map(|i| ScanPoint { point_in_scanner: [i as f32 * 1e-3, 0.0, 0.3], ..ScanPoint::default() })
//!         .collect();
//!     let header = FrameHeader {
//!         frame_id: id,
//!         flags: flags::INTERPOLATED,
//!         point_count: points.len() as u32,
//!         pose_quality: 1.0,
//!         world_from_scanner: Pose3::from_xyz_rpy([0.0, id as f64 * 0.01, 0.0, 0.0, 0.0, 0.0]),
//!         ..FrameHeader::default()
//!     };
//!     pipeline.submit(OwnedFrame { header, points }).unwrap();
//! }
//! let fusion = pipeline.finish().unwrap();
//! assert_eq!(fusion.fused_ids.len(), 10);
//! assert_eq!(fusion.map.points(), 1000);
//! ```

mod accumulate;
pub mod filter;
pub mod ipc;
pub mod map_check;
pub mod output;
pub mod pose_check;
pub mod seams;
pub mod stats;
pub mod tap;
mod transform;
pub mod validate;
pub mod voxel;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam::channel::{self, Sender};
use mobiscan_shared::config::PipelineConfig;
use mobiscan_shared::frame::{FrameHeader, MAX_POINTS, ScanPoint, service};

use accumulate::{Accumulated, Accumulator};
use filter::{FilterParams, KeepMask};
use map_check::MapCheckParams;
use pose_check::{ArmPose, PoseCheckParams};
use stats::PipelineStats;
use tap::WorldTap;
use voxel::{VoxelMap, VoxelPoint};

/// One scanner frame as the pipeline sees it: a header and its points,
/// wherever they live.
pub trait FrameData: Send + 'static {
    /// The frame header.
    fn header(&self) -> &FrameHeader;
    /// The points, in the scanner frame, in profile order.
    fn points(&self) -> &[ScanPoint];
}

/// A frame that owns its points (replay, tests).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OwnedFrame {
    /// Header.
    pub header: FrameHeader,
    /// Points.
    pub points: Vec<ScanPoint>,
}

impl FrameData for OwnedFrame {
    fn header(&self) -> &FrameHeader {
        &self.header
    }
    fn points(&self) -> &[ScanPoint] {
        &self.points
    }
}

/// Pipeline parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineParams {
    /// Fusion voxel edge, m.
    pub voxel_m: f64,
    /// Per-frame filter thresholds.
    pub filter: FilterParams,
    /// Threads in each of the filter and transform stages.
    pub workers: usize,
    /// Depth of the queue after the transform (owned points, not samples).
    pub queue_depth: usize,
    /// Depth of each queue that holds frames still in their source's
    /// memory (shared-memory samples count against the subscriber's
    /// borrow limit).
    pub sample_queue_depth: usize,
    /// Keep one map per mission step (station) besides the global one.
    pub stations: bool,
    /// Frame ids remembered for duplicate detection.
    pub id_window: usize,
    /// Record exposure-to-accumulated latency (off for replay, where the
    /// exposure happened long ago).
    pub latency: bool,
    /// The frame-to-map check ([`map_check`]).
    pub map_check: MapCheckParams,
    /// The tracker-against-arm check ([`pose_check`]).
    pub pose_check: PoseCheckParams,
}

impl Default for PipelineParams {
    fn default() -> Self {
        Self::from_config(&PipelineConfig::default())
    }
}

impl PipelineParams {
    /// From `pipeline.*` of the robot configuration. The sample-holding
    /// queues are sized so that every frame in flight fits the subscriber's
    /// borrow limit ([`service::FRAMES_MAX_BORROWED`]).
    pub fn from_config(c: &PipelineConfig) -> Self {
        let workers = c.workers.clamp(1, 8);
        // In flight at most: 3 queues + validate + 2·workers + the caller.
        let budget = service::FRAMES_MAX_BORROWED.saturating_sub(2 + 2 * workers);
        Self {
            voxel_m: c.voxel_m,
            filter: FilterParams {
                min_range_m: c.min_range_m,
                max_range_m: c.max_range_m,
                isolated_jump_m: c.isolated_jump_m,
            },
            workers,
            queue_depth: c.queue_depth.max(1),
            sample_queue_depth: (budget / 3).clamp(1, c.queue_depth.max(1)),
            stations: true,
            id_window: 8192,
            latency: true,
            map_check: MapCheckParams {
                enabled: c.map_check,
                max_offset_m: c.map_check_max_offset_m,
                ..MapCheckParams::default()
            },
            pose_check: PoseCheckParams {
                enabled: c.pose_check,
                max_offset_m: c.pose_check_max_offset_m,
                ..PoseCheckParams::default()
            },
        }
    }

    /// Most frames the pipeline may hold from its source at once.
    pub fn max_frames_held(&self) -> usize {
        3 * self.sample_queue_depth + 2 + 2 * self.workers
    }
}

/// A pipeline that could not run.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A stage thread could not be started.
    #[error("cannot start pipeline thread `{stage}`: {cause}")]
    Spawn {
        /// Stage.
        stage: &'static str,
        /// The OS error.
        cause: std::io::Error,
    },
    /// The voxel edge is not a positive finite number.
    #[error("pipeline.voxel_m must be a positive number, got {0}")]
    BadVoxel(f64),
    /// The pipeline stopped (a stage ended early).
    #[error("the pipeline stopped accepting frames")]
    Stopped,
    /// A stage thread panicked (a bug; the counters up to then are kept).
    #[error("pipeline stage `{0}` failed")]
    StageFailed(&'static str),
}

/// The fused result.
#[derive(Debug)]
pub struct Fusion {
    /// All fused frames.
    pub map: VoxelMap,
    /// One map per mission step ([`FrameHeader::step`]), when enabled.
    pub stations: BTreeMap<u32, VoxelMap>,
    /// Ids of the fused frames, ascending.
    pub fused_ids: Vec<u64>,
    /// Counters.
    pub stats: Arc<PipelineStats>,
    /// Queue capacities, for the summary.
    pub capacities: [usize; 5],
    /// Id-stream restarts the validator saw.
    pub id_restarts: u64,
}

impl Fusion {
    /// The summary JSON (counters, queues, latency, map size).
    pub fn summary(&self) -> serde_json::Value {
        let mut v = self.stats.json(self.capacities);
        if let Some(o) = v.as_object_mut() {
            o.insert("voxels".into(), self.map.len().into());
            o.insert("voxel_m".into(), self.map.voxel_m().into());
            o.insert("stations".into(), self.stations.len().into());
            o.insert("id_restarts".into(), self.id_restarts.into());
        }
        v
    }
}

/// `seq`: the frame's place among the validated frames (0, 1, 2, …), by
/// which the accumulate stage restores their order after the parallel
/// stages.
struct Validated<F> {
    frame: F,
    seq: u64,
    station: u32,
}

struct Filtered<F> {
    frame: F,
    seq: u64,
    station: u32,
    keep: Box<KeepMask>,
}

struct Transformed {
    frame_id: u64,
    seq: u64,
    station: u32,
    host_time_ns: u64,
    points: Vec<VoxelPoint>,
    /// Both poses of the frame, when rt-control stamped the arm's too.
    arm: Option<ArmPose>,
}

/// A running pipeline. Feed it with [`Pipeline::submit`], end it with
/// [`Pipeline::finish`].
pub struct Pipeline<F: FrameData> {
    input: Sender<F>,
    threads: Vec<(&'static str, JoinHandle<()>)>,
    validate: JoinHandle<u64>,
    accumulate: JoinHandle<Accumulated>,
    stats: Arc<PipelineStats>,
    capacities: [usize; 5],
}

impl<F: FrameData> std::fmt::Debug for Pipeline<F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("threads", &self.threads.len())
            .field("capacities", &self.capacities)
            .finish()
    }
}

fn spawn<T: Send + 'static>(
    stage: &'static str,
    body: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, PipelineError> {
    std::thread::Builder::new()
        .name(format!("pipe-{stage}"))
        .spawn(body)
        .map_err(|cause| PipelineError::Spawn { stage, cause })
}

fn elapsed_ns(t: Instant) -> u64 {
    t.elapsed().as_nanos() as u64
}

impl<F: FrameData> Pipeline<F> {
    /// Starts the stage threads.
    ///
    /// # Errors
    /// [`PipelineError::BadVoxel`], or a thread that could not start.
    pub fn try_start(params: &PipelineParams) -> Result<Self, PipelineError> {
        Self::try_start_tapped(params, None)
    }

    /// Starts the stage threads, handing each frame's world points to
    /// `tap` (the live view, [`tap`]) when given.
    ///
    /// # Errors
    /// As [`Pipeline::try_start`].
    pub fn try_start_tapped(
        params: &PipelineParams,
        tap: Option<&WorldTap>,
    ) -> Result<Self, PipelineError> {
        if !(params.voxel_m.is_finite() && params.voxel_m > 0.0) {
            return Err(PipelineError::BadVoxel(params.voxel_m));
        }
        let stats = Arc::new(PipelineStats::default());
        let sq = params.sample_queue_depth.max(1);
        let q = params.queue_depth.max(1);
        let workers = params.workers.max(1);
        let capacities = [sq, sq, sq, sq, q];
        let (in_tx, in_rx) = channel::bounded::<F>(sq);
        let (val_tx, val_rx) = channel::bounded::<Validated<F>>(sq);
        let (fil_tx, fil_rx) = channel::bounded::<Filtered<F>>(sq);
        let (tr_tx, tr_rx) = channel::bounded::<Transformed>(q);
        // Point buffers circulate between transform and accumulate: all
        // allocated here, none after start-up.
        let pool_size = q + workers + 1;
        let (pool_tx, pool_rx) = channel::bounded::<Vec<VoxelPoint>>(pool_size);
        for _ in 0..pool_size {
            // The channel has room for exactly `pool_size`.
            let _ = pool_tx.try_send(Vec::with_capacity(MAX_POINTS));
        }
        // Masks circulate between validate and filter the same way.
        let mask_pool = sq + workers + 1;
        let (mask_tx, mask_rx) = channel::bounded::<Box<KeepMask>>(mask_pool);
        for _ in 0..mask_pool {
            let _ = mask_tx.try_send(Box::new(KeepMask::new()));
        }

        let mut threads = Vec::new();
        let validate = {
            let stats = Arc::clone(&stats);
            let window = params.id_window;
            let stations = params.stations;
            let tap = tap.cloned();
            spawn("validate", move || {
                validate::run(in_rx, &val_tx, window, stations, tap.as_ref(), &stats)
            })?
        };
        for _ in 0..workers {
            let stats = Arc::clone(&stats);
            let val_rx = val_rx.clone();
            let fil_tx = fil_tx.clone();
            let mask_rx = mask_rx.clone();
            let fparams = params.filter;
            threads.push((
                "filter",
                spawn("filter", move || {
                    filter::run(&val_rx, &mask_rx, &fil_tx, &fparams, &stats);
                })?,
            ));
        }
        drop(fil_tx);
        drop(val_rx);
        for _ in 0..workers {
            let stats = Arc::clone(&stats);
            let fil_rx = fil_rx.clone();
            let tr_tx = tr_tx.clone();
            let pool_rx = pool_rx.clone();
            let mask_tx = mask_tx.clone();
            let voxel_m = params.voxel_m;
            let tap = tap.cloned();
            threads.push((
                "transform",
                spawn("transform", move || {
                    transform::run(
                        &fil_rx,
                        &pool_rx,
                        &mask_tx,
                        &tr_tx,
                        voxel_m,
                        tap.as_ref(),
                        &stats,
                    );
                })?,
            ));
        }
        drop(tr_tx);
        drop(fil_rx);
        let accumulate = {
            let stats = Arc::clone(&stats);
            let voxel_m = params.voxel_m;
            let stations_on = params.stations;
            let latency_on = params.latency;
            let check_params = params.map_check;
            let pose_params = params.pose_check;
            spawn("accumulate", move || {
                let acc = Accumulator::new(voxel_m, stations_on, check_params, pose_params);
                accumulate::run(tr_rx, &pool_tx, acc, latency_on, &stats)
            })?
        };
        Ok(Self {
            input: in_tx,
            threads,
            validate,
            accumulate,
            stats,
            capacities,
        })
    }

    /// Hands a frame to the pipeline, waiting while the first queue is full.
    ///
    /// # Errors
    /// [`PipelineError::Stopped`] when the stages have ended.
    pub fn submit(&self, frame: F) -> Result<(), PipelineError> {
        let t = Instant::now();
        self.input.send(frame).map_err(|_| PipelineError::Stopped)?;
        self.stats.receive.done(elapsed_ns(t));
        self.stats.validate.note_depth(self.input.len());
        Ok(())
    }

    /// The live counters.
    pub fn stats(&self) -> &Arc<PipelineStats> {
        &self.stats
    }

    /// Queue capacities (receive, validate, filter, transform, accumulate inputs).
    pub fn capacities(&self) -> [usize; 5] {
        self.capacities
    }

    /// Frames the pipeline holds right now (queued or being worked on),
    /// an upper bound from the queue depths.
    pub fn frames_queued(&self) -> usize {
        self.input.len()
    }

    /// Drains every queue, stops the threads and returns the fused map.
    ///
    /// # Errors
    /// [`PipelineError::StageFailed`] when a stage thread panicked.
    pub fn finish(self) -> Result<Fusion, PipelineError> {
        drop(self.input);
        let mut failed = None;
        let id_restarts = self.validate.join().unwrap_or_else(|_| {
            failed = Some("validate");
            0
        });
        for (stage, t) in self.threads {
            if t.join().is_err() {
                failed.get_or_insert(stage);
            }
        }
        let acc = self
            .accumulate
            .join()
            .map_err(|_| PipelineError::StageFailed("accumulate"))?;
        if let Some(stage) = failed {
            return Err(PipelineError::StageFailed(stage));
        }
        Ok(Fusion {
            map: acc.map,
            stations: acc.stations,
            fused_ids: acc.fused_ids,
            stats: self.stats,
            capacities: self.capacities,
            id_restarts,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mobiscan_shared::frame::flags;
    use mobiscan_shared::pose::Pose3;
    use nalgebra::Vector3;

    fn frame(id: u64, y: f64, f: u32) -> OwnedFrame {
        let points: Vec<ScanPoint> = (0..400)
            .map(|i| ScanPoint {
                point_in_scanner: [i as f32 * 5e-4 - 0.1, 0.0, 0.3],
                intensity: 100,
                flags: 0,
            })
            .collect();
        OwnedFrame {
            header: FrameHeader {
                frame_id: id,
                flags: f,
                point_count: points.len() as u32,
                pose_quality: 1.0,
                world_from_scanner: Pose3::from_xyz_rpy([1.0, y, 0.5, 0.0, 0.0, 0.0]),
                step: (id / 10) as u32,
                ..FrameHeader::default()
            },
            points,
        }
    }

    #[test]
    fn counts_and_order_independence() {
        let run = |order: &[u64]| {
            let p = Pipeline::try_start(&PipelineParams::default()).unwrap();
            for &id in order {
                let flags = if id % 7 == 3 {
                    flags::POSE_LOST
                } else {
                    flags::INTERPOLATED
                };
                p.submit(frame(id, id as f64 * 0.0013, flags)).unwrap();
            }
            p.finish().unwrap()
        };
        let forward: Vec<u64> = (0..40).collect();
        let mut shuffled = forward.clone();
        shuffled.reverse();
        shuffled.swap(3, 17);
        // A duplicate and a gap on top.
        let mut with_dup = forward.clone();
        with_dup.insert(20, 5);
        let a = run(&forward);
        let b = run(&shuffled);
        let c = run(&with_dup);
        let lost = (0..40).filter(|id| id % 7 == 3).count() as u64;
        assert_eq!(a.fused_ids.len() as u64, 40 - lost);
        assert!(a.fused_ids.iter().all(|id| id % 7 != 3));
        assert_eq!(a.map.centroids(), b.map.centroids());
        assert_eq!(a.map.centroids(), c.map.centroids());
        assert_eq!(a.stations.len(), 4);
        let s = c.summary();
        assert_eq!(s["frames"]["rejected_by_reason"]["duplicate"], 1);
        assert_eq!(s["frames"]["rejected_by_reason"]["pose_lost"], lost);
        assert_eq!(s["frames"]["received"], 41);
        assert!(b.summary()["frames"]["out_of_order"].as_u64().unwrap() > 0);
        assert_eq!(a.map.points(), (40 - lost) * 400);
        assert_eq!(s["points"]["fused"], (40 - lost) * 400);
    }

    /// The live view's tap gets, for each validated frame, the transform
    /// stage's own world points of it (every kept one here: 400 fit), and
    /// for a rejected frame its header alone; the fusion is unchanged.
    #[test]
    fn the_tap_sees_the_fused_world_points_and_the_rejected_headers() {
        let (tap, reader) = tap::world_tap();
        let p = Pipeline::try_start_tapped(&PipelineParams::default(), Some(&tap)).unwrap();
        let mut frames = Vec::new();
        for id in 0..20u64 {
            let f = if id == 4 {
                flags::POSE_LOST
            } else {
                flags::INTERPOLATED
            };
            let mut fr = frame(id, id as f64 * 0.002, f);
            // One point out of range: the filter drops it, so does the tap.
            fr.points[7].point_in_scanner = [0.0, 0.0, 50.0];
            frames.push(fr.clone());
            p.submit(fr).unwrap();
        }
        let fusion = p.finish().unwrap();
        assert_eq!(fusion.fused_ids.len(), 19);
        let mut seen = BTreeMap::new();
        while let Some(t) = reader.try_recv() {
            seen.insert(t.header.frame_id, (t.validated, t.points_in_world.to_vec()));
            reader.recycle(t);
        }
        assert_eq!(seen.len(), 20);
        assert_eq!(tap.skipped(), 0);
        for f in &frames {
            let (validated, points) = &seen[&f.header.frame_id];
            if f.header.frame_id == 4 {
                assert!(!validated && points.is_empty());
                continue;
            }
            assert!(validated);
            let world_from_scanner = f.header.world_from_scanner.to_isometry();
            let want: Vec<[f32; 3]> = f
                .points
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != 7)
                .map(|(_, p)| {
                    let [x, y, z] = p.point_in_scanner.map(f64::from);
                    let w = world_from_scanner * nalgebra::Point3::new(x, y, z);
                    [w.x as f32, w.y as f32, w.z as f32]
                })
                .collect();
            assert_eq!(points, &want, "frame {}", f.header.frame_id);
        }
    }

    /// A slow frame followed by many quick ones: the quick ones overtake it
    /// and wait in accumulate for it. Held frames must not keep the point
    /// buffers the slow one still needs (this used to hang).
    #[test]
    fn overtaken_frames_do_not_starve_the_slow_one() {
        let params = PipelineParams {
            workers: 2,
            queue_depth: 1,
            sample_queue_depth: 1,
            ..PipelineParams::default()
        };
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let p = Pipeline::try_start(&params).unwrap();
            for round in 0..20u64 {
                let base = round * 100;
                let mut slow = frame(base, 0.0, flags::INTERPOLATED);
                slow.points = (0..MAX_POINTS)
                    .map(|i| ScanPoint {
                        point_in_scanner: [i as f32 * 1e-5 - 0.1, 0.0, 0.3],
                        intensity: 100,
                        flags: 0,
                    })
                    .collect();
                slow.header.point_count = MAX_POINTS as u32;
                p.submit(slow).unwrap();
                for id in base + 1..base + 100 {
                    let mut quick = frame(id, id as f64 * 1e-4, flags::INTERPOLATED);
                    quick.points.truncate(8);
                    quick.header.point_count = 8;
                    p.submit(quick).unwrap();
                }
            }
            let _ = done_tx.send(p.finish().unwrap().fused_ids.len());
        });
        let fused = done_rx
            .recv_timeout(std::time::Duration::from_secs(60))
            .expect("the pipeline hung");
        assert_eq!(fused, 2000);
    }

    /// One sweep over fresh surface (nothing earlier to check it against:
    /// the map check cannot judge it), with a stretch whose tracker pose
    /// reads 2 mm off along the optical axis: the arm's joints give it
    /// away, it is rejected and counted, the rest is fused.
    #[test]
    fn a_mis_posed_stretch_first_to_cover_its_patch_is_caught_by_the_arm() {
        let world_from_base =
            nalgebra::Isometry3::new(Vector3::new(3.0, -1.0, 0.0), Vector3::z() * 0.7);
        let mis_posed = 200..330u64;
        let mut params = PipelineParams::default();
        params.pose_check.enabled = true;
        let p = Pipeline::try_start(&params).unwrap();
        for id in 0..600u64 {
            let mut f = frame(id, 0.0, flags::INTERPOLATED | flags::ARM_POSE);
            let base_from_scanner = nalgebra::Isometry3::new(
                Vector3::new(0.6, id as f64 * 5e-4, 1.0),
                Vector3::new(0.0, std::f64::consts::PI, 0.0),
            );
            let error = if mis_posed.contains(&id) {
                nalgebra::Isometry3::translation(0.0, 0.0, 0.002)
            } else {
                nalgebra::Isometry3::identity()
            };
            f.header.world_from_scanner =
                Pose3::from_isometry(&(world_from_base * base_from_scanner * error));
            f.header.base_from_scanner = Pose3::from_isometry(&base_from_scanner);
            f.header.step = 5;
            f.header.host_time_ns = 1_000_000_000 + id * 3_333_333;
            p.submit(f).unwrap();
        }
        let fusion = p.finish().unwrap();
        let s = fusion.summary();
        assert_eq!(s["pose_check"]["rejected"], 130, "{s}");
        assert_eq!(s["pose_check"]["agree"], 470, "{s}");
        assert_eq!(s["map_check"]["misposed_rejected"], 0, "{s}");
        assert!(fusion.fused_ids.iter().all(|id| !mis_posed.contains(id)));
        assert_eq!(fusion.fused_ids.len(), 470);
        let min_rejected = s["pose_check"]["min_offset_rejected_mm"].as_f64().unwrap();
        assert!((min_rejected - 2.0).abs() < 1e-3, "{min_rejected}");
        // Without arm poses the same frames go unchecked and are fused.
        let p = Pipeline::try_start(&params).unwrap();
        for id in 0..50u64 {
            p.submit(frame(id, id as f64 * 5e-4, flags::INTERPOLATED))
                .unwrap();
        }
        let s = p.finish().unwrap().summary();
        assert_eq!(s["pose_check"]["unchecked"], 50, "{s}");
        assert_eq!(s["frames"]["fused"], 50, "{s}");
    }

    #[test]
    fn bad_voxel_is_refused() {
        let params = PipelineParams {
            voxel_m: 0.0,
            ..PipelineParams::default()
        };
        assert!(matches!(
            Pipeline::<OwnedFrame>::try_start(&params),
            Err(PipelineError::BadVoxel(_))
        ));
        assert!(PipelineParams::default().max_frames_held() <= service::FRAMES_MAX_BORROWED);
    }
}
