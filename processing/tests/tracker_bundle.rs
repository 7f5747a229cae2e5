//! `processing tracker-bundle`: the tracker stations of a simulated cell
//! tied into one world, a knocked target found, bad files named.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::{json, processing};

#[test]
fn a_simulated_cell_is_solved_and_the_knocked_target_left_out() {
    let dir = tempfile::tempdir().unwrap();
    let obs = dir.path().join("observations.csv");
    let nominals = dir.path().join("nominals.csv");
    let out = dir.path().join("bundle.json");
    let summary = json(
        processing()
            .arg("tracker-bundle")
            .arg(&obs)
            .arg(&nominals)
            .args([
                "--simulate",
                "4",
                "--seed",
                "3",
                "--move-target",
                "7:1:0,1.0,0",
            ])
            .arg("--out")
            .arg(&out)
            .arg("--json"),
    );
    assert_eq!(summary["left_out"], serde_json::json!(["T07"]));
    assert_eq!(summary["stations"].as_array().unwrap().len(), 4);
    let sigma0 = summary["sigma0"].as_f64().unwrap();
    assert!((0.7..1.3).contains(&sigma0), "σ₀ {sigma0}");
    // The nominals are 2 mm off the truth: the datum fit says so.
    let datum = summary["datum_rms_m"].as_f64().unwrap();
    assert!((1e-3..6e-3).contains(&datum), "{datum}");
    for s in summary["stations"].as_array().unwrap().iter().skip(1) {
        let sigma = s["sigma_m"].as_f64().unwrap();
        assert!(sigma > 0.0 && sigma < 50e-6, "{s}");
    }
    // The file written is the same solution.
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(written, summary);
    // The files are the tracker software's CSV: a header, then rows.
    let text = std::fs::read_to_string(&obs).unwrap();
    assert!(text.starts_with("station,target,x_m,y_m,z_m\n"));
}

#[test]
fn a_malformed_observation_names_its_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let obs = dir.path().join("obs.csv");
    let nominals = dir.path().join("nominals.csv");
    std::fs::write(&nominals, "target,x_m,y_m,z_m\nA,0,0,0\n").unwrap();
    std::fs::write(&obs, "station,target,x_m,y_m,z_m\nS1,A,1,2\n").unwrap();
    let out = processing()
        .arg("tracker-bundle")
        .arg(&obs)
        .arg(&nominals)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("obs.csv:2:") && stderr.contains("expected 3 numbers"),
        "{stderr}"
    );
    // Too few targets for a station is named too.
    std::fs::write(&obs, "S1,A,1,2,3\n").unwrap();
    let out = processing()
        .arg("tracker-bundle")
        .arg(&obs)
        .arg(&nominals)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("`S1` sees 1 usable reference targets"),
        "{stderr}"
    );
}
