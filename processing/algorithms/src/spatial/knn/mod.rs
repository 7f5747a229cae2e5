//! Exact k-nearest-neighbour distances for every point of a cloud.
//!
//! Statistical Outlier Removal needs, for each of millions of points, the
//! distances to its k nearest neighbours. Querying a k-d tree once per point
//! in file order, as PCL and Open3D do, walks the tree from the root again
//! for every point and misses the cache on most steps. This engine
//! ([`NeighbourSearch`]) is a grid accelerator on the Morton-sorted array
//! instead (an implicit octree: no tree is built, only a sort):
//!
//! 1. The points are sorted along a Morton curve and copied into
//!    structure-of-arrays buffers in that order. The sorted keys form an
//!    implicit octree (see [`super::morton`]), cut into leaves of at most
//!    about 1.5 k points; leaves are handed to the threads in curve order,
//!    in contiguous chunks, so each thread works on one region at a time.
//! 2. Each leaf's points are solved from a 3×3×3 block of cells around
//!    them, at the level whose cells are about as wide as the previous
//!    point's k-th distance (its neighbour on the curve, of similar
//!    density): a leaf narrower than that uses its ancestor's block (shared
//!    by the sibling leaves after it), a leaf much wider is split by the
//!    cells of a finer level, each group with its own smaller block. The
//!    runs of the block's 26 neighbouring cells are found by galloping
//!    search from the leaf's entry in a table of the leaves' key ranges
//!    ([`LeafTable`], one entry per leaf of up to 1.5·k points: its
//!    galloping steps land on far fewer cache lines than the keys'), or
//!    taken from the previous block, which mostly overlaps; their
//!    points are copied once into a small
//!    contiguous buffer. Every point of the leaf scans that buffer in one
//!    vectorised pass that computes each distance and keeps (branch-free)
//!    only those within a little more than the previous point's k-th
//!    distance (its neighbour on the curve, so of similar density); the
//!    distances themselves are not stored. When fewer than k are kept, all
//!    distances are computed and the radius is widened by counting until k
//!    fall inside. The k smallest are sorted in fixed scratch buffers (17 to
//!    32 values by a branch-free AVX2 sorting network): no allocation per
//!    point.
//! 3. The result is exact when the k-th distance is within the point's
//!    clearance to the edge of the 3×3×3 block of cells (triangle
//!    inequality). Points that fail (isolated outliers, dust, the sparse
//!    edge of a scan), and leaves whose block is too full to scan for each
//!    point, are redone one by one: from a squared distance known to hold k
//!    points, the 3×3×3 block of the finest cells at least that wide
//!    contains every candidate; it is scanned if small, else searched depth
//!    first (nearest child first, small cells scanned whole, vectorised).
//!
//! [`KdTreeSearch`] is the plain alternative: one [kiddo] k-d tree query per
//! point, in Morton order. It is kept as the reference the fast engine is
//! tested against (`cargo bench -p mobiscan-algorithms --bench sor -- CLOUD
//! open3d 20 2 --check` compares every point of a real cloud) and as the
//! baseline in the benchmark (building kiddo's tree alone takes longer than
//! this engine's whole run at 10 M points).
//!
//! Distances are computed in the coordinate type (`f32` or `f64`) with the
//! operation order `((dx·dx + dy·dy) + dz·dz)`, the same as FLANN and
//! nanoflann, so that results match PCL and Open3D bit for bit.
//!
//! ```
//! use mobiscan_algorithms::spatial::knn::NeighbourSearch;
//! let points: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
//! let search = NeighbourSearch::build(&points)?;
//! // Squared distances to the 3 nearest points, the point itself included.
//! let nearest = search.map_k_nearest(3, |d2| d2[2], &|_| {})?;
//! assert_eq!(nearest[0], 4.0); // neighbours of point 0 are 0, 1, 2
//! assert_eq!(nearest[50], 1.0); // neighbours of point 50 are 50, 49, 51
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::num::NonZero;
use std::sync::Mutex;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

mod kdtree;
mod kernels;

pub use kdtree::KdTreeSearch;
use kernels::{
    compact_at_most, distances_to, grow, scan_within, select_k_smallest, sort_k_smallest,
};

use super::morton::{
    BITS_PER_AXIS, LeafTable, MortonFrame, OctreeCell, deinterleave, key_range, octree_leaves,
};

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
    build: BuildStats,
    index: Option<SortedIndex<S>>,
}

/// Where [`NeighbourSearch::build`] spent its time.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BuildStats {
    /// Seconds computing and sorting the Morton keys.
    pub sort_s: f64,
    /// Seconds copying the points into curve order.
    pub reorder_s: f64,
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

/// A leaf's block is widened (built around an ancestor) until its centre
/// cell is this many times the previous point's k-th distance wide.
const BLOCK_REACH: f64 = 1.0;
/// A leaf's points are split by the cells of a finer level (each with its
/// own block) while that level's cells are this many times the previous
/// point's k-th distance wide, ...
const FINER_REACH: f64 = 1.5;
/// ... at most this many levels finer, ...
const MAX_FINER_LEVELS: u32 = 2;
/// ... and only in leaves of at least this many points.
const SPLIT_MIN_POINTS: usize = 8;
/// Leaves hold at most this many times k points.
const LEAF_POINTS_PER_K: f64 = 1.5;
/// The first squared radius tried, as a multiple of the previous point's
/// k-th squared distance, ...
const HINT_START: f64 = 1.0;
/// ... the factor each retry widens it by, ...
pub(super) const HINT_GROWTH: f64 = 1.25;
/// ... and how many radii are tried before all candidates are sorted.
pub(super) const HINT_TRIES: usize = 4;
/// The one-pass scan gathers the candidates within this multiple of the
/// previous point's k-th squared distance (wider: fewer points fall back
/// to the counting passes, more values to select from).
const FUSED_REACH: f64 = 1.3;
/// A block holding more than this many points per leaf point (of the
/// leaf size) is not scanned for every point of the leaf: its points are
/// searched one by one instead.
const CANDIDATES_PER_LEAF_POINT: usize = 24;
/// Cells of at most this many points are scanned whole by the exact search
/// (a vectorised scan of a few hundred points costs less than splitting).
const EXACT_SCAN_RUN: usize = 256;
/// The exact search's candidate pool is cut back to k past this many k.
const POOL_PER_K: usize = 4;
/// A finest-level leaf this large is tested for coincident points first.
const DUPLICATE_LEAF: usize = 1024;

/// The runs of the last 3×3×3 block looked up (index `9·z + 3·y + x` of
/// the offsets plus one), for reuse by the next.
#[derive(Default)]
struct BlockCache {
    valid: bool,
    level: u32,
    coords: [u64; 3],
    runs: [(usize, usize); 27],
}

/// A leaf of the pass, with its number in the [`LeafTable`] (where the
/// lookups of its neighbour cells start).
#[derive(Clone, Copy)]
struct LeafRef<'a> {
    cell: &'a OctreeCell,
    number: usize,
}

/// A point the leaf pass could not prove, to be redone on its own.
#[derive(Clone, Copy, Debug)]
struct Redo {
    /// Its sorted position.
    pos: usize,
    /// A squared distance known to hold k points around it, or infinity.
    bound_sq: f64,
    /// The leaf holding it.
    leaf: usize,
}

#[derive(Default)]
struct Scratch<S> {
    leaf_block: BlockCache,
    point_block: BlockCache,
    runs: Vec<OctreeCell>,
    /// The leaf's candidates, gathered (structure of arrays).
    cx: Vec<S>,
    cy: Vec<S>,
    cz: Vec<S>,
    distances: Vec<S>,
    selected: Vec<u64>,
    sorted: Vec<S>,
    stack: Vec<(OctreeCell, f64)>,
    children: Vec<(OctreeCell, f64)>,
    pool: Vec<u64>,
    failed: Vec<Redo>,
    /// Candidate distances computed and points solved in the leaf pass.
    scanned: u64,
    solved: u64,
    tau: Option<S>,
    /// The block whose points `cx`, `cy`, `cz` hold (level, coordinates).
    gathered: Option<(u32, [u64; 3])>,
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
                build: BuildStats::default(),
                index: None,
            });
        };
        let started = std::time::Instant::now();
        let (keys, order) = frame.sorted_keys(points);
        let sort_s = started.elapsed().as_secs_f64();
        // One pass reading each point once (three passes, one per axis,
        // read every point's cache line three times).
        let (x, (y, z)): (Vec<S>, (Vec<S>, Vec<S>)) = order
            .par_iter()
            .map(|&i| {
                let p = points[i as usize];
                (p[0], (p[1], p[2]))
            })
            .unzip();
        let build = BuildStats {
            sort_s,
            reorder_s: started.elapsed().as_secs_f64() - sort_s,
        };
        Ok(Self {
            points,
            build,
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

    /// How long the stages of [`NeighbourSearch::build`] took.
    pub fn build_stats(&self) -> BuildStats {
        self.build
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
        self.map_k_nearest_with_stats(k, reduce, progress)
            .map(|(values, _)| values)
    }

    /// As [`NeighbourSearch::map_k_nearest`], also saying where the time
    /// went (for tuning: `cargo bench -p mobiscan-algorithms --bench sor`).
    ///
    /// # Errors
    /// `k == 0`.
    pub fn map_k_nearest_with_stats<V, F>(
        &self,
        k: usize,
        reduce: F,
        progress: &(dyn Fn(u64) + Sync),
    ) -> Result<(Vec<V>, SearchStats), KnnError>
    where
        V: Send + Copy + Default,
        F: Fn(&[S]) -> V + Sync,
    {
        if k == 0 {
            return Err(KnnError::ZeroK);
        }
        let mut stats = SearchStats::default();
        let Some(index) = &self.index else {
            return Ok((Vec::new(), stats));
        };
        let started = std::time::Instant::now();
        let n = self.points.len();
        let k = k.min(n);
        #[allow(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            clippy::cast_precision_loss
        )]
        let leaf_points = ((k as f64 * LEAF_POINTS_PER_K) as usize).max(8);
        let leaves = octree_leaves(&index.keys, leaf_points);
        let table = LeafTable::new(&leaves, n);
        let candidate_cap = CANDIDATES_PER_LEAF_POINT * leaf_points;
        let mut in_sorted_order = vec![V::default(); n];
        let mut slices: Vec<(&mut [V], LeafRef<'_>)> = Vec::with_capacity(leaves.len());
        let mut rest: &mut [V] = &mut in_sorted_order;
        for (number, cell) in leaves.iter().enumerate() {
            let (head, tail) = rest.split_at_mut(cell.len());
            slices.push((head, LeafRef { cell, number }));
            rest = tail;
        }
        let failures: Mutex<Vec<Redo>> = Mutex::new(Vec::new());
        // (candidate distances computed, points solved) per leaf, summed by
        // rayon's reduction rather than under a lock.
        let (scanned, solved) = slices
            .into_par_iter()
            .map_init(Scratch::default, |s, (out, leaf)| {
                s.failed.clear();
                index.solve_leaf(leaf, &table, candidate_cap, k, &reduce, s, out);
                if !s.failed.is_empty()
                    && let Ok(mut all) = failures.lock()
                {
                    all.extend_from_slice(&s.failed);
                }
                progress(leaf.cell.len() as u64);
                (
                    std::mem::take(&mut s.scanned),
                    std::mem::take(&mut s.solved),
                )
            })
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        let failures = failures.into_inner().unwrap_or_default();
        #[allow(clippy::cast_precision_loss)]
        {
            stats.candidates_per_point = scanned as f64 / solved.max(1) as f64;
        }
        stats.leaves = leaves.len();
        stats.redone = failures.len();
        stats.leaf_pass_s = started.elapsed().as_secs_f64();
        tracing::debug!(
            leaves = leaves.len(),
            searched_one_by_one = failures.len(),
            "all-kNN"
        );
        let redone: Vec<(usize, V, bool)> = failures
            .par_iter()
            .map_init(Scratch::default, |s, redo| {
                let searched = index.point_k_nearest(redo, &table, k, candidate_cap, s);
                (redo.pos, reduce(&s.sorted), searched)
            })
            .collect();
        stats.redone_unbounded = failures.iter().filter(|f| f.bound_sq.is_infinite()).count();
        for (pos, value, searched) in redone {
            in_sorted_order[pos] = value;
            stats.redone_searched += usize::from(searched);
        }
        stats.redo_pass_s = started.elapsed().as_secs_f64() - stats.leaf_pass_s;
        let mut result = vec![V::default(); n];
        for (&original, value) in index.order.iter().zip(in_sorted_order) {
            result[original as usize] = value;
        }
        stats.scatter_s = started.elapsed().as_secs_f64() - stats.leaf_pass_s - stats.redo_pass_s;
        Ok((result, stats))
    }
}

/// Where an all-kNN run spent its time.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SearchStats {
    /// Octree leaves (query groups).
    pub leaves: usize,
    /// Points whose block could not prove their k nearest, redone one by one.
    pub redone: usize,
    /// Of those, points whose block held fewer than k points (no bound).
    pub redone_unbounded: usize,
    /// Of those, points that needed the depth-first search.
    pub redone_searched: usize,
    /// Candidate distances computed in the pass over the leaves, per point
    /// solved there (the size of its block).
    pub candidates_per_point: f64,
    /// Seconds in the pass over the leaves (block copies, scans, selection).
    pub leaf_pass_s: f64,
    /// Seconds redoing points one by one.
    pub redo_pass_s: f64,
    /// Seconds putting the results back into input order.
    pub scatter_s: f64,
}

impl<S: Real> SortedIndex<S> {
    #[inline]
    fn point(&self, pos: usize) -> [S; 3] {
        [self.x[pos], self.y[pos], self.z[pos]]
    }

    /// Absolute slack on distances: rounding in coordinates of this size.
    fn slack_abs(&self) -> f64 {
        let quantum = self.frame.quantum();
        let scale =
            self.frame.low().iter().map(|c| c.abs()).fold(0.0, f64::max) + quantum * 2f64.powi(22);
        scale * S::SLACK
    }

    /// Fills `runs` with the non-empty runs of the 3×3×3 block of cells at
    /// `level` around the cell `coords` (whose own run, when known, is
    /// `own`), searching `table` from leaf `near`; returns the number of
    /// points they hold. Runs the previous block (in `cache`) shares are
    /// taken from it: consecutive leaves in Morton order are mostly
    /// siblings, whose blocks overlap by a third to two thirds.
    #[allow(clippy::too_many_arguments)]
    fn block_runs(
        &self,
        level: u32,
        coords: [u64; 3],
        own: Option<(usize, usize)>,
        near: usize,
        table: &LeafTable,
        runs: &mut Vec<OctreeCell>,
        cache: &mut BlockCache,
    ) -> usize {
        runs.clear();
        let cells = 1u64 << level;
        let mut total = 0;
        let mut fresh = [(0usize, 0usize); 27];
        let shift = if cache.valid && cache.level == level {
            let shift = [0, 1, 2].map(|a| coords[a].wrapping_sub(cache.coords[a]).cast_signed());
            shift.iter().all(|v| (-2..=2).contains(v)).then_some(shift)
        } else {
            None
        };
        let mut slot = 0;
        for dz in -1i64..=1 {
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let d = [dx, dy, dz];
                    let this = slot;
                    slot += 1;
                    let mut cell = [0u64; 3];
                    let mut inside = true;
                    for a in 0..3 {
                        let c = coords[a].wrapping_add_signed(d[a]);
                        inside &= c < cells;
                        cell[a] = c;
                    }
                    if !inside {
                        continue;
                    }
                    let shared = shift.and_then(|shift| {
                        let r = [0, 1, 2].map(|a| d[a] + shift[a]);
                        r.iter().all(|v| (-1..=1).contains(v)).then(|| {
                            #[allow(clippy::cast_sign_loss, clippy::cast_possible_truncation)]
                            let index = ((r[2] + 1) * 9 + (r[1] + 1) * 3 + (r[0] + 1)) as usize;
                            cache.runs[index]
                        })
                    });
                    let (start, end) = match (own, shared) {
                        (Some(run), _) if d == [0, 0, 0] => run,
                        (_, Some(run)) => run,
                        _ => {
                            let (start, end, _) =
                                table.cell_run_near(&self.keys, level, cell, near);
                            (start, end)
                        }
                    };
                    fresh[this] = (start, end);
                    if start < end {
                        runs.push(OctreeCell {
                            level,
                            coords: cell,
                            start,
                            end,
                        });
                        total += end - start;
                    }
                }
            }
        }
        *cache = BlockCache {
            valid: true,
            level,
            coords,
            runs: fresh,
        };
        total
    }

    /// The exact extent of the 3×3×3 block of cells at `level` around
    /// `coords`, shrunk by a quantum (the rounding of [`MortonFrame::cell`]);
    /// no points lie beyond the cube, so a side at its edge is unlimited.
    fn block_region(&self, level: u32, coords: [u64; 3]) -> ([f64; 3], [f64; 3]) {
        let quantum = self.frame.quantum();
        let side = super::morton::cell_side(level);
        let cells = 1u64 << level;
        let low = self.frame.low();
        let mut region_lo = [f64::NEG_INFINITY; 3];
        let mut region_hi = [f64::INFINITY; 3];
        for a in 0..3 {
            #[allow(clippy::cast_precision_loss)]
            if coords[a] > 0 {
                region_lo[a] = low[a] + ((coords[a] - 1) * side) as f64 * quantum + quantum;
            }
            #[allow(clippy::cast_precision_loss)]
            if coords[a] + 2 <= cells {
                region_hi[a] = low[a] + ((coords[a] + 2) * side) as f64 * quantum - quantum;
            }
        }
        (region_lo, region_hi)
    }

    /// Copies the points of `s.runs` into the contiguous candidate buffers,
    /// sized for the distances and the selection.
    fn gather(&self, s: &mut Scratch<S>) {
        s.cx.clear();
        s.cy.clear();
        s.cz.clear();
        for run in &s.runs {
            s.cx.extend_from_slice(&self.x[run.start..run.end]);
            s.cy.extend_from_slice(&self.y[run.start..run.end]);
            s.cz.extend_from_slice(&self.z[run.start..run.end]);
        }
        let candidates = s.cx.len();
        s.distances.clear();
        s.distances.resize(candidates, S::default());
        grow(&mut s.selected, candidates);
    }

    #[allow(clippy::too_many_arguments)]
    fn solve_leaf<V, F>(
        &self,
        leaf_ref: LeafRef<'_>,
        table: &LeafTable,
        candidate_cap: usize,
        k: usize,
        reduce: &F,
        s: &mut Scratch<S>,
        out: &mut [V],
    ) where
        V: Copy,
        F: Fn(&[S]) -> V,
    {
        let leaf = leaf_ref.cell;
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
        // The block is one cell wider than its centre on every side, so it
        // proves the k nearest of points whose k-th distance is below the
        // centre cell's side. The previous point's k-th distance (`s.tau`,
        // its neighbour on the curve, of similar density) picks the level:
        // a small leaf (its parent split among few points) is often
        // narrower than that, and its block is built around the smallest
        // ancestor wide enough (the copy shared by the sibling leaves that
        // follow); a full leaf is often twice as wide as needed, and its
        // points are split by the cells of a finer level, each group with
        // its own block of about a quarter the candidates.
        let mut level = leaf.level;
        if let Some(tau) = s.tau {
            let radius = Into::<f64>::into(tau).sqrt();
            let reach = radius * BLOCK_REACH;
            let finer = radius * FINER_REACH;
            let quantum = self.frame.quantum();
            #[allow(clippy::cast_precision_loss)]
            let side = |level: u32| (super::morton::cell_side(level) as f64) * quantum;
            while level > 0 && side(level) < reach {
                level -= 1;
            }
            if level == leaf.level && leaf.len() >= SPLIT_MIN_POINTS {
                while level < BITS_PER_AXIS
                    && level < leaf.level + MAX_FINER_LEVELS
                    && side(level + 1) >= finer
                {
                    level += 1;
                }
            }
        }
        if level <= leaf.level {
            let coords = leaf.coords.map(|c| c >> (leaf.level - level));
            self.solve_group(
                level,
                coords,
                leaf_ref,
                table,
                leaf.start,
                leaf.end,
                candidate_cap,
                k,
                reduce,
                s,
                out,
            );
            return;
        }
        let shift = 3 * (BITS_PER_AXIS - level);
        let mut start = leaf.start;
        while start < leaf.end {
            let prefix = self.keys[start] >> shift;
            let end =
                start + self.keys[start..leaf.end].partition_point(|&key| key >> shift == prefix);
            let coords = deinterleave(prefix);
            let group = &mut out[start - leaf.start..end - leaf.start];
            self.solve_group(
                level,
                coords,
                leaf_ref,
                table,
                start,
                end,
                candidate_cap,
                k,
                reduce,
                s,
                group,
            );
            start = end;
        }
    }

    /// Solves the points at sorted positions `start..end` (all inside the
    /// cell `coords` at `level`, and inside `leaf`) from the 3×3×3 block
    /// of cells at `level` around them; `out` holds their results.
    #[allow(clippy::too_many_arguments)]
    fn solve_group<V, F>(
        &self,
        level: u32,
        coords: [u64; 3],
        leaf: LeafRef<'_>,
        table: &LeafTable,
        start: usize,
        end: usize,
        candidate_cap: usize,
        k: usize,
        reduce: &F,
        s: &mut Scratch<S>,
        out: &mut [V],
    ) where
        V: Copy,
        F: Fn(&[S]) -> V,
    {
        let LeafRef { cell: leaf, number } = leaf;
        let cap = candidate_cap.max(8 * (end - start));
        let mut level = level;
        let mut coords = coords;
        let total = if s.gathered == Some((level, coords)) {
            s.cx.len()
        } else {
            // The group's own run when it is a whole cell at `level`.
            let own = (level >= leaf.level).then_some((start, end));
            let mut total = self.block_runs(
                level,
                coords,
                own,
                number,
                table,
                &mut s.runs,
                &mut s.leaf_block,
            );
            if total > cap && level < leaf.level {
                // The wider block is too full: the leaf's own is cheaper.
                level = leaf.level;
                coords = leaf.coords;
                total = self.block_runs(
                    level,
                    coords,
                    Some((leaf.start, leaf.end)),
                    number,
                    table,
                    &mut s.runs,
                    &mut s.leaf_block,
                );
            }
            if total > cap {
                // A sparse leaf beside dense cells: scanning them all for
                // each point costs more than a search per point.
                s.failed.extend((start..end).map(|pos| Redo {
                    pos,
                    bound_sq: f64::INFINITY,
                    leaf: number,
                }));
                s.tau = None;
                s.gathered = None;
                return;
            }
            // Every candidate of the block, gathered once for all the
            // group's points into contiguous buffers: each point then scans
            // them in one vectorised pass instead of 27 short ones.
            self.gather(s);
            s.gathered = Some((level, coords));
            total
        };
        let _ = total;
        let (region_lo, region_hi) = self.block_region(level, coords);
        let slack_abs = self.slack_abs();
        // The previous point's k-th distance (kept across leaves: neighbours
        // in Morton order have similar density) bounds this one's selection.
        let mut tau = s.tau;
        s.scanned += (s.cx.len() * (end - start)) as u64;
        s.solved += (end - start) as u64;
        for (slot, pos) in (start..end).enumerate() {
            let p = self.point(pos);
            // Usually one pass: the candidates within a little more than
            // the previous point's k-th distance, computed and gathered
            // together. Only when fewer than k fall inside are all the
            // distances computed and the radius widened by counting.
            let within = tau.map_or(0, |t| {
                let reach = S::from_f64(t.into() * FUSED_REACH);
                scan_within(p, &s.cx, &s.cy, &s.cz, reach, &mut s.selected)
            });
            let kept = if within >= k {
                sort_k_smallest(&mut s.selected[..within], k)
            } else {
                distances_to(p, &s.cx, &s.cy, &s.cz, &mut s.distances);
                let hint = tau.map(|t| S::from_f64(t.into() * HINT_START));
                select_k_smallest(&s.distances, k, hint, &mut s.selected)
            };
            if kept < k {
                // Fewer than k points in the whole block.
                s.failed.push(Redo {
                    pos,
                    bound_sq: f64::INFINITY,
                    leaf: number,
                });
                tau = None;
                continue;
            }
            let kth = S::from_key(s.selected[k - 1]);
            tau = Some(kth);
            let kth_sq: f64 = kth.into();
            if within_region(p, kth_sq, region_lo, region_hi, slack_abs) {
                s.sorted.clear();
                s.sorted
                    .extend(s.selected[..k].iter().map(|&key| S::from_key(key)));
                out[slot] = reduce(&s.sorted);
            } else {
                s.failed.push(Redo {
                    pos,
                    bound_sq: kth_sq,
                    leaf: number,
                });
            }
        }
        s.tau = tau;
    }

    /// A squared distance that holds at least `k` points around the point
    /// at sorted position `pos`: the farthest of the `k` points around it in
    /// Morton order (usually near it in space too).
    fn window_bound(&self, pos: usize, k: usize) -> f64 {
        let n = self.keys.len();
        let first = pos.saturating_sub(k / 2).min(n.saturating_sub(k));
        let p = self.point(pos);
        (first..(first + k).min(n))
            .map(|q| squared(p, self.x[q], self.y[q], self.z[q]).into())
            .fold(0.0, f64::max)
    }

    /// The k nearest of the point at sorted position `pos`, exactly, given
    /// a squared distance `bound_sq` known to hold at least k points (or
    /// infinity). The 3×3×3 block of the finest cells at least as wide as
    /// that ball contains it: its points are scanned when there are at most
    /// `candidate_cap` of them, else the block's cells are searched depth
    /// first. Leaves the sorted squared distances in `s.sorted`; returns
    /// whether the depth-first search was needed.
    fn point_k_nearest(
        &self,
        redo: &Redo,
        table: &LeafTable,
        k: usize,
        candidate_cap: usize,
        s: &mut Scratch<S>,
    ) -> bool {
        let Redo {
            pos,
            bound_sq,
            leaf,
        } = *redo;
        let bound_sq = if bound_sq.is_finite() {
            bound_sq
        } else {
            self.window_bound(pos, k)
        };
        let quantum = self.frame.quantum();
        let slack_abs = self.slack_abs();
        let reach = bound_sq.sqrt() * (1.0 + S::SLACK) + slack_abs + 2.0 * quantum;
        let mut level = BITS_PER_AXIS;
        #[allow(clippy::cast_precision_loss)]
        while level > 0 && (super::morton::cell_side(level) as f64) * quantum < reach {
            level -= 1;
        }
        let coords = deinterleave(self.keys[pos] >> (3 * (BITS_PER_AXIS - level)));
        let total = self.block_runs(
            level,
            coords,
            None,
            leaf,
            table,
            &mut s.runs,
            &mut s.point_block,
        );
        let p = self.point(pos);
        if total <= candidate_cap {
            self.gather(s);
            s.gathered = None;
            distances_to(p, &s.cx, &s.cy, &s.cz, &mut s.distances);
            let kept = select_k_smallest(
                &s.distances,
                k,
                Some(S::from_f64(bound_sq)),
                &mut s.selected,
            );
            s.sorted.clear();
            s.sorted
                .extend(s.selected[..kept].iter().map(|&key| S::from_key(key)));
            if kept == k || kept == self.keys.len() {
                return false;
            }
        }
        let p64 = p.map(Into::<f64>::into);
        s.stack.clear();
        for run in &s.runs {
            let (lo, hi) = self.frame.cell_box(run.level, run.coords);
            s.stack.push((*run, box_distance_sq(p64, lo, hi)));
        }
        s.stack.sort_unstable_by(|a, b| b.1.total_cmp(&a.1));
        self.exact_k_nearest(p, k, bound_sq, leaf, table, s);
        true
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

    /// Exact k nearest of `p` by depth-first search (nearest child first) of
    /// the implicit octree below the cells in `s.stack` (pushed farthest
    /// first), which must hold every point within `bound_sq`, a squared
    /// distance known to hold at least k points. Leaves the sorted squared
    /// distances in `s.sorted`.
    fn exact_k_nearest(
        &self,
        p: [S; 3],
        k: usize,
        bound_sq: f64,
        near: usize,
        table: &LeafTable,
        s: &mut Scratch<S>,
    ) {
        let p64 = p.map(Into::<f64>::into);
        let widen = 1.0 + 4.0 * S::SLACK;
        // Candidates within the current k-th distance, as keys; pruned back
        // to the k smallest whenever it grows past a few k.
        s.pool.clear();
        let mut worst = bound_sq;
        let mut worst_s = S::from_f64(bound_sq);
        let mut children = std::mem::take(&mut s.children);
        while let Some((cell, box_sq)) = s.stack.pop() {
            if box_sq > worst * widen {
                continue;
            }
            if cell.len() <= EXACT_SCAN_RUN || cell.level == BITS_PER_AXIS {
                // Small cells are scanned whole, vectorised, rather than split.
                let (start, end) = (cell.start, cell.end);
                s.distances.clear();
                s.distances.resize(cell.len(), S::default());
                distances_to(
                    p,
                    &self.x[start..end],
                    &self.y[start..end],
                    &self.z[start..end],
                    &mut s.distances,
                );
                let have = s.pool.len();
                s.pool.resize(have + cell.len(), 0);
                let added = compact_at_most(&s.distances, worst_s, &mut s.pool[have..]);
                s.pool.truncate(have + added);
                if s.pool.len() >= POOL_PER_K * k {
                    s.pool.select_nth_unstable(k - 1);
                    s.pool.truncate(k);
                    if let Some(&top) = s.pool.iter().max() {
                        worst_s = S::from_key(top);
                        worst = worst_s.into();
                    }
                }
                continue;
            }
            // Split into children, nearest popped first. The children's
            // boundaries are found in the leaf table (finished in a leaf's
            // keys when a child boundary falls inside one), each search
            // starting where the last ended.
            let level = cell.level + 1;
            let mut child_start = cell.start;
            let mut leaf = table
                .lower_bound_near(&self.keys, key_range(cell.level, cell.coords).0, near)
                .1;
            children.clear();
            for digit in 0..8u64 {
                let coords = [0, 1, 2].map(|a| cell.coords[a] * 2 + ((digit >> a) & 1));
                let child_end = if digit == 7 {
                    cell.end
                } else {
                    let (end, end_leaf) =
                        table.lower_bound_near(&self.keys, key_range(level, coords).1, leaf);
                    leaf = end_leaf;
                    end
                };
                if child_end > child_start {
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
        s.children = children;
        if s.pool.len() > k {
            s.pool.select_nth_unstable(k - 1);
            s.pool.truncate(k);
        }
        s.pool.sort_unstable();
        s.sorted.clear();
        s.sorted.extend(s.pool.iter().map(|&key| S::from_key(key)));
    }
}

/// Whether the ball of squared radius `radius_sq` around `p` lies inside the
/// box `[lo, hi]` with `slack_abs` to spare (then no point outside the box
/// can be nearer than the ball's edge).
#[inline]
fn within_region<S: Real>(
    p: [S; 3],
    radius_sq: f64,
    lo: [f64; 3],
    hi: [f64; 3],
    slack_abs: f64,
) -> bool {
    let p64 = p.map(Into::<f64>::into);
    let clearance = (0..3)
        .map(|a| (p64[a] - lo[a]).min(hi[a] - p64[a]))
        .fold(f64::INFINITY, f64::min);
    radius_sq.sqrt() <= clearance * (1.0 - S::SLACK) - slack_abs
}

#[cfg(test)]
mod tests {
    use super::kernels::*;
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

    /// Checks every point's k nearest against brute force, for several k
    /// (including k ≥ n).
    fn assert_exact<S: Real>(points: &[[S; 3]], ks: &[usize], what: &str) {
        let search = NeighbourSearch::build(points).unwrap();
        for &k in ks {
            let got = search
                .map_k_nearest(k, |d| (d.len(), fingerprint(d)), &|_| {})
                .unwrap();
            for (i, g) in got.iter().enumerate() {
                let want = brute(points, i, k);
                assert_eq!(
                    *g,
                    (want.len(), fingerprint(&want)),
                    "{what}: k={k} point {i}"
                );
            }
        }
    }

    #[test]
    fn degenerate_clouds_match_brute_force() {
        // Collinear, evenly spaced (every distance tied) and randomly spaced.
        let even: Vec<[f32; 3]> = (0..700).map(|i| [i as f32 * 0.5, 0.0, 0.0]).collect();
        assert_exact(&even, &[1, 4, 20, 51], "collinear even");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let line: Vec<[f32; 3]> = (0..700)
            .map(|_| {
                let t: f32 = rng.random_range(-10.0..10.0);
                [t, 2.0 * t, -t]
            })
            .collect();
        assert_exact(&line, &[1, 7, 20, 50], "collinear random");
        // All points equal, below and above the coincident-leaf shortcut.
        for n in [40, DUPLICATE_LEAF + 10] {
            let same = vec![[0.25f32, -3.0, 7.5]; n];
            assert_exact(&same, &[1, 20, 50], "all equal");
        }
        // k at and beyond the cloud's size.
        let small: Vec<[f64; 3]> = (0..30)
            .map(|i| [f64::from(i % 5), f64::from(i / 5), 0.5 * f64::from(i % 3)])
            .collect();
        assert_exact(&small, &[29, 30, 31, 100], "k >= n");
        // Heavy duplication: a few distinct sites, each copied many times.
        let sites: Vec<[f32; 3]> = (0..2000)
            .map(|i| {
                let s = (i % 7) as f32;
                [s * 0.01, (s * 0.37).sin(), 0.0]
            })
            .collect();
        assert_exact(&sites, &[1, 5, 50, 400], "duplicated sites");
    }

    #[test]
    fn sparse_points_beside_dense_clusters_match_brute_force() {
        // Isolated points at every scale around a very dense cluster: their
        // leaves are coarse and their blocks hold the whole cluster, so the
        // search takes the per-point paths (window bound, coarser block,
        // depth-first search).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let mut points: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                [
                    rng.random_range(0.0..0.001),
                    rng.random_range(0.0..0.001),
                    rng.random_range(0.0..0.001),
                ]
            })
            .collect();
        for e in 0..12 {
            let r = 0.002 * 2f32.powi(e);
            points.push([r, 0.0005, 0.0005]);
            points.push([-r, r, 0.0]);
            // Small clusters (dust) at a distance.
            for j in 0..4 {
                points.push([0.0005, -r, 0.0001 * j as f32]);
            }
        }
        assert_exact(&points, &[1, 3, 20, 50], "dense + sparse");
    }

    #[test]
    fn random_clouds_of_many_shapes_match_brute_force() {
        for seed in 0..8u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100 + seed);
            let n = rng.random_range(50..1500);
            let points: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    let (u, v, w): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
                    match seed % 4 {
                        0 => [u, v, w],         // volume
                        1 => [u, v, 0.001 * w], // thin plane
                        2 => {
                            // sphere shell
                            let (a, b) = (u * std::f32::consts::TAU, v * std::f32::consts::PI);
                            [a.cos() * b.sin(), a.sin() * b.sin(), b.cos()]
                        }
                        _ => [u.powi(6), v.powi(6), w.powi(6)], // density spanning decades
                    }
                })
                .collect();
            let k = rng.random_range(1..60);
            assert_exact(&points, &[k, k + 1], &format!("seed {seed}"));
        }
    }

    #[test]
    fn blocks_of_every_width_are_exact() {
        // A wavy sheet whose density changes a hundredfold across it, with
        // a sparse halo: full leaves are split into finer groups, small ones
        // take their ancestor's block, and both must stay exact.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
        let points: Vec<[f32; 3]> = (0..8000)
            .map(|i| {
                let u: f32 = rng.random::<f32>().powi(3);
                let v: f32 = rng.random();
                let lift = if i % 97 == 0 {
                    0.2 * rng.random::<f32>()
                } else {
                    0.0
                };
                [u, v, 0.05 * (9.0 * u).sin() * (7.0 * v).cos() + lift]
            })
            .collect();
        let search = NeighbourSearch::build(&points).unwrap();
        let (_, stats) = search
            .map_k_nearest_with_stats(11, |d| d[10], &|_| {})
            .unwrap();
        // Most points are proven from their group's block, not redone.
        assert!(stats.redone * 10 < points.len(), "{stats:?}");
        assert_exact(&points, &[5, 11, 21], "varying density");
    }

    #[test]
    fn selection_matches_a_full_sort() {
        // Every k against every size (fewer than k, about k, many more),
        // with ties, zeros and hints too small, right and too large.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(37);
        for len in [1usize, 7, 20, 47, 48, 49, 50, 51, 60, 100, 300] {
            let d64: Vec<f64> = (0..len)
                .map(|_| f64::from(rng.random_range(0u32..40)) * 0.125)
                .collect();
            let d32: Vec<f32> = d64.iter().map(|&v| v as f32).collect();
            for k in [1usize, 5, 20, 21, 49, 50, 51, 64] {
                let mut want: Vec<u64> = d64.iter().map(|v| v.to_bits()).collect();
                want.sort_unstable();
                want.truncate(k);
                let mut want32: Vec<u64> = d32.iter().map(|v| v.to_key()).collect();
                want32.sort_unstable();
                want32.truncate(k);
                for hint in [None, Some(0.0), Some(0.5), Some(2.0), Some(100.0)] {
                    let mut out = vec![0u64; len];
                    let kept = select_k_smallest(&d64, k, hint, &mut out);
                    assert_eq!(out[..kept], want[..], "f64 len {len} k {k} hint {hint:?}");
                    let mut out = vec![0u64; len];
                    let kept = select_k_smallest(&d32, k, hint.map(|h| h as f32), &mut out);
                    assert_eq!(out[..kept], want32[..], "f32 len {len} k {k} hint {hint:?}");
                }
            }
        }
    }

    #[test]
    fn sorting_network_sorts_like_std() {
        // Every length the network takes, every k, with ties, zeros, the
        // largest finite and infinite values, and f32 keys (tiny as f64).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(41);
        let specials = [0u64, 1, f64::MAX.to_bits(), f64::INFINITY.to_bits()];
        for round in 0..3000 {
            let len = 17 + round % 16;
            let keys: Vec<u64> = (0..len)
                .map(|_| match rng.random_range(0u32..10) {
                    0 => specials[rng.random_range(0..specials.len())],
                    1..=4 => (f64::from(rng.random_range(0u32..12)) * 0.25).to_bits(),
                    5..=6 => rng.random_range(0f32..1e3).to_key(),
                    _ => rng.random_range(0f64..1e6).to_bits(),
                })
                .collect();
            let mut want = keys.clone();
            want.sort_unstable();
            for k in [1usize, 16, 20, 21, 32, 50] {
                let mut got = keys.clone();
                let kept = sort_k_smallest(&mut got, k);
                assert_eq!(kept, k.min(len));
                assert_eq!(got[..kept], want[..kept], "len {len} k {k}: {keys:?}");
            }
        }
        // The network itself (not just whatever path the dispatch takes),
        // on a slice of a larger buffer: nothing past `kept` may change.
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            const SENTINEL: u64 = 0x5555;
            for len in 0..=32usize {
                for kept in 0..=len {
                    let keys: Vec<u64> = (0..len).map(|_| rng.random_range(0u64..20)).collect();
                    let mut want = keys.clone();
                    want.sort_unstable();
                    let mut buffer = keys.clone();
                    buffer.extend([SENTINEL; 8]);
                    // SAFETY: AVX2 is present; `kept <= len <= 32`.
                    unsafe { avx2::sort_up_to_32(&mut buffer[..len], kept) };
                    assert_eq!(buffer[..kept], want[..kept], "len {len} kept {kept}");
                    assert_eq!(buffer[kept..len], keys[kept..], "len {len} kept {kept}");
                    assert!(buffer[len..].iter().all(|&v| v == SENTINEL));
                }
            }
        }
        // The 0-1 principle: a network sorts every input if it sorts every
        // input of zeros and ones; a sample of those, all 32 slots in play.
        for _ in 0..200_000 {
            let pattern: u32 = rng.random();
            let keys: Vec<u64> = (0..32).map(|i| u64::from(pattern >> i & 1)).collect();
            let mut got = keys.clone();
            sort_k_smallest(&mut got, 32);
            let zeros = 32 - pattern.count_ones() as usize;
            assert!(got[..zeros].iter().all(|&v| v == 0), "{pattern:#x}");
            assert!(got[zeros..].iter().all(|&v| v == 1), "{pattern:#x}");
        }
    }

    #[test]
    fn compaction_matches_the_portable_loop() {
        // Every length around the vector width, ties at the threshold,
        // zeros and duplicates: the vector path keeps exactly what the
        // portable loop keeps, in the same order.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        for len in (0..40).chain([257, 1000]) {
            let d: Vec<f64> = (0..len)
                .map(|i| match i % 5 {
                    0 => 0.5,
                    1 => 0.0,
                    _ => f64::from(rng.random_range(0u32..8)) * 0.25,
                })
                .collect();
            for tau in [-1.0, 0.0, 0.25, 0.5, 1.0, 10.0] {
                let mut fast = vec![0u64; len];
                let mut slow = vec![0u64; len];
                let a = compact_at_most(&d, tau, &mut fast);
                let b = compact_at_most_scalar(&d, tau, &mut slow);
                assert_eq!(a, b, "len {len} tau {tau}");
                assert_eq!(fast[..a], slow[..b], "len {len} tau {tau}");
                let want: Vec<u64> = d
                    .iter()
                    .filter(|&&v| v <= tau)
                    .map(|v| v.to_bits())
                    .collect();
                assert_eq!(fast[..a], want[..]);
            }
        }
    }

    #[test]
    fn one_pass_scan_matches_distances_then_compaction() {
        // Every length around the vector width, points at exactly the
        // threshold and the query point itself: the fused scan keeps what
        // computing all distances and compacting them keeps, bit for bit.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(32);
        for len in (0..40).chain([257, 1000]) {
            let points: Vec<[f64; 3]> = (0..len)
                .map(|i| match i % 7 {
                    0 => [0.1, 0.2, 0.3],
                    1 => [0.6, 0.2, 0.3],
                    _ => [0, 1, 2].map(|_| rng.random_range(-1.0..1.0)),
                })
                .collect();
            let x: Vec<f64> = points.iter().map(|p| p[0]).collect();
            let y: Vec<f64> = points.iter().map(|p| p[1]).collect();
            let z: Vec<f64> = points.iter().map(|p| p[2]).collect();
            let p = [0.1, 0.2, 0.3];
            let mut d = vec![0.0; len];
            distances_to(p, &x, &y, &z, &mut d);
            for tau in [-1.0, 0.0, 0.25, 0.5 * 0.5, 0.5, 10.0] {
                let mut fused = vec![0u64; len];
                let mut want = vec![0u64; len];
                let a = scan_within(p, &x, &y, &z, tau, &mut fused);
                let b = compact_at_most_scalar(&d, tau, &mut want);
                assert_eq!(fused[..a], want[..b], "len {len} tau {tau}");
                let xs: Vec<f32> = x.iter().map(|&v| v as f32).collect();
                let ys: Vec<f32> = y.iter().map(|&v| v as f32).collect();
                let zs: Vec<f32> = z.iter().map(|&v| v as f32).collect();
                let p32 = p.map(|v| v as f32);
                let mut d32 = vec![0.0f32; len];
                distances_to(p32, &xs, &ys, &zs, &mut d32);
                let a = scan_within(p32, &xs, &ys, &zs, tau as f32, &mut fused);
                let b = compact_at_most_scalar(&d32, tau as f32, &mut want);
                assert_eq!(fused[..a], want[..b], "f32 len {len} tau {tau}");
            }
        }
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
