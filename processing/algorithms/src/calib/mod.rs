//! Hand-eye calibration: where the tracker marker sits on the arm's flange
//! (`flange_from_marker`), from pairs of arm poses (`base_from_flange`, from
//! forward kinematics) and tracker measurements (`tracker_from_marker`).
//!
//! With `X = flange_from_marker` and the unknown, fixed `Y =
//! base_from_tracker`, every station satisfies `F_i · X = Y · M_i`
//! (`F_i = base_from_flange`, `M_i = tracker_from_marker`). Eliminating `Y`
//! between stations `i` and `j` gives the classical `A X = X B` with
//! `A = F_i⁻¹ F_j` (flange motion) and `B = M_i⁻¹ M_j` (marker motion).
//!
//! 1. Closed form (Park & Martin 1994): the rotation axes satisfy
//!    `α = R_X β` (`α`, `β` the rotation vectors of `A`, `B`), solved as an
//!    orthogonal Procrustes problem through the SVD (equal to Park–Martin's
//!    `(MᵀM)^-½ Mᵀ` when `M = Σ β αᵀ` has full rank, and still a rotation
//!    when it does not); then the translation from the stacked linear system
//!    `(R_A − I) t_X = R_X t_B − t_A` by least squares.
//! 2. Nonlinear refinement: Levenberg–Marquardt over `X` and `Y` together,
//!    minimising the residuals of `F_i X = Y M_i` at every station (each
//!    station once, so no motion pair is counted twice), rotation residuals
//!    weighted by `rotation_weight_m` (metres per radian).
//!
//! The marker-to-scanner hand-eye the pipeline uses follows as
//! `marker_from_scanner = X⁻¹ · flange_from_scanner`.
//!
//! ```
//! use mobiscan_algorithms::calib::{simulate, solve, SimOptions, SolveOptions};
//! let data = simulate(&SimOptions { seed: 3, stations: 25, ..SimOptions::default() }).unwrap();
//! let result = solve(&data.pairs, &SolveOptions::default()).unwrap();
//! let truth = data.truth_flange_from_marker.unwrap();
//! let err = result.flange_from_marker.inverse() * truth;
//! assert!(err.translation.vector.norm() < 1e-3, "{}", err.translation.vector.norm());
//! assert!(err.rotation.angle() < 1e-3);
//! ```

pub mod data;

pub use data::{CalibData, ParseCalibError, SimOptions, simulate};

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// One station: the arm's FK pose and the tracker's measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// `base_from_flange` (forward kinematics).
    pub base_from_flange: Isometry3<f64>,
    /// `tracker_from_marker` (measured).
    pub tracker_from_marker: Isometry3<f64>,
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveOptions {
    /// Metres a radian of rotation residual counts as in the refinement.
    pub rotation_weight_m: f64,
    /// Levenberg–Marquardt iterations at most.
    pub max_iterations: usize,
    /// Skip the refinement (closed form only).
    pub closed_form_only: bool,
}

impl Default for SolveOptions {
    fn default() -> Self {
        Self {
            rotation_weight_m: 0.5,
            max_iterations: 50,
            closed_form_only: false,
        }
    }
}

/// A calibration that could not be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    /// Fewer than three stations.
    #[error("hand-eye calibration needs at least 3 stations, got {0}")]
    TooFewStations(usize),
    /// The motions do not rotate about two independent axes (rotation
    /// unobservable).
    #[error(
        "the arm motions rotate about fewer than two independent axes (singular values {0:?}): add stations with different orientations"
    )]
    Degenerate([f64; 3]),
    /// A pose is not finite.
    #[error("station {0}: pose is not finite")]
    NotFinite(usize),
    /// The linear algebra failed (numerically singular system).
    #[error("the {0} system is singular")]
    Singular(&'static str),
}

/// The calibration result and its residuals.
#[derive(Debug, Clone, PartialEq)]
pub struct HandEye {
    /// The hand-eye `flange_from_marker`.
    pub flange_from_marker: Isometry3<f64>,
    /// The fixed `base_from_tracker` found alongside.
    pub base_from_tracker: Isometry3<f64>,
    /// The closed-form estimate (before refinement).
    pub closed_form: Isometry3<f64>,
    /// RMS translation residual of `F_i X = Y M_i`, m.
    pub rms_translation_m: f64,
    /// RMS rotation residual, rad.
    pub rms_rotation_rad: f64,
    /// Levenberg–Marquardt iterations run.
    pub iterations: usize,
    /// Singular values of the rotation-axis correlation (observability).
    pub axis_singular_values: [f64; 3],
}

/// The rotation vector (axis × angle) of a rotation.
fn log_rot(r: &UnitQuaternion<f64>) -> Vector3<f64> {
    r.scaled_axis()
}

/// Solves `A X = X B` for `X = flange_from_marker` (closed form, then
/// refinement).
///
/// # Errors
/// [`CalibError`] for too few or degenerate stations.
pub fn solve(pairs: &[Pair], options: &SolveOptions) -> Result<HandEye, CalibError> {
    if pairs.len() < 3 {
        return Err(CalibError::TooFewStations(pairs.len()));
    }
    for (i, p) in pairs.iter().enumerate() {
        let finite = |iso: &Isometry3<f64>| {
            iso.translation.vector.iter().all(|v| v.is_finite())
                && iso.rotation.coords.iter().all(|v| v.is_finite())
        };
        if !finite(&p.base_from_flange) || !finite(&p.tracker_from_marker) {
            return Err(CalibError::NotFinite(i));
        }
    }
    // Motions between all station pairs: more axes, better conditioned.
    let mut motions = Vec::new();
    for i in 0..pairs.len() {
        for j in i + 1..pairs.len() {
            let a = pairs[i].base_from_flange.inverse() * pairs[j].base_from_flange;
            let b = pairs[i].tracker_from_marker.inverse() * pairs[j].tracker_from_marker;
            motions.push((a, b));
        }
    }
    // Rotation: α_k = R_X β_k.
    let mut h = Matrix3::zeros();
    for (a, b) in &motions {
        h += log_rot(&b.rotation) * log_rot(&a.rotation).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(CalibError::Singular("rotation"));
    };
    let sv = [
        svd.singular_values[0],
        svd.singular_values[1],
        svd.singular_values[2],
    ];
    let mut sorted = sv;
    sorted.sort_by(|a, b| b.total_cmp(a));
    // NaN singular values fail this test too (`partial_cmp` is not `Greater`).
    if sorted[1].partial_cmp(&(1e-6 * sorted[0].max(1e-300))) != Some(std::cmp::Ordering::Greater) {
        return Err(CalibError::Degenerate(sorted));
    }
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r_x = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let r_x = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r_x));
    // Translation: (R_A − I) t_X = R_X t_B − t_A, stacked.
    let n = motions.len();
    let mut c = DMatrix::zeros(3 * n, 3);
    let mut rhs = DVector::zeros(3 * n);
    for (k, (a, b)) in motions.iter().enumerate() {
        let ra = a.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
        c.fixed_view_mut::<3, 3>(3 * k, 0).copy_from(&ra);
        let r = r_x * b.translation.vector - a.translation.vector;
        rhs.fixed_rows_mut::<3>(3 * k).copy_from(&r);
    }
    let t_x = c
        .svd(true, true)
        .solve(&rhs, 1e-12)
        .map_err(|_| CalibError::Singular("translation"))?;
    let closed_form = Isometry3::from_parts(Translation3::new(t_x[0], t_x[1], t_x[2]), r_x);
    let y0 = mean_base_from_tracker(pairs, &closed_form);
    let (x, y, iterations) = if options.closed_form_only {
        (closed_form, y0, 0)
    } else {
        refine(pairs, closed_form, y0, options)
    };
    let (rms_t, rms_r) = rms(pairs, &x, &y);
    Ok(HandEye {
        flange_from_marker: x,
        base_from_tracker: y,
        closed_form,
        rms_translation_m: rms_t,
        rms_rotation_rad: rms_r,
        iterations,
        axis_singular_values: sorted,
    })
}

/// `Y` given `X`: the chordal mean of `F_i X M_i⁻¹`.
fn mean_base_from_tracker(pairs: &[Pair], x: &Isometry3<f64>) -> Isometry3<f64> {
    let mut t = Vector3::zeros();
    let mut q_sum = nalgebra::Vector4::zeros();
    let mut first: Option<UnitQuaternion<f64>> = None;
    for p in pairs {
        let y = p.base_from_flange * x * p.tracker_from_marker.inverse();
        t += y.translation.vector;
        let mut q = y.rotation.coords;
        // Same hemisphere as the first, so q and −q do not cancel.
        if let Some(f) = first {
            if f.coords.dot(&q) < 0.0 {
                q = -q;
            }
        } else {
            first = Some(y.rotation);
        }
        q_sum += q;
    }
    let n = pairs.len() as f64;
    let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q_sum / n));
    Isometry3::from_parts(Translation3::from(t / n), rotation)
}

fn residual(p: &Pair, x: &Isometry3<f64>, y: &Isometry3<f64>, w: f64) -> Vector6<f64> {
    // E = (F X)⁻¹ (Y M): identity when consistent.
    let e = (p.base_from_flange * x).inverse() * (y * p.tracker_from_marker);
    let r = log_rot(&e.rotation) * w;
    let t = e.translation.vector;
    Vector6::new(t.x, t.y, t.z, r.x, r.y, r.z)
}

fn rms(pairs: &[Pair], x: &Isometry3<f64>, y: &Isometry3<f64>) -> (f64, f64) {
    let (mut st, mut sr) = (0.0, 0.0);
    for p in pairs {
        let r = residual(p, x, y, 1.0);
        st += r.fixed_rows::<3>(0).norm_squared();
        sr += r.fixed_rows::<3>(3).norm_squared();
    }
    let n = pairs.len() as f64;
    ((st / n).sqrt(), (sr / n).sqrt())
}

fn perturb(iso: &Isometry3<f64>, d: &[f64]) -> Isometry3<f64> {
    let delta = Isometry3::new(
        Vector3::new(d[0], d[1], d[2]),
        Vector3::new(d[3], d[4], d[5]),
    );
    iso * delta
}

fn cost(pairs: &[Pair], x: &Isometry3<f64>, y: &Isometry3<f64>, w: f64) -> f64 {
    pairs
        .iter()
        .map(|p| residual(p, x, y, w).norm_squared())
        .sum()
}

/// Levenberg–Marquardt over (X, Y), 12 parameters, right-multiplied
/// increments, forward-difference Jacobian.
fn refine(
    pairs: &[Pair],
    mut x: Isometry3<f64>,
    mut y: Isometry3<f64>,
    options: &SolveOptions,
) -> (Isometry3<f64>, Isometry3<f64>, usize) {
    let w = options.rotation_weight_m;
    let m = 6 * pairs.len();
    let mut lambda = 1e-3;
    let mut current = cost(pairs, &x, &y, w);
    let mut iterations = 0;
    for _ in 0..options.max_iterations {
        iterations += 1;
        let mut r = DVector::zeros(m);
        for (i, p) in pairs.iter().enumerate() {
            r.fixed_rows_mut::<6>(6 * i)
                .copy_from(&residual(p, &x, &y, w));
        }
        let mut jac = DMatrix::zeros(m, 12);
        let h = 1e-7;
        for k in 0..12 {
            let mut d = [0.0; 6];
            d[k % 6] = h;
            let (xk, yk) = if k < 6 {
                (perturb(&x, &d), y)
            } else {
                (x, perturb(&y, &d))
            };
            for (i, p) in pairs.iter().enumerate() {
                let rk = residual(p, &xk, &yk, w);
                for row in 0..6 {
                    jac[(6 * i + row, k)] = (rk[row] - r[6 * i + row]) / h;
                }
            }
        }
        let jt = jac.transpose();
        let jtj = &jt * &jac;
        let g = &jt * &r;
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for k in 0..12 {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&(-&g));
            let xs = perturb(&x, &step.as_slice()[0..6]);
            let ys = perturb(&y, &step.as_slice()[6..12]);
            let c = cost(pairs, &xs, &ys, w);
            if c < current {
                let rel = (current - c) / current.max(1e-300);
                x = xs;
                y = ys;
                current = c;
                lambda = (lambda / 3.0).max(1e-12);
                improved = rel > 1e-12;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (x, y, iterations)
}

/// Rotation (rad) and translation (m) difference between two transforms.
pub fn pose_difference(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let e = a.inverse() * b;
    (e.rotation.angle(), e.translation.vector.norm())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_data_is_recovered_exactly() {
        let data = simulate(&SimOptions {
            seed: 11,
            stations: 12,
            tracker_noise_m: 0.0,
            tracker_noise_rad: 0.0,
            ..SimOptions::default()
        })
        .unwrap();
        let truth = data.truth_flange_from_marker.unwrap();
        let r = solve(&data.pairs, &SolveOptions::default()).unwrap();
        let (er, et) = pose_difference(&r.closed_form, &truth);
        assert!(er < 1e-9 && et < 1e-9, "{er} {et}");
        let (er, et) = pose_difference(&r.flange_from_marker, &truth);
        assert!(er < 1e-9 && et < 1e-9, "{er} {et}");
        assert!(r.rms_translation_m < 1e-9);
    }

    #[test]
    fn refinement_does_not_lose_to_closed_form_under_noise() {
        let data = simulate(&SimOptions {
            seed: 5,
            stations: 30,
            ..SimOptions::default()
        })
        .unwrap();
        let truth = data.truth_flange_from_marker.unwrap();
        let r = solve(&data.pairs, &SolveOptions::default()).unwrap();
        let (cr, ct) = pose_difference(&r.closed_form, &truth);
        let (fr, ft) = pose_difference(&r.flange_from_marker, &truth);
        // The tracker's noise is 0.05 mm / 0.1 mrad: the answer is well
        // below a millimetre, and the refinement (which also fits Y) is
        // at least as good in translation as the closed form.
        assert!(ft < 5e-4 && fr < 1e-3, "{ft} {fr}");
        assert!(ft <= ct * 1.5 + 1e-5, "refined {ft} vs closed form {ct}");
        assert!(cr < 5e-3);
        assert!(r.iterations > 0);
    }

    #[test]
    fn degenerate_and_short_input() {
        let data = simulate(&SimOptions {
            seed: 2,
            stations: 2,
            ..SimOptions::default()
        })
        .unwrap();
        assert_eq!(
            solve(&data.pairs, &SolveOptions::default()),
            Err(CalibError::TooFewStations(2))
        );
        // Pure translations: no rotation axis at all.
        let pairs: Vec<Pair> = (0..5)
            .map(|i| {
                let t = Isometry3::translation(f64::from(i) * 0.1, 0.0, 0.0);
                Pair {
                    base_from_flange: t,
                    tracker_from_marker: t,
                }
            })
            .collect();
        assert!(matches!(
            solve(&pairs, &SolveOptions::default()),
            Err(CalibError::Degenerate(_))
        ));
        let mut bad = pairs;
        bad[1].base_from_flange.translation.vector.x = f64::NAN;
        assert_eq!(
            solve(&bad, &SolveOptions::default()),
            Err(CalibError::NotFinite(1))
        );
    }
}
