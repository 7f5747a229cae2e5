//! The live state the operator page shows: a snapshot the pipeline (or the
//! command bridge) replaces under a brief lock and the server clones.

use super::coverage::{COVERED_SHARE, CoverageRegions};
use super::lidar::encode_lidar;
use serde::Serialize;
use std::sync::{Arc, Mutex, PoisonError};

/// Most points in the decimated cloud sent to the page.
pub const MAX_CLOUD_POINTS: usize = 300_000;

/// Binary cloud magic (`MSC1`, then `u32` count, then `count` × 3 `f32`).
pub const CLOUD_MAGIC: &[u8; 4] = b"MSC1";
/// Binary mesh magic (`MSM1`, `u32` vertices, `u32` triangles, vertices ×
/// 3 `f32`, triangles × 3 `u32`).
pub const MESH_MAGIC: &[u8; 4] = b"MSM1";

/// Mission status as rt-control last reported it.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct MissionStatus {
    /// Mission name (from the command line or the plan).
    pub name: String,
    /// rt-control's phase (`running`, `done`, …) or `unknown`.
    pub phase: String,
    /// `none`, `stopping` or `held` (only while running: a fault while
    /// held shows as `faulted`, not `held`).
    pub pause: String,
    /// rt-control has faults latched (the robot stops or has stopped).
    pub faulted: bool,
    /// rt-control answered the last status request.
    pub rt_connected: bool,
    /// Why not, or the last note.
    pub rt_message: String,
    /// Steps completed.
    pub steps_done: u32,
    /// Steps in total.
    pub steps_total: u32,
    /// Time the mission has been running, s (paused time included).
    pub elapsed_s: f64,
    /// Of `elapsed_s`, the time paused, s.
    pub paused_s: f64,
    /// Estimated time to the end, s: the mean active (not paused) time per
    /// finished step times the steps left.
    pub remaining_s: Option<f64>,
}

/// A named group of consecutive mission steps (a base station).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StationSpan {
    /// Name shown on the page.
    pub name: String,
    /// Steps in this station.
    pub steps: u32,
}

/// Progress of one station.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StationProgress {
    /// Name.
    pub name: String,
    /// Steps done in this station.
    pub steps_done: u32,
    /// Steps in this station.
    pub steps_total: u32,
    /// Estimated time until this station is finished, s.
    pub remaining_s: Option<f64>,
}

/// Live counters.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Counters {
    /// Frames received by the pipeline.
    pub frames: u64,
    /// Frames fused into the map.
    pub fused: u64,
    /// Frames rejected by validation (pose lost, duplicate, …).
    pub rejected: u64,
    /// Frame ids never received (dropped before the pipeline).
    pub missing: u64,
    /// Frames dropped: rejected plus missing.
    pub drops: u64,
    /// Frames the live view skipped because it was behind (the pipeline
    /// got them all the same).
    pub preview_skipped: u64,
    /// Control cycles that started a period or more late.
    pub cycle_overruns: u64,
    /// Faults latched in rt-control.
    pub faults: u64,
    /// Control cycles run.
    pub cycles: u64,
}

/// One pipeline stage's counters.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct StageCounter {
    /// Stage name (`receive`, `validate`, `filter`, `transform`, `accumulate`).
    pub name: String,
    /// Frames the stage finished.
    pub items: u64,
    /// Its input queue depth when last sampled.
    pub queue_depth: u64,
    /// Its input queue capacity.
    pub queue_capacity: u64,
}

/// The answer to the last operator command.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CommandAck {
    /// Command name.
    pub command: String,
    /// Accepted by rt-control.
    pub accepted: bool,
    /// rt-control's note or reason.
    pub message: String,
    /// rt-control's phase when it answered.
    pub phase: String,
    /// Sequence number.
    pub seq: u64,
}

/// Everything the page polls as JSON.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Snapshot {
    /// Mission status.
    pub mission: MissionStatus,
    /// Per-station progress.
    pub stations: Vec<StationProgress>,
    /// Counters.
    pub counters: Counters,
    /// Per-stage counters of the running pipeline (empty without one).
    pub stages: Vec<StageCounter>,
    /// `world_from_base` x, y (m), theta (rad).
    pub world_from_base: [f64; 3],
    /// Scanner position in the world, m, when known.
    pub scanner_in_world: Option<[f64; 3]>,
    /// Fraction of the design surface covered so far.
    pub coverage_fraction: Option<f64>,
    /// Coverage regions of the part (`/api/coverage/regions`), 0 without a part.
    pub coverage_regions: usize,
    /// Regions at least half covered.
    pub covered_regions: usize,
    /// Changes whenever `/api/coverage` changes.
    pub coverage_version: u64,
    /// LiDAR scans placed in the world so far.
    pub lidar_scans: u64,
    /// Points of the accumulated LiDAR map (`/api/lidar`).
    pub lidar_map_points: usize,
    /// Changes whenever `/api/lidar` changes.
    pub lidar_version: u64,
    /// Points in the decimated cloud (`/api/cloud`).
    pub cloud_points: usize,
    /// Changes whenever the cloud changes (the page refetches then).
    pub cloud_version: u64,
    /// Triangles of the part mesh (`/api/part`), 0 when none.
    pub part_triangles: usize,
    /// The inspection report is in the report directory.
    pub report_ready: bool,
    /// The last operator command and its answer.
    pub last_command: Option<CommandAck>,
}

/// Station progress from the overall step count and the station spans
/// (one station for the whole mission when there are none).
pub fn station_progress(
    spans: &[StationSpan],
    steps_done: u32,
    steps_total: u32,
    seconds_per_step: Option<f64>,
) -> Vec<StationProgress> {
    let whole = [StationSpan {
        name: "mission".into(),
        steps: steps_total,
    }];
    let spans = if spans.is_empty() { &whole[..] } else { spans };
    let mut first = 0u32;
    spans
        .iter()
        .map(|s| {
            let done = steps_done.saturating_sub(first).min(s.steps);
            let end = first.saturating_add(s.steps);
            let remaining_steps = end.saturating_sub(steps_done);
            first = end;
            StationProgress {
                name: s.name.clone(),
                steps_done: done,
                steps_total: s.steps,
                remaining_s: seconds_per_step.map(|t| t * f64::from(remaining_steps)),
            }
        })
        .collect()
}

/// The shared live state (cheap to clone: an `Arc`).
#[derive(Debug, Default)]
pub struct LiveState {
    snapshot: Mutex<Arc<Snapshot>>,
    cloud: Mutex<Arc<Vec<u8>>>,
    part: Mutex<Arc<Vec<u8>>>,
    coverage_regions: Mutex<Arc<Vec<u8>>>,
    coverage: Mutex<Arc<Vec<u8>>>,
    lidar: Mutex<Arc<Vec<u8>>>,
    spans: Mutex<Vec<StationSpan>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic elsewhere while holding the lock leaves valid data (every
    // writer replaces whole values), so a poisoned lock is still usable.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl LiveState {
    /// An empty state.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// The newest snapshot (an `Arc` clone under a brief lock).
    pub fn snapshot(&self) -> Arc<Snapshot> {
        lock(&self.snapshot).clone()
    }

    /// Changes the snapshot: `f` edits a copy, which then replaces it. The
    /// lock is held only for the swap, so the server never delays a writer
    /// for longer than an `Arc` clone.
    pub fn update(&self, f: impl FnOnce(&mut Snapshot)) {
        let mut next = (*self.snapshot()).clone();
        f(&mut next);
        *lock(&self.snapshot) = Arc::new(next);
    }

    /// The station spans used for per-station progress.
    pub fn set_stations(&self, spans: Vec<StationSpan>) {
        *lock(&self.spans) = spans;
    }

    /// Recomputes per-station progress from the mission status.
    pub fn refresh_stations(&self) {
        let spans = lock(&self.spans).clone();
        self.update(|s| {
            let (done, total) = (s.mission.steps_done, s.mission.steps_total);
            // Paused time says nothing about how long the steps take.
            let active = (s.mission.elapsed_s - s.mission.paused_s).max(0.0);
            let per_step = (done > 0).then(|| active / f64::from(done));
            s.mission.remaining_s = per_step.map(|t| t * f64::from(total.saturating_sub(done)));
            s.stations = station_progress(&spans, done, total, per_step);
        });
    }

    /// Replaces the decimated cloud (points in the world frame, m); at most
    /// [`MAX_CLOUD_POINTS`] are kept, evenly spaced.
    pub fn set_cloud(&self, points_in_world: &[[f32; 3]]) {
        let step = points_in_world.len().div_ceil(MAX_CLOUD_POINTS).max(1);
        let kept: Vec<&[f32; 3]> = points_in_world
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .step_by(step)
            .collect();
        let mut bytes = Vec::with_capacity(8 + kept.len() * 12);
        bytes.extend_from_slice(CLOUD_MAGIC);
        bytes.extend_from_slice(&(kept.len() as u32).to_le_bytes());
        for p in &kept {
            for v in *p {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        *lock(&self.cloud) = Arc::new(bytes);
        self.update(|s| {
            s.cloud_points = kept.len();
            s.cloud_version += 1;
        });
    }

    /// The cloud as served by `/api/cloud`.
    pub fn cloud(&self) -> Arc<Vec<u8>> {
        lock(&self.cloud).clone()
    }

    /// Replaces the part mesh (vertices in the world frame, m).
    pub fn set_part(&self, vertices: &[[f64; 3]], triangles: &[[u32; 3]]) {
        let mut bytes = Vec::with_capacity(12 + vertices.len() * 12 + triangles.len() * 12);
        bytes.extend_from_slice(MESH_MAGIC);
        bytes.extend_from_slice(&(vertices.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&(triangles.len() as u32).to_le_bytes());
        for v in vertices {
            for c in v {
                #[allow(clippy::cast_possible_truncation)]
                bytes.extend_from_slice(&(*c as f32).to_le_bytes());
            }
        }
        for t in triangles {
            for i in t {
                bytes.extend_from_slice(&i.to_le_bytes());
            }
        }
        *lock(&self.part) = Arc::new(bytes);
        self.update(|s| s.part_triangles = triangles.len());
    }

    /// The part as served by `/api/part` (empty when none).
    pub fn part(&self) -> Arc<Vec<u8>> {
        lock(&self.part).clone()
    }

    /// Sets the part's coverage regions (the `MSR1` map, sent once) and
    /// an all-uncovered first update.
    pub fn set_coverage_regions(&self, regions: &CoverageRegions) {
        *lock(&self.coverage_regions) = Arc::new(regions.encode_regions());
        let none = vec![0.0; regions.len()];
        *lock(&self.coverage) = Arc::new(regions.encode_coverage(&none, 0.0));
        self.update(|s| {
            s.coverage_regions = regions.len();
            s.covered_regions = 0;
            s.coverage_version += 1;
        });
    }

    /// Replaces the coverage (per-region shares and the whole fraction).
    pub fn set_coverage(&self, regions: &CoverageRegions, shares: &[f32], fraction: f64) {
        *lock(&self.coverage) = Arc::new(regions.encode_coverage(shares, fraction));
        let covered = shares.iter().filter(|&&s| s >= COVERED_SHARE).count();
        self.update(|s| {
            s.coverage_fraction = Some(fraction);
            s.covered_regions = covered;
            s.coverage_version += 1;
        });
    }

    /// The region map as served by `/api/coverage/regions` (empty when none).
    pub fn coverage_regions(&self) -> Arc<Vec<u8>> {
        lock(&self.coverage_regions).clone()
    }

    /// The coverage as served by `/api/coverage` (empty when no part).
    pub fn coverage(&self) -> Arc<Vec<u8>> {
        lock(&self.coverage).clone()
    }

    /// Replaces the LiDAR view: the last scan and the map (world, m).
    pub fn set_lidar(&self, scan: &[[f32; 3]], map: &[[f32; 3]], scans: u64) {
        *lock(&self.lidar) = Arc::new(encode_lidar(scan, map));
        self.update(|s| {
            s.lidar_scans = scans;
            s.lidar_map_points = map.len();
            s.lidar_version += 1;
        });
    }

    /// The LiDAR view as served by `/api/lidar` (empty before the first scan).
    pub fn lidar(&self) -> Arc<Vec<u8>> {
        lock(&self.lidar).clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stations_split_the_steps() {
        let spans = vec![
            StationSpan {
                name: "a".into(),
                steps: 3,
            },
            StationSpan {
                name: "b".into(),
                steps: 2,
            },
        ];
        let p = station_progress(&spans, 4, 5, Some(2.0));
        assert_eq!((p[0].steps_done, p[0].remaining_s), (3, Some(0.0)));
        assert_eq!((p[1].steps_done, p[1].remaining_s), (1, Some(2.0)));
        let whole = station_progress(&[], 1, 4, None);
        assert_eq!(whole.len(), 1);
        assert_eq!(whole[0].steps_total, 4);
        assert_eq!(whole[0].remaining_s, None);
    }

    #[test]
    fn time_remaining_leaves_paused_time_out() {
        let state = LiveState::new();
        state.update(|s| {
            s.mission.steps_done = 2;
            s.mission.steps_total = 4;
            s.mission.elapsed_s = 100.0;
            s.mission.paused_s = 80.0;
        });
        state.refresh_stations();
        // 20 s active for 2 steps: 10 s per step, 2 left.
        assert_eq!(state.snapshot().mission.remaining_s, Some(20.0));
    }

    #[test]
    fn cloud_is_decimated_and_versioned() {
        let state = LiveState::new();
        let pts: Vec<[f32; 3]> = (0..(MAX_CLOUD_POINTS * 2 + 10))
            .map(|i| [i as f32, 0.0, 1.0])
            .collect();
        state.set_cloud(&pts);
        let s = state.snapshot();
        assert!(s.cloud_points <= MAX_CLOUD_POINTS, "{}", s.cloud_points);
        assert!(s.cloud_points > MAX_CLOUD_POINTS / 2);
        assert_eq!(s.cloud_version, 1);
        let bytes = state.cloud();
        assert_eq!(&bytes[..4], CLOUD_MAGIC);
        assert_eq!(bytes.len(), 8 + 12 * s.cloud_points);
        state.set_cloud(&[[f32::NAN, 0.0, 0.0], [1.0, 2.0, 3.0]]);
        assert_eq!(state.snapshot().cloud_points, 1);
        assert_eq!(state.snapshot().cloud_version, 2);
    }
}
