//! `processing calibrate-hand-eye`: simulated data (seeded, with truth) is
//! solved to within the tracker's noise; bad data files fail with one line
//! naming the file and line.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::processing;

#[test]
fn simulated_calibration_is_within_tracker_noise_of_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("he.txt");
    let v: serde_json::Value =
        common::json(processing().arg("calibrate-hand-eye").arg(&data).args([
            "--simulate",
            "30",
            "--seed",
            "7",
            "--json",
        ]));
    assert_eq!(v["stations"], 30);
    // Tracker noise 0.05 mm / 0.1 mrad per axis over 30 stations.
    let e = &v["error_vs_truth"];
    assert!(e["translation_mm"].as_f64().unwrap() < 0.1, "{e}");
    assert!(e["rotation_mrad"].as_f64().unwrap() < 0.2, "{e}");
    // The residual reflects the noise that was put in, not zero.
    let rms = v["rms_translation_mm"].as_f64().unwrap();
    assert!(rms > 0.02 && rms < 0.3, "{rms}");
    // marker_from_scanner follows from the flange mount in the data: the
    // example configuration's [0, 0.06, -0.03].
    let t = &v["marker_from_scanner"]["translation_m"];
    for (k, want) in [0.0, 0.06, -0.03].iter().enumerate() {
        assert!((t[k].as_f64().unwrap() - want).abs() < 1e-4, "{t}");
    }
    // The same data again gives the same answer (seeded, deterministic).
    let again = processing()
        .arg("calibrate-hand-eye")
        .arg(&data)
        .arg("--json")
        .output()
        .unwrap();
    let w: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(v["flange_from_marker"], w["flange_from_marker"]);
}

#[test]
fn bad_data_fails_with_one_line_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("# ok\npair 1 2 3\n", ":2: `pair` needs 14 numbers, got 3"),
        (
            "pair 0 0 0 0 0 0 1 0 0 0 0 0 0 nan\n",
            ":1: value 14 (`nan`) is not a finite number",
        ),
        (
            "pair 0 0 0 0 0 0 2 0 0 0 0 0 0 1\n",
            ":1: quaternion norm 2.000000 is not 1",
        ),
        ("station 1\n", ":1: unknown record `station`"),
        (
            "pair 0 0 0 0 0 0 1 0 0 0 0 0 0 1\n",
            "at least 3 stations, got 1",
        ),
    ];
    for (text, want) in cases {
        let path = dir.path().join("bad.txt");
        std::fs::write(&path, text).unwrap();
        let out = processing()
            .arg("calibrate-hand-eye")
            .arg(&path)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1));
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.contains("bad.txt") && err.contains(want), "{err}");
    }
    let missing = processing()
        .args(["calibrate-hand-eye", "/nonexistent/he.txt"])
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(1));
}
