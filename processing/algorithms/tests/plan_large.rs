//! The 20 m blade mission (`config/missions/blade-20m.yaml`) plans at
//! scale: over a hundred views from tens of stations, more controller
//! steps than the old 255-step cap, and a tracker layout in which every
//! sweep's marker is in range and in line of sight of its tracker station,
//! with the fewest moves for the station order and every tracker station
//! tied into the reference targets.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::PathBuf;

use mobiscan_algorithms::mesh::shapes::{BladeSpec, turbine_blade};
use mobiscan_algorithms::plan::plan_mission;
use mobiscan_algorithms::plan::tracker::{RobotBody, sees_marker};
use mobiscan_shared::mission::Mission;
use mobiscan_shared::plan::Plan;
use mobiscan_shared::pose::Pose3;

fn mission_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../config/missions/blade-20m.yaml")
}

#[test]
fn the_built_in_blade_takes_the_missions_size() {
    let mission = Mission::load(mission_path()).unwrap();
    let params = mission.part.model.blade().unwrap();
    let blade = turbine_blade(&BladeSpec::from(&params));
    let (lo, hi) = blade.bounds();
    assert!(
        (hi[2] - lo[2] - 20.0).abs() < 1e-9,
        "span {}",
        hi[2] - lo[2]
    );
    // The chord (leading to trailing edge: the widest extent of an
    // aerofoil) tapers from 1.8 m at the root to 0.5 m at the tip.
    let chord_at = |z: f64| {
        let ring: Vec<_> = blade
            .vertices()
            .iter()
            .filter(|v| (v[2] - z).abs() < 1e-9)
            .collect();
        assert!(ring.len() > 100, "{} vertices at z = {z}", ring.len());
        let mut widest = 0.0_f64;
        for a in &ring {
            for b in &ring {
                widest = widest.max((a[0] - b[0]).hypot(a[1] - b[1]));
            }
        }
        widest
    };
    assert!((chord_at(0.0) - 1.8).abs() < 0.01, "{}", chord_at(0.0));
    assert!((chord_at(20.0) - 0.5).abs() < 0.01, "{}", chord_at(20.0));
}

#[test]
fn the_20m_blade_plans_with_tracker_relocations() {
    let file = mission_path();
    let mission = Mission::load(&file).unwrap();
    let outcome = plan_mission(&mission, &file.display().to_string()).unwrap();
    let plan = &outcome.plan;
    let s = &plan.summary;
    eprintln!("{:#?}", outcome.report);

    assert!(s.views >= 100, "{} views", s.views);
    assert!(s.stations >= 20, "{} stations", s.stations);
    assert!(s.predicted_coverage >= mission.planning.coverage_target);
    assert!(plan.controller_steps() > 255, "{}", plan.controller_steps());
    // The plan file round-trips and validates (indices, counts).
    let again = Plan::from_yaml_str(&plan.to_yaml().unwrap(), "again").unwrap();
    assert_eq!(&again, plan);

    // At least three tracker stations, each measuring enough targets and
    // predicted within the bundle's reach.
    let spec = mission.tracker.as_ref().unwrap();
    assert!(
        plan.tracker_stations.len() >= 3,
        "{:?}",
        plan.tracker_stations
    );
    assert_eq!(s.tracker_relocations, plan.tracker_stations.len() - 1);
    for t in &plan.tracker_stations {
        assert!(t.targets.len() >= spec.min_targets, "{t:?}");
        assert!(
            t.predicted_sigma_m.is_finite() && t.predicted_sigma_m < 0.2e-3,
            "{t:?}"
        );
    }

    // Every marker position of every sweep is followed by its station's
    // tracker: in range, clear of the blade and of the base.
    let part = outcome.part.to_query().unwrap();
    let body = RobotBody {
        footprint: outcome.robot.footprint,
        height: outcome.robot.base_from_arm.translation.vector.z,
        marker_from_scanner: outcome.robot.marker_from_scanner,
    };
    let scanner_from_marker = body.marker_from_scanner.inverse();
    let mut checked = 0;
    for st in &plan.stations {
        let t = &plan.tracker_stations[st.tracker_station.unwrap()];
        for sw in &st.sweeps {
            for pose in [sw.world_from_scanner_start, sw.world_from_scanner_end] {
                let m = (Pose3::from_xyz_rpy(pose).to_isometry() * scanner_from_marker)
                    .translation
                    .vector;
                assert!(
                    sees_marker(spec, &part, &body, st.pose, t.position, [m.x, m.y, m.z]),
                    "station {} sweep {}: tracker {} at {:?} does not see the marker at {m:?}",
                    st.id,
                    sw.view,
                    t.id,
                    t.position
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 2 * s.views);

    // The tracker never returns to a station it left: with the greedy
    // longest-run choice, each tracker station serves one run of stations.
    let mut runs: Vec<usize> = plan
        .stations
        .iter()
        .map(|st| st.tracker_station.unwrap())
        .collect();
    runs.dedup();
    assert_eq!(runs, (0..plan.tracker_stations.len()).collect::<Vec<_>>());
}

#[test]
fn the_demo_arm_cannot_reach_the_20m_blades_root_and_says_so() {
    let file = mission_path();
    let text = std::fs::read_to_string(&file).unwrap().replace(
        "config: ../robot-omni-xl.yaml",
        "config: ../robot-omni.yaml",
    );
    let mission =
        Mission::from_yaml_str(&text, "blade-20m-demo-arm.yaml", file.parent().unwrap()).unwrap();
    let msg = plan_mission(&mission, "blade-20m-demo-arm.yaml")
        .unwrap_err()
        .to_string();
    assert!(msg.contains("planning.coverage_target"), "{msg}");
    let share: f64 = msg
        .split("at most ")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{msg}"));
    // Measured 69.7 %: the root's upper and lower thirds are out of reach.
    assert!(share < 75.0, "{msg}");
}
