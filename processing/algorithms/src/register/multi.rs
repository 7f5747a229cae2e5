//! Multi-view registration: brings a set of overlapping views into the
//! frame of one of them (the reference, view 0 by default).
//!
//! 1. Every view is prepared once (one coarse voxel for all, descriptors,
//!    fine clouds), then every pair is registered with the pairwise
//!    pipeline. Pairs that fail or overlap less than `min_edge_fitness`
//!    give no edge.
//! 2. A maximum spanning tree over the edges (weighted by their overlap)
//!    gives first poses.
//! 3. A pose graph is optimised by Gauss–Newton. Each edge `i → j`
//!    measured `Z = j_from_i` contributes `eᵀ H e`, where `e` is the small
//!    motion (about the centre ICP used) between `Z` and the poses'
//!    prediction `T_j⁻¹ T_i`, and `H` is ICP's point-to-plane normal matrix
//!    for that pair: the quadratic model of that pair's ICP cost, so a pair
//!    that constrains a direction poorly (a slide along a smooth surface)
//!    pulls little in that direction. Edges whose residual exceeds
//!    `max_edge_rotation_deg` or `max_edge_displacement` voxels are wrong
//!    matches (symmetric or featureless overlaps) and are dropped, worst
//!    first, re-optimising after each.
//! 4. Every pair, including those the coarse stage could not match, is then
//!    re-registered by ICP from the pose graph's prediction; those that
//!    overlap enough and agree with the prediction become the edges of a
//!    final optimisation (`refine_rounds` times).
//!
//! Views that no edge connects to the reference are reported as not
//! registered rather than placed arbitrarily.
//!
//! ```no_run
//! use mobiscan_algorithms::io::{read_cloud, ReadOptions};
//! use mobiscan_algorithms::register::multi::{register_multi, MultiConfig};
//! let views: Vec<_> = ["a.ply", "b.ply", "c.ply"]
//!     .iter()
//!     .map(|f| read_cloud(f, &ReadOptions::default()).map(|l| l.cloud))
//!     .collect::<Result<_, _>>()?;
//! let result = register_multi(&views, &MultiConfig::default())?;
//! for (i, pose) in result.world_from_view.iter().enumerate() {
//!     println!("view {i}: {:?}", pose.map(|p| p.translation.vector));
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::time::Instant;

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6,
};
use rayon::prelude::*;
use serde::Serialize;

use super::pairwise::{
    Information, PreparedView, RegisterConfig, RegisterError, Roles, Status, check_and_measure,
    choose_voxel, prepare_view, register_prepared,
};
use super::transform::{Rigid, apply, rotation_error_deg};
use crate::cloud::PointCloud;

/// Multi-view parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiConfig {
    /// The pairwise pipeline's parameters.
    pub pair: RegisterConfig,
    /// The view whose frame is the result's.
    pub reference: usize,
    /// Pairs overlapping less than this give no edge.
    pub min_edge_fitness: f64,
    /// An edge whose residual rotates more than this is dropped...
    pub max_edge_rotation_deg: f64,
    /// ...or moves its source centroid more than this many coarse voxels.
    pub max_edge_displacement: f64,
    /// ICP re-registration rounds of every pair from the optimised poses.
    pub refine_rounds: usize,
    /// The views are already in one frame (each station's cloud placed by
    /// the tracker): skip the coarse stage and start every view at the
    /// identity, so the result is each view's correction, a check of the
    /// tracking between stations.
    pub in_place: bool,
    /// With [`MultiConfig::in_place`]: each view's placement is itself a
    /// measurement (the tracker's) of this uncertainty, a prior in the pose
    /// graph. Directions the overlaps constrain well follow the overlaps;
    /// directions they hardly see (a slide along a smooth blade, a turn
    /// about its span) stay where the tracker put them instead of drifting.
    /// The edges are then weighted as measurements too: each ICP normal
    /// matrix divided by [`PosePrior::surface_sigma_m`]² and by
    /// [`EDGE_CORRELATION`].
    pub prior: Option<PosePrior>,
}

/// How much less an edge's ICP normal matrix is worth than independent
/// point pairs would be: neighbouring residuals are correlated (the same
/// surface, the same sweep), so the matrix over-states the information.
pub const EDGE_CORRELATION: f64 = 10.0;

/// A view's placement as a measurement (1 σ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePrior {
    /// Rotation, rad.
    pub rotation_rad: f64,
    /// Translation of the view's centre, m.
    pub translation_m: f64,
    /// The clouds' point-to-plane noise (the scanner's), m: what one ICP
    /// pair's residual is worth.
    pub surface_sigma_m: f64,
}

impl Default for MultiConfig {
    fn default() -> Self {
        Self {
            pair: RegisterConfig::default(),
            reference: 0,
            min_edge_fitness: 0.15,
            max_edge_rotation_deg: 2.0,
            max_edge_displacement: 1.0,
            refine_rounds: 2,
            in_place: false,
            prior: None,
        }
    }
}

/// One pairwise edge and what became of it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EdgeReport {
    /// Source view.
    pub source: usize,
    /// Target view.
    pub target: usize,
    /// Stage that produced it: "coarse" or "refine".
    pub stage: &'static str,
    /// Pairwise status.
    pub status: Status,
    /// Pairwise fitness.
    pub fitness: f64,
    /// Pairwise inlier RMSE.
    pub inlier_rmse: f64,
    /// Whether it is in the final pose graph.
    pub used: bool,
    /// Why not.
    pub reason: Option<String>,
    /// Residual rotation against the final poses, degrees.
    pub residual_deg: f64,
    /// Residual displacement of the source centroid.
    pub residual_displacement: f64,
    /// The pair's own measured motion against the identity, degrees: for
    /// views already in one frame ([`MultiConfig::in_place`]), how far
    /// the seam between them is open before any correction.
    pub measured_deg: f64,
    /// ...and the displacement of the source centroid it makes.
    pub measured_displacement: f64,
}

/// Time per step.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MultiSeconds {
    /// Preparing the views.
    pub prepare: f64,
    /// Pairwise coarse + fine registrations.
    pub pairs: f64,
    /// Pose-graph optimisation (all rounds).
    pub optimise: f64,
    /// ICP re-registration rounds.
    pub refine: f64,
    /// Everything.
    pub total: f64,
}

/// A multi-view result.
#[derive(Debug, Clone, PartialEq)]
pub struct MultiResult {
    /// Each view's pose in the reference frame (`None`: not connected).
    pub world_from_view: Vec<Option<Rigid>>,
    /// The reference view.
    pub reference: usize,
    /// The edges of the last round (and the dropped ones).
    pub edges: Vec<EdgeReport>,
    /// The coarse voxel used.
    pub voxel: f64,
    /// Time per step.
    pub seconds: MultiSeconds,
}

/// A set of views cannot be registered at all.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MultiError {
    /// Fewer than two views.
    #[error("multi-view registration needs at least two views, got {0}")]
    TooFewViews(usize),
    /// The reference is not one of the views.
    #[error("reference view {reference} does not exist ({views} views)")]
    BadReference {
        /// Asked for.
        reference: usize,
        /// Views given.
        views: usize,
    },
    /// A view cannot be registered.
    #[error("view {view}: {source}")]
    View {
        /// The view.
        view: usize,
        /// Why.
        source: RegisterError,
    },
}

/// A measured relative pose.
#[derive(Debug, Clone)]
struct Edge {
    source: usize,
    target: usize,
    /// `target_from_source` (frames).
    z: Rigid,
    info: Information,
    fitness: f64,
    status: Status,
    inlier_rmse: f64,
    stage: &'static str,
}

/// Every view measured and prepared once, with one coarse voxel for all
/// (the configured one, or chosen for about `coarse_points` each).
fn prepare_all(
    views: &[PointCloud],
    config: &MultiConfig,
) -> Result<(Vec<PreparedView>, f64), MultiError> {
    let spacings: Vec<f64> = views
        .par_iter()
        .enumerate()
        .map(|(view, c)| {
            check_and_measure(c, "view").map_err(|source| MultiError::View { view, source })
        })
        .collect::<Result<_, _>>()?;
    let pairs_for_voxel: Vec<(&PointCloud, f64)> =
        views.iter().zip(spacings.iter().copied()).collect();
    let voxel = match config.pair.voxel {
        Some(v) => v,
        None => choose_voxel(&pairs_for_voxel, config.pair.coarse_points)
            .map_err(|source| MultiError::View { view: 0, source })?,
    };
    let prepared: Vec<PreparedView> = views
        .par_iter()
        .enumerate()
        .map(|(view, c)| {
            prepare_view(
                c,
                spacings[view],
                voxel,
                &config.pair,
                None,
                Roles {
                    source: true,
                    target: true,
                },
            )
            .map_err(|source| MultiError::View { view, source })
        })
        .collect::<Result<_, _>>()?;
    Ok((prepared, voxel))
}

/// Every pair the current poses make overlap (a cheap test on the coarse
/// clouds spares ICP on pairs that see different sides), registered again
/// by ICP from the predicted pose; a pair that moves far from its
/// prediction is an error, not an edge.
fn refine_pairs(
    all_pairs: &[(usize, usize)],
    poses: &[Option<Rigid>],
    prepared: &[PreparedView],
    config: &MultiConfig,
    centroids: &[[f64; 3]],
    limits: &Limits,
    voxel: f64,
) -> Vec<Result<Edge, (usize, usize, String)>> {
    let candidates: Vec<(usize, usize, Rigid)> = all_pairs
        .par_iter()
        .filter_map(|&(i, j)| match (&poses[i], &poses[j]) {
            (Some(ti), Some(tj)) => {
                let predicted = tj.inverse() * ti;
                let share = prepared[i].overlap_with(&prepared[j], &predicted, 2.0 * voxel);
                (share >= 0.5 * config.min_edge_fitness).then_some((i, j, predicted))
            }
            _ => None,
        })
        .collect();
    candidates
        .par_iter()
        .map(|&(i, j, predicted)| {
            let mut pair = config.pair.clone();
            pair.initial = Some(predicted);
            let edge = edge_from(&prepared[i], &prepared[j], i, j, &pair, config.min_edge_fitness, "refine")?;
            // A refined pair must stay near its prediction.
            let r = residual(&edge, &predicted, centroids[i]);
            if r.0 > limits.rotation_deg || r.1 > limits.displacement {
                return Err((
                    i,
                    j,
                    format!(
                        "ICP from the predicted pose moved {:.2}° / {:.3e}: not a consistent overlap",
                        r.0, r.1
                    ),
                ));
            }
            Ok(edge)
        })
        .collect()
}

impl EdgeReport {
    /// A pair that gave no edge at `stage`, and why.
    fn failed(source: usize, target: usize, stage: &'static str, reason: String) -> Self {
        Self {
            source,
            target,
            stage,
            status: Status::Failed,
            fitness: 0.0,
            inlier_rmse: 0.0,
            used: false,
            reason: Some(reason),
            residual_deg: f64::NAN,
            residual_displacement: f64::NAN,
            measured_deg: f64::NAN,
            measured_displacement: f64::NAN,
        }
    }
}

/// Registers all `views` into the frame of `config.reference`.
///
/// # Errors
/// Fewer than two views, a bad reference, or a view that cannot be
/// registered at all (empty, collinear, ...).
#[allow(clippy::too_many_lines)]
pub fn register_multi(
    views: &[PointCloud],
    config: &MultiConfig,
) -> Result<MultiResult, MultiError> {
    let started = Instant::now();
    let n = views.len();
    if n < 2 {
        return Err(MultiError::TooFewViews(n));
    }
    if config.reference >= n {
        return Err(MultiError::BadReference {
            reference: config.reference,
            views: n,
        });
    }
    let mut seconds = MultiSeconds::default();
    let t0 = Instant::now();
    let (prepared, voxel) = prepare_all(views, config)?;
    seconds.prepare = t0.elapsed().as_secs_f64();
    let centroids: Vec<[f64; 3]> = views.iter().map(super::eval::centroid).collect();
    // 1. Pairwise registration of every pair (views already in one frame
    // need none: they start where they are).
    let t0 = Instant::now();
    let all_pairs: Vec<(usize, usize)> = (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .collect();
    let coarse_pairs: &[(usize, usize)] = if config.in_place { &[] } else { &all_pairs };
    let coarse_edges: Vec<Result<Edge, (usize, usize, String)>> = coarse_pairs
        .par_iter()
        .map(|&(i, j)| {
            let mut pair = config.pair.clone();
            pair.initial = None;
            edge_from(
                &prepared[i],
                &prepared[j],
                i,
                j,
                &pair,
                config.min_edge_fitness,
                "coarse",
            )
        })
        .collect();
    seconds.pairs = t0.elapsed().as_secs_f64();
    let mut reports: Vec<EdgeReport> = Vec::new();
    let mut edges: Vec<Edge> = Vec::new();
    for e in coarse_edges {
        match e {
            Ok(edge) => edges.push(edge),
            Err((i, j, reason)) => reports.push(EdgeReport::failed(i, j, "coarse", reason)),
        }
    }
    // 2. Spanning tree, 3. robust optimisation.
    let t0 = Instant::now();
    let limits = Limits {
        rotation_deg: config.max_edge_rotation_deg,
        displacement: config.max_edge_displacement * voxel,
    };
    let mut poses = if config.in_place {
        vec![Some(Rigid::identity()); n]
    } else {
        spanning_tree(n, config.reference, &edges)
    };
    let prior = config.prior.as_ref().filter(|_| config.in_place);
    let mut dropped = robust_optimise(
        &mut poses,
        &mut edges,
        config.reference,
        &centroids,
        &limits,
        prior,
    );
    seconds.optimise += t0.elapsed().as_secs_f64();
    // 4. Re-register every pair by ICP from the prediction.
    for _ in 0..config.refine_rounds {
        let t0 = Instant::now();
        let refined = refine_pairs(
            &all_pairs, &poses, &prepared, config, &centroids, &limits, voxel,
        );
        seconds.refine += t0.elapsed().as_secs_f64();
        let refined_edges: Vec<Edge> = refined
            .iter()
            .filter_map(|e| e.as_ref().ok().cloned())
            .collect();
        if refined_edges.is_empty() {
            break;
        }
        let t0 = Instant::now();
        let mut candidate_poses = poses.clone();
        let mut candidate_edges = refined_edges;
        let candidate_dropped = robust_optimise(
            &mut candidate_poses,
            &mut candidate_edges,
            config.reference,
            &centroids,
            &limits,
            prior,
        );
        seconds.optimise += t0.elapsed().as_secs_f64();
        // Keep the refinement unless it disconnected a view.
        let connected = |p: &[Option<Rigid>]| p.iter().filter(|t| t.is_some()).count();
        if connected(&candidate_poses) >= connected(&poses) {
            poses = candidate_poses;
            edges = candidate_edges;
            dropped = candidate_dropped;
            reports.retain(|r| r.stage == "coarse" && r.status == Status::Failed);
            for e in &refined {
                if let Err((i, j, reason)) = e {
                    reports.push(EdgeReport::failed(*i, *j, "refine", reason.clone()));
                }
            }
        }
    }
    for (e, used, reason) in edges
        .iter()
        .map(|e| (e, true, None))
        .chain(dropped.iter().map(|(e, why)| (e, false, Some(why.clone()))))
    {
        let (rd, rt) = match (&poses[e.source], &poses[e.target]) {
            (Some(ti), Some(tj)) => residual(e, &(tj.inverse() * ti), centroids[e.source]),
            _ => (f64::NAN, f64::NAN),
        };
        let (md, mt) = residual(e, &Rigid::identity(), centroids[e.source]);
        reports.push(EdgeReport {
            source: e.source,
            target: e.target,
            stage: e.stage,
            status: e.status,
            fitness: e.fitness,
            inlier_rmse: e.inlier_rmse,
            used,
            reason,
            residual_deg: rd,
            residual_displacement: rt,
            measured_deg: md,
            measured_displacement: mt,
        });
    }
    reports.sort_by_key(|r| (r.source, r.target));
    seconds.total = started.elapsed().as_secs_f64();
    Ok(MultiResult {
        world_from_view: poses,
        reference: config.reference,
        edges: reports,
        voxel,
        seconds,
    })
}

/// Registers `i → j` and turns the result into an edge.
fn edge_from(
    a: &PreparedView,
    b: &PreparedView,
    i: usize,
    j: usize,
    pair: &RegisterConfig,
    min_fitness: f64,
    stage: &'static str,
) -> Result<Edge, (usize, usize, String)> {
    let r = register_prepared(a, b, pair).map_err(|e| (i, j, e.to_string()))?;
    if r.status == Status::Failed {
        return Err((i, j, r.failure.unwrap_or_else(|| "failed".into())));
    }
    if r.fitness < min_fitness {
        return Err((
            i,
            j,
            format!(
                "overlap {:.1} % is below the edge minimum {:.1} %",
                100.0 * r.fitness,
                100.0 * min_fitness
            ),
        ));
    }
    let Some(info) = r.information else {
        return Err((
            i,
            j,
            "no point-to-plane information (ICP was skipped)".into(),
        ));
    };
    Ok(Edge {
        source: i,
        target: j,
        z: r.target_from_source,
        info,
        fitness: r.fitness,
        status: r.status,
        inlier_rmse: r.inlier_rmse,
        stage,
    })
}

/// Rotation (degrees) and source-centroid displacement between an edge's
/// measurement and a prediction of it.
fn residual(edge: &Edge, predicted: &Rigid, source_centroid: [f64; 3]) -> (f64, f64) {
    let rot = rotation_error_deg(&edge.z, predicted);
    let a = apply(&edge.z, source_centroid);
    let b = apply(predicted, source_centroid);
    let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    (rot, d)
}

struct Limits {
    rotation_deg: f64,
    displacement: f64,
}

/// Poses from a maximum spanning tree of the edges (by overlap), rooted at
/// the reference.
fn spanning_tree(n: usize, reference: usize, edges: &[Edge]) -> Vec<Option<Rigid>> {
    let mut poses: Vec<Option<Rigid>> = vec![None; n];
    poses[reference] = Some(Rigid::identity());
    loop {
        // The best edge with exactly one end placed.
        let best = edges
            .iter()
            .filter(|e| poses[e.source].is_some() != poses[e.target].is_some())
            .max_by(|a, b| a.fitness.total_cmp(&b.fitness));
        let Some(e) = best else {
            break;
        };
        match (poses[e.source], poses[e.target]) {
            // T_i = T_j Z.
            (None, Some(tj)) => poses[e.source] = Some(tj * e.z),
            // T_j = T_i Z⁻¹.
            (Some(ti), None) => poses[e.target] = Some(ti * e.z.inverse()),
            _ => break,
        }
    }
    poses
}

/// Optimises, then drops the worst edge beyond the limits and repeats
/// until every remaining edge agrees. Views left without an edge to the
/// reference become `None`. Returns the dropped edges and why.
fn robust_optimise(
    poses: &mut Vec<Option<Rigid>>,
    edges: &mut Vec<Edge>,
    reference: usize,
    centroids: &[[f64; 3]],
    limits: &Limits,
    prior: Option<&PosePrior>,
) -> Vec<(Edge, String)> {
    let mut dropped = Vec::new();
    loop {
        optimise(poses, edges, reference, centroids, prior);
        let worst = edges
            .iter()
            .enumerate()
            .filter_map(|(k, e)| {
                let (Some(ti), Some(tj)) = (&poses[e.source], &poses[e.target]) else {
                    return None;
                };
                let (rd, rt) = residual(e, &(tj.inverse() * ti), centroids[e.source]);
                let badness = (rd / limits.rotation_deg).max(rt / limits.displacement);
                (badness > 1.0).then_some((k, badness, rd, rt))
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        let Some((k, _, rd, rt)) = worst else {
            break;
        };
        let e = edges.remove(k);
        dropped.push((
            e,
            format!("disagrees with the other views by {rd:.2}° / {rt:.3e}"),
        ));
        // Re-seed from a spanning tree of what is left, so that a wrong
        // tree edge does not bias the next round (or, with a prior, from
        // where the views were placed).
        *poses = if prior.is_some() {
            vec![Some(Rigid::identity()); poses.len()]
        } else {
            spanning_tree(poses.len(), reference, edges)
        };
    }
    dropped
}

/// Gauss–Newton on the pose graph, reference fixed.
fn optimise(
    poses: &mut [Option<Rigid>],
    edges: &[Edge],
    reference: usize,
    centroids: &[[f64; 3]],
    prior: Option<&PosePrior>,
) {
    // Variables: every placed view but the reference.
    let vars: Vec<usize> = (0..poses.len())
        .filter(|&k| k != reference && poses[k].is_some())
        .collect();
    if vars.is_empty() {
        return;
    }
    let slot = |k: usize| vars.iter().position(|&v| v == k);
    // Perturbations are about each view's centroid in the world frame.
    let world_centroid =
        |k: usize, poses: &[Option<Rigid>]| poses[k].map(|t| apply(&t, centroids[k]));
    let dim = 6 * vars.len();
    for _ in 0..20 {
        let mut h = DMatrix::<f64>::zeros(dim, dim);
        let mut g = DVector::<f64>::zeros(dim);
        let mut any = false;
        for e in edges {
            let (Some(ti), Some(tj)) = (poses[e.source], poses[e.target]) else {
                continue;
            };
            let w = match prior {
                // As a measurement, beside the priors.
                Some(p) => weight(&e.info) / (p.surface_sigma_m.powi(2) * EDGE_CORRELATION),
                None => weight(&e.info),
            };
            let e0 = edge_error(&ti, &tj, e);
            // Numeric Jacobians with respect to the two views' motions.
            let ends = [(e.source, ti), (e.target, tj)];
            let mut jac: [Option<(usize, nalgebra::SMatrix<f64, 6, 6>)>; 2] = [None, None];
            for (side, &(k, tk)) in ends.iter().enumerate() {
                let Some(s) = slot(k) else { continue };
                let Some(c) = world_centroid(k, poses) else {
                    continue;
                };
                let mut m = nalgebra::SMatrix::<f64, 6, 6>::zeros();
                for d in 0..6 {
                    let step = 1e-6;
                    let mut delta = Vector6::zeros();
                    delta[d] = step;
                    let plus = motion_about(c, &delta) * tk;
                    let minus = motion_about(c, &(-delta)) * tk;
                    let (ep, em) = if side == 0 {
                        (edge_error(&plus, &tj, e), edge_error(&minus, &tj, e))
                    } else {
                        (edge_error(&ti, &plus, e), edge_error(&ti, &minus, e))
                    };
                    m.set_column(d, &((ep - em) / (2.0 * step)));
                }
                jac[side] = Some((s, m));
            }
            for a in jac.iter().flatten() {
                let ja = a.1;
                let ga = ja.transpose() * w * e0;
                for r in 0..6 {
                    g[6 * a.0 + r] += ga[r];
                }
                for b in jac.iter().flatten() {
                    let block = ja.transpose() * w * b.1;
                    for r in 0..6 {
                        for c in 0..6 {
                            h[(6 * a.0 + r, 6 * b.0 + c)] += block[(r, c)];
                        }
                    }
                }
                any = true;
            }
        }
        if let Some(p) = prior {
            // Each view stays near where it was placed: e = its motion from
            // there, about its own centre (small: ∂e/∂δ ≈ I).
            let w = Matrix6::from_diagonal(&Vector6::new(
                p.rotation_rad.powi(-2),
                p.rotation_rad.powi(-2),
                p.rotation_rad.powi(-2),
                p.translation_m.powi(-2),
                p.translation_m.powi(-2),
                p.translation_m.powi(-2),
            ));
            for (idx, &k) in vars.iter().enumerate() {
                let Some(t) = poses[k] else { continue };
                let c = Vector3::from(centroids[k]);
                let to_c =
                    Isometry3::from_parts(Translation3::from(-c), UnitQuaternion::identity());
                let from_c =
                    Isometry3::from_parts(Translation3::from(c), UnitQuaternion::identity());
                let m = to_c * t * from_c;
                let r = m.rotation.scaled_axis();
                let tr = m.translation.vector;
                let e = Vector6::new(r[0], r[1], r[2], tr[0], tr[1], tr[2]);
                let ge = w * e;
                for r in 0..6 {
                    g[6 * idx + r] += ge[r];
                    h[(6 * idx + r, 6 * idx + r)] += w[(r, r)];
                }
                any = true;
            }
        }
        if !any {
            return;
        }
        // Levenberg-style damping keeps views with weak edges solvable.
        let scale = (0..dim).map(|k| h[(k, k)]).fold(0.0, f64::max).max(1e-300);
        for k in 0..dim {
            h[(k, k)] += 1e-9 * scale;
        }
        let Some(delta) = h.cholesky().map(|c| c.solve(&(-g))) else {
            return;
        };
        let mut largest: f64 = 0.0;
        for (idx, &k) in vars.iter().enumerate() {
            let d = Vector6::from_iterator((0..6).map(|r| delta[6 * idx + r]));
            largest = largest.max(d.amax());
            if let (Some(t), Some(c)) = (poses[k], world_centroid(k, poses)) {
                poses[k] = Some(motion_about(c, &d) * t);
            }
        }
        if largest < 1e-12 {
            break;
        }
    }
}

/// The weight matrix of an edge: its ICP normal matrix, with a floor on
/// the eigenvalues so that an exactly unconstrained direction does not make
/// the system singular.
fn weight(info: &Information) -> Matrix6<f64> {
    let m = Matrix6::from_fn(|r, c| info.matrix[r][c]);
    let trace = m.trace().max(1e-300);
    m + Matrix6::identity() * (1e-6 * trace)
}

/// The small motion (rotation vector, translation; about the ICP centre in
/// the target's frame) between the poses' prediction and the measurement.
fn edge_error(ti: &Rigid, tj: &Rigid, e: &Edge) -> Vector6<f64> {
    let predicted = tj.inverse() * ti;
    let c = Vector3::from(e.info.center);
    let to_c = Isometry3::from_parts(Translation3::from(-c), UnitQuaternion::identity());
    let from_c = Isometry3::from_parts(Translation3::from(c), UnitQuaternion::identity());
    let m = to_c * predicted * e.z.inverse() * from_c;
    let w = m.rotation.scaled_axis();
    let t = m.translation.vector;
    Vector6::new(w[0], w[1], w[2], t[0], t[1], t[2])
}

/// The motion `p ↦ R(ω)(p − c) + c + t` for `x = [ω, t]`.
fn motion_about(c: [f64; 3], x: &Vector6<f64>) -> Rigid {
    let r = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
    let cv = Vector3::from(c);
    let t = Vector3::new(x[3], x[4], x[5]);
    Isometry3::from_parts(Translation3::from(cv + t - r * cv), r)
}

/// The views merged into the reference frame (unplaced views left out),
/// with the reference's origin.
pub fn merge(views: &[PointCloud], poses: &[Option<Rigid>], reference: usize) -> PointCloud {
    let origin = views.get(reference).map_or([0.0; 3], PointCloud::origin);
    let mut out = PointCloud::with_origin(origin);
    out.reserve(views.iter().map(PointCloud::len).sum());
    for (cloud, pose) in views.iter().zip(poses) {
        let Some(t) = pose else { continue };
        let moved: Vec<[f32; 3]> = (0..cloud.len())
            .into_par_iter()
            .map(|i| {
                let p = apply(t, cloud.point_in_frame(i));
                #[allow(clippy::cast_possible_truncation)]
                let local = [0, 1, 2].map(|a| (p[a] - origin[a]) as f32);
                local
            })
            .collect();
        for p in moved {
            out.push_local(p);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::transform::from_rotation_vector;

    fn fake_edge(source: usize, target: usize, z: Rigid) -> Edge {
        let mut m = [[0.0; 6]; 6];
        for (k, row) in m.iter_mut().enumerate() {
            row[k] = if k < 3 { 0.01 } else { 1.0 };
        }
        Edge {
            source,
            target,
            z,
            info: Information {
                matrix: m,
                center: [0.0; 3],
                pairs: 100,
            },
            fitness: 0.5,
            status: Status::Ok,
            inlier_rmse: 0.0,
            stage: "coarse",
        }
    }

    #[test]
    fn a_wrong_edge_is_dropped_and_the_loop_closes() {
        // Four views in a ring, true poses known.
        let truth: Vec<Rigid> = (0..4)
            .map(|k| {
                from_rotation_vector(
                    [0.0, 0.4 * f64::from(k), 0.0],
                    [0.1 * f64::from(k), 0.0, 0.0],
                )
            })
            .collect();
        let rel = |i: usize, j: usize| truth[j].inverse() * truth[i];
        let noise = from_rotation_vector([0.001, -0.002, 0.001], [0.001, 0.0, -0.001]);
        let mut edges = vec![
            fake_edge(1, 0, rel(1, 0) * noise),
            fake_edge(2, 1, rel(2, 1)),
            fake_edge(3, 2, rel(3, 2) * noise.inverse()),
            fake_edge(3, 0, rel(3, 0)),
            fake_edge(2, 0, rel(2, 0)),
            // A wrong match.
            fake_edge(3, 1, from_rotation_vector([0.0, 2.0, 0.0], [0.5, 0.0, 0.0])),
        ];
        edges[5].fitness = 0.99;
        let centroids = vec![[0.0; 3]; 4];
        let mut poses = spanning_tree(4, 0, &edges);
        let limits = Limits {
            rotation_deg: 1.0,
            displacement: 0.01,
        };
        let dropped = robust_optimise(&mut poses, &mut edges, 0, &centroids, &limits, None);
        assert_eq!(dropped.len(), 1);
        assert_eq!((dropped[0].0.source, dropped[0].0.target), (3, 1));
        for k in 0..4 {
            let p = poses[k].unwrap();
            assert!(rotation_error_deg(&p, &truth[k]) < 0.3, "view {k}");
        }
    }

    #[test]
    fn too_few_views_is_an_error() {
        let one = vec![PointCloud::from_positions(vec![[0.0; 3]; 20])];
        assert_eq!(
            register_multi(&one, &MultiConfig::default()).unwrap_err(),
            MultiError::TooFewViews(1)
        );
    }
}
