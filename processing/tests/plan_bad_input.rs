//! Bad missions and hand-edited plans are refused before anything moves,
//! with a one-line message naming the file and the key to change.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::processing;

use std::path::{Path, PathBuf};

use mobiscan_algorithms::plan::{PlanError, plan_mission};
use mobiscan_shared::mission::Mission;
use mobiscan_shared::plan::Plan;

fn missions_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/missions")
}

fn default_text() -> String {
    std::fs::read_to_string(missions_dir().join("default-blade.yaml")).unwrap()
}

/// Plans the default mission with one edit; returns the error message.
fn plan_error(from: &str, to: &str) -> String {
    let text = default_text();
    assert!(text.contains(from), "{from}");
    let text = text.replacen(from, to, 1);
    let dir = missions_dir();
    match Mission::from_yaml_str(&text, "edited.yaml", &dir) {
        Err(e) => e.to_string(),
        Ok(mission) => match plan_mission(&mission, "edited.yaml") {
            Err(e) => {
                let msg = e.to_string();
                assert!(
                    matches!(e, PlanError::Mission { .. } | PlanError::NoPath { .. }),
                    "{msg}"
                );
                msg
            }
            Ok(o) => panic!("planned {} views from a bad mission", o.report.views),
        },
    }
}

const POSE: &str = "pose: [1.0, 0.0, 1.1, 0.0, 1.5707963267948966, 0.0]";

#[test]
fn part_out_of_reach_is_refused() {
    // 3 m up: inside the cell in x/y, far above the arm.
    let msg = plan_error(POSE, "pose: [1.0, 0.0, 3.6, 0.0, 1.5707963267948966, 0.0]");
    assert!(msg.starts_with("edited.yaml: key `part.pose`"), "{msg}");
    assert!(msg.contains("within reach"), "{msg}");
}

#[test]
fn part_outside_the_cell_is_refused() {
    let msg = plan_error(POSE, "pose: [4.5, 0.0, 1.1, 0.0, 1.5707963267948966, 0.0]");
    assert!(msg.starts_with("edited.yaml: key `part.pose`"), "{msg}");
    assert!(msg.contains("enlarge the cell"), "{msg}");
}

#[test]
fn part_larger_than_the_stations_can_cover_is_refused() {
    // Twice the size: the upper half of a 1.6 m chord is out of reach.
    let text = default_text()
        .replacen("scale: 1.0", "scale: 2.0", 1)
        .replacen(
            POSE,
            "pose: [1.0, 0.0, 1.6, 0.0, 1.5707963267948966, 0.0]",
            1,
        );
    let mission = Mission::from_yaml_str(&text, "big.yaml", &missions_dir()).unwrap();
    let msg = plan_mission(&mission, "big.yaml").unwrap_err().to_string();
    assert!(
        msg.starts_with("big.yaml: key `planning.coverage_target`"),
        "{msg}"
    );
    assert!(msg.contains("larger than the stations can cover"), "{msg}");
    assert!(msg.contains("uncovered area lies within"), "{msg}");
}

#[test]
fn unknown_and_bad_keys_are_refused_naming_the_key() {
    let cases = [
        ("standoff: 0.30", "stand_off: 0.30", "scanner"),
        (
            "max_incidence_deg: 60",
            "max_incidence_deg: 95",
            "scanner.max_incidence_deg",
        ),
        (
            "coverage_target: 0.985",
            "coverage_target: 1.5",
            "planning.coverage_target",
        ),
        (
            "start: [-0.5, -2.0, 0.0]",
            "start: [-9.0, -2.2, 0.0]",
            "cell.start",
        ),
        (
            "model: { builtin: blade }",
            "model: { builtin: propeller }",
            "part.model",
        ),
        ("resolution: 0.05", "resolution: fine", "survey.resolution"),
    ];
    for (from, to, key) in cases {
        let msg = plan_error(from, to);
        assert!(
            msg.starts_with(&format!("edited.yaml: key `{key}")),
            "{key}: {msg}"
        );
        assert!(!msg.contains('\n'), "{msg}");
    }
}

#[test]
fn start_inside_an_obstacle_is_refused() {
    let msg = plan_error("start: [-0.5, -2.0, 0.0]", "start: [4.6, 2.2, 0.0]");
    assert!(msg.starts_with("edited.yaml: key `cell.start`"), "{msg}");
    assert!(msg.contains("move the start"), "{msg}");
}

#[test]
fn hand_edited_plans_are_refused() {
    let mission = Mission::load(missions_dir().join("default-blade.yaml")).unwrap();
    let plan = plan_mission(&mission, "default-blade.yaml").unwrap().plan;
    let text = plan.to_yaml().unwrap();
    Plan::from_yaml_str(&text, "plan.yaml").unwrap();

    // Swapped stations, a joint beyond its limit, a NaN, a teleporting base.
    let mut swapped = plan.clone();
    swapped.stations.swap(0, 1);
    let mut beyond = plan.clone();
    beyond.stations[1].sweeps[0].joints[2][1] = 2.5;
    let mut nan = plan.clone();
    nan.stations[0].pose[0] = f64::NAN;
    let mut jump = plan;
    jump.stations[2].base_path[0] = [0.0, 0.0, 0.0];
    let cases = [
        (swapped, "stations[0].id"),
        (beyond, "stations[1].sweeps[0].joints[2][1]"),
        (nan, "stations[0].pose"),
        (jump, "stations[2].base_path[0]"),
    ];
    for (edited, key) in cases {
        let text = edited.to_yaml().unwrap();
        let err = Plan::from_yaml_str(&text, "plan.yaml")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with(&format!("plan.yaml: key `{key}`")),
            "{key}: {err}"
        );
    }
    for nonsense in [
        "stations: hello",
        "version: 1\nmission: [",
        "",
        "version: 1\ncolour: red\n",
    ] {
        let err = Plan::from_yaml_str(nonsense, "plan.yaml")
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("plan.yaml: key `"), "{nonsense:?}: {err}");
    }
}

fn run_cli(mission: &Path, out: &Path) -> std::process::Output {
    processing()
        .arg("plan")
        .arg(mission)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn cli_refuses_with_one_line_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.yaml");
    let text = default_text()
        .replacen("standoff: 0.30", "standoff: 0.30\n  colour: red", 1)
        .replacen(
            "../robot-omni.yaml",
            &missions_dir()
                .join("../robot-omni.yaml")
                .display()
                .to_string(),
            1,
        );
    std::fs::write(&bad, text).unwrap();
    let out = dir.path().join("plan.yaml");
    let result = run_cli(&bad, &out);
    assert_eq!(result.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("bad.yaml") && stderr.contains("key `scanner"),
        "{stderr}"
    );
    assert!(stderr.contains("colour"), "{stderr}");
    assert!(!out.exists());
}

#[test]
fn cli_plans_the_default_mission() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("plan.yaml");
    let v: serde_json::Value = common::json(
        processing()
            .args(["plan", "--json", "--out"])
            .arg(&out)
            .arg(missions_dir().join("default-blade.yaml")),
    );
    assert!(v["predicted_coverage"].as_f64().unwrap() >= 0.98);
    assert!(v["views"].as_u64().unwrap() > 0);
    assert!(v["base_path_length_m"].as_f64().unwrap() > 0.0);
    let plan = Plan::load(&out).unwrap();
    assert_eq!(plan.summary.views as u64, v["views"].as_u64().unwrap());
}

#[test]
fn bad_blade_sizes_and_tracker_keys_are_refused_naming_the_key() {
    let text = std::fs::read_to_string(missions_dir().join("blade-20m.yaml")).unwrap();
    let cases = [
        ("span: 20.0", "span: -20.0", "part.model.blade.span"),
        (
            "thickness: [0.24, 0.15]",
            "thickness: [1.2, 0.15]",
            "part.model.blade.thickness",
        ),
        (
            "section_spacing: 0.05",
            "section_spacing: 0.00001",
            "part.model.blade.section_spacing",
        ),
        ("span: 20.0", "spam: 20.0", "part"),
        ("range: 10.0", "range: 1.0", "tracker.min_range"),
        ("min_targets: 6", "min_targets: 2", "tracker.min_targets"),
        ("min_targets: 6", "min_targets: 60", "tracker.targets"),
        ("keep_out: 1.0", "keep_away: 1.0", "tracker"),
    ];
    for (from, to, key) in cases {
        assert!(text.contains(from), "{from}");
        let edited = text.replacen(from, to, 1);
        let msg = Mission::from_yaml_str(&edited, "edited.yaml", &missions_dir())
            .unwrap_err()
            .to_string();
        assert!(msg.starts_with("edited.yaml"), "{key}: {msg}");
        assert!(msg.contains(key), "{key}: {msg}");
    }
}

#[test]
fn a_tracker_too_short_for_the_cell_is_refused_naming_the_station() {
    // The default blade with a tracker whose range reaches no station.
    let text = default_text().replacen(
        "survey:",
        "tracker:\n  range: 2.0\n  min_range: 1.5\n  min_targets: 3\n  targets: [[-1.0, -2.9, 1.0], [0.0, -2.9, 1.0], [1.0, -2.9, 2.0], [2.0, -2.9, 1.0]]\n\nsurvey:",
        1,
    );
    let mission = Mission::from_yaml_str(&text, "edited.yaml", &missions_dir()).unwrap();
    let msg = plan_mission(&mission, "edited.yaml")
        .unwrap_err()
        .to_string();
    assert!(msg.starts_with("edited.yaml: key `tracker`"), "{msg}");
    assert!(msg.contains("station") || msg.contains("targets"), "{msg}");
}
