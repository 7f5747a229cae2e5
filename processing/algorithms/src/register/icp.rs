//! Iterative Closest Point (paper eq. 6), point-to-point and point-to-plane,
//! with a shrinking rejection distance, convergence tests, and detection of
//! the directions the surfaces do not constrain.
//!
//! Each iteration pairs every source point, moved by the current estimate,
//! with its nearest target point (kiddo k-d tree over the target's local
//! `f32` coordinates), keeps pairs closer than the current rejection
//! distance, and solves for an update:
//!
//! - *point-to-point* minimises `Σ |R p + t − q|²` (eq. 6) in closed form
//!   by Kabsch/SVD;
//! - *point-to-plane* minimises `Σ (n_q · (R p + t − q))²` (Chen & Medioni
//!   1992), linearised in a small rotation about the centroid of the moved
//!   source, a 6×6 normal-equation solve per iteration.
//!
//! Both run their per-point work on the rayon pool, in fixed chunks whose
//! partial sums are added in order, so the result does not depend on the
//! number of threads. The rejection distance starts at `max_distance` and
//! after each iteration becomes the smaller of `rmse_multiple ×` the inlier
//! RMSE and `shrink ×` itself, never below `min_distance`: pairs from the
//! part of the source the target does not see are dropped as the estimate
//! improves, and a tight final distance keeps them from dragging a partial
//! overlap along the surface (from 3 mm a bunny pair with 35 % overlap
//! slides 2° off, from 1 mm it stays). Iteration stops when the update
//! rotates less than `rotation_tolerance` and moves the centroid less than
//! `translation_tolerance` with the rejection distance settled, or when the
//! RMSE changes by less than `relative_rmse_tolerance` with the same pairs.
//!
//! # Degeneracy
//!
//! The point-to-plane normal matrix `H = Σ JᵀJ`, with rows
//! `J = [((p − c) × n) / L, n]` (`c` the source centroid, `L` the source's
//! RMS radius, so that a rotation of `1/L` radians and a translation of one
//! unit move points equally), says how well each motion is constrained: an
//! eigenvector whose eigenvalue is small against the largest is a motion
//! that barely changes the residuals. A plane leaves three (two
//! translations in it, the rotation about its normal), a cylinder two (the
//! slide along its axis and the roll about it), a sphere three rotations.
//! With `degeneracy_ratio` > 0 such directions (eigenvalue below that ratio
//! of the largest) are reported with their physical reading, and when
//! `constrain_degenerate` is set the update is confined to the subspace
//! above `freeze_ratio`, so that the estimate keeps its initial value along
//! directions the surfaces do not constrain at all instead of sliding to an
//! arbitrary one; weak but real constraints (a gentle curvature) are still
//! solved, and reported. The matrix
//! is computed from target normals in both modes (point-to-point residuals
//! constrain every direction numerically and would hide the problem).
//!
//! ```
//! use mobiscan_algorithms::geometry::{normals, search::PointIndex};
//! use mobiscan_algorithms::register::icp::{icp, IcpConfig, IcpMode, IcpTarget};
//! use mobiscan_algorithms::register::transform::{from_rotation_vector, rotation_error_deg};
//! // A wavy sheet, and an inner part of it slightly moved.
//! let target: Vec<[f32; 3]> = (0..10_000)
//!     .map(|i| {
//!         let (x, y) = ((i % 100) as f32 * 0.01, (i / 100) as f32 * 0.01);
//!         [x, y, 0.05 * (6.0 * x).sin() * (5.0 * y).cos()]
//!     })
//!     .collect();
//! let truth = from_rotation_vector([0.01, -0.02, 0.015], [0.01, -0.005, 0.003]);
//! let inverse = truth.inverse();
//! let source: Vec<[f32; 3]> = target
//!     .iter()
//!     .filter(|p| (0.1..0.9).contains(&p[0]) && (0.1..0.9).contains(&p[1]))
//!     .map(|p| {
//!         let q = inverse * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
//!         [q.x as f32, q.y as f32, q.z as f32]
//!     })
//!     .collect();
//! let index = PointIndex::build(&target)?;
//! let est = normals::estimate_with(&index, &normals::NormalConfig::default())?;
//! let config = IcpConfig { mode: IcpMode::Plane, max_distance: 0.05, min_distance: 0.02, ..IcpConfig::default() };
//! let target = IcpTarget { index: &index, normals: Some(&est.normals), neighbours: None };
//! let found = icp(&source, &target, &Default::default(), &config)?;
//! assert!(rotation_error_deg(&found.transform, &truth) < 0.01);
//! assert!(!found.degeneracy.as_ref().is_some_and(|d| d.degenerate));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::{
    Isometry3, Matrix6, SymmetricEigen, Translation3, UnitQuaternion, Vector3, Vector6,
};
use rayon::prelude::*;
use serde::Serialize;

use super::kabsch::PairSums;
use super::transform::Rigid;
use crate::geometry::search::PointIndex;
use crate::geometry::{cross3, to_f32, to_f64};

/// The ICP error metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum IcpMode {
    /// Point-to-point (eq. 6).
    Point,
    /// Point-to-plane.
    Plane,
}

/// ICP parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpConfig {
    /// The metric.
    pub mode: IcpMode,
    /// Most iterations.
    pub max_iterations: usize,
    /// Initial rejection distance.
    pub max_distance: f64,
    /// Smallest rejection distance.
    pub min_distance: f64,
    /// Next rejection distance: at most this multiple of the inlier RMSE...
    pub rmse_multiple: f64,
    /// ...and at most this fraction of the current one (so it reaches
    /// `min_distance` in a few iterations even when wrong pairs from a
    /// partial overlap keep the RMSE up).
    pub shrink: f64,
    /// Stop when the update rotates less than this (radians)...
    pub rotation_tolerance: f64,
    /// ...and moves the centroid less than this.
    pub translation_tolerance: f64,
    /// Or when the RMSE changes relatively by less than this.
    pub relative_rmse_tolerance: f64,
    /// Eigenvalue ratio below which a direction is reported weak (0
    /// disables the report).
    pub degeneracy_ratio: f64,
    /// Eigenvalue ratio below which a direction is held at its starting
    /// value (the surfaces do not constrain it at all).
    pub freeze_ratio: f64,
    /// Hold the estimate along directions below `freeze_ratio`.
    pub constrain_degenerate: bool,
}

impl Default for IcpConfig {
    fn default() -> Self {
        Self {
            mode: IcpMode::Plane,
            max_iterations: 50,
            max_distance: 1.0,
            min_distance: 0.0,
            rmse_multiple: 3.0,
            shrink: 0.7,
            rotation_tolerance: 1e-6,
            translation_tolerance: 1e-7,
            relative_rmse_tolerance: 1e-7,
            degeneracy_ratio: DEFAULT_DEGENERACY_RATIO,
            freeze_ratio: DEFAULT_FREEZE_RATIO,
            constrain_degenerate: true,
        }
    }
}

/// Default eigenvalue ratio for weak directions. Measured smallest ratios:
/// Stanford bunny pairs 0.04–0.11, correct pairs of the 5 m blade
/// 0.015–0.1, a gently wavy sheet 0.012; a 4 m barrel section below 5e-5
/// (its slide and roll); a plane with a few degrees of normal noise about
/// 1e-3. 0.005 sits a factor three below the weakest well-constrained case
/// and two orders above the barrel.
pub const DEFAULT_DEGENERACY_RATIO: f64 = 0.005;

/// Default eigenvalue ratio below which ICP holds a direction at its
/// starting value: the barrel's slide and roll (about 1e-5) are held, its
/// weak twist about the surface normal (about 2e-3, constrained by the
/// gentle curvature) is still solved, and reported.
pub const DEFAULT_FREEZE_RATIO: f64 = 0.001;

/// The target of ICP: an index over its points and, for point-to-plane and
/// for the degeneracy test, its unit normals.
#[derive(Debug, Clone, Copy)]
pub struct IcpTarget<'a> {
    /// The target's points.
    pub index: &'a PointIndex<'a>,
    /// One normal per point (zero where undefined), sign irrelevant.
    pub normals: Option<&'a [[f32; 3]]>,
    /// Each target point's nearest neighbours, `stride` per point (as
    /// [`crate::geometry::normals::estimate_with_neighbours`] returns them):
    /// when given, later iterations find correspondences by walking this
    /// graph from the previous ones instead of searching the tree.
    pub neighbours: Option<Neighbours<'a>>,
}

/// A nearest-neighbour graph over the target, flattened.
#[derive(Debug, Clone, Copy)]
pub struct Neighbours<'a> {
    /// `stride` neighbour indices per point.
    pub list: &'a [u32],
    /// Neighbours per point.
    pub stride: usize,
}

/// Per source point: the last correspondence and a lower bound on its
/// distance to the target (for skipping points that cannot come in range).
#[derive(Debug, Clone, Copy)]
struct Track {
    target: u32,
    lower: f64,
}

const NO_MATCH: u32 = u32::MAX;
/// Walks longer than this fall back to the tree.
const MAX_WALK: usize = 24;

/// A direction of motion the surfaces barely constrain.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WeakDirection {
    /// Its eigenvalue over the largest.
    pub relative_eigenvalue: f64,
    /// What kind of motion it mostly is.
    pub kind: MotionKind,
    /// Unit direction of the translational part (in the target's frame).
    pub translation: [f64; 3],
    /// Unit axis of the rotational part.
    pub rotation_axis: [f64; 3],
    /// Share of the (length-scaled) motion that is rotation.
    pub rotation_share: f64,
    /// For a rotation or screw, the point of its axis nearest the source
    /// centroid (target frame); for a translation, the centroid.
    pub axis_point: [f64; 3],
    /// For a screw, the slide along the axis per radian.
    pub pitch: f64,
    /// The unit eigenvector itself, `[ω L, t]`: a rotation `ω` about the
    /// source centroid (scaled by the length scale `L`) and a translation.
    pub twist: [f64; 6],
    /// Whether ICP held the estimate along it (below the freeze ratio).
    pub held: bool,
}

/// The reading of a weak direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MotionKind {
    /// A slide.
    Translation,
    /// A rotation about an axis (through `axis_point`).
    Rotation,
    /// Both together (a screw motion).
    Screw,
}

/// How well the registration constrains each direction of motion.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Degeneracy {
    /// Whether any direction is weak.
    pub degenerate: bool,
    /// Eigenvalues of the normal matrix per correspondence, ascending.
    pub eigenvalues: [f64; 6],
    /// The same over the largest.
    pub relative: [f64; 6],
    /// The weak directions, weakest first.
    pub weak: Vec<WeakDirection>,
    /// The length scale `L` that makes rotations comparable to translations.
    pub length_scale: f64,
    /// The ratio used.
    pub ratio: f64,
}

/// What ICP found.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpOutcome {
    /// The refined `target_from_source` (in the coordinates given).
    pub transform: Rigid,
    /// Iterations run.
    pub iterations: usize,
    /// Whether a convergence test stopped it (else `max_iterations` did).
    pub converged: bool,
    /// Share of source points with a target point within the final
    /// rejection distance.
    pub fitness: f64,
    /// RMS point-to-point distance of those pairs.
    pub inlier_rmse: f64,
    /// Number of those pairs.
    pub correspondences: usize,
    /// The final rejection distance.
    pub final_distance: f64,
    /// The constraint analysis (when target normals are given).
    pub degeneracy: Option<Degeneracy>,
    /// The unscaled point-to-plane normal matrix at the result (rows
    /// `[(p − c) × n, n]`), its centre `c` and the pairs summed.
    pub normal_matrix: Option<([[f64; 6]; 6], [f64; 3], usize)>,
}

/// ICP cannot run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IcpError {
    /// No source points.
    #[error("the source has no points")]
    EmptySource,
    /// Point-to-plane without normals.
    #[error("point-to-plane ICP needs target normals")]
    NoNormals,
    /// Normals not one per target point.
    #[error("{normals} target normals for {points} target points")]
    NormalCount {
        /// Normals.
        normals: usize,
        /// Points.
        points: usize,
    },
    /// Too few pairs within the rejection distance.
    #[error(
        "only {pairs} point pairs within {distance:.6} of each other (iteration {iteration}): the clouds do not overlap at this starting pose"
    )]
    TooFewPairs {
        /// Pairs found.
        pairs: usize,
        /// The rejection distance.
        distance: f64,
        /// The iteration.
        iteration: usize,
    },
    /// A parameter is out of range.
    #[error("ICP parameter {0} is out of range")]
    BadParameter(&'static str),
    /// The initial transform or a coordinate is not finite.
    #[error("the starting transform or a source point is not finite")]
    NonFinite,
}

const CHUNK: usize = 1024;
/// Fewest pairs an update is computed from.
pub const MIN_PAIRS: usize = 10;

/// Sums of one pass over the source.
#[derive(Debug, Clone, Copy)]
struct Pass {
    /// Upper triangle of the point-to-plane normal matrix, row-major.
    h: [f64; 21],
    g: [f64; 6],
    plane_pairs: usize,
    pairs: usize,
    sse: f64,
    sums: PairSums,
}

impl Pass {
    fn new(c: [f64; 3]) -> Self {
        Self {
            h: [0.0; 21],
            g: [0.0; 6],
            plane_pairs: 0,
            pairs: 0,
            sse: 0.0,
            sums: PairSums::new(c, c),
        }
    }

    fn merge(&mut self, o: &Self) {
        for i in 0..21 {
            self.h[i] += o.h[i];
        }
        for i in 0..6 {
            self.g[i] += o.g[i];
        }
        self.plane_pairs += o.plane_pairs;
        self.pairs += o.pairs;
        self.sse += o.sse;
        self.sums = self.sums.merge(&o.sums);
    }

    fn matrix(&self) -> Matrix6<f64> {
        let mut m = Matrix6::zeros();
        let mut k = 0;
        for r in 0..6 {
            for c in r..6 {
                m[(r, c)] = self.h[k];
                m[(c, r)] = self.h[k];
                k += 1;
            }
        }
        m
    }
}

/// What one pass needs to know.
struct PassSetup<'a> {
    source: &'a [[f32; 3]],
    target: &'a IcpTarget<'a>,
    transform: Rigid,
    center: [f64; 3],
    inv_length: f64,
    d2: f64,
    want_plane: bool,
    want_pairs: bool,
    /// Search the tree for every point (else walk from the last match).
    exact: bool,
    /// Upper bound on how far any source point moved since the last pass.
    motion: f64,
}

/// The nearest target point to `q`: by the tree, or by a greedy walk over
/// the neighbour graph from `start`.
#[inline]
fn find(target: &IcpTarget<'_>, q: &[f32; 3], start: u32, exact: bool) -> Option<(u32, f64)> {
    let points = target.index.points();
    let d2 = |j: u32| {
        let p = points[j as usize];
        let d = [
            f64::from(p[0]) - f64::from(q[0]),
            f64::from(p[1]) - f64::from(q[1]),
            f64::from(p[2]) - f64::from(q[2]),
        ];
        d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    };
    if let (false, Some(graph), true) = (exact, target.neighbours, start != NO_MATCH) {
        let mut at = start;
        let mut best = d2(at);
        for _ in 0..MAX_WALK {
            let base = at as usize * graph.stride;
            let mut next = at;
            for &j in &graph.list[base..base + graph.stride] {
                let e = d2(j);
                if e < best {
                    best = e;
                    next = j;
                }
            }
            if next == at {
                return Some((at, best));
            }
            at = next;
        }
    }
    let (j, _) = target.index.nearest(q)?;
    Some((j, d2(j)))
}

fn run_pass(s: &PassSetup<'_>, tracks: &mut [Track]) -> Pass {
    let rotation = s.transform.rotation.to_rotation_matrix();
    let m = rotation.matrix();
    let t = s.transform.translation.vector;
    let points = s.target.index.points();
    let reach = s.d2.sqrt();
    let partial: Vec<Pass> = s
        .source
        .par_chunks(CHUNK)
        .zip(tracks.par_chunks_mut(CHUNK))
        .map(|(chunk, chunk_tracks)| {
            let mut acc = Pass::new(s.center);
            for (p, track) in chunk.iter().zip(chunk_tracks.iter_mut()) {
                let p = to_f64(*p);
                let moved = [
                    m[(0, 0)] * p[0] + m[(0, 1)] * p[1] + m[(0, 2)] * p[2] + t[0],
                    m[(1, 0)] * p[0] + m[(1, 1)] * p[1] + m[(1, 2)] * p[2] + t[1],
                    m[(2, 0)] * p[0] + m[(2, 1)] * p[1] + m[(2, 2)] * p[2] + t[2],
                ];
                // A point that was farther than the rejection distance by
                // more than anything has moved since cannot be in range.
                let lower = track.lower - s.motion;
                if !s.exact && lower > reach {
                    track.lower = lower;
                    continue;
                }
                let Some((j, e2)) = find(s.target, &to_f32(moved), track.target, s.exact) else {
                    continue;
                };
                track.target = j;
                track.lower = e2.sqrt();
                if e2 > s.d2 {
                    continue;
                }
                let q = to_f64(points[j as usize]);
                let e = [moved[0] - q[0], moved[1] - q[1], moved[2] - q[2]];
                acc.pairs += 1;
                acc.sse += e2;
                if s.want_pairs {
                    acc.sums.add(moved, q, 1.0);
                }
                if s.want_plane
                    && let Some(normals) = s.target.normals
                {
                    let n = to_f64(normals[j as usize]);
                    if n == [0.0; 3] {
                        continue;
                    }
                    let arm = [
                        moved[0] - s.center[0],
                        moved[1] - s.center[1],
                        moved[2] - s.center[2],
                    ];
                    let a = cross3(arm, n).map(|v| v * s.inv_length);
                    let row = [a[0], a[1], a[2], n[0], n[1], n[2]];
                    let r = n[0] * e[0] + n[1] * e[1] + n[2] * e[2];
                    let mut k = 0;
                    for x in 0..6 {
                        for y in x..6 {
                            acc.h[k] += row[x] * row[y];
                            k += 1;
                        }
                        acc.g[x] += row[x] * r;
                    }
                    acc.plane_pairs += 1;
                }
            }
            acc
        })
        .collect();
    let mut total = Pass::new(s.center);
    for p in &partial {
        total.merge(p);
    }
    total
}

/// The inputs and settings ICP needs, or the first that is wrong.
fn check_inputs(
    source: &[[f32; 3]],
    target: &IcpTarget<'_>,
    initial: &Rigid,
    config: &IcpConfig,
) -> Result<(), IcpError> {
    if source.is_empty() {
        return Err(IcpError::EmptySource);
    }
    if let Some(n) = target.normals
        && n.len() != target.index.len()
    {
        return Err(IcpError::NormalCount {
            normals: n.len(),
            points: target.index.len(),
        });
    }
    if config.mode == IcpMode::Plane && target.normals.is_none() {
        return Err(IcpError::NoNormals);
    }
    if !(config.max_distance > 0.0 && config.max_distance.is_finite()) {
        return Err(IcpError::BadParameter("max_distance"));
    }
    if !(config.min_distance >= 0.0 && config.min_distance <= config.max_distance) {
        return Err(IcpError::BadParameter("min_distance"));
    }
    if !(config.shrink > 0.0 && config.shrink <= 1.0) {
        return Err(IcpError::BadParameter("shrink"));
    }
    if config.rmse_multiple.is_nan() || config.rmse_multiple <= 0.0 {
        return Err(IcpError::BadParameter("rmse_multiple"));
    }
    let finite_start = initial.translation.vector.iter().all(|v| v.is_finite())
        && initial.rotation.coords.iter().all(|v| v.is_finite());
    if !finite_start || !source.iter().all(crate::geometry::finite) {
        return Err(IcpError::NonFinite);
    }
    Ok(())
}

/// The source's centroid and RMS radius about it (the length scale that
/// makes rotations and translations comparable; 1 for a single point).
fn centroid_and_length(source: &[[f32; 3]]) -> ([f64; 3], f64) {
    let mut m = crate::geometry::Moments::default();
    let anchor = source[0];
    for p in source {
        m.add(crate::geometry::diff(*p, anchor));
    }
    let mean = m.mean();
    let c = [0, 1, 2].map(|a| f64::from(anchor[a]) + mean[a]);
    let cov = m.covariance();
    let l = (cov[0][0] + cov[1][1] + cov[2][2]).sqrt();
    (c, if l > 0.0 { l } else { 1.0 })
}

/// One Gauss–Newton update as a scaled twist `ξ = [ω L, t]` about `center`,
/// with the weak directions frozen when asked; `None` when point-to-point's
/// system is singular.
fn solve_update(
    pass: &Pass,
    config: &IcpConfig,
    want_h: bool,
    center: [f64; 3],
    length: f64,
) -> Option<Vector6<f64>> {
    let weak_mask = if want_h && config.constrain_degenerate && config.freeze_ratio > 0.0 {
        Some(eigen_split(&pass.matrix(), config.freeze_ratio))
    } else {
        None
    };
    Some(match config.mode {
        IcpMode::Plane => {
            let h = pass.matrix();
            let g = Vector6::from_column_slice(&pass.g);
            solve_twist(&h, &g, weak_mask.as_ref())
        }
        IcpMode::Point => {
            let Ok(step) = pass.sums.solve() else {
                return None;
            };
            let mut xi = twist_about(&step, center, length);
            if let Some(split) = &weak_mask {
                xi = split.project(&xi);
            }
            xi
        }
    })
}

/// The result's figures from the final pass: fitness (share of the
/// source paired), inlier RMSE, and, with normals, the directions the
/// surfaces constrain and the point-to-plane normal matrix (rotation
/// columns unscaled) at `center`.
#[allow(clippy::type_complexity)]
fn figures(
    pass: &Pass,
    source_len: usize,
    has_normals: bool,
    config: &IcpConfig,
    center: [f64; 3],
    length: f64,
) -> (
    f64,
    f64,
    Option<Degeneracy>,
    Option<([[f64; 6]; 6], [f64; 3], usize)>,
) {
    #[allow(clippy::cast_precision_loss)]
    let fitness = pass.pairs as f64 / source_len as f64;
    #[allow(clippy::cast_precision_loss)]
    let inlier_rmse = if pass.pairs > 0 {
        (pass.sse / pass.pairs as f64).sqrt()
    } else {
        0.0
    };
    let degeneracy = (has_normals && pass.plane_pairs >= MIN_PAIRS).then(|| {
        let freeze = if config.constrain_degenerate {
            config.freeze_ratio
        } else {
            0.0
        };
        analyse(pass, center, length, config.degeneracy_ratio, freeze)
    });
    let normal_matrix = (has_normals && pass.plane_pairs >= MIN_PAIRS).then(|| {
        // Undo the 1/L scaling of the rotation columns.
        let h = pass.matrix();
        let scale = |i: usize| if i < 3 { length } else { 1.0 };
        let m: [[f64; 6]; 6] =
            std::array::from_fn(|r| std::array::from_fn(|c| h[(r, c)] * scale(r) * scale(c)));
        (m, center, pass.plane_pairs)
    });
    (fitness, inlier_rmse, degeneracy, normal_matrix)
}

/// Runs ICP from `initial` (source coordinates to target coordinates).
///
/// # Errors
/// Empty source, missing normals for point-to-plane, bad parameters, a
/// non-finite start, or too few pairs within the rejection distance.
pub fn icp(
    source: &[[f32; 3]],
    target: &IcpTarget<'_>,
    initial: &Rigid,
    config: &IcpConfig,
) -> Result<IcpOutcome, IcpError> {
    check_inputs(source, target, initial, config)?;
    // Source centroid and RMS radius (the length scale of rotations).
    let (centroid, length) = centroid_and_length(source);
    // The farthest source point from the centroid bounds how far any point
    // moves under an update (|(R − I)(p − c)| ≤ |ω| |p − c|).
    let radius_max = source
        .iter()
        .map(|p| crate::geometry::norm3([0, 1, 2].map(|a| f64::from(p[a]) - centroid[a])))
        .fold(0.0, f64::max);
    let has_normals = target.normals.is_some();
    let want_h = has_normals && (config.mode == IcpMode::Plane || config.constrain_degenerate);
    let walking = target.neighbours.is_some();
    let mut tracks = vec![
        Track {
            target: NO_MATCH,
            lower: 0.0,
        };
        source.len()
    ];
    let mut exact = true;
    let mut since_exact = 0usize;
    let mut motion = 0.0;
    let mut transform = *initial;
    let mut distance = config.max_distance;
    let mut iterations = 0;
    let mut converged = false;
    let mut previous: Option<(f64, usize)> = None;
    // The exact pass that confirmed convergence, for the final figures.
    let mut confirming: Option<(Pass, [f64; 3])> = None;
    while iterations < config.max_iterations {
        let center = super::transform::apply(&transform, centroid);
        let pass = run_pass(
            &PassSetup {
                source,
                target,
                transform,
                center,
                inv_length: 1.0 / length,
                d2: distance * distance,
                want_plane: want_h,
                want_pairs: config.mode == IcpMode::Point,
                exact: exact || !walking,
                motion,
            },
            &mut tracks,
        );
        let was_exact = exact || !walking;
        iterations += 1;
        let enough = match config.mode {
            IcpMode::Plane => pass.plane_pairs >= MIN_PAIRS,
            IcpMode::Point => pass.pairs >= MIN_PAIRS,
        };
        if !enough {
            return Err(IcpError::TooFewPairs {
                pairs: pass.pairs,
                distance,
                iteration: iterations,
            });
        }
        #[allow(clippy::cast_precision_loss)]
        let rmse = (pass.sse / pass.pairs as f64).sqrt();
        // The update as a scaled twist ξ = [ω L, t] about `center`.
        let xi =
            solve_update(&pass, config, want_h, center, length).ok_or(IcpError::TooFewPairs {
                pairs: pass.pairs,
                distance,
                iteration: iterations,
            })?;
        let omega = Vector3::new(xi[0], xi[1], xi[2]) / length;
        let shift = Vector3::new(xi[3], xi[4], xi[5]);
        let update = about(center, &omega, &shift);
        transform = update * transform;
        motion = shift.norm() + omega.norm() * radius_max;
        let next_distance = (config.rmse_multiple * rmse)
            .min(config.shrink * distance)
            .clamp(config.min_distance, distance);
        let settled = next_distance >= distance;
        let small_step =
            omega.norm() < config.rotation_tolerance && shift.norm() < config.translation_tolerance;
        let flat_error = previous.is_some_and(|(prev_rmse, prev_pairs)| {
            prev_pairs == pass.pairs
                && (prev_rmse - rmse).abs() <= config.relative_rmse_tolerance * prev_rmse
        });
        distance = next_distance;
        previous = Some((rmse, pass.pairs));
        if settled && (small_step || flat_error) {
            // Walked correspondences are confirmed by an exact search
            // before declaring convergence.
            if was_exact {
                converged = true;
                // Its pairs were found at the estimate before this last,
                // negligible update, with the same rejection distance.
                confirming = Some((pass, center));
                break;
            }
            exact = true;
        } else {
            since_exact = if was_exact { 0 } else { since_exact + 1 };
            // A periodic exact pass keeps walks from drifting.
            exact = since_exact >= 8;
        }
    }
    // Final figures at the final estimate (from the confirming pass when it
    // has everything they need).
    let (pass, center) = match confirming {
        Some((pass, center)) if !has_normals || want_h => (pass, center),
        _ => {
            let center = super::transform::apply(&transform, centroid);
            let pass = run_pass(
                &PassSetup {
                    source,
                    target,
                    transform,
                    center,
                    inv_length: 1.0 / length,
                    d2: distance * distance,
                    want_plane: has_normals,
                    want_pairs: false,
                    exact: true,
                    motion: 0.0,
                },
                &mut tracks,
            );
            (pass, center)
        }
    };
    let (fitness, inlier_rmse, degeneracy, normal_matrix) =
        figures(&pass, source.len(), has_normals, config, center, length);
    Ok(IcpOutcome {
        transform,
        iterations,
        converged,
        fitness,
        inlier_rmse,
        correspondences: pass.pairs,
        final_distance: distance,
        degeneracy,
        normal_matrix,
    })
}

/// The eigen decomposition of the normal matrix split into well and weakly
/// constrained directions.
struct EigenSplit {
    values: [f64; 6],
    vectors: Matrix6<f64>,
    strong: [bool; 6],
}

impl EigenSplit {
    /// `x` with its components along weak directions removed.
    fn project(&self, x: &Vector6<f64>) -> Vector6<f64> {
        let mut out = Vector6::zeros();
        for i in 0..6 {
            if self.strong[i] {
                let v = self.vectors.column(i);
                out += v * v.dot(x);
            }
        }
        out
    }
}

fn eigen_split(h: &Matrix6<f64>, ratio: f64) -> EigenSplit {
    let eig = SymmetricEigen::new(*h);
    let values: [f64; 6] = std::array::from_fn(|i| eig.eigenvalues[i]);
    let max = values.iter().copied().fold(0.0, f64::max);
    let strong = values.map(|v| max > 0.0 && v >= ratio * max);
    EigenSplit {
        values,
        vectors: eig.eigenvectors,
        strong,
    }
}

/// Solves `H ξ = −g`, in the strong subspace when a split is given.
fn solve_twist(h: &Matrix6<f64>, g: &Vector6<f64>, split: Option<&EigenSplit>) -> Vector6<f64> {
    let own;
    let split = match split {
        Some(s) => s,
        None => {
            // Pseudo-inverse with a tiny cut, so an exactly singular system
            // does not blow up.
            own = eigen_split(h, 1e-12);
            &own
        }
    };
    let mut xi = Vector6::zeros();
    for i in 0..6 {
        if split.strong[i] && split.values[i] > 0.0 {
            let v = split.vectors.column(i);
            xi -= v * (v.dot(g) / split.values[i]);
        }
    }
    xi
}

/// The motion `p ↦ R(ω)(p − c) + c + t`.
fn about(c: [f64; 3], omega: &Vector3<f64>, t: &Vector3<f64>) -> Rigid {
    let r = UnitQuaternion::from_scaled_axis(*omega);
    let c = Vector3::from(c);
    let shift = c + t - r * c;
    Isometry3::from_parts(Translation3::from(shift), r)
}

/// The scaled twist `[ω L, t]` of a rigid motion written about `c`.
fn twist_about(step: &Rigid, c: [f64; 3], length: f64) -> Vector6<f64> {
    let omega = step.rotation.scaled_axis();
    let cv = Vector3::from(c);
    let t = step.rotation * cv + step.translation.vector - cv;
    Vector6::new(
        omega[0] * length,
        omega[1] * length,
        omega[2] * length,
        t[0],
        t[1],
        t[2],
    )
}

fn analyse(pass: &Pass, center: [f64; 3], length: f64, ratio: f64, freeze: f64) -> Degeneracy {
    #[allow(clippy::cast_precision_loss)]
    let h = pass.matrix() / pass.plane_pairs.max(1) as f64;
    let eig = SymmetricEigen::new(h);
    let mut order: Vec<usize> = (0..6).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let eigenvalues: [f64; 6] = std::array::from_fn(|i| eig.eigenvalues[order[i]].max(0.0));
    let max = eigenvalues[5];
    let relative = eigenvalues.map(|v| if max > 0.0 { v / max } else { 0.0 });
    let mut weak = Vec::new();
    if ratio > 0.0 {
        for (rank, &i) in order.iter().enumerate() {
            if relative[rank] >= ratio {
                break;
            }
            let v = eig.eigenvectors.column(i);
            let rot = Vector3::new(v[0], v[1], v[2]);
            let tra = Vector3::new(v[3], v[4], v[5]);
            let share = rot.norm_squared();
            let unit = |x: Vector3<f64>| {
                let n = x.norm();
                if n > 1e-9 {
                    let u = x / n;
                    // A deterministic sign: largest component positive.
                    let k = (0..3)
                        .max_by(|&a, &b| u[a].abs().total_cmp(&u[b].abs()))
                        .unwrap_or(0);
                    let s = if u[k] < 0.0 { -1.0 } else { 1.0 };
                    [u[0] * s, u[1] * s, u[2] * s]
                } else {
                    [0.0; 3]
                }
            };
            // Read the motion as a screw: a rotation ω about an axis
            // through `axis_point` plus a slide `pitch` along it (Chasles).
            let omega = rot / length;
            let (kind, axis_point, pitch) = if share < 0.1 {
                (MotionKind::Translation, center, 0.0)
            } else {
                let w2 = omega.norm_squared();
                let cv = Vector3::from(center);
                let point = cv + omega.cross(&tra) / w2;
                let pitch = omega.dot(&tra) / w2;
                let kind = if pitch.abs() < 0.1 * length {
                    MotionKind::Rotation
                } else {
                    MotionKind::Screw
                };
                (kind, [point[0], point[1], point[2]], pitch)
            };
            weak.push(WeakDirection {
                relative_eigenvalue: relative[rank],
                kind,
                translation: unit(tra),
                rotation_axis: unit(rot),
                rotation_share: share,
                axis_point,
                pitch,
                twist: std::array::from_fn(|k| v[k]),
                held: freeze > 0.0 && relative[rank] < freeze,
            });
        }
    }
    Degeneracy {
        degenerate: !weak.is_empty(),
        eigenvalues,
        relative,
        weak,
        length_scale: length,
        ratio,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::normals::{NormalConfig, estimate_with};
    use crate::register::transform::{apply, from_rotation_vector, rotation_error_deg};

    fn wavy(n: usize) -> Vec<[f32; 3]> {
        (0..n * n)
            .map(|i| {
                let (x, y) = ((i % n) as f32 / n as f32, (i / n) as f32 / n as f32);
                [
                    x,
                    y,
                    0.08 * (6.0 * x).sin() * (5.0 * y).cos() + 0.05 * x * y,
                ]
            })
            .collect()
    }

    fn moved(points: &[[f32; 3]], t: &Rigid) -> Vec<[f32; 3]> {
        points
            .iter()
            .map(|p| to_f32(apply(t, to_f64(*p))))
            .collect()
    }

    #[test]
    fn both_metrics_converge_and_agree_with_any_thread_count() {
        let target = wavy(120);
        let index = PointIndex::build(&target).unwrap();
        let normals = estimate_with(&index, &NormalConfig::default())
            .unwrap()
            .normals;
        let t = IcpTarget {
            index: &index,
            normals: Some(&normals),
            neighbours: None,
        };
        // Point-to-point has a smaller basin on a grid this coarse (8 mm
        // spacing): it snaps to grid neighbours from a few degrees off.
        for (mode, start) in [
            (IcpMode::Plane, [0.03, -0.02, 0.04]),
            (IcpMode::Point, [0.005, -0.003, 0.006]),
        ] {
            let truth = from_rotation_vector(start, [0.004, -0.002, 0.001]);
            // The source is an inner window, so that no source point falls
            // off the target's border.
            let source: Vec<[f32; 3]> = moved(&target, &truth.inverse())
                .into_iter()
                .filter(|p| (0.15..0.85).contains(&p[0]) && (0.15..0.85).contains(&p[1]))
                .collect();
            let config = IcpConfig {
                mode,
                max_distance: 0.1,
                min_distance: 0.01,
                max_iterations: 200,
                ..IcpConfig::default()
            };
            let a = icp(&source, &t, &Rigid::identity(), &config).unwrap();
            let error = rotation_error_deg(&a.transform, &truth);
            assert!(error < 0.01, "{mode:?} {error} after {}", a.iterations);
            assert!(a.converged, "{mode:?} {}", a.iterations);
            assert!(a.fitness > 0.99);
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap();
            let b = pool.install(|| icp(&source, &t, &Rigid::identity(), &config).unwrap());
            assert_eq!(a, b);
        }
    }

    #[test]
    fn a_cylinder_reports_its_axis_and_does_not_slide() {
        // A half cylinder along x, radius 1.
        let target: Vec<[f32; 3]> = (0..40_000)
            .map(|i| {
                let x = (i % 200) as f32 * 0.02;
                let a = (i / 200) as f32 / 200.0 * 3.0 - 1.5;
                [x, a.sin(), a.cos()]
            })
            .collect();
        // The source is the same surface slid 0.1 along the axis and
        // slightly off in y.
        let truth = from_rotation_vector([0.0; 3], [0.1, 0.02, 0.0]);
        let source: Vec<[f32; 3]> = moved(&target, &truth.inverse())
            .into_iter()
            .filter(|p| p[0] > 0.5 && p[0] < 3.5)
            .collect();
        let index = PointIndex::build(&target).unwrap();
        let normals = estimate_with(&index, &NormalConfig::default())
            .unwrap()
            .normals;
        let t = IcpTarget {
            index: &index,
            normals: Some(&normals),
            neighbours: None,
        };
        let config = IcpConfig {
            max_distance: 0.2,
            min_distance: 0.03,
            ..IcpConfig::default()
        };
        let found = icp(&source, &t, &Rigid::identity(), &config).unwrap();
        let d = found.degeneracy.unwrap();
        assert!(d.degenerate);
        assert_eq!(d.weak.len(), 2, "{d:?}");
        let slide = d
            .weak
            .iter()
            .find(|w| w.kind == MotionKind::Translation)
            .unwrap();
        assert!(slide.translation[0] > 0.99, "{slide:?}");
        // The roll is about the cylinder's own axis (y = z = 0), not the
        // centroid's.
        let roll = d
            .weak
            .iter()
            .find(|w| w.kind == MotionKind::Rotation)
            .unwrap();
        assert!(roll.rotation_axis[0] > 0.99, "{roll:?}");
        assert!(
            roll.axis_point[1].abs() < 0.05 && roll.axis_point[2].abs() < 0.05,
            "{roll:?}"
        );
        // Constrained: no slide along the axis, the y offset is fixed.
        let t_found = found.transform.translation.vector;
        assert!(t_found[0].abs() < 1e-6, "{t_found:?}");
        assert!((t_found[1] - 0.02).abs() < 1e-3, "{t_found:?}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let target = wavy(20);
        let index = PointIndex::build(&target).unwrap();
        let t = IcpTarget {
            index: &index,
            normals: None,
            neighbours: None,
        };
        let config = IcpConfig::default();
        assert_eq!(
            icp(&target, &t, &Rigid::identity(), &config).unwrap_err(),
            IcpError::NoNormals
        );
        let point = IcpConfig {
            mode: IcpMode::Point,
            max_distance: 0.001,
            ..IcpConfig::default()
        };
        let far = from_rotation_vector([0.0; 3], [10.0, 0.0, 0.0]);
        assert!(matches!(
            icp(&target, &t, &far, &point).unwrap_err(),
            IcpError::TooFewPairs { .. }
        ));
        assert_eq!(
            icp(&[], &t, &Rigid::identity(), &point).unwrap_err(),
            IcpError::EmptySource
        );
        let nan = from_rotation_vector([0.0; 3], [f64::NAN, 0.0, 0.0]);
        assert_eq!(
            icp(&target, &t, &nan, &point).unwrap_err(),
            IcpError::NonFinite
        );
    }
}
