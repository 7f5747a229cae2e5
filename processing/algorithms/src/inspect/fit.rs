//! Rigid best fit of a measured cloud to its design mesh.
//!
//! Coarse: the cloud's and the mesh's principal axes give 24 proper
//! rotations (every pairing of axes and signs), plus the identity for a cloud
//! that is already roughly in place; each is tried with a few ICP iterations
//! on a subsample and the best (lowest trimmed RMS) is refined. Fine:
//! point-to-plane ICP against the triangles themselves (exact closest points
//! through the mesh's bounding-volume hierarchy, pseudo-normals at edges and
//! vertices), with residuals beyond three robust standard deviations left
//! out, iterated until the transform stops changing.
//!
//! Degeneracy-aware steps (after Zhang, Kaess & Singh 2016, "On degeneracy
//! of optimization-based state estimation problems"): where the
//! point-to-plane normal matrix has weak directions (a flat plate's turn and
//! shifts in its own plane, which only its hole rims and edges fix), those
//! are solved separately, by Gauss-Newton on the exact point-to-mesh
//! distance of the points whose distance gradient lies in them (overhangs
//! past a rim or an edge, points on the walls), gated by those points' own
//! robust spread; the other directions keep the point-to-plane solution.
//!
//! ```no_run
//! use mobiscan_algorithms::inspect::distance::SignedDistance;
//! use mobiscan_algorithms::inspect::fit::{best_fit, FitConfig};
//! # let mesh = mobiscan_algorithms::mesh::shapes::turbine_blade(&Default::default());
//! # let points: Vec<[f64; 3]> = mesh.vertices().to_vec();
//! let sdf = SignedDistance::new(&mesh)?;
//! let fit = best_fit(&points, &mesh, &sdf, &FitConfig::default())?;
//! println!("rms {} after {} iterations", fit.rms, fit.iterations);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::{Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

use super::distance::SignedDistance;
use crate::mesh::TriangleMesh;

/// Hypotheses refined further after the coarse ranking (a square plate has
/// eight near-equal poses: four quarter turns, each either side up).
const FINALISTS: usize = 10;
/// Poses closer than this (radians) are the same hypothesis.
const DISTINCT_ANGLE: f64 = 0.1;
/// A runner-up within this share of the best score makes the fit ambiguous.
const AMBIGUITY: f64 = 0.05;

/// A rigid transform in f64.
pub type Isometry = nalgebra::Isometry3<f64>;

/// Best-fit settings.
#[derive(Debug, Clone, PartialEq)]
pub struct FitConfig {
    /// Points used by the fine fit (a seeded, evenly spread subsample).
    pub fine_points: usize,
    /// Points used to rank the coarse hypotheses.
    pub coarse_points: usize,
    /// ICP iterations per coarse hypothesis.
    pub coarse_iterations: usize,
    /// Most fine ICP iterations.
    pub max_iterations: usize,
    /// Residuals beyond this many robust standard deviations are left out.
    pub trim_sigmas: f64,
    /// Stop when the rotation changes by less than this (radians) and the
    /// translation by less than this times the part's size.
    pub tolerance: f64,
    /// Try the principal-axes hypotheses (off: trust the initial pose).
    pub global: bool,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            fine_points: 60_000,
            coarse_points: 1_500,
            coarse_iterations: 12,
            max_iterations: 100,
            trim_sigmas: 3.0,
            tolerance: 1e-10,
            global: true,
        }
    }
}

/// The fit found.
#[derive(Debug, Clone, PartialEq)]
pub struct FitResult {
    /// Maps cloud coordinates into the design model's frame.
    pub cad_from_cloud: Isometry,
    /// RMS of the point-to-plane residuals kept in the last iteration.
    pub rms: f64,
    /// Share of the subsample kept in the last iteration.
    pub inlier_fraction: f64,
    /// Fine iterations run.
    pub iterations: usize,
    /// Whether the fine fit converged before the iteration limit.
    pub converged: bool,
    /// Smallest eigenvalue over largest of the normal matrix: near zero when
    /// the surface lets the fit slide (a plane, a cylinder).
    pub conditioning: f64,
    /// Whether a clearly different pose fits almost as well (a symmetric
    /// part): the deviations are then only as good as the choice between them.
    pub ambiguous: bool,
}

/// The fit could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    /// Too few points to fix six degrees of freedom.
    #[error("the cloud has {0} points; a best fit needs at least 6")]
    TooFewPoints(usize),
    /// A coordinate is not finite.
    #[error("point {0} has a coordinate that is not finite")]
    NonFinite(usize),
}

/// Fits `points` (in the cloud's frame) to `mesh`.
///
/// # Errors
/// Too few points or non-finite coordinates.
pub fn best_fit(
    points: &[[f64; 3]],
    mesh: &TriangleMesh,
    sdf: &SignedDistance,
    config: &FitConfig,
) -> Result<FitResult, FitError> {
    if points.len() < 6 {
        return Err(FitError::TooFewPoints(points.len()));
    }
    if let Some(i) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(FitError::NonFinite(i));
    }
    let (lo, hi) = mesh.bounds();
    let size = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2))
        .sqrt()
        .max(f64::MIN_POSITIVE);
    let coarse = subsample(points, config.coarse_points);
    let fine = subsample(points, config.fine_points);
    let mut hypotheses = vec![Isometry::identity()];
    if config.global {
        hypotheses.extend(principal_axis_hypotheses(points, mesh));
    }
    let ranked: Vec<(f64, Isometry)> = hypotheses
        .par_iter()
        .map(|start| {
            let mut pose = *start;
            let mut score = f64::INFINITY;
            // Point-to-point steps first: they pull tangentially too, so a
            // plate turned in its own plane or a shifted barrel still moves.
            for _ in 0..config.coarse_iterations {
                match point_to_point_step(&coarse, &pose, sdf, config.trim_sigmas) {
                    Some(next) => pose = next,
                    None => break,
                }
            }
            for _ in 0..config.coarse_iterations {
                match icp_step(&coarse, &pose, sdf, config.trim_sigmas) {
                    Some(step) => {
                        pose = step.pose;
                        score = step.rms / (step.inlier_fraction * step.inlier_fraction).max(1e-6);
                    }
                    None => break,
                }
            }
            (score, pose)
        })
        .collect();
    // Refine the best few distinct hypotheses on a larger subsample and keep
    // the one that explains most of the points best; a runner-up nearly as
    // good means the part is (nearly) symmetric and the pose ambiguous.
    let mut order: Vec<usize> = (0..ranked.len()).collect();
    order.sort_by(|&a, &b| ranked[a].0.total_cmp(&ranked[b].0));
    let mut distinct: Vec<Isometry> = Vec::new();
    for i in order {
        let candidate = ranked[i].1;
        if distinct
            .iter()
            .all(|d| (d.inverse() * candidate).rotation.angle() > DISTINCT_ANGLE)
        {
            distinct.push(candidate);
        }
        if distinct.len() == FINALISTS {
            break;
        }
    }
    let middle = subsample(points, config.coarse_points * 5);
    let mut finalists: Vec<(f64, Isometry)> = distinct
        .par_iter()
        .map(|start| {
            let mut pose = *start;
            let mut score = f64::INFINITY;
            for _ in 0..config.coarse_iterations {
                match point_to_point_step(&middle, &pose, sdf, config.trim_sigmas) {
                    Some(next) => pose = next,
                    None => break,
                }
            }
            for _ in 0..2 * config.coarse_iterations {
                match icp_step(&middle, &pose, sdf, config.trim_sigmas) {
                    Some(step) => {
                        pose = step.pose;
                        score = step.rms / (step.inlier_fraction * step.inlier_fraction).max(1e-6);
                    }
                    None => break,
                }
            }
            (score, pose)
        })
        .collect();
    rescore_truncated(&mut finalists, &middle, sdf, config.trim_sigmas);
    finalists.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Hypotheses distinct at the start can meet at one pose once refined (a
    // plate's in-plane turn now converges), so the runner-up is the best
    // finalist clearly apart from the winner, not simply the second.
    let ambiguous = finalists.first().is_some_and(|best| {
        finalists
            .iter()
            .find(|f| (best.1.inverse() * f.1).rotation.angle() > DISTINCT_ANGLE)
            .is_some_and(|runner_up| runner_up.0 <= best.0 * (1.0 + AMBIGUITY))
    });
    let mut pose = finalists.first().map_or_else(Isometry::identity, |f| f.1);
    let mut result = FitResult {
        cad_from_cloud: pose,
        rms: f64::INFINITY,
        inlier_fraction: 0.0,
        iterations: 0,
        converged: false,
        conditioning: 0.0,
        ambiguous,
    };
    for iteration in 1..=config.max_iterations {
        let Some(step) = icp_step(&fine, &pose, sdf, config.trim_sigmas) else {
            break;
        };
        let delta = step.pose * pose.inverse();
        pose = step.pose;
        result = FitResult {
            cad_from_cloud: pose,
            rms: step.rms,
            inlier_fraction: step.inlier_fraction,
            iterations: iteration,
            converged: false,
            conditioning: step.conditioning,
            ambiguous,
        };
        if delta.rotation.angle() < config.tolerance
            && delta.translation.vector.norm() < config.tolerance * size
        {
            result.converged = true;
            break;
        }
    }
    Ok(result)
}

/// Scores the finalists alike: the mean truncated squared distance
/// `min(r², (k·σ)²)` with one σ for all, the smallest any finalist reaches.
/// A trimmed RMS would forgive a pose that explains 98 % of a nearly
/// symmetric part perfectly and the telling 2 % not at all; this does not.
fn rescore_truncated(
    finalists: &mut [(f64, Isometry)],
    points: &[[f64; 3]],
    sdf: &SignedDistance,
    trim_sigmas: f64,
) {
    let residuals: Vec<Vec<f64>> = finalists
        .par_iter()
        .map(|(_, pose)| {
            points
                .iter()
                .map(|p| {
                    let moved = pose * nalgebra::Point3::new(p[0], p[1], p[2]);
                    sdf.query([moved.x, moved.y, moved.z]).distance.abs()
                })
                .collect()
        })
        .collect();
    let sigma = residuals
        .iter()
        .filter(|r| !r.is_empty())
        .map(|r| {
            let mut r = r.clone();
            let mid = r.len() / 2;
            let (_, median, _) = r.select_nth_unstable_by(mid, f64::total_cmp);
            *median / 0.6745
        })
        .fold(f64::INFINITY, f64::min)
        .max(1e-15);
    let cap = (trim_sigmas * sigma).powi(2);
    for ((score, _), r) in finalists.iter_mut().zip(&residuals) {
        if score.is_finite() && !r.is_empty() {
            #[allow(clippy::cast_precision_loss)]
            let mean = r.iter().map(|d| (d * d).min(cap)).sum::<f64>() / r.len() as f64;
            *score = mean;
        }
    }
}

/// A point-to-plane residual: the moved point, the normal at its closest
/// point, and the signed distance along it.
struct Residual {
    moved: [f64; 3],
    normal: [f64; 3],
    value: f64,
    /// The moved point minus its closest point on the mesh.
    offset: [f64; 3],
}

struct Step {
    pose: Isometry,
    rms: f64,
    inlier_fraction: f64,
    conditioning: f64,
}

/// One point-to-plane ICP step from `pose`; `None` when too few residuals
/// survive or the normal matrix is singular.
fn icp_step(
    points: &[[f64; 3]],
    pose: &Isometry,
    sdf: &SignedDistance,
    trim_sigmas: f64,
) -> Option<Step> {
    let samples: Vec<Residual> = points
        .par_iter()
        .map(|p| {
            let moved = pose * nalgebra::Point3::new(p[0], p[1], p[2]);
            let moved = [moved.x, moved.y, moved.z];
            let s = sdf.query(moved);
            let n = s.normal;
            let r = (moved[0] - s.closest[0]) * n[0]
                + (moved[1] - s.closest[1]) * n[1]
                + (moved[2] - s.closest[2]) * n[2];
            Residual {
                moved,
                normal: n,
                value: r,
                offset: [
                    moved[0] - s.closest[0],
                    moved[1] - s.closest[1],
                    moved[2] - s.closest[2],
                ],
            }
        })
        .collect();
    let mut abs: Vec<f64> = samples.iter().map(|s| s.value.abs()).collect();
    let mid = abs.len() / 2;
    let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
    // |r| of a normal residual has median 0.6745 σ.
    let sigma = (*median / 0.6745).max(1e-15);
    let cut = trim_sigmas * sigma;
    let mut ata = Matrix6::<f64>::zeros();
    let mut atb = Vector6::<f64>::zeros();
    let mut kept = 0usize;
    let mut sum_sq = 0.0;
    let mut centre = Vector3::zeros();
    let mut spread = 0.0;
    for Residual {
        moved,
        normal,
        value: r,
        ..
    } in &samples
    {
        if r.abs() > cut {
            continue;
        }
        let p = Vector3::from(*moved);
        let n = Vector3::from(*normal);
        let c = p.cross(&n);
        let row = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
        ata += row * row.transpose();
        atb -= row * *r;
        kept += 1;
        sum_sq += r * r;
        centre += p;
        spread += p.norm_squared();
    }
    if kept < 6 {
        return None;
    }
    #[allow(clippy::cast_precision_loss)]
    let count = kept as f64;
    centre /= count;
    let length = (spread / count - centre.norm_squared()).max(0.0).sqrt();
    let eigen = ata.symmetric_eigenvalues();
    let (min_e, max_e) = eigen.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| {
        (lo.min(e), hi.max(e))
    });
    // A plate seen from one side leaves its turn and shifts in its own plane
    // to the few points on its rims and edges, which the plane trim drops as
    // soon as the fit is off in-plane by more than the noise: those weak
    // directions are solved from the exact distance of the points that carry
    // them. Where no direction is weak (every other acceptance part at its
    // fitted pose) the step is the plain point-to-plane one, unchanged.
    let weak = WeakFrame::new(centre, length)
        .and_then(|frame| frame.degenerate_solve(&ata, &atb, &samples, cut, trim_sigmas));
    let x = match weak {
        Some(x) => x,
        None => plain_solve(&ata, &atb, max_e),
    };
    if max_e.is_nan() || max_e <= 0.0 {
        return None;
    }
    let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
    let update = Isometry::from_parts(Translation3::new(x[3], x[4], x[5]), rotation);
    #[allow(clippy::cast_precision_loss)]
    Some(Step {
        pose: update * pose,
        rms: (sum_sq / kept as f64).sqrt(),
        inlier_fraction: kept as f64 / samples.len() as f64,
        conditioning: if max_e > 0.0 { min_e / max_e } else { 0.0 },
    })
}

/// The point-to-plane normal equations solved; where the matrix is singular,
/// only in the directions the surface constrains (the rest stay where the
/// point-to-point steps or the hypothesis put them instead of failing the
/// step).
fn plain_solve(ata: &Matrix6<f64>, atb: &Vector6<f64>, max_e: f64) -> Vector6<f64> {
    ata.cholesky().map_or_else(
        || {
            let eig = ata.symmetric_eigen();
            let floor = max_e * 1e-9;
            let mut x = Vector6::zeros();
            for (k, &e) in eig.eigenvalues.iter().enumerate() {
                if e > floor {
                    let v = eig.eigenvectors.column(k);
                    x += v * (v.dot(atb) / e);
                }
            }
            x
        },
        |ch| ch.solve(atb),
    )
}

/// A direction of the point-to-plane normal matrix (in [`WeakFrame`]
/// coordinates) is weak below this share of the largest eigenvalue.
/// Measured on the acceptance parts: the perforated plate off its in-plane
/// pose has its turn and two shifts in its plane at 0 to 1e-3 (no wall point
/// survives the trim), at its fitted pose the weakest of them at 3.1e-3 (the
/// others 8.7e-3 and 1.1e-2, held by the wall points); the five other parts,
/// fitted, have their weakest direction at 0.15 to 0.25, thirty times above.
const WEAK_RATIO: f64 = 0.005;
/// A point informs the weak directions when more than this share of its
/// distance gradient lies in them (an overhang past a rim or an edge, a
/// point on a hole's wall).
const WEAK_SHARE: f64 = 0.5;
/// Fewest informative points worth solving the weak directions from.
const MIN_WEAK_POINTS: usize = 12;

/// Twist coordinates for judging and solving weak directions: rotations
/// about the inliers' centre, scaled by their spread, so that a turn and a
/// shift that move the points alike weigh alike (about the mesh's origin a
/// part far from it would see its turns mixed with its shifts).
struct WeakFrame {
    centre: Vector3<f64>,
    length: f64,
    /// Maps twists in these coordinates to twists about the origin.
    to_origin: Matrix6<f64>,
}

impl WeakFrame {
    fn new(centre: Vector3<f64>, length: f64) -> Option<Self> {
        if !(length.is_finite() && length > 0.0 && centre.iter().all(|c| c.is_finite())) {
            return None;
        }
        // p + ω×(p − o) + t' = p + ω×p + (t' + o×ω), with ω = ω'/L.
        let mut to_origin = Matrix6::identity();
        to_origin
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(Matrix3::identity() / length));
        to_origin
            .fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(centre.cross_matrix() / length));
        Some(Self {
            centre,
            length,
            to_origin,
        })
    }

    /// The step when the normal matrix `ata` is degenerate: its strong
    /// directions solved as point-to-plane, its weak ones (a plate's turn and
    /// shifts in its own plane) by Gauss-Newton on the exact distance of the
    /// points that carry them, gated by their own robust spread rather than
    /// the plane residuals' (the acceptance plate, 0.7 across, 0.04 rad off
    /// its turn overhangs its rims by up to 14 mm, which a trim at three
    /// noise σ of 0.03 mm leaves out entirely).
    /// `None` when no direction is weak or too few points inform the weak
    /// ones: the plain step is then taken.
    fn degenerate_solve(
        &self,
        ata: &Matrix6<f64>,
        atb: &Vector6<f64>,
        samples: &[Residual],
        cut: f64,
        trim_sigmas: f64,
    ) -> Option<Vector6<f64>> {
        let a = self.to_origin.transpose() * ata * self.to_origin;
        let b = self.to_origin.transpose() * atb;
        let eig = a.symmetric_eigen();
        let max_e = eig.eigenvalues.max();
        if max_e.is_nan() || max_e <= 0.0 {
            return None;
        }
        let mut strong = Vector6::zeros();
        let mut weak = Matrix6::zeros();
        for (k, &e) in eig.eigenvalues.iter().enumerate() {
            let v = eig.eigenvectors.column(k);
            if e < WEAK_RATIO * max_e {
                weak += v * v.transpose();
            } else {
                strong += v * (v.dot(&b) / e);
            }
        }
        // The trace of the projection counts the weak directions.
        if weak.trace() < 0.5 {
            return None;
        }
        // Distance gradients: the unit offset from the closest point, which
        // on a rim or an edge is the direction the point has to move, not the
        // pseudo-normal there.
        let gradients: Vec<(Vector6<f64>, f64, bool)> = samples
            .iter()
            .filter_map(|s| {
                let offset = Vector3::from(s.offset);
                let d = offset.norm();
                if d.is_nan() || d <= 0.0 {
                    return None;
                }
                let u = offset / d;
                let c = (Vector3::from(s.moved) - self.centre).cross(&u) / self.length;
                let g = Vector6::new(c.x, c.y, c.z, u.x, u.y, u.z);
                let share = (weak * g).norm() / g.norm();
                Some((g, d, share > WEAK_SHARE))
            })
            .collect();
        let mut informative: Vec<f64> = gradients.iter().filter(|g| g.2).map(|g| g.1).collect();
        if informative.len() < MIN_WEAK_POINTS {
            return None;
        }
        let mid = informative.len() / 2;
        let (_, median, _) = informative.select_nth_unstable_by(mid, f64::total_cmp);
        let gate = cut.max(trim_sigmas * *median / 0.6745);
        let mut btb = Matrix6::zeros();
        let mut btr = Vector6::zeros();
        let mut used = 0usize;
        for (g, d, informs) in &gradients {
            if *d > gate {
                continue;
            }
            let gw = weak * g;
            btb += gw * gw.transpose();
            btr -= gw * (d + g.dot(&strong));
            used += usize::from(*informs);
        }
        if used < MIN_WEAK_POINTS {
            return None;
        }
        let eig = btb.symmetric_eigen();
        let floor = eig.eigenvalues.max() * 1e-9;
        let mut step = strong;
        for (k, &e) in eig.eigenvalues.iter().enumerate() {
            if e > floor {
                let v = eig.eigenvectors.column(k);
                step += v * (v.dot(&btr) / e);
            }
        }
        Some(self.to_origin * step)
    }
}

/// One point-to-point ICP step (Kabsch on the closest points), residuals
/// trimmed as in [`icp_step`].
fn point_to_point_step(
    points: &[[f64; 3]],
    pose: &Isometry,
    sdf: &SignedDistance,
    trim_sigmas: f64,
) -> Option<Isometry> {
    let pairs: Vec<(Vector3<f64>, Vector3<f64>, f64)> = points
        .par_iter()
        .map(|p| {
            let moved = pose * nalgebra::Point3::new(p[0], p[1], p[2]);
            let s = sdf.query([moved.x, moved.y, moved.z]);
            (moved.coords, Vector3::from(s.closest), s.distance.abs())
        })
        .collect();
    let mut abs: Vec<f64> = pairs.iter().map(|p| p.2).collect();
    let mid = abs.len() / 2;
    let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
    let cut = trim_sigmas * (*median / 0.6745).max(1e-15);
    let kept: Vec<&(Vector3<f64>, Vector3<f64>, f64)> =
        pairs.iter().filter(|p| p.2 <= cut).collect();
    if kept.len() < 3 {
        return None;
    }
    #[allow(clippy::cast_precision_loss)]
    let n = kept.len() as f64;
    let mean_p = kept.iter().fold(Vector3::zeros(), |a, p| a + p.0) / n;
    let mean_q = kept.iter().fold(Vector3::zeros(), |a, p| a + p.1) / n;
    let h = kept.iter().fold(Matrix3::zeros(), |a, p| {
        a + (p.0 - mean_p) * (p.1 - mean_q).transpose()
    });
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut r = v_t.transpose() * u.transpose();
    if r.determinant() < 0.0 {
        let mut fix = Matrix3::identity();
        fix[(2, 2)] = -1.0;
        r = v_t.transpose() * fix * u.transpose();
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = mean_q - rotation * mean_p;
    Some(Isometry::from_parts(Translation3::from(t), rotation) * pose)
}

/// About `n` points spread evenly through the input (every m-th).
fn subsample(points: &[[f64; 3]], n: usize) -> Vec<[f64; 3]> {
    let step = (points.len() / n.max(1)).max(1);
    points.iter().step_by(step).copied().collect()
}

/// Centroid, principal axes (columns, by decreasing variance) and their
/// variances.
fn principal_axes(
    points: impl Iterator<Item = ([f64; 3], f64)>,
) -> (Vector3<f64>, Matrix3<f64>, [f64; 3]) {
    let mut weight = 0.0;
    let mut sum = Vector3::zeros();
    let mut outer = Matrix3::zeros();
    for (p, w) in points {
        let v = Vector3::from(p);
        weight += w;
        sum += v * w;
        outer += v * v.transpose() * w;
    }
    let mean = sum / weight.max(f64::MIN_POSITIVE);
    let cov = outer / weight.max(f64::MIN_POSITIVE) - mean * mean.transpose();
    let eigen = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let axes = Matrix3::from_columns(&[
        eigen.eigenvectors.column(order[0]).into_owned(),
        eigen.eigenvectors.column(order[1]).into_owned(),
        eigen.eigenvectors.column(order[2]).into_owned(),
    ]);
    (mean, axes, order.map(|i| eigen.eigenvalues[i]))
}

/// Two variances this close make their axes interchangeable: the frame is
/// then only known up to a rotation about the third axis.
const DEGENERATE_RATIO: f64 = 0.6;
/// Steps of the extra rotations tried about such an axis (the 90° and 180°
/// turns are among the 24 already).
const EXTRA_TURNS_DEG: [f64; 5] = [15.0, 30.0, 45.0, 60.0, 75.0];

/// The 24 proper rotations that map the cloud's principal frame onto the
/// mesh's (any axis pairing, any signs with determinant +1), and, where two
/// variances are nearly equal (a square plate, a cylinder), turns in 15°
/// steps about the remaining axis.
fn principal_axis_hypotheses(points: &[[f64; 3]], mesh: &TriangleMesh) -> Vec<Isometry> {
    let (cloud_mean, cloud_axes, cloud_var) = principal_axes(points.iter().map(|&p| (p, 1.0)));
    let mesh_samples = (0..mesh.triangles().len()).map(|t| {
        let [a, b, c] = mesh.corners(t);
        (
            [
                (a[0] + b[0] + c[0]) / 3.0,
                (a[1] + b[1] + c[1]) / 3.0,
                (a[2] + b[2] + c[2]) / 3.0,
            ],
            mesh.triangle_area(t),
        )
    });
    let (mesh_mean, mesh_axes, mesh_var) = principal_axes(mesh_samples);
    let degenerate = |v: [f64; 3], i: usize| v[i + 1] > DEGENERATE_RATIO * v[i];
    // The axis a near-degenerate pair turns about: the third for a flat
    // pair (0, 1), the first for a round pair (1, 2).
    let mut turn_axes = Vec::new();
    if degenerate(cloud_var, 0) || degenerate(mesh_var, 0) {
        turn_axes.push(2);
    }
    if degenerate(cloud_var, 1) || degenerate(mesh_var, 1) {
        turn_axes.push(0);
    }
    let permutations = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut out = Vec::with_capacity(24 + 40 * turn_axes.len());
    for perm in permutations {
        for signs in 0..8u32 {
            let s = |i: u32| if signs >> i & 1 == 1 { -1.0 } else { 1.0 };
            let target = Matrix3::from_columns(&[
                mesh_axes.column(perm[0]) * s(0),
                mesh_axes.column(perm[1]) * s(1),
                mesh_axes.column(perm[2]) * s(2),
            ]);
            let r = target * cloud_axes.transpose();
            if r.determinant() < 0.0 {
                continue;
            }
            let base = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
            let mut rotations = vec![base];
            for &axis in &turn_axes {
                // Only where the cloud's turning axis lands on the mesh's.
                if perm[axis] != axis {
                    continue;
                }
                let about = nalgebra::Unit::new_normalize(mesh_axes.column(axis).into_owned());
                for turn in EXTRA_TURNS_DEG {
                    rotations
                        .push(UnitQuaternion::from_axis_angle(&about, turn.to_radians()) * base);
                }
            }
            for rotation in rotations {
                let t = mesh_mean - rotation * cloud_mean;
                out.push(Isometry::from_parts(Translation3::from(t), rotation));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes::{BladeSpec, turbine_blade};
    use crate::synth::{ScanConfig, scan_mesh};

    #[test]
    fn recovers_a_large_rigid_displacement_of_a_partial_scan() {
        let blade = turbine_blade(&BladeSpec::default());
        let scan = scan_mesh(
            &blade,
            &ScanConfig {
                target_points: 40_000,
                views: 8,
                isolated_rate: 0.0,
                dust_rate: 0.0,
                ..ScanConfig::default()
            },
            2,
        )
        .unwrap();
        let truth = Isometry::from_parts(
            Translation3::new(0.7, -1.3, 2.1),
            UnitQuaternion::from_euler_angles(2.0, -0.7, 1.1),
        );
        let points = in_displaced_frame(&scan.points, &truth);
        let sdf = SignedDistance::new(&blade).unwrap();
        let fit = best_fit(&points, &blade, &sdf, &FitConfig::default()).unwrap();
        let error = fit.cad_from_cloud * truth.inverse();
        assert!(
            error.rotation.angle() < 1e-3,
            "rotation off by {}",
            error.rotation.angle()
        );
        assert!(
            error.translation.vector.norm() < 1e-3,
            "translation off by {}",
            error.translation.vector.norm()
        );
        assert!(fit.converged);
        assert!(
            fit.rms < 3.0 * scan.noise_sigma,
            "rms {} vs noise {}",
            fit.rms,
            scan.noise_sigma
        );
    }

    /// Scanned points (CAD frame) seen from a displaced frame:
    /// `point_in_cloud = truth⁻¹ · point_in_cad`.
    fn in_displaced_frame(points_in_cad: &[[f32; 3]], truth: &Isometry) -> Vec<[f64; 3]> {
        let cloud_from_cad = truth.inverse();
        points_in_cad
            .iter()
            .map(|p| {
                let q = cloud_from_cad
                    * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                [q.x, q.y, q.z]
            })
            .collect()
    }

    /// A closed slab `x` by `y` by `z` (outward normals).
    fn slab(x: f64, y: f64, z: f64) -> TriangleMesh {
        crate::mesh::shapes::cuboid([0.0; 3], [x, y, z])
    }

    #[test]
    fn a_flat_slab_turned_and_shifted_in_its_plane_comes_back_from_its_edges() {
        // A flat face fixes only the slab's normal shift and tilt; its turn
        // and shifts in its plane come from the few points on its edge walls,
        // which plain point-to-plane ICP trims away once the slab is off by
        // more than the noise, so it would stay where it started.
        let plate = slab(1.0, 0.6, 0.01);
        let scan = scan_mesh(
            &plate,
            &ScanConfig {
                target_points: 30_000,
                views: 8,
                noise_sigma: Some(30e-6),
                isolated_rate: 0.0,
                dust_rate: 0.0,
                ..ScanConfig::default()
            },
            5,
        )
        .unwrap();
        let truth = Isometry::from_parts(
            Translation3::new(0.02, -0.015, 0.001),
            UnitQuaternion::from_euler_angles(0.002, -0.001, 0.05),
        );
        let points = in_displaced_frame(&scan.points, &truth);
        let sdf = SignedDistance::new(&plate).unwrap();
        let config = FitConfig {
            global: false,
            ..FitConfig::default()
        };
        let fit = best_fit(&points, &plate, &sdf, &config).unwrap();
        let error = fit.cad_from_cloud * truth.inverse();
        // Measured: 3.8e-6 rad and 1.9e-6 off (the plain steps: 1.8e-3 rad and
        // 1.2e-2 after 100 iterations, not converged).
        assert!(
            error.rotation.angle() < 2e-5,
            "rotation off by {}",
            error.rotation.angle()
        );
        assert!(
            error.translation.vector.norm() < 1e-5,
            "translation off by {}",
            error.translation.vector.norm()
        );
        assert!(fit.converged);
    }

    #[test]
    fn too_few_or_bad_points_are_refused() {
        let blade = turbine_blade(&BladeSpec::default());
        let sdf = SignedDistance::new(&blade).unwrap();
        assert_eq!(
            best_fit(&[[0.0; 3]; 3], &blade, &sdf, &FitConfig::default()).unwrap_err(),
            FitError::TooFewPoints(3)
        );
        let mut pts = vec![[0.0; 3]; 10];
        pts[4][1] = f64::NAN;
        assert_eq!(
            best_fit(&pts, &blade, &sdf, &FitConfig::default()).unwrap_err(),
            FitError::NonFinite(4)
        );
    }
}
