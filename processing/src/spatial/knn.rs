//! Exact k-nearest-neighbour distances for every point of a cloud.
//!
//! Statistical Outlier Removal needs, for each of millions of points, the
//! distances to its k nearest neighbours. Querying a k-d tree once per point
//! in file order (what PCL and Open3D do) wastes most of its time walking the
//! tree again from the root and missing the cache. This engine instead:
//!
//! 1. sorts the points along a Morton curve and cuts the order into the
//!    leaves of an octree ("blocks" of at most a few dozen points that are
//!    close in space and contiguous in memory);
//! 2. for each block, asks a [kiddo] k-d tree once for every point within
//!    `r_block + d_k` of the block's centre, where `d_k` is estimated from
//!    the block before, and copies them into small structure-of-arrays
//!    buffers;
//! 3. computes the distances of each block point to all candidates in a
//!    tight, vectorisable loop and selects the k smallest;
//! 4. verifies, by the triangle inequality, that every point's true k
//!    neighbours were among the candidates (`|p - c| + d_k(p) <= radius`);
//!    points that fail are redone with the radius their own result proves
//!    sufficient, so the answer is exact, not approximate.
//!
//! Blocks whose candidate sets would be very large (an isolated point above
//! a dense surface) fall back to one k-d tree query per point.
//!
//! Distances are computed in the coordinate type (`f32` or `f64`) with the
//! operation order `((dx·dx + dy·dy) + dz·dz)`, the same as FLANN and
//! nanoflann, so that results match PCL and Open3D bit for bit.
//!
//! ```
//! use mobiscan_processing::spatial::knn::NeighbourSearch;
//! let points: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
//! let search = NeighbourSearch::build(&points)?;
//! // Squared distances to the 3 nearest points, the point itself included.
//! let nearest = search.map_k_nearest(3, |d2| d2[2], &|_| {})?;
//! assert_eq!(nearest[0], 4.0); // neighbours of point 0 are 0, 1, 2
//! assert_eq!(nearest[50], 1.0); // neighbours of point 50 are 50, 49, 51
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::num::NonZero;
use std::ops::Range;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::morton::{MortonFrame, octree_blocks};

/// Coordinate types the engine runs on.
pub trait Real:
    Copy
    + Send
    + Sync
    + PartialOrd
    + Default
    + std::fmt::Debug
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + Into<f64>
    + 'static
{
    /// The k-d tree over points of this type.
    type Tree: Send + Sync;
    /// Relative slack on the verification radius, a hundred rounding units.
    const SLACK: f64;
    /// Largest magnitude a coordinate may have (the tree reserves `MAX`).
    const LIMIT: f64;

    /// Builds the tree; items are indices into `points`.
    fn build_tree(points: &[[Self; 3]]) -> Result<Self::Tree, kiddo::kd_tree::ConstructionError>;
    /// Appends every point within `radius` of `center` to `out`.
    fn gather(tree: &Self::Tree, center: &[Self; 3], radius: f64, out: &mut Candidates<Self>);
    /// Appends the `k` nearest points to `center` (ties broken by the tree).
    fn nearest(
        tree: &Self::Tree,
        center: &[Self; 3],
        k: NonZero<usize>,
        out: &mut Candidates<Self>,
    );
    /// Converts from `f64` (rounding).
    fn from_f64(v: f64) -> Self;
    /// Total order for sorting (the values are never NaN).
    fn total_cmp(&self, other: &Self) -> std::cmp::Ordering;
}

macro_rules! impl_real {
    ($t:ty, $slack:expr) => {
        impl Real for $t {
            type Tree = ImmutableKdTree<$t, 3>;
            const SLACK: f64 = $slack;
            const LIMIT: f64 = 1e30;

            fn build_tree(
                points: &[[$t; 3]],
            ) -> Result<Self::Tree, kiddo::kd_tree::ConstructionError> {
                ImmutableKdTree::new_from_slice_parallel(points)
            }

            fn gather(tree: &Self::Tree, center: &[$t; 3], radius: f64, out: &mut Candidates<$t>) {
                let radius_sq = <$t>::from_f64(radius * radius);
                tree.query(center)
                    .within::<SquaredEuclidean<$t>>(radius_sq)
                    .unsorted()
                    .with_points()
                    .visit(|found| out.push(found.point));
            }

            fn nearest(
                tree: &Self::Tree,
                center: &[$t; 3],
                k: NonZero<usize>,
                out: &mut Candidates<$t>,
            ) {
                for found in tree
                    .query(center)
                    .nearest_n::<SquaredEuclidean<$t>>(k)
                    .with_points()
                    .execute()
                {
                    out.push(found.point);
                }
            }

            #[allow(clippy::cast_possible_truncation)]
            fn from_f64(v: f64) -> Self {
                v as $t
            }

            fn total_cmp(&self, other: &Self) -> std::cmp::Ordering {
                <$t>::total_cmp(self, other)
            }
        }
    };
}

impl_real!(f32, 1e-5);
impl_real!(f64, 1e-12);

/// Candidate neighbours in structure-of-arrays form, reused across blocks.
#[derive(Debug, Default)]
pub struct Candidates<S> {
    x: Vec<S>,
    y: Vec<S>,
    z: Vec<S>,
}

impl<S: Real> Candidates<S> {
    fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.z.clear();
    }

    #[inline]
    fn push(&mut self, p: [S; 3]) {
        self.x.push(p[0]);
        self.y.push(p[1]);
        self.z.push(p[2]);
    }

    fn len(&self) -> usize {
        self.x.len()
    }

    /// Squared distances from `p` to every candidate, in FLANN's order of
    /// operations.
    #[inline]
    fn squared_distances(&self, p: [S; 3], out: &mut Vec<S>) {
        out.clear();
        out.extend(
            self.x
                .iter()
                .zip(&self.y)
                .zip(&self.z)
                .map(|((&x, &y), &z)| {
                    let dx = p[0] - x;
                    let dy = p[1] - y;
                    let dz = p[2] - z;
                    dx * dx + dy * dy + dz * dz
                }),
        );
    }
}

/// A neighbour search could not be set up or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum KnnError {
    /// More points than the index type holds.
    #[error("{0} points exceed the 2^32 - 1 the neighbour index holds")]
    TooManyPoints(usize),
    /// A coordinate is NaN, infinite or beyond ±1e30.
    #[error("point {index} has a coordinate that is not finite or beyond ±1e30")]
    BadCoordinate {
        /// The point.
        index: usize,
    },
    /// `k` must be at least 1.
    #[error("k must be at least 1")]
    ZeroK,
    /// The k-d tree refused the points.
    #[error("k-d tree construction failed: {0}")]
    Tree(String),
}

/// An index over a fixed set of points for all-points k-nearest queries.
pub struct NeighbourSearch<'a, S: Real> {
    points: &'a [[S; 3]],
    tree: Option<S::Tree>,
    order: Vec<u32>,
    blocks: Vec<Range<usize>>,
}

impl<S: Real> std::fmt::Debug for NeighbourSearch<'_, S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NeighbourSearch")
            .field("points", &self.points.len())
            .field("blocks", &self.blocks.len())
            .finish()
    }
}

/// Most points a block holds; small blocks keep candidate sets tight.
const BLOCK_POINTS: usize = 24;
/// A block whose candidates exceed this many per needed neighbour falls back
/// to per-point tree queries.
const MAX_CANDIDATES_PER_NEIGHBOUR: usize = 48;

struct Scratch<S> {
    candidates: Candidates<S>,
    distances: Vec<S>,
    selected: Vec<S>,
    block_points: Vec<[S; 3]>,
    pending: Vec<usize>,
    estimate: f64,
}

impl<S: Real> Scratch<S> {
    fn new() -> Self {
        Self {
            candidates: Candidates {
                x: Vec::new(),
                y: Vec::new(),
                z: Vec::new(),
            },
            distances: Vec::new(),
            selected: Vec::new(),
            block_points: Vec::new(),
            pending: Vec::new(),
            estimate: 0.0,
        }
    }
}

impl<'a, S: Real> NeighbourSearch<'a, S> {
    /// Indexes `points`.
    ///
    /// # Errors
    /// Non-finite or huge coordinates, more than 2^32 - 1 points, or a tree
    /// construction failure.
    pub fn build(points: &'a [[S; 3]]) -> Result<Self, KnnError> {
        if u32::try_from(points.len()).is_err() {
            return Err(KnnError::TooManyPoints(points.len()));
        }
        if let Some(index) = points.iter().position(|p| {
            p.iter().any(|&c| {
                let v: f64 = c.into();
                !v.is_finite() || v.abs() > S::LIMIT
            })
        }) {
            return Err(KnnError::BadCoordinate { index });
        }
        let Some(frame) = MortonFrame::fit(points) else {
            return Ok(Self {
                points,
                tree: None,
                order: Vec::new(),
                blocks: Vec::new(),
            });
        };
        let (keys, order) = frame.sorted_keys(points);
        let blocks = octree_blocks(&keys, BLOCK_POINTS);
        drop(keys);
        let tree = S::build_tree(points).map_err(|e| KnnError::Tree(e.to_string()))?;
        Ok(Self {
            points,
            tree: Some(tree),
            order,
            blocks,
        })
    }

    /// The indexed points.
    pub fn points(&self) -> &'a [[S; 3]] {
        self.points
    }

    /// For every point, calls `reduce` with the squared distances to its `k`
    /// nearest points, the point itself (distance 0) included, in ascending
    /// order, and returns the results in point order. With fewer than `k`
    /// points in all, every point's list holds all of them.
    ///
    /// `progress` is called with the number of points finished, a block at a
    /// time, from worker threads.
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
        if k == 0 {
            return Err(KnnError::ZeroK);
        }
        let Some(tree) = &self.tree else {
            return Ok(Vec::new());
        };
        let k = k.min(self.points.len());
        let mut in_block_order = vec![V::default(); self.points.len()];
        let mut slices: Vec<(&mut [V], Range<usize>)> = Vec::with_capacity(self.blocks.len());
        let mut rest: &mut [V] = &mut in_block_order;
        for block in &self.blocks {
            let (head, tail) = rest.split_at_mut(block.len());
            slices.push((head, block.clone()));
            rest = tail;
        }
        slices
            .into_par_iter()
            .for_each_init(Scratch::new, |scratch, (out, block)| {
                let items = &self.order[block];
                self.solve_block(tree, items, k, &reduce, scratch, out);
                progress(items.len() as u64);
            });
        let mut result = vec![V::default(); self.points.len()];
        for (&index, value) in self.order.iter().zip(in_block_order) {
            result[index as usize] = value;
        }
        Ok(result)
    }

    fn solve_block<V, F>(
        &self,
        tree: &S::Tree,
        items: &[u32],
        k: usize,
        reduce: &F,
        s: &mut Scratch<S>,
        out: &mut [V],
    ) where
        F: Fn(&[S]) -> V,
    {
        s.block_points.clear();
        s.block_points
            .extend(items.iter().map(|&i| self.points[i as usize]));
        let (center, center_f64) = bounding_center(&s.block_points);
        let offsets: Vec<f64> = s
            .block_points
            .iter()
            .map(|p| distance_f64(p, &center_f64))
            .collect();
        let block_radius = offsets.iter().copied().fold(0.0, f64::max);
        let scale = block_radius + center_f64.iter().map(|c| c.abs()).fold(0.0, f64::max);
        let slack_abs = scale * S::SLACK + f64::MIN_POSITIVE;
        let guess = if s.estimate > 0.0 {
            s.estimate
        } else {
            block_radius.max(slack_abs)
        };
        let mut radius = block_radius + guess;
        s.pending.clear();
        s.pending.extend(0..items.len());
        let mut worst_kth: f64 = 0.0;
        let mut tau = None;
        while !s.pending.is_empty() {
            s.candidates.clear();
            S::gather(tree, &center, radius, &mut s.candidates);
            if s.candidates.len() < k {
                radius = radius * 2.0 + slack_abs;
                continue;
            }
            if s.candidates.len() > MAX_CANDIDATES_PER_NEIGHBOUR * k.max(8) + items.len() {
                // Sparse point near dense ones: per-point queries are cheaper.
                for &j in &s.pending {
                    s.candidates.clear();
                    let Some(k_nz) = NonZero::new(k) else { return };
                    S::nearest(tree, &s.block_points[j], k_nz, &mut s.candidates);
                    s.candidates
                        .squared_distances(s.block_points[j], &mut s.distances);
                    s.distances.sort_unstable_by(S::total_cmp);
                    out[j] = reduce(&s.distances[..k]);
                }
                s.pending.clear();
                break;
            }
            let mut needed: f64 = 0.0;
            let mut still_pending = 0;
            for slot in 0..s.pending.len() {
                let j = s.pending[slot];
                let p = s.block_points[j];
                s.candidates.squared_distances(p, &mut s.distances);
                select_smallest(&s.distances, k, tau, &mut s.selected);
                let kth_sq: f64 = s.selected[k - 1].into();
                let kth = kth_sq.sqrt();
                tau = Some(S::from_f64(kth_sq * 1.69));
                let reach = offsets[j] + kth;
                if reach <= radius * (1.0 - S::SLACK) - slack_abs {
                    out[j] = reduce(&s.selected[..k]);
                    worst_kth = worst_kth.max(kth);
                } else {
                    // Not proven: the true neighbours may lie outside the
                    // gathered ball. `reach` bounds what is needed.
                    needed = needed.max(reach);
                    s.pending[still_pending] = j;
                    still_pending += 1;
                }
            }
            s.pending.truncate(still_pending);
            radius = needed * (1.0 + 4.0 * S::SLACK) + 2.0 * slack_abs;
        }
        if worst_kth > 0.0 {
            s.estimate = worst_kth * 1.1;
        }
    }
}

/// Selects the `k` smallest of `distances` into `selected`, ascending. A
/// threshold `tau` (from the previous point) that keeps at least `k` values
/// lets most of them be skipped; the result is exact either way.
#[inline]
fn select_smallest<S: Real>(distances: &[S], k: usize, tau: Option<S>, selected: &mut Vec<S>) {
    selected.clear();
    if let Some(tau) = tau {
        selected.extend(distances.iter().copied().filter(|&d| d <= tau));
    }
    if selected.len() < k {
        selected.clear();
        selected.extend_from_slice(distances);
    }
    if selected.len() > 2 * k {
        selected.select_nth_unstable_by(k - 1, S::total_cmp);
        selected.truncate(k);
    }
    selected.sort_unstable_by(S::total_cmp);
}

fn bounding_center<S: Real>(points: &[[S; 3]]) -> ([S; 3], [f64; 3]) {
    let mut low = [f64::INFINITY; 3];
    let mut high = [f64::NEG_INFINITY; 3];
    for p in points {
        for axis in 0..3 {
            let v: f64 = p[axis].into();
            low[axis] = low[axis].min(v);
            high[axis] = high[axis].max(v);
        }
    }
    let c = [
        0.5 * (low[0] + high[0]),
        0.5 * (low[1] + high[1]),
        0.5 * (low[2] + high[2]),
    ];
    let center = [S::from_f64(c[0]), S::from_f64(c[1]), S::from_f64(c[2])];
    // Use the rounded centre for the offsets too, so the gather ball and the
    // triangle-inequality check describe the same sphere.
    (
        center,
        [center[0].into(), center[1].into(), center[2].into()],
    )
}

fn distance_f64<S: Real>(p: &[S; 3], c: &[f64; 3]) -> f64 {
    let d = |a: usize| {
        let v: f64 = p[a].into();
        v - c[a]
    };
    (d(0) * d(0) + d(1) * d(1) + d(2) * d(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Brute force: the k smallest squared distances, ascending.
    fn brute<S: Real>(points: &[[S; 3]], i: usize, k: usize) -> Vec<S> {
        let p = points[i];
        let mut d: Vec<S> = points
            .iter()
            .map(|q| {
                let dx = p[0] - q[0];
                let dy = p[1] - q[1];
                let dz = p[2] - q[2];
                dx * dx + dy * dy + dz * dz
            })
            .collect();
        d.sort_unstable_by(S::total_cmp);
        d.truncate(k);
        d
    }

    fn clustered_cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                if i % 50 == 0 {
                    // Sparse outliers far from the surface.
                    [
                        rng.random_range(-3.0..3.0),
                        rng.random_range(-3.0..3.0),
                        rng.random_range(-3.0..3.0),
                    ]
                } else if i % 7 == 0 {
                    // A dense cluster.
                    [
                        0.5 + rng.random_range(0.0..0.01),
                        0.5,
                        rng.random_range(0.0..0.01),
                    ]
                } else {
                    let u: f32 = rng.random_range(0.0..1.0);
                    let v: f32 = rng.random_range(0.0..1.0);
                    [
                        u,
                        v,
                        0.1 * (6.0 * u).sin() + rng.random_range(-0.001..0.001),
                    ]
                }
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_on_mixed_density() {
        let points = clustered_cloud(3000, 7);
        let search = NeighbourSearch::build(&points).unwrap();
        for k in [1, 2, 7, 21, 51] {
            let got = search
                .map_k_nearest(
                    k,
                    |d| {
                        d.to_vec()
                            .into_iter()
                            .fold(0.0f64, |a, b| a * 1.000_001 + f64::from(b))
                    },
                    &|_| {},
                )
                .unwrap();
            for i in 0..points.len() {
                let want = brute(&points, i, k)
                    .into_iter()
                    .fold(0.0f64, |a, b| a * 1.000_001 + f64::from(b));
                assert_eq!(got[i], want, "k={k} point {i}");
            }
        }
    }

    #[test]
    fn f64_matches_brute_force() {
        let points: Vec<[f64; 3]> = clustered_cloud(1500, 3)
            .into_iter()
            .map(|p| p.map(f64::from))
            .collect();
        let search = NeighbourSearch::build(&points).unwrap();
        let got = search.map_k_nearest(10, |d| d[9], &|_| {}).unwrap();
        for (i, &g) in got.iter().enumerate() {
            assert_eq!(g, brute(&points, i, 10)[9]);
        }
    }

    #[test]
    fn duplicates_and_tiny_clouds() {
        let points = vec![[1.0f32, 1.0, 1.0]; 40];
        let search = NeighbourSearch::build(&points).unwrap();
        let got = search.map_k_nearest(5, |d| d[4], &|_| {}).unwrap();
        assert!(got.iter().all(|&d| d == 0.0));
        let two = [[0.0f32, 0.0, 0.0], [3.0, 4.0, 0.0]];
        let search = NeighbourSearch::build(&two).unwrap();
        // k larger than the cloud: every point sees all points.
        let got = search
            .map_k_nearest(10, |d| (d.len(), d[d.len() - 1]), &|_| {})
            .unwrap();
        assert_eq!(got, vec![(2, 25.0), (2, 25.0)]);
    }

    #[test]
    fn rejects_bad_input() {
        let points = [[0.0f32, f32::NAN, 0.0]];
        assert_eq!(
            NeighbourSearch::build(&points).unwrap_err(),
            KnnError::BadCoordinate { index: 0 }
        );
        let ok = [[0.0f32; 3]];
        let search = NeighbourSearch::build(&ok).unwrap();
        assert_eq!(
            search.map_k_nearest(0, |d| d[0], &|_| {}).unwrap_err(),
            KnnError::ZeroK
        );
        let empty: [[f32; 3]; 0] = [];
        let search = NeighbourSearch::build(&empty).unwrap();
        assert!(
            search
                .map_k_nearest(3, |d| d[0], &|_| {})
                .unwrap()
                .is_empty()
        );
    }
}
