//! Morton (Z-order) keys: 21 bits per axis interleaved into a `u64`.
//!
//! Sorting points by their Morton key lays out every octree cell as one
//! contiguous run, which is what makes block-wise neighbour search cache
//! friendly: the points of a block, and most of their neighbours, sit next to
//! each other in memory.
//!
//! ```
//! use mobiscan_processing::spatial::morton::{MortonFrame, octree_blocks};
//! let points = [[0.0f32, 0.0, 0.0], [1.0, 1.0, 1.0], [0.1, 0.0, 0.0]];
//! let frame = MortonFrame::fit(&points).unwrap();
//! let (keys, order) = frame.sorted_keys(&points);
//! assert_eq!(order, vec![0, 2, 1]);
//! let blocks = octree_blocks(&keys, 2);
//! assert_eq!(blocks.iter().map(|b| b.len()).sum::<usize>(), 3);
//! ```

use rayon::prelude::*;

/// Bits per axis in a key.
pub const BITS_PER_AXIS: u32 = 21;
const CELLS_PER_AXIS: f64 = ((1u64 << BITS_PER_AXIS) - 1) as f64;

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
        let cells_per_unit = if extent > 0.0 {
            CELLS_PER_AXIS / extent
        } else {
            1.0
        };
        Some(Self {
            low,
            cells_per_unit,
        })
    }

    /// The key of one point.
    #[inline]
    pub fn key<S: Copy + Into<f64>>(&self, p: &[S; 3]) -> u64 {
        let cell = |axis: usize| {
            let v = (p[axis].into() - self.low[axis]) * self.cells_per_unit;
            // Clamp: rounding may push the far corner one cell out.
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let c = v.clamp(0.0, CELLS_PER_AXIS) as u64;
            c
        };
        spread(cell(0)) | spread(cell(1)) << 1 | spread(cell(2)) << 2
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
        let keys = keyed.par_iter().map(|k| k.0).collect();
        let order = keyed.par_iter().map(|k| k.1).collect();
        (keys, order)
    }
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

/// Splits sorted `keys` into the leaves of an octree with at most
/// `max_points` points each (cells at the finest level may hold more when
/// points coincide). Each block is a range of positions in the sorted order.
pub fn octree_blocks(keys: &[u64], max_points: usize) -> Vec<std::ops::Range<usize>> {
    let mut blocks = Vec::with_capacity(keys.len() / max_points.max(1) * 2 + 1);
    let top_shift = 3 * (BITS_PER_AXIS as i32 - 1);
    split(
        keys,
        0,
        keys.len(),
        top_shift,
        max_points.max(1),
        &mut blocks,
    );
    blocks
}

fn split(
    keys: &[u64],
    start: usize,
    end: usize,
    shift: i32,
    max_points: usize,
    out: &mut Vec<std::ops::Range<usize>>,
) {
    if end <= start {
        return;
    }
    if end - start <= max_points || shift < 0 {
        out.push(start..end);
        return;
    }
    let mut child_start = start;
    for digit in 0..8u64 {
        let child_end =
            child_start + keys[child_start..end].partition_point(|&k| (k >> shift) & 7 <= digit);
        split(keys, child_start, child_end, shift - 3, max_points, out);
        child_start = child_end;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_interleaves_bits() {
        assert_eq!(spread(0b1), 0b1);
        assert_eq!(spread(0b11), 0b1001);
        assert_eq!(spread(0x1f_ffff).count_ones(), 21);
    }

    #[test]
    fn blocks_cover_every_point_once_and_respect_the_cap() {
        let points: Vec<[f32; 3]> = (0..1000)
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
        assert_eq!(seen, (0..1000).collect::<Vec<u32>>());
        let blocks = octree_blocks(&keys, 16);
        let mut next = 0;
        for block in &blocks {
            assert_eq!(block.start, next);
            assert!(block.len() <= 16);
            next = block.end;
        }
        assert_eq!(next, 1000);
    }

    #[test]
    fn coincident_points_end_in_one_finest_cell() {
        let points = vec![[1.0f64, 2.0, 3.0]; 50];
        let frame = MortonFrame::fit(&points).unwrap();
        let (keys, _) = frame.sorted_keys(&points);
        let blocks = octree_blocks(&keys, 8);
        assert_eq!(blocks, vec![0..50]);
    }
}
