//! The operator page against a running simulated mission, as real
//! processes: `sim`, `rt-control run --operator` and `processing operator
//! --commands`, talking HTTP to the page's server. Pause holds the robot
//! (rt-control reports `held`, the pose stops changing), resume finishes the
//! mission, abort ends it with a controlled stop, and commands while no
//! mission runs are refused with a message.
//!
//! Needs the `sim`, `rt-control` and `processing` binaries of the same
//! profile (`cargo build --release --workspace --bins`). Free-running (wall
//! clock), so every wait is a generous deadline, never a timing check.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_tests::harness::{Proc, Rig, SimOptions, free_tcp_port, one_at_a_time};
use serde_json::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::Stdio;
use std::time::{Duration, Instant};

fn http(addr: SocketAddr, method: &str, path: &str) -> (u16, Value) {
    let mut tcp = TcpStream::connect(addr).unwrap();
    tcp.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    write!(tcp, "{method} {path} HTTP/1.1\r\nHost: t\r\n\r\n").unwrap();
    let mut raw = Vec::new();
    tcp.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw);
    let status = text.split(' ').nth(1).unwrap().parse().unwrap();
    let body = text.split_once("\r\n\r\n").unwrap().1;
    (status, serde_json::from_str(body).unwrap_or(Value::Null))
}

fn state(addr: SocketAddr) -> Value {
    http(addr, "GET", "/api/state").1
}

fn wait_for(addr: SocketAddr, what: &str, secs: u64, ok: impl Fn(&Value) -> bool) -> Value {
    let t0 = Instant::now();
    loop {
        let s = state(addr);
        if ok(&s) {
            return s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {what}; last state {s}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

struct Mission {
    addr: SocketAddr,
    rt: Option<Proc>,
    _op: Proc,
    // Last: the simulator dies after the processes that talk to it.
    rig: Rig,
}

fn start(tag: &str, steps: &[&str], exit_when_done: bool) -> Mission {
    let rig = Rig::start(tag, &SimOptions::default()).unwrap();
    let report = rig.path("report");
    std::fs::create_dir(&report).unwrap();
    let addr: SocketAddr = format!("127.0.0.1:{}", free_tcp_port().unwrap())
        .parse()
        .unwrap();
    let mut op = rig.command("processing").unwrap();
    op.args(["operator", "--commands", "--report"])
        .arg(&report)
        .args(["--bind", &addr.to_string(), "--mission", rig.prefix()])
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    let op = Proc::spawn("processing operator", &mut op).unwrap();
    let mut rt = rig.rt_command().unwrap();
    rt.args(["--operator", "--json", "--max-seconds", "240"])
        .args(steps)
        .args(exit_when_done.then_some("--exit-when-done"));
    let rt = rig.spawn("rt-control", &mut rt).unwrap();
    let t0 = Instant::now();
    while TcpStream::connect(addr).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "operator page did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    Mission {
        addr,
        rt: Some(rt),
        _op: op,
        rig,
    }
}

impl Mission {
    /// Asks rt-control to quit over its control socket.
    fn quit(&self) {
        let status = self
            .rig
            .command("rt-control")
            .unwrap()
            .arg("ctl")
            .arg(self.rig.path("rt-ctl.sock"))
            .arg("quit")
            .status()
            .unwrap();
        assert!(status.success());
    }

    /// Waits for rt-control to exit and returns its JSON summary.
    fn finish(mut self) -> Value {
        let rt = self.rt.take().unwrap();
        let out = rt.output(Duration::from_secs(300)).unwrap();
        let _ = self.rig.sim_ctl("quit");
        // The page server and the simulator are killed when `self` drops.
        mobiscan_tests::harness::json_of("rt-control", &out).unwrap()
    }
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn pause_holds_the_robot_and_resume_finishes_the_mission() {
    let _one = one_at_a_time();
    let m = start(
        "optest-pause",
        &[
            "--goal",
            "1.0,0,0",
            "--step",
            "wait:1",
            "--goal",
            "2.0,0.5,0.5",
            "--step",
            "wait:1",
            "--goal",
            "0.5,0,0",
        ],
        false,
    );
    let addr = m.addr;
    // A command before the mission runs is refused with the reason.
    let early = state(addr);
    if early["mission"]["phase"] != "running" {
        let (status, ack) = http(addr, "POST", "/api/command/pause");
        assert!(status == 409 || status == 502, "{status} {ack}");
    }
    let s = wait_for(addr, "the mission to run", 90, |s| {
        s["mission"]["phase"] == "running" && s["mission"]["rt_connected"] == true
    });
    assert_eq!(s["mission"]["steps_total"], 5);
    // Progress advances.
    wait_for(addr, "the first step to finish", 90, |s| {
        s["mission"]["steps_done"].as_u64() >= Some(1)
    });
    // Pause while driving to the second goal.
    wait_for(addr, "the base to move", 90, |s| {
        num(&s["world_from_base"][0]) > 1.05
    });
    let (status, ack) = http(addr, "POST", "/api/command/pause");
    assert_eq!(status, 200, "{ack}");
    assert_eq!(ack["accepted"], true);
    assert_eq!(ack["phase"], "running");
    let held = wait_for(addr, "rt-control to report held", 60, |s| {
        s["mission"]["pause"] == "held"
    });
    // Held: neither the pose nor the step changes.
    std::thread::sleep(Duration::from_millis(1500));
    let later = state(addr);
    assert_eq!(later["mission"]["pause"], "held");
    assert_eq!(
        later["mission"]["steps_done"],
        held["mission"]["steps_done"]
    );
    for i in 0..3 {
        let (a, b) = (
            num(&held["world_from_base"][i]),
            num(&later["world_from_base"][i]),
        );
        assert!((a - b).abs() < 1e-4, "pose moved while held: {a} -> {b}");
    }
    assert!(
        num(&later["counters"]["cycles"]) > num(&held["counters"]["cycles"]),
        "the control cycle keeps running while held"
    );
    let (status, again) = http(addr, "POST", "/api/command/pause");
    assert_eq!(status, 409, "{again}");
    assert!(
        again["message"]
            .as_str()
            .unwrap()
            .contains("already paused")
    );
    assert_eq!(state(addr)["last_command"]["command"], "pause");
    // Resume and finish.
    let (status, ack) = http(addr, "POST", "/api/command/resume");
    assert_eq!(status, 200, "{ack}");
    let done = wait_for(addr, "the mission to finish", 180, |s| {
        s["mission"]["phase"] == "done"
    });
    assert_eq!(done["mission"]["steps_done"], 5);
    assert_eq!(done["mission"]["pause"], "none");
    // No mission runs any more (rt-control holds in `done`): refused, with
    // the reason.
    let (status, ack) = http(addr, "POST", "/api/command/pause");
    assert_eq!(status, 409, "{ack}");
    assert_eq!(ack["accepted"], false);
    assert!(
        ack["message"]
            .as_str()
            .unwrap()
            .contains("no mission is running"),
        "{ack}"
    );
    m.quit();
    let rt = m.finish();
    assert_eq!(rt["steps_done"], 5);
    assert_eq!(rt["faults_latched"].as_array().unwrap().len(), 0, "{rt}");
    assert_eq!(
        rt["timing"]["cycle_allocations"], 0,
        "allocations in the cycle"
    );
}

#[test]
fn abort_stops_the_robot_and_ends_the_mission() {
    let _one = one_at_a_time();
    let m = start(
        "optest-abort",
        &["--goal", "3.0,0,0", "--step", "wait:30", "--goal", "0,0,0"],
        true,
    );
    let addr = m.addr;
    wait_for(addr, "the base to move", 90, |s| {
        num(&s["world_from_base"][0]) > 0.3
    });
    let (status, ack) = http(addr, "POST", "/api/command/abort");
    assert_eq!(status, 200, "{ack}");
    assert!(ack["message"].as_str().unwrap().contains("aborting"));
    let stopped = wait_for(addr, "the controlled stop", 60, |s| {
        s["mission"]["phase"] == "stopped" || s["mission"]["rt_connected"] == false
    });
    assert!(
        stopped["mission"]["steps_done"].as_u64() < Some(3),
        "the mission did not end early: {stopped}"
    );
    let rt = m.finish();
    assert_eq!(rt["phase"], "stopped", "{rt}");
    assert_eq!(
        rt["faults_latched"].as_array().unwrap().len(),
        0,
        "an abort is not a fault: {rt}"
    );
    assert!(
        num(&rt["pose"]["x"]) < 2.9,
        "stopped short of the goal: {rt}"
    );
}
