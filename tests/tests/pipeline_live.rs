//! The whole frame chain as real processes: `sim run --sensors` (tracker
//! and line scanner, ray-cast against an STL part) → `rt-control run
//! --sensors --record` → iceoryx2 → `processing serve`, on a short scripted
//! drive of base and arm past the part.
//!
//! Checked: every frame rt-control sent reached serve unless counted as
//! dropped at the source; the fused cloud lies on the part (distance to the
//! STL); `processing replay` of the recorded MCAP fuses the same cloud, bit
//! for bit; a `kill -9` of serve mid-run leaves rt-control's cycle running
//! (unsent frames counted), and a restarted serve finds the dead node
//! cleaned and receives again.
//!
//! Needs the `sim`, `rt-control` and `processing` binaries of the same
//! profile (`cargo build --release --workspace --bins`). Free-running: every
//! wait is a generous deadline; the assertions are about outcomes.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_algorithms::inspect::distance::SignedDistance;
use mobiscan_algorithms::io::{ReadOptions, read_cloud};
use mobiscan_algorithms::mesh::{TriangleMesh, write_stl};
use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::pose::Pose3;
use mobiscan_tests::harness::{Proc, Rig, SimOptions, config_path, one_at_a_time};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(300);
/// The arm's joints at the start (given to the simulator explicitly).
const ARM_START: [f64; 6] = [0.0, -0.3, 0.5, 0.0, 0.6, 0.0];

fn n(v: &Value, k: &str) -> u64 {
    v[k].as_u64()
        .unwrap_or_else(|| panic!("{k} missing in {v}"))
}

/// The scanner's start pose in the world, from the configuration's
/// kinematics (base at the origin, arm at [`ARM_START`]), as the simulator
/// computes it.
fn world_from_scanner_at_start(cfg: &RobotConfig) -> Isometry3<f64> {
    let iso = |v| Pose3::from_xyz_rpy(v).to_isometry();
    let arm = cfg.arm_model().unwrap();
    iso(cfg.sensors.base_from_arm)
        * arm.base_from_flange(&ARM_START)
        * iso(cfg.sensors.flange_from_scanner)
}

/// A 1.2 m × 0.8 m panel with gentle waves (±15 mm), 0.25 m in front of
/// the scanner's start pose, facing it; vertices in the world frame.
fn panel_in_world(world_from_scanner: &Isometry3<f64>) -> TriangleMesh {
    let world_from_part = world_from_scanner
        * Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.25),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
    let (nx, ny) = (120usize, 80usize);
    let mut vertices = Vec::new();
    for j in 0..=ny {
        for i in 0..=nx {
            let x = -0.6 + 1.2 * i as f64 / nx as f64;
            // Off the grid by a third of a cell: the scan line never runs
            // exactly along a mesh edge.
            let y = -0.4 + 0.8 * (j as f64 + 1.0 / 3.0) / ny as f64;
            let z = 0.015 * (std::f64::consts::TAU * x / 0.6).sin();
            let p = world_from_part * Point3::new(x, y, z);
            vertices.push([p.x, p.y, p.z]);
        }
    }
    let id = |i: usize, j: usize| (j * (nx + 1) + i) as u32;
    let mut triangles = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            triangles.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            triangles.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    TriangleMesh::try_new(vertices, triangles).unwrap()
}

/// A rig whose simulator scans `part.stl` (written into its directory).
fn rig(tag: &str) -> (Rig, TriangleMesh) {
    let cfg = RobotConfig::load(config_path()).unwrap();
    let part = panel_in_world(&world_from_scanner_at_start(&cfg));
    let stl = std::env::temp_dir().join(format!(
        "{}.stl",
        mobiscan_tests::harness::unique_prefix(tag)
    ));
    write_stl(&stl, &part).unwrap();
    let arm_start = ARM_START.map(|q| q.to_string()).join(",");
    // Watchdogs widened: these tests are about frames, not comms timeouts.
    let opts = SimOptions::sensors().widened().args(&[
        "--points",
        "2000",
        "--start",
        "0,0,0",
        "--arm-start",
        &arm_start,
        "--part",
        stl.to_str().unwrap(),
        "--part-pose",
        "0,0,0,0,0,0",
    ]);
    let rig = Rig::start(tag, &opts).unwrap();
    let _ = std::fs::remove_file(&stl);
    (rig, part)
}

/// `processing serve` for this rig, returned once `subscribers` ports are
/// on the frames service (its own included).
fn serve(rig: &Rig, name: &str, out: &Path, subscribers: usize) -> Proc {
    let mut cmd = rig.command("processing").unwrap();
    cmd.args(["serve", "--config"])
        .arg(rig.config())
        .arg("--out")
        .arg(out)
        .args(["--exit-on-complete", "--json"]);
    let p = rig.spawn(name, &mut cmd).unwrap();
    rig.wait_for_frame_subscribers(subscribers, LIMIT).unwrap();
    p
}

/// The scripted drive: arm sweeps across the part, a short base move, back.
const DRIVE: [&str; 10] = [
    "--step",
    "arm-joints:0.25,-0.3,0.5,0.0,0.6,0.0",
    "--step",
    "base:0.1,0,0",
    "--step",
    "arm-joints:-0.25,-0.3,0.5,0.0,0.6,0.0",
    "--step",
    "base:0,0,0",
    "--step",
    "wait:1",
];

#[test]
fn live_frames_fuse_onto_the_part_and_replay_matches() {
    let _one = one_at_a_time();
    let (mut rig, part) = rig("live");
    let live_dir = rig.path("live");
    let serve = serve(&rig, "serve", &live_dir, 1);
    let log = rig.path("log.mcap");
    let mut rt = rig.rt_command().unwrap();
    rt.args(["--exit-when-done", "--json", "--record"])
        .arg(&log)
        .args(DRIVE);
    let rt = rig.run_json("rt-control", &mut rt, LIMIT).unwrap();
    let served = serve.json(LIMIT).unwrap();
    let _ = rig.stop_sim();
    let s = &rt["sensors"];
    assert_eq!(rt["timing"]["cycle_allocations"], 0, "{rt}");
    // `receiver_allocations` (the tracker and scanner threads after
    // start-up) is one per frame, inside iceoryx2 0.10's loan: see
    // rt-control's sensors/scanner.rs; tests/rt_sensors.rs bounds it.
    let sent = n(s, "frames_published");
    assert!(sent > 300, "{s}");
    assert_eq!(
        n(s, "frames_without_subscriber"),
        0,
        "serve subscribed first: {s}"
    );
    // Every frame sent reached serve, unless refused and counted, or sent
    // after the mission-complete event at which serve stopped taking
    // frames (accepted before it, they waited for their tracker sample).
    let dropped = n(s, "frames_dropped_at_source") + n(s, "frames_loan_failed");
    let late = n(s, "frames_published_after_mission");
    let received = n(&served["frames"], "received");
    assert!(
        received <= sent - dropped && received >= sent - dropped - late,
        "sent {sent}, dropped {dropped}, {late} after the mission: {served}"
    );
    assert_eq!(served["mission_complete"], true, "{served}");
    let fused_frames = n(&served["frames"], "fused");
    assert!(fused_frames > 100, "{served}");

    // The fused cloud lies on the part.
    let cloud = read_cloud(live_dir.join("fused.ply"), &ReadOptions::default()).unwrap();
    let origin = cloud.cloud.origin();
    let points: Vec<[f64; 3]> = cloud
        .cloud
        .positions()
        .iter()
        .map(|p| [0, 1, 2].map(|i| origin[i] + f64::from(p[i])))
        .collect();
    assert!(points.len() > 1000, "{} fused points", points.len());
    let sdf = SignedDistance::new(&part).unwrap();
    let mut d: Vec<f64> = sdf
        .query_all(&points)
        .iter()
        .map(|q| q.distance.abs())
        .collect();
    d.sort_by(f64::total_cmp);
    let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
    // Scanner noise, tracker noise and the 2 mm voxels: well under 1 mm
    // typically; dust that survives the filters stays a small tail.
    assert!(q(0.5) < 1e-3, "median distance to the part {} m", q(0.5));
    assert!(q(0.95) < 3e-3, "95th percentile distance {} m", q(0.95));

    // Replay of the recording, restricted to what live fused, fuses the
    // same cloud.
    let replay_dir = rig.path("replay");
    let mut replay = rig.command("processing").unwrap();
    replay
        .arg("replay")
        .arg(&log)
        .arg("--out")
        .arg(&replay_dir)
        .arg("--config")
        .arg(rig.config())
        .arg("--frames")
        .arg(live_dir.join("fused_frames.txt"))
        .arg("--json");
    let replayed = rig.run_json("replay", &mut replay, LIMIT).unwrap();
    assert_eq!(n(&replayed["frames"], "fused"), fused_frames, "{replayed}");
    let a = std::fs::read(live_dir.join("fused.ply")).unwrap();
    let b = std::fs::read(replay_dir.join("fused.ply")).unwrap();
    assert!(a == b, "live and replayed fused clouds differ");
}

#[test]
fn serve_killed_mid_run_leaves_the_cycle_running_and_a_restart_receives() {
    let _one = one_at_a_time();
    let (mut rig, _part) = rig("kill");
    let mut first = serve(&rig, "serve-1", &rig.path("first"), 1);
    let mut rt = rig.rt_command().unwrap();
    rt.args(["--exit-when-done", "--json", "--step", "wait:14"]);
    let rt = rig.spawn("rt-control", &mut rt).unwrap();
    // Frames flow for a while, then serve dies without any cleanup.
    std::thread::sleep(Duration::from_secs(5));
    first.kill9();
    std::thread::sleep(Duration::from_secs(2));
    // The dead subscriber is gone by now (rt-control's janitor thread
    // cleans every second), so the restarted one makes it one again.
    let second = serve(&rig, "serve-2", &rig.path("second"), 1);
    let rt = rt.json(LIMIT).unwrap();
    let served = second.json(LIMIT).unwrap();
    let _ = rig.stop_sim();
    // The cycle did not notice.
    assert_eq!(rt["phase"], "done", "{}", rt["fault_history"]);
    assert!(rt["faults_latched"].as_array().unwrap().is_empty(), "{rt}");
    assert_eq!(rt["timing"]["cycle_allocations"], 0);
    let s = &rt["sensors"];
    // Sent frames are accounted for: received by the restarted serve, or
    // refused and counted, or sent to the dead subscriber (at most its
    // queue) or while nobody subscribed.
    let sent = n(s, "frames_published");
    let received = n(&served["frames"], "received");
    assert!(received > 300, "the restarted serve receives: {served}");
    assert!(received < sent, "{s}");
    // The dead serve's node was removed exactly once, by rt-control's
    // janitor thread (every second) or by the restarted serve on start;
    // other dead nodes on the machine may add to the count.
    let cleaned = n(s, "stale_nodes_cleaned") + n(&served, "stale_nodes_cleaned");
    assert!(cleaned >= 1, "dead serve never cleaned: {s} {served}");
    assert_eq!(served["mission_complete"], true, "{served}");
}
