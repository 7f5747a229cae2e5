//! `processing denoise` as a user runs it: JSON figures, kept indices, bad
//! input, and agreement with PCL and Open3D where they are installed.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::processing;

use std::path::{Path, PathBuf};
use std::process::Command;

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{ReadOptions, WriteOptions, read_cloud, write_cloud};
use mobiscan_algorithms::mesh::shapes::{BladeSpec, turbine_blade};
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};
use mobiscan_shared::data::DataDir;

fn sample(dir: &Path) -> PathBuf {
    let scan = scan_mesh(
        &turbine_blade(&BladeSpec::default()),
        &ScanConfig {
            target_points: 30_000,
            ..ScanConfig::default()
        },
        3,
    )
    .unwrap();
    let path = dir.join("sample.ply");
    write_cloud(
        &path,
        &PointCloud::from_positions(scan.points),
        &WriteOptions::default(),
    )
    .unwrap();
    path
}

#[test]
fn json_summary_and_kept_indices_describe_the_output() {
    let dir = tempfile::tempdir().unwrap();
    let input = sample(dir.path());
    let output = dir.path().join("clean.pcd");
    let kept = dir.path().join("kept.txt");
    let summary: serde_json::Value = common::json(
        processing()
            .args([
                "denoise",
                input.to_str().unwrap(),
                output.to_str().unwrap(),
                "--k",
                "12",
                "--std-ratio",
                "1.5",
            ])
            .args(["--kept-indices", kept.to_str().unwrap(), "--json"]),
    );
    for key in [
        "points_in",
        "points_out",
        "k",
        "std_ratio",
        "mean",
        "stddev",
        "threshold",
        "seconds",
    ] {
        assert!(summary.get(key).is_some(), "missing {key} in {summary}");
    }
    assert_eq!(summary["k"], 12);
    let points_out = summary["points_out"].as_u64().unwrap();
    assert!(points_out < summary["points_in"].as_u64().unwrap());
    let mean = summary["mean"].as_f64().unwrap();
    let sd = summary["stddev"].as_f64().unwrap();
    assert!((summary["threshold"].as_f64().unwrap() - (mean + 1.5 * sd)).abs() < 1e-12);
    let indices: Vec<u32> = std::fs::read_to_string(&kept)
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    assert_eq!(indices.len() as u64, points_out);
    assert!(indices.windows(2).all(|w| w[0] < w[1]));
    // The output holds exactly the kept points, in order.
    let original = read_cloud(&input, &ReadOptions::default()).unwrap().cloud;
    let cleaned = read_cloud(&output, &ReadOptions::default()).unwrap().cloud;
    assert_eq!(cleaned.positions(), original.select(&indices).positions());
}

#[test]
fn auto_reports_the_parameters_it_chose() {
    let dir = tempfile::tempdir().unwrap();
    let input = sample(dir.path());
    let output = dir.path().join("auto.xyz");
    let summary: serde_json::Value = common::json(processing().args([
        "denoise",
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--auto",
        "--json",
    ]));
    assert_eq!(summary["auto"], true);
    assert!(summary["std_ratio"].as_f64().unwrap().is_finite());
    assert!(summary["points_out"].as_u64().unwrap() > 0);
}

#[test]
fn bad_input_gives_one_line_naming_the_file_and_position() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("cut.ply");
    let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
    bytes.extend_from_slice(&[0u8; 100]);
    std::fs::write(&input, &bytes).unwrap();
    let out = dir.path().join("out.ply");
    let run = processing()
        .args(["denoise", input.to_str().unwrap(), out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("cut.ply: byte"), "{stderr}");
    assert!(!out.exists());
    // A cloud too small for k.
    let tiny = dir.path().join("tiny.xyz");
    std::fs::write(&tiny, "0 0 0\n1 0 0\n").unwrap();
    let run = processing()
        .args([
            "denoise",
            tiny.to_str().unwrap(),
            out.to_str().unwrap(),
            "--k",
            "5",
        ])
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("tiny.xyz") && stderr.contains("at least 6"),
        "{stderr}"
    );
}

fn have(program: &str, args: &[&str]) -> bool {
    Command::new(program)
        .args(args)
        .output()
        .is_ok_and(|o| o.status.success())
}

fn kept_indices(input: &Path, dir: &Path, mode: &str, k: &str, ratio: &str) -> Vec<u32> {
    let kept = dir.join(format!("kept-{mode}.txt"));
    let out = dir.join(format!("out-{mode}.ply"));
    common::succeeds(
        processing()
            .args([
                "denoise",
                input.to_str().unwrap(),
                out.to_str().unwrap(),
                "--mode",
                mode,
                "--k",
                k,
                "--std-ratio",
                ratio,
            ])
            .args(["--kept-indices", kept.to_str().unwrap()]),
    );
    std::fs::read_to_string(kept)
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect()
}

/// Every real scan in the data (the README says the modes agree with PCL and
/// Open3D on every one): the ten bunny range scans and the six PCL scenes.
/// Not the bunny's `bun_zipper*.ply`, which are reconstructed meshes, not
/// scans. The largest, office1 (254 k finite points), takes PCL about 1 s.
const REAL_SCANS: &[&str] = &[
    "stanford_bunny_scans/bun000.ply",
    "stanford_bunny_scans/bun045.ply",
    "stanford_bunny_scans/bun090.ply",
    "stanford_bunny_scans/bun180.ply",
    "stanford_bunny_scans/bun270.ply",
    "stanford_bunny_scans/bun315.ply",
    "stanford_bunny_scans/chin.ply",
    "stanford_bunny_scans/ear_back.ply",
    "stanford_bunny_scans/top2.ply",
    "stanford_bunny_scans/top3.ply",
    "pcl_scenes/milk.pcd",
    "pcl_scenes/office1.pcd",
    "pcl_scenes/room_scan1.pcd",
    "pcl_scenes/room_scan2.pcd",
    "pcl_scenes/table_scene_lms400_downsampled.pcd",
    "pcl_scenes/table_scene_mug_stereo_textured.pcd",
];

#[test]
fn pcl_mode_reproduces_pcl_outlier_removal_point_for_point() {
    if !have("pcl_outlier_removal", &[]) && !Path::new("/usr/bin/pcl_outlier_removal").exists() {
        DataDir::locate().skip_without("pcl_outlier_removal", "apt-get install pcl-tools");
        return;
    }
    let data = DataDir::locate();
    let dir = tempfile::tempdir().unwrap();
    for file in REAL_SCANS {
        let Some(path) = data.require(file) else {
            continue;
        };
        // PCL reads PCD only: hand it our finite points, bit for bit, as a flat cloud.
        let cloud = read_cloud(&path, &ReadOptions::default()).unwrap().cloud;
        let input = dir.path().join("in.pcd");
        write_cloud(&input, &cloud, &WriteOptions::default()).unwrap();
        let pcl_out = dir.path().join("pcl.pcd");
        let status = Command::new("pcl_outlier_removal")
            .args([
                input.to_str().unwrap(),
                pcl_out.to_str().unwrap(),
                "-method",
                "statistical",
                "-mean_k",
                "50",
                "-std_dev_mul",
                "1.0",
            ])
            .output()
            .unwrap();
        assert!(
            status.status.success(),
            "pcl_outlier_removal failed on {file}"
        );
        let pcl_kept = read_cloud(&pcl_out, &ReadOptions::default()).unwrap().cloud;
        let ours = kept_indices(&input, dir.path(), "pcl", "50", "1.0");
        let ours_cloud = cloud.select(&ours);
        assert_eq!(
            ours_cloud.positions(),
            pcl_kept.positions(),
            "{file}: kept sets differ"
        );
    }
}

#[test]
fn open3d_mode_reproduces_open3d_point_for_point() {
    let probe = Command::new("python3")
        .args(["-c", "import open3d"])
        .output();
    if !probe.is_ok_and(|o| o.status.success()) {
        DataDir::locate().skip_without("Open3D", "pip install open3d-cpu");
        return;
    }
    let data = DataDir::locate();
    let dir = tempfile::tempdir().unwrap();
    for file in REAL_SCANS {
        let Some(path) = data.require(file) else {
            continue;
        };
        let ours = kept_indices(&path, dir.path(), "open3d", "20", "2.0");
        let script = "import sys, open3d as o3d\npc = o3d.io.read_point_cloud(sys.argv[1], remove_nan_points=True, remove_infinite_points=True)\n_, ind = pc.remove_statistical_outlier(20, 2.0)\nprint('\\n'.join(map(str, ind)))\n";
        let run =
            common::succeeds(Command::new("python3").args(["-c", script, path.to_str().unwrap()]));
        let theirs: Vec<u32> = String::from_utf8_lossy(&run.stdout)
            .lines()
            .filter(|l| !l.is_empty())
            .map(|l| l.trim().parse().unwrap())
            .collect();
        assert_eq!(ours, theirs, "{file}: kept sets differ");
    }
}
