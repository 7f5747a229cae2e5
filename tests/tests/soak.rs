//! Soak: the same short mission again and again on one simulator and one
//! long-lived `processing serve` (which serves mission after mission), a
//! new `rt-control run --record` each time, as on the robot where the
//! services stay up across missions. Per mission it measures, from
//! `/proc`: the resident and peak memory (`VmRSS`, `VmHWM`) and open file
//! descriptors of serve and the simulator (and rt-control's peak while it
//! ran), the iceoryx2 files in `/dev/shm` each process maps or holds, and
//! how much each log grew. It asserts none of these grows without bound
//! (the mean of the last third of the missions within a margin of the
//! first third's) and that every mission's fused result matches the
//! first's within noise.
//!
//! Memory must level off: over the second half of the missions serve's
//! resident memory may grow by at most [`SETTLED_GROWTH_KB`] per mission
//! (a least-squares slope, so one allocator step does not decide it).
//!
//! 10 missions by default (about three minutes); `MOBISCAN_SOAK_MINUTES=30`
//! runs missions for that long. The figures are printed (`--nocapture`)
//! for the README.
//!
//! The ceilings test runs rt-control and processing serve at the
//! documented per-process ceilings (address space and open files, as
//! `prlimit --as --nofile` sets them) through a short mission.
//!
//! Needs `cargo build --release --workspace --bins`.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../src/faults.rs"]
mod faults;

use faults::{Limits, MISSION_LIMIT, assert_recorded, limit, n, shm_held, thirds, usage};
use mobiscan_tests::harness::{Proc, Rig, SimOptions, arm_sweep_steps, one_at_a_time, wait_until};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

/// The arm leaves its start pose, sweeps, and comes back to it, so every
/// mission scans the same and ends where the next begins.
fn mission_steps() -> Vec<String> {
    arm_sweep_steps(&["arm-joints:0.0,-0.3,0.5,0.0,0.6,0.0", "wait:2"])
}

fn serve_command(rig: &Rig, out: &Path, limits: Limits, once: bool) -> Command {
    let mut cmd = rig.command("processing").unwrap();
    cmd.args(["serve", "--config"])
        .arg(rig.config())
        .arg("--out")
        .arg(out)
        .args(["--log-interval", "5"]);
    if once {
        cmd.args(["--exit-on-complete", "--json"]);
    }
    limit(&mut cmd, limits);
    cmd
}

/// Starts serve with its stderr in `DIR/NAME.stderr` (stdout as given).
fn start_serve(rig: &Rig, name: &str, cmd: &mut Command, stdout: Stdio) -> Proc {
    let log = rig.path(&format!("{name}.stderr"));
    cmd.stdout(stdout)
        .stderr(std::fs::File::create(&log).unwrap());
    let p = Proc::spawn(name, cmd).unwrap();
    let _ = wait_until("serve to start", Duration::from_secs(10), || {
        std::fs::metadata(&log).is_ok_and(|m| m.len() > 0)
    });
    // Subscribed a moment after its first log line.
    std::thread::sleep(Duration::from_millis(500));
    p
}

/// Missions of the default soak.
const MISSIONS: usize = 10;

/// Serve's resident memory may grow by at most this much per mission over
/// the second half of the soak, kB. A leaked frame per frame would be
/// ~100 MB per mission, a leaked map per mission ~1 MB.
const SETTLED_GROWTH_KB: f64 = 256.0;

/// Least-squares slope of `v` against its index (per mission).
fn slope(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    if v.len() < 2 {
        return 0.0;
    }
    let mean_x = (n - 1.0) / 2.0;
    let mean_y = v.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, y) in v.iter().enumerate() {
        let dx = i as f64 - mean_x;
        sxy += dx * (y - mean_y);
        sxx += dx * dx;
    }
    sxy / sxx
}

fn mtime(p: &Path) -> Option<SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

fn size(p: &Path) -> u64 {
    std::fs::metadata(p).map_or(0, |m| m.len())
}

#[derive(Debug, Default, Clone)]
struct Row {
    serve_rss_kb: f64,
    serve_hwm_kb: f64,
    serve_fds: f64,
    serve_shm: f64,
    sim_rss_kb: f64,
    sim_fds: f64,
    rt_hwm_kb: f64,
    rt_fds: f64,
    rt_shm: f64,
    serve_log_bytes: f64,
    rt_log_bytes: f64,
    fused_frames: u64,
    voxels: u64,
}

/// Runs one mission; polls rt-control's usage while it runs.
fn mission(rig: &Rig, i: usize, log: &Path) -> (Value, f64, f64, f64) {
    let mut cmd = rig.rt_command().unwrap();
    cmd.args(["--exit-when-done", "--json", "--record"])
        .arg(log)
        .args(mission_steps());
    let mut rt = rig.spawn(&format!("rt-{i}"), &mut cmd).unwrap();
    let (mut hwm, mut fds, mut shm) = (0u64, 0u64, 0usize);
    let t0 = Instant::now();
    while rt.running() && t0.elapsed() < MISSION_LIMIT {
        if let Some(u) = usage(rt.id()) {
            hwm = hwm.max(u.hwm_kb);
            fds = fds.max(u.fds);
        }
        shm = shm.max(shm_held(rt.id()).len());
        std::thread::sleep(Duration::from_millis(100));
    }
    let v = rt.json(Duration::from_secs(30)).unwrap();
    (v, hwm as f64, fds as f64, shm as f64)
}

#[test]
fn repeated_missions_do_not_grow_and_repeat_their_result() {
    let _one = one_at_a_time();
    let minutes: Option<f64> = std::env::var("MOBISCAN_SOAK_MINUTES")
        .ok()
        .and_then(|m| m.parse().ok());
    let mut rig = Rig::start(
        "soak",
        &SimOptions::sensors().widened().args(&["--points", "2000"]),
    )
    .unwrap();
    let out = rig.path("fused");
    let serve_log = rig.path("serve.stderr");
    let mut cmd = serve_command(&rig, &out, Limits::default(), false);
    let mut serve = start_serve(&rig, "serve", &mut cmd, Stdio::null());
    let sim_pid = rig.sim().unwrap().id();
    let started = Instant::now();
    let mut rows: Vec<Row> = Vec::new();
    for i in 0.. {
        let done = match minutes {
            Some(m) => i >= 6 && started.elapsed().as_secs_f64() >= m * 60.0,
            None => i >= MISSIONS,
        };
        if done {
            break;
        }
        let summary = out.join("summary.json");
        let before = mtime(&summary);
        let serve_log_before = size(&serve_log);
        let log = rig.path(&format!("mission-{i}.mcap"));
        let (rt, rt_hwm, rt_fds, rt_shm) = mission(&rig, i, &log);
        assert_eq!(rt["phase"], "done", "mission {i}: {}", rt["fault_history"]);
        assert_recorded(&rt, &log);
        let rt_log_bytes = size(&rig.path(&format!("rt-{i}.stderr"))) as f64;
        std::fs::remove_file(&log).unwrap();
        wait_until("serve's mission summary", Duration::from_secs(90), || {
            mtime(&summary).is_some_and(|t| Some(t) != before)
        })
        .unwrap();
        // Written atomically (temporary file, then rename): complete.
        let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
        assert!(serve.running(), "serve died: {}", serve.log_tail());
        let su = usage(serve.id()).unwrap();
        let sim = usage(sim_pid).unwrap();
        let row = Row {
            serve_rss_kb: su.rss_kb as f64,
            serve_hwm_kb: su.hwm_kb as f64,
            serve_fds: su.fds as f64,
            serve_shm: shm_held(serve.id()).len() as f64,
            sim_rss_kb: sim.rss_kb as f64,
            sim_fds: sim.fds as f64,
            rt_hwm_kb: rt_hwm,
            rt_fds,
            rt_shm,
            serve_log_bytes: (size(&serve_log) - serve_log_before) as f64,
            rt_log_bytes,
            fused_frames: n(&s["frames"], "fused"),
            voxels: n(&s, "voxels"),
        };
        eprintln!(
            "soak mission {i}: {row:?} pose check {} map check {}",
            s["pose_check"], s["map_check"]
        );
        rows.push(row);
    }
    serve.signal(libc::SIGTERM);
    let _ = serve.output(Duration::from_secs(60));
    let _ = rig.stop_sim();
    let col = |f: fn(&Row) -> f64| rows.iter().map(f).collect::<Vec<f64>>();
    let bounded = |name: &str, v: Vec<f64>, rel: f64, abs: f64| {
        let (first, last) = thirds(&v);
        eprintln!("soak {name}: first third {first:.0}, last third {last:.0} ({v:?})");
        assert!(
            last <= first * (1.0 + rel) + abs,
            "{name} grows: first third {first}, last third {last}: {v:?}"
        );
    };
    // Memory: allocator caches settle within the first missions; a leak of
    // a frame (64 KiB) per frame would add ~100 MB per mission.
    let rss = col(|r| r.serve_rss_kb);
    let second_half = &rss[rss.len() / 2..];
    let growth = slope(second_half);
    eprintln!(
        "soak serve VmRSS growth over missions {}..{}: {growth:.0} kB per mission",
        rss.len() / 2,
        rss.len()
    );
    assert!(
        growth <= SETTLED_GROWTH_KB,
        "serve's memory does not level off: {growth:.0} kB per mission over the second half \
         (at most {SETTLED_GROWTH_KB}): {rss:?}"
    );
    bounded("serve VmRSS kB", rss, 0.10, 16_384.0);
    bounded("serve VmHWM kB", col(|r| r.serve_hwm_kb), 0.10, 16_384.0);
    bounded("sim VmRSS kB", col(|r| r.sim_rss_kb), 0.10, 16_384.0);
    bounded("rt-control VmHWM kB", col(|r| r.rt_hwm_kb), 0.10, 16_384.0);
    bounded("serve fds", col(|r| r.serve_fds), 0.0, 4.0);
    bounded("sim fds", col(|r| r.sim_fds), 0.0, 4.0);
    bounded("rt-control fds", col(|r| r.rt_fds), 0.0, 4.0);
    bounded("serve /dev/shm files", col(|r| r.serve_shm), 0.0, 2.0);
    bounded("rt-control /dev/shm files", col(|r| r.rt_shm), 0.0, 2.0);
    bounded(
        "serve log bytes per mission",
        col(|r| r.serve_log_bytes),
        0.5,
        4096.0,
    );
    bounded(
        "rt-control log bytes per mission",
        col(|r| r.rt_log_bytes),
        0.5,
        4096.0,
    );
    // Every mission fuses what the first did, within noise (frame counts
    // follow wall-clock step durations; the voxels are the scanned surface).
    let first = &rows[0];
    for (i, r) in rows.iter().enumerate() {
        let df = (r.fused_frames as f64 / first.fused_frames as f64 - 1.0).abs();
        let dv = (r.voxels as f64 / first.voxels as f64 - 1.0).abs();
        assert!(
            df < 0.2,
            "mission {i} fused {} frames, the first {}",
            r.fused_frames,
            first.fused_frames
        );
        assert!(
            dv < 0.1,
            "mission {i} fused {} voxels, the first {}",
            r.voxels,
            first.voxels
        );
    }
    eprintln!(
        "soak: {} missions in {:.0} s",
        rows.len(),
        started.elapsed().as_secs_f64()
    );
}

/// The documented per-process ceilings (README, "Running on the robot";
/// the systemd units' `MemoryMax=` and `LimitNOFILE=`), here as address
/// space, the stricter limit a test can set without cgroups.
const RT_AS: u64 = 2 << 30;
const RT_NOFILE: u64 = 256;
const SERVE_AS: u64 = 8 << 30;
const SERVE_NOFILE: u64 = 256;

#[test]
fn a_mission_runs_within_the_documented_ceilings() {
    let _one = one_at_a_time();
    let mut rig = Rig::start(
        "ceilings",
        &SimOptions::sensors().widened().args(&["--points", "2000"]),
    )
    .unwrap();
    let out: PathBuf = rig.path("fused");
    let mut cmd = serve_command(
        &rig,
        &out,
        Limits {
            address_space: Some(SERVE_AS),
            open_files: Some(SERVE_NOFILE),
            ..Limits::default()
        },
        true,
    );
    let serve = start_serve(&rig, "serve", &mut cmd, Stdio::piped());
    let log = rig.path("mission.mcap");
    let mut cmd = rig.rt_command().unwrap();
    cmd.args(["--exit-when-done", "--json", "--record"])
        .arg(&log)
        .args(mission_steps());
    limit(
        &mut cmd,
        Limits {
            address_space: Some(RT_AS),
            open_files: Some(RT_NOFILE),
            ..Limits::default()
        },
    );
    let rt = rig.run_json("rt-control", &mut cmd, MISSION_LIMIT).unwrap();
    let fused = serve.json(Duration::from_secs(120)).unwrap();
    let _ = rig.stop_sim();
    assert_eq!(rt["phase"], "done", "{}", rt["fault_history"]);
    assert_recorded(&rt, &log);
    assert!(n(&fused["frames"], "fused") > 200, "{fused}");
    assert_eq!(fused["mission_complete"], true, "{fused}");
}
