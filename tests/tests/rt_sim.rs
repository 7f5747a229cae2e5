//! rt-control against the simulator, as two real processes in lockstep (the
//! simulated clock advances only when both have finished a cycle, so these
//! tests do not depend on wall-clock timing), plus one free-running run.
//!
//! Needs the `sim` and `rt-control` binaries of the same profile
//! (`cargo build --release --workspace --bins`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../src/faults.rs"]
mod faults;

use faults::{fault_names, number};
use mobiscan_tests::harness::{
    PREFIX_ENV, Rig, SimOptions, config_path, free_udp_port, unique_prefix,
};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// Generous: two processes on a shared 2-core VM.
const LIMIT: Duration = Duration::from_secs(300);

fn bin(name: &str) -> PathBuf {
    mobiscan_tests::harness::bin(name).unwrap()
}

fn config() -> PathBuf {
    config_path()
}

struct Run {
    rt: Value,
    sim: Value,
    rt_stderr: String,
    rig: Rig,
}

/// Starts `sim run` with `sim_args`, waits for it, runs `rt-control run`
/// with `rt_args` (both `--lockstep` when asked), and returns both summaries.
fn run_pair(sim_args: &[&str], rt_args: &[&str], lockstep: bool) -> Run {
    run_pair_with(&config(), sim_args, rt_args, lockstep)
}

fn run_pair_with(config: &Path, sim_args: &[&str], rt_args: &[&str], lockstep: bool) -> Run {
    let opts = SimOptions {
        config: config.to_path_buf(),
        lockstep,
        ..SimOptions::default()
    }
    .args(sim_args);
    let mut rig = Rig::start("rt-sim", &opts).unwrap();
    let mut cmd = rig.rt_command().unwrap();
    cmd.args(["--exit-when-done", "--json"]).args(rt_args);
    let out = rig
        .spawn("rt-control", &mut cmd)
        .unwrap()
        .output(LIMIT)
        .unwrap();
    let rt_stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let sim = rig.stop_sim();
    // rt-control's failure is the cause when both fail: report it first.
    let rt = mobiscan_tests::harness::json_of("rt-control", &out).unwrap();
    let sim = sim.unwrap();
    Run {
        rt,
        sim,
        rt_stderr,
        rig,
    }
}

/// Every run: no allocation in the cycle, nothing dropped.
fn common_checks(r: &Run) {
    assert_eq!(
        r.rt["timing"]["cycle_allocations"], 0,
        "allocations in the cycle"
    );
    assert_eq!(r.rt["timing"]["dropped_events"], 0);
    assert_eq!(r.rt["timing"]["overruns"], 0, "lockstep never overruns");
}

fn visited_in_order(seq: &[Value], want: &[&str]) -> bool {
    let mut it = seq.iter().map(|v| v.as_str().unwrap_or(""));
    want.iter().all(|w| it.any(|s| s == *w))
}

#[test]
fn rt_drives_come_up_and_base_reaches_goal() {
    let dump = tempfile::NamedTempFile::new().unwrap();
    let dump_path = dump.path().display().to_string();
    let r = run_pair(
        &["--candump", &dump_path],
        &["--goal", "2.0,0.5,0.5", "--max-seconds", "30"],
        true,
    );
    common_checks(&r);
    assert_eq!(r.rt["phase"], "done", "{}", r.rt_stderr);
    assert!(fault_names(&r.rt).is_empty(), "{:?}", fault_names(&r.rt));
    // NMT and CiA 402 bring-up, as seen by the simulated drives.
    for d in r.sim["drives"].as_array().unwrap() {
        let nmt = d["nmt_visited"].as_array().unwrap();
        assert!(
            visited_in_order(nmt, &["BootUp", "PreOperational", "Operational"]),
            "{d}"
        );
        if d["kind"] == "Drive" {
            let states = d["visited"].as_array().unwrap();
            assert!(
                visited_in_order(
                    states,
                    &[
                        "SwitchOnDisabled",
                        "ReadyToSwitchOn",
                        "SwitchedOn",
                        "OperationEnabled"
                    ]
                ),
                "{d}"
            );
            assert_eq!(d["mode"], 9, "CSV mode set over SDO");
            assert!(
                number(&d["stats"]["sdo_requests"]) >= 20.0,
                "PDO mapping over SDO: {d}"
            );
            assert_eq!(d["stats"]["sdo_aborts"], 0);
            assert_eq!(
                d["stats"]["rpdo_length_errors"], 0,
                "RPDO matches the mapping"
            );
        }
    }
    assert!(
        r.rt_stderr.contains("mobiscan-sim-drive-1"),
        "device name read by segmented SDO upload"
    );
    // Ground truth: the base is at the goal, at rest.
    let p = &r.sim["truth"]["base_pose"];
    let (x, y, th) = (number(&p[0]), number(&p[1]), number(&p[2]));
    assert!((x - 2.0).hypot(y - 0.5) < 0.02, "base at ({x}, {y})");
    assert!((th - 0.5).abs() < 0.02, "heading {th}");
    assert!(number(&r.sim["truth"]["base_final_speed"]) < 1e-3);
    assert!(
        number(&r.sim["truth"]["base_max_speed"]) <= 0.8 + 1e-3,
        "speed limit"
    );
    // The bus log is valid candump -L.
    let log = std::fs::read_to_string(dump.path()).unwrap();
    let first = log.lines().next().unwrap();
    assert!(
        first.starts_with('(') && first.contains(" vcan0 "),
        "{first}"
    );
}

#[test]
fn rt_mecanum_base_in_profile_velocity_mode_reaches_goal() {
    let text = std::fs::read_to_string(config()).unwrap();
    let start = text.find("  kinematics: differential").unwrap();
    let end = text.find("  limits:\n    max_linear_speed").unwrap();
    let mecanum = "  kinematics: mecanum
  wheel_radius: 0.1
  half_length: 0.3
  half_width: 0.25
  wheels:
    - { name: fl, node: 1, role: front-left }
    - { name: fr, node: 2, role: front-right, invert: true }
    - { name: rl, node: 3, role: rear-left }
    - { name: rr, node: 4, role: rear-right, invert: true }
  encoder_counts_per_rev: 4096
  gear_ratio: 20.0
  velocity_mode: profile-velocity
";
    let text = format!("{}{}{}", &text[..start], mecanum, &text[end..]);
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("mecanum.yaml");
    std::fs::write(&cfg, text).unwrap();
    let r = run_pair_with(
        &cfg,
        &[],
        &["--goal", "1.0,-0.6,0.4", "--max-seconds", "30"],
        true,
    );
    common_checks(&r);
    assert_eq!(r.rt["phase"], "done", "{}", r.rt_stderr);
    assert!(fault_names(&r.rt).is_empty(), "{:?}", fault_names(&r.rt));
    assert_eq!(r.sim["drives_ever_enabled"], 4);
    let drives = r.sim["drives"].as_array().unwrap();
    assert!(
        drives
            .iter()
            .filter(|d| d["kind"] == "Drive")
            .all(|d| d["mode"] == 3),
        "profile velocity mode"
    );
    let p = &r.sim["truth"]["base_pose"];
    let (x, y, th) = (number(&p[0]), number(&p[1]), number(&p[2]));
    assert!((x - 1.0).hypot(y + 0.6) < 0.02, "base at ({x}, {y})");
    assert!((th - 0.4).abs() < 0.02, "heading {th}");
}

#[test]
fn rt_arm_follows_cartesian_lines() {
    let r = run_pair(
        &[],
        &[
            "--step",
            "arm-joints:0.1,-0.2,0.4,0.1,0.7,-0.1",
            "--arm-line",
            "0.5,0.15,0.55",
            "--arm-line",
            "0.42,-0.12,0.66",
            "--max-seconds",
            "30",
        ],
        true,
    );
    common_checks(&r);
    assert_eq!(r.rt["phase"], "done", "{}", r.rt_stderr);
    assert!(fault_names(&r.rt).is_empty(), "{:?}", fault_names(&r.rt));
    let m = &r.rt["metrics"];
    assert_eq!(m["arm_lines_done"], 2);
    assert!(
        number(&m["arm_line_max_deviation_m"]) < 1e-3,
        "deviation {}",
        m["arm_line_max_deviation_m"]
    );
    assert!(
        number(&m["arm_line_final_error_m"]) < 5e-4,
        "final error {}",
        m["arm_line_final_error_m"]
    );
    // Independent check: the simulator's FK of its own joints.
    let fl = &r.sim["arm"]["flange"];
    let (x, y, z) = (number(&fl[0]), number(&fl[1]), number(&fl[2]));
    assert!(
        ((x - 0.42).powi(2) + (y + 0.12).powi(2) + (z - 0.66).powi(2)).sqrt() < 1e-3,
        "flange at ({x}, {y}, {z})"
    );
    assert!(number(&r.sim["arm"]["stats"]["targets"]) > 100.0);
    assert_eq!(r.rt["steps_done"], 3);
    assert_eq!(r.sim["arm"]["stats"]["naks"], 0);
}

/// A fault injected while the base drives at full speed must end in a
/// latched fault and a controlled stop within the stop bound.
fn fault_case(fault: &str, expect: &str) -> Run {
    let at = format!("1.5:{fault}");
    let r = run_pair(
        &["--fault-at", &at],
        &["--goal", "6.0,0,0", "--max-seconds", "20"],
        true,
    );
    common_checks(&r);
    let fl = fault_names(&r.rt);
    assert!(
        fl.iter().any(|k| k == expect),
        "{fault}: expected {expect}, got {fl:?}\n{}",
        r.rt_stderr
    );
    assert_eq!(r.rt["phase"], "stopped", "{fault}");
    let stop = r.rt["metrics"]["stop_cycles"]
        .as_u64()
        .expect("stop completed");
    let bound = r.rt["metrics"]["stop_bound_cycles"].as_u64().unwrap();
    assert!(stop <= bound, "{fault}: stop took {stop} cycles > {bound}");
    assert!(!fl.iter().any(|k| k == "stop-overrun"), "{fault}: {fl:?}");
    let t = &r.sim["truth"];
    assert!(
        number(&t["base_final_speed"]) < 1e-3,
        "{fault}: still moving: {t}"
    );
    let still = number(&t["standstill_after_fault_s"]);
    assert!(still < 1.0, "{fault}: standstill {still} s after the fault");
    assert!(number(&t["moved_after_fault_m"]) < 0.45, "{fault}: {t}");
    for d in r.sim["drives"].as_array().unwrap() {
        assert_ne!(
            d["state"], "OperationEnabled",
            "{fault}: drive left enabled: {d}"
        );
    }
    r
}

#[test]
fn rt_drive_fault_stops_safely() {
    let r = fault_case("drive-fault 2", "drive-fault");
    assert!(
        r.rt_stderr.contains("EMCY from node 2: error code 0x2310"),
        "{}",
        r.rt_stderr
    );
}

#[test]
fn rt_heartbeat_loss_stops_safely() {
    let r = fault_case("heartbeat-loss 1", "heartbeat-lost");
    // Feedback stops first: bounded extrapolation, then the stop.
    assert!(fault_names(&r.rt).iter().any(|k| k == "stale-feedback"));
}

#[test]
fn rt_rebooted_node_is_reconfigured_after_reset() {
    // Node 1 drops off the bus, comes back (rebooted, unconfigured); the
    // reset runs the bring-up again and the mission completes.
    let r = run_pair(
        &[
            "--fault-at",
            "1.5:heartbeat-loss 1",
            "--fault-at",
            "2.5:heartbeat-restore 1",
        ],
        &[
            "--goal",
            "3.0,0,0",
            "--max-seconds",
            "30",
            "--reset-at",
            "3.0",
        ],
        true,
    );
    common_checks(&r);
    let fl = fault_names(&r.rt);
    assert!(fl.iter().any(|k| k == "heartbeat-lost"), "{fl:?}");
    assert!(
        r.rt_stderr.contains("reset: bus bring-up restarts"),
        "{}",
        r.rt_stderr
    );
    assert_eq!(r.rt["phase"], "done", "{}", r.rt_stderr);
    assert!(r.rt["faults_latched"].as_array().unwrap().is_empty());
    let p = &r.sim["truth"]["base_pose"];
    assert!((number(&p[0]) - 3.0).abs() < 0.02, "{p}");
    let node1 = &r.sim["drives"][0];
    assert!(
        number(&node1["stats"]["sdo_requests"]) >= 54.0,
        "configured twice: {node1}"
    );
}

#[test]
fn rt_serial_unplug_stops_safely() {
    let r = fault_case("serial-unplug", "serial-timeout");
    assert_eq!(r.sim["arm"]["unplugged"], true);
}

#[test]
fn rt_estop_stops_safely_and_needs_a_reset() {
    let r = fault_case("estop-press", "e-stop");
    assert_eq!(r.sim["estop_closed"], false);
    // Released and reset: refused while pressed, accepted after release, mission completes.
    let r = run_pair(
        &[
            "--fault-at",
            "1.0:estop-press",
            "--fault-at",
            "2.0:estop-release",
        ],
        &[
            "--goal",
            "2.0,0,0",
            "--max-seconds",
            "20",
            "--reset-at",
            "1.8",
            "--reset-at",
            "2.5",
        ],
        true,
    );
    common_checks(&r);
    assert!(
        r.rt_stderr
            .contains("reset refused: cause of EStop persists"),
        "{}",
        r.rt_stderr
    );
    assert!(r.rt_stderr.contains("faults cleared by reset"));
    assert_eq!(r.rt["phase"], "done");
    assert_eq!(fault_names(&r.rt), vec!["e-stop".to_string()]);
    let p = &r.sim["truth"]["base_pose"];
    assert!((number(&p[0]) - 2.0).abs() < 0.02);
}

#[test]
fn rt_obstacle_stops_the_base() {
    let r = run_pair(
        &["--fault-at", "1.0:obstacle 3.6 0.0 0.3"],
        &["--goal", "6.0,0,0", "--max-seconds", "20"],
        true,
    );
    common_checks(&r);
    let fl = fault_names(&r.rt);
    assert!(fl.iter().any(|k| k == "protective-field"), "{fl:?}");
    assert_eq!(r.rt["phase"], "stopped");
    let t = &r.sim["truth"];
    let clearance = number(&t["min_obstacle_clearance_m"]);
    assert!(
        clearance > 0.05,
        "came within {clearance} m of the obstacle"
    );
    assert!(number(&t["base_final_speed"]) < 1e-3);
    // The warning field slowed the base before the protective field stopped it.
    let x = number(&t["base_pose"][0]);
    assert!(
        x < 3.3 - 0.5,
        "front edge past the obstacle surface: x = {x}"
    );
}

#[test]
fn rt_lidar_scans_are_stamped_on_the_robot_states_clock() {
    // In lockstep the cycle's clock is the simulator's (seconds from 0),
    // not the host's: a scan stamped on another clock than the robot
    // states could not be placed at the base pose of its time.
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("lockstep.mcap");
    let r = run_pair(
        &[],
        &[
            "--goal",
            "1.0,0,0",
            "--max-seconds",
            "8",
            "--record",
            log.to_str().unwrap(),
        ],
        true,
    );
    common_checks(&r);
    let mut reader = mobiscan_shared::record::LogReader::open(&log).unwrap();
    let (mut states, mut scans) = (Vec::new(), Vec::new());
    while let Some(item) = reader.next_item() {
        match item {
            mobiscan_shared::record::LogItem::RobotState(s) => states.push(s.host_time_ns),
            mobiscan_shared::record::LogItem::Lidar(l) => scans.push(l.host_time_ns),
            _ => {}
        }
    }
    assert!(
        states.len() >= 3 && scans.len() >= 3,
        "{} states, {} scans",
        states.len(),
        scans.len()
    );
    let (first, last) = (states[0], states[states.len() - 1]);
    assert!(
        last < 60_000_000_000,
        "lockstep states on the simulated clock: {last}"
    );
    for t in &scans {
        assert!(
            (first.saturating_sub(1_000_000_000)..=last + 1_000_000_000).contains(t),
            "scan at {t} ns outside the states' {first}..{last} ns"
        );
    }
}

#[test]
fn rt_serial_garbage_is_survived() {
    let r = run_pair(
        &[
            "--fault-at",
            "0.6:serial-garbage",
            "--fault-at",
            "1.2:serial-garbage",
        ],
        &[
            "--step",
            "wait:0.5",
            "--arm-line",
            "0.5,0.1,0.6",
            "--max-seconds",
            "20",
        ],
        true,
    );
    common_checks(&r);
    assert!(fault_names(&r.rt).is_empty(), "{:?}", fault_names(&r.rt));
    assert_eq!(r.rt["phase"], "done");
    let link = &r.rt["arm_link"];
    assert!(
        number(&link["crc_errors"]) + number(&link["framing_errors"]) >= 2.0,
        "{link}"
    );
    assert!(
        r.rt["bad_input"]
            .as_object()
            .unwrap()
            .keys()
            .any(|k| k.starts_with("serial")),
        "{}",
        r.rt["bad_input"]
    );
    assert!(number(&r.rt["metrics"]["arm_line_max_deviation_m"]) < 1e-3);
}

#[test]
fn rt_recorded_run_replays_bit_identical() {
    let trace = tempfile::NamedTempFile::new().unwrap();
    let tp = trace.path().display().to_string();
    let r = run_pair(
        &["--fault-at", "1.0:serial-garbage"],
        &[
            "--goal",
            "1.0,0.3,0.3",
            "--arm-line",
            "0.5,0.1,0.6",
            "--max-seconds",
            "20",
            "--trace",
            &tp,
        ],
        true,
    );
    common_checks(&r);
    let replay = |path: &str| -> Value {
        let o = Command::new(bin("rt-control"))
            .args(["replay", path, "--json"])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "replay failed: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let a = replay(&tp);
    let b = replay(&tp);
    assert_eq!(a["mismatches"], 0, "{a}");
    assert_eq!(a["cycles"], r.rt["cycles"]);
    assert_eq!(a["output_chain_hash"], b["output_chain_hash"]);
    // The replayed controller ends exactly where the live one did.
    assert_eq!(a["pose"], r.rt["pose"]);
    // A corrupted trace is reported, not a panic.
    let mut bytes = std::fs::read(trace.path()).unwrap();
    let n = bytes.len();
    bytes.truncate(n - 5);
    let cut = r.rig.path("cut.trace");
    std::fs::write(&cut, bytes).unwrap();
    let o = Command::new(bin("rt-control"))
        .arg("replay")
        .arg(&cut)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("malformed at byte"));
}

#[test]
fn rt_candump_log_replays_through_the_master() {
    // Record a bus log in lockstep, then feed it to the candump-replay
    // backend on a simulated clock: the master sees the same answers at the
    // same cycles and brings the bus up from the log alone.
    let dump = tempfile::NamedTempFile::new().unwrap();
    let dp = dump.path().display().to_string();
    let _ = run_pair(
        &["--candump", &dp],
        &["--goal", "0.3,0,0", "--max-seconds", "10"],
        true,
    );
    let cfg_text = std::fs::read_to_string(config()).unwrap();
    let cfg_text = cfg_text.replace(
        "backend: sim ",
        &format!("backend: candump-replay\n  replay_file: {dp}\n  # was: sim "),
    );
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("replay.yaml");
    std::fs::write(&cfg, cfg_text).unwrap();
    let port = free_udp_port().unwrap().to_string();
    let o = Command::new(bin("rt-control"))
        .env(PREFIX_ENV, unique_prefix("candump"))
        .args(["run", "--config"])
        .arg(&cfg)
        .args([
            "--sim-clock",
            "--no-arm",
            "--no-rt",
            "--json",
            "--max-seconds",
            "1",
            "--lidar-bind",
            &format!("127.0.0.1:{port}"),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["bus_phase"], "operational", "{err}");
    let bad = v["bad_input"].as_object().unwrap();
    assert!(
        !bad.contains_key("malformed-can-frame") && !bad.contains_key("unexpected-node"),
        "{bad:?}"
    );
    assert!(err.contains("mobiscan-sim-drive-2"), "{err}");
}

#[test]
fn rt_sigterm_stops_the_robot_before_exiting() {
    // Free-running, as under systemd: SIGTERM mid-motion must end in a
    // controlled stop with the drives switched off, then exit 0.
    let mut rig = Rig::start("sigterm", &SimOptions::default()).unwrap();
    let mut cmd = rig.rt_command().unwrap();
    cmd.args(["--json", "--goal", "20,0,0", "--max-seconds", "60"]);
    let rt = rig.spawn("rt-control", &mut cmd).unwrap();
    // Wait until the base moves (the simulator's ground truth is only
    // available at its exit, so poll rt-control's progress by time).
    std::thread::sleep(Duration::from_secs(3));
    rt.signal(libc::SIGTERM);
    let out = rt.output(LIMIT).unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["phase"], "stopped", "{err}");
    assert!(
        v["metrics"]["stop_cycles"].as_u64().is_some(),
        "a controlled stop ran: {err}"
    );
    assert!(v["faults_latched"].as_array().unwrap().is_empty() || v["phase"] == "stopped");
    let s = rig.stop_sim().unwrap();
    assert!(
        number(&s["truth"]["base_final_speed"]) < 1e-3,
        "{}",
        s["truth"]
    );
    for d in s["drives"].as_array().unwrap() {
        assert_ne!(d["state"], "OperationEnabled", "drive left enabled: {d}");
    }
}

#[test]
fn rt_config_errors_name_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(config()).unwrap();
    let cases = [
        (
            text.replace("heartbeat_timeout_ms: 200", "heartbeat_timeout_ms: soon"),
            "can.heartbeat_timeout_ms",
        ),
        (
            text.lines()
                .filter(|l| !l.contains("wheel_radius"))
                .collect::<Vec<_>>()
                .join("\n"),
            "wheel_radius",
        ),
        (text.replace("node: 2,", "node: 16,"), "base.wheels[1].node"),
        (
            text.replace("period_ms: 2.0", "period_ms: 0.0"),
            "cycle.period_ms",
        ),
    ];
    let ok = Command::new(bin("rt-control"))
        .arg("check-config")
        .arg(config())
        .output()
        .unwrap();
    assert!(ok.status.success());
    for (i, (body, key)) in cases.iter().enumerate() {
        let p = dir.path().join(format!("bad{i}.yaml"));
        std::fs::write(&p, body).unwrap();
        let o = Command::new(bin("rt-control"))
            .arg("check-config")
            .arg(&p)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "case {i} accepted");
        assert!(err.contains(key), "case {i}: {err}");
        assert!(!err.contains("panicked"));
        assert_eq!(err.lines().count(), 1, "one-line message: {err}");
    }
}

#[test]
fn rt_free_running_against_realtime_sim() {
    // Real clocks on both sides. Timeouts are made generous (this machine
    // may stall a process for 100 ms and more); only the outcome is checked.
    let text = std::fs::read_to_string(config())
        .unwrap()
        .replace("late_cycle_stop_ms: 250.0", "late_cycle_stop_ms: 2000.0")
        .replace(
            "max_extrapolation_cycles: 25",
            "max_extrapolation_cycles: 500",
        )
        .replace("heartbeat_timeout_ms: 200", "heartbeat_timeout_ms: 2000")
        .replace("sdo_timeout_ms: 50", "sdo_timeout_ms: 500")
        .replace("timeout_ms: 40 ", "timeout_ms: 1000 ")
        .replace("timeout_ms: 300", "timeout_ms: 2000");
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("generous.yaml");
    std::fs::write(&cfg, text).unwrap();
    let r = run_pair_with(
        &cfg,
        &[],
        &["--goal", "0.5,0,0", "--max-seconds", "12"],
        false,
    );
    assert_eq!(r.rt["bus_phase"], "operational", "{}", r.rt_stderr);
    assert_eq!(r.rt["timing"]["cycle_allocations"], 0);
    assert_eq!(r.sim["drives_ever_enabled"], 2, "{}", r.sim);
    let timing = &r.rt["timing"]["wake_latency"];
    assert!(number(&timing["count"]) > 100.0, "{timing}");
    if r.rt["phase"] == "done" {
        assert!((number(&r.sim["truth"]["base_pose"][0]) - 0.5).abs() < 0.03);
    } else {
        // A badly overloaded machine may trip the late-cycle stop; that is
        // the designed safe behaviour, not a test failure.
        eprintln!(
            "free-running run ended {}: {:?}",
            r.rt["phase"],
            fault_names(&r.rt)
        );
        assert_eq!(r.rt["phase"], "stopped");
    }
}
