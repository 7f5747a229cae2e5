//! YAML resource budgets: expansion bombs, deep nesting and oversized
//! files are refused with a one-line error naming the file, by every
//! loader shared offers (robot configuration, mission, plan, survey log).
#![cfg(feature = "config")]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::Path;

use mobiscan_shared::config::{
    MAX_YAML_BYTES, MAX_YAML_DEPTH, MAX_YAML_REPLAYED_EVENTS, RobotConfig, yaml_options,
};
use mobiscan_shared::mission::{Mission, SurveyLog};
use mobiscan_shared::plan::Plan;
use serde::Deserialize;

/// "Billion laughs": nine levels of ten aliases each, 10^9 leaves once
/// expanded, in under a kilobyte.
fn billion_laughs(top_key: &str) -> String {
    let mut s = String::from("l0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]\n");
    for level in 1..9 {
        let prev = format!("*l{}", level - 1);
        let list = [prev.as_str(); 10].join(", ");
        s.push_str(&format!("l{level}: &l{level} [{list}]\n"));
    }
    s.push_str(&format!("{top_key}: *l8\n"));
    s
}

/// A tree that takes any YAML, so that aliases really are expanded.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
#[allow(dead_code)] // Only the shape matters: the test deserialises, never reads.
enum Node {
    Scalar(String),
    List(Vec<Node>),
    Map(std::collections::BTreeMap<String, Node>),
}

fn leaves(n: &Node) -> u64 {
    match n {
        Node::Scalar(_) => 1,
        Node::List(v) => v.iter().map(leaves).sum(),
        Node::Map(m) => m.values().map(leaves).sum(),
    }
}

#[test]
fn an_untyped_reader_with_the_budget_stops_expanding_a_bomb() {
    let bomb = billion_laughs("bomb");
    assert!(bomb.len() < 1024);
    let parsed: Result<Node, _> = serde_saphyr::from_str_with_options(&bomb, yaml_options());
    match parsed {
        Err(e) => {
            let message = e.to_string();
            eprintln!("bomb refused: {}", message.lines().next().unwrap_or(""));
            assert!(
                message.contains("budget") || message.contains("alias"),
                "{message}"
            );
        }
        // Should the parser ever stop earlier, what it built stays small.
        Ok(tree) => assert!(leaves(&tree) <= MAX_YAML_REPLAYED_EVENTS as u64),
    }
    // The same budget leaves a modest use of aliases alone.
    let fine = "a: &a [p, q, r]\nb: [*a, *a, *a]\n";
    let tree: Node = serde_saphyr::from_str_with_options(fine, yaml_options()).unwrap();
    assert_eq!(leaves(&tree), 12);
}

#[test]
fn every_loader_refuses_a_bomb_with_a_one_line_error() {
    // Put the bomb where each schema expects a list, so that the typed
    // reader starts to expand it before any type error could stop it.
    type Loader = Box<dyn Fn(&str) -> Result<(), String>>;
    let cases: Vec<(&str, Loader)> = vec![
        (
            "cycle",
            Box::new(|t| {
                RobotConfig::from_yaml_str(t, "robot.yaml")
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
        ),
        (
            "scans",
            Box::new(|t| {
                SurveyLog::from_yaml_str(t, "survey.yaml")
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
        ),
        (
            "stations",
            Box::new(|t| {
                Plan::from_yaml_str(t, "PLAN.yaml")
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
        ),
        (
            "part",
            Box::new(|t| {
                Mission::from_yaml_str(t, "mission.yaml", Path::new("."))
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
        ),
    ];
    for (key, load) in cases {
        let err = load(&billion_laughs(key)).expect_err("a bomb must not load");
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.contains(".yaml"), "the error names the file: {err}");
    }
}

#[test]
fn deep_nesting_is_refused_without_exhausting_the_stack() {
    let depth = 100_000;
    let deep = format!("cycle: {}{}\n", "[".repeat(depth), "]".repeat(depth));
    let err = RobotConfig::from_yaml_str(&deep, "deep.yaml").unwrap_err();
    assert!(err.to_string().starts_with("deep.yaml: "), "{err}");
    // Just past the budget, in block style, untyped: the depth budget itself.
    let mut block = String::new();
    for level in 0..=MAX_YAML_DEPTH {
        block.push_str(&"  ".repeat(level));
        block.push_str("k:\n");
    }
    block.push_str(&"  ".repeat(MAX_YAML_DEPTH + 1));
    block.push_str("v\n");
    let parsed: Result<Node, _> = serde_saphyr::from_str_with_options(&block, yaml_options());
    assert!(
        parsed.is_err(),
        "{} levels must be refused",
        MAX_YAML_DEPTH + 1
    );
}

#[test]
fn an_oversized_file_is_refused_before_parsing() {
    let mut text = String::from("# ");
    text.push_str(&"x".repeat(MAX_YAML_BYTES));
    let err = RobotConfig::from_yaml_str(&text, "huge.yaml").unwrap_err();
    let message = err.to_string();
    assert!(message.starts_with("huge.yaml: "), "{message}");
    assert!(message.contains(&MAX_YAML_BYTES.to_string()), "{message}");

    // From disk, the loader reads no more than the budget plus one byte.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.yaml");
    std::fs::write(&path, &text).unwrap();
    let err = Plan::load(&path).unwrap_err();
    assert!(err.to_string().contains("more than"), "{err}");
    let err = RobotConfig::load(&path).unwrap_err();
    assert!(err.to_string().contains("more than"), "{err}");
}

#[test]
fn the_checked_in_files_load_within_the_budgets() {
    RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "robot.yaml").unwrap();
    let missions = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/missions");
    let mut seen = 0;
    for entry in std::fs::read_dir(&missions).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "yaml") {
            // Validation may need data files; the budget must not be what fails.
            if let Err(e) = Mission::load(&path) {
                assert!(!e.to_string().contains("budget"), "{e}");
            }
            seen += 1;
        }
    }
    assert!(seen > 0, "no missions in {}", missions.display());
}
