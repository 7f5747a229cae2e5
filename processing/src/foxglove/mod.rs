//! The live stream for the Foxglove app: the Foxglove SDK's WebSocket
//! server (`foxglove.websocket.v1`), fed by the operator live thread
//! ([`crate::operator::live::LiveSink`]), with the SDK's standard schemas so
//! the app's 3D panel shows everything without plugins.
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/tf` | `foxglove.FrameTransforms` | `world` → `base` (odometry) → `scanner`, `base` → `lidar` |
//! | `/scanner/line` | `foxglove.PointCloud` | the current scan line (world) |
//! | `/cloud/fused` | `foxglove.PointCloud` | the decimated fused cloud (world) |
//! | `/lidar/scan` | `foxglove.LaserScan` | the LiDAR scan (`lidar`) |
//! | `/lidar/map` | `foxglove.PointCloud` | the accumulated LiDAR map (world, one point per 5 cm cell) |
//! | `/coverage` | `foxglove.PointCloud` | coverage on the design surface: a point per region, red (not yet) → green (covered) |
//! | `/plan` | `foxglove.SceneUpdate` | planned base path and stations |
//! | `/part` | `foxglove.SceneUpdate` | the design model (world) |
//! | `/inspection/deviation` | `foxglove.PointCloud` | the deviation-coloured cloud, once the report has one |
//!
//! Every message is stamped with the host time of what it shows (the
//! frame's exposure, the robot state, the LiDAR scan: rt-control's
//! `CLOCK_MONOTONIC` stamps, mapped to the wall clock once at start-up),
//! so the app finds the transforms of a message at its own time. Each
//! LiDAR scan goes with a `/tf` message of the same stamp carrying
//! `world` → `base` at the scan's time (interpolated between robot
//! states) and `base` → `lidar` (the mounting).
//!
//! Static content (plan, part, deviation) and the latest coverage are sent
//! again whenever a client subscribes to them, so a late viewer sees them. Off by default
//! (`processing serve --foxglove ADDR`); the server has no authentication,
//! so anything but loopback must be asked for explicitly.
//!
//! ```no_run
//! use mobiscan_processing::foxglove::{FoxgloveStream, Scene};
//! let stream = FoxgloveStream::start("127.0.0.1:8765".parse().unwrap(), Scene::default()).unwrap();
//! println!("connect the Foxglove app to ws://127.0.0.1:{}", stream.port());
//! ```

use crate::operator::live::LiveSink;
use foxglove::schemas::{
    Color, FrameTransform, FrameTransforms, LaserScan, LinePrimitive, PackedElementField,
    Point3 as FoxPoint3, PointCloud, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive,
    TextPrimitive, Timestamp, TriangleListPrimitive, Vector3,
};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{Channel, ChannelBuilder, Context, WebSocketServer, WebSocketServerHandle};
use mobiscan_algorithms::mesh::TriangleMesh;
use mobiscan_shared::frame::{FrameHeader, LidarScanMsg, RobotState};
use mobiscan_shared::plan::Plan;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3 as NaVector3};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};

/// Topics, as advertised.
pub mod topic {
    /// `foxglove.FrameTransforms`.
    pub const TF: &str = "/tf";
    /// `foxglove.PointCloud`: the current scan line.
    pub const SCAN_LINE: &str = "/scanner/line";
    /// `foxglove.PointCloud`: the decimated fused cloud.
    pub const CLOUD: &str = "/cloud/fused";
    /// `foxglove.LaserScan`.
    pub const LIDAR: &str = "/lidar/scan";
    /// `foxglove.PointCloud`: the accumulated LiDAR map.
    pub const LIDAR_MAP: &str = "/lidar/map";
    /// `foxglove.PointCloud`: coverage on the design surface.
    pub const COVERAGE: &str = "/coverage";
    /// `foxglove.SceneUpdate`: planned path and stations.
    pub const PLAN: &str = "/plan";
    /// `foxglove.SceneUpdate`: the design model.
    pub const PART: &str = "/part";
    /// `foxglove.PointCloud`: the deviation-coloured cloud.
    pub const DEVIATION: &str = "/inspection/deviation";
}

/// Frame names.
pub mod frame {
    /// The cell.
    pub const WORLD: &str = "world";
    /// The mobile base.
    pub const BASE: &str = "base";
    /// The line scanner.
    pub const SCANNER: &str = "scanner";
    /// The 2D LiDAR.
    pub const LIDAR: &str = "lidar";
}

/// Scan lines (and their transforms) sent at most this often.
pub const SCAN_LINE_EVERY: Duration = Duration::from_millis(33);
/// The report directory is looked at for a new deviation cloud this often.
pub const REPORT_POLL: Duration = Duration::from_secs(2);

/// What does not change during a mission.
#[derive(Debug, Clone, Default)]
pub struct Scene {
    /// The scan plan (path and stations).
    pub plan: Option<Plan>,
    /// The design model in the world, m.
    pub part: Option<Arc<TriangleMesh>>,
    /// The inspection report directory (`deviation.ply`, `report.json`).
    pub report_dir: Option<PathBuf>,
}

/// Why the stream could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The tokio runtime for the server could not be made.
    #[error("foxglove stream: cannot start its runtime: {0}")]
    Runtime(std::io::Error),
    /// The server could not start (often: the address is in use).
    #[error("foxglove stream on {addr}: {message}")]
    Server {
        /// The address.
        addr: SocketAddr,
        /// The SDK's reason.
        message: String,
    },
}

struct Channels {
    tf: Channel<FrameTransforms>,
    scan_line: Channel<PointCloud>,
    cloud: Channel<PointCloud>,
    lidar: Channel<LaserScan>,
    lidar_map: Channel<PointCloud>,
    coverage: Channel<PointCloud>,
    plan: Channel<SceneUpdate>,
    part: Channel<SceneUpdate>,
    deviation: Channel<PointCloud>,
}

/// Set when a client subscribes to static content: it is sent again.
#[derive(Default)]
struct Resend {
    plan: AtomicBool,
    part: AtomicBool,
    deviation: AtomicBool,
    coverage: AtomicBool,
}

struct Listener(Arc<Resend>);

impl ServerListener for Listener {
    fn on_subscribe(&self, _client: Client, channel: ChannelView) {
        let flag = match channel.topic() {
            topic::PLAN => &self.0.plan,
            topic::PART => &self.0.part,
            topic::DEVIATION => &self.0.deviation,
            topic::COVERAGE => &self.0.coverage,
            _ => return,
        };
        flag.store(true, Ordering::Relaxed);
    }
}

/// The running server; stops on drop.
pub struct FoxgloveStream {
    handle: Option<WebSocketServerHandle>,
    runtime: Option<tokio::runtime::Runtime>,
    channels: Arc<Channels>,
    resend: Arc<Resend>,
    scene: Scene,
    _ctx: Arc<Context>,
}

impl std::fmt::Debug for FoxgloveStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FoxgloveStream")
            .field("port", &self.port())
            .finish_non_exhaustive()
    }
}

impl FoxgloveStream {
    /// Starts the WebSocket server on `addr` (port 0: any free one) on a
    /// runtime of its own (one worker thread: it must not compete with the
    /// pipeline for the cores).
    ///
    /// # Errors
    /// [`StartError`].
    pub fn start(addr: SocketAddr, scene: Scene) -> Result<Self, StartError> {
        if !addr.ip().is_loopback() {
            tracing::warn!(
                "foxglove stream on {addr}: not loopback, and the Foxglove WebSocket protocol has no authentication"
            );
        }
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("foxglove-ws")
            .enable_all()
            .build()
            .map_err(StartError::Runtime)?;
        let ctx = Context::new();
        let build = |t: &str| ChannelBuilder::new(t).context(&ctx);
        let channels = Arc::new(Channels {
            tf: build(topic::TF).build(),
            scan_line: build(topic::SCAN_LINE).build(),
            cloud: build(topic::CLOUD).build(),
            lidar: build(topic::LIDAR).build(),
            lidar_map: build(topic::LIDAR_MAP).build(),
            coverage: build(topic::COVERAGE).build(),
            plan: build(topic::PLAN).build(),
            part: build(topic::PART).build(),
            deviation: build(topic::DEVIATION).build(),
        });
        let resend = Arc::new(Resend::default());
        let handle = WebSocketServer::new()
            .name("mobiscan processing")
            .bind(addr.ip().to_string(), addr.port())
            .context(&ctx)
            .listener(Arc::new(Listener(resend.clone())))
            .tokio_runtime(runtime.handle())
            .start_blocking()
            .map_err(|e| StartError::Server {
                addr,
                message: e.to_string(),
            })?;
        tracing::info!("foxglove stream at ws://{}:{}", addr.ip(), handle.port());
        Ok(Self {
            handle: Some(handle),
            runtime: Some(runtime),
            channels,
            resend,
            scene,
            _ctx: ctx,
        })
    }

    /// The port listened on.
    pub fn port(&self) -> u16 {
        self.handle.as_ref().map_or(0, WebSocketServerHandle::port)
    }

    /// The sink the live thread feeds (see [`crate::operator::live`]).
    pub fn sink(&self) -> Box<dyn LiveSink> {
        Box::new(FoxgloveSink {
            channels: self.channels.clone(),
            resend: self.resend.clone(),
            scene: self.scene.clone(),
            world_from_base: Isometry3::identity(),
            clock: HostClock::now(),
            last_line: None,
            last_report_poll: None,
            deviation: None,
            deviation_key: None,
            coverage: None,
        })
    }
}

impl Drop for FoxgloveStream {
    fn drop(&mut self) {
        if let Some(h) = self.handle.take() {
            // Stop accepting and close the clients, on the server's runtime.
            h.stop().detach_all();
        }
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_timeout(Duration::from_secs(2));
        }
    }
}

struct FoxgloveSink {
    channels: Arc<Channels>,
    resend: Arc<Resend>,
    scene: Scene,
    world_from_base: Isometry3<f64>,
    clock: HostClock,
    last_line: Option<Instant>,
    last_report_poll: Option<Instant>,
    deviation: Option<PointCloud>,
    deviation_key: Option<(SystemTime, u64)>,
    coverage: Option<PointCloud>,
}

/// Maps rt-control's host stamps (`CLOCK_MONOTONIC`, ns) to wall-clock
/// [`Timestamp`]s: the offset between the clocks, taken once.
#[derive(Debug, Clone, Copy)]
pub struct HostClock {
    epoch_minus_mono_ns: i128,
}

impl HostClock {
    /// The offset now.
    pub fn now() -> Self {
        let epoch = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        Self {
            epoch_minus_mono_ns: i128::try_from(epoch).unwrap_or(0)
                - i128::from(mobiscan_shared::clock::monotonic_ns()),
        }
    }

    /// The wall-clock time of host stamp `host_ns`.
    pub fn stamp(&self, host_ns: u64) -> Timestamp {
        let ns = (i128::from(host_ns) + self.epoch_minus_mono_ns).max(0);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (sec, nsec) = ((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32);
        Timestamp::new(sec, nsec)
    }
}

fn vec3(v: &NaVector3<f64>) -> Vector3 {
    Vector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn quat(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

fn transform(
    stamp: Timestamp,
    parent: &str,
    child: &str,
    parent_from_child: &Isometry3<f64>,
) -> FrameTransform {
    FrameTransform {
        timestamp: Some(stamp),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(vec3(&parent_from_child.translation.vector)),
        rotation: Some(quat(&parent_from_child.rotation)),
    }
}

/// `world_from_base` from odometry `[x, y, theta]`.
pub fn world_from_base(planar: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(planar[0], planar[1], 0.0),
        UnitQuaternion::from_axis_angle(&NaVector3::z_axis(), planar[2]),
    )
}

fn field(
    name: &str,
    offset: u32,
    numeric: foxglove::schemas::packed_element_field::NumericType,
) -> PackedElementField {
    PackedElementField {
        name: name.into(),
        offset,
        r#type: numeric as i32,
    }
}

/// `base_from_lidar` from the configuration's `[x, y, yaw]`.
pub fn base_from_lidar(planar: [f64; 3]) -> Isometry3<f64> {
    world_from_base(planar)
}

/// The LiDAR's transforms at its scan's time: `world` → `base` and `base`
/// → `lidar`, both stamped `stamp`.
pub fn lidar_transforms(
    stamp: Timestamp,
    world_from_base_at_scan: [f64; 3],
    base_from_lidar_planar: [f64; 3],
) -> FrameTransforms {
    FrameTransforms {
        transforms: vec![
            transform(
                stamp,
                frame::WORLD,
                frame::BASE,
                &world_from_base(world_from_base_at_scan),
            ),
            transform(
                stamp,
                frame::BASE,
                frame::LIDAR,
                &base_from_lidar(base_from_lidar_planar),
            ),
        ],
    }
}

/// A `foxglove.LaserScan` of `scan` in the `lidar` frame, stamped `stamp`
/// (no return: +∞, as the schema wants).
pub fn laser_scan(stamp: Timestamp, scan: &LidarScanMsg) -> LaserScan {
    let n = (scan.count as usize).min(scan.ranges_mm.len());
    let ranges: Vec<f64> = scan.ranges_mm[..n]
        .iter()
        .map(|&mm| {
            if mm == 0 {
                f64::INFINITY
            } else {
                f64::from(mm) * 1e-3
            }
        })
        .collect();
    let start = f64::from(scan.angle_min);
    #[allow(clippy::cast_precision_loss)]
    let end = start + f64::from(scan.angle_increment) * n.saturating_sub(1) as f64;
    LaserScan {
        timestamp: Some(stamp),
        frame_id: frame::LIDAR.into(),
        pose: Some(identity_pose()),
        start_angle: start,
        end_angle: end,
        ranges,
        intensities: Vec::new(),
    }
}

/// Coverage on the design surface as a `foxglove.PointCloud` (x, y, z
/// `f32`, red, green, blue, alpha `u8`): a point at each region's centre,
/// coloured by its covered share as on the page
/// ([`crate::operator::coverage::share_rgb`]).
pub fn coverage_cloud(centroids: &[[f64; 3]], shares: &[f32]) -> PointCloud {
    let mut data = Vec::with_capacity(centroids.len() * 16);
    for (c, s) in centroids.iter().zip(shares) {
        for v in c {
            #[allow(clippy::cast_possible_truncation)]
            data.extend_from_slice(&(*v as f32).to_le_bytes());
        }
        data.extend_from_slice(&crate::operator::coverage::share_rgb(*s));
        data.push(255);
    }
    world_rgba_cloud(data)
}

/// A world-frame cloud of (x, y, z `f32`, r, g, b, a `u8`) points.
fn world_rgba_cloud(data: Vec<u8>) -> PointCloud {
    PointCloud {
        timestamp: Some(Timestamp::now()),
        frame_id: frame::WORLD.into(),
        pose: Some(identity_pose()),
        point_stride: 16,
        fields: rgba_fields(),
        data: data.into(),
    }
}

fn rgba_fields() -> Vec<PackedElementField> {
    use foxglove::schemas::packed_element_field::NumericType;
    vec![
        field("x", 0, NumericType::Float32),
        field("y", 4, NumericType::Float32),
        field("z", 8, NumericType::Float32),
        field("red", 12, NumericType::Uint8),
        field("green", 13, NumericType::Uint8),
        field("blue", 14, NumericType::Uint8),
        field("alpha", 15, NumericType::Uint8),
    ]
}

/// A `foxglove.PointCloud` of `points` (x, y, z `f32`) in `frame_id`.
pub fn point_cloud(frame_id: &str, points: &[[f32; 3]]) -> PointCloud {
    use foxglove::schemas::packed_element_field::NumericType;
    let mut data = Vec::with_capacity(points.len() * 12);
    for p in points {
        for v in p {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    PointCloud {
        timestamp: Some(Timestamp::now()),
        frame_id: frame_id.into(),
        pose: Some(identity_pose()),
        point_stride: 12,
        fields: vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
        ],
        data: data.into(),
    }
}

fn identity_pose() -> Pose {
    Pose {
        position: Some(Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

/// Deviation colour as the report and the page: blue (−range) → green (0)
/// → red (+range).
pub fn deviation_rgb(deviation: f32, range: f32) -> [u8; 3] {
    let t = if range > 0.0 {
        (deviation / range).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    let [r, g, b] = if t < 0.0 {
        [0.0, 1.0 + t, -t]
    } else {
        [t, 1.0 - t, 0.0]
    };
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    [r, g, b].map(|c: f32| (c * 255.0).round().clamp(0.0, 255.0) as u8)
}

/// A `foxglove.PointCloud` (x, y, z `f32`, red, green, blue, alpha `u8`)
/// from the operator page's deviation binary (`MSD1`, see
/// [`crate::operator::files::deviation_binary`]); `None` when malformed.
pub fn deviation_cloud(msd1: &[u8]) -> Option<PointCloud> {
    let magic = msd1.get(..4)?;
    if magic != b"MSD1" {
        return None;
    }
    let n = u32::from_le_bytes(msd1.get(4..8)?.try_into().ok()?) as usize;
    let tolerance = f32::from_le_bytes(msd1.get(8..12)?.try_into().ok()?);
    let body = msd1.get(12..12 + n.checked_mul(16)?)?;
    let range = if tolerance.is_finite() && tolerance > 0.0 {
        2.0 * tolerance
    } else {
        1.0
    };
    let mut data = Vec::with_capacity(n * 16);
    for rec in body.chunks_exact(16) {
        data.extend_from_slice(&rec[..12]);
        let d = f32::from_le_bytes(rec[12..16].try_into().ok()?);
        data.extend_from_slice(&deviation_rgb(d, range));
        data.push(255);
    }
    Some(world_rgba_cloud(data))
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn point(x: f64, y: f64, z: f64) -> FoxPoint3 {
    FoxPoint3 { x, y, z }
}

/// The planned base path (a line strip on the floor) and the stations
/// (a sphere and a label each), as one `foxglove.SceneUpdate`.
pub fn plan_scene(plan: &Plan) -> SceneUpdate {
    let mut points = vec![point(plan.start[0], plan.start[1], 0.02)];
    for st in &plan.stations {
        points.extend(st.base_path.iter().map(|w| point(w[0], w[1], 0.02)));
    }
    let path = SceneEntity {
        timestamp: Some(Timestamp::now()),
        frame_id: frame::WORLD.into(),
        id: "plan/path".into(),
        lines: vec![LinePrimitive {
            r#type: foxglove::schemas::line_primitive::Type::LineStrip as i32,
            pose: Some(identity_pose()),
            thickness: 0.02,
            scale_invariant: false,
            points,
            color: Some(color(0.2, 0.6, 1.0, 1.0)),
            ..LinePrimitive::default()
        }],
        ..SceneEntity::default()
    };
    let stations = plan.stations.iter().map(|st| {
        let at = Pose {
            position: Some(Vector3 {
                x: st.pose[0],
                y: st.pose[1],
                z: 0.05,
            }),
            orientation: Some(quat(&UnitQuaternion::from_axis_angle(
                &NaVector3::z_axis(),
                st.pose[2],
            ))),
        };
        SceneEntity {
            timestamp: Some(Timestamp::now()),
            frame_id: frame::WORLD.into(),
            id: format!("plan/station/{}", st.id),
            spheres: vec![SpherePrimitive {
                pose: Some(at),
                size: Some(Vector3 {
                    x: 0.15,
                    y: 0.15,
                    z: 0.15,
                }),
                color: Some(color(1.0, 0.65, 0.1, 0.9)),
            }],
            texts: vec![TextPrimitive {
                pose: Some(Pose {
                    position: Some(Vector3 {
                        x: st.pose[0],
                        y: st.pose[1],
                        z: 0.3,
                    }),
                    orientation: Some(quat(&UnitQuaternion::identity())),
                }),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: Some(color(1.0, 1.0, 1.0, 1.0)),
                text: format!("station {} ({} sweeps)", st.id, st.sweeps.len()),
            }],
            ..SceneEntity::default()
        }
    });
    SceneUpdate {
        deletions: Vec::new(),
        entities: std::iter::once(path).chain(stations).collect(),
    }
}

/// The design model (world, m) as one `foxglove.SceneUpdate` with an
/// indexed triangle list.
pub fn part_scene(part: &TriangleMesh) -> SceneUpdate {
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            timestamp: Some(Timestamp::now()),
            frame_id: frame::WORLD.into(),
            id: "part".into(),
            triangles: vec![TriangleListPrimitive {
                pose: Some(identity_pose()),
                points: part
                    .vertices()
                    .iter()
                    .map(|v| point(v[0], v[1], v[2]))
                    .collect(),
                color: Some(color(0.55, 0.6, 0.75, 0.5)),
                colors: Vec::new(),
                indices: part.triangles().iter().flatten().copied().collect(),
            }],
            ..SceneEntity::default()
        }],
    }
}

impl FoxgloveSink {
    fn send_static(&mut self) {
        if self.resend.plan.swap(false, Ordering::Relaxed)
            && let Some(plan) = &self.scene.plan
        {
            self.channels.plan.log(&plan_scene(plan));
        }
        if self.resend.part.swap(false, Ordering::Relaxed)
            && let Some(part) = &self.scene.part
        {
            self.channels.part.log(&part_scene(part));
        }
        if self.resend.deviation.swap(false, Ordering::Relaxed)
            && let Some(d) = &self.deviation
        {
            self.channels.deviation.log(d);
        }
        if self.resend.coverage.swap(false, Ordering::Relaxed)
            && let Some(c) = &self.coverage
        {
            self.channels.coverage.log(c);
        }
    }

    fn poll_report(&mut self) {
        let Some(dir) = &self.scene.report_dir else {
            return;
        };
        if self
            .last_report_poll
            .is_some_and(|t| t.elapsed() < REPORT_POLL)
        {
            return;
        }
        self.last_report_poll = Some(Instant::now());
        let ply = dir.join("deviation.ply");
        let Ok(meta) = std::fs::metadata(&ply) else {
            return;
        };
        let key = (
            meta.modified().unwrap_or(SystemTime::UNIX_EPOCH),
            meta.len(),
        );
        if self.deviation_key == Some(key) {
            return;
        }
        self.deviation_key = Some(key);
        let tolerance = std::fs::read(dir.join("report.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| v.get("tolerance_mm").and_then(serde_json::Value::as_f64))
            .unwrap_or(f64::NAN);
        match crate::operator::files::deviation_binary(&ply, tolerance) {
            Ok(bytes) => {
                self.deviation = deviation_cloud(&bytes);
                if let Some(d) = &self.deviation {
                    self.channels.deviation.log(d);
                }
            }
            Err(e) => tracing::warn!("foxglove stream: {e}"),
        }
    }
}

impl LiveSink for FoxgloveSink {
    fn scan_line(&mut self, header: &FrameHeader, points_in_world: &[[f32; 3]]) {
        if self
            .last_line
            .is_some_and(|t| t.elapsed() < SCAN_LINE_EVERY)
        {
            return;
        }
        self.last_line = Some(Instant::now());
        let stamp = self.clock.stamp(header.host_time_ns);
        let world_from_scanner = header.world_from_scanner.to_isometry();
        let base_from_scanner = self.world_from_base.inverse() * world_from_scanner;
        self.channels.tf.log(&FrameTransforms {
            transforms: vec![
                transform(stamp, frame::WORLD, frame::BASE, &self.world_from_base),
                transform(stamp, frame::BASE, frame::SCANNER, &base_from_scanner),
            ],
        });
        let mut line = point_cloud(frame::WORLD, points_in_world);
        line.timestamp = Some(stamp);
        self.channels.scan_line.log(&line);
    }

    fn cloud(&mut self, points_in_world: &[[f32; 3]]) {
        self.channels
            .cloud
            .log(&point_cloud(frame::WORLD, points_in_world));
    }

    fn robot(&mut self, state: &RobotState) {
        self.world_from_base = world_from_base(state.world_from_base);
        let stamp = self.clock.stamp(state.host_time_ns);
        self.channels.tf.log(&FrameTransforms {
            transforms: vec![transform(
                stamp,
                frame::WORLD,
                frame::BASE,
                &self.world_from_base,
            )],
        });
    }

    fn lidar(&mut self, scan: &LidarScanMsg, world_from_base: [f64; 3], base_from_lidar: [f64; 3]) {
        let stamp = self.clock.stamp(scan.host_time_ns);
        // The transforms first: the app resolves the scan's frame at its stamp.
        self.channels
            .tf
            .log(&lidar_transforms(stamp, world_from_base, base_from_lidar));
        self.channels.lidar.log(&laser_scan(stamp, scan));
    }

    fn lidar_map(&mut self, points_in_world: &[[f32; 3]]) {
        self.channels
            .lidar_map
            .log(&point_cloud(frame::WORLD, points_in_world));
    }

    fn coverage(&mut self, centroids: &[[f64; 3]], shares: &[f32]) {
        let cloud = coverage_cloud(centroids, shares);
        self.channels.coverage.log(&cloud);
        self.coverage = Some(cloud);
    }

    fn tick(&mut self) {
        self.poll_report();
        self.send_static();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Decode;

    #[test]
    fn deviation_colours_and_cloud_layout() {
        assert_eq!(deviation_rgb(0.0, 1.0), [0, 255, 0]);
        assert_eq!(deviation_rgb(2.0, 1.0), [255, 0, 0]);
        assert_eq!(deviation_rgb(-1.0, 1.0), [0, 0, 255]);
        let mut msd = b"MSD1".to_vec();
        msd.extend_from_slice(&2u32.to_le_bytes());
        msd.extend_from_slice(&0.5f32.to_le_bytes());
        for (p, d) in [([1.0f32, 2.0, 3.0], 1.0f32), ([0.0, 0.0, 0.0], -1.0)] {
            for v in p {
                msd.extend_from_slice(&v.to_le_bytes());
            }
            msd.extend_from_slice(&d.to_le_bytes());
        }
        let cloud = deviation_cloud(&msd).unwrap();
        assert_eq!(cloud.data.len(), 32);
        assert_eq!(&cloud.data[12..15], &[255, 0, 0]);
        assert_eq!(&cloud.data[28..31], &[0, 0, 255]);
        // Round trip through the SDK's encoding.
        let mut buf = Vec::new();
        foxglove::Encode::encode(&cloud, &mut buf).unwrap();
        assert_eq!(PointCloud::decode(buf.as_slice()).unwrap(), cloud);
        assert!(deviation_cloud(&msd[..20]).is_none());
        assert!(deviation_cloud(b"MSD2").is_none());
    }

    #[test]
    fn the_plan_scene_has_the_path_and_every_station() {
        let plan = Plan::from_yaml_str(Plan::EXAMPLE_YAML, "example").unwrap();
        let scene = plan_scene(&plan);
        assert_eq!(scene.entities.len(), 1 + plan.stations.len());
        let path = &scene.entities[0].lines[0].points;
        assert!(path.len() > plan.stations.len());
        let last = plan.stations.last().unwrap().pose;
        let end = path.last().unwrap();
        assert!((end.x - last[0]).abs() < 1e-9 && (end.y - last[1]).abs() < 1e-9);
    }
}
