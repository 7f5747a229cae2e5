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

use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
use mobiscan_shared::frame::{FrameHeader, ScanPoint, flags};
use mobiscan_shared::record::{LogItem, LogReader};
use mobiscan_tests::harness::{Rig, SimOptions, arm_sweep_steps, one_at_a_time};
use nalgebra::Vector3;
use serde_json::Value;
use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::time::Duration;

/// Generous: lockstep runs as fast as the machine allows, slower when loaded.
const LIMIT: Duration = Duration::from_secs(600);

struct Run {
    headers: Vec<FrameHeader>,
    points: Vec<Vec<ScanPoint>>,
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
    let mut points = Vec::new();
    let mut h = std::collections::hash_map::DefaultHasher::new();
    while let Some(item) = reader.next_item() {
        if let LogItem::Frame(f) = item {
            for p in &f.points {
                p.point_in_scanner.map(f32::to_bits).hash(&mut h);
                (p.intensity, p.flags).hash(&mut h);
            }
            headers.push(f.header);
            points.push(f.points);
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
        points,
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
        h.base_from_scanner.translation.map(f64::to_bits),
        h.base_from_scanner.rotation.map(f64::to_bits),
    )
}

/// `world_from_base` as a frame's tracker pose and arm pose imply it.
fn implied_base(h: &FrameHeader) -> Vector3<f64> {
    (h.world_from_scanner.to_isometry() * h.base_from_scanner.to_isometry().inverse())
        .translation
        .vector
}

/// How far a frame's stamped scanner position is from the simulator's truth, m.
fn off_truth(run: &Run, h: &FrameHeader) -> f64 {
    let (p, _) = run.truth[&h.scanner_seq];
    (Vector3::from(h.world_from_scanner.translation) - Vector3::from(p)).norm()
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
    // second), worst 150 ns and 0.057 mm. Receive times are the tick's;
    // the stepped sensors add no random jitter on top, so every window's
    // minimum is a datagram that arrived exactly on a tick (it was 0.67 ms
    // with the jitter: see `STEPPED_JITTER_NS` in the simulator).
    assert!(fusable > 100, "{fusable}");
    assert!(worst_dt < 20_000, "{worst_dt} ns");

    assert!(worst_dp < 3e-4, "{worst_dp} m");

    // The arm's pose of every fusable frame (once the arm's clock map has
    // settled) puts the base where the others do: the base stands still.
    let with_arm: Vec<&FrameHeader> = a
        .headers
        .iter()
        .filter(|h| h.fusable() && h.flags & flags::ARM_POSE != 0)
        .collect();
    assert!(
        with_arm.len() * 10 >= fusable * 9,
        "{} of {fusable}",
        with_arm.len()
    );
    let bases: Vec<Vector3<f64>> = with_arm.iter().map(|h| implied_base(h)).collect();
    let median = Vector3::from_fn(|k, _| {
        let mut v: Vec<f64> = bases.iter().map(|b| b[k]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    });
    let spread = bases
        .iter()
        .map(|b| (b - median).norm())
        .fold(0.0, f64::max);
    eprintln!(
        "{} frames with the arm's pose: implied base within {spread:.6} m",
        bases.len()
    );
    // Measured: 0.097 mm (the tracker's noise); a mis-posed frame is 1-5 mm.
    assert!(spread < 1.5e-4, "{spread} m");
}

/// A stretch of the tracker's poses reads 2 mm off along the optical axis
/// (`tracker-pose-offset`) in a real lockstep run: the frames it stamped
/// are exactly the ones the pipeline's pose check rejects, with nothing
/// measured before them to check them against.
#[test]
fn a_mis_posed_stretch_is_caught_by_the_arm_in_a_real_run() {
    let _serial = one_at_a_time();
    let r = run(
        "lockstep-sensors-misposed",
        &["--fault-at", "1.25:tracker-pose-offset 120 2"],
    );
    assert_eq!(r.rt["phase"], "done", "{}", r.rt);
    // Frames whose stamped pose is off the truth by more than 1 mm, and
    // those more than 0.2 mm off (the fault's edges: a pose interpolated
    // between a right and a displaced sample).
    let off = |min: f64| -> Vec<u64> {
        r.headers
            .iter()
            .filter(|h| h.fusable() && off_truth(&r, h) > min)
            .map(|h| h.frame_id)
            .collect()
    };
    let (misposed, touched) = (off(1e-3), off(2e-4));
    assert!(misposed.len() >= 20, "{} frames mis-posed", misposed.len());
    let mut params = PipelineParams::default();
    params.pose_check.enabled = true;
    let pipeline = Pipeline::try_start(&params).unwrap();
    for (header, points) in r.headers.iter().zip(&r.points) {
        pipeline
            .submit(OwnedFrame {
                header: *header,
                points: points.clone(),
            })
            .unwrap();
    }
    let fusion = pipeline.finish().unwrap();
    let s = fusion.summary();
    eprintln!(
        "{} frames > 1 mm off, {} > 0.2 mm; pose check {}",
        misposed.len(),
        touched.len(),
        s["pose_check"]
    );
    // Every mis-posed frame is left out, and the pose check rejected no
    // frame that was right.
    assert!(
        misposed
            .iter()
            .all(|id| fusion.fused_ids.binary_search(id).is_err())
    );
    let rejected = s["pose_check"]["rejected"].as_u64().unwrap();
    assert!(
        (misposed.len() as u64..=touched.len() as u64).contains(&rejected),
        "{s}"
    );
    // The rest agreed to well within the bound (measured: 36 frames more
    // than 1 mm off, 36 rejected, the others within 0.059 mm).
    let max_agree = s["pose_check"]["max_offset_agree_mm"].as_f64().unwrap();
    assert!(max_agree < 0.2, "{s}");
}
