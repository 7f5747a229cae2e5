//! The default blade mission plans to the coverage target with reachable,
//! collision-free sweeps and collision-free base paths inside the cell.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::PathBuf;

use mobiscan_algorithms::plan::plan_mission;
use mobiscan_shared::mission::Mission;
use mobiscan_shared::plan::Plan;
use mobiscan_shared::pose::Pose3;

fn mission_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../config/missions/default-blade.yaml")
}

#[test]
fn default_blade_plan_meets_every_promise() {
    let file = mission_path();
    let mission = Mission::load(&file).unwrap();
    let outcome = plan_mission(&mission, &file.display().to_string()).unwrap();
    let plan = &outcome.plan;
    let r = &outcome.report;
    eprintln!("{r:#?}");

    // Coverage: at least the target (98.5 % in the mission, ≥ 98 % promised).
    assert!(
        plan.summary.predicted_coverage >= 0.98,
        "{}",
        plan.summary.predicted_coverage
    );
    assert!(plan.summary.predicted_coverage >= mission.planning.coverage_target);
    assert!(r.coverable >= plan.summary.predicted_coverage);
    assert_eq!(
        plan.summary.views,
        plan.stations.iter().map(|s| s.sweeps.len()).sum::<usize>()
    );
    assert!(
        plan.summary.min_view_overlap >= mission.planning.overlap - 1e-9,
        "{}",
        plan.summary.min_view_overlap
    );

    // Every IK waypoint reproduces its scanner pose by forward kinematics:
    // the sweep starts and ends where the coverage model put the scanner.
    let robot = &outcome.robot;
    for st in &plan.stations {
        let world_from_arm = robot.world_from_arm(st.pose);
        for sw in &st.sweeps {
            let limits = robot.arm.limits();
            assert!(
                sw.joints
                    .iter()
                    .chain(&sw.approach)
                    .all(|q| limits.contains(q))
            );
            for (q, want) in [
                (sw.joints.first().unwrap(), sw.world_from_scanner_start),
                (sw.joints.last().unwrap(), sw.world_from_scanner_end),
            ] {
                let got = robot.world_from_scanner(&world_from_arm, q);
                let want = Pose3::from_xyz_rpy(want).to_isometry();
                let dp = (got.translation.vector - want.translation.vector).norm();
                let da = got.rotation.angle_to(&want.rotation);
                assert!(
                    dp < 1e-6 && da < 1e-6,
                    "station {} view {}: {dp} m, {da} rad",
                    st.id,
                    sw.view
                );
            }
            // The Cartesian line ends where the last waypoint puts the flange.
            let end = robot
                .arm
                .base_from_flange(sw.joints.last().unwrap())
                .translation
                .vector;
            let e = sw.flange_end_in_arm;
            assert!((end - nalgebra::Vector3::new(e[0], e[1], e[2])).norm() < 1e-9);
        }
    }

    // Stations inside the cell, base paths clear of the grid's obstacles.
    let c = &mission.cell;
    for st in &plan.stations {
        assert!(
            st.pose[0] > c.min[0]
                && st.pose[0] < c.max[0]
                && st.pose[1] > c.min[1]
                && st.pose[1] < c.max[1]
        );
        let path: Vec<[f64; 2]> = st.base_path.iter().map(|w| [w[0], w[1]]).collect();
        assert!(
            outcome.grid.path_is_clear(&path, outcome.drive_radius),
            "station {} path",
            st.id
        );
    }

    // The plan survives its own validation through YAML, and against the arm.
    let text = plan.to_yaml().unwrap();
    let again = Plan::from_yaml_str(&text, "plan.yaml").unwrap();
    again.check_arm(&robot.arm, "plan.yaml").unwrap();
    assert_eq!(again.stations.len(), plan.stations.len());
}
