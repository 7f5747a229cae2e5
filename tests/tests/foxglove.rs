//! The Foxglove live stream of `processing serve --foxglove ADDR`, checked
//! with a real WebSocket client (tungstenite) that speaks the Foxglove
//! WebSocket protocol as the app does: connect with the protocol's
//! subprotocol, read the `serverInfo` and `advertise` messages,
//! `subscribe`, and decode the binary message data (opcode 1, subscription
//! id, timestamp, payload) with the schemas' protobuf definitions.
//!
//! The SDK (0.30) negotiates the protocol under its current name,
//! `foxglove.sdk.v1` (the `foxglove.websocket.v1` messages, renamed; a
//! client offering only the old name gets 400).
//!
//! - The static scene: plan (path and stations), part and the
//!   deviation-coloured cloud of a real `processing inspect` report, sent
//!   to a client that subscribes after the fact.
//! - A live simulated mission (sim + rt-control with sensors): transforms
//!   world → base → scanner, the scan line, the fused cloud and the LiDAR
//!   scan arrive and decode.
//!
//! Needs the `sim`, `rt-control` and `processing` binaries of the same
//! profile (`cargo build --release --workspace --bins`). Every wait is a
//! generous deadline, never a timing check.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use foxglove::Decode;
use foxglove::schemas::{FrameTransforms, LaserScan, PointCloud, SceneUpdate};
use serde_json::{Value, json};
use std::collections::HashMap;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

/// The Foxglove WebSocket protocol as the SDK names it.
const SUBPROTOCOL: &str = "foxglove.sdk.v1";

/// The processes share two cores with everything else: one test at a time.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn bin(name: &str) -> PathBuf {
    let p = mobiscan_tests::binary(name);
    assert!(
        p.exists(),
        "{} missing: run `cargo build --release --workspace --bins` first",
        p.display()
    );
    p
}

fn config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/robot.yaml")
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn free_udp() -> String {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.local_addr().unwrap().to_string()
}

/// Kills the child on drop (a failed assertion must not leave processes).
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A channel as advertised.
#[derive(Debug, Clone)]
struct Advertised {
    id: u64,
    encoding: String,
    schema_name: String,
}

/// A Foxglove WebSocket protocol client.
struct Client {
    ws: WebSocket<TcpStream>,
    channels: HashMap<String, Advertised>,
    /// subscription id → topic.
    subscriptions: HashMap<u32, String>,
}

impl Client {
    /// Connects (retrying until the server listens) and reads the
    /// advertisements until every topic in `expect` is known.
    fn connect(port: u16, expect: &[&str]) -> Self {
        let t0 = Instant::now();
        let tcp = loop {
            match TcpStream::connect(("127.0.0.1", port)) {
                Ok(t) => break t,
                Err(e) => {
                    assert!(
                        t0.elapsed() < Duration::from_secs(60),
                        "foxglove server did not listen: {e}"
                    );
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        };
        tcp.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
        let mut request = format!("ws://127.0.0.1:{port}/")
            .into_client_request()
            .unwrap();
        request
            .headers_mut()
            .insert("Sec-WebSocket-Protocol", SUBPROTOCOL.parse().unwrap());
        let (ws, response) = tungstenite::client(request, tcp).unwrap();
        assert_eq!(
            response
                .headers()
                .get("Sec-WebSocket-Protocol")
                .and_then(|v| v.to_str().ok()),
            Some(SUBPROTOCOL),
            "the server must accept the Foxglove subprotocol"
        );
        let mut client = Self {
            ws,
            channels: HashMap::new(),
            subscriptions: HashMap::new(),
        };
        let mut server_info = false;
        let t0 = Instant::now();
        while !(server_info && expect.iter().all(|t| client.channels.contains_key(*t))) {
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "advertised so far: {:?}",
                client.channels.keys().collect::<Vec<_>>()
            );
            if let Some(Message::Text(text)) = client.read() {
                let v: Value = serde_json::from_str(&text).unwrap();
                match v["op"].as_str() {
                    Some("serverInfo") => server_info = true,
                    Some("advertise") => {
                        for c in v["channels"].as_array().unwrap() {
                            client.channels.insert(
                                c["topic"].as_str().unwrap().to_string(),
                                Advertised {
                                    id: c["id"].as_u64().unwrap(),
                                    encoding: c["encoding"].as_str().unwrap().to_string(),
                                    schema_name: c["schemaName"].as_str().unwrap().to_string(),
                                },
                            );
                        }
                    }
                    _ => {}
                }
            }
        }
        client
    }

    /// One message, `None` on a read timeout.
    fn read(&mut self) -> Option<Message> {
        match self.ws.read() {
            Ok(m) => Some(m),
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                None
            }
            Err(e) => panic!("websocket: {e}"),
        }
    }

    fn subscribe(&mut self, topics: &[&str]) {
        let mut subs = Vec::new();
        for (i, t) in topics.iter().enumerate() {
            let id = u32::try_from(i).unwrap() + 1;
            let channel = &self.channels[*t];
            subs.push(json!({"id": id, "channelId": channel.id}));
            self.subscriptions.insert(id, (*t).to_string());
        }
        let msg = json!({"op": "subscribe", "subscriptions": subs}).to_string();
        self.ws.send(Message::text(msg)).unwrap();
    }

    /// Message data until every topic in `want` has at least one message
    /// (newest kept per topic), within `secs`.
    fn collect(&mut self, want: &[&str], secs: u64) -> HashMap<String, Vec<u8>> {
        let mut got: HashMap<String, Vec<u8>> = HashMap::new();
        let t0 = Instant::now();
        while !want.iter().all(|t| got.contains_key(*t)) {
            assert!(
                t0.elapsed() < Duration::from_secs(secs),
                "no message within {secs} s on {:?}",
                want.iter()
                    .filter(|t| !got.contains_key(**t))
                    .collect::<Vec<_>>()
            );
            if let Some(Message::Binary(data)) = self.read() {
                // opcode 1: message data (u32 subscription id, u64 log time, payload).
                if data.first() != Some(&1) || data.len() < 13 {
                    continue;
                }
                let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
                if let Some(topic) = self.subscriptions.get(&sub) {
                    got.insert(topic.clone(), data[13..].to_vec());
                }
            }
        }
        got
    }
}

/// Every topic with its schema, as the issue asks.
const SCHEMAS: [(&str, &str); 9] = [
    ("/tf", "foxglove.FrameTransforms"),
    ("/scanner/line", "foxglove.PointCloud"),
    ("/cloud/fused", "foxglove.PointCloud"),
    ("/lidar/scan", "foxglove.LaserScan"),
    ("/lidar/map", "foxglove.PointCloud"),
    ("/coverage", "foxglove.PointCloud"),
    ("/plan", "foxglove.SceneUpdate"),
    ("/part", "foxglove.SceneUpdate"),
    ("/inspection/deviation", "foxglove.PointCloud"),
];

fn check_advertised(client: &Client) {
    for (topic, schema) in SCHEMAS {
        let c = &client.channels[topic];
        assert_eq!(c.schema_name, schema, "{topic}");
        assert_eq!(c.encoding, "protobuf", "{topic}");
    }
}

fn floats(cloud: &PointCloud) -> Vec<[f32; 3]> {
    let stride = cloud.point_stride as usize;
    assert!(stride >= 12);
    let offset = |name: &str| {
        cloud
            .fields
            .iter()
            .find(|f| f.name == name)
            .unwrap_or_else(|| panic!("no field {name}"))
            .offset as usize
    };
    let (ox, oy, oz) = (offset("x"), offset("y"), offset("z"));
    assert_eq!(cloud.data.len() % stride, 0);
    cloud
        .data
        .chunks_exact(stride)
        .map(|p| {
            let f = |o: usize| f32::from_le_bytes(p[o..o + 4].try_into().unwrap());
            [f(ox), f(oy), f(oz)]
        })
        .collect()
}

fn serve(dir: &Path, prefix: &str, port: u16, extra: &[&str]) -> Guard {
    let child = Command::new(bin("processing"))
        .env("MOBISCAN_IPC_PREFIX", prefix)
        .args(["serve", "--config"])
        .arg(config())
        .arg("--out")
        .arg(dir.join("out"))
        .args(["--foxglove", &format!("127.0.0.1:{port}")])
        .args(["--max-seconds", "300"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("serve.stderr")).unwrap())
        .spawn()
        .unwrap();
    Guard(child)
}

#[test]
fn static_scene_plan_part_and_deviation_reach_a_late_subscriber() {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let dir = tempfile::tempdir().unwrap();
    // The design model: a sphere in the cell; the "measured" cloud: its
    // vertices, through a real inspection.
    let part = mobiscan_algorithms::mesh::shapes::icosphere([2.0, 0.0, 0.6], 0.3, 3);
    let stl = dir.path().join("part.stl");
    mobiscan_algorithms::mesh::write_stl(&stl, &part).unwrap();
    let xyz: String = part
        .vertices()
        .iter()
        .map(|v| format!("{} {} {}\n", v[0], v[1], v[2]))
        .collect();
    std::fs::write(dir.path().join("scan.xyz"), xyz).unwrap();
    let report = dir.path().join("report");
    let inspect = Command::new(bin("processing"))
        .arg("inspect")
        .arg(dir.path().join("scan.xyz"))
        .arg(&stl)
        .args(["--tolerance", "1", "--units", "m", "--report"])
        .arg(&report)
        .output()
        .unwrap();
    assert!(
        inspect.status.success(),
        "inspect: {}",
        String::from_utf8_lossy(&inspect.stderr)
    );
    let plan_file = dir.path().join("plan.yaml");
    std::fs::write(&plan_file, mobiscan_shared::plan::Plan::EXAMPLE_YAML).unwrap();
    let plan = mobiscan_shared::plan::Plan::load(&plan_file).unwrap();

    let port = free_port();
    let _serve = serve(
        dir.path(),
        "foxtest-static",
        port,
        &[
            "--part",
            stl.to_str().unwrap(),
            "--plan",
            plan_file.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
        ],
    );
    let mut client = Client::connect(port, &SCHEMAS.map(|(t, _)| t));
    check_advertised(&client);
    client.subscribe(&["/plan", "/part", "/inspection/deviation"]);
    let got = client.collect(&["/plan", "/part", "/inspection/deviation"], 60);

    let scene = SceneUpdate::decode(got["/plan"].as_slice()).unwrap();
    assert_eq!(scene.entities.len(), 1 + plan.stations.len());
    let path = &scene.entities[0].lines[0].points;
    let last = plan.stations.last().unwrap().pose;
    let end = path.last().unwrap();
    assert!((end.x - last[0]).abs() < 1e-9 && (end.y - last[1]).abs() < 1e-9);

    let scene = SceneUpdate::decode(got["/part"].as_slice()).unwrap();
    let triangles = &scene.entities[0].triangles[0];
    assert_eq!(triangles.points.len(), part.vertices().len());
    assert_eq!(triangles.indices.len(), 3 * part.triangles().len());

    let cloud = PointCloud::decode(got["/inspection/deviation"].as_slice()).unwrap();
    assert_eq!(cloud.frame_id, "world");
    let points = floats(&cloud);
    assert!(!points.is_empty());
    // The points are the part's vertices (the inspection's best fit may
    // move them by far less than this).
    for p in &points {
        let r = ((p[0] - 2.0).powi(2) + p[1].powi(2) + (p[2] - 0.6).powi(2)).sqrt();
        assert!((r - 0.3).abs() < 0.01, "point {p:?} off the sphere: r {r}");
    }
    assert!(cloud.fields.iter().any(|f| f.name == "red"));
}

#[test]
fn live_mission_streams_transforms_scan_line_cloud_and_lidar() {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let dir = tempfile::tempdir().unwrap();
    let prefix = format!("foxtest-live-{}", std::process::id());
    let (lidar, tracker, scanner) = (free_udp(), free_udp(), free_udp());
    let lidar_port = lidar.rsplit(':').next().unwrap().to_string();
    let sim_dir = dir.path().join("sim");
    std::fs::create_dir(&sim_dir).unwrap();
    let _sim = Guard(
        Command::new(bin("sim"))
            .args(["run", "--config"])
            .arg(config())
            .arg("--dir")
            .arg(&sim_dir)
            .args(["--lidar-port", &lidar_port, "--sensors"])
            .args(["--tracker-addr", &tracker, "--scanner-addr", &scanner])
            // A known base pose and a known obstacle: the LiDAR's returns
            // from it must land on it in the world.
            .args([
                "--start",
                &format!("{},{},{}", START[0], START[1], START[2]),
            ])
            .args([
                "--obstacle",
                &format!("{},{},{}", OBSTACLE[0], OBSTACLE[1], OBSTACLE[2]),
            ])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.path().join("sim.stderr")).unwrap())
            .spawn()
            .unwrap(),
    );
    let t0 = Instant::now();
    while !sim_dir.join("sim-ready").exists() {
        assert!(t0.elapsed() < Duration::from_secs(30), "sim did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    let port = free_port();
    let _serve = serve(dir.path(), &prefix, port, &[]);
    let mut client = Client::connect(port, &SCHEMAS.map(|(t, _)| t));
    check_advertised(&client);
    let live = [
        "/tf",
        "/scanner/line",
        "/cloud/fused",
        "/lidar/scan",
        "/lidar/map",
    ];
    client.subscribe(&live);
    let _rt = Guard(
        Command::new(bin("rt-control"))
            .env("MOBISCAN_IPC_PREFIX", &prefix)
            .args(["run", "--config"])
            .arg(config())
            .arg("--sim-dir")
            .arg(&sim_dir)
            .args(["--lidar-bind", &lidar, "--no-rt", "--sensors"])
            .args([
                "--initial-pose",
                &format!("{},{},{}", START[0], START[1], START[2]),
            ])
            .args(["--tracker-bind", &tracker, "--scanner-bind", &scanner])
            .args(["--max-seconds", "120", "--exit-when-done"])
            .args(["--step", "arm-joints:0.3,-0.3,0.5,0.0,0.6,0.0"])
            .args(["--step", "arm-joints:-0.2,-0.2,0.6,0.1,0.5,0.0"])
            .args(["--step", "wait:30"])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.path().join("rt.stderr")).unwrap())
            .spawn()
            .unwrap(),
    );
    // Every live topic once...
    let got = client.collect(&live, 120);
    // ...then /tf until one is a scan line's: /tf carries robot-state
    // transforms (world → base, 50 Hz), with each LiDAR scan world → base
    // → lidar and with each scan line world → base and base → scanner.
    // (Waiting for all topics again each time would outlast the mission:
    // the newest /tf when the rarest topic arrives is often the robot's.)
    let t0 = Instant::now();
    let mut newest_tf = got["/tf"].clone();
    let tf = loop {
        let tf = FrameTransforms::decode(newest_tf.as_slice()).unwrap();
        if tf.transforms.iter().any(|t| t.child_frame_id == "scanner") {
            break tf;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no scanner transform"
        );
        newest_tf = client.collect(&["/tf"], 120)["/tf"].clone();
    };
    let names: Vec<(&str, &str)> = tf
        .transforms
        .iter()
        .map(|t| (t.parent_frame_id.as_str(), t.child_frame_id.as_str()))
        .collect();
    assert_eq!(names, [("world", "base"), ("base", "scanner")]);
    // A frame the pipeline rejects (the first ones, before the clocks
    // settle) draws an empty line: wait for a fused frame's.
    let mut newest_line = got["/scanner/line"].clone();
    let points = loop {
        let line = PointCloud::decode(newest_line.as_slice()).unwrap();
        assert_eq!(line.frame_id, "world");
        let points = floats(&line);
        if !points.is_empty() {
            break points;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "only empty scan lines"
        );
        newest_line = client.collect(&["/scanner/line"], 120)["/scanner/line"].clone();
    };
    assert!(points.iter().flatten().all(|v| v.is_finite()));
    let cloud = PointCloud::decode(got["/cloud/fused"].as_slice()).unwrap();
    assert!(!floats(&cloud).is_empty());
    let scan = LaserScan::decode(got["/lidar/scan"].as_slice()).unwrap();
    assert_eq!(scan.frame_id, "lidar");
    assert!(!scan.ranges.is_empty());
    assert!(scan.end_angle > scan.start_angle);
    lidar_scans_land_on_the_obstacle(&mut client);
    // The map accumulates the returns in the world: some on the obstacle.
    let got = client.collect(&["/lidar/map"], 60);
    let map = floats(&PointCloud::decode(got["/lidar/map"].as_slice()).unwrap());
    assert!(
        map.iter().any(
            |p| (obstacle_distance(f64::from(p[0]), f64::from(p[1])) - OBSTACLE[2]).abs() < 0.05
        ),
        "no map point on the obstacle among {}",
        map.len()
    );
}

/// The simulated base's start pose `[x, y, θ]` in the live test (it stays
/// there: only the arm moves).
const START: [f64; 3] = [0.3, -0.2, 0.35];
/// A round obstacle `[x, y, r]` ahead of the LiDAR.
const OBSTACLE: [f64; 3] = [1.9, 0.6, 0.2];

fn obstacle_distance(x: f64, y: f64) -> f64 {
    ((x - OBSTACLE[0]).powi(2) + (y - OBSTACLE[1]).powi(2)).sqrt()
}

/// Every `/lidar/scan` comes after a `/tf` of the same stamp with `world`
/// → `base` and `base` → `lidar`; through that chain the returns near the
/// obstacle lie on its circle, and `world` → `base` is the start pose.
fn lidar_scans_land_on_the_obstacle(client: &mut Client) {
    use foxglove::schemas::FrameTransform;
    let t0 = Instant::now();
    let mut tfs: Vec<FrameTransforms> = Vec::new();
    let mut checked = 0;
    while checked < 3 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "{checked} LiDAR scans checked"
        );
        let Some(Message::Binary(data)) = client.read() else {
            continue;
        };
        if data.first() != Some(&1) || data.len() < 13 {
            continue;
        }
        let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
        match client.subscriptions.get(&sub).map(String::as_str) {
            Some("/tf") => {
                tfs.push(FrameTransforms::decode(&data[13..]).unwrap());
                if tfs.len() > 500 {
                    tfs.remove(0);
                }
            }
            Some("/lidar/scan") => {
                let scan = LaserScan::decode(&data[13..]).unwrap();
                let find = |parent: &str, child: &str| -> Option<FrameTransform> {
                    tfs.iter()
                        .rev()
                        .flat_map(|m| m.transforms.iter())
                        .find(|t| {
                            t.parent_frame_id == parent
                                && t.child_frame_id == child
                                && t.timestamp == scan.timestamp
                        })
                        .cloned()
                };
                let (Some(wb), Some(bl)) = (find("world", "base"), find("base", "lidar")) else {
                    panic!(
                        "no world -> base -> lidar transforms at the scan's stamp {:?}",
                        scan.timestamp
                    );
                };
                let iso = |t: &FrameTransform| {
                    let v = t.translation.unwrap();
                    let q = t.rotation.unwrap();
                    nalgebra::Isometry3::from_parts(
                        nalgebra::Translation3::new(v.x, v.y, v.z),
                        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                            q.w, q.x, q.y, q.z,
                        )),
                    )
                };
                let world_from_base = iso(&wb);
                let t = world_from_base.translation.vector;
                assert!(
                    (t.x - START[0]).abs() < 0.01 && (t.y - START[1]).abs() < 0.01,
                    "base at {t:?}"
                );
                let world_from_lidar = world_from_base * iso(&bl);
                let n = scan.ranges.len();
                let step = (scan.end_angle - scan.start_angle) / (n - 1) as f64;
                let mut near = 0;
                for (i, r) in scan.ranges.iter().enumerate() {
                    if !r.is_finite() {
                        continue;
                    }
                    let a = scan.start_angle + step * i as f64;
                    let point_in_lidar = nalgebra::Point3::new(r * a.cos(), r * a.sin(), 0.0);
                    let point_in_world = world_from_lidar * point_in_lidar;
                    let d = obstacle_distance(point_in_world.x, point_in_world.y);
                    if d < 0.6 {
                        near += 1;
                        assert!(
                            (d - OBSTACLE[2]).abs() < 0.05,
                            "a return {d} m from the obstacle's centre"
                        );
                    }
                }
                assert!(near >= 3, "only {near} returns near the obstacle");
                checked += 1;
            }
            _ => {}
        }
    }
}

#[test]
fn coverage_on_the_design_surface_reaches_foxglove_as_the_page_gets_it() {
    use mobiscan_processing::foxglove::{FoxgloveStream, Scene};
    use mobiscan_processing::operator::LiveState;
    use mobiscan_processing::operator::coverage::{CoverageRegions, MAX_REGIONS, share_rgb};
    use mobiscan_processing::operator::live::{LiveFeed, LiveOptions};
    use mobiscan_shared::frame::{FrameHeader, flags};
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    // A 1 m sphere as the part; points on its upper half (z > 0.6 m).
    let part = std::sync::Arc::new(mobiscan_algorithms::mesh::shapes::icosphere(
        [2.0, 0.0, 0.6],
        0.3,
        3,
    ));
    let stream = FoxgloveStream::start(
        "127.0.0.1:0".parse().unwrap(),
        Scene {
            part: Some(part.clone()),
            ..Scene::default()
        },
    )
    .unwrap();
    let state = LiveState::new();
    let feed = LiveFeed::spawn(
        state.clone(),
        LiveOptions {
            part: Some(part.clone()),
            coverage_every: Duration::from_millis(10),
            subscribe_robot: false,
            ..LiveOptions::default()
        },
        vec![stream.sink()],
    )
    .unwrap();
    let mut client = Client::connect(stream.port(), &["/coverage"]);
    client.subscribe(&["/coverage"]);
    // Points on the upper half, one at the centre of each 5 mm preview
    // cell they fall in, handed to the live view's tap as the transform
    // stage would: the preview keeps them as they are, so they are the
    // "fused" points coverage is measured from.
    let mut cells = std::collections::BTreeSet::new();
    let n = 60_000;
    for i in 0..n {
        // A Fibonacci lattice on the sphere.
        let z = 1.0 - 2.0 * (f64::from(i) + 0.5) / f64::from(n);
        let r = (1.0 - z * z).sqrt();
        let a = f64::from(i) * std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let p = [2.0 + 0.3 * r * a.cos(), 0.3 * r * a.sin(), 0.6 + 0.3 * z];
        if p[2] > 0.6 {
            cells.insert(p.map(|v| (v / 0.005).floor() as i64));
        }
    }
    let points: Vec<[f32; 3]> = cells
        .iter()
        .map(|k| k.map(|v| ((v as f64 + 0.5) * 0.005) as f32))
        .collect();
    let tap = feed.tap();
    for (k, chunk) in points.chunks(400).enumerate() {
        let header = FrameHeader {
            frame_id: k as u64,
            flags: flags::INTERPOLATED,
            point_count: chunk.len() as u32,
            world_from_scanner: mobiscan_shared::pose::Pose3::from_xyz_rpy([0.0; 6]),
            ..FrameHeader::default()
        };
        let t0 = Instant::now();
        while !tap.offer(&header, chunk) {
            assert!(t0.elapsed() < Duration::from_secs(60), "live thread stuck");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let pts: Vec<[f64; 3]> = points.iter().map(|p| p.map(f64::from)).collect();
    let o = LiveOptions::default();
    let c = mobiscan_algorithms::inspect::analysis::coverage(
        &part,
        &pts,
        o.coverage_radius_m,
        o.coverage_radius_m,
        o.coverage_samples,
    );
    assert!((0.3..0.7).contains(&c.fraction), "{}", c.fraction);
    let regions = CoverageRegions::new(&part, MAX_REGIONS);
    let want: Vec<[u8; 3]> = regions.shares(&c).iter().map(|s| share_rgb(*s)).collect();
    let t0 = Instant::now();
    loop {
        let got = client.collect(&["/coverage"], 60);
        let cloud = PointCloud::decode(got["/coverage"].as_slice()).unwrap();
        assert_eq!(cloud.frame_id, "world");
        assert_eq!(cloud.point_stride, 16);
        let xyz = floats(&cloud);
        assert_eq!(xyz.len(), regions.len());
        let colours: Vec<[u8; 3]> = cloud
            .data
            .chunks_exact(16)
            .map(|p| [p[12], p[13], p[14]])
            .collect();
        if colours == want {
            for (p, c) in xyz.iter().zip(regions.centroids()) {
                assert!((0..3).all(|k| (f64::from(p[k]) - c[k]).abs() < 1e-5));
            }
            // The page's figure is the same.
            assert_eq!(state.snapshot().coverage_fraction, Some(c.fraction));
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "Foxglove coverage never matched coverage()"
        );
    }
}
