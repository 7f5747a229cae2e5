//! The plain engine: one kiddo k-d tree query per point, in Morton order.
//! Kept as the reference [`super::NeighbourSearch`] is tested against, and as
//! the baseline in the benchmarks.

use rayon::prelude::*;

use std::num::NonZero;

use super::{KnnError, Real, check_points, squared};
use crate::spatial::morton::MortonFrame;

/// The plain engine: one kiddo k-d tree query per point, in Morton order.
pub struct KdTreeSearch<'a, S: Real> {
    points: &'a [[S; 3]],
    tree: Option<S::Tree>,
    order: Vec<u32>,
}

impl<S: Real> std::fmt::Debug for KdTreeSearch<'_, S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdTreeSearch")
            .field("points", &self.points.len())
            .finish_non_exhaustive()
    }
}

impl<'a, S: Real> KdTreeSearch<'a, S> {
    /// Builds the tree over `points`.
    ///
    /// # Errors
    /// As [`NeighbourSearch::build`], or a tree construction failure.
    pub fn build(points: &'a [[S; 3]]) -> Result<Self, KnnError> {
        check_points(points)?;
        let Some(frame) = MortonFrame::fit(points) else {
            return Ok(Self {
                points,
                tree: None,
                order: Vec::new(),
            });
        };
        let (_, order) = frame.sorted_keys(points);
        let tree = S::build_tree(points).map_err(|e| KnnError::Tree(e.to_string()))?;
        Ok(Self {
            points,
            tree: Some(tree),
            order,
        })
    }

    /// As [`NeighbourSearch::map_k_nearest`].
    ///
    /// # Errors
    /// `k == 0`.
    pub fn map_k_nearest<V, F>(
        &self,
        k: usize,
        reduce: F,
        progress: &(dyn Fn(u64) + Sync),
    ) -> Result<Vec<V>, KnnError>
    where
        V: Send + Copy + Default,
        F: Fn(&[S]) -> V + Sync,
    {
        let k = NonZero::new(k.min(self.points.len().max(1))).ok_or(KnnError::ZeroK)?;
        let Some(tree) = &self.tree else {
            return Ok(Vec::new());
        };
        const CHUNK: usize = 256;
        let values: Vec<(u32, V)> = self
            .order
            .par_chunks(CHUNK)
            .flat_map_iter(|chunk| {
                let mut nearest = Vec::new();
                let mut distances: Vec<S> = Vec::new();
                let out: Vec<(u32, V)> = chunk
                    .iter()
                    .map(|&i| {
                        let p = self.points[i as usize];
                        self.sorted_distances(tree, &p, k, &mut nearest, &mut distances);
                        (i, reduce(&distances))
                    })
                    .collect();
                progress(chunk.len() as u64);
                out
            })
            .collect();
        let mut result = vec![V::default(); self.points.len()];
        for (i, v) in values {
            result[i as usize] = v;
        }
        Ok(result)
    }

    /// For each of `queries` (points that are themselves among the indexed
    /// ones), calls `reduce` with the ascending squared distances to its `k`
    /// nearest indexed points, itself included: the same numbers
    /// [`super::NeighbourSearch::map_k_nearest`] hands over for that point,
    /// for a few points of a large set without solving all of them.
    ///
    /// # Errors
    /// `k == 0`.
    pub fn map_k_nearest_of<V, F>(
        &self,
        queries: &[[S; 3]],
        k: usize,
        reduce: F,
    ) -> Result<Vec<V>, KnnError>
    where
        V: Send + Copy + Default,
        F: Fn(&[S]) -> V + Sync,
    {
        let k = NonZero::new(k.min(self.points.len().max(1))).ok_or(KnnError::ZeroK)?;
        let Some(tree) = &self.tree else {
            return Ok(vec![V::default(); queries.len()]);
        };
        Ok(queries
            .par_iter()
            .map_init(
                || (Vec::new(), Vec::new()),
                |(nearest, distances): &mut (Vec<u32>, Vec<S>), p| {
                    self.sorted_distances(tree, p, k, nearest, distances);
                    reduce(distances)
                },
            )
            .collect())
    }

    /// Replaces `distances` with the ascending squared distances from `p` to
    /// its `k` nearest indexed points (`nearest` is scratch).
    fn sorted_distances(
        &self,
        tree: &S::Tree,
        p: &[S; 3],
        k: NonZero<usize>,
        nearest: &mut Vec<u32>,
        distances: &mut Vec<S>,
    ) {
        S::nearest(tree, p, k, nearest);
        distances.clear();
        distances.extend(nearest.iter().map(|&j| {
            let q = self.points[j as usize];
            squared(*p, q[0], q[1], q[2])
        }));
        distances.sort_unstable_by_key(|d| d.to_key());
    }
}
