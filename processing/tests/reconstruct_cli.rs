//! `processing reconstruct CLOUD --out MESH`: writes PLY or STL, prints one
//! JSON object with `--json`, and refuses bad input with a one-line message.

mod common;

use common::processing;

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{WriteOptions, write_cloud};
use mobiscan_algorithms::mesh::read_stl;
use mobiscan_algorithms::mesh::shapes::icosphere;
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};

#[test]
fn reconstructs_to_ply_and_stl_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let truth = icosphere([0.0; 3], 0.2, 4);
    let scan = scan_mesh(
        &truth,
        &ScanConfig {
            target_points: 20_000,
            noise_sigma: Some(0.0005),
            ..ScanConfig::default()
        },
        2,
    )
    .unwrap();
    let cloud = dir.path().join("scan.ply");
    write_cloud(
        &cloud,
        &PointCloud::from_positions(scan.points),
        &WriteOptions::default(),
    )
    .unwrap();

    let ply = dir.path().join("mesh.ply");
    let json: serde_json::Value = common::json(
        processing()
            .args(["reconstruct", cloud.to_str().unwrap(), "--out"])
            .arg(&ply)
            .arg("--json"),
    );
    let stats = &json["stats"];
    assert!(stats["triangles"].as_u64().unwrap() > 1000, "{json}");
    assert_eq!(stats["boundary_edges"], 0, "{json}");
    assert!(
        std::fs::read(&ply)
            .unwrap()
            .starts_with(b"ply\nformat binary_little_endian")
    );

    let stl = dir.path().join("mesh.stl");
    common::succeeds(
        processing()
            .args([
                "reconstruct",
                cloud.to_str().unwrap(),
                "--voxel",
                "0.01",
                "--out",
            ])
            .arg(&stl),
    );
    assert!(read_stl(&stl).unwrap().triangles().len() > 1000);

    // Bad input: a one-line message naming the problem, no panic, no file.
    for (args, expect) in [
        (vec!["--out", "x.obj"], "must end in .ply or .stl"),
        (vec!["--out", "x.ply", "--voxel", "-1"], "voxel"),
        (vec!["--out", "x.ply", "--truncation", "0.5"], "truncation"),
    ] {
        let out = processing()
            .current_dir(dir.path())
            .args(["reconstruct", cloud.to_str().unwrap()])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(err.contains(expect), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    let missing = processing()
        .args(["reconstruct", "/nonexistent.ply", "--out", "x.ply"])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent.ply"));
    assert!(!dir.path().join("x.ply").exists());
}
