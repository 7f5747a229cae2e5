//! A k-d tree over local `f32` positions (kiddo's immutable tree) with the
//! queries geometry and registration need.
//!
//! Items are indices into the slice the tree was built from. k-nearest
//! queries fetch items only and look coordinates up in the slice: kiddo
//! answers a nearest-n query that also projects points by scanning every
//! leaf, which is orders of magnitude slower.
//!
//! ```
//! use mobiscan_algorithms::geometry::search::PointIndex;
//! let points = vec![[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
//! let index = PointIndex::build(&points)?;
//! let (nearest, d2) = index.nearest(&[0.9, 0.0, 0.0]).ok_or("no answer")?;
//! assert_eq!(nearest, 1);
//! assert!((d2 - 0.01).abs() < 1e-6);
//! let mut found = Vec::new();
//! index.within(&[0.0, 0.0, 0.0], 1.5, &mut found);
//! found.sort();
//! assert_eq!(found, vec![0, 1]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A cloud cannot be indexed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum IndexError {
    /// No points.
    #[error("the cloud has no points")]
    Empty,
    /// A coordinate is NaN or infinite.
    #[error("point {0} has a coordinate that is not finite")]
    NonFinite(usize),
    /// More points than 32-bit indices address.
    #[error("{0} points are more than a 32-bit index addresses")]
    TooMany(usize),
    /// The tree could not be built.
    #[error("k-d tree construction failed: {0}")]
    Construction(String),
}

/// A k-d tree over a slice of positions.
pub struct PointIndex<'a> {
    points: &'a [[f32; 3]],
    tree: ImmutableKdTree<f32, 3>,
}

impl std::fmt::Debug for PointIndex<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PointIndex")
            .field("points", &self.points.len())
            .finish_non_exhaustive()
    }
}

impl<'a> PointIndex<'a> {
    /// Builds the tree (in parallel for large clouds).
    ///
    /// # Errors
    /// No points, a non-finite coordinate, or more than `u32::MAX` points.
    pub fn build(points: &'a [[f32; 3]]) -> Result<Self, IndexError> {
        if points.is_empty() {
            return Err(IndexError::Empty);
        }
        if points.len() >= u32::MAX as usize {
            return Err(IndexError::TooMany(points.len()));
        }
        if let Some(i) = points.iter().position(|p| !super::finite(p)) {
            return Err(IndexError::NonFinite(i));
        }
        let tree = ImmutableKdTree::new_from_slice_parallel(points)
            .map_err(|e| IndexError::Construction(e.to_string()))?;
        Ok(Self { points, tree })
    }

    /// The indexed positions.
    pub fn points(&self) -> &'a [[f32; 3]] {
        self.points
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the index is empty (never true: building requires points).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The nearest point and its squared distance (`None` only for a
    /// non-finite query).
    #[inline]
    pub fn nearest(&self, query: &[f32; 3]) -> Option<(u32, f32)> {
        if !super::finite(query) {
            return None;
        }
        let found = self
            .tree
            .query(query)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        Some((found.item, found.distance))
    }

    /// Replaces `out` with the indices of the `k` nearest points, nearest
    /// first (the query point itself included when it is indexed).
    pub fn k_nearest(&self, query: &[f32; 3], k: usize, out: &mut Vec<u32>) {
        out.clear();
        let Some(k) = NonZero::new(k.min(self.points.len())) else {
            return;
        };
        if !super::finite(query) {
            return;
        }
        out.extend(
            self.tree
                .query(query)
                .nearest_n::<SquaredEuclidean<f32>>(k)
                .execute()
                .into_iter()
                .map(|found| found.item),
        );
    }

    /// Replaces `out` with the indices of all points within `radius`
    /// (inclusive), in no particular order.
    pub fn within(&self, query: &[f32; 3], radius: f32, out: &mut Vec<u32>) {
        out.clear();
        if !super::finite(query) || radius.is_nan() || radius < 0.0 {
            return;
        }
        self.tree
            .query(query)
            .within::<SquaredEuclidean<f32>>(radius * radius)
            .unsorted()
            .visit(|found| out.push(found.item));
    }

    /// Like [`PointIndex::within`] but keeps at most the `max` nearest
    /// (Open3D's hybrid search), nearest first.
    pub fn within_nearest(&self, query: &[f32; 3], radius: f32, max: usize, out: &mut Vec<u32>) {
        out.clear();
        let Some(k) = NonZero::new(max.min(self.points.len())) else {
            return;
        };
        if !super::finite(query) || radius.is_nan() || radius < 0.0 {
            return;
        }
        out.extend(
            self.tree
                .query(query)
                .nearest_n::<SquaredEuclidean<f32>>(k)
                .within(radius * radius)
                .execute()
                .into_iter()
                .map(|found| found.item),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Vec<[f32; 3]> {
        (0..1000)
            .map(|i| [(i % 10) as f32, ((i / 10) % 10) as f32, (i / 100) as f32])
            .collect()
    }

    #[test]
    fn queries_agree_with_brute_force() {
        let points = grid();
        let index = PointIndex::build(&points).unwrap();
        let q = [4.3f32, 5.6, 2.2];
        let d2 = |p: &[f32; 3]| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>();
        let (i, d) = index.nearest(&q).unwrap();
        assert_eq!(points[i as usize], [4.0, 6.0, 2.0]);
        assert!((d - d2(&points[i as usize])).abs() < 1e-6);
        let mut out = Vec::new();
        index.within(&q, 1.5, &mut out);
        let mut want: Vec<u32> = (0..1000u32)
            .filter(|&j| d2(&points[j as usize]) <= 2.25)
            .collect();
        out.sort_unstable();
        want.sort_unstable();
        assert_eq!(out, want);
        index.k_nearest(&q, 5, &mut out);
        assert_eq!(out.len(), 5);
        assert_eq!(out[0], i);
        index.within_nearest(&q, 1.5, 3, &mut out);
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|&j| d2(&points[j as usize]) <= 2.25));
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        assert_eq!(PointIndex::build(&[]).unwrap_err(), IndexError::Empty);
        let bad = vec![[0.0, 0.0, 0.0], [f32::NAN, 0.0, 0.0]];
        assert_eq!(
            PointIndex::build(&bad).unwrap_err(),
            IndexError::NonFinite(1)
        );
        let one = vec![[1.0f32, 2.0, 3.0]];
        let index = PointIndex::build(&one).unwrap();
        assert_eq!(index.nearest(&[f32::NAN, 0.0, 0.0]), None);
        let mut out = Vec::new();
        index.k_nearest(&[0.0; 3], 10, &mut out);
        assert_eq!(out, vec![0]);
    }
}
