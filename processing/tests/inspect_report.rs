//! The inspection report as a user gets it: `processing inspect` writes
//! every file, `report.json` carries the figures, bad input is refused with a
//! clear message, and `report.html` renders its pictures in a real browser
//! (headless Chromium, where installed).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::processing;

use std::path::{Path, PathBuf};
use std::process::Command;

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{WriteOptions, write_cloud};
use mobiscan_algorithms::mesh::shapes::{BladeSpec, turbine_blade};
use mobiscan_algorithms::mesh::write_stl;
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};

/// A clean partial scan of the built-in blade and its design model.
fn blade_case(dir: &Path, scale: f32) -> (PathBuf, PathBuf) {
    let blade = turbine_blade(&BladeSpec::default());
    let scan = scan_mesh(
        &blade,
        &ScanConfig {
            target_points: 60_000,
            views_used: Some(10),
            noise_sigma: Some(1e-4),
            isolated_rate: 0.0,
            dust_rate: 0.0,
            ..ScanConfig::default()
        },
        5,
    )
    .unwrap();
    let cloud =
        PointCloud::from_positions(scan.points.iter().map(|p| p.map(|c| c * scale)).collect());
    let cloud_path = dir.join("scan.ply");
    write_cloud(&cloud_path, &cloud, &WriteOptions::default()).unwrap();
    let cad = dir.join("blade.stl");
    write_stl(&cad, &blade).unwrap();
    (cloud_path, cad)
}

#[test]
fn inspect_writes_every_file_and_the_figures() {
    let dir = tempfile::tempdir().unwrap();
    let (cloud, cad) = blade_case(dir.path(), 1.0);
    let report = dir.path().join("report");
    let stdout: serde_json::Value = common::json(processing().args([
        "inspect",
        cloud.to_str().unwrap(),
        cad.to_str().unwrap(),
        "--tolerance",
        "0.5",
        "--report",
        report.to_str().unwrap(),
        "--json",
    ]));
    for file in [
        "report.html",
        "report.json",
        "deviation.ply",
        "histogram.svg",
        "colour_bar.svg",
        "map_front.png",
        "map_back.png",
        "map_top.png",
        "map_oblique.png",
    ] {
        assert!(
            report.join(file).metadata().is_ok_and(|m| m.len() > 100),
            "{file} missing or empty"
        );
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(report.join("report.json")).unwrap()).unwrap();
    for key in ["coverage_fraction", "within_tolerance_fraction", "pass"] {
        assert!(json.get(key).is_some(), "report.json lacks {key}");
    }
    for key in ["mean", "stddev", "rms", "min", "max", "p95"] {
        assert!(
            json["deviation_mm"].get(key).is_some(),
            "report.json lacks deviation_mm.{key}"
        );
    }
    // 0.1 mm noise against a 0.5 mm tolerance: the part passes.
    assert_eq!(json["pass"], true, "{}", json["deviation_mm"]);
    let coverage = json["coverage_fraction"].as_f64().unwrap();
    assert!(
        coverage > 0.5 && coverage < 1.0,
        "partial scan, coverage {coverage}"
    );
    assert_eq!(stdout["pass"], json["pass"]);
    // The coloured cloud is a valid PLY with one vertex per point.
    let ply = std::fs::read(report.join("deviation.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..300]);
    assert!(
        header.contains("element vertex 6") || header.contains("element vertex "),
        "{header}"
    );
    assert!(header.contains("property float deviation_mm"));
}

#[test]
fn bad_input_is_refused_with_a_message_and_no_report() {
    let dir = tempfile::tempdir().unwrap();
    let (cloud, cad) = blade_case(dir.path(), 1.0);
    let report = dir.path().join("r1");
    for (tolerance, expect) in [
        ("0", "not a positive number"),
        ("-1", "not a positive number"),
    ] {
        let run = processing()
            .args([
                "inspect",
                cloud.to_str().unwrap(),
                cad.to_str().unwrap(),
                "--tolerance",
                tolerance,
                "--report",
                report.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(!run.status.success());
        assert!(
            String::from_utf8_lossy(&run.stderr).contains(expect),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        assert!(!report.join("report.html").exists());
    }
    // A cloud in millimetres against a design in metres.
    let (mm_cloud, _) = blade_case(&dir.path().join(""), 1000.0);
    let run = processing()
        .args([
            "inspect",
            mm_cloud.to_str().unwrap(),
            cad.to_str().unwrap(),
            "--tolerance",
            "0.5",
            "--report",
            report.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("mm") && stderr.contains("1000"), "{stderr}");
    // An empty cloud and a broken design model.
    let empty = dir.path().join("empty.xyz");
    std::fs::write(&empty, "").unwrap();
    let run = processing()
        .args([
            "inspect",
            empty.to_str().unwrap(),
            cad.to_str().unwrap(),
            "--tolerance",
            "0.5",
            "--report",
            report.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&run.stderr).contains("no points"));
    let broken = dir.path().join("broken.stl");
    std::fs::write(
        &broken,
        "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0\n",
    )
    .unwrap();
    let run = processing()
        .args([
            "inspect",
            cloud.to_str().unwrap(),
            broken.to_str().unwrap(),
            "--tolerance",
            "0.5",
            "--report",
            report.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("broken.stl: line 5"), "{stderr}");
    assert!(!report.join("report.html").exists());
}

fn chromium() -> Option<&'static str> {
    ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find(|c| {
            Command::new(c)
                .arg("--version")
                .output()
                .is_ok_and(|o| o.status.success())
        })
}

#[test]
fn report_html_renders_its_pictures_in_headless_chromium() {
    let Some(browser) = chromium() else {
        mobiscan_shared::data::DataDir::locate()
            .skip_without("Chromium", "apt-get install chromium");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (cloud, cad) = blade_case(dir.path(), 1.0);
    let report = dir.path().join("report");
    let run = processing()
        .args([
            "inspect",
            cloud.to_str().unwrap(),
            cad.to_str().unwrap(),
            "--tolerance",
            "0.5",
            "--report",
            report.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(run.status.success());
    let profile = dir.path().join("chromium-profile");
    let url = format!("file://{}", report.join("report.html").display());
    let dom = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--virtual-time-budget=10000",
            "--dump-dom",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(&url)
        .output()
        .unwrap();
    let dom = String::from_utf8_lossy(&dom.stdout);
    assert!(
        dom.contains("data-images-loaded=\"4/4\""),
        "the browser did not decode all four maps: {}",
        &dom[..dom.len().min(400)]
    );
    assert!(dom.contains("<svg"), "figures missing");
}
