//! A bounded grid of cell means: the display maps of the live view (the
//! preview of the fused cloud, 3-D, and the LiDAR map, 2-D).
//!
//! One mean point per occupied cell of a fixed edge, anchored at the world
//! origin, at most a fixed number of cells: when full, points in new cells
//! are refused and counted, points in known cells still count. The sums
//! are `f64`, so a mean depends (in its last bits) on the order points came
//! in: this is for eyes, at a bounded size.
//!
//! The two other grids of the product are different things, on purpose:
//! - [`crate::pipeline::voxel::VoxelMap`], the fusion map: unbounded,
//!   exact integer sums of fixed-point offsets (order-independent, so
//!   replay fuses to the same bits as the live run), with intensity and
//!   view direction; it is the product.
//! - [`mobiscan_algorithms::geometry::voxel`], batch downsampling of one
//!   cloud: the grid starts at the cloud's lower bound (the result does not
//!   depend on the origin of the local coordinates) and the output is
//!   ordered by voxel, as Open3D's and PCL's voxel filters do.
//!
//! ```
//! use mobiscan_processing::operator::cell_means::{Added, CellMeans};
//! let mut grid = CellMeans::<2>::new(0.1, 2);
//! assert_eq!(grid.add([0.01, 0.01]), Added::NewCell);
//! assert_eq!(grid.add([0.03, 0.05]), Added::Merged);
//! assert_eq!(grid.add([0.5, 0.5]), Added::NewCell);
//! assert_eq!(grid.add([0.9, 0.9]), Added::Refused);
//! assert_eq!((grid.len(), grid.refused()), (2, 1));
//! let mut means: Vec<[f64; 2]> = grid.means().collect();
//! means.sort_by(|a, b| a[0].total_cmp(&b[0]));
//! assert!((means[0][0] - 0.02).abs() < 1e-12 && (means[0][1] - 0.03).abs() < 1e-12);
//! ```

use std::collections::HashMap;

/// What [`CellMeans::add`] did with a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Added {
    /// Into a cell that had points.
    Merged,
    /// The first point of its cell.
    NewCell,
    /// Its cell is new and the grid is full (or the point is beyond the
    /// grid's range, or not finite).
    Refused,
}

/// One mean point per cell of edge `cell_m`, at most `max_cells` cells.
#[derive(Debug, Clone)]
pub struct CellMeans<const D: usize> {
    cell_m: f64,
    max_cells: usize,
    cells: HashMap<[i32; D], ([f64; D], u32)>,
    refused: u64,
}

impl<const D: usize> CellMeans<D> {
    /// An empty grid (the edge is at least 0.1 mm).
    pub fn new(cell_m: f64, max_cells: usize) -> Self {
        Self {
            cell_m: cell_m.max(1e-4),
            max_cells,
            // Room for a typical map at once; a larger one grows to the cap.
            cells: HashMap::with_capacity(max_cells.min(1 << 16)),
            refused: 0,
        }
    }

    /// Adds a point.
    pub fn add(&mut self, point: [f64; D]) -> Added {
        let key = point.map(|v| (v / self.cell_m).floor());
        if !key.iter().all(|k| k.abs() <= f64::from(i32::MAX - 1)) {
            // Also catches NaN.
            self.refused += 1;
            return Added::Refused;
        }
        #[allow(clippy::cast_possible_truncation)]
        let key = key.map(|k| k as i32);
        let full = self.cells.len() >= self.max_cells;
        match self.cells.get_mut(&key) {
            Some((sum, n)) => {
                for (s, v) in sum.iter_mut().zip(point) {
                    *s += v;
                }
                *n += 1;
                Added::Merged
            }
            None if full => {
                self.refused += 1;
                Added::Refused
            }
            None => {
                self.cells.insert(key, (point, 1));
                Added::NewCell
            }
        }
    }

    /// Occupied cells.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Whether no point was kept.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Points refused so far.
    pub fn refused(&self) -> u64 {
        self.refused
    }

    /// The mean of each cell, in no particular order.
    pub fn means(&self) -> impl Iterator<Item = [f64; D]> + '_ {
        self.cells
            .values()
            .map(|(sum, n)| sum.map(|s| s / f64::from(*n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_anchored_at_the_origin_and_negative_coordinates_floor() {
        let mut g = CellMeans::<3>::new(1.0, 10);
        assert_eq!(g.add([-0.5, 0.5, 0.5]), Added::NewCell);
        assert_eq!(g.add([0.5, 0.5, 0.5]), Added::NewCell);
        assert_eq!(g.add([-0.1, 0.9, 0.1]), Added::Merged);
        assert_eq!(g.add([f64::NAN, 0.0, 0.0]), Added::Refused);
        assert_eq!(g.add([1e12, 0.0, 0.0]), Added::Refused);
        assert_eq!((g.len(), g.refused()), (2, 2));
    }
}
