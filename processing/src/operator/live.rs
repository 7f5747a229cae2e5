//! The live feed of `processing serve`: what the operator page (and the
//! Foxglove stream) show while the pipeline runs.
//!
//! The live view is a reader of the pipeline's own [`WorldTap`]
//! ([`crate::pipeline::tap`]): the transform stage hands it each validated
//! frame's kept points, already in the world and thinned to
//! [`TAP_POINTS`], and the validate stage the header of each frame it
//! rejects. So the view shows what the pipeline fuses, where the pipeline
//! put it, and no decision of its own about which frames count. The tap
//! never waits; a frame the live thread has no buffer for is only counted
//! as skipped.
//!
//! The live thread ([`LiveFeed::spawn`]) shows each frame's line, keeps a
//! coarse preview grid of the validated points (one mean per
//! [`LiveOptions::preview_voxel_m`] cell, at most [`MAX_CLOUD_POINTS`]
//! cells, [`CellMeans`]), and publishes into [`LiveState`] at bounded
//! rates: the counters of the running pipeline ([`LiveFeed::set_pipeline`])
//! every [`LiveOptions::counters_every`], the decimated cloud every
//! [`LiveOptions::cloud_every`] when it changed (and to the sinks again
//! every five of those when it did not), the coverage of the part
//! every [`LiveOptions::coverage_every`] (the whole fraction and each
//! region's share of the part, [`super::coverage`]). A frame shows as soon
//! as the transform stage is done with it, before the accumulate stage's
//! pose and map checks judge it.
//!
//! It also subscribes to rt-control's robot state and LiDAR services
//! (iceoryx2, [`mobiscan_shared::ipc`]) for the pose, the phase and steps when the
//! command link is not there, and the LiDAR scans, which it places in the
//! world at the base pose of their time and accumulates into a map
//! ([`super::lidar`]), published every [`LiveOptions::lidar_every`].
//! Everything it sees also goes to the [`LiveSink`]s (the Foxglove
//! server).
//!
//! ```
//! use mobiscan_processing::operator::LiveState;
//! use mobiscan_processing::operator::live::{LiveFeed, LiveOptions};
//! use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
//! use mobiscan_shared::frame::{FrameHeader, ScanPoint, flags};
//! use mobiscan_shared::pose::Pose3;
//! use std::time::Duration;
//! let state = LiveState::new();
//! let options = LiveOptions {
//!     cloud_every: Duration::from_millis(10),
//!     subscribe_robot: false,
//!     ..LiveOptions::default()
//! };
//! let feed = LiveFeed::spawn(state.clone(), options, Vec::new()).unwrap();
//! // The running pipeline feeds the live view through the tap.
//! let pipeline = Pipeline::try_start_tapped(&PipelineParams::default(), Some(feed.tap())).unwrap();
//! let points: Vec<ScanPoint> = (0..100)
//!     .map(|i| ScanPoint { point_in_scanner: [(i as f32 + 0.5) * 1e-3, 0.0, 0.3], ..ScanPoint::default() })
//!     .collect();
//! let header = FrameHeader {
//!     flags: flags::INTERPOLATED,
//!     point_count: 100,
//!     pose_quality: 1.0,
//!     world_from_scanner: Pose3::from_xyz_rpy([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
//!     ..FrameHeader::default()
//! };
//! pipeline.submit(OwnedFrame { header, points }).unwrap();
//! let t0 = std::time::Instant::now();
//! while state.snapshot().cloud_points == 0 {
//!     assert!(t0.elapsed() < Duration::from_secs(20));
//!     std::thread::sleep(Duration::from_millis(10));
//! }
//! assert_eq!(state.snapshot().scanner_in_world, Some([1.0, 0.0, 0.0]));
//! // 10 cm of line in 5 mm preview cells.
//! assert_eq!(state.snapshot().cloud_points, 20);
//! pipeline.finish().unwrap();
//! ```

use super::cell_means::{Added, CellMeans};
use super::coverage::{CoverageRegions, MAX_REGIONS};
use super::lidar::{LidarWorld, MAX_GAP_NS, MAX_MAP_TURN_RATE, PoseHistory};
use super::state::{Counters, LiveState, MAX_CLOUD_POINTS, StageCounter};
use crate::pipeline::stats::PipelineStats;
use crate::pipeline::tap::{self, TAP_QUEUE, TapReader, TappedFrame, WorldTap};
use crossbeam::channel::RecvTimeoutError;
use mobiscan_algorithms::inspect::analysis::coverage;
use mobiscan_algorithms::mesh::TriangleMesh;
use mobiscan_shared::command::phase;
use mobiscan_shared::frame::{FrameHeader, LidarScanMsg, RobotState};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

pub use crate::pipeline::tap::TAP_POINTS;

/// Where the live thread sends what it sees besides [`LiveState`] (the
/// Foxglove server). Called on the live thread only; an implementation must
/// not block for long (it delays the next snapshot, never the pipeline).
pub trait LiveSink: Send {
    /// A frame's scan line in the world (the tapped points, none for a
    /// frame the pipeline rejected), with the pose.
    fn scan_line(&mut self, header: &FrameHeader, points_in_world: &[[f32; 3]]);
    /// The decimated fused cloud, world, m.
    fn cloud(&mut self, points_in_world: &[[f32; 3]]);
    /// rt-control's robot state.
    fn robot(&mut self, state: &RobotState);
    /// A LiDAR scan, with the base pose at the scan's time
    /// (`world_from_base` `[x, y, θ]`, interpolated between robot states)
    /// and the LiDAR's mounting (`base_from_lidar` `[x, y, yaw]`).
    fn lidar(&mut self, scan: &LidarScanMsg, world_from_base: [f64; 3], base_from_lidar: [f64; 3]);
    /// The accumulated LiDAR map (world, m), at most every
    /// [`LiveOptions::lidar_every`] when it changed.
    fn lidar_map(&mut self, _points_in_world: &[[f32; 3]]) {}
    /// Coverage on the design surface: each region's centre (world, m) and
    /// covered share, with every coverage update.
    fn coverage(&mut self, _centroids: &[[f64; 3]], _shares: &[f32]) {}
    /// Called every turn of the live thread (at least every 50 ms), for
    /// work of the sink's own (re-sending static content).
    fn tick(&mut self) {}
}

/// What the live thread does and how often.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    /// Preview grid cell, m (coarser than the fusion voxel: it is for eyes).
    pub preview_voxel_m: f64,
    /// Counters into the snapshot this often.
    pub counters_every: Duration,
    /// The cloud into the snapshot (and the sinks) at most this often.
    pub cloud_every: Duration,
    /// Coverage of the part recomputed at most this often.
    pub coverage_every: Duration,
    /// The part (world frame, m), for coverage.
    pub part: Option<Arc<TriangleMesh>>,
    /// A design-surface sample counts as covered with a preview point this close, m.
    pub coverage_radius_m: f64,
    /// Design-surface samples for the live coverage, at most (the
    /// report's definition, [`mobiscan_algorithms::inspect::analysis::coverage`]).
    pub coverage_samples: usize,
    /// Most coverage regions sent per update ([`CoverageRegions`]).
    pub max_coverage_regions: usize,
    /// Subscribe to rt-control's robot state and LiDAR services.
    pub subscribe_robot: bool,
    /// The LiDAR's mounting on the base, `[x, y, yaw]` (m, rad): the
    /// robot configuration's `lidar.base_from_lidar`.
    pub base_from_lidar: [f64; 3],
    /// LiDAR map cell, m.
    pub lidar_cell_m: f64,
    /// Most LiDAR map cells.
    pub lidar_max_cells: usize,
    /// The LiDAR scan and map into the snapshot (and the sinks) at most this often.
    pub lidar_every: Duration,
}

impl Default for LiveOptions {
    fn default() -> Self {
        Self {
            preview_voxel_m: 0.005,
            counters_every: Duration::from_millis(250),
            cloud_every: Duration::from_secs(1),
            coverage_every: Duration::from_secs(5),
            part: None,
            coverage_radius_m: 0.01,
            coverage_samples: 20_000,
            max_coverage_regions: MAX_REGIONS,
            subscribe_robot: true,
            base_from_lidar: [0.0; 3],
            lidar_cell_m: 0.05,
            lidar_max_cells: 100_000,
            lidar_every: Duration::from_millis(500),
        }
    }
}

/// The running pipeline's counters, for the live thread.
type PipelineSlot = Mutex<Option<(Arc<PipelineStats>, [usize; 5])>>;

/// The feed; stops and joins its thread on drop.
#[derive(Debug)]
pub struct LiveFeed {
    tap: WorldTap,
    pipeline: Arc<PipelineSlot>,
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl LiveFeed {
    /// Starts the live thread publishing into `state` (and `sinks`).
    ///
    /// # Errors
    /// The thread could not be started.
    pub fn spawn(
        state: Arc<LiveState>,
        options: LiveOptions,
        sinks: Vec<Box<dyn LiveSink>>,
    ) -> std::io::Result<Self> {
        let (tap, reader) = tap::world_tap();
        let pipeline: Arc<PipelineSlot> = Arc::new(Mutex::new(None));
        let stop = Arc::new(AtomicBool::new(false));
        let lidar = LidarWorld::new(
            options.base_from_lidar,
            options.lidar_cell_m,
            options.lidar_max_cells,
        );
        let preview_voxel_m = options.preview_voxel_m;
        let mut worker = Worker {
            state,
            regions: None,
            poses: PoseHistory::new(),
            pending: Vec::with_capacity(PENDING_SCANS),
            lidar,
            lidar_changed: false,
            lidar_unplaced: 0,
            options,
            sinks,
            pipeline: pipeline.clone(),
            skipped: tap.clone(),
            preview: CellMeans::new(preview_voxel_m, MAX_CLOUD_POINTS),
            changed: false,
            coverage_stale: false,
        };
        let stop_flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("operator-live".into())
            .spawn(move || worker.run(&reader, &stop_flag))?;
        Ok(Self {
            tap,
            pipeline,
            stop,
            handle: Some(handle),
        })
    }

    /// The tap to start the pipeline with
    /// ([`crate::pipeline::Pipeline::try_start_tapped`]): what it hands
    /// over is what the live view shows.
    pub fn tap(&self) -> &WorldTap {
        &self.tap
    }

    /// The counters of the pipeline now running (replaced per mission).
    pub fn set_pipeline(&self, stats: Arc<PipelineStats>, capacities: [usize; 5]) {
        *self.pipeline.lock().unwrap_or_else(PoisonError::into_inner) = Some((stats, capacities));
    }

    /// Frames not shown because the live thread was behind.
    pub fn skipped(&self) -> u64 {
        self.tap.skipped()
    }
}

impl Drop for LiveFeed {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// An unchanged preview cloud goes to the sinks again every this many
/// [`LiveOptions::cloud_every`].
const CLOUD_RESEND: u32 = 5;

/// LiDAR scans that may wait for the robot state after them.
const PENDING_SCANS: usize = 8;

struct Worker {
    state: Arc<LiveState>,
    regions: Option<CoverageRegions>,
    poses: PoseHistory,
    pending: Vec<LidarScanMsg>,
    lidar: LidarWorld,
    lidar_changed: bool,
    lidar_unplaced: u64,
    options: LiveOptions,
    sinks: Vec<Box<dyn LiveSink>>,
    pipeline: Arc<PipelineSlot>,
    /// The tap's skip counter.
    skipped: WorldTap,
    preview: CellMeans<3>,
    changed: bool,
    coverage_stale: bool,
}

/// rt-control's robot state and LiDAR subscribers (ports stay on the
/// thread that made them).
struct RobotPorts {
    _node: iceoryx2::node::Node<mobiscan_shared::ipc::Ipc>,
    state: iceoryx2::port::subscriber::Subscriber<mobiscan_shared::ipc::Ipc, RobotState, ()>,
    lidar: iceoryx2::port::subscriber::Subscriber<mobiscan_shared::ipc::Ipc, LidarScanMsg, ()>,
}

fn open_robot_ports() -> Result<RobotPorts, String> {
    let node = mobiscan_shared::ipc::node("mobiscan-operator-live").map_err(|e| e.to_string())?;
    let state = mobiscan_shared::ipc::state_service(&node)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .create()
        .map_err(|e| format!("robot state subscriber: {e}"))?;
    let lidar = mobiscan_shared::ipc::lidar_service(&node)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .create()
        .map_err(|e| format!("LiDAR subscriber: {e}"))?;
    Ok(RobotPorts {
        _node: node,
        state,
        lidar,
    })
}

impl Worker {
    fn run(&mut self, reader: &TapReader, stop: &AtomicBool) {
        if let Some(part) = &self.options.part {
            self.state.set_part(part.vertices(), part.triangles());
            let regions = CoverageRegions::new(part, self.options.max_coverage_regions);
            self.state.set_coverage_regions(&regions);
            self.regions = Some(regions);
        }
        let ports = if self.options.subscribe_robot {
            match open_robot_ports() {
                Ok(p) => Some(p),
                Err(e) => {
                    tracing::warn!("operator live view: no robot state or LiDAR: {e}");
                    None
                }
            }
        } else {
            None
        };
        let mut last_counters = Instant::now();
        let mut last_cloud = Instant::now();
        let mut last_cloud_resent = last_cloud;
        let mut last_coverage: Option<Instant> = None;
        let mut last_lidar = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            match reader.recv_timeout(Duration::from_millis(50)) {
                Ok(frame) => {
                    self.take(&frame);
                    reader.recycle(frame);
                    // Everything else waiting, up to one pool's worth.
                    for _ in 0..TAP_QUEUE {
                        let Some(frame) = reader.try_recv() else {
                            break;
                        };
                        self.take(&frame);
                        reader.recycle(frame);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if let Some(p) = &ports {
                self.poll_robot(p);
            }
            for sink in &mut self.sinks {
                sink.tick();
            }
            if last_counters.elapsed() >= self.options.counters_every {
                last_counters = Instant::now();
                self.publish_counters();
            }
            if self.changed && last_cloud.elapsed() >= self.options.cloud_every {
                last_cloud = Instant::now();
                last_cloud_resent = last_cloud;
                self.publish_cloud();
            } else if !self.preview.is_empty()
                && last_cloud_resent.elapsed() >= CLOUD_RESEND * self.options.cloud_every
            {
                // Unchanged, sent again to the sinks: a subscriber that
                // joined late, or whose server dropped the message while
                // it lagged behind the scan lines, still gets the cloud.
                last_cloud_resent = Instant::now();
                let points = self.centroids();
                for sink in &mut self.sinks {
                    sink.cloud(&points);
                }
            }
            if self.coverage_stale
                && last_coverage.is_none_or(|t| t.elapsed() >= self.options.coverage_every)
            {
                last_coverage = Some(Instant::now());
                self.publish_coverage();
            }
            if self.lidar_changed && last_lidar.elapsed() >= self.options.lidar_every {
                last_lidar = Instant::now();
                self.publish_lidar();
            }
        }
    }

    fn take(&mut self, frame: &TappedFrame) {
        let h = &frame.header;
        for sink in &mut self.sinks {
            sink.scan_line(h, &frame.points_in_world);
        }
        let t = h.world_from_scanner.to_isometry().translation.vector;
        self.state
            .update(|s| s.scanner_in_world = Some([t.x, t.y, t.z]));
        if !frame.validated {
            return;
        }
        for p in &frame.points_in_world {
            if self.preview.add(p.map(f64::from)) == Added::NewCell {
                self.changed = true;
                self.coverage_stale = true;
            }
        }
    }

    fn poll_robot(&mut self, ports: &RobotPorts) {
        let mut newest: Option<RobotState> = None;
        while let Ok(Some(sample)) = ports.state.receive() {
            let r = *sample.payload();
            self.poses.push(&r);
            newest = Some(r);
        }
        if let Some(r) = newest {
            for sink in &mut self.sinks {
                sink.robot(&r);
            }
            self.state.update(|s| {
                s.world_from_base = r.world_from_base;
                // The command link (when there) also knows the pause state
                // and the steps in total: it wins.
                if !s.mission.rt_connected {
                    s.mission.phase = phase::name(r.phase).to_string();
                    s.mission.steps_done = r.steps_done;
                }
            });
        }
        while let Ok(Some(sample)) = ports.lidar.receive() {
            self.take_lidar(sample.payload());
        }
        self.place_pending();
    }

    /// A scan waits for the robot state after it (the queue is fixed: when
    /// full, the oldest goes).
    fn take_lidar(&mut self, scan: &LidarScanMsg) {
        if self.pending.len() >= PENDING_SCANS {
            self.pending.remove(0);
            self.lidar_unplaced += 1;
        }
        self.pending.push(*scan);
    }

    /// Places every waiting scan a robot state after it brackets; drops
    /// those no state can bracket any more.
    fn place_pending(&mut self) {
        let Some(newest) = self.poses.newest() else {
            return;
        };
        let mut i = 0;
        while i < self.pending.len() {
            let t = self.pending[i].host_time_ns;
            if t > newest {
                if t - newest > MAX_GAP_NS {
                    // Stamped far ahead of any state: never bracketed.
                    self.pending.remove(i);
                    self.lidar_unplaced += 1;
                } else {
                    i += 1;
                }
                continue;
            }
            let scan = self.pending.remove(i);
            match self.poses.at(t) {
                Some(world_from_base) => self.place(&scan, world_from_base),
                None => self.lidar_unplaced += 1,
            }
        }
    }

    fn place(&mut self, scan: &LidarScanMsg, world_from_base: [f64; 3]) {
        // A turning base smears the map (see `lidar`): map only when still enough.
        let steady = self
            .poses
            .turn_rate(scan.host_time_ns)
            .is_some_and(|w| w <= MAX_MAP_TURN_RATE);
        self.lidar.place(scan, world_from_base, steady);
        self.lidar_changed = true;
        let base_from_lidar = self.lidar.base_from_lidar();
        for sink in &mut self.sinks {
            sink.lidar(scan, world_from_base, base_from_lidar);
        }
    }

    fn publish_lidar(&mut self) {
        self.lidar_changed = false;
        let map = self.lidar.map_points();
        self.state
            .set_lidar(self.lidar.scan(), &map, self.lidar.scans());
        for sink in &mut self.sinks {
            sink.lidar_map(&map);
        }
        if self.lidar_unplaced > 0 || self.lidar.dropped_full() > 0 {
            tracing::debug!(
                "operator live view: {} LiDAR scans without a base pose, {} returns not mapped (map full)",
                self.lidar_unplaced,
                self.lidar.dropped_full()
            );
        }
    }

    fn publish_counters(&self) {
        let slot = self
            .pipeline
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        let skipped = self.skipped.skipped();
        let Some((stats, caps)) = slot else { return };
        let ld = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let stage = |name: &str, s: &crate::pipeline::stats::StageStats, cap: usize| StageCounter {
            name: name.to_string(),
            items: ld(&s.items),
            queue_depth: ld(&s.queue_depth),
            queue_capacity: cap as u64,
        };
        let stages = vec![
            stage("receive", &stats.receive, caps[0]),
            stage("validate", &stats.validate, caps[1]),
            stage("filter", &stats.filter, caps[2]),
            stage("transform", &stats.transform, caps[3]),
            stage("accumulate", &stats.accumulate, caps[4]),
        ];
        let rejected = stats.rejected_total();
        let missing = ld(&stats.missing_ids);
        self.state.update(|s| {
            s.counters = Counters {
                frames: ld(&stats.frames_in),
                fused: ld(&stats.frames_fused),
                rejected,
                missing,
                drops: rejected + missing,
                preview_skipped: skipped,
                ..s.counters
            };
            s.stages = stages;
        });
    }

    fn centroids(&self) -> Vec<[f32; 3]> {
        #[allow(clippy::cast_possible_truncation)]
        self.preview.means().map(|m| m.map(|v| v as f32)).collect()
    }

    fn publish_cloud(&mut self) {
        self.changed = false;
        let points = self.centroids();
        self.state.set_cloud(&points);
        for sink in &mut self.sinks {
            sink.cloud(&points);
        }
        if self.preview.refused() > 0 {
            tracing::debug!(
                "operator live view: preview grid full, {} points not shown",
                self.preview.refused()
            );
        }
    }

    fn publish_coverage(&mut self) {
        self.coverage_stale = false;
        let (Some(part), Some(regions)) = (self.options.part.clone(), self.regions.as_ref()) else {
            return;
        };
        let points: Vec<[f64; 3]> = self.centroids().iter().map(|p| p.map(f64::from)).collect();
        let r = self.options.coverage_radius_m;
        let c = coverage(&part, &points, r, r, self.options.coverage_samples);
        let shares = regions.shares(&c);
        self.state.set_coverage(regions, &shares, c.fraction);
        for sink in &mut self.sinks {
            sink.coverage(regions.centroids(), &shares);
        }
    }
}
