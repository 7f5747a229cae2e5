//! A uniform hash grid for fixed-radius neighbourhoods.
//!
//! Normals, descriptors and ISS all ask "every point within `r` of this
//! one" with the same `r` for every point. A k-d tree answers that with a
//! descent and backtracking per query; a grid of cells of side `r` answers
//! it by scanning the 27 cells around the query, which on a sampled surface
//! is a few times faster (points are stored in cell order, so a scan reads
//! contiguous memory). Larger radii scan more cells.
//!
//! ```
//! use mobiscan_algorithms::geometry::grid::Grid;
//! let points: Vec<[f32; 3]> = (0..1000).map(|i| [(i % 10) as f32, ((i / 10) % 10) as f32, (i / 100) as f32]).collect();
//! let grid = Grid::build(&points, 1.0)?;
//! let mut near = Vec::new();
//! grid.within(&[5.0, 5.0, 5.0], 1.0, &mut near);
//! assert_eq!(near.len(), 7); // the point and its six axis neighbours
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use rayon::prelude::*;

/// A grid cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GridError {
    /// The cell size is not a positive finite number.
    #[error("grid cell size {0} is not a positive finite number")]
    BadCell(f64),
    /// The cloud spans more than 2^20 cells along an axis.
    #[error("grid cell size {cell} is too small for the cloud's extent {extent}")]
    TooFine {
        /// Cell size.
        cell: f64,
        /// Largest extent.
        extent: f64,
    },
    /// A coordinate is not finite.
    #[error("point {0} has a coordinate that is not finite")]
    NonFinite(usize),
    /// More points than 32-bit indices address.
    #[error("{0} points are more than a 32-bit index addresses")]
    TooMany(usize),
}

/// A multiplicative hash for cell keys (the standard SipHash costs more
/// than the lookup it guards).
#[derive(Default, Clone, Copy)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ u64::from(b)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u64(&mut self, v: u64) {
        let z = v.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self.0 = z ^ (z >> 29);
    }
}

const AXIS_BITS: u32 = 20;
const AXIS_MASK: u64 = (1 << AXIS_BITS) - 1;

/// Points bucketed into cubic cells.
pub struct Grid<'a> {
    points: &'a [[f32; 3]],
    cell: f64,
    lo: [f64; 3],
    /// Points in cell order, and their indices into `points`.
    sorted: Vec<[f32; 3]>,
    ids: Vec<u32>,
    /// Cell key to `(start, end)` in `sorted`.
    cells: HashMap<u64, (u32, u32), BuildHasherDefault<KeyHasher>>,
}

impl std::fmt::Debug for Grid<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Grid")
            .field("points", &self.points.len())
            .field("cell", &self.cell)
            .field("cells", &self.cells.len())
            .finish()
    }
}

impl<'a> Grid<'a> {
    /// Buckets `points` into cells of side `cell`.
    ///
    /// # Errors
    /// A bad cell size, a grid too fine for the extent, non-finite
    /// coordinates, or too many points.
    pub fn build(points: &'a [[f32; 3]], cell: f64) -> Result<Self, GridError> {
        if !(cell > 0.0 && cell.is_finite()) {
            return Err(GridError::BadCell(cell));
        }
        if points.len() >= u32::MAX as usize {
            return Err(GridError::TooMany(points.len()));
        }
        if let Some(i) = points.iter().position(|p| !super::finite(p)) {
            return Err(GridError::NonFinite(i));
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(f64::from(p[a]));
                hi[a] = hi[a].max(f64::from(p[a]));
            }
        }
        if points.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        // One cell of margin on each side so that neighbour keys never
        // underflow.
        lo = lo.map(|v| v - cell);
        let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        if extent / cell >= f64::from(1u32 << AXIS_BITS) - 2.0 {
            return Err(GridError::TooFine { cell, extent });
        }
        let mut keyed: Vec<(u64, u32)> = points
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                #[allow(clippy::cast_possible_truncation)]
                let i = i as u32;
                (key_of(cell_of(p, lo, cell)), i)
            })
            .collect();
        keyed.par_sort_unstable();
        let sorted: Vec<[f32; 3]> = keyed.iter().map(|&(_, i)| points[i as usize]).collect();
        let ids: Vec<u32> = keyed.iter().map(|&(_, i)| i).collect();
        let mut cells =
            HashMap::with_capacity_and_hasher(keyed.len() / 4 + 1, BuildHasherDefault::default());
        let mut start = 0usize;
        while start < keyed.len() {
            let key = keyed[start].0;
            let mut end = start + 1;
            while end < keyed.len() && keyed[end].0 == key {
                end += 1;
            }
            #[allow(clippy::cast_possible_truncation)]
            cells.insert(key, (start as u32, end as u32));
            start = end;
        }
        Ok(Self {
            points,
            cell,
            lo,
            sorted,
            ids,
            cells,
        })
    }

    /// The bucketed points.
    pub fn points(&self) -> &'a [[f32; 3]] {
        self.points
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Calls `visit(index, squared distance)` for every point within
    /// `radius` of `query` (inclusive), in no particular order.
    #[inline]
    pub fn for_each_within(&self, query: &[f32; 3], radius: f64, mut visit: impl FnMut(u32, f64)) {
        if !super::finite(query) || radius.is_nan() || radius < 0.0 {
            return;
        }
        let r2 = radius * radius;
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let reach = (radius / self.cell).ceil().max(1.0) as i64;
        let q = super::to_f64(*query);
        let c = [0, 1, 2].map(|a| ((q[a] - self.lo[a]) / self.cell).floor());
        #[allow(clippy::cast_possible_truncation)]
        let c = c.map(|v| v as i64);
        let max = (1i64 << AXIS_BITS) - 1;
        for dz in -reach..=reach {
            let z = c[2] + dz;
            if !(0..=max).contains(&z) {
                continue;
            }
            for dy in -reach..=reach {
                let y = c[1] + dy;
                if !(0..=max).contains(&y) {
                    continue;
                }
                for dx in -reach..=reach {
                    let x = c[0] + dx;
                    if !(0..=max).contains(&x) {
                        continue;
                    }
                    #[allow(clippy::cast_sign_loss)]
                    let key = key_of([x as u64, y as u64, z as u64]);
                    let Some(&(s, e)) = self.cells.get(&key) else {
                        continue;
                    };
                    for k in s as usize..e as usize {
                        let p = self.sorted[k];
                        let d = [
                            f64::from(p[0]) - q[0],
                            f64::from(p[1]) - q[1],
                            f64::from(p[2]) - q[2],
                        ];
                        let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                        if d2 <= r2 {
                            visit(self.ids[k], d2);
                        }
                    }
                }
            }
        }
    }

    /// Replaces `out` with the indices of the points within `radius`.
    pub fn within(&self, query: &[f32; 3], radius: f64, out: &mut Vec<u32>) {
        out.clear();
        self.for_each_within(query, radius, |i, _| out.push(i));
    }

    /// Replaces `out` with the at most `max` nearest points within `radius`
    /// (Open3D's hybrid search), nearest first.
    pub fn within_nearest(
        &self,
        query: &[f32; 3],
        radius: f64,
        max: usize,
        out: &mut Vec<u32>,
        scratch: &mut Vec<(f64, u32)>,
    ) {
        out.clear();
        scratch.clear();
        self.for_each_within(query, radius, |i, d2| scratch.push((d2, i)));
        let by = |a: &(f64, u32), b: &(f64, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if scratch.len() > max && max > 0 {
            scratch.select_nth_unstable_by(max - 1, by);
            scratch.truncate(max);
        } else if max == 0 {
            scratch.clear();
        }
        scratch.sort_unstable_by(by);
        out.extend(scratch.iter().map(|&(_, i)| i));
    }
}

#[inline]
fn cell_of(p: &[f32; 3], lo: [f64; 3], cell: f64) -> [u64; 3] {
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let c = [0, 1, 2].map(|a| ((f64::from(p[a]) - lo[a]) / cell).floor().max(0.0) as u64);
    c
}

#[inline]
fn key_of(c: [u64; 3]) -> u64 {
    (c[0] & AXIS_MASK) | ((c[1] & AXIS_MASK) << AXIS_BITS) | ((c[2] & AXIS_MASK) << (2 * AXIS_BITS))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::search::PointIndex;

    #[test]
    fn agrees_with_the_kd_tree() {
        let points: Vec<[f32; 3]> = (0..20_000)
            .map(|i| {
                let t = i as f32 * 0.013;
                [
                    t.sin() * 3.0 + 0.001 * i as f32,
                    (1.3 * t).cos() * 2.0,
                    (0.7 * t).sin(),
                ]
            })
            .collect();
        let tree = PointIndex::build(&points).unwrap();
        for cell in [0.05, 0.2] {
            let grid = Grid::build(&points, cell).unwrap();
            let (mut a, mut b) = (Vec::new(), Vec::new());
            let mut scratch = Vec::new();
            for (i, q) in points.iter().enumerate().step_by(97) {
                for r in [0.03f32, 0.2, 0.45] {
                    grid.within(q, f64::from(r), &mut a);
                    tree.within(q, r, &mut b);
                    a.sort_unstable();
                    b.sort_unstable();
                    assert_eq!(a, b, "point {i} radius {r} cell {cell}");
                }
                grid.within_nearest(q, 0.2, 5, &mut a, &mut scratch);
                tree.within_nearest(q, 0.2, 5, &mut b);
                assert_eq!(a.len(), b.len());
                assert_eq!(a[0], b[0]);
            }
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(matches!(
            Grid::build(&[[0.0; 3]], 0.0),
            Err(GridError::BadCell(_))
        ));
        assert!(matches!(
            Grid::build(&[[0.0; 3], [1e6, 0.0, 0.0]], 1e-3),
            Err(GridError::TooFine { .. })
        ));
        assert!(matches!(
            Grid::build(&[[f32::NAN, 0.0, 0.0]], 1.0),
            Err(GridError::NonFinite(0))
        ));
        let empty = Grid::build(&[], 1.0).unwrap();
        let mut out = vec![1];
        empty.within(&[0.0; 3], 1.0, &mut out);
        assert!(out.is_empty());
    }
}
