//! Frame-to-map check: is a frame where the surface already measured says
//! it should be?
//!
//! The tracker stamps every frame, and on a real robot a tracker glitch, a
//! clock step or a vibration now and then mis-poses one — or a whole
//! sweep. Such a frame is not an outlier the SOR could see: it is a piece
//! of surface, consistently a few millimetres off. Like KISS-ICP, which
//! judges every scan against its local map, each frame is tested against
//! the fused map *of the sweeps before its own* (a mis-posed sweep agrees
//! with itself): for a sample of its points, the distance to the plane
//! fitted through the map's voxel centroids around it; the frame's offset
//! is the median of those distances (unsigned: a scan line across a curved
//! part sees normals of every direction). A frame whose offset exceeds
//! `max_offset_m` is rejected and counted; one with too little overlap
//! with earlier sweeps cannot be judged and is counted as unchecked.
//!
//! The check runs on the accumulate thread, in frame order (the pipeline
//! restores it after the parallel stages), so it decides the same in every
//! run; fusion itself stays order-independent integer accumulation.
//!
//! ```
//! use mobiscan_processing::pipeline::map_check::{MapCheck, MapCheckParams, Verdict};
//! use mobiscan_processing::pipeline::voxel::{VoxelMap, VoxelPoint};
//! let v = 0.002;
//! // The map: a plane z = 0 sampled every 0.5 mm.
//! let mut map = VoxelMap::new(v);
//! for i in 0..200 {
//!     for j in 0..200 {
//!         let p = [f64::from(i) * 5e-4, f64::from(j) * 5e-4, 0.0];
//!         map.add(&VoxelPoint::try_from_world(p, v, 100).unwrap());
//!     }
//! }
//! // A scan line across it, 3 mm too high.
//! let line: Vec<VoxelPoint> = (0..400)
//!     .map(|i| VoxelPoint::try_from_world([0.01 + f64::from(i) * 2e-4, 0.05, 0.003], v, 100).unwrap())
//!     .collect();
//! let mut check = MapCheck::new(MapCheckParams::default());
//! let Verdict::Misposed { offset_m } = check.judge(&map, &line) else { panic!() };
//! assert!((offset_m - 0.003).abs() < 2e-4, "{offset_m}");
//! ```

use super::voxel::{OFFSET_BITS, VoxelAcc, VoxelMap, VoxelPoint};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Settings (`pipeline.map_check` in the robot configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapCheckParams {
    /// Check frames at all.
    pub enabled: bool,
    /// A frame whose median distance to the map exceeds this is mis-posed, m.
    pub max_offset_m: f64,
    /// Sampled points with a map plane needed to judge a frame.
    pub min_overlap: usize,
    /// Every `stride`-th point of a frame is sampled.
    pub stride: usize,
    /// Map voxels searched around a point, per axis and side, in the
    /// second look at a frame the first (±1 voxel) could not judge: the
    /// largest offset found is about `search_voxels` voxel edges (3: 6 mm
    /// at 2 mm voxels).
    pub search_voxels: i32,
    /// The second look samples every `stride × wide_stride_factor`-th
    /// point (a wide search costs up to (2·search_voxels+1)³ lookups).
    pub wide_stride_factor: usize,
    /// A pause between frames longer than this starts a new sweep, ns.
    pub sweep_gap_ns: u64,
}

impl Default for MapCheckParams {
    fn default() -> Self {
        Self {
            enabled: true,
            max_offset_m: 3e-4,
            min_overlap: 12,
            stride: 8,
            search_voxels: 3,
            wide_stride_factor: 4,
            sweep_gap_ns: 50_000_000,
        }
    }
}

/// What the check says of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Too little overlap with earlier sweeps to judge.
    Unchecked,
    /// On the map within `max_offset_m`.
    Consistent {
        /// Median distance to the map, m.
        offset_m: f64,
    },
    /// Off the map by more than `max_offset_m`.
    Misposed {
        /// Median distance to the map, m.
        offset_m: f64,
    },
}

/// The check's reusable state (scratch buffers, allocated once).
#[derive(Debug)]
pub struct MapCheck {
    params: MapCheckParams,
    residuals: Vec<f64>,
}

const SCALE: f64 = (1u64 << OFFSET_BITS) as f64;

impl MapCheck {
    /// A check with these settings.
    pub fn new(params: MapCheckParams) -> Self {
        Self {
            params,
            residuals: Vec::with_capacity(1024),
        }
    }

    /// The settings.
    pub fn params(&self) -> &MapCheckParams {
        &self.params
    }

    /// Judges a frame's points (in world voxel form) against `map`: first
    /// within ±1 voxel, which judges every frame near the surface; a frame
    /// that finds too little there is looked at again within
    /// ±`search_voxels`, on fewer points, so that a frame several
    /// millimetres off (which finds no surface within a voxel) is caught
    /// rather than passed as unchecked.
    pub fn judge(&mut self, map: &VoxelMap, points: &[VoxelPoint]) -> Verdict {
        let p = self.params;
        let near = self.judge_within(map, points, p.stride.max(1), 1);
        if near != Verdict::Unchecked || p.search_voxels <= 1 {
            return near;
        }
        let stride = p.stride.max(1) * p.wide_stride_factor.max(1);
        self.judge_within(map, points, stride, p.search_voxels)
    }

    fn judge_within(
        &mut self,
        map: &VoxelMap,
        points: &[VoxelPoint],
        stride: usize,
        radius: i32,
    ) -> Verdict {
        let p = self.params;
        self.residuals.clear();
        for q in points.iter().step_by(stride) {
            if let Some(r) = residual(map, q, radius) {
                self.residuals.push(r);
            }
        }
        if self.residuals.len() < p.min_overlap.max(1) {
            return Verdict::Unchecked;
        }
        let mid = self.residuals.len() / 2;
        let (_, median, _) = self.residuals.select_nth_unstable_by(mid, f64::total_cmp);
        let offset_m = *median * map.voxel_m();
        if offset_m.abs() > p.max_offset_m {
            Verdict::Misposed { offset_m }
        } else {
            Verdict::Consistent { offset_m }
        }
    }
}

/// Whether the voxel was seen from the far side of the surface from where
/// `q` was seen: the other face of a part thinner than the search cube (a
/// blade's trailing edge), which `q`'s own face must not be measured
/// against. Unknown directions (zero) never exclude.
fn seen_from_the_other_side(acc: &VoxelAcc, q: &VoxelPoint) -> bool {
    let dot: i64 = (0..3)
        .map(|k| i64::from(acc.view_sum[k]) * i64::from(q.view[k]))
        .sum();
    dot < 0
}

/// Distance of `q` from the map's surface, in voxel edges (`None` where
/// the map has no surface under it, within a voxel edge across): along the
/// normal of the plane fitted through the centroids around it, measured
/// from the centroid nearest to `q` (not from their mean: across a 6 mm
/// patch of a 15 mm leading-edge radius the plane misses the surface by
/// 0.3 mm, across the 1 mm to the nearest centroid by 0.03 mm). Searches
/// cubes of growing radius and fits the first one that holds enough
/// centroids.
fn residual(map: &VoxelMap, q: &VoxelPoint, max_radius: i32) -> Option<f64> {
    // Everything relative to q's voxel corner, in voxel edges: small numbers.
    let q_rel = Vector3::new(
        f64::from(q.offset[0]) / SCALE,
        f64::from(q.offset[1]) / SCALE,
        f64::from(q.offset[2]) / SCALE,
    );
    for radius in 1..=max_radius.max(1) {
        let mut n = 0u32;
        let mut sum = Vector3::zeros();
        let mut outer = Matrix3::zeros();
        let mut nearest = (f64::INFINITY, Vector3::zeros());
        for dx in -radius..=radius {
            for dy in -radius..=radius {
                for dz in -radius..=radius {
                    let key = [q.key[0] + dx, q.key[1] + dy, q.key[2] + dz];
                    let Some(acc) = map.get(key) else { continue };
                    if seen_from_the_other_side(acc, q) {
                        continue;
                    }
                    let c = acc.count as f64;
                    let centroid = Vector3::new(
                        f64::from(dx) + (acc.sum[0] as f64 / c + 0.5) / SCALE,
                        f64::from(dy) + (acc.sum[1] as f64 / c + 0.5) / SCALE,
                        f64::from(dz) + (acc.sum[2] as f64 / c + 0.5) / SCALE,
                    );
                    n += 1;
                    sum += centroid;
                    outer += centroid * centroid.transpose();
                    let d2 = (centroid - q_rel).norm_squared();
                    if d2 < nearest.0 {
                        nearest = (d2, centroid);
                    }
                }
            }
        }
        if n < 6 {
            continue;
        }
        let nf = f64::from(n);
        let mean = sum / nf;
        let cov = outer / nf - mean * mean.transpose();
        let eig = SymmetricEigen::new(cov);
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let (l0, l1) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
        // A plane: flat across, spread along. Edges, corners and stray
        // voxels are skipped rather than judged.
        if l1 <= 0.0 || l0 > 0.05 * l1 {
            return None;
        }
        let normal: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
        let d = q_rel - nearest.1;
        let along = normal.dot(&d);
        // Beside the map rather than off it: a point past the edge of the
        // earlier sweeps finds their edge a few millimetres away across
        // the surface, where the part's curvature alone reads as an
        // offset. Judged only what lies over the map.
        if (d - normal * along).norm() > 1.0 {
            return None;
        }
        return Some(along.abs());
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane_map(v: f64, tilt: f64) -> VoxelMap {
        let mut map = VoxelMap::new(v);
        for i in 0..240 {
            for j in 0..240 {
                let (x, y) = (f64::from(i) * 4e-4, f64::from(j) * 4e-4);
                let p = [x, y, 0.5 + tilt * x];
                map.add(&VoxelPoint::try_from_world(p, v, 1).unwrap());
            }
        }
        map
    }

    fn line(v: f64, tilt: f64, offset: f64, noise: f64) -> Vec<VoxelPoint> {
        let mut s = 7u64;
        (0..2000)
            .map(|i| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let e = ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * noise;
                let x = 0.005 + f64::from(i) * 4e-5;
                let n = (1.0 + tilt * tilt).sqrt();
                // Offset along the plane's normal.
                let p = [
                    x - tilt / n * (offset + e),
                    0.048,
                    0.5 + tilt * x + (offset + e) / n,
                ];
                VoxelPoint::try_from_world(p, v, 1).unwrap()
            })
            .collect()
    }

    /// A scan line across a cylinder of 15 mm radius (a blade's leading
    /// edge), on the map, reads well under the threshold; 1 mm off, it is
    /// found.
    #[test]
    fn curved_surfaces_are_not_offsets() {
        let v = 0.002;
        let r = 0.015;
        let mut map = VoxelMap::new(v);
        for i in 0..400 {
            for j in 0..120 {
                let a = std::f64::consts::PI * f64::from(i) / 400.0;
                let y = f64::from(j) * 4e-4;
                let p = [0.1 + r * a.cos(), y, 0.5 + r * a.sin()];
                map.add(&VoxelPoint::try_from_world(p, v, 1).unwrap());
            }
        }
        let ring = |dr: f64| -> Vec<VoxelPoint> {
            (0..1500)
                .map(|i| {
                    let a = std::f64::consts::PI * (0.1 + 0.8 * f64::from(i) / 1500.0);
                    let p = [0.1 + (r + dr) * a.cos(), 0.0241, 0.5 + (r + dr) * a.sin()];
                    VoxelPoint::try_from_world(p, v, 1).unwrap()
                })
                .collect()
        };
        let mut check = MapCheck::new(MapCheckParams::default());
        match check.judge(&map, &ring(0.0)) {
            Verdict::Consistent { offset_m } => assert!(offset_m < 1e-4, "{offset_m}"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            check.judge(&map, &ring(1e-3)),
            Verdict::Misposed { .. }
        ));
    }

    /// A frame that runs off the edge of the map onto a curved surface the
    /// map has not seen reads as on the map (the part beyond the edge is
    /// not judged), and 1 mm off it as off.
    #[test]
    fn frames_running_off_the_map_edge() {
        let v = 0.002;
        let r = 0.05;
        let mut map = VoxelMap::new(v);
        // The map covers the cylinder's first third only.
        for i in 0..300 {
            for j in 0..120 {
                let a = std::f64::consts::FRAC_PI_2 * f64::from(i) / 900.0;
                let p = [0.1 + r * a.cos(), f64::from(j) * 4e-4, 0.5 + r * a.sin()];
                map.add(&VoxelPoint::try_from_world(p, v, 1).unwrap());
            }
        }
        let ring = |dr: f64| -> Vec<VoxelPoint> {
            (0..1500)
                .map(|i| {
                    let a = std::f64::consts::FRAC_PI_2 * f64::from(i) / 1500.0;
                    let p = [0.1 + (r + dr) * a.cos(), 0.0241, 0.5 + (r + dr) * a.sin()];
                    VoxelPoint::try_from_world(p, v, 1).unwrap()
                })
                .collect()
        };
        let mut check = MapCheck::new(MapCheckParams::default());
        match check.judge(&map, &ring(0.0)) {
            Verdict::Consistent { offset_m } => assert!(offset_m < 5e-5, "{offset_m}"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            check.judge(&map, &ring(1.5e-3)),
            Verdict::Misposed { .. }
        ));
    }

    /// A part thinner than the search cube (a blade's trailing edge, here
    /// two faces 0.6 mm apart) of which the map has one face so far: the
    /// first frames of the other face are not judged against it (without
    /// view directions they read 0.6 mm off and were rejected), while
    /// frames of the mapped face still are, on it and 1 mm off it.
    #[test]
    fn the_far_face_of_a_thin_part_is_not_the_surface() {
        let v = 0.002;
        let half = 3e-4;
        let mut map = VoxelMap::new(v);
        for i in 0..240 {
            for j in 0..240 {
                let (x, y) = (f64::from(i) * 4e-4, f64::from(j) * 4e-4);
                let p = [x, y, 0.5 + half];
                let scanner = [x, y, 0.8];
                map.add(
                    &VoxelPoint::try_from_world(p, v, 1)
                        .unwrap()
                        .seen_from(p, scanner),
                );
            }
        }
        let face = |z: f64, scanner_z: f64, with_view: bool| -> Vec<VoxelPoint> {
            (0..2000)
                .map(|i| {
                    let p = [0.005 + f64::from(i) * 4e-5, 0.0481, 0.5 + z];
                    let q = VoxelPoint::try_from_world(p, v, 1).unwrap();
                    if with_view {
                        q.seen_from(p, [p[0], p[1], 0.5 + scanner_z])
                    } else {
                        q
                    }
                })
                .collect()
        };
        let mut check = MapCheck::new(MapCheckParams::default());
        // The mapped face, seen from its side.
        match check.judge(&map, &face(half, 0.3, true)) {
            Verdict::Consistent { offset_m } => assert!(offset_m.abs() < 5e-5, "{offset_m}"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            check.judge(&map, &face(half + 1e-3, 0.3, true)),
            Verdict::Misposed { .. }
        ));
        // The far face, seen from below: nothing of its own side mapped yet.
        assert_eq!(
            check.judge(&map, &face(-half, -0.3, true)),
            Verdict::Unchecked
        );
        // Without directions the mapped face stands in for it.
        match check.judge(&map, &face(-half, -0.3, false)) {
            Verdict::Misposed { offset_m } => {
                assert!((offset_m - 2.0 * half).abs() < 5e-5, "{offset_m}");
            }
            other => panic!("{other:?}"),
        }
    }

    /// Offsets of 0.5–3 mm (either side) are found and measured within
    /// 0.2 mm, on a tilted plane, through ±30 µm of noise, and 4–5 mm ones
    /// (beyond the first ±1 voxel look) within 0.3 mm; a frame on the map
    /// reads within 0.05 mm of zero; one away from the map is unchecked.
    #[test]
    fn finds_offsets_and_passes_frames_on_the_map() {
        let v = 0.002;
        let tilt = 0.4;
        let map = plane_map(v, tilt);
        let mut check = MapCheck::new(MapCheckParams::default());
        match check.judge(&map, &line(v, tilt, 0.0, 30e-6)) {
            Verdict::Consistent { offset_m } => assert!(offset_m.abs() < 5e-5, "{offset_m}"),
            other => panic!("{other:?}"),
        }
        for mm in [0.5, 1.0, 2.0, 3.0, -2.5] {
            match check.judge(&map, &line(v, tilt, mm * 1e-3, 30e-6)) {
                Verdict::Misposed { offset_m } => {
                    assert!(
                        (offset_m - f64::abs(mm) * 1e-3).abs() < 2e-4,
                        "{mm}: {offset_m}"
                    );
                }
                other => panic!("{mm}: {other:?}"),
            }
        }
        // 4–5 mm off: nothing within a voxel, found by the wider look.
        for mm in [4.0, 5.0, -5.0] {
            match check.judge(&map, &line(v, tilt, mm * 1e-3, 30e-6)) {
                Verdict::Misposed { offset_m } => {
                    assert!(
                        (offset_m - f64::abs(mm) * 1e-3).abs() < 3e-4,
                        "{mm}: {offset_m}"
                    );
                }
                other => panic!("{mm}: {other:?}"),
            }
        }
        let far: Vec<VoxelPoint> = line(v, tilt, 0.0, 0.0)
            .iter()
            .map(|p| VoxelPoint {
                key: [p.key[0], p.key[1] + 200, p.key[2]],
                ..*p
            })
            .collect();
        assert_eq!(check.judge(&map, &far), Verdict::Unchecked);
    }
}
