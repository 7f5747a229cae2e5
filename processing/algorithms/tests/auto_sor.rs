//! The automatic SOR parameters beat PCL's and Open3D's fixed defaults on a
//! labelled synthetic scan of a part they were not calibrated on (the
//! built-in turbine blade section), without losing surface.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_algorithms::denoise::auto::{AutoSorConfig, auto_parameters, score};
use mobiscan_algorithms::denoise::{SorMode, SorParams, statistical_outlier_removal};
use mobiscan_algorithms::mesh::shapes::{BladeSpec, turbine_blade};
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};

#[test]
fn auto_beats_the_fixed_defaults_on_an_unseen_part() {
    let scan = scan_mesh(
        &turbine_blade(&BladeSpec::default()),
        &ScanConfig {
            target_points: 80_000,
            ..ScanConfig::default()
        },
        11,
    )
    .unwrap();
    let labels = scan.outlier_mask();
    let (_, auto) = auto_parameters(&scan.points, &AutoSorConfig::default(), &|_| {}).unwrap();
    let auto = score(&auto.kept, &labels);
    let pcl = statistical_outlier_removal(
        &scan.points,
        &SorParams {
            k: 50,
            std_ratio: 1.0,
            mode: SorMode::Pcl,
        },
        &|_| {},
    )
    .unwrap();
    let pcl = score(&pcl.kept, &labels);
    let points64: Vec<[f64; 3]> = scan.points.iter().map(|p| p.map(f64::from)).collect();
    let open3d = statistical_outlier_removal(
        &points64,
        &SorParams {
            k: 20,
            std_ratio: 2.0,
            mode: SorMode::Open3d,
        },
        &|_| {},
    )
    .unwrap();
    let open3d = score(&open3d.kept, &labels);
    eprintln!("auto {auto:?}\npcl {pcl:?}\nopen3d {open3d:?}");
    assert!(
        auto.f1 > pcl.f1 && auto.f1 > open3d.f1,
        "auto F1 {} vs PCL {} / Open3D {}",
        auto.f1,
        pcl.f1,
        open3d.f1
    );
    assert!(
        auto.preserved >= 0.995,
        "auto kept only {} of the surface",
        auto.preserved
    );
    assert!(auto.recall > 0.9);
}
