//! The LiDAR in the world, for the operator page and the Foxglove stream:
//! each scan placed by the base pose *at the scan's time* (interpolated
//! between the robot states that bracket it, as `processing survey` does)
//! and the LiDAR's mounting (`lidar.base_from_lidar` of the robot
//! configuration), and an accumulated map of the returns: one point per
//! grid cell, at most a fixed number of cells.
//!
//! A scan is stamped when rt-control passes it on (tens of ms after the
//! LiDAR took it), so while the base turns its heading at the stamp is off
//! by the turn rate times that delay: at 10 m, 0.5 rad/s and 20 ms a wall
//! lands 10 cm away. Only scans taken while the base turns slower than
//! [`MAX_MAP_TURN_RATE`] go into the map; every scan is still shown as the
//! latest.
//!
//! Robot states arrive at ~50 Hz and scans at ~10 Hz on separate services,
//! so a scan can arrive before the state that follows it: it waits (in a
//! queue of fixed size) until a later state brackets it, and is dropped
//! when none does within [`MAX_GAP_NS`].
//!
//! ```
//! use mobiscan_processing::operator::lidar::{LidarWorld, PoseHistory};
//! use mobiscan_shared::frame::{LidarScanMsg, RobotState};
//! let mut poses = PoseHistory::new();
//! poses.push(&RobotState { host_time_ns: 1_000, world_from_base: [1.0, 0.0, 0.0], ..RobotState::default() });
//! poses.push(&RobotState { host_time_ns: 3_000, world_from_base: [3.0, 0.0, 0.0], ..RobotState::default() });
//! let at = poses.at(2_000).unwrap();
//! assert!((at[0] - 2.0).abs() < 1e-12);
//! // A beam straight ahead (angle 0), 1.5 m: the LiDAR 0.5 m ahead of the base.
//! let mut scan = LidarScanMsg { host_time_ns: 2_000, count: 1, range_max: 10.0, ..LidarScanMsg::default() };
//! scan.ranges_mm[0] = 1500;
//! let mut world = LidarWorld::new([0.5, 0.0, 0.0], 0.05, 1000);
//! let points = world.place(&scan, at, true);
//! assert!((points[0][0] - 4.0).abs() < 1e-6 && points[0][1].abs() < 1e-6);
//! assert_eq!(world.map_points().len(), 1);
//! ```

use super::cell_means::CellMeans;
use mobiscan_shared::frame::{LidarScanMsg, RobotState};

/// Robot states kept for interpolation (~5 s at 50 Hz).
pub const POSE_HISTORY: usize = 256;
/// Robot states further apart than this do not bracket a scan, ns (the
/// survey's default).
pub const MAX_GAP_NS: u64 = mobiscan_algorithms::survey::DEFAULT_MAX_GAP_NS;
/// Binary LiDAR magic (`MSL1`, `u32` scan points, `u32` map points, then
/// (scan + map) × 3 `f32`, world, m).
pub const LIDAR_MAGIC: &[u8; 4] = b"MSL1";
/// Scans taken while the base turns faster than this (rad/s) are left out
/// of the map (see the module documentation).
pub const MAX_MAP_TURN_RATE: f64 = 0.05;
/// Over how long the turn rate is measured, ns.
pub const TURN_WINDOW_NS: u64 = 100_000_000;
/// Height the LiDAR's points are drawn at, m (its scan plane; the
/// configuration gives its mounting in the plane only).
pub const DRAW_HEIGHT_M: f32 = 0.05;

/// The newest robot states, in time order, in a ring of fixed size.
#[derive(Debug, Clone)]
pub struct PoseHistory {
    ring: Vec<(u64, [f64; 3])>,
    next: usize,
}

impl Default for PoseHistory {
    fn default() -> Self {
        Self::new()
    }
}

impl PoseHistory {
    /// An empty history (allocated once).
    pub fn new() -> Self {
        Self {
            ring: Vec::with_capacity(POSE_HISTORY),
            next: 0,
        }
    }

    /// Adds a state (ignored when older than the newest, or not finite).
    pub fn push(&mut self, state: &RobotState) {
        if !state.world_from_base.iter().all(|v| v.is_finite())
            || self.newest().is_some_and(|t| state.host_time_ns < t)
        {
            return;
        }
        let entry = (state.host_time_ns, state.world_from_base);
        if self.ring.len() < POSE_HISTORY {
            self.ring.push(entry);
        } else {
            self.ring[self.next] = entry;
            self.next = (self.next + 1) % POSE_HISTORY;
        }
    }

    /// The base's turn rate around `t` (rad/s), from the pose
    /// [`TURN_WINDOW_NS`] before it; `None` when the history does not reach
    /// back that far.
    pub fn turn_rate(&self, t: u64) -> Option<f64> {
        let now = self.at(t)?;
        let before = self.at(t.checked_sub(TURN_WINDOW_NS)?)?;
        let pi = std::f64::consts::PI;
        let d = (now[2] - before[2] + pi).rem_euclid(std::f64::consts::TAU) - pi;
        #[allow(clippy::cast_precision_loss)]
        Some(d.abs() / (TURN_WINDOW_NS as f64 * 1e-9))
    }

    /// Time of the newest state.
    pub fn newest(&self) -> Option<u64> {
        self.get(self.ring.len().checked_sub(1)?).map(|e| e.0)
    }

    fn get(&self, i: usize) -> Option<&(u64, [f64; 3])> {
        // Past the newest entry: nothing (a full ring would wrap round to
        // its oldest entry otherwise).
        if i >= self.ring.len() {
            return None;
        }
        if self.ring.len() < POSE_HISTORY {
            self.ring.get(i)
        } else {
            self.ring.get((self.next + i) % POSE_HISTORY)
        }
    }

    /// `world_from_base` `[x, y, θ]` at `t`, interpolated between the two
    /// states that bracket it (linear in x, y, the short way round in θ);
    /// `None` outside the history or across a gap over [`MAX_GAP_NS`].
    pub fn at(&self, t: u64) -> Option<[f64; 3]> {
        let n = self.ring.len();
        // Binary search over the ring in time order.
        let (mut lo, mut hi) = (0usize, n);
        while lo < hi {
            let mid = usize::midpoint(lo, hi);
            if self.get(mid)?.0 < t {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        let b = self.get(lo)?;
        if b.0 == t {
            return Some(b.1);
        }
        let a = self.get(lo.checked_sub(1)?)?;
        mobiscan_algorithms::survey::interpolate_base_pose(*a, *b, t, MAX_GAP_NS)
    }
}

/// Scans placed in the world and the accumulated map.
#[derive(Debug, Clone)]
pub struct LidarWorld {
    base_from_lidar: [f64; 3],
    map: CellMeans<2>,
    scan: Vec<[f32; 3]>,
    scans: u64,
}

impl LidarWorld {
    /// Scans from a LiDAR mounted at `base_from_lidar` `[x, y, yaw]`; the
    /// map keeps one point (the mean of its returns) per `cell_m` cell, at
    /// most `max_cells`.
    pub fn new(base_from_lidar: [f64; 3], cell_m: f64, max_cells: usize) -> Self {
        Self {
            base_from_lidar,
            map: CellMeans::new(cell_m.max(1e-3), max_cells),
            scan: Vec::with_capacity(mobiscan_shared::frame::LIDAR_BEAMS),
            scans: 0,
        }
    }

    /// The mounting, `[x, y, yaw]`.
    pub fn base_from_lidar(&self) -> [f64; 3] {
        self.base_from_lidar
    }

    /// Places `scan` taken with the base at `world_from_base` `[x, y, θ]`:
    /// its returns in the world, at [`DRAW_HEIGHT_M`], added to the map when
    /// `map` is set.
    pub fn place(
        &mut self,
        scan: &LidarScanMsg,
        world_from_base: [f64; 3],
        map: bool,
    ) -> &[[f32; 3]] {
        let [bx, by, bt] = world_from_base;
        let [lx, ly, lyaw] = self.base_from_lidar;
        let (s, c) = bt.sin_cos();
        let origin = [bx + c * lx - s * ly, by + s * lx + c * ly];
        let heading = bt + lyaw;
        let n = (scan.count as usize).min(scan.ranges_mm.len());
        self.scan.clear();
        self.scans += 1;
        for (i, &mm) in scan.ranges_mm[..n].iter().enumerate() {
            let r = f64::from(mm) * 1e-3;
            if mm == 0 || (scan.range_max > 0.0 && r > f64::from(scan.range_max)) {
                continue;
            }
            #[allow(clippy::cast_precision_loss)]
            let angle =
                heading + f64::from(scan.angle_min) + i as f64 * f64::from(scan.angle_increment);
            let point_in_world = [origin[0] + r * angle.cos(), origin[1] + r * angle.sin()];
            #[allow(clippy::cast_possible_truncation)]
            self.scan.push([
                point_in_world[0] as f32,
                point_in_world[1] as f32,
                DRAW_HEIGHT_M,
            ]);
            if map {
                self.map.add(point_in_world);
            }
        }
        &self.scan
    }

    /// The last scan placed, world.
    pub fn scan(&self) -> &[[f32; 3]] {
        &self.scan
    }

    /// Scans placed.
    pub fn scans(&self) -> u64 {
        self.scans
    }

    /// Returns not mapped because the map was full.
    pub fn dropped_full(&self) -> u64 {
        self.map.refused()
    }

    /// The map: one point per cell (the mean of its returns), world.
    pub fn map_points(&self) -> Vec<[f32; 3]> {
        #[allow(clippy::cast_possible_truncation)]
        self.map
            .means()
            .map(|m| [m[0] as f32, m[1] as f32, DRAW_HEIGHT_M])
            .collect()
    }
}

/// The page's binary LiDAR view (`MSL1`): the last scan and the map.
pub fn encode_lidar(scan: &[[f32; 3]], map: &[[f32; 3]]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(12 + 12 * (scan.len() + map.len()));
    bytes.extend_from_slice(LIDAR_MAGIC);
    #[allow(clippy::cast_possible_truncation)]
    {
        bytes.extend_from_slice(&(scan.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&(map.len() as u32).to_le_bytes());
    }
    for p in scan.iter().chain(map) {
        for v in p {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    bytes
}

/// Points in the world, m.
pub type WorldPoints = Vec<[f32; 3]>;

/// Reads an `MSL1` view: the scan and the map; `None` when malformed.
pub fn decode_lidar(bytes: &[u8]) -> Option<(WorldPoints, WorldPoints)> {
    if bytes.get(..4)? != LIDAR_MAGIC {
        return None;
    }
    let s = u32::from_le_bytes(bytes.get(4..8)?.try_into().ok()?) as usize;
    let m = u32::from_le_bytes(bytes.get(8..12)?.try_into().ok()?) as usize;
    let end = 12usize.checked_add(s.checked_add(m)?.checked_mul(12)?)?;
    let body = bytes.get(12..end)?;
    let points: Vec<[f32; 3]> = body
        .chunks_exact(12)
        .map(|c| {
            let f =
                |k: usize| f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]]);
            [f(0), f(1), f(2)]
        })
        .collect();
    let (scan, map) = points.split_at(s);
    Some((scan.to_vec(), map.to_vec()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(t: u64, pose: [f64; 3]) -> RobotState {
        RobotState {
            host_time_ns: t,
            world_from_base: pose,
            ..RobotState::default()
        }
    }

    #[test]
    fn the_ring_keeps_the_newest_and_interpolates_across_the_wrap() {
        let mut h = PoseHistory::new();
        for i in 0..(POSE_HISTORY as u64 + 10) {
            #[allow(clippy::cast_precision_loss)]
            h.push(&state(i * 1000, [i as f64, 0.0, 0.0]));
        }
        assert_eq!(h.newest(), Some((POSE_HISTORY as u64 + 9) * 1000));
        // The oldest ten fell out of the ring.
        assert!(h.at(5_000).is_none());
        let p = h.at(100_500).unwrap();
        assert!((p[0] - 100.5).abs() < 1e-12, "{p:?}");
        assert!(h.at(u64::MAX).is_none());
        // A gap over the limit brackets nothing.
        h.push(&state(10_000_000_000, [0.0; 3]));
        assert!(h.at(9_000_000_000).is_none());
        // Older and non-finite states are ignored.
        h.push(&state(1, [f64::NAN; 3]));
        assert_eq!(h.newest(), Some(10_000_000_000));
    }

    #[test]
    fn a_scan_at_a_turned_base_lands_where_the_obstacle_is() {
        // Base at (2, 1) facing +y; LiDAR 0.45 m ahead of the base centre;
        // a return 1 m straight ahead of the LiDAR: (2, 2.45).
        let mut w = LidarWorld::new([0.45, 0.0, 0.0], 0.05, 10);
        let mut scan = LidarScanMsg {
            count: 3,
            angle_min: -0.1,
            angle_increment: 0.1,
            range_max: 5.0,
            ..LidarScanMsg::default()
        };
        scan.ranges_mm[..3].copy_from_slice(&[0, 1000, 9000]);
        let pts = w
            .place(&scan, [2.0, 1.0, std::f64::consts::FRAC_PI_2], true)
            .to_vec();
        assert_eq!(pts.len(), 1, "no return and beyond range_max are left out");
        assert!((pts[0][0] - 2.0).abs() < 1e-5 && (pts[0][1] - 2.45).abs() < 1e-5);
        let bytes = encode_lidar(&pts, &w.map_points());
        let (s, m) = decode_lidar(&bytes).unwrap();
        assert_eq!((s.len(), m.len()), (1, 1));
        assert!(decode_lidar(&bytes[..bytes.len() - 1]).is_none());
        // Shown, not mapped.
        w.place(&scan, [0.0, 0.0, 0.0], false);
        assert_eq!(w.scan().len(), 1);
        assert_eq!(w.map_points().len(), 1);
    }

    #[test]
    fn the_turn_rate_comes_from_the_history() {
        let mut h = PoseHistory::new();
        for i in 0..20u64 {
            #[allow(clippy::cast_precision_loss)]
            h.push(&state(i * 20_000_000, [0.0, 0.0, 0.5 * (i as f64) * 0.02]));
        }
        let w = h.turn_rate(300_000_000).unwrap();
        assert!((w - 0.5).abs() < 1e-9, "{w}");
        assert!(h.turn_rate(50_000_000).is_none());
    }
}
