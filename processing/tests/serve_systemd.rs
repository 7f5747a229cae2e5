//! `processing serve` under a `Type=notify` unit
//! (`config/systemd/mobiscan-processing.service`): the real binary, a real
//! notify socket (a Unix datagram socket, as systemd passes it in
//! `NOTIFY_SOCKET`) and a watchdog timeout in `WATCHDOG_USEC`. serve must
//! say `READY=1` once it is subscribed and its operator page listens,
//! send `STATUS=` lines with the counters, feed the watchdog while its
//! receive loop turns, and say `STOPPING=1` on the way out.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_shared::systemd::NotifyListener;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

fn config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/robot.yaml")
}

#[test]
fn ready_once_listening_status_with_counters_watchdog_and_stopping() {
    let dir = tempfile::tempdir().unwrap();
    let listener = NotifyListener::bind(&dir.path().join("notify.sock")).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_processing"))
        .args(["serve", "--config"])
        .arg(config())
        .arg("--out")
        .arg(dir.path().join("out"))
        .args(["--operator", "127.0.0.1:0", "--no-sor"])
        .args(["--log-interval", "0.3", "--max-seconds", "4"])
        .env(
            "MOBISCAN_IPC_PREFIX",
            format!("serve-notify-{}", std::process::id()),
        )
        .env("NOTIFY_SOCKET", listener.path())
        .env("WATCHDOG_USEC", "400000")
        .env_remove("WATCHDOG_PID")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    let mut page_answered = None;
    let messages = listener
        .collect_until_stopping(
            Duration::from_secs(120),
            || child.try_wait().unwrap().is_some(),
            |text| {
                if text.lines().any(|l| l == "READY=1") {
                    // Ready means listening: the page answers at once.
                    let addr = text
                        .split("page http://")
                        .nth(1)
                        .and_then(|r| r.split('/').next())
                        .unwrap_or_else(|| panic!("no page address in {text:?}"))
                        .to_string();
                    let mut tcp = std::net::TcpStream::connect(&addr).unwrap();
                    tcp.write_all(b"GET /api/state HTTP/1.1\r\nHost: t\r\n\r\n")
                        .unwrap();
                    let mut answer = String::new();
                    tcp.read_to_string(&mut answer).unwrap();
                    page_answered = Some(answer.starts_with("HTTP/1.1 200"));
                }
            },
        )
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "serve failed: {stderr}");

    let position = |what: &str| {
        messages
            .iter()
            .position(|m| m.lines().any(|l| l == what))
            .unwrap_or_else(|| panic!("no {what} in {messages:?}"))
    };
    let ready = position("READY=1");
    assert!(
        messages[ready].contains("STATUS=subscribed to serve-notify-"),
        "{}",
        messages[ready]
    );
    assert_eq!(
        page_answered,
        Some(true),
        "the page did not answer at READY"
    );
    let status = messages
        .iter()
        .position(|m| m.contains("STATUS=frames 0 received, 0 fused"))
        .unwrap_or_else(|| panic!("no counters in {messages:?}"));
    assert!(status > ready, "a status line before READY: {messages:?}");
    let keep_alive = position("WATCHDOG=1");
    let stopping = position("STOPPING=1");
    assert!(ready < keep_alive && keep_alive < stopping, "{messages:?}");
    assert_eq!(stopping, messages.len() - 1);
}
