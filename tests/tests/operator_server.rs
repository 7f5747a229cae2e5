//! The operator page's HTTP server from the outside, over raw TCP: the
//! token off loopback, report files that cannot escape their directory,
//! malformed requests, unknown commands, and a slow client that does not
//! hold up anyone else.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_processing::operator::{CreateError, OperatorServer};
use mobiscan_tests::harness::wait_until;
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

/// GET returning (status, body bytes).
fn get_bytes(addr: SocketAddr, path: &str) -> (u16, Vec<u8>) {
    let mut tcp = TcpStream::connect(addr).unwrap();
    tcp.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    tcp.write_all(format!("GET {path} HTTP/1.1\r\nHost: t\r\n\r\n").as_bytes())
        .unwrap();
    let mut answer = Vec::new();
    tcp.read_to_end(&mut answer).unwrap();
    let head_end = answer
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("no end of head");
    let head = String::from_utf8_lossy(&answer[..head_end]).into_owned();
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    (status, answer[head_end + 4..].to_vec())
}

/// A 1 m × 1 m plate over [0, 1]² at z = 0.3 m (world), 20 × 20 cells of two triangles.
fn plate() -> mobiscan_algorithms::mesh::TriangleMesh {
    let mut mesh = mobiscan_algorithms::mesh::shapes::grid_plane(1.0, 1.0, 20, 20);
    mesh.map_vertices(|[x, y, z]| [x + 0.5, y + 0.5, z + 0.3]);
    mesh
}

/// Points on the plate for x in `[x0, x1)`, 10 mm apart, at the centres of
/// the live view's 5 mm preview cells (so the preview keeps each as is).
fn plate_points(x0: f64, x1: f64) -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    let mut x = x0 + 0.0025;
    while x < x1 {
        let mut y = 0.0025;
        while y < 1.0 {
            pts.push([x as f32, y as f32, 0.3025]);
            y += 0.01;
        }
        x += 0.01;
    }
    pts
}

/// Hands `points` (world, m) to the live view's tap as validated frames of
/// 500, as the pipeline's transform stage does.
fn offer(feed: &mobiscan_processing::operator::live::LiveFeed, points: &[[f32; 3]], id0: u64) {
    use mobiscan_shared::frame::{FrameHeader, flags};
    let tap = feed.tap();
    for (k, chunk) in points.chunks(500).enumerate() {
        let header = FrameHeader {
            frame_id: id0 + k as u64,
            flags: flags::INTERPOLATED,
            point_count: chunk.len() as u32,
            world_from_scanner: mobiscan_shared::pose::Pose3::from_xyz_rpy([0.0; 6]),
            ..FrameHeader::default()
        };
        // The live thread may be behind: offer again until taken.
        let t0 = std::time::Instant::now();
        while !tap.offer(&header, chunk) {
            assert!(t0.elapsed() < Duration::from_secs(60), "live thread stuck");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// What the served coverage must be for `points`: the report's definition
/// (`inspect::analysis::coverage`) with the live view's radius and samples.
fn expected_coverage(
    part: &mobiscan_algorithms::mesh::TriangleMesh,
    regions: &mobiscan_processing::operator::coverage::CoverageRegions,
    points: &[[f32; 3]],
) -> (f64, Vec<u8>) {
    use mobiscan_processing::operator::live::LiveOptions;
    let o = LiveOptions::default();
    let pts: Vec<[f64; 3]> = points.iter().map(|p| p.map(f64::from)).collect();
    let c = mobiscan_algorithms::inspect::analysis::coverage(
        part,
        &pts,
        o.coverage_radius_m,
        o.coverage_radius_m,
        o.coverage_samples,
    );
    (
        c.fraction,
        regions.encode_coverage(&regions.shares(&c), c.fraction),
    )
}

#[test]
fn coverage_on_the_design_surface_agrees_with_the_report_and_grows() {
    use mobiscan_processing::operator::coverage::{
        CoverageRegions, MAX_REGIONS, decode_coverage, decode_regions,
    };
    use mobiscan_processing::operator::live::{LiveFeed, LiveOptions};
    let dir = tempfile::tempdir().unwrap();
    let server = loopback_server(dir.path());
    let addr = server.local_addr();
    let part = std::sync::Arc::new(plate());
    let feed = LiveFeed::spawn(
        server.state().clone(),
        LiveOptions {
            part: Some(part.clone()),
            cloud_every: Duration::from_millis(10),
            coverage_every: Duration::from_millis(10),
            subscribe_robot: false,
            ..LiveOptions::default()
        },
        Vec::new(),
    )
    .unwrap();
    let regions = CoverageRegions::new(&part, MAX_REGIONS);
    // The region map: one per triangle for this small part.
    let t0 = std::time::Instant::now();
    let map = loop {
        let (status, body) = get_bytes(addr, "/api/coverage/regions");
        if status == 200 {
            break body;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no region map: {status}"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let (region_of, areas) = decode_regions(&map).unwrap();
    assert_eq!(region_of.len(), part.triangles().len());
    assert_eq!(areas.len(), 800);

    let wait_for = |want: &[u8], what: &str| {
        let t0 = std::time::Instant::now();
        loop {
            let (status, body) = get_bytes(addr, "/api/coverage");
            assert_eq!(status, 200);
            if body == want {
                return;
            }
            if t0.elapsed() > Duration::from_secs(60) {
                let got = decode_coverage(&body).unwrap();
                let want = decode_coverage(want).unwrap();
                panic!(
                    "{what}: served fraction {} per-region {:?}… vs coverage() {} {:?}…",
                    got.0,
                    &got.1[..20],
                    want.0,
                    &want.1[..20]
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    // The left 40 % of the plate measured.
    let mut points = plate_points(0.0, 0.4);
    offer(&feed, &points, 0);
    let (fraction, want) = expected_coverage(&part, &regions, &points);
    assert!((0.35..0.45).contains(&fraction), "{fraction}");
    wait_for(&want, "left part");
    let (served, per_region) = decode_coverage(&want).unwrap();
    assert!((f64::from(served) - fraction).abs() < 1e-6);
    // What the page computes from the bytes is the report's figure.
    assert!((regions.fraction_of(&per_region) - fraction).abs() < 1.0 / 255.0);
    let covered = per_region.iter().filter(|&&b| b >= 128).count();
    // The status snapshot is written just after the coverage bytes (two
    // locks): wait for it rather than race it (the assertions below say
    // what it holds if it never comes).
    let _ = wait_until("the status snapshot", Duration::from_secs(60), || {
        server.state().snapshot().covered_regions == covered
    });
    let state = server.state().snapshot();
    assert_eq!(state.covered_regions, covered);
    assert_eq!(state.coverage_fraction, Some(fraction));
    // Regions left of x = 0.4 m are covered, right of it not.
    let centroids = regions.centroids();
    for (r, &b) in per_region.iter().enumerate() {
        let x = centroids[r][0];
        if x < 0.35 {
            assert_eq!(b, 255, "region {r} at x {x}");
        } else if x > 0.45 {
            assert_eq!(b, 0, "region {r} at x {x}");
        }
    }
    // More frames: the coverage follows.
    points.extend(plate_points(0.4, 1.0));
    offer(&feed, &plate_points(0.4, 1.0), 1000);
    let (fraction, want) = expected_coverage(&part, &regions, &points);
    assert!(fraction > 0.99, "{fraction}");
    wait_for(&want, "whole plate");
    let _ = wait_until("the status snapshot", Duration::from_secs(60), || {
        server.state().snapshot().covered_regions == 800
    });
    assert_eq!(server.state().snapshot().covered_regions, 800);
}

#[test]
fn commands_beyond_the_rate_limit_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    // A burst of 3 and (practically) no refill: the limit is the same
    // whatever the machine's speed.
    let server = OperatorServer::builder()
        .bind("127.0.0.1:0".parse().unwrap())
        .report_dir(dir.path())
        .command_rate(1e-6, 3)
        .create()
        .unwrap();
    let addr = server.local_addr();
    let statuses: Vec<u16> = (0..6)
        .map(|_| exchange(addr, b"POST /api/command/pause HTTP/1.1\r\n\r\n").0)
        .collect();
    // Within the burst the command gets as far as the (absent) link.
    assert_eq!(statuses, [503, 503, 503, 429, 429, 429]);
    let (status, body) = exchange(addr, b"POST /api/command/resume HTTP/1.1\r\n\r\n");
    assert_eq!(status, 429, "{body}");
    assert!(body.contains("too many commands"), "{body}");
    // Unknown commands are refused before they cost a token; reading the
    // state is never limited.
    assert_eq!(
        exchange(addr, b"POST /api/command/start HTTP/1.1\r\n\r\n").0,
        400
    );
    assert_eq!(get(addr, "/api/state", "").0, 200);
}
