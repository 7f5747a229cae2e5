//! Transform to world and the voxel-hashed fusion map.
//!
//! Each point goes to world in `f64` (`point_in_world = world_from_scanner
//! · point_in_scanner`) and is immediately reduced to its voxel key (the
//! integer cell of edge `voxel_m`) and its offset inside the cell, as a
//! 24-bit fixed-point fraction per axis (the cell is the point's local
//! origin: 2 mm / 2²⁴ ≈ 0.1 nm). A voxel keeps the integer sums of those
//! offsets and a count, so its centroid does not depend on the order in
//! which frames arrive: integer addition is associative where `f32`/`f64`
//! sums are not, and a replayed log fuses to the same bits as the live run
//! no matter how the worker threads interleaved.
//!
//! ```
//! use mobiscan_processing::pipeline::voxel::{VoxelMap, VoxelPoint};
//! let voxel = 0.01;
//! let mut map = VoxelMap::new(voxel);
//! for p in [[0.001, 0.002, 0.003], [0.003, 0.004, 0.005]] {
//!     map.add(&VoxelPoint::try_from_world(p, voxel, 100).unwrap());
//! }
//! let cloud = map.centroids();
//! assert_eq!(cloud.len(), 1);
//! let c = cloud.point_in_frame(0);
//! assert!((c[0] - 0.002).abs() < 1e-7 && (c[2] - 0.004).abs() < 1e-7);
//! ```

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use mobiscan_algorithms::cloud::PointCloud;

/// Fixed-point bits of a point's offset inside its voxel.
pub const OFFSET_BITS: u32 = 24;
const OFFSET_SCALE: f64 = (1u64 << OFFSET_BITS) as f64;
/// Largest |voxel index| per axis (keys pack into 21 bits per axis).
pub const MAX_KEY: i64 = (1 << 20) - 1;

/// One transformed point, ready to accumulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct VoxelPoint {
    /// Voxel index per axis.
    pub key: [i32; 3],
    /// Offset inside the voxel, `OFFSET_BITS`-bit fixed point per axis.
    pub offset: [u32; 3],
    /// Return intensity.
    pub intensity: u16,
    /// Unit direction from the point towards the scanner that saw it, ×127
    /// (zero: unknown). Tells the two faces of a thin part apart: a
    /// trailing edge's far side lies within a voxel of its near side.
    pub view: [i8; 3],
}

impl VoxelPoint {
    /// Quantises a world point. `None` when it is not finite or lies
    /// beyond [`MAX_KEY`] voxels from the world origin.
    pub fn try_from_world(point_in_world: [f64; 3], voxel_m: f64, intensity: u16) -> Option<Self> {
        let mut key = [0i32; 3];
        let mut offset = [0u32; 3];
        for k in 0..3 {
            let cells = point_in_world[k] / voxel_m;
            if !cells.is_finite() {
                return None;
            }
            let cell = cells.floor();
            if cell.abs() > MAX_KEY as f64 {
                return None;
            }
            // `cells - cell` is in [0, 1); rounding at the top edge could
            // reach 1.0 after scaling, hence the clamp.
            let frac = ((cells - cell) * OFFSET_SCALE).floor();
            key[k] = cell as i32;
            offset[k] = frac.clamp(0.0, OFFSET_SCALE - 1.0) as u32;
        }
        Some(Self {
            key,
            offset,
            intensity,
            view: [0; 3],
        })
    }

    /// The point with the direction towards the scanner at
    /// `scanner_in_world` (left unknown where the two coincide).
    #[must_use]
    pub fn seen_from(mut self, point_in_world: [f64; 3], scanner_in_world: [f64; 3]) -> Self {
        let d = [
            scanner_in_world[0] - point_in_world[0],
            scanner_in_world[1] - point_in_world[1],
            scanner_in_world[2] - point_in_world[2],
        ];
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if norm > 0.0 && norm.is_finite() {
            self.view = d.map(|c| (c / norm * 127.0).round().clamp(-127.0, 127.0) as i8);
        }
        self
    }

    /// The packed 63-bit key used by the hash map.
    pub fn packed_key(&self) -> u64 {
        pack(self.key)
    }
}

fn pack(key: [i32; 3]) -> u64 {
    let f = |v: i32| ((i64::from(v) + MAX_KEY) as u64) & 0x1F_FFFF;
    f(key[0]) | (f(key[1]) << 21) | (f(key[2]) << 42)
}

fn unpack(packed: u64) -> [i32; 3] {
    let f = |shift: u32| (((packed >> shift) & 0x1F_FFFF) as i64 - MAX_KEY) as i32;
    [f(0), f(21), f(42)]
}

/// Per-voxel integer accumulator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VoxelAcc {
    /// Sum of fixed-point offsets per axis.
    pub sum: [u64; 3],
    /// Sum of intensities.
    pub intensity_sum: u64,
    /// Points in the voxel.
    pub count: u64,
    /// Sum of the points' [`VoxelPoint::view`] directions (saturating):
    /// which side of the surface the voxel was seen from.
    pub view_sum: [i32; 3],
}

/// A fast hasher for packed voxel keys (a multiply-xorshift finaliser;
/// the keys are not attacker-chosen).
#[derive(Debug, Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        let mut x = self.0;
        x ^= x >> 33;
        x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
        x ^= x >> 33;
        x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
        x ^ (x >> 33)
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8)) ^ u64::from(b);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 ^= v;
    }
}

/// The voxel-hashed fusion map.
#[derive(Debug, Clone)]
pub struct VoxelMap {
    voxel_m: f64,
    cells: HashMap<u64, VoxelAcc, BuildHasherDefault<KeyHasher>>,
    points: u64,
}

impl VoxelMap {
    /// An empty map with cells of edge `voxel_m`.
    pub fn new(voxel_m: f64) -> Self {
        Self {
            voxel_m,
            cells: HashMap::default(),
            points: 0,
        }
    }

    /// Voxel edge, m.
    pub fn voxel_m(&self) -> f64 {
        self.voxel_m
    }

    /// Occupied voxels.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Whether no point was added.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Points added.
    pub fn points(&self) -> u64 {
        self.points
    }

    /// Adds one point.
    pub fn add(&mut self, p: &VoxelPoint) {
        let acc = self.cells.entry(p.packed_key()).or_default();
        for k in 0..3 {
            acc.sum[k] += u64::from(p.offset[k]);
        }
        acc.intensity_sum += u64::from(p.intensity);
        acc.count += 1;
        for k in 0..3 {
            acc.view_sum[k] = acc.view_sum[k].saturating_add(i32::from(p.view[k]));
        }
        self.points += 1;
    }

    /// Adds every point of a slice.
    pub fn extend(&mut self, points: &[VoxelPoint]) {
        for p in points {
            self.add(p);
        }
    }

    /// The accumulator of one voxel.
    pub fn get(&self, key: [i32; 3]) -> Option<&VoxelAcc> {
        self.cells.get(&pack(key))
    }

    /// Adds every voxel of `other` (exact: the integer sums add).
    pub fn merge(&mut self, other: &VoxelMap) {
        for (k, o) in &other.cells {
            let acc = self.cells.entry(*k).or_default();
            for a in 0..3 {
                acc.sum[a] += o.sum[a];
                acc.view_sum[a] = acc.view_sum[a].saturating_add(o.view_sum[a]);
            }
            acc.intensity_sum += o.intensity_sum;
            acc.count += o.count;
        }
        self.points += other.points;
    }

    /// This map moved rigidly by `moved_from_here`: each voxel's mean point
    /// goes to its new place and is keyed there with its count, intensity
    /// and (rotated) view sums; voxels that land in one cell merge. The
    /// points inside a voxel are not kept, so a moved voxel is its mean
    /// `count` times: what the fused cloud (the centroids) shows is the
    /// same as if every point had been moved, to the fixed-point
    /// resolution. Deterministic: the result does not depend on the
    /// order of the cells.
    #[must_use]
    pub fn moved(&self, moved_from_here: &nalgebra::Isometry3<f64>) -> VoxelMap {
        let mut out = VoxelMap::new(self.voxel_m);
        for (k, acc) in &self.cells {
            let key = unpack(*k);
            let n = acc.count as f64;
            let mean = [0, 1, 2].map(|a| {
                (f64::from(key[a]) + (acc.sum[a] as f64 / n + 0.5) / OFFSET_SCALE) * self.voxel_m
            });
            let there = moved_from_here * nalgebra::Point3::from(mean);
            let Some(p) = VoxelPoint::try_from_world(there.coords.into(), self.voxel_m, 0) else {
                continue;
            };
            let view =
                moved_from_here.rotation * nalgebra::Vector3::from(acc.view_sum.map(f64::from));
            let moved = out.cells.entry(p.packed_key()).or_default();
            for a in 0..3 {
                moved.sum[a] += u64::from(p.offset[a]) * acc.count;
                moved.view_sum[a] = moved.view_sum[a].saturating_add(
                    view[a]
                        .round()
                        .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32,
                );
            }
            moved.intensity_sum += acc.intensity_sum;
            moved.count += acc.count;
            out.points += acc.count;
        }
        out
    }

    /// Each voxel's mean direction towards the scanners that saw it (unit,
    /// zero where unknown), in the order of [`VoxelMap::centroids`].
    pub fn view_directions(&self) -> Vec<[f32; 3]> {
        let mut keys: Vec<u64> = self.cells.keys().copied().collect();
        keys.sort_unstable();
        keys.iter()
            .filter_map(|k| self.cells.get(k))
            .map(|acc| {
                let v = acc.view_sum.map(f64::from);
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                if n > 0.0 {
                    #[allow(clippy::cast_possible_truncation)]
                    v.map(|c| (c / n) as f32)
                } else {
                    [0.0; 3]
                }
            })
            .collect()
    }

    /// Voxel centroids as a cloud (sorted by key, so equal maps give
    /// byte-identical clouds), with mean intensities, relative to an origin
    /// at the smallest key's voxel corner (metre-rounded) so the `f32`
    /// offsets stay small.
    pub fn centroids(&self) -> PointCloud {
        let mut keys: Vec<u64> = self.cells.keys().copied().collect();
        keys.sort_unstable();
        let origin = keys.first().map_or([0.0; 3], |&k| {
            unpack(k).map(|c| (f64::from(c) * self.voxel_m).floor())
        });
        let mut positions = Vec::with_capacity(keys.len());
        let mut intensities = Vec::with_capacity(keys.len());
        for k in keys {
            let Some(acc) = self.cells.get(&k) else {
                continue;
            };
            let key = unpack(k);
            let n = acc.count as f64;
            let mut p = [0f32; 3];
            for a in 0..3 {
                // Mean offset in cells (+0.5 unit: the fixed point floors).
                let mean = (acc.sum[a] as f64 / n + 0.5) / OFFSET_SCALE;
                p[a] = ((f64::from(key[a]) + mean) * self.voxel_m - origin[a]) as f32;
            }
            positions.push(p);
            intensities.push(acc.intensity_sum as f32 / acc.count as f32);
        }
        let mut cloud = PointCloud::with_origin(origin);
        for p in positions {
            cloud.push_local(p);
        }
        // Lengths match by construction; a mismatch would only drop the
        // attribute, never the geometry.
        let _ = cloud.set_intensities(Some(intensities));
        cloud
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_moved_map_has_its_centroids_moved_and_merges_exactly() {
        let voxel = 0.002;
        let mut map = VoxelMap::new(voxel);
        for i in 0..400 {
            let t = f64::from(i);
            let p = [1.0 + t * 7e-4, 0.5 + (t * 0.3).sin() * 0.01, 0.2];
            map.add(
                &VoxelPoint::try_from_world(p, voxel, 100)
                    .unwrap()
                    .seen_from(p, [1.0, 0.5, 1.0]),
            );
        }
        let shift = nalgebra::Isometry3::translation(0.010, -0.004, 0.020);
        let moved = map.moved(&shift);
        assert_eq!(moved.points(), map.points());
        assert_eq!(moved.len(), map.len());
        let (a, b) = (map.centroids(), moved.centroids());
        for i in 0..a.len() {
            let (p, q) = (a.point_in_frame(i), b.point_in_frame(i));
            for k in 0..3 {
                let d = q[k] - p[k] - [0.010, -0.004, 0.020][k];
                assert!(d.abs() < 1e-6, "{i} {k}: {d}");
            }
        }
        // The identity keeps every centroid (to the fixed point: a voxel's
        // mean is rounded to it); merging adds exactly.
        let same = map.moved(&nalgebra::Isometry3::identity()).centroids();
        for i in 0..a.len() {
            let (p, q) = (a.point_in_frame(i), same.point_in_frame(i));
            assert!((0..3).all(|k| (p[k] - q[k]).abs() < 1e-7));
        }
        let mut twice = map.clone();
        twice.merge(&map);
        assert_eq!(twice.points(), 2 * map.points());
        assert_eq!(twice.centroids(), map.centroids());
    }

    #[test]
    fn keys_pack_and_bound() {
        for key in [
            [0, 0, 0],
            [-1, 2, -3],
            [MAX_KEY as i32, -(MAX_KEY as i32), 5],
        ] {
            assert_eq!(unpack(pack(key)), key);
        }
        assert!(VoxelPoint::try_from_world([1e9, 0.0, 0.0], 0.002, 0).is_none());
        assert!(VoxelPoint::try_from_world([f64::NAN, 0.0, 0.0], 0.002, 0).is_none());
        let p = VoxelPoint::try_from_world([-0.0005, 0.0, 0.0039], 0.002, 7).unwrap();
        assert_eq!(p.key, [-1, 0, 1]);
        assert_eq!(p.offset[0], (0.75 * OFFSET_SCALE) as u32);
    }

    #[test]
    fn accumulation_is_exact_and_order_free() {
        // The same points in two orders give identical accumulators and
        // identical centroid bits.
        let voxel = 0.002;
        let pts: Vec<[f64; 3]> = (0..5000)
            .map(|i| {
                let t = f64::from(i);
                [
                    3.0 + (t * 0.37).sin() * 0.01,
                    -2.0 + (t * 0.11).cos() * 0.01,
                    1.5 + t * 1e-6,
                ]
            })
            .collect();
        let mut a = VoxelMap::new(voxel);
        let mut b = VoxelMap::new(voxel);
        for p in &pts {
            a.add(&VoxelPoint::try_from_world(*p, voxel, 10).unwrap());
        }
        for p in pts.iter().rev() {
            b.add(&VoxelPoint::try_from_world(*p, voxel, 10).unwrap());
        }
        let (ca, cb) = (a.centroids(), b.centroids());
        assert_eq!(ca, cb);
        assert_eq!(a.points(), 5000);
        // Each centroid equals the f64 mean of its members within the
        // fixed-point resolution.
        let mut groups: HashMap<[i32; 3], Vec<[f64; 3]>> = HashMap::new();
        for p in &pts {
            groups
                .entry(VoxelPoint::try_from_world(*p, voxel, 0).unwrap().key)
                .or_default()
                .push(*p);
        }
        assert_eq!(groups.len(), ca.len());
        let origin = ca.origin();
        let mut expected: Vec<(u64, [f64; 3])> = groups
            .iter()
            .map(|(key, members)| {
                let n = members.len() as f64;
                let mean = [0, 1, 2].map(|k| members.iter().map(|m| m[k]).sum::<f64>() / n);
                (pack(*key), mean)
            })
            .collect();
        expected.sort_unstable_by_key(|e| e.0);
        for (i, (_, mean)) in expected.iter().enumerate() {
            let c = ca.point_in_frame(i);
            for k in 0..3 {
                // f32 storage relative to a metre-rounded origin near 3 m
                // dominates: ~0.2 µm.
                assert!((c[k] - mean[k]).abs() < 5e-7, "{} vs {}", c[k], mean[k]);
            }
        }
        assert!(origin.iter().all(|o| o.fract() == 0.0));
        assert_eq!(a.get([0, 0, 0]), None);
    }
}
