//! An accuracy self-test in the spirit of VDI/VDE 2634 parts 2 and 3:
//! simulated artefacts scanned through the synthetic scanner with known
//! noise, and the standard's acceptance figures computed from the points.
//!
//! | figure | artefact | definition here |
//! | --- | --- | --- |
//! | probing error form `P_F` | sphere | range of the radial residuals from the least-squares sphere, after the 0.3 % of points with the largest residuals are dropped and the sphere refitted |
//! | probing error size `P_S` | sphere | fitted minus calibrated diameter (same trimmed fit) |
//! | sphere-spacing error `SD` | ball bar | distance of the two fitted centres minus the calibrated distance |
//! | flatness error `F` | plane | range of the residuals from the least-squares plane, trimmed as `P_F` |
//!
//! The standard's 0.3 % exclusion is why a sanity check exists: for
//! Gaussian residuals of σ, dropping the 0.3 % largest leaves a range of
//! `2 Φ⁻¹(1 − 0.003/2) σ ≈ 5.94 σ` ([`gaussian_trimmed_range`]), so a
//! scanner chain whose only error is that noise must report `P_F ≈ F ≈
//! 5.9 σ`, and `P_S`, `SD` near zero. Anything else (a biased fit, a wrong
//! sign, faceting of the artefact meshes, lost precision in `f32`) shows as
//! a departure from those numbers.
//!
//! What is simulated is the measurement chain after the scanner
//! ([`synth::scan_mesh`]: ray casting, range noise growing with incidence,
//! dropouts, optionally outliers and the automatic SOR of
//! [`denoise`](crate::denoise)); the standard's positions in the measuring
//! volume are imitated by turning the artefacts (the ball bar along the
//! three axes and the four space diagonals, as part 3 asks), which changes
//! the incidence pattern but not the scanner, so the positions agree with
//! each other by construction.
//!
//! ```
//! use mobiscan_algorithms::inspect::artefacts::{fit_sphere, gaussian_trimmed_range};
//! // Points on a sphere of radius 2 about (1, 2, 3).
//! let points: Vec<[f64; 3]> = mobiscan_algorithms::synth::fibonacci_sphere(500)
//!     .iter()
//!     .map(|u| [1.0 + 2.0 * u[0], 2.0 + 2.0 * u[1], 3.0 + 2.0 * u[2]])
//!     .collect();
//! let sphere = fit_sphere(&points)?;
//! assert!((sphere.radius - 2.0).abs() < 1e-9);
//! assert!((gaussian_trimmed_range(0.003) - 5.94).abs() < 0.01);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::{Matrix4, Vector4};
use serde::Serialize;

use crate::denoise::{AutoSorConfig, SorError, auto_parameters};
use crate::mesh::TriangleMesh;
use crate::mesh::shapes::{grid_plane, icosphere, merged};
use crate::synth::{ScanConfig, scan_mesh};

/// A fit could not be made, or the test could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ArtefactError {
    /// Too few points for the shape.
    #[error("{shape} fit needs at least {needed} points, got {got}")]
    TooFewPoints {
        /// Sphere or plane.
        shape: &'static str,
        /// Minimum.
        needed: usize,
        /// Given.
        got: usize,
    },
    /// The points do not determine the shape (all on a plane for a sphere,
    /// on a line for a plane) or are not finite.
    #[error("{0} fit is degenerate (points coplanar, collinear or not finite)")]
    Degenerate(&'static str),
    /// A setting is out of range.
    #[error("{name} = {value} is out of range ({expected})")]
    BadParameter {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        expected: &'static str,
    },
    /// A simulated scan failed.
    #[error("scanning {artefact}: {message}")]
    Scan {
        /// Which artefact.
        artefact: &'static str,
        /// What went wrong.
        message: String,
    },
    /// Outlier removal failed.
    #[error("outlier removal: {0}")]
    Denoise(#[from] SorError),
}

/// A least-squares sphere.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SphereFit {
    /// Centre.
    pub center: [f64; 3],
    /// Radius.
    pub radius: f64,
    /// RMS of the radial residuals.
    pub rms: f64,
    /// Points used.
    pub points: usize,
}

impl SphereFit {
    /// Signed radial residual of `p` (positive outside).
    pub fn residual(&self, p: [f64; 3]) -> f64 {
        dist(p, self.center) - self.radius
    }
}

/// A least-squares plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlaneFit {
    /// A point on it (the centroid).
    pub point: [f64; 3],
    /// Unit normal.
    pub normal: [f64; 3],
    /// RMS of the residuals.
    pub rms: f64,
    /// Points used.
    pub points: usize,
}

impl PlaneFit {
    /// Signed distance of `p` along the normal.
    pub fn residual(&self, p: [f64; 3]) -> f64 {
        (0..3)
            .map(|k| (p[k] - self.point[k]) * self.normal[k])
            .sum()
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

fn mean(points: &[[f64; 3]]) -> [f64; 3] {
    #[allow(clippy::cast_precision_loss)]
    let n = points.len() as f64;
    let mut m = [0.0; 3];
    for p in points {
        for k in 0..3 {
            m[k] += p[k] / n;
        }
    }
    m
}

/// The geometric least-squares sphere (minimising the sum of squared radial
/// residuals): an algebraic fit to start, then Gauss–Newton on centred
/// coordinates.
///
/// # Errors
/// Fewer than four points, or points that fix no sphere.
pub fn fit_sphere(points: &[[f64; 3]]) -> Result<SphereFit, ArtefactError> {
    if points.len() < 4 {
        return Err(ArtefactError::TooFewPoints {
            shape: "sphere",
            needed: 4,
            got: points.len(),
        });
    }
    if points.iter().flatten().any(|c| !c.is_finite()) {
        return Err(ArtefactError::Degenerate("sphere"));
    }
    // Centred, so that the normal equations are well conditioned whatever
    // the artefact's position.
    let m = mean(points);
    let local: Vec<[f64; 3]> = points
        .iter()
        .map(|p| [p[0] - m[0], p[1] - m[1], p[2] - m[2]])
        .collect();
    // Algebraic: |p|² = 2 c·p + (r² − |c|²), linear in (c, k).
    let mut ata = Matrix4::<f64>::zeros();
    let mut atb = Vector4::<f64>::zeros();
    for p in &local {
        let row = Vector4::new(2.0 * p[0], 2.0 * p[1], 2.0 * p[2], 1.0);
        ata += row * row.transpose();
        atb += row * (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
    }
    let x = ata
        .cholesky()
        .map(|c| c.solve(&atb))
        .ok_or(ArtefactError::Degenerate("sphere"))?;
    let mut c = [x[0], x[1], x[2]];
    let mut r = (x[3] + c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
        .max(0.0)
        .sqrt();
    // Geometric: Gauss–Newton on r_i = |p_i − c| − r.
    for _ in 0..100 {
        let mut jtj = Matrix4::<f64>::zeros();
        let mut jtr = Vector4::<f64>::zeros();
        for p in &local {
            let d = dist(*p, c);
            if d == 0.0 {
                continue;
            }
            let j = Vector4::new(
                -(p[0] - c[0]) / d,
                -(p[1] - c[1]) / d,
                -(p[2] - c[2]) / d,
                -1.0,
            );
            let res = d - r;
            jtj += j * j.transpose();
            jtr += j * res;
        }
        let Some(step) = jtj.cholesky().map(|ch| ch.solve(&(-jtr))) else {
            return Err(ArtefactError::Degenerate("sphere"));
        };
        for k in 0..3 {
            c[k] += step[k];
        }
        r += step[3];
        if step.norm() <= 1e-15 * r.max(1e-300) {
            break;
        }
    }
    if !(r.is_finite() && r > 0.0) {
        return Err(ArtefactError::Degenerate("sphere"));
    }
    let center = [c[0] + m[0], c[1] + m[1], c[2] + m[2]];
    #[allow(clippy::cast_precision_loss)]
    let rms =
        (local.iter().map(|p| (dist(*p, c) - r).powi(2)).sum::<f64>() / local.len() as f64).sqrt();
    Ok(SphereFit {
        center,
        radius: r,
        rms,
        points: points.len(),
    })
}

/// The least-squares plane: through the centroid, normal along the
/// covariance's smallest eigenvector.
///
/// # Errors
/// Fewer than three points, or collinear points.
pub fn fit_plane(points: &[[f64; 3]]) -> Result<PlaneFit, ArtefactError> {
    if points.len() < 3 {
        return Err(ArtefactError::TooFewPoints {
            shape: "plane",
            needed: 3,
            got: points.len(),
        });
    }
    if points.iter().flatten().any(|c| !c.is_finite()) {
        return Err(ArtefactError::Degenerate("plane"));
    }
    let m = mean(points);
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = nalgebra::Vector3::new(p[0] - m[0], p[1] - m[1], p[2] - m[2]);
        cov += d * d.transpose();
    }
    let eigen = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eigen.eigenvalues[a].total_cmp(&eigen.eigenvalues[b]));
    if eigen.eigenvalues[order[1]] <= 1e-18 * eigen.eigenvalues[order[2]].abs() {
        return Err(ArtefactError::Degenerate("plane"));
    }
    let v = eigen.eigenvectors.column(order[0]);
    let norm = v.norm();
    let normal = [v[0] / norm, v[1] / norm, v[2] / norm];
    let mut fit = PlaneFit {
        point: m,
        normal,
        rms: 0.0,
        points: points.len(),
    };
    #[allow(clippy::cast_precision_loss)]
    let rms =
        (points.iter().map(|p| fit.residual(*p).powi(2)).sum::<f64>() / points.len() as f64).sqrt();
    fit.rms = rms;
    Ok(fit)
}

/// A fit after dropping the points with the largest residuals, and the
/// range of the residuals of the points kept.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Trimmed<F> {
    /// The refit on the kept points.
    pub fit: F,
    /// Largest minus smallest residual of the kept points (the form error).
    pub range: f64,
    /// Points dropped.
    pub dropped: usize,
}

fn drop_count(n: usize, share: f64) -> usize {
    #[allow(
        clippy::cast_precision_loss,
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss
    )]
    let k = (share * n as f64).round() as usize;
    k.min(n.saturating_sub(4))
}

fn check_share(share: f64) -> Result<(), ArtefactError> {
    if (0.0..0.5).contains(&share) {
        Ok(())
    } else {
        Err(ArtefactError::BadParameter {
            name: "trim share",
            value: share,
            expected: "in [0, 0.5)",
        })
    }
}

fn keep_smallest(points: &[[f64; 3]], residuals: &[f64], drop: usize) -> Vec<[f64; 3]> {
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| residuals[a].abs().total_cmp(&residuals[b].abs()));
    order.truncate(points.len() - drop);
    order.sort_unstable();
    order.iter().map(|&i| points[i]).collect()
}

fn range(values: impl Iterator<Item = f64>) -> f64 {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    hi - lo
}

/// Fits a sphere, drops the `share` of points with the largest |residual|,
/// refits, and measures the range of the kept points' residuals (`P_F`).
///
/// # Errors
/// As [`fit_sphere`]; a share outside `[0, 0.5)`.
pub fn trimmed_sphere(
    points: &[[f64; 3]],
    share: f64,
) -> Result<Trimmed<SphereFit>, ArtefactError> {
    check_share(share)?;
    let first = fit_sphere(points)?;
    let residuals: Vec<f64> = points.iter().map(|p| first.residual(*p)).collect();
    let drop = drop_count(points.len(), share);
    let kept = keep_smallest(points, &residuals, drop);
    let fit = fit_sphere(&kept)?;
    Ok(Trimmed {
        fit,
        range: range(kept.iter().map(|p| fit.residual(*p))),
        dropped: drop,
    })
}

/// As [`trimmed_sphere`] for a plane (`F`).
///
/// # Errors
/// As [`fit_plane`]; a share outside `[0, 0.5)`.
pub fn trimmed_plane(points: &[[f64; 3]], share: f64) -> Result<Trimmed<PlaneFit>, ArtefactError> {
    check_share(share)?;
    let first = fit_plane(points)?;
    let residuals: Vec<f64> = points.iter().map(|p| first.residual(*p)).collect();
    let drop = drop_count(points.len(), share);
    let kept = keep_smallest(points, &residuals, drop);
    let fit = fit_plane(&kept)?;
    Ok(Trimmed {
        fit,
        range: range(kept.iter().map(|p| fit.residual(*p))),
        dropped: drop,
    })
}

/// The complementary error function (W. J. Cody's rational approximations
/// are overkill here: Numerical Recipes' `erfcc`, relative error < 1.2e-7).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 { r } else { 2.0 - r }
}

/// The expected range, in σ, of Gaussian residuals after the `share` with
/// the largest magnitude are dropped: `2 Φ⁻¹(1 − share/2)` (5.94 for the
/// standard's 0.3 %). Exact in the limit of many points.
pub fn gaussian_trimmed_range(share: f64) -> f64 {
    if share <= 0.0 || share >= 1.0 {
        return f64::INFINITY;
    }
    // Two-sided tail: P(|Z| > z) = erfc(z / √2) = share; bisect.
    let (mut lo, mut hi) = (0.0f64, 40.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if erfc(mid / std::f64::consts::SQRT_2) > share {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo + hi
}

/// The simulated artefacts and the scanner.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AccuracyConfig {
    /// Range noise σ of the simulated scanner (m).
    pub noise_sigma: f64,
    /// Diameter of the probing sphere and of the ball bar's spheres (m).
    pub sphere_diameter: f64,
    /// Calibrated distance of the ball bar's centres (m).
    pub ball_bar_length: f64,
    /// Side of the square flatness plate (m).
    pub plane_size: f64,
    /// About how many surface points per scan of one artefact.
    pub points: usize,
    /// Positions of the probing sphere (turns of the artefact).
    pub sphere_positions: usize,
    /// Share of points dropped before the form figures (the standard's 0.3 %).
    pub trim_share: f64,
    /// Add the scanner's outliers (air, near, far, dust) and remove them
    /// with the automatic SOR, as the pipeline does.
    pub outliers: bool,
    /// Seed of every scan.
    pub seed: u64,
}

impl Default for AccuracyConfig {
    fn default() -> Self {
        Self {
            noise_sigma: 10e-6,
            sphere_diameter: 0.025,
            ball_bar_length: 0.3,
            plane_size: 0.2,
            points: 40_000,
            sphere_positions: 3,
            trim_share: 0.003,
            outliers: false,
            seed: 1,
        }
    }
}

/// One measurement of one artefact in one position.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArtefactFigure {
    /// Which artefact and position.
    pub label: String,
    /// The figure (mm).
    pub value_mm: f64,
    /// Points used (after outlier removal and trimming).
    pub points: usize,
}

/// The self-test's figures, in millimetres.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AccuracyReport {
    /// The settings.
    pub config: AccuracyConfig,
    /// The simulated noise σ (mm).
    pub noise_sigma_mm: f64,
    /// What `P_F` and `F` should be for that noise alone (mm).
    pub expected_form_mm: f64,
    /// `P_F` per sphere position.
    pub probing_form: Vec<ArtefactFigure>,
    /// `P_S` per sphere position.
    pub probing_size: Vec<ArtefactFigure>,
    /// `SD` per ball-bar position.
    pub sphere_spacing: Vec<ArtefactFigure>,
    /// `F` per plane position.
    pub flatness: Vec<ArtefactFigure>,
    /// Outliers removed by SOR, over all scans.
    pub outliers_removed: usize,
    /// Outliers injected, over all scans.
    pub outliers_injected: usize,
}

impl AccuracyReport {
    /// The largest magnitude of a list of figures (the standard reports the
    /// worst position).
    pub fn worst(figures: &[ArtefactFigure]) -> f64 {
        figures.iter().map(|f| f.value_mm.abs()).fold(0.0, f64::max)
    }
}

/// A rotation taking +z to `dir` (unit), as a 3×3 row-major matrix.
fn rotation_to(dir: [f64; 3]) -> [[f64; 3]; 3] {
    let z = dir;
    let helper = if z[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let x = {
        let c = [
            helper[1] * z[2] - helper[2] * z[1],
            helper[2] * z[0] - helper[0] * z[2],
            helper[0] * z[1] - helper[1] * z[0],
        ];
        let n = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        c.map(|v| v / n)
    };
    let y = [
        z[1] * x[2] - z[2] * x[1],
        z[2] * x[0] - z[0] * x[2],
        z[0] * x[1] - z[1] * x[0],
    ];
    // Columns x, y, z.
    [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
}

fn rotate(mesh: &mut TriangleMesh, r: [[f64; 3]; 3]) {
    mesh.map_vertices(|v| [0, 1, 2].map(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2]));
}

fn normalized(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|c| c / n)
}

/// The seven ball-bar directions of VDI/VDE 2634 part 3: the three axes
/// and the four space diagonals.
pub fn ball_bar_directions() -> Vec<[f64; 3]> {
    vec![
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        normalized([1.0, 1.0, 1.0]),
        normalized([1.0, -1.0, 1.0]),
        normalized([-1.0, 1.0, 1.0]),
        normalized([-1.0, -1.0, 1.0]),
    ]
}

struct Chain<'a> {
    config: &'a AccuracyConfig,
    removed: usize,
    injected: usize,
}

impl Chain<'_> {
    /// Scans `mesh` and returns the points kept (in f64).
    fn scan(
        &mut self,
        mesh: &TriangleMesh,
        artefact: &'static str,
        seed: u64,
    ) -> Result<Vec<[f64; 3]>, ArtefactError> {
        let (isolated, dust) = if self.config.outliers {
            (0.01, 0.01)
        } else {
            (0.0, 0.0)
        };
        let scan = scan_mesh(
            mesh,
            &ScanConfig {
                target_points: self.config.points,
                noise_sigma: Some(self.config.noise_sigma),
                isolated_rate: isolated,
                dust_rate: dust,
                ..ScanConfig::default()
            },
            seed,
        )
        .map_err(|e| ArtefactError::Scan {
            artefact,
            message: e.to_string(),
        })?;
        self.injected += scan.labels.iter().filter(|l| l.is_outlier()).count();
        let kept: Vec<[f32; 3]> = if self.config.outliers {
            let (_, outcome) = auto_parameters(&scan.points, &AutoSorConfig::default(), &|_| {})?;
            self.removed += scan.points.len() - outcome.kept.len();
            outcome
                .kept
                .iter()
                .map(|&i| scan.points[i as usize])
                .collect()
        } else {
            scan.points
        };
        Ok(kept.iter().map(|p| p.map(f64::from)).collect())
    }
}

/// Level of the icosphere subdivision for the artefact spheres: faceting
/// within 10⁻⁵ of the radius (0.1 µm on a 25 mm sphere).
const SPHERE_LEVEL: u32 = 7;

/// Runs the whole self-test.
///
/// # Errors
/// Settings out of range, or a scan or fit that fails.
pub fn run_accuracy_test(config: &AccuracyConfig) -> Result<AccuracyReport, ArtefactError> {
    for (name, value) in [
        ("noise_sigma", config.noise_sigma),
        ("sphere_diameter", config.sphere_diameter),
        ("ball_bar_length", config.ball_bar_length),
        ("plane_size", config.plane_size),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(ArtefactError::BadParameter {
                name,
                value,
                expected: "positive",
            });
        }
    }
    if config.ball_bar_length <= config.sphere_diameter {
        return Err(ArtefactError::BadParameter {
            name: "ball_bar_length",
            value: config.ball_bar_length,
            expected: "longer than the sphere diameter",
        });
    }
    check_share(config.trim_share)?;
    let mm = 1000.0;
    let radius = 0.5 * config.sphere_diameter;
    let mut chain = Chain {
        config,
        removed: 0,
        injected: 0,
    };
    let mut probing_form = Vec::new();
    let mut probing_size = Vec::new();
    let directions = ball_bar_directions();
    for position in 0..config.sphere_positions.max(1) {
        let mut sphere = icosphere([0.0; 3], radius, SPHERE_LEVEL);
        rotate(
            &mut sphere,
            rotation_to(directions[position % directions.len()]),
        );
        let points = chain.scan(&sphere, "sphere", config.seed.wrapping_add(position as u64))?;
        let t = trimmed_sphere(&points, config.trim_share)?;
        let label = format!("sphere, position {}", position + 1);
        let used = t.fit.points;
        probing_form.push(ArtefactFigure {
            label: label.clone(),
            value_mm: t.range * mm,
            points: used,
        });
        probing_size.push(ArtefactFigure {
            label,
            value_mm: (2.0 * t.fit.radius - config.sphere_diameter) * mm,
            points: used,
        });
    }
    let mut sphere_spacing = Vec::new();
    for (position, dir) in directions.iter().enumerate() {
        let half = 0.5 * config.ball_bar_length;
        let ends = [dir.map(|c| -half * c), dir.map(|c| half * c)];
        let bar = merged(&[
            icosphere(ends[0], radius, SPHERE_LEVEL),
            icosphere(ends[1], radius, SPHERE_LEVEL),
        ]);
        let points = chain.scan(
            &bar,
            "ball bar",
            config.seed.wrapping_add(100 + position as u64),
        )?;
        // Each point belongs to the sphere whose nominal centre is nearer
        // (the operator knows the nominal geometry).
        let (a, b): (Vec<[f64; 3]>, Vec<[f64; 3]>) = points
            .iter()
            .partition(|p| dist(**p, ends[0]) < dist(**p, ends[1]));
        let fa = trimmed_sphere(&a, config.trim_share)?;
        let fb = trimmed_sphere(&b, config.trim_share)?;
        sphere_spacing.push(ArtefactFigure {
            label: format!(
                "ball bar along ({:+.2}, {:+.2}, {:+.2})",
                dir[0], dir[1], dir[2]
            ),
            value_mm: (dist(fa.fit.center, fb.fit.center) - config.ball_bar_length) * mm,
            points: fa.fit.points + fb.fit.points,
        });
    }
    let mut flatness = Vec::new();
    for (position, dir) in [
        [0.0, 0.0, 1.0],
        normalized([1.0, 0.0, 1.0]),
        normalized([1.0, 1.0, 1.0]),
    ]
    .iter()
    .enumerate()
    {
        let mut plate = grid_plane(config.plane_size, config.plane_size, 100, 100);
        rotate(&mut plate, rotation_to(*dir));
        let points = chain.scan(
            &plate,
            "plane",
            config.seed.wrapping_add(200 + position as u64),
        )?;
        let t = trimmed_plane(&points, config.trim_share)?;
        flatness.push(ArtefactFigure {
            label: format!(
                "plane, normal ({:+.2}, {:+.2}, {:+.2})",
                dir[0], dir[1], dir[2]
            ),
            value_mm: t.range * mm,
            points: t.fit.points,
        });
    }
    Ok(AccuracyReport {
        config: config.clone(),
        noise_sigma_mm: config.noise_sigma * mm,
        expected_form_mm: gaussian_trimmed_range(config.trim_share) * config.noise_sigma * mm,
        probing_form,
        probing_size,
        sphere_spacing,
        flatness,
        outliers_removed: chain.removed,
        outliers_injected: chain.injected,
    })
}
