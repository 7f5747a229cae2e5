//! Deviation statistics, coverage of the design surface, and per-region
//! figures.
//!
//! Every figure is computed on the aligned measured points, never on a
//! reconstructed mesh (which smooths the very deviations being measured).
//! Coverage samples the design surface evenly; a sample is measured when a
//! measured point lies within the coverage radius of it, and design surface
//! that is not measured is counted as coverage loss and drawn as such.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::Serialize;

use crate::mesh::TriangleMesh;

/// Summary statistics of a set of deviations (millimetres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct DeviationStats {
    /// Number of points.
    pub count: usize,
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub stddev: f64,
    /// Root mean square.
    pub rms: f64,
    /// Smallest (most negative).
    pub min: f64,
    /// Largest.
    pub max: f64,
    /// 5th percentile.
    pub p5: f64,
    /// Median.
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 95th percentile of the absolute deviation.
    pub abs_p95: f64,
    /// 99.7th percentile of the absolute deviation.
    pub abs_p997: f64,
    /// Share within ± the tolerance.
    pub within_tolerance_fraction: f64,
}

/// Statistics of `deviations` against `tolerance` (same unit).
pub fn deviation_stats(deviations: &[f64], tolerance: f64) -> DeviationStats {
    let n = deviations.len();
    if n == 0 {
        return DeviationStats::default();
    }
    #[allow(clippy::cast_precision_loss)]
    let nf = n as f64;
    let mean = deviations.iter().sum::<f64>() / nf;
    let var = if n > 1 {
        deviations.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (nf - 1.0)
    } else {
        0.0
    };
    let rms = (deviations.iter().map(|d| d * d).sum::<f64>() / nf).sqrt();
    let mut sorted = deviations.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    let mut abs: Vec<f64> = deviations.iter().map(|d| d.abs()).collect();
    abs.sort_unstable_by(f64::total_cmp);
    let within = abs.partition_point(|&a| a <= tolerance);
    #[allow(clippy::cast_precision_loss)]
    DeviationStats {
        count: n,
        mean,
        stddev: var.sqrt(),
        rms,
        min: sorted[0],
        max: sorted[n - 1],
        p5: percentile(&sorted, 0.05),
        p50: percentile(&sorted, 0.5),
        p95: percentile(&sorted, 0.95),
        abs_p95: percentile(&abs, 0.95),
        abs_p997: percentile(&abs, 0.997),
        within_tolerance_fraction: within as f64 / nf,
    }
}

/// Linear-interpolated percentile of sorted values.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    #[allow(clippy::cast_precision_loss)]
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let i = pos.floor() as usize;
    let j = (i + 1).min(sorted.len() - 1);
    #[allow(clippy::cast_precision_loss)]
    let f = pos - i as f64;
    sorted[i] * (1.0 - f) + sorted[j] * f
}

/// Coverage of the design surface by the measured points.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Coverage {
    /// Measured share of the design surface area.
    pub fraction: f64,
    /// Design surface area (model units²).
    pub area: f64,
    /// Surface samples taken and how many were measured.
    pub samples: usize,
    /// Samples with a measured point within the radius.
    pub measured_samples: usize,
    /// The radius a sample counts as measured within (model units).
    pub radius: f64,
    /// Per triangle: share of its samples measured.
    #[serde(skip)]
    pub triangle_fraction: Vec<f32>,
}

/// Measures coverage of `mesh` by `points` (both in the mesh frame):
/// samples about every `spacing` units over the surface (at least one per
/// triangle, at most `max_samples` in all).
pub fn coverage(
    mesh: &TriangleMesh,
    points: &[[f64; 3]],
    spacing: f64,
    radius: f64,
    max_samples: usize,
) -> Coverage {
    let area = mesh.area();
    #[allow(clippy::cast_precision_loss)]
    let spacing = spacing.max((area / max_samples.max(1) as f64).sqrt());
    // Points relative to the mesh centre, in f32 for the tree (µm resolution at 10 m).
    let (lo, hi) = mesh.bounds();
    let center = [
        0.5 * (lo[0] + hi[0]),
        0.5 * (lo[1] + hi[1]),
        0.5 * (lo[2] + hi[2]),
    ];
    #[allow(clippy::cast_possible_truncation)]
    let local: Vec<[f32; 3]> = points
        .iter()
        .map(|p| {
            [
                (p[0] - center[0]) as f32,
                (p[1] - center[1]) as f32,
                (p[2] - center[2]) as f32,
            ]
        })
        .collect();
    let tree: Option<ImmutableKdTree<f32, 3>> = if local.is_empty() {
        None
    } else {
        ImmutableKdTree::new_from_slice(&local).ok()
    };
    #[allow(clippy::cast_possible_truncation)]
    let radius_sq = (radius * radius) as f32;
    let per_triangle: Vec<(usize, usize)> = (0..mesh.triangles().len())
        .into_par_iter()
        .map(|t| {
            let [a, b, c] = mesh.corners(t);
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let per_side = ((mesh.triangle_area(t) * 2.0).sqrt() / spacing)
                .ceil()
                .max(1.0) as usize;
            let mut total = 0;
            let mut measured = 0;
            // A triangular lattice of barycentric samples (cell centres).
            for i in 0..per_side {
                for j in 0..per_side - i {
                    for upper in [false, true] {
                        if upper && i + j + 1 >= per_side {
                            continue;
                        }
                        #[allow(clippy::cast_precision_loss)]
                        let (u, v) = if upper {
                            (
                                (i as f64 + 2.0 / 3.0) / per_side as f64,
                                (j as f64 + 2.0 / 3.0) / per_side as f64,
                            )
                        } else {
                            (
                                (i as f64 + 1.0 / 3.0) / per_side as f64,
                                (j as f64 + 1.0 / 3.0) / per_side as f64,
                            )
                        };
                        let w = 1.0 - u - v;
                        let p = [0, 1, 2].map(|k| w * a[k] + u * b[k] + v * c[k] - center[k]);
                        total += 1;
                        #[allow(clippy::cast_possible_truncation)]
                        let q = [p[0] as f32, p[1] as f32, p[2] as f32];
                        if let Some(tree) = &tree {
                            let nearest = tree
                                .query(&q)
                                .nearest_one::<SquaredEuclidean<f32>>()
                                .execute();
                            if nearest.distance <= radius_sq {
                                measured += 1;
                            }
                        }
                    }
                }
            }
            (total, measured)
        })
        .collect();
    let mut covered_area = 0.0;
    let mut samples = 0;
    let mut measured_samples = 0;
    let mut triangle_fraction = Vec::with_capacity(per_triangle.len());
    for (t, &(total, measured)) in per_triangle.iter().enumerate() {
        samples += total;
        measured_samples += measured;
        #[allow(clippy::cast_precision_loss)]
        let f = if total > 0 {
            measured as f64 / total as f64
        } else {
            0.0
        };
        covered_area += f * mesh.triangle_area(t);
        #[allow(clippy::cast_possible_truncation)]
        triangle_fraction.push(f as f32);
    }
    Coverage {
        fraction: if area > 0.0 { covered_area / area } else { 0.0 },
        area,
        samples,
        measured_samples,
        radius,
        triangle_fraction,
    }
}

/// One region's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RegionStats {
    /// Name (e.g. `section 3 (1.20–1.40 m)`).
    pub name: String,
    /// Start and end along the section axis (model units).
    pub range: [f64; 2],
    /// Deviation statistics of the points in the region (mm).
    pub deviation_mm: DeviationStats,
    /// Measured share of the design surface in the region.
    pub coverage_fraction: f64,
    /// Whether the region passes.
    pub pass: bool,
}

/// Sections of equal length along `axis` (unit) over the mesh's extent.
#[allow(clippy::too_many_arguments)]
pub fn sections(
    mesh: &TriangleMesh,
    coverage: &Coverage,
    points: &[[f64; 3]],
    deviations_mm: &[f64],
    axis: [f64; 3],
    count: usize,
    tolerance_mm: f64,
    pass_fraction: f64,
    unit_name: &str,
) -> Vec<RegionStats> {
    let along = |p: [f64; 3]| p[0] * axis[0] + p[1] * axis[1] + p[2] * axis[2];
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in mesh.vertices() {
        lo = lo.min(along(*v));
        hi = hi.max(along(*v));
    }
    let count = count.max(1);
    #[allow(clippy::cast_precision_loss)]
    let width = (hi - lo) / count as f64;
    let index = |x: f64| {
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let i = ((x - lo) / width).floor().max(0.0) as usize;
        i.min(count - 1)
    };
    let mut per_region: Vec<Vec<f64>> = vec![Vec::new(); count];
    for (p, &d) in points.iter().zip(deviations_mm) {
        per_region[index(along(*p))].push(d);
    }
    let mut area = vec![0.0; count];
    let mut covered = vec![0.0; count];
    for t in 0..mesh.triangles().len() {
        let [a, b, c] = mesh.corners(t);
        let centroid = [0, 1, 2].map(|k| (a[k] + b[k] + c[k]) / 3.0);
        let r = index(along(centroid));
        let ta = mesh.triangle_area(t);
        area[r] += ta;
        covered[r] += ta * f64::from(coverage.triangle_fraction.get(t).copied().unwrap_or(0.0));
    }
    (0..count)
        .map(|r| {
            #[allow(clippy::cast_precision_loss)]
            let start = lo + r as f64 * width;
            let stats = deviation_stats(&per_region[r], tolerance_mm);
            RegionStats {
                name: format!(
                    "section {} ({:.3}–{:.3} {unit_name})",
                    r + 1,
                    start,
                    start + width
                ),
                range: [start, start + width],
                deviation_mm: stats,
                coverage_fraction: if area[r] > 0.0 {
                    covered[r] / area[r]
                } else {
                    0.0
                },
                pass: stats.count > 0 && stats.within_tolerance_fraction >= pass_fraction,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_known_values() {
        let s = deviation_stats(&[-1.0, 0.0, 1.0, 2.0], 1.0);
        assert_eq!(s.count, 4);
        assert!((s.mean - 0.5).abs() < 1e-12);
        assert!((s.rms - 1.5f64.sqrt()).abs() < 1e-12);
        assert_eq!((s.min, s.max), (-1.0, 2.0));
        assert!((s.within_tolerance_fraction - 0.75).abs() < 1e-12);
        assert!((percentile(&[0.0, 10.0], 0.5) - 5.0).abs() < 1e-12);
    }

    #[test]
    fn coverage_of_half_a_square() {
        let square = TriangleMesh::try_new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .unwrap();
        // Points on the half x < 0.5, every 1 cm.
        let points: Vec<[f64; 3]> = (0..50)
            .flat_map(|i| {
                (0..100).map(move |j| {
                    [
                        f64::from(i) * 0.01 + 0.005,
                        f64::from(j) * 0.01 + 0.005,
                        0.0,
                    ]
                })
            })
            .collect();
        let c = coverage(&square, &points, 0.01, 0.01, 1_000_000);
        assert!((c.fraction - 0.5).abs() < 0.03, "{}", c.fraction);
    }
}
