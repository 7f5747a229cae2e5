//! The accuracy self-test (issue 6, item 6): sphere and plane fits are
//! exact on exact data, the 0.3 %-trimmed range of Gaussian residuals is
//! 5.9 σ, and the simulated artefacts scanned through the synthetic scanner
//! give P_F and F near 5.9 σ (within 15 %), P_S and SD near zero.

use mobiscan_algorithms::inspect::artefacts::{
    AccuracyConfig, AccuracyReport, fit_plane, fit_sphere, gaussian_trimmed_range,
    run_accuracy_test, trimmed_plane, trimmed_sphere,
};
use mobiscan_algorithms::mesh::shapes::{grid_plane, icosphere};
use mobiscan_algorithms::synth::fibonacci_sphere;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

#[test]
fn fits_are_exact_on_exact_data() {
    let c = [1000.25, -3.5, 12.0];
    let points: Vec<[f64; 3]> = fibonacci_sphere(2000)
        .iter()
        // A cap only: the fit must not need the whole sphere.
        .filter(|u| u[2] > 0.3)
        .map(|u| {
            [
                c[0] + 0.0125 * u[0],
                c[1] + 0.0125 * u[1],
                c[2] + 0.0125 * u[2],
            ]
        })
        .collect();
    let s = fit_sphere(&points).unwrap();
    assert!((s.radius - 0.0125).abs() < 1e-10, "{}", s.radius);
    assert!(
        (0..3).all(|k| (s.center[k] - c[k]).abs() < 1e-9),
        "{:?}",
        s.center
    );

    let n = normalized([0.3, -0.2, 0.9]);
    let plane: Vec<[f64; 3]> = (0..400)
        .map(|i| {
            let (u, v) = (f64::from(i % 20), f64::from(i / 20));
            // Two directions in the plane.
            let a = normalized([n[2], 0.0, -n[0]]);
            let b = [
                n[1] * a[2] - n[2] * a[1],
                n[2] * a[0] - n[0] * a[2],
                n[0] * a[1] - n[1] * a[0],
            ];
            [0, 1, 2].map(|k| 5.0 + u * a[k] + v * b[k])
        })
        .collect();
    let p = fit_plane(&plane).unwrap();
    assert!((p.normal[0] * n[0] + p.normal[1] * n[1] + p.normal[2] * n[2]).abs() > 1.0 - 1e-12);
    assert!(p.rms < 1e-12);
    // Degenerate and short inputs are refused, not fitted.
    assert!(fit_sphere(&points[..3]).is_err());
    assert!(fit_plane(&[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]).is_err());
    assert!(trimmed_sphere(&points, 0.7).is_err());
}

fn normalized(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|c| c / n)
}

#[test]
fn trimmed_gaussian_range_is_5_9_sigma() {
    // The statistic itself.
    let expected = gaussian_trimmed_range(0.003);
    assert!((expected - 5.935).abs() < 0.01, "{expected}");
    // Gaussian radial noise on a sphere and normal noise on a plane.
    let sigma = 1e-5;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, sigma).unwrap();
    let sphere: Vec<[f64; 3]> = fibonacci_sphere(40_000)
        .iter()
        .map(|u| {
            let r = 0.0125 + noise.sample(&mut rng);
            [r * u[0], r * u[1], r * u[2]]
        })
        .collect();
    let t = trimmed_sphere(&sphere, 0.003).unwrap();
    let ratio = t.range / sigma;
    eprintln!("sphere: range {ratio:.3} σ, dropped {}", t.dropped);
    assert!((ratio / 5.9 - 1.0).abs() < 0.15, "P_F = {ratio} σ");
    assert_eq!(t.dropped, 120);
    let plane: Vec<[f64; 3]> = (0..40_000)
        .map(|i| {
            [
                f64::from(i % 200) * 1e-3,
                f64::from(i / 200) * 1e-3,
                noise.sample(&mut rng),
            ]
        })
        .collect();
    let t = trimmed_plane(&plane, 0.003).unwrap();
    let ratio = t.range / sigma;
    eprintln!("plane: range {ratio:.3} σ");
    assert!((ratio / 5.9 - 1.0).abs() < 0.15, "F = {ratio} σ");
}

#[test]
fn artefact_meshes_are_what_they_claim() {
    let sphere = icosphere([1.0, 2.0, 3.0], 0.5, 4);
    assert_eq!(sphere.triangles().len(), 20 * 256);
    for v in sphere.vertices() {
        let r = ((v[0] - 1.0).powi(2) + (v[1] - 2.0).powi(2) + (v[2] - 3.0).powi(2)).sqrt();
        assert!((r - 0.5).abs() < 1e-12);
    }
    // Outward normals: every face normal points away from the centre.
    for t in 0..sphere.triangles().len() {
        let [a, b, c] = sphere.corners(t);
        let n = sphere.triangle_normal(t);
        let m = [0, 1, 2].map(|k| (a[k] + b[k] + c[k]) / 3.0 - [1.0, 2.0, 3.0][k]);
        assert!(
            n[0] * m[0] + n[1] * m[1] + n[2] * m[2] > 0.0,
            "face {t} points inwards"
        );
    }
    let plate = grid_plane(0.2, 0.1, 10, 5);
    assert_eq!(plate.triangles().len(), 100);
    assert!((plate.area() - 0.02).abs() < 1e-15);
    assert!((0..100).all(|t| plate.triangle_normal(t)[2] > 0.999));
}

#[test]
fn scanned_artefacts_report_the_simulated_noise() {
    let config = AccuracyConfig {
        points: 25_000,
        sphere_positions: 2,
        ..AccuracyConfig::default()
    };
    let report = run_accuracy_test(&config).unwrap();
    let sigma = report.noise_sigma_mm;
    for f in report.probing_form.iter().chain(&report.flatness) {
        let ratio = f.value_mm / sigma;
        eprintln!(
            "{}: {:.5} mm = {ratio:.2} σ ({} points)",
            f.label, f.value_mm, f.points
        );
        assert!(
            (ratio / 5.9 - 1.0).abs() < 0.15,
            "{}: {ratio:.2} σ",
            f.label
        );
    }
    for f in report.probing_size.iter().chain(&report.sphere_spacing) {
        eprintln!("{}: {:+.6} mm", f.label, f.value_mm);
        // Fitting thousands of points: the centre and radius are good to a
        // small fraction of σ.
        assert!(
            f.value_mm.abs() < 0.3 * sigma,
            "{}: {} mm",
            f.label,
            f.value_mm
        );
    }
    assert_eq!(report.sphere_spacing.len(), 7);
    assert!(AccuracyReport::worst(&report.flatness) > 0.0);
}
