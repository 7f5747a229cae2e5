//! Lockstep with the sensors: the simulator steps its tracker and line
//! scanner on simulated time inside each tick, and rt-control's receivers
//! take in each tick's datagrams and decide its frames before the next
//! cycle. So the same mission gives the same frames — stamps, poses,
//! flags, points — in every run, however loaded the machine is, and every
//! frame's pose is the simulator's truth to within the tracker's noise.
//!
//! Real processes (`sim run --lockstep --sensors`, `rt-control run
//! --lockstep --sensors --record`), compared through the recorded MCAP and
//! the simulator's `truth.jsonl`. Needs the release binaries
//! (`cargo build --release --workspace --bins`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_shared::frame::{FrameHeader, flags};
use mobiscan_shared::record::{LogItem, LogReader};
use mobiscan_tests::harness::{Rig, SimOptions, arm_sweep_steps, one_at_a_time};
use serde_json::Value;
use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::time::Duration;

/// Generous: lockstep runs as fast as the machine allows, slower when loaded.
const LIMIT: Duration = Duration::from_secs(600);

struct Run {
    headers: Vec<FrameHeader>,
    points_digest: u64,
    truth: HashMap<u32, ([f64; 3], u64)>,
    rt: Value,
    sim: Value,
}

/// One lockstep mission: two arm moves with the scanner on, then a wait.
fn run(tag: &str, sim_args: &[&str]) -> Run {
    let opts = SimOptions {
        lockstep: true,
        sensors: true,
        ..SimOptions::default()
    }
    .args(sim_args);
    let mut rig = Rig::start(tag, &opts).unwrap();
    let log = rig.path("log.mcap");
    let mut cmd = rig.rt_command().unwrap();
    cmd.args(["--exit-when-done", "--json", "--record"])
        .arg(&log)
        .args(arm_sweep_steps(&["wait:0.5"]));
    let rt = rig.run_json("rt-control", &mut cmd, LIMIT).unwrap();
    let sim = rig.stop_sim().unwrap();
    let mut reader = LogReader::open(&log).unwrap();
    let mut headers = Vec::new();
    let mut h = std::collections::hash_map::DefaultHasher::new();
    while let Some(item) = reader.next_item() {
        if let LogItem::Frame(f) = item {
            for p in &f.points {
                p.point_in_scanner.map(f32::to_bits).hash(&mut h);
                (p.intensity, p.flags).hash(&mut h);
            }
            headers.push(f.header);
        }
    }
    let truth = std::fs::read_to_string(rig.path("truth.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .map(|t| {
            let p = &t["world_from_scanner"]["translation"];
            (
                t["seq"].as_u64().unwrap() as u32,
                (
                    [0, 1, 2].map(|i| p[i].as_f64().unwrap()),
                    t["host_time_ns"].as_u64().unwrap(),
                ),
            )
        })
        .collect();
    Run {
        headers,
        points_digest: h.finish(),
        truth,
        rt,
        sim,
    }
}

/// The header fields a run decides (the wall-clock ones are not among
/// them: none is, in lockstep).
fn decided(h: &FrameHeader) -> impl PartialEq + std::fmt::Debug {
    (
        h.frame_id,
        h.scanner_seq,
        h.flags,
        h.host_time_ns,
        h.received_ns,
        h.published_ns,
        h.point_count,
        h.step,
        h.world_from_scanner.translation.map(f64::to_bits),
        h.world_from_scanner.rotation.map(f64::to_bits),
    )
}

#[test]
fn lockstep_runs_are_identical_and_on_the_truth() {
    let _serial = one_at_a_time();
    let a = run("lockstep-sensors-a", &[]);
    // The second run beside a CPU hog on each core: slower, not different.
    let hogs: Vec<std::process::Child> = (0..2)
        .map(|_| {
            std::process::Command::new("sh")
                .args(["-c", "while :; do :; done"])
                .spawn()
                .unwrap()
        })
        .collect();
    let b = run("lockstep-sensors-b", &[]);
    for mut h in hogs {
        let _ = h.kill();
        let _ = h.wait();
    }
    assert_eq!(a.rt["phase"], "done", "{}", a.rt);
    assert_eq!(b.rt["phase"], "done", "{}", b.rt);
    assert_eq!(a.rt["lockstep"], true);
    let s = &a.rt["sensors"];
    assert!(s["frames"].as_u64().unwrap() > 300, "{s}");
    assert_eq!(s["frames_dropped_at_source"], 0, "{s}");
    assert_eq!(s["scanner_clock_jumps"], 0, "{s}");
    assert_eq!(s["tracker_clock_jumps"], 0, "{s}");
    // Every datagram the simulator sent was taken in.
    let sent = &a.sim["sensors"];
    assert_eq!(
        s["scanner_packets"], sent["scanner_datagrams"],
        "{s} {sent}"
    );
    assert_eq!(
        s["tracker_packets"], sent["tracker_datagrams"],
        "{s} {sent}"
    );

    // The same frames, bit for bit.
    assert_eq!(a.headers.len(), b.headers.len());
    for (x, y) in a.headers.iter().zip(&b.headers) {
        assert_eq!(decided(x), decided(y), "frame {}", x.frame_id);
    }
    assert_eq!(a.points_digest, b.points_digest);
    assert_eq!(a.rt["pose"], b.rt["pose"]);

    // On the truth: every fusable frame's exposure time and scanner
    // position (the clock map runs on 2 ms ticks of simulated receive
    // time; measured: well under the bounds).
    let mut fusable = 0;
    let (mut worst_dt, mut worst_dp) = (0u64, 0.0f64);
    for h in &a.headers {
        if h.flags & flags::CLOCK_UNSYNCED != 0 || !h.fusable() {
            continue;
        }
        let (p, t) = a.truth[&h.scanner_seq];
        let q = h.world_from_scanner.translation;
        let dp = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2)).sqrt();
        worst_dp = worst_dp.max(dp);
        worst_dt = worst_dt.max(h.host_time_ns.abs_diff(t));
        fusable += 1;
    }
    eprintln!(
        "{fusable} fusable frames: worst exposure-time error {worst_dt} ns, position {worst_dp:.6} m"
    );
    // Measured: 146 fusable frames (the clock maps settle in the first
    // second), worst 0.67 ms and 0.071 mm: receive times are the tick's, so
    // the clock map's minimum is quantised to the 2 ms cycle.
    assert!(fusable > 100, "{fusable}");
    assert!(worst_dt < 1_500_000, "{worst_dt} ns");
    assert!(worst_dp < 3e-4, "{worst_dp} m");
}
