//! Exact k-nearest-neighbour distances for every point of a cloud.
//!
//! Statistical Outlier Removal needs, for each of millions of points, the
//! distances to its k nearest neighbours. Querying a k-d tree once per point
//! in file order, as PCL and Open3D do, walks the tree from the root again
//! for every point and misses the cache on most steps. This engine
//! ([`NeighbourSearch`]) works on the Morton-sorted array instead:
//!
//! 1. The points are sorted along a Morton curve and copied into
//!    structure-of-arrays buffers in that order. The sorted keys form an
//!    implicit octree (see [`super::morton`]), cut into leaves of at most
//!    about k points.
//! 2. For each leaf, the runs of its 26 neighbouring cells at the same level
//!    are found by binary search, once for all the leaf's points. Every
//!    point of the leaf then scans those contiguous runs in a tight,
//!    vectorisable loop, skipping runs whose box lies beyond the distance
//!    that already holds k candidates, and selects the k smallest.
//! 3. The result is exact when the k-th distance is within the point's
//!    clearance to the edge of the 3×3×3 block of cells (triangle
//!    inequality). Points that fail (isolated outliers, the sparse edge of a
//!    scan) are redone by an exact best-first search of the implicit octree,
//!    seeded with the bound the first pass found.
//!
//! [`KdTreeSearch`] is the plain alternative: one [kiddo] k-d tree query per
//! point, in Morton order. It is kept as the reference the fast engine is
//! tested against and as the baseline in the benchmark (building kiddo's tree
//! alone takes longer than this engine's whole run at 10 M points).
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

use std::collections::BinaryHeap;
use std::num::NonZero;
use std::sync::Mutex;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::morton::{BITS_PER_AXIS, MortonFrame, OctreeCell, cell_run, octree_leaves};

/// Coordinate types the engines run on.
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
    /// The kiddo k-d tree over points of this type.
    type Tree: Send + Sync;
    /// Relative slack on every geometric bound, a hundred rounding units.
    const SLACK: f64;

    /// Builds the k-d tree; items are indices into `points`.
    fn build_tree(points: &[[Self; 3]]) -> Result<Self::Tree, kiddo::kd_tree::ConstructionError>;
    /// Replaces `out` with the indices of the `k` nearest points to `center`.
    /// Only items are asked for: kiddo answers a nearest-n query that also
    /// projects points by scanning every leaf.
    fn nearest(tree: &Self::Tree, center: &[Self; 3], k: NonZero<usize>, out: &mut Vec<u32>);
    /// Converts from `f64` (rounding).
    fn from_f64(v: f64) -> Self;
    /// A key that orders non-negative values as they compare (their bits).
    fn to_key(self) -> u64;
    /// The value of a key made by [`Real::to_key`].
    fn from_key(key: u64) -> Self;
}

macro_rules! impl_real {
    ($t:ty, $slack:expr) => {
        impl Real for $t {
            type Tree = ImmutableKdTree<$t, 3>;
            const SLACK: f64 = $slack;

            fn build_tree(
                points: &[[$t; 3]],
            ) -> Result<Self::Tree, kiddo::kd_tree::ConstructionError> {
                ImmutableKdTree::new_from_slice_parallel(points)
            }

            fn nearest(tree: &Self::Tree, center: &[$t; 3], k: NonZero<usize>, out: &mut Vec<u32>) {
                out.clear();
                out.extend(
                    tree.query(center)
                        .nearest_n::<SquaredEuclidean<$t>>(k)
                        .execute()
                        .into_iter()
                        .map(|found| found.item),
                );
            }

            #[allow(clippy::cast_possible_truncation)]
            fn from_f64(v: f64) -> Self {
                v as $t
            }

            #[inline]
            fn to_key(self) -> u64 {
                u64::from(self.to_bits())
            }

            #[inline]
            #[allow(clippy::cast_possible_truncation)]
            fn from_key(key: u64) -> Self {
                <$t>::from_bits(key as _)
            }
        }
    };
}

impl_real!(f32, 1e-5);
impl_real!(f64, 1e-12);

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

/// Largest coordinate magnitude accepted (squares must stay finite in f32).
const COORDINATE_LIMIT: f64 = 1e30;

fn check_points<S: Real>(points: &[[S; 3]]) -> Result<(), KnnError> {
    if u32::try_from(points.len()).is_err() {
        return Err(KnnError::TooManyPoints(points.len()));
    }
    if let Some(index) = points.iter().position(|p| {
        p.iter().any(|&c| {
            let v: f64 = c.into();
            !v.is_finite() || v.abs() > COORDINATE_LIMIT
        })
    }) {
        return Err(KnnError::BadCoordinate { index });
    }
    Ok(())
}

#[inline]
fn squared<S: Real>(p: [S; 3], x: S, y: S, z: S) -> S {
    let dx = p[0] - x;
    let dy = p[1] - y;
    let dz = p[2] - z;
    dx * dx + dy * dy + dz * dz
}

/// The fast engine: Morton-sorted structure of arrays over an implicit octree.
pub struct NeighbourSearch<'a, S: Real> {
    points: &'a [[S; 3]],
    index: Option<SortedIndex<S>>,
}

struct SortedIndex<S> {
    frame: MortonFrame,
    keys: Vec<u64>,
    order: Vec<u32>,
    x: Vec<S>,
    y: Vec<S>,
    z: Vec<S>,
}

impl<S: Real> std::fmt::Debug for NeighbourSearch<'_, S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NeighbourSearch")
            .field("points", &self.points.len())
            .finish_non_exhaustive()
    }
}

/// Leaves hold at most this many times k points.
const LEAF_POINTS_PER_K: f64 = 1.5;
/// Search radii, squared, as multiples of the previous point's k-th: the
/// loose one bounds the runs scanned, the tight share of it is tried first.
const TAU_LOOSE: f64 = 1.69;
const TIGHT_SHARE: f64 = 0.5;
/// Each retry widens the squared search radius by this factor.
const TAU_GROWTH: f64 = 1.25;
/// Runs of at most this many points are scanned whole by the exact search.
const EXACT_SCAN_RUN: usize = 32;
/// A finest-level leaf this large is tested for coincident points first.
const DUPLICATE_LEAF: usize = 1024;

/// One neighbouring run and its (widened) box.
#[derive(Debug, Clone, Copy)]
struct Run {
    start: usize,
    end: usize,
    lo: [f64; 3],
    hi: [f64; 3],
}

#[derive(Default)]
struct Scratch<S> {
    runs: Vec<Run>,
    distances: Vec<S>,
    selected: Vec<u64>,
    /// How many of `selected` the last selection filled.
    chosen: usize,
    sorted: Vec<S>,
    heap: BinaryHeap<u64>,
    stack: Vec<(OctreeCell, f64)>,
    failed: Vec<(usize, f64)>,
    tau: Option<S>,
}

#[inline]
fn box_distance_sq(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> f64 {
    let mut d = 0.0;
    for a in 0..3 {
        let e = if p[a] < lo[a] {
            lo[a] - p[a]
        } else if p[a] > hi[a] {
            p[a] - hi[a]
        } else {
            0.0
        };
        d += e * e;
    }
    d
}

impl<'a, S: Real> NeighbourSearch<'a, S> {
    /// Sorts and indexes `points`.
    ///
    /// # Errors
    /// Non-finite or huge coordinates, or more than 2^32 - 1 points.
    pub fn build(points: &'a [[S; 3]]) -> Result<Self, KnnError> {
        check_points(points)?;
        let Some(frame) = MortonFrame::fit(points) else {
            return Ok(Self {
                points,
                index: None,
            });
        };
        let (keys, order) = frame.sorted_keys(points);
        let gather = |axis: usize| -> Vec<S> {
            order
                .par_iter()
                .map(|&i| points[i as usize][axis])
                .collect()
        };
        let (x, (y, z)) = rayon::join(|| gather(0), || rayon::join(|| gather(1), || gather(2)));
        Ok(Self {
            points,
            index: Some(SortedIndex {
                frame,
                keys,
                order,
                x,
                y,
                z,
            }),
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
    /// `progress` is called with the number of points finished, a leaf at a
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
        let Some(index) = &self.index else {
            return Ok(Vec::new());
        };
        let n = self.points.len();
        let k = k.min(n);
        #[allow(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            clippy::cast_precision_loss
        )]
        let leaf_points = ((k as f64 * LEAF_POINTS_PER_K) as usize).max(8);
        let leaves = octree_leaves(&index.keys, leaf_points);
        let mut in_sorted_order = vec![V::default(); n];
        let mut slices: Vec<(&mut [V], &OctreeCell)> = Vec::with_capacity(leaves.len());
        let mut rest: &mut [V] = &mut in_sorted_order;
        for leaf in &leaves {
            let (head, tail) = rest.split_at_mut(leaf.len());
            slices.push((head, leaf));
            rest = tail;
        }
        let failures: Mutex<Vec<(usize, f64)>> = Mutex::new(Vec::new());
        slices
            .into_par_iter()
            .for_each_init(Scratch::default, |s, (out, leaf)| {
                s.failed.clear();
                index.solve_leaf(leaf, k, &reduce, s, out);
                if !s.failed.is_empty()
                    && let Ok(mut all) = failures.lock()
                {
                    all.extend_from_slice(&s.failed);
                }
                progress(leaf.len() as u64);
            });
        let failures = failures.into_inner().unwrap_or_default();
        let redone: Vec<(usize, V)> = failures
            .par_iter()
            .map_init(Scratch::default, |s, &(pos, bound)| {
                let p = [index.x[pos], index.y[pos], index.z[pos]];
                index.exact_k_nearest(p, k, bound, s);
                (pos, reduce(&s.sorted))
            })
            .collect();
        for (pos, value) in redone {
            in_sorted_order[pos] = value;
        }
        let mut result = vec![V::default(); n];
        for (&original, value) in index.order.iter().zip(in_sorted_order) {
            result[original as usize] = value;
        }
        Ok(result)
    }
}

impl<S: Real> SortedIndex<S> {
    #[inline]
    fn point(&self, pos: usize) -> [S; 3] {
        [self.x[pos], self.y[pos], self.z[pos]]
    }

    fn solve_leaf<V, F>(
        &self,
        leaf: &OctreeCell,
        k: usize,
        reduce: &F,
        s: &mut Scratch<S>,
        out: &mut [V],
    ) where
        V: Copy,
        F: Fn(&[S]) -> V,
    {
        if leaf.level == BITS_PER_AXIS
            && leaf.len() >= DUPLICATE_LEAF
            && k <= leaf.len()
            && self.all_coincide(leaf)
        {
            // Thousands of copies of one point: each one's k nearest are copies.
            s.sorted.clear();
            s.sorted.resize(k, S::default());
            let value = reduce(&s.sorted);
            out.fill(value);
            return;
        }
        // The runs of the 3×3×3 block of cells around the leaf.
        s.runs.clear();
        let cells = 1u64 << leaf.level;
        for dz in -1i64..=1 {
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let d = [dx, dy, dz];
                    let mut coords = [0u64; 3];
                    let mut inside = true;
                    for a in 0..3 {
                        let c = leaf.coords[a].wrapping_add_signed(d[a]);
                        inside &= c < cells;
                        coords[a] = c;
                    }
                    if !inside {
                        continue;
                    }
                    let (start, end) = if d == [0, 0, 0] {
                        (leaf.start, leaf.end)
                    } else {
                        cell_run(&self.keys, leaf.level, coords)
                    };
                    if start < end {
                        let (lo, hi) = self.frame.cell_box(leaf.level, coords);
                        s.runs.push(Run { start, end, lo, hi });
                    }
                }
            }
        }
        // The 3×3×3 block's exact extent; no points lie beyond the cube, so
        // a side at the cube's edge has unlimited clearance.
        let quantum = self.frame.quantum();
        let side = super::morton::cell_side(leaf.level);
        let low = self.frame.low();
        let mut region_lo = [f64::NEG_INFINITY; 3];
        let mut region_hi = [f64::INFINITY; 3];
        for a in 0..3 {
            #[allow(clippy::cast_precision_loss)]
            if leaf.coords[a] > 0 {
                region_lo[a] = low[a] + ((leaf.coords[a] - 1) * side) as f64 * quantum + quantum;
            }
            #[allow(clippy::cast_precision_loss)]
            if leaf.coords[a] + 2 <= cells {
                region_hi[a] = low[a] + ((leaf.coords[a] + 2) * side) as f64 * quantum - quantum;
            }
        }
        let scale = low.iter().map(|c| c.abs()).fold(0.0, f64::max) + quantum * 2f64.powi(22);
        let slack_abs = scale * S::SLACK;
        // The previous point's k-th distance (kept across leaves: neighbours
        // in Morton order have similar density) bounds this one's scan.
        let mut tau = s.tau;
        for (slot, pos) in (leaf.start..leaf.end).enumerate() {
            let p = self.point(pos);
            let p64 = p.map(Into::<f64>::into);
            self.select_in_runs(p, p64, k, tau, s);
            if s.chosen < k {
                // Fewer than k points in the whole block.
                s.failed.push((pos, f64::INFINITY));
                tau = None;
                continue;
            }
            let kth_sq: f64 = S::from_key(s.selected[k - 1]).into();
            tau = Some(S::from_f64(kth_sq * TAU_LOOSE));
            let clearance = (0..3)
                .map(|a| (p64[a] - region_lo[a]).min(region_hi[a] - p64[a]))
                .fold(f64::INFINITY, f64::min);
            if kth_sq.sqrt() <= clearance * (1.0 - S::SLACK) - slack_abs {
                s.sorted.clear();
                s.sorted
                    .extend(s.selected[..k].iter().map(|&key| S::from_key(key)));
                out[slot] = reduce(&s.sorted);
            } else {
                s.failed.push((pos, kth_sq));
            }
        }
        s.tau = tau;
    }

    /// Fills `s.selected` with the sorted keys of the `k` smallest squared
    /// distances from `p` to the points of `s.runs` (fewer if the runs hold
    /// fewer). A threshold `tau` that turns out to keep at least `k` values
    /// lets whole runs and most values be skipped; the result is exact
    /// either way.
    #[inline]
    fn select_in_runs(
        &self,
        p: [S; 3],
        p64: [f64; 3],
        k: usize,
        tau: Option<S>,
        s: &mut Scratch<S>,
    ) {
        let mut count = 0;
        if let Some(loose) = tau {
            // Distances to every point of the runs within the loose radius,
            // then the k smallest among those within the tight one, else
            // among those within the loose one.
            let loose64: f64 = loose.into();
            let prune = loose64 * (1.0 + 4.0 * S::SLACK);
            s.distances.clear();
            for run in &s.runs {
                if box_distance_sq(p64, run.lo, run.hi) > prune {
                    continue;
                }
                append_distances(
                    p,
                    &self.x[run.start..run.end],
                    &self.y[run.start..run.end],
                    &self.z[run.start..run.end],
                    &mut s.distances,
                );
            }
            // Find the smallest of a few radii that holds k points by
            // counting (cheap, vectorised), then gather only those: about k
            // of a few hundred pass, so a predictable branch beats a
            // branch-free compaction.
            let mut radius_sq = loose64 * TIGHT_SHARE;
            for _ in 0..4 {
                let tau = S::from_f64(radius_sq.min(loose64));
                if count_at_most(&s.distances, tau) >= k {
                    s.selected.clear();
                    s.selected.extend(
                        s.distances
                            .iter()
                            .filter(|&&d| d <= tau)
                            .map(|d| d.to_key()),
                    );
                    count = s.selected.len();
                    break;
                }
                if radius_sq >= loose64 {
                    break;
                }
                radius_sq *= TAU_GROWTH;
            }
        }
        if count < k {
            s.distances.clear();
            for run in &s.runs {
                append_distances(
                    p,
                    &self.x[run.start..run.end],
                    &self.y[run.start..run.end],
                    &self.z[run.start..run.end],
                    &mut s.distances,
                );
            }
            grow(&mut s.selected, s.distances.len());
            for (slot, d) in s.selected.iter_mut().zip(&s.distances) {
                *slot = d.to_key();
            }
            count = s.distances.len();
        }
        let chosen = &mut s.selected[..count];
        if count > k {
            chosen.select_nth_unstable(k - 1);
        }
        let kept = count.min(k);
        chosen[..kept].sort_unstable();
        s.chosen = kept;
    }

    fn all_coincide(&self, leaf: &OctreeCell) -> bool {
        let first = self.point(leaf.start);
        (leaf.start..leaf.end).all(|pos| {
            let q = self.point(pos);
            q[0].to_key() == first[0].to_key()
                && q[1].to_key() == first[1].to_key()
                && q[2].to_key() == first[2].to_key()
        })
    }

    /// Exact k nearest of `p` by best-first search of the implicit octree;
    /// `bound_sq` is a squared distance known to hold at least k points.
    /// Leaves the sorted squared distances in `s.sorted`.
    fn exact_k_nearest(&self, p: [S; 3], k: usize, bound_sq: f64, s: &mut Scratch<S>) {
        let p64 = p.map(Into::<f64>::into);
        s.heap.clear();
        s.stack.clear();
        let root = OctreeCell {
            level: 0,
            coords: [0; 3],
            start: 0,
            end: self.keys.len(),
        };
        s.stack.push((root, 0.0));
        let widen = 1.0 + 4.0 * S::SLACK;
        let mut children: Vec<(OctreeCell, f64)> = Vec::with_capacity(8);
        while let Some((cell, box_sq)) = s.stack.pop() {
            let worst = match s.heap.peek() {
                Some(&top) if s.heap.len() == k => S::from_key(top).into(),
                _ => bound_sq,
            };
            if box_sq > worst * widen {
                continue;
            }
            if cell.len() <= EXACT_SCAN_RUN || cell.level == BITS_PER_AXIS {
                for pos in cell.start..cell.end {
                    let key = squared(p, self.x[pos], self.y[pos], self.z[pos]).to_key();
                    if s.heap.len() < k {
                        s.heap.push(key);
                    } else if s.heap.peek().is_some_and(|&top| key < top) {
                        s.heap.pop();
                        s.heap.push(key);
                    }
                }
                continue;
            }
            // Split into children, nearest popped first.
            let level = cell.level + 1;
            let shift = 3 * (BITS_PER_AXIS - level);
            let mut child_start = cell.start;
            children.clear();
            for digit in 0..8u64 {
                let child_end = child_start
                    + self.keys[child_start..cell.end]
                        .partition_point(|&key| (key >> shift) & 7 <= digit);
                if child_end > child_start {
                    let coords = [0, 1, 2].map(|a| cell.coords[a] * 2 + ((digit >> a) & 1));
                    let (lo, hi) = self.frame.cell_box(level, coords);
                    let child = OctreeCell {
                        level,
                        coords,
                        start: child_start,
                        end: child_end,
                    };
                    children.push((child, box_distance_sq(p64, lo, hi)));
                }
                child_start = child_end;
            }
            children.sort_unstable_by(|a, b| b.1.total_cmp(&a.1));
            s.stack.extend_from_slice(&children);
        }
        s.sorted.clear();
        s.sorted.extend(s.heap.drain().map(S::from_key));
        s.sorted.sort_unstable_by_key(|d| d.to_key());
    }
}

/// Appends the squared distances from `p` to the points `(x, y, z)`.
/// Compiled for several instruction sets and picked at run time.
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+sse4.2"))]
fn append_distances<S: Real>(p: [S; 3], x: &[S], y: &[S], z: &[S], out: &mut Vec<S>) {
    out.extend(
        x.iter()
            .zip(y)
            .zip(z)
            .map(|((&x, &y), &z)| squared(p, x, y, z)),
    );
}

/// How many of `distances` are at most `tau` (vectorised).
#[multiversion::multiversion(targets("x86_64+avx2", "x86_64+sse4.2"))]
fn count_at_most<S: Real>(distances: &[S], tau: S) -> usize {
    distances.iter().map(|&d| usize::from(d <= tau)).sum()
}

/// Makes `buffer` at least `len` long, growing only (no clearing).
#[inline]
fn grow(buffer: &mut Vec<u64>, len: usize) {
    if buffer.len() < len {
        buffer.resize(len, 0);
    }
}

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
                        S::nearest(tree, &p, k, &mut nearest);
                        distances.clear();
                        distances.extend(nearest.iter().map(|&j| {
                            let q = self.points[j as usize];
                            squared(p, q[0], q[1], q[2])
                        }));
                        distances.sort_unstable_by_key(|d| d.to_key());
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
            .map(|q| squared(p, q[0], q[1], q[2]))
            .collect();
        d.sort_unstable_by_key(|v| v.to_key());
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
                } else if i % 11 == 0 {
                    // Exact duplicates.
                    [0.25, 0.25, 0.0]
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

    fn fingerprint<S: Real>(d: &[S]) -> f64 {
        d.iter().fold(0.0f64, |a, &b| a * 1.000_001 + b.into())
    }

    #[test]
    fn both_engines_match_brute_force_on_mixed_density() {
        let points = clustered_cloud(3000, 7);
        let fast = NeighbourSearch::build(&points).unwrap();
        let plain = KdTreeSearch::build(&points).unwrap();
        for k in [1, 2, 7, 21, 51] {
            let got = fast.map_k_nearest(k, fingerprint, &|_| {}).unwrap();
            let reference = plain.map_k_nearest(k, fingerprint, &|_| {}).unwrap();
            for i in 0..points.len() {
                let want = fingerprint(&brute(&points, i, k));
                assert_eq!(got[i], want, "fast engine, k={k} point {i}");
                assert_eq!(reference[i], want, "kiddo engine, k={k} point {i}");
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
    fn far_offset_clouds_are_exact() {
        // A cloud far from the origin: quantisation and slack must still hold.
        let points: Vec<[f64; 3]> = clustered_cloud(1000, 9)
            .into_iter()
            .map(|p| {
                [
                    1e5 + f64::from(p[0]),
                    -2e4 + f64::from(p[1]),
                    3e3 + f64::from(p[2]),
                ]
            })
            .collect();
        let search = NeighbourSearch::build(&points).unwrap();
        let got = search.map_k_nearest(6, fingerprint, &|_| {}).unwrap();
        for (i, &g) in got.iter().enumerate() {
            assert_eq!(g, fingerprint(&brute(&points, i, 6)), "point {i}");
        }
    }

    #[test]
    fn duplicates_and_tiny_clouds() {
        let points = vec![[1.0f32, 1.0, 1.0]; 3000];
        let search = NeighbourSearch::build(&points).unwrap();
        let got = search
            .map_k_nearest(5, |d| (d.len(), d[4]), &|_| {})
            .unwrap();
        assert!(got.iter().all(|&d| d == (5, 0.0)));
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
