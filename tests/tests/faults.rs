//! Fault injection on the simulator, as real processes. Every test asserts
//! a safe outcome (a controlled stop with a latched fault, or flagged
//! frames that are never fused with a wrong pose, and never motion after a
//! fault) and no lost recorded data (the MCAP log written up to the fault
//! opens, has no damaged chunk and holds every frame rt-control reports as
//! recorded).
//!
//! `rt_sim.rs` already stops the base on a drive fault, heartbeat loss,
//! serial unplug and E-stop, and survives serial garbage, in lockstep
//! without recording; `rt_sensors.rs` flags a silent tracker, truncated
//! and duplicated tracker datagrams, stalled `listen` subscribers and a
//! `kill -9` of rt-control. Here: CAN error frames and bus-off, a drive
//! fault mid-move while scanning and recording, heartbeat loss and serial
//! garbage + unplug mid-move while recording, tracker occlusion and
//! dropouts, scanner packet loss / reordering / duplication, device clock
//! jumps, processing killed and restarted, a stuck processing (SIGSTOP),
//! and a full disk while recording.
//!
//! A full disk is made with `RLIMIT_FSIZE` set in rt-control before `exec`
//! (and `SIGXFSZ` ignored): writes past the limit fail with `EFBIG`, the
//! same failed `write` a full file system gives (`ENOSPC`), with no root
//! and no mount. The limit also caps the iceoryx2 shared-memory segment
//! rt-control creates (`ftruncate`), so it is set above that
//! (`mobiscan_shared::ipc::frames_pool_bytes`, ~108 MB).
//!
//! Free-running tests use the demo's widened communication timeouts (see
//! `harness::SimOptions::widened`) so that a VM stall is not a fault; they run
//! one at a time. Needs `cargo build --release --workspace --bins`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../src/faults.rs"]
mod faults;

use faults::{
    Limits, MISSION_LIMIT, assert_frames_unique_and_in_order, assert_fusable_frames_match_truth,
    assert_recorded, fault_names, frame_headers, limit, log_events, n, number, truth,
};
use mobiscan_shared::frame::event_kind;
use mobiscan_tests::harness::{Proc, Rig, SimOptions, arm_sweep_steps, one_at_a_time, wait_until};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A latched fault, a controlled stop within its bound, the base standing
/// still soon after the fault and no drive left enabled (the simulator's
/// truth, not rt-control's word).
fn assert_safe_stop(rt: &Value, sim: &Value, expect: &str, max_travel_m: f64) {
    let fl = fault_names(rt);
    assert!(fl.iter().any(|k| k == expect), "expected {expect}: {fl:?}");
    assert_eq!(rt["phase"], "stopped", "{fl:?}");
    assert!(!fl.iter().any(|k| k == "stop-overrun"), "{fl:?}");
    let t = &sim["truth"];
    assert!(number(&t["base_final_speed"]) < 1e-3, "still moving: {t}");
    let still = number(&t["standstill_after_fault_s"]);
    assert!(still < 1.5, "standstill {still} s after the fault: {t}");
    assert!(
        number(&t["moved_after_fault_m"]) < max_travel_m,
        "moved after the fault: {t}"
    );
    for d in sim["drives"].as_array().unwrap() {
        assert_ne!(d["state"], "OperationEnabled", "drive left enabled: {d}");
    }
}

/// The log holds the fault as a mission event.
fn assert_fault_event_recorded(log: &Path) {
    let ev = log_events(log);
    assert!(
        ev.iter().any(|(k, _)| *k == event_kind::FAULT),
        "no fault event in the log: {ev:?}"
    );
}

// ------------------------------------------------------------ lockstep

fn lockstep_rig(tag: &str, sim_args: &[&str]) -> Rig {
    Rig::start(
        tag,
        &SimOptions {
            lockstep: true,
            ..SimOptions::default()
        }
        .args(sim_args),
    )
    .unwrap()
}

fn run_lockstep(rig: &mut Rig, args: &[&str]) -> (Value, Value, PathBuf) {
    let log = rig.path("log.mcap");
    let mut cmd = rig.rt_command().unwrap();
    cmd.args(["--exit-when-done", "--json", "--record"])
        .arg(&log)
        .args(args);
    let rt = rig.run_json("rt-control", &mut cmd, MISSION_LIMIT).unwrap();
    let sim = rig.stop_sim().unwrap();
    assert_eq!(
        rt["timing"]["cycle_allocations"], 0,
        "allocation in the cycle"
    );
    (rt, sim, log)
}

#[test]
fn can_error_frames_are_counted_and_the_mission_completes() {
    let mut rig = lockstep_rig(
        "can-errors",
        &[
            "--fault-at",
            "1.0:can-error 40",
            "--fault-at",
            "1.6:can-error 40",
        ],
    );
    let (rt, sim, log) = run_lockstep(&mut rig, &["--goal", "2.0,0.5,0.3", "--max-seconds", "30"]);
    assert_eq!(n(&sim["truth"], "can_error_frames"), 80, "{}", sim["truth"]);
    // Error frames are bad input on the bus, not a reason to stop.
    assert!(fault_names(&rt).is_empty(), "{:?}", fault_names(&rt));
    assert_eq!(rt["phase"], "done");
    assert_eq!(
        n(&rt["bad_input"], "can-error-frame"),
        80,
        "{}",
        rt["bad_input"]
    );
    let p = &sim["truth"]["base_pose"];
    assert!(
        (number(&p[0]) - 2.0).hypot(number(&p[1]) - 0.5) < 0.02,
        "{p}"
    );
    let l = assert_recorded(&rt, &log);
    // The telemetry thread samples robot states at a wall-clock rate, so how
    // many a lockstep mission records depends on how fast the machine ran it
    // (10 once in CI beside the other fault tests): that they are recorded,
    // and that the log holds every message the recorder took, does not.
    assert!(n(&l, "robot_states") >= 1, "{l}");
    let in_log: u64 = [
        "frames",
        "tracker_poses",
        "lidar_scans",
        "events",
        "robot_states",
    ]
    .iter()
    .map(|kind| n(&l, kind))
    .sum();
    let stats = &rt["recording"]["stats"];
    assert_eq!(in_log, n(stats, "messages"), "{l} vs {stats}");
}

#[test]
fn can_bus_off_ends_in_a_controlled_stop() {
    // Bus-off at full speed for 0.6 s: the controller's error frame latches
    // can-bus-off at once; the drives hear nothing (their RPDO watchdogs
    // quick-stop), rt-control hears nothing either (heartbeats lost).
    let mut rig = lockstep_rig("bus-off", &["--fault-at", "1.5:can-bus-off 600"]);
    let (rt, sim, log) = run_lockstep(&mut rig, &["--goal", "6.0,0,0", "--max-seconds", "20"]);
    let t = &sim["truth"];
    assert!(n(t, "can_frames_lost_bus_off") > 50, "{t}");
    // The bus-off frame (the run may end before the restart's).
    assert!(n(t, "can_error_frames") >= 1, "{t}");
    assert!(
        number(&t["base_max_speed"]) > 0.3,
        "the base was moving: {t}"
    );
    assert_safe_stop(&rt, &sim, "can-bus-off", 0.45);
    // Latched on the error frame, before any heartbeat timed out.
    let fl = fault_names(&rt);
    assert_eq!(
        fl.first().map(String::as_str),
        Some("can-bus-off"),
        "{fl:?}"
    );
    assert!(
        sim["drives"]
            .as_array()
            .unwrap()
            .iter()
            .any(|d| n(&d["stats"], "watchdog_trips") > 0),
        "the drives' own watchdogs stopped them: {}",
        sim["drives"]
    );
    assert!(
        n(&rt["bad_input"], "can-error-frame") >= 1,
        "{}",
        rt["bad_input"]
    );
    assert_recorded(&rt, &log);
    assert_fault_event_recorded(&log);
}

#[test]
fn heartbeat_loss_during_base_and_arm_motion_is_recorded() {
    let mut rig = lockstep_rig("hb-loss", &["--fault-at", "1.4:heartbeat-loss 2"]);
    let (rt, sim, log) = run_lockstep(
        &mut rig,
        &[
            "--goal",
            "4.0,0.5,0",
            "--arm-line",
            "0.5,0.1,0.6",
            "--max-seconds",
            "20",
        ],
    );
    assert_safe_stop(&rt, &sim, "heartbeat-lost", 0.6);
    assert_recorded(&rt, &log);
    assert_fault_event_recorded(&log);
}

#[test]
fn serial_garbage_then_unplug_mid_arm_move_is_recorded() {
    let mut rig = lockstep_rig(
        "serial",
        &[
            "--fault-at",
            "0.6:serial-garbage",
            "--fault-at",
            "0.9:serial-garbage",
            "--fault-at",
            "1.3:serial-unplug",
        ],
    );
    let (rt, sim, log) = run_lockstep(
        &mut rig,
        &[
            "--step",
            "wait:0.5",
            "--arm-line",
            "0.5,0.15,0.55",
            "--goal",
            "3.0,0,0",
            "--max-seconds",
            "20",
        ],
    );
    let link = &rt["arm_link"];
    assert!(
        n(link, "crc_errors") + n(link, "framing_errors") >= 2,
        "garbage seen: {link}"
    );
    assert_safe_stop(&rt, &sim, "serial-timeout", 0.45);
    assert_eq!(sim["arm"]["unplugged"], true);
    assert_recorded(&rt, &log);
    assert_fault_event_recorded(&log);
}

// ------------------------------------------------------------ free-running, with sensors

struct Scan {
    rig: Rig,
}

fn scan_rig(tag: &str, sim_args: &[&str]) -> Scan {
    let opts = SimOptions::sensors()
        .widened()
        .args(&["--points", "2000"])
        .args(sim_args);
    Scan {
        rig: Rig::start(tag, &opts).unwrap(),
    }
}

impl Scan {
    /// `processing serve` on this rig's frames, writing into `DIR/NAME`.
    fn serve(&self, name: &str) -> Proc {
        let mut cmd = self.rig.command("processing").unwrap();
        cmd.args(["serve", "--config"])
            .arg(self.rig.config())
            .arg("--out")
            .arg(self.rig.path(name))
            .args(["--exit-on-complete", "--json"]);
        let p = self.rig.spawn(name, &mut cmd).unwrap();
        // It subscribes within a moment; frames sent before are simply
        // not seen by it (nothing here counts on them).
        let log = self.rig.path(&format!("{name}.stderr"));
        let _ = wait_until("serve to start", Duration::from_secs(10), || {
            std::fs::metadata(&log).is_ok_and(|m| m.len() > 0)
        });
        std::thread::sleep(Duration::from_millis(500));
        p
    }

    fn rt<S: AsRef<std::ffi::OsStr>>(&self, args: &[S], limits: Limits) -> Proc {
        let mut cmd = self.rig.rt_command().unwrap();
        cmd.args(["--exit-when-done", "--json", "--record"])
            .arg(self.rig.path("log.mcap"))
            .args(args);
        limit(&mut cmd, limits);
        self.rig.spawn("rt-control", &mut cmd).unwrap()
    }

    fn log(&self) -> PathBuf {
        self.rig.path("log.mcap")
    }
}

/// Ends a serve with SIGTERM (it writes its outputs) and returns its summary.
fn finish_serve(serve: Proc) -> Value {
    serve.signal(libc::SIGTERM);
    serve.json(Duration::from_secs(120)).unwrap()
}

/// The arm sweeps the scanner over the part, then it rests.
fn sweep() -> Vec<String> {
    arm_sweep_steps(&["wait:4"])
}

#[test]
fn drive_fault_mid_move_while_scanning_loses_no_recorded_frame() {
    let _one = one_at_a_time();
    // Sim time is wall time here: bring-up takes about a second, the base
    // then drives for several more.
    let mut s = scan_rig("drive-fault", &["--fault-at", "4.0:drive-fault 1"]);
    let serve = s.serve("fused");
    let rt = s
        .rt(
            &["--goal", "8.0,0,0", "--max-seconds", "40"],
            Limits::default(),
        )
        .json(MISSION_LIMIT)
        .unwrap();
    let sim = s.rig.stop_sim().unwrap();
    let fused = finish_serve(serve);
    assert!(
        number(&sim["truth"]["base_max_speed"]) > 0.2,
        "moving: {}",
        sim["truth"]
    );
    assert_safe_stop(&rt, &sim, "drive-fault", 0.6);
    let l = assert_recorded(&rt, &s.log());
    assert!(n(&l, "frames") > 300, "{l}");
    assert_fault_event_recorded(&s.log());
    // processing kept fusing through the fault.
    assert!(n(&fused["frames"], "fused") > 100, "{fused}");
}

#[test]
fn tracker_occlusion_and_dropouts_are_flagged_never_fused_wrong() {
    let _one = one_at_a_time();
    let s = scan_rig(
        "tracker",
        &[
            "--occlusion-rate",
            "2",
            "--fault-at",
            "3.0:tracker-occlude 300",
            "--fault-at",
            "4.5:tracker-silent 250",
        ],
    );
    let serve = s.serve("fused");
    let rt = s
        .rt(&sweep(), Limits::default())
        .json(MISSION_LIMIT)
        .unwrap();
    let mut rig = s.rig;
    let sim = rig.stop_sim().unwrap();
    let fused = finish_serve(serve);
    let sn = &rt["sensors"];
    assert!(
        n(&sim["sensors"], "tracker_occluded") > 100,
        "{}",
        sim["sensors"]
    );
    assert!(n(sn, "tracker_not_visible") > 100, "{sn}");
    assert!(
        n(sn, "flag_pose_lost") + n(sn, "flag_extrapolated") >= 20,
        "{sn}"
    );
    assert!(n(sn, "frames_unfusable") >= 20, "{sn}");
    // Safe: flagged frames are recorded but never fused, and every fusable
    // one has the true pose.
    let l = assert_recorded(&rt, &rig.path("log.mcap"));
    let headers = frame_headers(&rig.path("log.mcap"));
    assert_eq!(headers.len() as u64, n(&l, "frames"));
    let checked = assert_fusable_frames_match_truth(&headers, &truth(&rig));
    assert!(checked > 200, "{checked} fusable frames");
    let by = &fused["frames"]["rejected_by_reason"];
    assert!(n(by, "pose_lost") + n(by, "extrapolated") >= 10, "{fused}");
    assert!(n(&fused["frames"], "fused") as usize <= checked, "{fused}");
}

#[test]
fn scanner_loss_reordering_and_duplication_are_counted_and_fused_once() {
    let _one = one_at_a_time();
    let s = scan_rig(
        "scanner",
        &[
            "--fault-at",
            "2.5:scanner-drop 5",
            "--fault-at",
            "3.0:scanner-reorder 4",
            "--fault-at",
            "3.5:scanner-duplicate 6",
            "--fault-at",
            "4.0:udp-truncate 2",
        ],
    );
    let serve = s.serve("fused");
    let rt = s
        .rt(&sweep(), Limits::default())
        .json(MISSION_LIMIT)
        .unwrap();
    let mut rig = s.rig;
    let sim = rig.stop_sim().unwrap();
    let fused = finish_serve(serve);
    let ss = &sim["sensors"];
    assert_eq!(n(ss, "profiles_dropped"), 5, "{ss}");
    assert_eq!(n(ss, "profiles_reordered"), 4, "{ss}");
    let sn = &rt["sensors"];
    assert_eq!(n(sn, "scanner_duplicates"), 6, "{sn}");
    assert_eq!(n(sn, "scanner_out_of_order"), 4, "{sn}");
    assert_eq!(n(sn, "scanner_bad_packets"), 2, "{sn}");
    // A lost profile and each late one leave a gap before them: flagged.
    assert!(n(sn, "flag_seq_gap") >= 2, "{sn}");
    assert_recorded(&rt, &rig.path("log.mcap"));
    let headers = frame_headers(&rig.path("log.mcap"));
    assert_frames_unique_and_in_order(&headers);
    // Every profile sent once is a frame; duplicates and truncated ones are not.
    let sent = n(ss, "profiles_sent") - n(ss, "profiles_dropped");
    assert!(
        headers.len() as u64 <= sent,
        "{} frames of {sent}",
        headers.len()
    );
    assert_fusable_frames_match_truth(&headers, &truth(&rig));
    let fr = &fused["frames"];
    assert_eq!(n(&fr["rejected_by_reason"], "duplicate"), 0, "{fused}");
    assert!(n(fr, "scanner_seq_gaps") >= 1, "{fused}");
}

#[test]
fn device_clock_jumps_are_flagged_never_fused_wrong() {
    let _one = one_at_a_time();
    let s = scan_rig(
        "clock",
        &[
            "--fault-at",
            "2.5:scanner-clock-jump 40",
            "--fault-at",
            "3.5:tracker-clock-jump 40",
        ],
    );
    let rt = s
        .rt(&sweep(), Limits::default())
        .json(MISSION_LIMIT)
        .unwrap();
    let mut rig = s.rig;
    let _ = rig.stop_sim().unwrap();
    let sn = &rt["sensors"];
    assert!(n(sn, "scanner_clock_jumps") >= 1, "{sn}");
    assert!(n(sn, "tracker_clock_jumps") >= 1, "{sn}");
    assert!(n(sn, "flag_clock_unsynced") > 0, "{sn}");
    assert_recorded(&rt, &rig.path("log.mcap"));
    let headers = frame_headers(&rig.path("log.mcap"));
    let checked = assert_fusable_frames_match_truth(&headers, &truth(&rig));
    assert!(checked > 200, "{checked} fusable frames");
}

#[test]
fn processing_killed_and_restarted_does_not_disturb_the_mission() {
    let _one = one_at_a_time();
    let s = scan_rig("restart", &[]);
    let mut first = s.serve("fused-1");
    let rt = s.rt(&sweep(), Limits::default());
    std::thread::sleep(Duration::from_secs(3));
    first.kill9();
    let second = s.serve("fused-2");
    let rt = rt.json(MISSION_LIMIT).unwrap();
    let mut rig = s.rig;
    let _ = rig.stop_sim().unwrap();
    let fused = finish_serve(second);
    assert_eq!(rt["phase"], "done", "{:?}", fault_names(&rt));
    assert!(fault_names(&rt).is_empty(), "{:?}", fault_names(&rt));
    let sn = &rt["sensors"];
    assert_eq!(n(sn, "frames_published"), n(sn, "frames"), "{sn}");
    assert_eq!(n(sn, "frames_loan_failed"), 0, "{sn}");
    assert_recorded(&rt, &rig.path("log.mcap"));
    // The restarted serve reconnected and fused what followed.
    assert!(n(&fused["frames"], "fused") > 100, "{fused}");
    assert!(
        !rig.path("fused-1/fused.ply").exists(),
        "the killed one wrote nothing"
    );
}

#[test]
fn stuck_processing_never_blocks_rt_control() {
    let _one = one_at_a_time();
    let s = scan_rig("stuck", &[]);
    let serve = s.serve("fused");
    let rt = s.rt(&sweep(), Limits::default());
    std::thread::sleep(Duration::from_secs(2));
    // Stopped, not dead: its queue fills and stays full.
    serve.signal(libc::SIGSTOP);
    let rt = rt.json(MISSION_LIMIT).unwrap();
    serve.signal(libc::SIGCONT);
    let mut rig = s.rig;
    let _ = rig.stop_sim().unwrap();
    let fused = finish_serve(serve);
    assert_eq!(rt["phase"], "done", "{:?}", fault_names(&rt));
    let sn = &rt["sensors"];
    assert!(
        n(sn, "frames_dropped_at_source") > 100,
        "refused and counted: {sn}"
    );
    assert_eq!(n(sn, "frames_published"), n(sn, "frames"), "{sn}");
    assert_eq!(n(sn, "frames_loan_failed"), 0, "{sn}");
    assert_recorded(&rt, &rig.path("log.mcap"));
    // It resumes where its queue left off: fewer frames, none twice.
    let fr = &fused["frames"];
    assert!(n(fr, "received") < n(sn, "frames"), "{fused}");
    assert!(n(fr, "fused") > 50, "{fused}");
    assert_eq!(n(&fr["rejected_by_reason"], "duplicate"), 0, "{fused}");
}

#[test]
fn full_disk_while_recording_keeps_the_mission_and_the_recorded_frames() {
    let _one = one_at_a_time();
    let s = scan_rig("disk-full", &[]);
    let serve = s.serve("fused");
    // The limit also caps the frames' shared-memory segment rt-control
    // creates (`ftruncate`), so it sits 24 MB above that; at ~10 MB/s of
    // frames the recording reaches it mid-mission (the arm rests 20 s).
    let limit_bytes = (mobiscan_shared::ipc::frames_pool_bytes() + 24_000_000) as u64;
    let (rt, status) = s
        .rt(
            &arm_sweep_steps(&["wait:20"]),
            Limits {
                file_size: Some(limit_bytes),
                ..Limits::default()
            },
        )
        .json_and_status(MISSION_LIMIT)
        .unwrap();
    // The summary is printed, and the status tells an unattended caller
    // that the log is incomplete.
    assert_eq!(status.code(), Some(3), "{rt}");
    let mut rig = s.rig;
    let _ = rig.stop_sim().unwrap();
    let fused = finish_serve(serve);
    let st = &rt["recording"]["stats"];
    assert_eq!(st["failed"], true, "{st}");
    assert!(n(st, "write_errors") >= 1, "{st}");
    // Recording is not safety: the mission finished, processing got everything.
    assert_eq!(rt["phase"], "done", "{:?}", fault_names(&rt));
    assert!(n(&fused["frames"], "fused") > 500, "{fused}");
    let size = std::fs::metadata(rig.path("log.mcap")).unwrap().len();
    assert!(size <= limit_bytes, "{size} > {limit_bytes}");
    let l = assert_recorded(&rt, &rig.path("log.mcap"));
    assert!(n(st, "frames_durable") > 100, "{st}");
    assert!(n(&l, "frames") < n(st, "frames"), "the tail was lost: {l}");
    let err = std::fs::read_to_string(rig.path("rt-control.stderr")).unwrap();
    assert!(err.contains("recording stopped"), "{err}");
    assert_eq!(
        err.matches("recording stopped").count(),
        1,
        "reported once: {err}"
    );
    assert!(err.contains("is incomplete"), "{err}");
}
