//! Morton (Z-order) keys: 21 bits per axis interleaved into a `u64`, and the
//! implicit octree they define.
//!
//! Sorting points by their Morton key lays out every octree cell as one
//! contiguous run of the sorted array, at every level: the cell of level `l`
//! holding a point is named by the key's top `3·l` bits (its *prefix*). So
//! the sorted keys *are* an octree, with no pointers: a cell's points are
//! found by two binary searches, its children by splitting its run.
//!
//! ```
//! use mobiscan_algorithms::spatial::morton::{MortonFrame, octree_leaves};
//! let points = [[0.0f32, 0.0, 0.0], [1.0, 1.0, 1.0], [0.1, 0.0, 0.0]];
//! let frame = MortonFrame::fit(&points).unwrap();
//! let (keys, order) = frame.sorted_keys(&points);
//! assert_eq!(order, vec![0, 2, 1]);
//! let leaves = octree_leaves(&keys, 2);
//! assert_eq!(leaves.iter().map(|c| c.len()).sum::<usize>(), 3);
//! ```

use rayon::prelude::*;

/// Bits per axis in a key; also the depth of the finest octree level.
pub const BITS_PER_AXIS: u32 = 21;
/// Cells per axis at the finest level.
pub const CELLS_PER_AXIS: u64 = 1 << BITS_PER_AXIS;

/// The cube a set of points is quantised into.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MortonFrame {
    low: [f64; 3],
    cells_per_unit: f64,
}

impl MortonFrame {
    /// The bounding cube of `points`, or `None` when empty.
    pub fn fit<S: Copy + Into<f64>>(points: &[[S; 3]]) -> Option<Self> {
        let first = points.first()?;
        let mut low = first.map(Into::into);
        let mut high = low;
        for p in points {
            for axis in 0..3 {
                let v: f64 = p[axis].into();
                low[axis] = low[axis].min(v);
                high[axis] = high[axis].max(v);
            }
        }
        let extent = (0..3).map(|a| high[a] - low[a]).fold(0.0, f64::max);
        #[allow(clippy::cast_precision_loss)]
        let cells = (CELLS_PER_AXIS - 1) as f64;
        let cells_per_unit = if extent > 0.0 { cells / extent } else { 1.0 };
        Some(Self {
            low,
            cells_per_unit,
        })
    }

    /// The low corner of the cube.
    pub fn low(&self) -> [f64; 3] {
        self.low
    }

    /// The side of a finest-level cell, in coordinate units.
    pub fn quantum(&self) -> f64 {
        1.0 / self.cells_per_unit
    }

    /// The finest-level cell coordinates of a point.
    #[inline]
    pub fn cell<S: Copy + Into<f64>>(&self, p: &[S; 3]) -> [u64; 3] {
        [0, 1, 2].map(|axis| {
            let v = (p[axis].into() - self.low[axis]) * self.cells_per_unit;
            // Clamp: rounding may push the far corner one cell out.
            #[allow(
                clippy::cast_possible_truncation,
                clippy::cast_sign_loss,
                clippy::cast_precision_loss
            )]
            let c = v.clamp(0.0, (CELLS_PER_AXIS - 1) as f64) as u64;
            c
        })
    }

    /// The key of one point.
    #[inline]
    pub fn key<S: Copy + Into<f64>>(&self, p: &[S; 3]) -> u64 {
        interleave(self.cell(p))
    }

    /// Keys in ascending order and, beside them, the index of the point each
    /// belongs to (ties keep input order).
    pub fn sorted_keys<S: Copy + Into<f64> + Sync>(
        &self,
        points: &[[S; 3]],
    ) -> (Vec<u64>, Vec<u32>) {
        let mut keyed: Vec<(u64, u32)> = points
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                #[allow(clippy::cast_possible_truncation)]
                let index = i as u32;
                (self.key(p), index)
            })
            .collect();
        keyed.par_sort_unstable();
        keyed.into_par_iter().unzip()
    }

    /// The box of an octree cell, in coordinate units, widened by one
    /// quantum on every side (so that rounding in [`MortonFrame::cell`]
    /// never puts a point outside its cell's box).
    pub fn cell_box(&self, level: u32, coords: [u64; 3]) -> ([f64; 3], [f64; 3]) {
        let side = cell_side(level);
        let q = self.quantum();
        #[allow(clippy::cast_precision_loss)]
        let lo = [0, 1, 2].map(|a| self.low[a] + (coords[a] * side) as f64 * q - q);
        #[allow(clippy::cast_precision_loss)]
        let hi = [0, 1, 2].map(|a| lo[a] + (side as f64 + 2.0) * q);
        (lo, hi)
    }
}

/// Cells per axis of one cell at `level`, counted in finest-level cells.
#[inline]
pub fn cell_side(level: u32) -> u64 {
    1 << (BITS_PER_AXIS - level.min(BITS_PER_AXIS))
}

/// Interleaves three 21-bit coordinates into a key (x in bit 0).
#[inline]
pub fn interleave(c: [u64; 3]) -> u64 {
    spread(c[0]) | spread(c[1]) << 1 | spread(c[2]) << 2
}

/// The three coordinates interleaved in `key`.
#[inline]
pub fn deinterleave(key: u64) -> [u64; 3] {
    [compact(key), compact(key >> 1), compact(key >> 2)]
}

/// Spreads the low 21 bits of `x` so that two zero bits follow each.
#[inline]
fn spread(mut x: u64) -> u64 {
    x &= 0x1f_ffff;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// Inverse of [`spread`].
#[inline]
fn compact(mut x: u64) -> u64 {
    x &= 0x1249_2492_4924_9249;
    x = (x ^ (x >> 2)) & 0x10c3_0c30_c30c_30c3;
    x = (x ^ (x >> 4)) & 0x100f_00f0_0f00_f00f;
    x = (x ^ (x >> 8)) & 0x001f_0000_ff00_00ff;
    x = (x ^ (x >> 16)) & 0x001f_0000_0000_ffff;
    x = (x ^ (x >> 32)) & 0x1f_ffff;
    x
}

/// One cell of the implicit octree: its level, its coordinates at that
/// level, and the run of sorted positions it holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OctreeCell {
    /// Depth (0 = the whole cube, [`BITS_PER_AXIS`] = finest).
    pub level: u32,
    /// Cell coordinates at this level.
    pub coords: [u64; 3],
    /// First sorted position.
    pub start: usize,
    /// One past the last sorted position.
    pub end: usize,
}

impl OctreeCell {
    /// Points in the cell.
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    /// Whether the cell holds no points.
    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }
}

/// The key range `[low, high)` of the cell at `level` with `coords`.
#[inline]
pub fn key_range(level: u32, coords: [u64; 3]) -> (u64, u64) {
    let shift = 3 * (BITS_PER_AXIS - level.min(BITS_PER_AXIS));
    let prefix = interleave(coords);
    // Level 0 covers everything; shifting 63 bits is fine in u64.
    let low = prefix << shift;
    let high = (prefix + 1) << shift;
    (low, high)
}

/// Sorted positions of the points in a cell, found by binary search in
/// `keys` (which must be sorted).
#[inline]
pub fn cell_run(keys: &[u64], level: u32, coords: [u64; 3]) -> (usize, usize) {
    let (low, high) = key_range(level, coords);
    let start = keys.partition_point(|&k| k < low);
    let end = start + keys[start..].partition_point(|&k| k < high);
    (start, end)
}

/// `keys.partition_point(pred)` for a predicate true on a prefix of `keys`,
/// found by exponential search outwards from `near` (galloping): `O(log d)`
/// steps for an answer `d` positions away, all of them close to `near` in
/// memory, instead of `O(log n)` steps across the whole array.
fn partition_point_near(keys: &[u64], near: usize, pred: impl Fn(u64) -> bool) -> usize {
    let n = keys.len();
    let near = near.min(n);
    if keys.get(near).is_some_and(|&k| pred(k)) {
        // The answer is in (near, n]: every position below `low` passes.
        let mut low = near + 1;
        let mut step = 1;
        loop {
            let probe = near.saturating_add(step);
            match keys.get(probe) {
                Some(&k) if pred(k) => {
                    low = probe + 1;
                    step *= 2;
                }
                Some(_) => return low + keys[low..probe].partition_point(|&k| pred(k)),
                None => return low + keys[low..].partition_point(|&k| pred(k)),
            }
        }
    } else {
        // The answer is in [0, near]: position `high` (if any) fails.
        let mut high = near;
        let mut step = 1;
        loop {
            let Some(probe) = near.checked_sub(step) else {
                return keys[..high].partition_point(|&k| pred(k));
            };
            if pred(keys[probe]) {
                return probe + 1 + keys[probe + 1..high].partition_point(|&k| pred(k));
            }
            high = probe;
            step *= 2;
        }
    }
}

/// The leaves of [`octree_leaves`] as a compact search table: each leaf's
/// key range and first sorted position, in key order.
///
/// A run of the sorted keys is found here in about one entry per leaf
/// instead of one key per point (a leaf holds up to tens of points): at a
/// million points the table is 61 k entries (1.5 MB) against 8 MB of keys,
/// so the galloping searches of the neighbour lookups touch far fewer cache
/// lines and mostly hit the cache. Only a run boundary inside a leaf (a cell
/// finer than the leaf holding it) is finished in the keys themselves,
/// within that one leaf.
///
/// ```
/// use mobiscan_algorithms::spatial::morton::{LeafTable, MortonFrame, cell_run, octree_leaves};
/// let points: Vec<[f32; 3]> = (0..500).map(|i| [i as f32, (i % 7) as f32, 0.0]).collect();
/// let frame = MortonFrame::fit(&points).unwrap();
/// let (keys, _) = frame.sorted_keys(&points);
/// let leaves = octree_leaves(&keys, 16);
/// let table = LeafTable::new(&leaves, keys.len());
/// let (start, end, _) = table.cell_run_near(&keys, 4, [3, 0, 0], 0);
/// assert_eq!((start, end), cell_run(&keys, 4, [3, 0, 0]));
/// ```
#[derive(Debug, Clone, Default)]
pub struct LeafTable {
    /// Each leaf's lowest key (its cell's), ascending.
    low: Vec<u64>,
    /// One past each leaf's highest possible key (its cell's).
    high: Vec<u64>,
    /// Each leaf's first sorted position, then the number of points.
    start: Vec<usize>,
}

impl LeafTable {
    /// The table of `leaves` (as [`octree_leaves`] returns them) of a sorted
    /// array of `points` keys.
    pub fn new(leaves: &[OctreeCell], points: usize) -> Self {
        let mut table = Self {
            low: Vec::with_capacity(leaves.len()),
            high: Vec::with_capacity(leaves.len()),
            start: Vec::with_capacity(leaves.len() + 1),
        };
        for leaf in leaves {
            let (low, high) = key_range(leaf.level, leaf.coords);
            table.low.push(low);
            table.high.push(high);
            table.start.push(leaf.start);
        }
        table.start.push(points);
        table
    }

    /// Leaves in the table.
    pub fn len(&self) -> usize {
        self.low.len()
    }

    /// Whether the table has no leaves.
    pub fn is_empty(&self) -> bool {
        self.low.is_empty()
    }

    /// The first sorted position whose key is at least `key`, and the leaf
    /// holding it (the table's length past the last), searching outwards
    /// from leaf `near`. `keys` are the sorted keys the leaves were cut from.
    #[inline]
    pub fn lower_bound_near(&self, keys: &[u64], key: u64, near: usize) -> (usize, usize) {
        // Leaves before `leaf` start below `key`; the ones from it on start
        // at or above it, so only the one before can straddle `key`.
        let leaf = partition_point_near(&self.low, near, |low| low < key);
        if leaf > 0 && self.high[leaf - 1] > key {
            let (first, last) = (self.start[leaf - 1], self.start[leaf]);
            let inside = keys[first..last].partition_point(|&k| k < key);
            if first + inside < last {
                return (first + inside, leaf - 1);
            }
        }
        (self.start[leaf], leaf)
    }

    /// As [`cell_run`], searching this table outwards from leaf `near`
    /// (neighbouring cells are mostly close in Morton order); also returns
    /// the leaf holding the run's first position.
    #[inline]
    pub fn cell_run_near(
        &self,
        keys: &[u64],
        level: u32,
        coords: [u64; 3],
        near: usize,
    ) -> (usize, usize, usize) {
        let (low, high) = key_range(level, coords);
        let (start, leaf) = self.lower_bound_near(keys, low, near);
        let (end, _) = self.lower_bound_near(keys, high, leaf);
        (start, end, leaf)
    }
}

/// Splits sorted `keys` into the leaves of an octree with at most
/// `max_points` points each (cells at the finest level may hold more when
/// points coincide). Leaves come in key order and tile `0..keys.len()`.
pub fn octree_leaves(keys: &[u64], max_points: usize) -> Vec<OctreeCell> {
    let mut leaves = Vec::with_capacity(keys.len() / max_points.max(1) * 2 + 1);
    if !keys.is_empty() {
        split(keys, 0, keys.len(), 0, max_points.max(1), &mut leaves);
    }
    leaves
}

fn split(
    keys: &[u64],
    start: usize,
    end: usize,
    level: u32,
    max_points: usize,
    out: &mut Vec<OctreeCell>,
) {
    if end - start <= max_points || level == BITS_PER_AXIS {
        let shift = 3 * (BITS_PER_AXIS - level);
        let prefix = if shift >= 64 { 0 } else { keys[start] >> shift };
        out.push(OctreeCell {
            level,
            coords: deinterleave(prefix),
            start,
            end,
        });
        return;
    }
    let child_shift = 3 * (BITS_PER_AXIS - level - 1);
    let mut child_start = start;
    for digit in 0..8u64 {
        let child_end = child_start
            + keys[child_start..end].partition_point(|&k| (k >> child_shift) & 7 <= digit);
        if child_end > child_start {
            split(keys, child_start, child_end, level + 1, max_points, out);
        }
        child_start = child_end;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_and_compact_are_inverse() {
        for x in [0u64, 1, 2, 3, 12345, 0x1f_ffff] {
            assert_eq!(compact(spread(x)), x);
        }
        let c = [7, 1_000_000, 0x1f_ffff];
        assert_eq!(deinterleave(interleave(c)), c);
    }

    #[test]
    fn leaves_tile_the_order_and_hold_their_points() {
        let points: Vec<[f32; 3]> = (0..2000)
            .map(|i| {
                let t = i as f32 * 0.37;
                [t.sin(), t.cos(), (t * 0.1).sin()]
            })
            .collect();
        let frame = MortonFrame::fit(&points).unwrap();
        let (keys, order) = frame.sorted_keys(&points);
        assert!(keys.windows(2).all(|w| w[0] <= w[1]));
        let mut seen = order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..2000).collect::<Vec<u32>>());
        let leaves = octree_leaves(&keys, 16);
        let mut next = 0;
        for leaf in &leaves {
            assert_eq!(leaf.start, next);
            assert!(leaf.len() <= 16);
            // The binary search finds the same run, and the box holds the points.
            assert_eq!(
                cell_run(&keys, leaf.level, leaf.coords),
                (leaf.start, leaf.end)
            );
            let (lo, hi) = frame.cell_box(leaf.level, leaf.coords);
            for pos in leaf.start..leaf.end {
                let p = points[order[pos] as usize];
                for a in 0..3 {
                    let v = f64::from(p[a]);
                    assert!(v >= lo[a] && v <= hi[a], "{v} outside {}..{}", lo[a], hi[a]);
                }
            }
            next = leaf.end;
        }
        assert_eq!(next, 2000);
    }

    /// A slowly widening spiral: density varies along it, and it leaves
    /// empty cells beside full ones at every level.
    fn widening_spiral(n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let t = i as f32 * 0.11;
                [t.sin() * (1.0 + t * 0.01), t.cos(), (t * 0.07).sin()]
            })
            .collect()
    }

    #[test]
    fn galloping_search_finds_the_same_runs_from_anywhere() {
        let points = widening_spiral(3000);
        let frame = MortonFrame::fit(&points).unwrap();
        let (keys, _) = frame.sorted_keys(&points);
        for level in [0, 1, 3, 6, 9, BITS_PER_AXIS] {
            for &pos in &[0, 1, 17, 999, 2998, 2999] {
                let cell = deinterleave(keys[pos] >> (3 * (BITS_PER_AXIS - level)));
                // The cell itself and its neighbours (some empty), from
                // every kind of starting position.
                for d in [[0i64, 0, 0], [1, 0, 0], [-1, 1, 0], [1, 1, 1], [-1, -1, -1]] {
                    let coords = [0, 1, 2].map(|a| cell[a].wrapping_add_signed(d[a]));
                    if coords.iter().any(|&c| c >= 1 << level) {
                        continue; // beyond the cube: never asked for
                    }
                    let want = cell_run(&keys, level, coords);
                    let (low, high) = key_range(level, coords);
                    for near in [0, pos, want.0, want.1, 1500, 2999, 3000, 5000] {
                        let start = partition_point_near(&keys, near, |k| k < low);
                        let end = partition_point_near(&keys, start, |k| k < high);
                        assert_eq!(
                            (start, end),
                            want,
                            "level {level} cell {coords:?} from {near}"
                        );
                    }
                }
            }
        }
        let empty: [u64; 0] = [];
        assert_eq!(partition_point_near(&empty, 0, |k| k < 5), 0);
    }

    #[test]
    fn leaf_table_finds_the_same_runs_from_any_leaf() {
        let mut points = widening_spiral(3000);
        points.extend(std::iter::repeat_n([0.25, 0.5, 0.0], 40));
        let frame = MortonFrame::fit(&points).unwrap();
        let (keys, _) = frame.sorted_keys(&points);
        for max_points in [1, 8, 30, 5000] {
            let leaves = octree_leaves(&keys, max_points);
            let table = LeafTable::new(&leaves, keys.len());
            assert_eq!(table.len(), leaves.len());
            let nears = [0, 1, leaves.len() / 2, leaves.len() - 1, leaves.len()];
            for level in [0, 1, 3, 6, 9, 14, BITS_PER_AXIS] {
                for pos in (0..keys.len()).step_by(97).chain([keys.len() - 1]) {
                    let cell = deinterleave(keys[pos] >> (3 * (BITS_PER_AXIS - level)));
                    for d in [[0i64, 0, 0], [1, 0, 0], [-1, 1, 0], [1, 1, 1], [-1, -1, -1]] {
                        let coords = [0, 1, 2].map(|a| cell[a].wrapping_add_signed(d[a]));
                        if coords.iter().any(|&c| c >= 1 << level) {
                            continue;
                        }
                        let want = cell_run(&keys, level, coords);
                        for near in nears {
                            let (start, end, leaf) =
                                table.cell_run_near(&keys, level, coords, near);
                            assert_eq!(
                                (start, end),
                                want,
                                "level {level} cell {coords:?} from leaf {near}, {max_points} per leaf"
                            );
                            if start < keys.len() {
                                assert!(leaves[leaf].start <= start && start < leaves[leaf].end);
                            } else {
                                assert_eq!(leaf, leaves.len());
                            }
                        }
                    }
                }
            }
        }
        let table = LeafTable::new(&[], 0);
        assert_eq!(table.cell_run_near(&[], 3, [1, 2, 3], 0), (0, 0, 0));
    }

    #[test]
    fn coincident_points_end_in_one_finest_cell() {
        let points = vec![[1.0f64, 2.0, 3.0]; 50];
        let frame = MortonFrame::fit(&points).unwrap();
        let (keys, _) = frame.sorted_keys(&points);
        let leaves = octree_leaves(&keys, 8);
        assert_eq!(leaves.len(), 1);
        assert_eq!(leaves[0].level, BITS_PER_AXIS);
        assert_eq!(leaves[0].len(), 50);
    }
}
