//! Comparing a measured part with its design model: best fit, signed
//! deviations, coverage, statistics and the inspection report.
//!
//! ```no_run
//! use mobiscan_algorithms::inspect::{inspect, InspectConfig};
//! use mobiscan_algorithms::io::{read_cloud, ReadOptions};
//! use mobiscan_algorithms::mesh::TriangleMesh;
//! let cloud = read_cloud("scan.ply", &ReadOptions::default())?.cloud;
//! let design = TriangleMesh::read("part.stl")?;
//! let result = inspect(&cloud, &design, &InspectConfig::with_tolerance_mm(0.5))?;
//! println!("pass: {}, coverage {:.1} %", result.report.pass, 100.0 * result.report.coverage_fraction);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod analysis;
pub mod artefacts;
pub mod distance;
pub mod fit;
pub mod render;
pub mod report;

use std::collections::HashMap;
use std::time::Instant;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::Serialize;

use crate::cloud::PointCloud;
use crate::mesh::{MeshError, TriangleMesh};
use analysis::{Coverage, DeviationStats, RegionStats, coverage, deviation_stats, sections};
use distance::SignedDistance;
use fit::{FitConfig, FitError, FitResult, best_fit};

/// The length unit both files are in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LengthUnit {
    /// Metres.
    M,
    /// Millimetres.
    Mm,
}

impl LengthUnit {
    /// Millimetres per unit.
    pub fn mm(self) -> f64 {
        match self {
            Self::M => 1000.0,
            Self::Mm => 1.0,
        }
    }

    /// The unit's symbol.
    pub fn symbol(self) -> &'static str {
        match self {
            Self::M => "m",
            Self::Mm => "mm",
        }
    }
}

impl std::str::FromStr for LengthUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "m" => Ok(Self::M),
            "mm" => Ok(Self::Mm),
            other => Err(format!("unknown unit {other:?} (expected m or mm)")),
        }
    }
}

/// Inspection settings.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectConfig {
    /// Tolerance (±, millimetres).
    pub tolerance_mm: f64,
    /// Unit of the cloud and the design model.
    pub unit: LengthUnit,
    /// A region passes when at least this share of its points is within
    /// tolerance (0.997 is the share of a normal distribution within 3 σ).
    pub pass_fraction: f64,
    /// Sections along the part's longest axis.
    pub sections: usize,
    /// A design-surface sample is measured when a point lies within this many
    /// point spacings of it.
    pub coverage_radius_spacings: f64,
    /// Best-fit settings.
    pub fit: FitConfig,
}

impl InspectConfig {
    /// Defaults with the given tolerance.
    pub fn with_tolerance_mm(tolerance_mm: f64) -> Self {
        Self {
            tolerance_mm,
            unit: LengthUnit::M,
            pass_fraction: 0.997,
            sections: 10,
            coverage_radius_spacings: 3.0,
            fit: FitConfig::default(),
        }
    }
}

/// Facts about the design model worth reporting.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DesignModelReport {
    /// Triangles used.
    pub triangles: usize,
    /// Surface area (model units²).
    pub area: f64,
    /// Degenerate (zero-area) triangles dropped.
    pub degenerate_triangles: usize,
    /// Edges shared by one triangle only (an open surface).
    pub boundary_edges: usize,
    /// Edges shared by more than two triangles.
    pub non_manifold_edges: usize,
    /// Plain-language warnings that qualify the figures.
    pub warnings: Vec<String>,
}

/// The best fit, in the report's terms.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitReport {
    /// 4×4 row-major transform mapping the cloud into the design frame.
    pub cad_from_cloud: [[f64; 4]; 4],
    /// RMS of the fitted residuals (mm).
    pub rms_mm: f64,
    /// Share of points used in the last iteration.
    pub inlier_fraction: f64,
    /// Iterations.
    pub iterations: usize,
    /// Whether the fit converged.
    pub converged: bool,
    /// Smallest over largest eigenvalue of the fit's normal matrix.
    pub conditioning: f64,
    /// Whether a clearly different pose fits almost as well (symmetric part).
    pub ambiguous: bool,
}

/// Every figure of an inspection (`report.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InspectionReport {
    /// Whether the part passes: every section with points passes and the
    /// whole part has at least the pass share within tolerance.
    pub pass: bool,
    /// How `pass` is decided, in words.
    pub pass_rule: String,
    /// Tolerance, ± mm.
    pub tolerance_mm: f64,
    /// Unit of the inputs.
    pub units: LengthUnit,
    /// Measured share of the design surface.
    pub coverage_fraction: f64,
    /// Share of points within tolerance.
    pub within_tolerance_fraction: f64,
    /// Deviation statistics (mm).
    pub deviation_mm: DeviationStats,
    /// Coverage details.
    pub coverage: Coverage,
    /// Per-section figures along the longest axis.
    pub regions: Vec<RegionStats>,
    /// The best fit.
    pub fit: FitReport,
    /// The design model.
    pub design_model: DesignModelReport,
    /// Points in the measured cloud.
    pub points: usize,
    /// Estimated point spacing (model units).
    pub point_spacing: f64,
    /// Seconds by stage.
    pub seconds: HashMap<String, f64>,
}

/// An inspection: the report and the data behind its pictures.
#[derive(Debug, Clone)]
pub struct Inspection {
    /// Every figure.
    pub report: InspectionReport,
    /// The measured points in the design frame.
    pub aligned: Vec<[f64; 3]>,
    /// Each point's signed deviation (mm).
    pub deviations_mm: Vec<f64>,
    /// The design mesh used (degenerate triangles dropped).
    pub design: TriangleMesh,
    /// Its principal axes (unit, largest extent first), for views and sections.
    pub axes: [[f64; 3]; 3],
    /// The best fit: maps cloud coordinates into the design frame.
    pub cad_from_cloud: fit::Isometry,
}

/// The inspection could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum InspectError {
    /// The tolerance must be positive.
    #[error("tolerance {0} mm is not a positive number")]
    BadTolerance(f64),
    /// The cloud is empty.
    #[error("the measured cloud has no points")]
    EmptyCloud,
    /// The design model is unusable.
    #[error("design model: {0}")]
    Design(String),
    /// The sizes differ by about a factor of a thousand.
    #[error(
        "the cloud is about {ratio:.0}× the size of the design model: one is probably in mm and the other in m ({hint})"
    )]
    UnitMismatch {
        /// Cloud size over design size.
        ratio: f64,
        /// What to change.
        hint: String,
    },
    /// The best fit failed.
    #[error("best fit: {0}")]
    Fit(#[from] FitError),
}

impl From<MeshError> for InspectError {
    fn from(e: MeshError) -> Self {
        Self::Design(e.to_string())
    }
}

fn diagonal(lo: [f64; 3], hi: [f64; 3]) -> f64 {
    ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt()
}

/// Checks the design model and drops degenerate triangles.
fn prepare_design(mesh: &TriangleMesh) -> Result<(TriangleMesh, DesignModelReport), InspectError> {
    let (lo, hi) = mesh.bounds();
    let size = diagonal(lo, hi);
    let keep: Vec<[u32; 3]> = (0..mesh.triangles().len())
        .filter(|&t| mesh.triangle_area(t) > 1e-14 * size * size)
        .map(|t| mesh.triangles()[t])
        .collect();
    let degenerate = mesh.triangles().len() - keep.len();
    if keep.is_empty() {
        return Err(InspectError::Design(
            "every triangle is degenerate (zero area)".into(),
        ));
    }
    let cleaned = TriangleMesh::try_new(mesh.vertices().to_vec(), keep)?;
    let mut edges: HashMap<(u32, u32), u32> = HashMap::new();
    for t in cleaned.triangles() {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    let boundary = edges.values().filter(|&&c| c == 1).count();
    let non_manifold = edges.values().filter(|&&c| c > 2).count();
    let mut warnings = Vec::new();
    if degenerate > 0 {
        warnings.push(format!(
            "{degenerate} degenerate (zero-area) triangles were ignored"
        ));
    }
    if boundary > 0 {
        warnings.push(format!(
            "the design model is open ({boundary} boundary edges): deviations of points beyond its edges are measured to the nearest edge, and their sign is only as good as the surface's orientation there"
        ));
    }
    if non_manifold > 0 {
        warnings.push(format!(
            "the design model is non-manifold ({non_manifold} edges shared by more than two triangles): signs near those edges are ambiguous"
        ));
    }
    let report = DesignModelReport {
        triangles: cleaned.triangles().len(),
        area: cleaned.area(),
        degenerate_triangles: degenerate,
        boundary_edges: boundary,
        non_manifold_edges: non_manifold,
        warnings,
    };
    Ok((cleaned, report))
}

/// Median nearest-neighbour distance of (a subsample of) the points.
fn point_spacing(points: &[[f64; 3]]) -> f64 {
    if points.len() < 2 {
        return 0.0;
    }
    let origin = points[0];
    #[allow(clippy::cast_possible_truncation)]
    let local: Vec<[f32; 3]> = points
        .iter()
        .map(|p| {
            [
                (p[0] - origin[0]) as f32,
                (p[1] - origin[1]) as f32,
                (p[2] - origin[2]) as f32,
            ]
        })
        .collect();
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&local) else {
        return 0.0;
    };
    let step = (local.len() / 5000).max(1);
    let Some(two) = std::num::NonZero::new(2) else {
        return 0.0;
    };
    let mut d: Vec<f64> = local
        .iter()
        .step_by(step)
        .filter_map(|q| {
            let found = tree
                .query(q)
                .nearest_n::<SquaredEuclidean<f32>>(two)
                .execute();
            found.get(1).map(|r| f64::from(r.distance).sqrt())
        })
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Principal axes of the design surface (area-weighted), largest first.
pub fn design_axes(mesh: &TriangleMesh) -> [[f64; 3]; 3] {
    let mut weight = 0.0;
    let mut sum = nalgebra::Vector3::zeros();
    let mut outer = nalgebra::Matrix3::zeros();
    for t in 0..mesh.triangles().len() {
        let [a, b, c] = mesh.corners(t);
        let w = mesh.triangle_area(t);
        let centroid = nalgebra::Vector3::new(
            (a[0] + b[0] + c[0]) / 3.0,
            (a[1] + b[1] + c[1]) / 3.0,
            (a[2] + b[2] + c[2]) / 3.0,
        );
        weight += w;
        sum += centroid * w;
        outer += centroid * centroid.transpose() * w;
    }
    let mean = sum / weight.max(f64::MIN_POSITIVE);
    let cov = outer / weight.max(f64::MIN_POSITIVE) - mean * mean.transpose();
    let eigen = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| eigen.eigenvalues[j].total_cmp(&eigen.eigenvalues[i]));
    let col = |i: usize| {
        let v = eigen.eigenvectors.column(order[i]);
        [v[0], v[1], v[2]]
    };
    let (a, b) = (col(0), col(1));
    // A right-handed frame.
    let c = crate::mesh::cross(a, b);
    [a, b, c]
}

/// Inspects `cloud` against `design`.
///
/// # Errors
/// A non-positive tolerance, an empty cloud, an unusable design model,
/// sizes that disagree by about a thousand (mm versus m), or a failed fit.
pub fn inspect(
    cloud: &PointCloud,
    design: &TriangleMesh,
    config: &InspectConfig,
) -> Result<Inspection, InspectError> {
    if !(config.tolerance_mm.is_finite() && config.tolerance_mm > 0.0) {
        return Err(InspectError::BadTolerance(config.tolerance_mm));
    }
    if cloud.is_empty() {
        return Err(InspectError::EmptyCloud);
    }
    let mut seconds = HashMap::new();
    let started = Instant::now();
    let (mesh, design_report) = prepare_design(design)?;
    let points: Vec<[f64; 3]> = (0..cloud.len()).map(|i| cloud.point_in_frame(i)).collect();
    let (mlo, mhi) = mesh.bounds();
    let mut clo = [f64::INFINITY; 3];
    let mut chi = [f64::NEG_INFINITY; 3];
    for p in &points {
        for a in 0..3 {
            clo[a] = clo[a].min(p[a]);
            chi[a] = chi[a].max(p[a]);
        }
    }
    let ratio = diagonal(clo, chi) / diagonal(mlo, mhi).max(f64::MIN_POSITIVE);
    if !(0.02..=50.0).contains(&ratio) {
        let hint = if ratio > 1.0 {
            "if the cloud is in mm and the design in m, scale the cloud by 0.001 (or convert the design to mm and pass --units mm)"
        } else {
            "if the design is in mm and the cloud in m, scale the design by 0.001 (or convert the cloud to mm and pass --units mm)"
        };
        return Err(InspectError::UnitMismatch {
            ratio: if ratio > 1.0 { ratio } else { 1.0 / ratio },
            hint: hint.into(),
        });
    }
    let sdf = SignedDistance::new(&mesh)?;
    seconds.insert("prepare".to_string(), started.elapsed().as_secs_f64());
    let fit_started = Instant::now();
    let fit: FitResult = best_fit(&points, &mesh, &sdf, &config.fit)?;
    seconds.insert("fit".to_string(), fit_started.elapsed().as_secs_f64());
    let distance_started = Instant::now();
    let aligned: Vec<[f64; 3]> = points
        .iter()
        .map(|p| {
            let q = fit.cad_from_cloud * nalgebra::Point3::new(p[0], p[1], p[2]);
            [q.x, q.y, q.z]
        })
        .collect();
    let samples = sdf.query_all(&aligned);
    let mm = config.unit.mm();
    let deviations_mm: Vec<f64> = samples.iter().map(|s| s.distance * mm).collect();
    seconds.insert(
        "distance".to_string(),
        distance_started.elapsed().as_secs_f64(),
    );
    let coverage_started = Instant::now();
    let spacing = point_spacing(&aligned);
    let radius = (config.coverage_radius_spacings * spacing).max(config.tolerance_mm / mm);
    let covered = coverage(&mesh, &aligned, 2.0 * spacing, radius, 4_000_000);
    seconds.insert(
        "coverage".to_string(),
        coverage_started.elapsed().as_secs_f64(),
    );
    let axes = design_axes(&mesh);
    let regions = sections(
        &mesh,
        &covered,
        &aligned,
        &deviations_mm,
        axes[0],
        config.sections,
        config.tolerance_mm,
        config.pass_fraction,
        config.unit.symbol(),
    );
    let stats = deviation_stats(&deviations_mm, config.tolerance_mm);
    let mut design_report = design_report;
    if fit.ambiguous {
        design_report.warnings.push(
            "a clearly different orientation fits the design almost as well (the part is nearly symmetric): check the alignment before trusting the colour map".into(),
        );
    }
    if !fit.converged {
        design_report.warnings.push(format!(
            "the best fit did not converge in {} iterations",
            fit.iterations
        ));
    }
    let pass = stats.within_tolerance_fraction >= config.pass_fraction
        && regions
            .iter()
            .filter(|r| r.deviation_mm.count > 0)
            .all(|r| r.pass);
    let m = fit.cad_from_cloud.to_homogeneous();
    let cad_from_cloud = [0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|c| m[(r, c)]));
    let report = InspectionReport {
        pass,
        pass_rule: format!(
            "at least {:.1} % of the points, overall and in every measured section, within ±{} mm",
            100.0 * config.pass_fraction,
            config.tolerance_mm
        ),
        tolerance_mm: config.tolerance_mm,
        units: config.unit,
        coverage_fraction: covered.fraction,
        within_tolerance_fraction: stats.within_tolerance_fraction,
        deviation_mm: stats,
        coverage: covered,
        regions,
        fit: FitReport {
            cad_from_cloud,
            rms_mm: fit.rms * mm,
            inlier_fraction: fit.inlier_fraction,
            iterations: fit.iterations,
            converged: fit.converged,
            conditioning: fit.conditioning,
            ambiguous: fit.ambiguous,
        },
        design_model: design_report,
        points: points.len(),
        point_spacing: spacing,
        seconds,
    };
    Ok(Inspection {
        report,
        aligned,
        deviations_mm,
        design: mesh,
        axes,
        cad_from_cloud: fit.cad_from_cloud,
    })
}
