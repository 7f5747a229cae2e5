//! The second example mission plans the turbine-blade STL from the test
//! data (skipped with a message when the data is absent).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::PathBuf;

use mobiscan_algorithms::plan::plan_mission;
use mobiscan_shared::data::DataDir;
use mobiscan_shared::mission::Mission;
use mobiscan_shared::plan::Plan;

#[test]
fn turbine_blade_stl_mission_plans() {
    if DataDir::locate()
        .require("cad_models/jigsaw_blade.stl")
        .is_none()
    {
        return;
    }
    let file = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/missions/turbine-blade-stl.yaml");
    let mission = Mission::load(&file).unwrap();
    let outcome = plan_mission(&mission, "turbine-blade-stl.yaml").unwrap();
    let s = &outcome.plan.summary;
    eprintln!("{:#?}", outcome.report);
    assert!(s.predicted_coverage >= mission.planning.coverage_target);
    assert!(s.views > 10 && s.stations > 1);
    let c = &mission.cell;
    for st in &outcome.plan.stations {
        assert!(
            st.pose[0] > c.min[0]
                && st.pose[0] < c.max[0]
                && st.pose[1] > c.min[1]
                && st.pose[1] < c.max[1]
        );
        let path: Vec<[f64; 2]> = st.base_path.iter().map(|w| [w[0], w[1]]).collect();
        assert!(outcome.grid.path_is_clear(&path, outcome.drive_radius));
    }
    let text = outcome.plan.to_yaml().unwrap();
    Plan::from_yaml_str(&text, "stl.plan.yaml")
        .unwrap()
        .check_arm(&outcome.robot.arm, "stl.plan.yaml")
        .unwrap();
}
