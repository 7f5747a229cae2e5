//! rt-control's tracker and scanner receivers against the simulator, as
//! real processes: `sim run --sensors` (UDP tracker ~1 kHz, line scanner
//! ~300 Hz ray-cast against the part) + `rt-control run --sensors` +
//! `rt-control listen` subscribers on iceoryx2 shared memory.
//!
//! Each test uses its own iceoryx2 service prefix (`MOBISCAN_IPC_PREFIX`)
//! and its own UDP ports ([`mobiscan_tests::harness::Rig`]). They still run one at a time: the simulated
//! scanner ray-casts ~1 M rays/s, and three of them at once starve a
//! 2-core VM until the arm's 60 ms target watchdog trips (a load artefact,
//! not what these tests are about). Timeouts are generous; the assertions
//! are about outcomes, never wall time.
//!
//! Needs the `sim` and `rt-control` binaries of the same profile
//! (`cargo build --release --workspace --bins`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_tests::harness::{Proc, Rig, SimOptions, one_at_a_time};
use serde_json::Value;
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// Generous: free-running processes on a shared 2-core VM.
const LIMIT: Duration = Duration::from_secs(300);

/// The watchdogs widened: these tests are about frames, poses and
/// subscribers, and a VM stall that trips the arm's 40 ms serial timeout
/// ended one run after 84 frames.
fn rig(name: &str, sim_args: &[&str]) -> Rig {
    Rig::start(name, &SimOptions::sensors().widened().args(sim_args)).unwrap()
}

/// A `rt-control listen` subscriber; returns once it is subscribed.
fn listen(rig: &Rig, name: &str, args: &[&str]) -> Proc {
    let ready = rig.path(&format!("{name}.ready"));
    let mut cmd = rig.command("rt-control").unwrap();
    cmd.arg("listen")
        .arg("--ready")
        .arg(&ready)
        .arg("--out")
        .arg(rig.path(&format!("{name}.jsonl")))
        .args(["--json"])
        .args(args);
    let mut child = rig.spawn(name, &mut cmd).unwrap();
    mobiscan_tests::harness::wait_until("the listener to subscribe", LIMIT, || {
        ready.exists() || !child.running()
    })
    .unwrap();
    assert!(ready.exists(), "listener {name} died: {}", child.log_tail());
    child
}

fn rt_command(rig: &Rig, args: &[&str]) -> Command {
    let mut c = rig.rt_command().unwrap();
    c.args(["--exit-when-done", "--json"]).args(args);
    c
}

/// Runs rt-control to the end of its mission: its JSON summary.
fn run_rt(rig: &Rig, args: &[&str]) -> Value {
    rig.run_json("rt-control", &mut rt_command(rig, args), LIMIT)
        .unwrap()
}

fn json_of(child: Proc) -> Value {
    child.json(LIMIT).unwrap()
}

fn lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn n(v: &Value, k: &str) -> u64 {
    v[k].as_u64()
        .unwrap_or_else(|| panic!("{k} missing in {v}"))
}

fn dist(a: &Value, b: &Value) -> f64 {
    (0..3)
        .map(|i| a[i].as_f64().unwrap() - b[i].as_f64().unwrap())
        .map(|d| d * d)
        .sum::<f64>()
        .sqrt()
}

/// Frames carry the world pose the simulator's truth says, while the arm
/// moves; faults injected during the run are flagged, counted, and never
/// leave a fusable frame with a wrong pose.
#[test]
fn frames_match_truth_and_faults_are_flagged() {
    let _serial = one_at_a_time();
    let mut rig = rig(
        "truth",
        &[
            "--fault-at",
            "2.0:tracker-silent 200",
            "--fault-at",
            "2.5:udp-truncate 3",
            "--fault-at",
            "3.0:udp-duplicate 4",
        ],
    );
    let listener = listen(&rig, "frames", &["--seconds", "90", "--idle-exit", "3"]);
    let rt = run_rt(
        &rig,
        &[
            "--step",
            "arm-joints:0.3,-0.3,0.5,0.0,0.6,0.0",
            "--step",
            "arm-joints:-0.2,-0.2,0.6,0.1,0.5,0.0",
            "--step",
            "wait:4",
            "--record",
            rig.path("log.mcap").to_str().unwrap(),
        ],
    );
    let sim = rig.stop_sim().unwrap();
    let heard = json_of(listener);
    assert_eq!(n(&heard, "frames"), n(&rt["sensors"], "frames"), "{heard}");
    // The mission itself may end on an arm comms fault when the VM is
    // starved (free-running processes); the frames are what is checked.
    let s = &rt["sensors"];
    assert!(n(s, "frames") > 300, "{s}");
    assert_eq!(n(s, "frames_published"), n(s, "frames"), "{s}");
    assert_eq!(n(s, "frames_dropped_at_source"), 0, "{s}");
    // After start-up the receiver threads allocate one small block per
    // frame, inside iceoryx2 0.10's loan (the sample's shared state, an
    // `Rc` made by every loan API; located in rt-control's
    // sensors/scanner.rs documentation), and nothing else: dead-node
    // cleanup, which lists directories, runs on the janitor thread.
    assert!(
        n(s, "receiver_allocations") <= n(s, "frames"),
        "receiver threads allocate beyond the loans: {s}"
    );
    // Every injected fault is seen and counted. (Clock jumps are covered by
    // the unit tests of the clock map and the scanner receiver: the free
    // run here may end before a late fault.)
    assert!(
        n(s, "flag_pose_lost") + n(s, "flag_extrapolated") >= 20,
        "tracker silent: {s}"
    );
    assert!(n(s, "scanner_bad_packets") >= 1, "truncated profiles: {s}");
    assert!(
        n(s, "scanner_duplicates") + n(s, "tracker_duplicates") >= 1,
        "duplicates: {s}"
    );
    assert!(n(s, "flag_clock_unsynced") > 0, "{s}");
    assert!(n(&sim["sensors"], "truncated") >= 1);

    // Compare the frames received over shared memory with the truth.
    let truth: HashMap<u64, Value> = lines(&rig.path("truth.jsonl"))
        .into_iter()
        .map(|t| (t["seq"].as_u64().unwrap(), t))
        .collect();
    let frames = lines(&rig.path("frames.jsonl"));
    assert!(
        frames.len() as u64 >= n(s, "frames") - 5,
        "{} received",
        frames.len()
    );
    let mut fusable = 0;
    let mut errs = Vec::new();
    let mut last_id: Option<u64> = None;
    for f in &frames {
        let id = f["frame_id"].as_u64().unwrap();
        if let Some(l) = last_id {
            assert!(id > l, "frame ids go backwards");
        }
        last_id = Some(id);
        let flags = f["flags"].as_u64().unwrap();
        let fus = f["fusable"].as_bool().unwrap();
        // Fusable exactly when interpolated with nothing forbidding it.
        assert_eq!(fus, flags & 1 != 0 && flags & 0b1110 == 0, "{f}");
        if !fus {
            continue;
        }
        fusable += 1;
        let t = &truth[&f["scanner_seq"].as_u64().unwrap()];
        assert_eq!(f["points"], t["points"], "{f}");
        let e = dist(
            &f["world_from_scanner"]["translation"],
            &t["world_from_scanner"]["translation"],
        );
        let dt = (f["host_time_ns"].as_i64().unwrap() - t["host_time_ns"].as_i64().unwrap()).abs();
        assert!(dt < 2_000_000, "exposure time off by {dt} ns: {f}");
        errs.push(e);
    }
    assert!(fusable > 200, "{fusable} fusable frames");
    errs.sort_by(f64::total_cmp);
    let p50 = errs[errs.len() / 2];
    let max = errs[errs.len() - 1];
    // Tracker noise is 20 µm per axis; the arm moves up to ~1 m/s at the
    // scanner, so 1 mm bounds timing and interpolation errors.
    assert!(p50 < 200e-6, "median world position error {p50} m");
    assert!(max < 1e-3, "max world position error {max} m");

    // The MCAP log holds the same frames.
    let out = rig
        .command("rt-control")
        .unwrap()
        .arg("log-stats")
        .arg(rig.path("log.mcap"))
        .arg("--json")
        .output()
        .unwrap();
    assert!(out.status.success());
    let log: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(n(&log, "frames"), n(s, "frames"), "{log}");
    assert_eq!(n(&log, "points"), n(s, "points"), "{log}");
    assert!(log["has_footer"].as_bool().unwrap());
    assert!(
        n(&log, "tracker_poses") > 1000 && n(&log, "events") >= 3,
        "{log}"
    );
    assert!(n(&log, "robot_states") > 10, "{log}");
}

/// A subscriber that never reads fills its queue: further frames are
/// dropped at the source and counted; one killed with -9 mid-run is
/// cleaned up. Neither disturbs the control cycle, and a subscriber that
/// keeps reading still gets every frame.
#[test]
fn stalled_and_killed_subscribers_do_not_disturb_the_cycle() {
    let _serial = one_at_a_time();
    // With the configuration's real-time placement: the claim is about the
    // cycle, and without its FIFO priority the cycle competes with the
    // test's own five processes on two cores.
    let mut rig = Rig::start(
        "stall",
        &SimOptions::sensors()
            .widened()
            .realtime()
            .args(&["--points", "2000"]),
    )
    .unwrap();
    let mut stalled = listen(&rig, "stalled", &["--never-read", "--seconds", "90"]);
    let reader = listen(&rig, "reader", &["--seconds", "90", "--idle-exit", "3"]);
    let mut victim = listen(&rig, "victim", &["--seconds", "90"]);
    let rt_child = rig
        .spawn("rt-control", &mut rt_command(&rig, &["--step", "wait:10"]))
        .unwrap();
    std::thread::sleep(Duration::from_secs(3));
    victim.kill9(); // no cleanup of its iceoryx2 resources
    let rt = rt_child.json(LIMIT).unwrap();
    let _ = rig.stop_sim();
    stalled.kill9();
    let heard = json_of(reader);
    assert_eq!(n(&heard, "frame_id_gaps"), 0, "{heard}");
    assert_eq!(rt["phase"], "done", "{}", rt["fault_history"]);
    assert!(rt["faults_latched"].as_array().unwrap().is_empty());
    let s = &rt["sensors"];
    let frames = n(s, "frames");
    assert!(frames > 500, "{s}");
    // The stalled subscriber's queue holds FRAMES_SUBSCRIBER_BUFFER
    // frames; the rest were refused for it and counted, at the source,
    // without the scanner thread waiting for it (every frame was still
    // published, and the reader below got them all).
    let buffer = mobiscan_shared::frame::service::FRAMES_SUBSCRIBER_BUFFER as u64;
    assert!(
        frames > buffer + 500,
        "too short to overflow the queue: {s}"
    );
    assert!(
        n(s, "frames_dropped_at_source") >= frames - buffer - 100,
        "{s}"
    );
    assert_eq!(n(s, "frames_published"), frames, "{s}");
    assert_eq!(n(s, "frames_loan_failed"), 0, "{s}");
    // The reading subscriber saw every frame, in order, without gaps.
    let got = lines(&rig.path("reader.jsonl"));
    assert!(got.len() as u64 >= frames - 5, "{} of {frames}", got.len());
    for w in got.windows(2) {
        assert_eq!(
            w[1]["frame_id"].as_u64().unwrap(),
            w[0]["frame_id"].as_u64().unwrap() + 1
        );
    }
    // The cycle ran for the whole mission in real time and kept its rate.
    // A cycle that waited on a subscriber would have stopped for good (the
    // stalled one never reads); what is bounded here is the scheduling
    // noise of a shared VM without a real-time kernel, where even a FIFO
    // cycle on its own CPU is held off a few milliseconds by kernel work at
    // times (1.6 % of deadlines skipped in one run here, none in another).
    let timing = &rt["timing"];
    let cycles = n(&rt, "cycles");
    let skipped = n(timing, "skipped_deadlines");
    let period_ns = n(&rt, "period_ns");
    eprintln!("cycle timing: {timing}; placement: {}", rt["rt"]);
    assert!(
        (cycles + skipped) * period_ns >= 10_000_000_000,
        "{cycles} cycles + {skipped} skipped: {timing}"
    );
    assert!(skipped <= cycles / 10, "{timing}");
}

/// `kill -9` of rt-control while recording: the log still opens, every
/// complete chunk is read, at most the chunk in progress is lost.
#[test]
fn mcap_log_survives_kill_9() {
    let _serial = one_at_a_time();
    let mut rig = rig("kill9", &["--points", "2000"]);
    let log = rig.path("log.mcap");
    let mut rt = rig
        .spawn(
            "rt-control",
            &mut rt_command(
                &rig,
                &["--step", "wait:30", "--record", log.to_str().unwrap()],
            ),
        )
        .unwrap();
    // Wait until at least a few chunks are on disk.
    mobiscan_tests::harness::wait_until("the log to grow", Duration::from_secs(60), || {
        std::fs::metadata(&log).map_or(0, |m| m.len()) >= 10 << 20
    })
    .unwrap();
    rt.kill9();
    let _ = rig.stop_sim();
    let size = std::fs::metadata(&log).unwrap().len();
    let out = rig
        .command("rt-control")
        .unwrap()
        .arg("log-stats")
        .arg(&log)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(!v["has_footer"].as_bool().unwrap(), "{v}");
    assert_eq!(n(&v, "chunks_bad"), 0, "{v}");
    assert!(n(&v, "chunks_ok") >= 2, "{v}");
    // At most the chunk in progress (4 MiB + one frame) is lost.
    assert!(n(&v, "bytes_lost") <= (4 << 20) + 100_000, "{v}");
    assert!(n(&v, "bytes_lost") < size);
    assert!(n(&v, "frames") > 100, "{v}");
    assert!(n(&v, "frames_incomplete") <= 1, "{v}");
}
