//! rt-control under a `Type=notify` unit: the real binary, a real notify
//! socket (a Unix datagram socket, as systemd passes it in `NOTIFY_SOCKET`)
//! and a watchdog timeout in `WATCHDOG_USEC`. The process must report
//! `READY=1` once its cycle runs, feed the watchdog while cycles complete,
//! and say `STOPPING=1` when the run ends.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_shared::systemd::NotifyListener;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

fn config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/robot.yaml")
}

#[test]
fn reports_ready_feeds_the_watchdog_and_says_stopping() {
    let dir = tempfile::tempdir().unwrap();
    let listener = NotifyListener::bind(&dir.path().join("notify.sock")).unwrap();
    let sim_dir = dir.path().join("sim");
    std::fs::create_dir(&sim_dir).unwrap();
    // No simulator answers on the bus: the drives never come up and the
    // controller faults after its bring-up timeout, but the cycle keeps
    // running, which is what the watchdog supervises.
    let mut child = Command::new(env!("CARGO_BIN_EXE_rt-control"))
        .args(["run", "--config"])
        .arg(config())
        .arg("--sim-dir")
        .arg(&sim_dir)
        .args([
            "--no-arm",
            "--no-rt",
            "--lidar-bind",
            "127.0.0.1:0",
            "--max-seconds",
            "3",
        ])
        .env("NOTIFY_SOCKET", listener.path())
        .env("WATCHDOG_USEC", "400000")
        .env_remove("WATCHDOG_PID")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    let messages = listener
        .collect_until_stopping(
            Duration::from_secs(60),
            || child.try_wait().unwrap().is_some(),
            |_| {},
        )
        .unwrap();
    let output = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "rt-control failed: {stderr}");

    let lines: Vec<&str> = messages.iter().flat_map(|m| m.lines()).collect();
    let position = |wanted: &str| lines.iter().position(|l| *l == wanted);
    let ready = position("READY=1").unwrap_or_else(|| panic!("no READY=1 in {lines:?}"));
    let stopping = position("STOPPING=1").unwrap_or_else(|| panic!("no STOPPING=1 in {lines:?}"));
    assert!(ready < stopping, "READY after STOPPING: {lines:?}");
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("STATUS=control cycle running")),
        "no status line with READY: {lines:?}"
    );
    // Three seconds of cycles with a 400 ms timeout: a ping every 200 ms.
    let pings = lines.iter().filter(|l| **l == "WATCHDOG=1").count();
    assert!(pings >= 3, "only {pings} watchdog pings in {lines:?}");
}
