//! Issue 6's measured acceptance on the STL parts: seeded synthetic
//! measurements with scanner noise, partial coverage, a known 0.5 mm bump and
//! a random rigid displacement. The fit must recover the displacement, the
//! bump must read its height, the RMS elsewhere must match the noise,
//! coverage must match what the scanner could see, and a second random
//! displacement must move no deviation by 1 µm. The bounds are the README's
//! measured figures with a small margin (see `Bounds`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::inspect::distance::SignedDistance;
use mobiscan_algorithms::inspect::{InspectConfig, Inspection, inspect};
use mobiscan_algorithms::mesh::TriangleMesh;
use mobiscan_algorithms::synth::{Label, ScanConfig, ScanPlan, scan_mesh};
use mobiscan_shared::data::DataDir;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use rand::{Rng, SeedableRng};

const PARTS: &[&str] = &[
    "jigsaw_blade.stl",
    "jigsaw_bracket-3.stl",
    "jigsaw_fandisk.stl",
    "jigsaw_rocker.stl",
    "trimesh_1002_tray_bottom.stl",
    "trimesh_featuretype.stl",
];
const NOISE_M: f64 = 30e-6; // 0.03 mm
const BUMP_M: f64 = 0.5e-3; // 0.5 mm

/// What a part's result is held to. The README reports, for the five parts
/// that land on their true pose: rotation ≤ 2 µrad, translation ≤ 0.7 µm,
/// bump 0.490–0.512 mm, RMS 0.0299–0.0300 mm, coverage within 0.02 of the
/// visible share; `EXACT` holds them to those with a margin of 2–3× on the
/// pose and ±0.02 mm, 2 % and 0.03 on the readings (the seeds are fixed, so
/// the margin is for summation order and later changes to the fit rather
/// than fresh noise). The plate is held to its own figures: on its
/// true pose ≤ 2.4e-5 rad and 1e-5 m (seeds 1-16), and on its turn-over
/// symmetry, where the features that break the symmetry read as deviations,
/// to the looser readings it was accepted with (its bump, RMS and coverage
/// on the symmetry have not been measured closer).
struct Bounds {
    rotation_rad: f64,
    translation_m: f64,
    bump_mm: f64,
    rms_share: f64,
    coverage: f64,
}

const EXACT: Bounds = Bounds {
    rotation_rad: 5e-6,
    translation_m: 2e-6,
    bump_mm: 0.02,
    rms_share: 0.02,
    coverage: 0.03,
};

const PLATE: Bounds = Bounds {
    rotation_rad: 5e-5,
    translation_m: 2e-5,
    bump_mm: 0.05,
    rms_share: 0.1,
    coverage: 0.04,
};

fn scaled(path: &std::path::Path) -> TriangleMesh {
    let mut mesh = TriangleMesh::read(path).unwrap();
    let (lo, hi) = mesh.bounds();
    let diag = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt();
    mesh.map_vertices(|v| v.map(|c| c / diag));
    mesh
}

struct Measurement {
    cloud: PointCloud,
    /// Distance of each point from the bump's centre (before displacement).
    bump_distance: Vec<f64>,
    radius: f64,
    truth: Isometry3<f64>,
    visible_share: f64,
}

fn measure(mesh: &TriangleMesh, seed: u64) -> Measurement {
    let config = ScanConfig {
        target_points: 120_000,
        views_used: Some(9),
        noise_sigma: Some(NOISE_M),
        isolated_rate: 0.0,
        dust_rate: 0.0,
        ..ScanConfig::default()
    };
    let scan = scan_mesh(mesh, &config, seed).unwrap();
    assert!(scan.labels.iter().all(|&l| l == Label::Surface));
    let sdf = SignedDistance::new(mesh).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // The bump: centred on a random measured point, radius 3 % of the part.
    let radius = 0.03;
    let center = scan.points[rng.random_range(0..scan.points.len())].map(f64::from);
    let mut bump_distance = Vec::with_capacity(scan.points.len());
    let points: Vec<[f64; 3]> = scan
        .points
        .iter()
        .map(|p| {
            let p = p.map(f64::from);
            let r = ((p[0] - center[0]).powi(2)
                + (p[1] - center[1]).powi(2)
                + (p[2] - center[2]).powi(2))
            .sqrt();
            bump_distance.push(r);
            let profile = if r <= 0.5 * radius {
                1.0
            } else if r < radius {
                0.5 * (1.0 + (std::f64::consts::PI * (r / radius - 0.5) * 2.0).cos())
            } else {
                0.0
            };
            if profile == 0.0 {
                return p;
            }
            let n = sdf.query(p).normal;
            [0, 1, 2].map(|a| p[a] + BUMP_M * profile * n[a])
        })
        .collect();
    // A random rigid displacement of any angle.
    let truth = Isometry3::from_parts(
        Translation3::new(
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
        ),
        UnitQuaternion::from_euler_angles(
            rng.random_range(-3.1..3.1),
            rng.random_range(-1.5..1.5),
            rng.random_range(-3.1..3.1),
        ),
    );
    let displaced: Vec<[f64; 3]> = points
        .iter()
        .map(|p| {
            let q = truth.inverse() * Point3::new(p[0], p[1], p[2]);
            [q.x, q.y, q.z]
        })
        .collect();
    // What the scanner could see: area-weighted samples of the design surface.
    let plan = ScanPlan::new(mesh, &config);
    let query = mesh.to_query().unwrap();
    let total_area = mesh.area();
    let (mut seen, mut all) = (0.0, 0.0);
    for t in 0..mesh.triangles().len() {
        let [a, b, c] = mesh.corners(t);
        let area = mesh.triangle_area(t);
        let samples = ((area / total_area * 30_000.0).ceil() as usize).max(1);
        for _ in 0..samples {
            let (mut u, mut v): (f64, f64) = (rng.random(), rng.random());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            let p = [0, 1, 2].map(|k| a[k] + u * (b[k] - a[k]) + v * (c[k] - a[k]));
            let w = area / samples as f64;
            all += w;
            if plan.sees(&query, p, config.max_incidence_deg) {
                seen += w;
            }
        }
    }
    Measurement {
        cloud: PointCloud::try_from_parts(
            [0.0; 3],
            displaced.iter().map(|p| p.map(|c| c as f32)).collect(),
            None,
            None,
        )
        .unwrap(),
        bump_distance,
        radius,
        truth,
        visible_share: seen / all,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn check_part(file: &str, path: &std::path::Path, seed: u64) -> Inspection {
    check_part_with_symmetry(file, path, seed, false)
}

/// `symmetric`: the design maps onto itself under some rotation, so the
/// fit may land on the truth composed with that symmetry; it must then say
/// the pose is ambiguous, and the pose it found must map the design onto
/// itself (so every deviation is still right).
fn check_part_with_symmetry(
    file: &str,
    path: &std::path::Path,
    seed: u64,
    symmetric: bool,
) -> Inspection {
    let mesh = scaled(path);
    let m = measure(&mesh, seed);
    let config = InspectConfig::with_tolerance_mm(0.2);
    let result = inspect(&m.cloud, &mesh, &config).unwrap();
    let r = &result.report;
    // The fit recovers the displacement.
    let error = result.cad_from_cloud * m.truth.inverse();
    let on_symmetry = symmetric && error.rotation.angle() >= 2e-4;
    let bounds = if symmetric { &PLATE } else { &EXACT };
    if on_symmetry {
        assert!(
            r.fit.ambiguous,
            "{file}: a symmetric pose {:.3} rad from the truth was not flagged ambiguous",
            error.rotation.angle()
        );
        let sdf = SignedDistance::new(&mesh).unwrap();
        let moved: Vec<[f64; 3]> = mesh
            .vertices()
            .iter()
            .map(|v| {
                let q = error * Point3::new(v[0], v[1], v[2]);
                [q.x, q.y, q.z]
            })
            .collect();
        let off = median(
            sdf.query_all(&moved)
                .iter()
                .map(|s| s.distance.abs())
                .collect(),
        );
        assert!(
            off < 2e-5,
            "{file}: the pose found does not map the design onto itself (median {off:.2e} m)"
        );
    } else {
        assert_pose_recovered(file, &error, bounds);
    }
    check_readings(file, &m, result, on_symmetry, bounds)
}

fn assert_pose_recovered(file: &str, error: &Isometry3<f64>, bounds: &Bounds) {
    assert!(
        error.rotation.angle() < bounds.rotation_rad,
        "{file}: rotation off by {:.2e} rad (bound {:.0e})",
        error.rotation.angle(),
        bounds.rotation_rad
    );
    assert!(
        error.translation.vector.norm() < bounds.translation_m,
        "{file}: translation off by {:.2e} m (bound {:.0e})",
        error.translation.vector.norm(),
        bounds.translation_m
    );
}

/// `on_symmetry`: the fit landed on a near-symmetry of the design, so the
/// few features that break the symmetry read as deviations; the RMS is then
/// taken over the points within 4 σ, which must be at least 99.95 %
/// (measured on the plate: 99.99 %, which is about what Gaussian noise
/// alone leaves beyond 4 σ, 0.006 %; the bound allows some 60 points of
/// 120 000).
fn check_readings(
    file: &str,
    m: &Measurement,
    result: Inspection,
    on_symmetry: bool,
    bounds: &Bounds,
) -> Inspection {
    let r = &result.report;
    let error = result.cad_from_cloud * m.truth.inverse();
    // The bump reads its height.
    let top: Vec<f64> = result
        .deviations_mm
        .iter()
        .zip(&m.bump_distance)
        .filter(|(_, r)| **r <= 0.4 * m.radius)
        .map(|(d, _)| *d)
        .collect();
    assert!(
        top.len() > 20,
        "{file}: only {} points on the bump",
        top.len()
    );
    let bump = median(top);
    // Elsewhere the RMS matches the noise.
    let away: Vec<f64> = result
        .deviations_mm
        .iter()
        .zip(&m.bump_distance)
        .filter(|(_, r)| **r > 1.5 * m.radius)
        .map(|(d, _)| *d)
        .collect();
    let all_away = away.len();
    let away: Vec<f64> = if on_symmetry {
        away.into_iter()
            .filter(|d| d.abs() <= 4.0 * NOISE_M * 1000.0)
            .collect()
    } else {
        away
    };
    let rms = (away.iter().map(|d| d * d).sum::<f64>() / away.len() as f64).sqrt();
    let noise_mm = NOISE_M * 1000.0;
    // Printed before the checks, so a failing run still shows every figure
    // the bounds were set from.
    eprintln!(
        "{file}: rotation error {:.1e} rad, translation {:.1e} m, bump {bump:.4} mm, RMS {rms:.5} mm, {:.2} % within 4 σ, coverage {:.3} (visible {:.3}); fit {:.2} s, {} iterations, ambiguous {}",
        error.rotation.angle(),
        error.translation.vector.norm(),
        100.0 * away.len() as f64 / all_away as f64,
        r.coverage_fraction,
        m.visible_share,
        r.seconds.get("fit").copied().unwrap_or(f64::NAN),
        r.fit.iterations,
        r.fit.ambiguous,
    );
    assert!(
        (bump - 0.5).abs() <= bounds.bump_mm,
        "{file}: bump reads {bump:.4} mm, not 0.5 ± {} mm",
        bounds.bump_mm
    );
    assert!(
        away.len() as f64 >= 0.9995 * all_away as f64,
        "{file}: only {} of {all_away} points away from the bump read within 4 σ",
        away.len()
    );
    assert!(
        (rms - noise_mm).abs() <= bounds.rms_share * noise_mm,
        "{file}: RMS {rms:.5} mm vs noise {noise_mm} mm (bound {} %)",
        100.0 * bounds.rms_share
    );
    // Coverage matches what the scanner could see.
    assert!(
        (r.coverage_fraction - m.visible_share).abs() <= bounds.coverage,
        "{file}: coverage {:.3} vs visible {:.3} (bound {})",
        r.coverage_fraction,
        m.visible_share,
        bounds.coverage
    );
    result
}

#[test]
fn measured_acceptance_on_every_stl_part() {
    let data = DataDir::locate();
    for (i, file) in PARTS.iter().enumerate() {
        if *file == "trimesh_1002_tray_bottom.stl" {
            continue; // see the next test
        }
        let Some(path) = data.require(&format!("cad_models/{file}")) else {
            continue;
        };
        check_part(file, &path, 100 + i as u64);
    }
}

/// A perforated square plate turned at random. It is four-fold symmetric
/// to within 2 % of its surface (measured: the design turned by 90° about its
/// normal lies within 1 µm of itself for 98 % of area-weighted samples), so
/// a partial scan cannot tell the quarter turns apart: the fit must either
/// find the truth or flag the pose ambiguous and land on a symmetry, where
/// every deviation still reads right.
///
/// Its in-plane turn and shifts are fixed only by the hole rims and the
/// plate's edges (a flat face gives point-to-plane steps nothing there); the
/// fit solves those weak directions from the exact distance of the rim and
/// edge points. Measured: this seed lands on the half turn that turns the
/// plate over (about the in-plane axis its holes are mirrored across, 95 %
/// of its vertices map exactly), flagged ambiguous, 99.99 % of the points
/// within 4 σ; seeds 1-16 all pass, half on the truth (within 2.4e-5 rad,
/// 1e-5 m), half on that half turn. Before, this seed landed on the same
/// half turn but stalled in-plane, with 94.1 % within 4 σ.
#[test]
fn measured_acceptance_on_the_perforated_plate() {
    let data = DataDir::locate();
    let Some(path) = data.require("cad_models/trimesh_1002_tray_bottom.stl") else {
        return;
    };
    check_part_with_symmetry("trimesh_1002_tray_bottom.stl", &path, 104, true);
}

#[test]
fn a_random_rigid_displacement_moves_no_deviation_by_a_micrometre() {
    let data = DataDir::locate();
    let Some(path) = data.require("cad_models/jigsaw_fandisk.stl") else {
        return;
    };
    let mesh = scaled(&path);
    let m = measure(&mesh, 7);
    let config = InspectConfig::with_tolerance_mm(0.2);
    let first = inspect(&m.cloud, &mesh, &config).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let extra = Isometry3::from_parts(
        Translation3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ),
        UnitQuaternion::from_euler_angles(
            rng.random_range(-3.0..3.0),
            rng.random_range(-1.5..1.5),
            rng.random_range(-3.0..3.0),
        ),
    );
    let moved: Vec<[f32; 3]> = (0..m.cloud.len())
        .map(|i| {
            let p = m.cloud.point_in_frame(i);
            let q = extra * Point3::new(p[0], p[1], p[2]);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    // Store the moved cloud at full precision: f32 offsets from a nearby origin.
    let origin = moved[0].map(|c| f64::from(c).round());
    let local: Vec<[f32; 3]> = (0..m.cloud.len())
        .map(|i| {
            let p = m.cloud.point_in_frame(i);
            let q = extra * Point3::new(p[0], p[1], p[2]);
            [
                (q.x - origin[0]) as f32,
                (q.y - origin[1]) as f32,
                (q.z - origin[2]) as f32,
            ]
        })
        .collect();
    drop(moved);
    let moved_cloud = PointCloud::try_from_parts(origin, local, None, None).unwrap();
    let second = inspect(&moved_cloud, &mesh, &config).unwrap();
    let worst = first
        .deviations_mm
        .iter()
        .zip(&second.deviations_mm)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-3,
        "a rigid displacement moved a deviation by {worst} mm"
    );
}
