//! The operator page's HTTP server from the outside, over raw TCP: the
//! token off loopback, report files that cannot escape their directory,
//! malformed requests, unknown commands, and a slow client that does not
//! hold up anyone else.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_processing::operator::{CreateError, OperatorServer};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

const TOKEN: &str = "test-token-0123456789abcdef";

/// Sends raw bytes, returns (status, body).
fn exchange(addr: SocketAddr, raw: &[u8]) -> (u16, String) {
    let mut tcp = TcpStream::connect(addr).unwrap();
    tcp.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    tcp.write_all(raw).unwrap();
    let mut answer = Vec::new();
    tcp.read_to_end(&mut answer).unwrap();
    let text = String::from_utf8_lossy(&answer).into_owned();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {text:?}"));
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (status, body)
}

fn get(addr: SocketAddr, path: &str, extra: &str) -> (u16, String) {
    exchange(
        addr,
        format!("GET {path} HTTP/1.1\r\nHost: t\r\n{extra}\r\n").as_bytes(),
    )
}

fn loopback_server(dir: &std::path::Path) -> OperatorServer {
    OperatorServer::builder()
        .bind("127.0.0.1:0".parse().unwrap())
        .report_dir(dir)
        .create()
        .unwrap()
}

#[test]
fn off_loopback_needs_a_token_and_refuses_requests_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let any: SocketAddr = "0.0.0.0:0".parse().unwrap();
    let err = OperatorServer::builder()
        .bind(any)
        .report_dir(dir.path())
        .create()
        .unwrap_err();
    assert!(matches!(err, CreateError::TokenRequired(_)), "{err}");
    let short = OperatorServer::builder()
        .bind(any)
        .token(Some("short".into()))
        .create()
        .unwrap_err();
    assert!(matches!(short, CreateError::BadToken), "{short}");
    let server = OperatorServer::builder()
        .bind(any)
        .token(Some(TOKEN.into()))
        .report_dir(dir.path())
        .create()
        .unwrap();
    // Talk to it over loopback only (it listens on every interface).
    let addr = SocketAddr::from(([127, 0, 0, 1], server.local_addr().port()));
    for path in ["/", "/api/state", "/api/cloud", "/report/report.json"] {
        let (status, body) = get(addr, path, "");
        assert_eq!(status, 401, "{path}: {body}");
        assert!(body.contains("token"), "{body}");
    }
    let (status, _) = get(
        addr,
        "/api/state",
        "Authorization: Bearer wrong-token-0123456789ab\r\n",
    );
    assert_eq!(status, 401);
    let (status, _) = exchange(addr, b"POST /api/command/pause HTTP/1.1\r\nHost: t\r\n\r\n");
    assert_eq!(status, 401, "commands need the token too");
    let (status, body) = get(
        addr,
        "/api/state",
        &format!("Authorization: Bearer {TOKEN}\r\n"),
    );
    assert_eq!(status, 200, "{body}");
    let (status, body) = get(addr, &format!("/?token={TOKEN}"), "");
    assert_eq!(status, 200);
    assert!(body.contains("mobiscan operator"));
}

#[test]
fn report_files_cannot_escape_the_report_directory() {
    let outer = tempfile::tempdir().unwrap();
    let dir = outer.path().join("report");
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(dir.join("report.json"), r#"{"tolerance_mm": 0.5}"#).unwrap();
    std::fs::write(outer.path().join("secret.txt"), "secret").unwrap();
    std::os::unix::fs::symlink(outer.path().join("secret.txt"), dir.join("link.txt")).unwrap();
    let server = loopback_server(&dir);
    let addr = server.local_addr();
    let (status, body) = get(addr, "/report/report.json", "");
    assert_eq!(status, 200);
    assert!(body.contains("tolerance_mm"));
    for (path, want) in [
        ("/report/../secret.txt", 400),
        ("/report/..%2fsecret.txt", 400),
        ("/report//etc/passwd", 400),
        ("/report/a/../../secret.txt", 400),
        ("/report/link.txt", 403),
        ("/report/missing.json", 404),
    ] {
        let (status, body) = get(addr, path, "");
        assert_eq!(status, want, "{path}: {body}");
        assert!(!body.contains("secret\""), "{path} leaked: {body}");
    }
    let (status, state) = get(addr, "/api/state", "");
    assert_eq!(status, 200);
    let state: serde_json::Value = serde_json::from_str(&state).unwrap();
    assert_eq!(state["report_ready"], true);
}

#[test]
fn malformed_requests_and_unknown_commands_are_refused_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let server = loopback_server(dir.path());
    let addr = server.local_addr();
    for (raw, want) in [
        (&b"GARBAGE\r\n\r\n"[..], 400),
        (b"GET / HTTP/9.9\r\n\r\n", 400),
        (b"GET nothing HTTP/1.1\r\n\r\n", 400),
        (b"GET / HTTP/1.1\r\nno-colon-here\r\n\r\n", 400),
        (b"\xff\xfe\xfd / HTTP/1.1\r\n\r\n", 400),
        (
            b"POST /api/command/pause HTTP/1.1\r\nContent-Length: 999999\r\n\r\n",
            413,
        ),
        (
            b"POST /api/command/pause HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n",
            400,
        ),
        (b"DELETE /api/state HTTP/1.1\r\n\r\n", 405),
        (b"GET /api/command/pause HTTP/1.1\r\n\r\n", 405),
        (b"GET /nowhere HTTP/1.1\r\n\r\n", 404),
        (b"POST /api/command/start HTTP/1.1\r\n\r\n", 400),
        (b"POST /api/command/status HTTP/1.1\r\n\r\n", 400),
    ] {
        let (status, body) = exchange(addr, raw);
        assert_eq!(status, want, "{:?}: {body}", String::from_utf8_lossy(raw));
        let v: serde_json::Value = serde_json::from_str(&body).unwrap_or_else(|e| {
            panic!("{:?}: not JSON ({e}): {body}", String::from_utf8_lossy(raw))
        });
        assert!(v["error"].as_str().is_some_and(|m| !m.is_empty()), "{body}");
    }
    let mut huge = b"GET / HTTP/1.1\r\nX-Pad: ".to_vec();
    huge.extend(std::iter::repeat_n(b'a', 64 * 1024));
    huge.extend_from_slice(b"\r\n\r\n");
    let (status, _) = exchange(addr, &huge);
    assert_eq!(status, 431);
    // Without a command link, a valid command is refused, not hung.
    let (status, body) = exchange(addr, b"POST /api/command/pause HTTP/1.1\r\n\r\n");
    assert_eq!(status, 503, "{body}");
    assert!(body.contains("commands are off"), "{body}");
}

#[test]
fn a_slow_or_vanished_client_does_not_block_others() {
    let dir = tempfile::tempdir().unwrap();
    let server = loopback_server(dir.path());
    let addr = server.local_addr();
    // A client that sends half a request and then nothing ...
    let mut slow = TcpStream::connect(addr).unwrap();
    slow.write_all(b"GET /api/state HTTP/1.1\r\nHost: sl")
        .unwrap();
    // ... and one that connects and vanishes.
    drop(TcpStream::connect(addr).unwrap());
    // A client that asks for the cloud and never reads.
    let mut lazy = TcpStream::connect(addr).unwrap();
    lazy.write_all(b"GET / HTTP/1.1\r\n\r\n").unwrap();
    // Everyone else is served meanwhile.
    for _ in 0..20 {
        let (status, _) = get(addr, "/api/state", "");
        assert_eq!(status, 200);
    }
    // The live state can be written while the slow client hangs on.
    server
        .state()
        .update(|s| s.mission.name = "still live".into());
    let (_, body) = get(addr, "/api/state", "");
    assert!(body.contains("still live"));
    // The slow client is eventually told it took too long.
    slow.set_read_timeout(Some(Duration::from_secs(60)))
        .unwrap();
    let mut answer = String::new();
    slow.read_to_string(&mut answer).unwrap();
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
}
