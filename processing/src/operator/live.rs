//! The live feed of `processing serve`: what the operator page (and the
//! Foxglove stream) show while the pipeline runs.
//!
//! The receive loop hands every frame to [`LiveFeed::offer`] before it
//! submits it to the pipeline. `offer` never waits and never allocates: it
//! takes a preallocated buffer from a pool (`try_recv`), copies the header
//! and at most [`TAP_POINTS`] evenly spaced points, and passes it on with
//! `try_send`; when the live thread is behind, the pool is empty and the
//! frame is only counted as skipped. The pipeline's frames are untouched.
//!
//! The live thread ([`LiveFeed::spawn`]) moves the tapped points into the
//! world, keeps a coarse preview grid (one centroid per
//! [`LiveOptions::preview_voxel_m`] cell, at most [`MAX_CLOUD_POINTS`]
//! cells), and publishes into [`LiveState`] at bounded rates: the counters
//! of the running pipeline ([`LiveFeed::set_pipeline`]) every
//! [`LiveOptions::counters_every`], the decimated cloud every
//! [`LiveOptions::cloud_every`] when it changed, the coverage of the part
//! every [`LiveOptions::coverage_every`] (the whole fraction and each
//! region's share of the part, [`super::coverage`]). It also subscribes to
//! rt-control's robot state and LiDAR services (iceoryx2,
//! [`mobiscan_shared::ipc`]) for the pose, the phase and steps when the
//! command link is not there, and the LiDAR scans, which it places in the
//! world at the base pose of their time and accumulates into a map
//! ([`super::lidar`]), published every [`LiveOptions::lidar_every`].
//! Everything it sees also goes to the [`LiveSink`]s (the Foxglove
//! server).
//!
//! ```
//! use mobiscan_processing::operator::LiveState;
//! use mobiscan_processing::operator::live::{LiveFeed, LiveOptions};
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
//! let points: Vec<ScanPoint> = (0..100)
//!     .map(|i| ScanPoint { point_in_scanner: [i as f32 * 1e-2, 0.0, 0.3], ..ScanPoint::default() })
//!     .collect();
//! let header = FrameHeader {
//!     flags: flags::INTERPOLATED,
//!     point_count: 100,
//!     world_from_scanner: Pose3::from_xyz_rpy([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
//!     ..FrameHeader::default()
//! };
//! assert!(feed.offer(&header, &points));
//! let t0 = std::time::Instant::now();
//! while state.snapshot().cloud_points == 0 {
//!     assert!(t0.elapsed() < Duration::from_secs(20));
//!     std::thread::sleep(Duration::from_millis(10));
//! }
//! assert_eq!(state.snapshot().scanner_in_world, Some([1.0, 0.0, 0.0]));
//! assert_eq!(state.snapshot().cloud_points, 100);
//! ```

use super::coverage::{CoverageRegions, MAX_REGIONS};
use super::lidar::{LidarWorld, MAX_GAP_NS, MAX_MAP_TURN_RATE, PoseHistory};
use super::state::{Counters, LiveState, MAX_CLOUD_POINTS, StageCounter};
use crate::pipeline::stats::PipelineStats;
use crossbeam::channel::{Receiver, RecvTimeoutError, Sender, TrySendError};
use mobiscan_algorithms::inspect::analysis::coverage;
use mobiscan_algorithms::mesh::TriangleMesh;
use mobiscan_shared::command::phase;
use mobiscan_shared::frame::{FrameHeader, LidarScanMsg, RobotState, ScanPoint, flags};
use nalgebra::Point3;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

/// Most points copied from one frame for the live view.
pub const TAP_POINTS: usize = 512;
/// Frames that may wait for the live thread (the pool's size).
pub const TAP_QUEUE: usize = 64;

/// A frame as the live thread sees it: the header and a few of its points.
#[derive(Debug, Clone)]
pub struct Tap {
    /// The frame's header.
    pub header: FrameHeader,
    /// Evenly spaced points of the frame, in the scanner frame.
    pub points_in_scanner: Vec<[f32; 3]>,
}

/// Where the live thread sends what it sees besides [`LiveState`] (the
/// Foxglove server). Called on the live thread only; an implementation must
/// not block for long (it delays the next snapshot, never the pipeline).
pub trait LiveSink: Send {
    /// A frame's scan line in the world (the tapped points), with the pose.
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
    taps: Sender<Box<Tap>>,
    pool: Receiver<Box<Tap>>,
    pipeline: Arc<PipelineSlot>,
    skipped: Arc<AtomicU64>,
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
        let (taps, taps_rx) = crossbeam::channel::bounded::<Box<Tap>>(TAP_QUEUE);
        let (pool_tx, pool) = crossbeam::channel::bounded::<Box<Tap>>(TAP_QUEUE);
        for _ in 0..TAP_QUEUE {
            // The pool has room for exactly TAP_QUEUE buffers.
            let _ = pool_tx.try_send(Box::new(Tap {
                header: FrameHeader::default(),
                points_in_scanner: Vec::with_capacity(TAP_POINTS),
            }));
        }
        let pipeline: Arc<PipelineSlot> = Arc::new(Mutex::new(None));
        let skipped = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let lidar = LidarWorld::new(
            options.base_from_lidar,
            options.lidar_cell_m,
            options.lidar_max_cells,
        );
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
            skipped: skipped.clone(),
            grid: HashMap::new(),
            grid_full: 0,
            changed: false,
            coverage_stale: false,
            line: Vec::with_capacity(TAP_POINTS),
        };
        let stop_flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("operator-live".into())
            .spawn(move || worker.run(&taps_rx, &pool_tx, &stop_flag))?;
        Ok(Self {
            taps,
            pool,
            pipeline,
            skipped,
            stop,
            handle: Some(handle),
        })
    }

    /// Offers a frame to the live view; `false` when it was skipped (the
    /// live thread is behind). Never blocks, never allocates.
    pub fn offer(&self, header: &FrameHeader, points: &[ScanPoint]) -> bool {
        let Ok(mut tap) = self.pool.try_recv() else {
            self.skipped.fetch_add(1, Ordering::Relaxed);
            return false;
        };
        tap.header = *header;
        tap.points_in_scanner.clear();
        let stride = points.len().div_ceil(TAP_POINTS).max(1);
        tap.points_in_scanner.extend(
            points
                .iter()
                .step_by(stride)
                .map(|p| p.point_in_scanner)
                .filter(|p| p.iter().all(|v| v.is_finite()) && p[2] > 0.0),
        );
        match self.taps.try_send(tap) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                // The buffer is lost to the pool only when the thread is
                // gone; a full queue cannot happen (as many buffers as slots).
                self.skipped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// The counters of the pipeline now running (replaced per mission).
    pub fn set_pipeline(&self, stats: Arc<PipelineStats>, capacities: [usize; 5]) {
        *self.pipeline.lock().unwrap_or_else(PoisonError::into_inner) = Some((stats, capacities));
    }

    /// Frames not shown because the live thread was behind.
    pub fn skipped(&self) -> u64 {
        self.skipped.load(Ordering::Relaxed)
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

/// One preview cell: sum of the points and their count.
type Cell = ([f64; 3], u32);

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
    skipped: Arc<AtomicU64>,
    grid: HashMap<[i32; 3], Cell>,
    grid_full: u64,
    changed: bool,
    coverage_stale: bool,
    line: Vec<[f32; 3]>,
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
    fn run(&mut self, taps: &Receiver<Box<Tap>>, pool: &Sender<Box<Tap>>, stop: &AtomicBool) {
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
        let mut last_coverage: Option<Instant> = None;
        let mut last_lidar = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            match taps.recv_timeout(Duration::from_millis(50)) {
                Ok(tap) => {
                    self.take(&tap);
                    let _ = pool.try_send(tap);
                    // Everything else waiting, up to one pool's worth.
                    for _ in 0..TAP_QUEUE {
                        let Ok(tap) = taps.try_recv() else { break };
                        self.take(&tap);
                        let _ = pool.try_send(tap);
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
                self.publish_cloud();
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

    fn take(&mut self, tap: &Tap) {
        let h = &tap.header;
        if !h.world_from_scanner.is_valid() {
            return;
        }
        let world_from_scanner = h.world_from_scanner.to_isometry();
        self.line.clear();
        for p in &tap.points_in_scanner {
            let [x, y, z] = p.map(f64::from);
            let point_in_world = world_from_scanner * Point3::new(x, y, z);
            #[allow(clippy::cast_possible_truncation)]
            self.line.push([
                point_in_world.x as f32,
                point_in_world.y as f32,
                point_in_world.z as f32,
            ]);
        }
        for sink in &mut self.sinks {
            sink.scan_line(h, &self.line);
        }
        let t = world_from_scanner.translation.vector;
        self.state
            .update(|s| s.scanner_in_world = Some([t.x, t.y, t.z]));
        // Only frames the pipeline would fuse go into the preview cloud.
        if h.flags & flags::INTERPOLATED == 0 || h.flags & flags::NOT_FUSABLE != 0 {
            return;
        }
        let edge = self.options.preview_voxel_m.max(1e-4);
        for p in &self.line {
            let key = p.map(|v| (f64::from(v) / edge).floor());
            if key.iter().any(|k| k.abs() > f64::from(i32::MAX - 1)) {
                continue;
            }
            #[allow(clippy::cast_possible_truncation)]
            let key = key.map(|k| k as i32);
            let full = self.grid.len() >= MAX_CLOUD_POINTS;
            match self.grid.get_mut(&key) {
                Some(cell) => {
                    for (s, v) in cell.0.iter_mut().zip(p) {
                        *s += f64::from(*v);
                    }
                    cell.1 += 1;
                }
                None if full => self.grid_full += 1,
                None => {
                    self.grid.insert(key, (p.map(f64::from), 1));
                    self.changed = true;
                    self.coverage_stale = true;
                }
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
        let skipped = self.skipped.load(Ordering::Relaxed);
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
        self.grid
            .values()
            .map(|(sum, n)| sum.map(|v| (v / f64::from(*n)) as f32))
            .collect()
    }

    fn publish_cloud(&mut self) {
        self.changed = false;
        let points = self.centroids();
        self.state.set_cloud(&points);
        for sink in &mut self.sinks {
            sink.cloud(&points);
        }
        if self.grid_full > 0 {
            tracing::debug!(
                "operator live view: preview grid full, {} points not shown",
                self.grid_full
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
