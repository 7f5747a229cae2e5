//! Frame logs: MCAP files with ROS 2 encodings, written by `rt-control run
//! --record LOG.mcap` and read back by `processing replay LOG.mcap` (feature
//! `record`).
//!
//! # Entry points
//!
//! * Writing: [`LogWriter::create`] → [`LogWriter::write_frame`] (header +
//!   points), [`LogWriter::write_tracker_pose`], [`LogWriter::write_lidar`],
//!   [`LogWriter::write_event`], [`LogWriter::write_robot_state`],
//!   [`LogWriter::flush`] (closes the chunk in progress: what a crash can
//!   lose), [`LogWriter::finish`] (summary and footer).
//! * Reading: [`LogReader::open`] then [`LogReader::next_item`] until `None`,
//!   one [`LogItem`] at a time (a scanner [`RecordedFrame`] is the
//!   [`FrameHeader`] and its `Vec<ScanPoint>` again, exactly as published),
//!   then [`LogReader::stats`] for what was damaged. [`read_log`] does both
//!   for small logs. The reader scans records linearly and never needs the
//!   summary or footer: a log cut off by `kill -9` opens, every complete
//!   chunk (CRC checked) is read, and the damaged tail is counted and
//!   explained in [`ReadStats`] (`truncated_tail`, `problems` naming the byte
//!   offset), never a panic and never an error for damage after the header.
//!
//! # Channels (all CDR little-endian, schemas `ros2msg`)
//!
//! | topic | schema | content |
//! |---|---|---|
//! | `/scanner/points` | `sensor_msgs/msg/PointCloud2` | the profile in the scanner frame: fields `x y z` float32, `intensity` uint16, `flags` uint16, `point_step` 16 (the bytes are exactly [`ScanPoint`]s), `frame_id` `scanner` |
//! | `/mobiscan/frame_header` | `mobiscan_msgs/msg/FrameHeader` | every [`FrameHeader`] field in declaration order (see [`FRAME_HEADER_MSG`]) |
//! | `/scanner/pose` | `geometry_msgs/msg/PoseStamped` | `world_from_scanner` of the frame, `frame_id` `world` |
//! | `/tracker/pose` | `geometry_msgs/msg/PoseStamped` | every tracker sample, `tracker_from_marker`, `frame_id` `tracker` |
//! | `/lidar/scan` | `sensor_msgs/msg/LaserScan` | [`LidarScanMsg`] (ranges in m, no return = +inf) |
//! | `/mobiscan/events` | `mobiscan_msgs/msg/MissionEvent` | [`MissionEvent`] |
//! | `/mobiscan/robot_state` | `mobiscan_msgs/msg/RobotState` | [`RobotState`] |
//!
//! Stamps are host `CLOCK_MONOTONIC` times (the frame's exposure midpoint
//! for frames); the MCAP `log_time` is the same. The three messages of a
//! frame (header, points, pose) carry the frame id (low 32 bits) as MCAP
//! sequence number and are written header first, so a reader pairs them
//! without guessing; a frame whose points were lost with a chunk is counted
//! in [`ReadStats::frames_incomplete`].
//!
//! ```
//! use mobiscan_shared::frame::{FrameHeader, ScanPoint, MissionEvent, flags};
//! use mobiscan_shared::record::{LogWriter, LogWriterOptions, LogReader, LogItem};
//! let dir = std::env::temp_dir().join(format!("mobiscan-record-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("log.mcap");
//! let mut w = LogWriter::create(&path, &LogWriterOptions::default()).unwrap();
//! let header = FrameHeader { frame_id: 1, point_count: 2, flags: flags::INTERPOLATED, ..FrameHeader::default() };
//! let points = [ScanPoint { point_in_scanner: [0.1, 0.0, 0.3], intensity: 7, flags: 0 }; 2];
//! w.write_frame(&header, &points).unwrap();
//! w.write_event(&MissionEvent { host_time_ns: 5, kind: 2, value: 0 }).unwrap();
//! w.finish().unwrap();
//! use std::os::unix::fs::PermissionsExt;
//! let mode = std::fs::metadata(&path).unwrap().permissions().mode();
//! assert_eq!(mode & 0o007, 0, "other users can neither read nor write a log");
//! let mut r = LogReader::open(&path).unwrap();
//! let mut frames = 0;
//! while let Some(item) = r.next_item() {
//!     if let LogItem::Frame(f) = item {
//!         assert_eq!(f.header, header);
//!         assert_eq!(f.points, points);
//!         frames += 1;
//!     }
//! }
//! assert_eq!(frames, 1);
//! assert!(!r.stats().truncated_tail);
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use crate::frame::{FrameHeader, LIDAR_BEAMS, LidarScanMsg, MissionEvent, RobotState, ScanPoint};
use crate::pose::Pose3;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read};
use std::path::{Path, PathBuf};

/// Topic names.
pub mod topics {
    /// Scanner profiles (`sensor_msgs/msg/PointCloud2`).
    pub const POINTS: &str = "/scanner/points";
    /// Frame headers (`mobiscan_msgs/msg/FrameHeader`).
    pub const FRAME_HEADER: &str = "/mobiscan/frame_header";
    /// `world_from_scanner` per frame (`geometry_msgs/msg/PoseStamped`).
    pub const SCANNER_POSE: &str = "/scanner/pose";
    /// Tracker samples (`geometry_msgs/msg/PoseStamped`).
    pub const TRACKER_POSE: &str = "/tracker/pose";
    /// LiDAR scans (`sensor_msgs/msg/LaserScan`).
    pub const LIDAR: &str = "/lidar/scan";
    /// Mission events (`mobiscan_msgs/msg/MissionEvent`).
    pub const EVENTS: &str = "/mobiscan/events";
    /// Robot state (`mobiscan_msgs/msg/RobotState`).
    pub const ROBOT_STATE: &str = "/mobiscan/robot_state";
}

const SEP: &str =
    "================================================================================\n";

const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";

/// `ros2msg` text of `mobiscan_msgs/msg/FrameHeader` (field order = CDR order).
pub const FRAME_HEADER_MSG: &str = "\
# mobiscan scanner frame header (shared/src/frame.rs FrameHeader)
uint64 frame_id
uint32 scanner_seq
uint32 flags
uint64 device_time_ns
uint64 host_time_ns
uint64 received_ns
uint64 published_ns
uint32 exposure_ns
uint32 point_count
float64[3] tracker_from_marker_translation
float64[4] tracker_from_marker_rotation
float64[3] world_from_scanner_translation
float64[4] world_from_scanner_rotation
float32 pose_quality
uint32 pose_gap_us
uint32 step
float64[3] base_from_scanner_translation
float64[4] base_from_scanner_rotation
";

const EVENT_MSG: &str = "\
# mobiscan mission event (shared/src/frame.rs MissionEvent, event_kind)
uint64 host_time_ns
uint32 kind
uint32 value
";

const ROBOT_STATE_MSG: &str = "\
# mobiscan robot state (shared/src/frame.rs RobotState)
uint64 host_time_ns
uint64 cycle
float64[3] world_from_base
float64[6] arm_joints
uint32 phase
uint32 steps_done
";

fn point_cloud2_msg() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n{SEP}MSG: std_msgs/Header\n{HEADER_MSG}{SEP}MSG: builtin_interfaces/Time\n{TIME_MSG}{SEP}MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n"
    )
}

fn pose_stamped_msg() -> String {
    format!(
        "std_msgs/Header header\nPose pose\n{SEP}MSG: std_msgs/Header\n{HEADER_MSG}{SEP}MSG: builtin_interfaces/Time\n{TIME_MSG}{SEP}MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n{SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n{SEP}MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
    )
}

fn laser_scan_msg() -> String {
    format!(
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities\n{SEP}MSG: std_msgs/Header\n{HEADER_MSG}{SEP}MSG: builtin_interfaces/Time\n{TIME_MSG}"
    )
}

// ---------------------------------------------------------------- CDR

/// CDR (XCDR1 little-endian, the ROS 2 default) encoder into a reused buffer.
struct Cdr<'a> {
    buf: &'a mut Vec<u8>,
}

impl<'a> Cdr<'a> {
    fn new(buf: &'a mut Vec<u8>) -> Self {
        buf.clear();
        buf.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
        Self { buf }
    }
    // Alignment is relative to the end of the 4-byte encapsulation header.
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    fn header(&mut self, stamp_ns: u64, frame_id: &str) {
        self.i32((stamp_ns / 1_000_000_000) as i32);
        self.u32((stamp_ns % 1_000_000_000) as u32);
        self.string(frame_id);
    }
    fn pose(&mut self, p: &Pose3) {
        for v in p.translation {
            self.f64(v);
        }
        for v in p.rotation {
            self.f64(v);
        }
    }
}

/// Why a CDR message could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    /// The message ended before field at this byte offset.
    #[error("message truncated at byte {0}")]
    Truncated(usize),
    /// Not a little-endian CDR encapsulation.
    #[error("unsupported CDR encapsulation {0:02x?}")]
    Encapsulation([u8; 4]),
    /// A string without terminator or with bad UTF-8.
    #[error("bad string at byte {0}")]
    BadString(usize),
    /// The content does not fit the project's types.
    #[error("{0}")]
    Content(&'static str),
}

struct CdrReader<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    fn new(b: &'a [u8]) -> Result<Self, CdrError> {
        match b {
            [0x00, 0x01, _, _, ..] => Ok(Self { b, pos: 4 }),
            [a, c, d, e, ..] => Err(CdrError::Encapsulation([*a, *c, *d, *e])),
            _ => Err(CdrError::Truncated(b.len())),
        }
    }
    /// Nothing but (at most) alignment padding left.
    fn at_end(&self) -> bool {
        self.b.len().saturating_sub(self.pos) < 8
    }
    fn align(&mut self, n: usize) {
        while !(self.pos - 4).is_multiple_of(n) {
            self.pos += 1;
        }
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let end = self
            .pos
            .checked_add(n)
            .ok_or(CdrError::Truncated(self.pos))?;
        let s = self
            .b
            .get(self.pos..end)
            .ok_or(CdrError::Truncated(self.pos))?;
        self.pos = end;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, CdrError> {
        self.align(4);
        Ok(u32::from_le_bytes(self.arr()?))
    }
    fn i32(&mut self) -> Result<i32, CdrError> {
        self.align(4);
        Ok(i32::from_le_bytes(self.arr()?))
    }
    fn u64(&mut self) -> Result<u64, CdrError> {
        self.align(8);
        Ok(u64::from_le_bytes(self.arr()?))
    }
    fn f32(&mut self) -> Result<f32, CdrError> {
        self.align(4);
        Ok(f32::from_le_bytes(self.arr()?))
    }
    fn f64(&mut self) -> Result<f64, CdrError> {
        self.align(8);
        Ok(f64::from_le_bytes(self.arr()?))
    }
    fn string(&mut self) -> Result<&'a str, CdrError> {
        let at = self.pos;
        let n = self.u32()? as usize;
        let s = self.take(n)?;
        match s.split_last() {
            Some((0, body)) => std::str::from_utf8(body).map_err(|_| CdrError::BadString(at)),
            _ => Err(CdrError::BadString(at)),
        }
    }
    fn header(&mut self) -> Result<(u64, &'a str), CdrError> {
        let sec = self.i32()?;
        let nsec = self.u32()?;
        let frame = self.string()?;
        let stamp = u64::try_from(sec)
            .map_err(|_| CdrError::Content("negative stamp"))?
            .saturating_mul(1_000_000_000)
            .saturating_add(u64::from(nsec));
        Ok((stamp, frame))
    }
    fn pose(&mut self) -> Result<Pose3, CdrError> {
        let mut p = Pose3::IDENTITY;
        for v in &mut p.translation {
            *v = self.f64()?;
        }
        for v in &mut p.rotation {
            *v = self.f64()?;
        }
        Ok(p)
    }
}

/// Encodes a frame header (`mobiscan_msgs/msg/FrameHeader`).
fn encode_frame_header(buf: &mut Vec<u8>, h: &FrameHeader) {
    let mut c = Cdr::new(buf);
    c.u64(h.frame_id);
    c.u32(h.scanner_seq);
    c.u32(h.flags);
    c.u64(h.device_time_ns);
    c.u64(h.host_time_ns);
    c.u64(h.received_ns);
    c.u64(h.published_ns);
    c.u32(h.exposure_ns);
    c.u32(h.point_count);
    c.pose(&h.tracker_from_marker);
    c.pose(&h.world_from_scanner);
    c.f32(h.pose_quality);
    c.u32(h.pose_gap_us);
    c.u32(h.step);
    c.pose(&h.base_from_scanner);
}

/// Decodes a `mobiscan_msgs/msg/FrameHeader`.
///
/// # Errors
/// [`CdrError`] for a short or foreign message.
pub fn decode_frame_header(b: &[u8]) -> Result<FrameHeader, CdrError> {
    let mut r = CdrReader::new(b)?;
    Ok(FrameHeader {
        frame_id: r.u64()?,
        scanner_seq: r.u32()?,
        flags: r.u32()?,
        device_time_ns: r.u64()?,
        host_time_ns: r.u64()?,
        received_ns: r.u64()?,
        published_ns: r.u64()?,
        exposure_ns: r.u32()?,
        point_count: r.u32()?,
        tracker_from_marker: r.pose()?,
        world_from_scanner: r.pose()?,
        pose_quality: r.f32()?,
        pose_gap_us: r.u32()?,
        step: r.u32()?,
        // Logs written before the arm pose existed end here.
        base_from_scanner: if r.at_end() {
            Pose3::IDENTITY
        } else {
            r.pose()?
        },
        reserved: 0,
    })
}

const POINT_FIELDS: [(&str, u32, u8); 5] = [
    ("x", 0, 7),
    ("y", 4, 7),
    ("z", 8, 7),
    ("intensity", 12, 4),
    ("flags", 14, 4),
];

fn encode_points(buf: &mut Vec<u8>, stamp_ns: u64, points: &[ScanPoint]) {
    let mut c = Cdr::new(buf);
    c.header(stamp_ns, "scanner");
    c.u32(1);
    c.u32(points.len() as u32);
    c.u32(POINT_FIELDS.len() as u32);
    for (name, offset, datatype) in POINT_FIELDS {
        c.string(name);
        c.u32(offset);
        c.u8(datatype);
        c.u32(1);
    }
    c.u8(0);
    c.u32(16);
    c.u32(16 * points.len() as u32);
    c.u32(16 * points.len() as u32);
    for p in points {
        for v in p.point_in_scanner {
            c.buf.extend_from_slice(&v.to_le_bytes());
        }
        c.buf.extend_from_slice(&p.intensity.to_le_bytes());
        c.buf.extend_from_slice(&p.flags.to_le_bytes());
    }
    c.u8(1);
}

/// Decodes a `sensor_msgs/msg/PointCloud2` written by [`LogWriter`]
/// (the [`ScanPoint`] layout) into `out` (cleared first); returns the stamp.
///
/// # Errors
/// [`CdrError`] for a short message or another point layout.
pub fn decode_points(b: &[u8], out: &mut Vec<ScanPoint>) -> Result<u64, CdrError> {
    out.clear();
    let mut r = CdrReader::new(b)?;
    let (stamp, _) = r.header()?;
    let height = r.u32()?;
    let width = r.u32()? as usize;
    let nfields = r.u32()? as usize;
    if nfields != POINT_FIELDS.len() {
        return Err(CdrError::Content(
            "point fields are not x y z intensity flags",
        ));
    }
    for (name, offset, datatype) in POINT_FIELDS {
        let n = r.string()?;
        let o = r.u32()?;
        let d = r.u8()?;
        let count = r.u32()?;
        if n != name || o != offset || d != datatype || count != 1 {
            return Err(CdrError::Content(
                "point fields are not x y z intensity flags",
            ));
        }
    }
    let big_endian = r.u8()?;
    let step = r.u32()?;
    let _row_step = r.u32()?;
    let len = r.u32()? as usize;
    if big_endian != 0 || step != 16 || height != 1 || len != width.saturating_mul(16) {
        return Err(CdrError::Content(
            "point cloud layout is not 1 x N x 16 bytes little-endian",
        ));
    }
    let data = r.take(len)?;
    out.reserve(width);
    for p in data.chunks_exact(16) {
        let f = |o: usize| f32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
        out.push(ScanPoint {
            point_in_scanner: [f(0), f(4), f(8)],
            intensity: u16::from_le_bytes([p[12], p[13]]),
            flags: u16::from_le_bytes([p[14], p[15]]),
        });
    }
    Ok(stamp)
}

fn encode_pose_stamped(buf: &mut Vec<u8>, stamp_ns: u64, frame: &str, p: &Pose3) {
    let mut c = Cdr::new(buf);
    c.header(stamp_ns, frame);
    c.pose(p);
}

/// Decodes a `geometry_msgs/msg/PoseStamped`: (stamp ns, pose).
///
/// # Errors
/// [`CdrError`].
pub fn decode_pose_stamped(b: &[u8]) -> Result<(u64, Pose3), CdrError> {
    let mut r = CdrReader::new(b)?;
    let (stamp, _) = r.header()?;
    Ok((stamp, r.pose()?))
}

fn encode_lidar(buf: &mut Vec<u8>, s: &LidarScanMsg) {
    let n = (s.count as usize).min(LIDAR_BEAMS);
    let mut c = Cdr::new(buf);
    c.header(s.host_time_ns, "lidar");
    c.f32(s.angle_min);
    c.f32(s.angle_min + s.angle_increment * (n.max(1) - 1) as f32);
    c.f32(s.angle_increment);
    c.f32(0.0);
    c.f32(0.0);
    c.f32(0.0);
    c.f32(s.range_max);
    c.u32(n as u32);
    for &mm in &s.ranges_mm[..n] {
        c.f32(if mm == 0 {
            f32::INFINITY
        } else {
            f32::from(mm) / 1000.0
        });
    }
    c.u32(0);
}

/// Decodes a `sensor_msgs/msg/LaserScan` back into a [`LidarScanMsg`]
/// (sender stamp and sequence are not in the message: 0).
///
/// # Errors
/// [`CdrError`].
pub fn decode_lidar(b: &[u8]) -> Result<LidarScanMsg, CdrError> {
    let mut r = CdrReader::new(b)?;
    let (stamp, _) = r.header()?;
    let angle_min = r.f32()?;
    let _angle_max = r.f32()?;
    let angle_increment = r.f32()?;
    let _ = (r.f32()?, r.f32()?, r.f32()?);
    let range_max = r.f32()?;
    let n = r.u32()? as usize;
    if n > LIDAR_BEAMS {
        return Err(CdrError::Content("more beams than LIDAR_BEAMS"));
    }
    let mut m = LidarScanMsg {
        host_time_ns: stamp,
        count: n as u32,
        angle_min,
        angle_increment,
        range_max,
        ..LidarScanMsg::default()
    };
    for v in &mut m.ranges_mm[..n] {
        let range = r.f32()?;
        *v = if range.is_finite() && range > 0.0 {
            (range * 1000.0).round().clamp(1.0, 65535.0) as u16
        } else {
            0
        };
    }
    Ok(m)
}

fn encode_event(buf: &mut Vec<u8>, e: &MissionEvent) {
    let mut c = Cdr::new(buf);
    c.u64(e.host_time_ns);
    c.u32(e.kind);
    c.u32(e.value);
}

/// Decodes a `mobiscan_msgs/msg/MissionEvent`.
///
/// # Errors
/// [`CdrError`].
pub fn decode_event(b: &[u8]) -> Result<MissionEvent, CdrError> {
    let mut r = CdrReader::new(b)?;
    Ok(MissionEvent {
        host_time_ns: r.u64()?,
        kind: r.u32()?,
        value: r.u32()?,
    })
}

fn encode_robot_state(buf: &mut Vec<u8>, s: &RobotState) {
    let mut c = Cdr::new(buf);
    c.u64(s.host_time_ns);
    c.u64(s.cycle);
    for v in s.world_from_base {
        c.f64(v);
    }
    for v in s.arm_joints {
        c.f64(v);
    }
    c.u32(s.phase);
    c.u32(s.steps_done);
}

/// Decodes a `mobiscan_msgs/msg/RobotState`.
///
/// # Errors
/// [`CdrError`].
pub fn decode_robot_state(b: &[u8]) -> Result<RobotState, CdrError> {
    let mut r = CdrReader::new(b)?;
    let mut s = RobotState {
        host_time_ns: r.u64()?,
        cycle: r.u64()?,
        ..RobotState::default()
    };
    for v in &mut s.world_from_base {
        *v = r.f64()?;
    }
    for v in &mut s.arm_joints {
        *v = r.f64()?;
    }
    s.phase = r.u32()?;
    s.steps_done = r.u32()?;
    Ok(s)
}

// ---------------------------------------------------------------- writer

/// Writer settings (from config `recording`).
#[derive(Debug, Clone, PartialEq)]
pub struct LogWriterOptions {
    /// Target chunk size, bytes: a crash loses at most the chunk in progress.
    pub chunk_bytes: u64,
}

impl Default for LogWriterOptions {
    fn default() -> Self {
        Self {
            chunk_bytes: 4 << 20,
        }
    }
}

/// Why writing a log failed.
#[derive(Debug, thiserror::Error)]
pub enum WriteLogError {
    /// The file could not be created.
    #[error("{path}: cannot create: {source}")]
    Create {
        /// The log.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Writing failed (disk full, I/O error).
    #[error("{path}: write failed: {source}")]
    Write {
        /// The log.
        path: PathBuf,
        /// The cause.
        source: mcap::McapError,
    },
}

/// File mode of a new log: owner read-write, group read, nothing for others.
pub const LOG_MODE: u32 = 0o640;

fn open_log_file(path: &Path) -> std::io::Result<File> {
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(LOG_MODE)
        .open(path)?;
    // The mode applies only when the file is created: an older, wider file
    // at the same path keeps its bits unless narrowed here.
    let mode = file.metadata()?.permissions().mode() & 0o7777;
    if mode & !LOG_MODE != 0 {
        file.set_permissions(std::fs::Permissions::from_mode(mode & LOG_MODE))?;
    }
    Ok(file)
}

#[derive(Debug, Clone, Copy)]
struct Channels {
    points: u16,
    header: u16,
    scanner_pose: u16,
    tracker_pose: u16,
    lidar: u16,
    events: u16,
    state: u16,
}

/// Writes a frame log (chunked, chunk CRCs, uncompressed, with summary,
/// chunk and message indexes on [`LogWriter::finish`]).
pub struct LogWriter {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    ch: Channels,
    buf: Vec<u8>,
    tracker_seq: u32,
    lidar_seq: u32,
    event_seq: u32,
    state_seq: u32,
}

impl std::fmt::Debug for LogWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogWriter")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl LogWriter {
    /// Creates (truncates) `path` and writes the header, schemas and channels.
    ///
    /// The log is readable by its owner and group only ([`LOG_MODE`], and
    /// less if the umask says so): a scan of a customer's part is not for
    /// every local user. An existing file is narrowed to that mode too.
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn create(path: &Path, opts: &LogWriterOptions) -> Result<Self, WriteLogError> {
        let create_err = |source| WriteLogError::Create {
            path: path.to_path_buf(),
            source,
        };
        let file = open_log_file(path).map_err(create_err)?;
        let werr = |source| WriteLogError::Write {
            path: path.to_path_buf(),
            source,
        };
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .library("mobiscan")
            .compression(None)
            .chunk_size(Some(opts.chunk_bytes.max(4096)))
            .calculate_chunk_crcs(true)
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(werr)?;
        let meta = BTreeMap::new();
        let chan = |w: &mut mcap::Writer<_>, topic: &str, schema: &str, text: &str| {
            let sid = w.add_schema(schema, "ros2msg", text.as_bytes())?;
            w.add_channel(sid, topic, "cdr", &meta)
        };
        let ch = (|| {
            Ok::<_, mcap::McapError>(Channels {
                header: chan(
                    &mut w,
                    topics::FRAME_HEADER,
                    "mobiscan_msgs/msg/FrameHeader",
                    FRAME_HEADER_MSG,
                )?,
                points: chan(
                    &mut w,
                    topics::POINTS,
                    "sensor_msgs/msg/PointCloud2",
                    &point_cloud2_msg(),
                )?,
                scanner_pose: chan(
                    &mut w,
                    topics::SCANNER_POSE,
                    "geometry_msgs/msg/PoseStamped",
                    &pose_stamped_msg(),
                )?,
                tracker_pose: chan(
                    &mut w,
                    topics::TRACKER_POSE,
                    "geometry_msgs/msg/PoseStamped",
                    &pose_stamped_msg(),
                )?,
                lidar: chan(
                    &mut w,
                    topics::LIDAR,
                    "sensor_msgs/msg/LaserScan",
                    &laser_scan_msg(),
                )?,
                events: chan(
                    &mut w,
                    topics::EVENTS,
                    "mobiscan_msgs/msg/MissionEvent",
                    EVENT_MSG,
                )?,
                state: chan(
                    &mut w,
                    topics::ROBOT_STATE,
                    "mobiscan_msgs/msg/RobotState",
                    ROBOT_STATE_MSG,
                )?,
            })
        })()
        .map_err(werr)?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            ch,
            buf: Vec::with_capacity(80_000),
            tracker_seq: 0,
            lidar_seq: 0,
            event_seq: 0,
            state_seq: 0,
        })
    }

    fn put(&mut self, channel: u16, seq: u32, time: u64) -> Result<(), WriteLogError> {
        let hdr = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: seq,
            log_time: time,
            publish_time: time,
        };
        self.w
            .write_to_known_channel(&hdr, &self.buf)
            .map_err(|source| WriteLogError::Write {
                path: self.path.clone(),
                source,
            })
    }

    /// Writes one scanner frame: header, points (PointCloud2) and
    /// `world_from_scanner` (PoseStamped), stamped with the exposure time.
    /// Only `points[..header.point_count]` is written.
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn write_frame(
        &mut self,
        header: &FrameHeader,
        points: &[ScanPoint],
    ) -> Result<(), WriteLogError> {
        let n = (header.point_count as usize).min(points.len());
        let seq = header.frame_id as u32;
        let t = header.host_time_ns;
        encode_frame_header(&mut self.buf, header);
        self.put(self.ch.header, seq, t)?;
        encode_points(&mut self.buf, t, &points[..n]);
        self.put(self.ch.points, seq, t)?;
        encode_pose_stamped(&mut self.buf, t, "world", &header.world_from_scanner);
        self.put(self.ch.scanner_pose, seq, t)
    }

    /// Writes one tracker sample (`tracker_from_marker` at host time `host_time_ns`).
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn write_tracker_pose(
        &mut self,
        host_time_ns: u64,
        tracker_from_marker: &Pose3,
    ) -> Result<(), WriteLogError> {
        encode_pose_stamped(&mut self.buf, host_time_ns, "tracker", tracker_from_marker);
        self.tracker_seq = self.tracker_seq.wrapping_add(1);
        self.put(self.ch.tracker_pose, self.tracker_seq, host_time_ns)
    }

    /// Writes one LiDAR scan.
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn write_lidar(&mut self, scan: &LidarScanMsg) -> Result<(), WriteLogError> {
        encode_lidar(&mut self.buf, scan);
        self.lidar_seq = self.lidar_seq.wrapping_add(1);
        self.put(self.ch.lidar, self.lidar_seq, scan.host_time_ns)
    }

    /// Writes one mission event.
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn write_event(&mut self, event: &MissionEvent) -> Result<(), WriteLogError> {
        encode_event(&mut self.buf, event);
        self.event_seq = self.event_seq.wrapping_add(1);
        self.put(self.ch.events, self.event_seq, event.host_time_ns)
    }

    /// Writes one robot state.
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn write_robot_state(&mut self, state: &RobotState) -> Result<(), WriteLogError> {
        encode_robot_state(&mut self.buf, state);
        self.state_seq = self.state_seq.wrapping_add(1);
        self.put(self.ch.state, self.state_seq, state.host_time_ns)
    }

    /// Closes the chunk in progress and flushes it to the file: everything
    /// written so far survives a crash.
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn flush(&mut self) -> Result<(), WriteLogError> {
        self.w.flush().map_err(|source| WriteLogError::Write {
            path: self.path.clone(),
            source,
        })
    }

    /// Writes the last chunk, the summary and the footer.
    ///
    /// # Errors
    /// [`WriteLogError`].
    pub fn finish(mut self) -> Result<(), WriteLogError> {
        let path = self.path.clone();
        self.w
            .finish()
            .map_err(|source| WriteLogError::Write { path, source })?;
        Ok(())
    }
}

// ---------------------------------------------------------------- reader

/// One scanner frame read back from a log.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    /// The header as published.
    pub header: FrameHeader,
    /// The points (`header.point_count` of them).
    pub points: Vec<ScanPoint>,
}

/// One item of a log, in file order.
#[derive(Debug, Clone, PartialEq)]
pub enum LogItem {
    /// A scanner frame (header and points both present and consistent).
    Frame(RecordedFrame),
    /// A tracker sample: host time ns, `tracker_from_marker`.
    TrackerPose(u64, Pose3),
    /// A LiDAR scan.
    Lidar(Box<LidarScanMsg>),
    /// A mission event.
    Event(MissionEvent),
    /// A robot state.
    RobotState(RobotState),
}

/// What the reader found, including damage.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadStats {
    /// Chunks read completely with a matching CRC.
    pub chunks_ok: u64,
    /// Chunks skipped because their CRC or content was bad.
    pub chunks_bad: u64,
    /// The file ended inside a record (a crash, `kill -9`, a cut copy).
    pub truncated_tail: bool,
    /// Bytes at the end that could not be used.
    pub bytes_lost: u64,
    /// The footer was present (the writer finished cleanly).
    pub has_footer: bool,
    /// Frames read.
    pub frames: u64,
    /// Frames of which a part (header or points) was missing or inconsistent.
    pub frames_incomplete: u64,
    /// Messages that could not be decoded.
    pub messages_bad: u64,
    /// Messages on unknown channels or topics (skipped).
    pub messages_unknown: u64,
    /// Descriptions of each problem (file and byte offset), at most 32.
    pub problems: Vec<String>,
}

impl ReadStats {
    fn problem(&mut self, s: String) {
        if self.problems.len() < 32 {
            self.problems.push(s);
        }
    }
}

/// Why a log could not be opened at all.
#[derive(Debug, thiserror::Error)]
pub enum ReadLogError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The log.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file does not start with the MCAP magic.
    #[error("{path}: byte 0: not an MCAP file (bad magic)")]
    NotMcap {
        /// The log.
        path: PathBuf,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Topic {
    Points,
    Header,
    ScannerPose,
    TrackerPose,
    Lidar,
    Events,
    State,
}

fn topic_of(name: &str) -> Option<Topic> {
    Some(match name {
        topics::POINTS => Topic::Points,
        topics::FRAME_HEADER => Topic::Header,
        topics::SCANNER_POSE => Topic::ScannerPose,
        topics::TRACKER_POSE => Topic::TrackerPose,
        topics::LIDAR => Topic::Lidar,
        topics::EVENTS => Topic::Events,
        topics::ROBOT_STATE => Topic::State,
        _ => return None,
    })
}

/// Streams a log record by record (bounded memory: one chunk at a time).
#[derive(Debug)]
pub struct LogReader {
    path: PathBuf,
    file: LogInput,
    len: u64,
    offset: u64,
    done: bool,
    channels: HashMap<u16, Topic>,
    pending: Option<FrameHeader>,
    queue: VecDeque<LogItem>,
    body: Vec<u8>,
    stats: ReadStats,
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;

/// Walks the fields of an MCAP record body, checking that every length
/// prefix fits in what is left.
struct Fields<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn skip(&mut self, n: usize) -> Result<(), &'static str> {
        let end = self.at.checked_add(n).ok_or("length overflows")?;
        if end > self.b.len() {
            return Err("a length prefix claims more bytes than the record holds");
        }
        self.at = end;
        Ok(())
    }
    fn u32_len(&mut self) -> Result<usize, &'static str> {
        let at = self.at;
        self.skip(4)?;
        let mut l = [0u8; 4];
        l.copy_from_slice(&self.b[at..at + 4]);
        usize::try_from(u32::from_le_bytes(l)).map_err(|_| "length overflows")
    }
    fn u64_len(&mut self) -> Result<usize, &'static str> {
        let at = self.at;
        self.skip(8)?;
        let mut l = [0u8; 8];
        l.copy_from_slice(&self.b[at..at + 8]);
        usize::try_from(u64::from_le_bytes(l)).map_err(|_| "length overflows")
    }
    /// A string or a byte array with a u32 length prefix.
    fn prefixed(&mut self) -> Result<&'a [u8], &'static str> {
        let n = self.u32_len()?;
        let at = self.at;
        self.skip(n)?;
        Ok(&self.b[at..at + n])
    }
    /// A `map<string, string>` (u32 byte length, then the entries).
    fn string_map(&mut self) -> Result<(), &'static str> {
        let entries = self.prefixed()?;
        let mut inner = Fields { b: entries, at: 0 };
        while inner.at < entries.len() {
            inner.prefixed()?;
            inner.prefixed()?;
        }
        Ok(())
    }
}

/// Checks the length prefixes of a record the reader hands to the mcap
/// crate (see [`LogReader::read_record`]); for a chunk, also those of every
/// record inside it.
fn check_record(op: u8, body: &[u8]) -> Result<(), &'static str> {
    let mut f = Fields { b: body, at: 0 };
    match op {
        OP_SCHEMA => {
            f.skip(2)?;
            f.prefixed()?;
            f.prefixed()?;
            f.prefixed()?;
        }
        OP_CHANNEL => {
            f.skip(4)?;
            f.prefixed()?;
            f.prefixed()?;
            f.string_map()?;
        }
        OP_MESSAGE => f.skip(22)?,
        OP_FOOTER => f.skip(20)?,
        OP_CHUNK => {
            f.skip(28)?;
            let compression = f.prefixed()?;
            let n = f.u64_len()?;
            let at = f.at;
            f.skip(n)?;
            if !compression.is_empty() {
                // Not visible before decompression; the writer never
                // compresses, and this build of mcap cannot decompress.
                return Ok(());
            }
            let records = &body[at..at + n];
            let mut r = Fields { b: records, at: 0 };
            while r.at < records.len() {
                let op_at = r.at;
                r.skip(1)?;
                let len = r.u64_len()?;
                let start = r.at;
                r.skip(len)?;
                match records[op_at] {
                    inner @ (OP_SCHEMA | OP_CHANNEL | OP_MESSAGE) => {
                        check_record(inner, &records[start..start + len])?;
                    }
                    _ => return Err("a chunk may hold only schemas, channels and messages"),
                }
            }
        }
        _ => {}
    }
    Ok(())
}

/// Where a [`LogReader`] reads from: a file, or bytes already in memory.
#[derive(Debug)]
enum LogInput {
    File(BufReader<File>),
    Bytes(std::io::Cursor<Vec<u8>>),
}

impl Read for LogInput {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Self::File(f) => f.read(buf),
            Self::Bytes(b) => b.read(buf),
        }
    }
}

impl LogReader {
    /// Opens a log and checks its magic.
    ///
    /// # Errors
    /// [`ReadLogError`] when the file cannot be read or is not MCAP;
    /// damage after the magic is reported by [`LogReader::stats`].
    pub fn open(path: &Path) -> Result<Self, ReadLogError> {
        let io = |source| ReadLogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let f = File::open(path).map_err(io)?;
        let len = f.metadata().map_err(io)?.len();
        Self::start(
            path.to_path_buf(),
            LogInput::File(BufReader::with_capacity(1 << 20, f)),
            len,
        )
    }

    /// Reads a log held in memory; `name` names it in messages. The same
    /// reader as [`LogReader::open`] (used by fuzzing and tests).
    ///
    /// # Errors
    /// [`ReadLogError::NotMcap`] when the bytes do not start with the magic.
    pub fn from_bytes(name: &str, bytes: Vec<u8>) -> Result<Self, ReadLogError> {
        let len = bytes.len() as u64;
        Self::start(
            PathBuf::from(name),
            LogInput::Bytes(std::io::Cursor::new(bytes)),
            len,
        )
    }

    fn start(path: PathBuf, mut file: LogInput, len: u64) -> Result<Self, ReadLogError> {
        let mut m = [0u8; 8];
        if len < 8 || file.read_exact(&mut m).is_err() || &m != MAGIC {
            return Err(ReadLogError::NotMcap { path });
        }
        Ok(Self {
            path,
            file,
            len,
            offset: 8,
            done: false,
            channels: HashMap::new(),
            pending: None,
            queue: VecDeque::new(),
            body: Vec::new(),
            stats: ReadStats::default(),
        })
    }

    /// What was read and what was damaged so far (complete after
    /// [`LogReader::next_item`] returned `None`).
    pub fn stats(&self) -> &ReadStats {
        &self.stats
    }

    /// The next item, `None` at the end of the usable data.
    pub fn next_item(&mut self) -> Option<LogItem> {
        loop {
            if let Some(item) = self.queue.pop_front() {
                return Some(item);
            }
            if self.done {
                if self.pending.take().is_some() {
                    self.stats.frames_incomplete += 1;
                }
                return None;
            }
            self.read_record();
        }
    }

    fn truncated(&mut self, what: &str) {
        self.stats.truncated_tail = true;
        self.stats.bytes_lost = self.len.saturating_sub(self.offset);
        let msg = format!(
            "{}: byte {}: {what}; the last {} bytes are lost",
            self.path.display(),
            self.offset,
            self.stats.bytes_lost
        );
        self.stats.problem(msg);
        self.done = true;
    }

    // Reads one top-level record and queues what it yields.
    fn read_record(&mut self) {
        let remaining = self.len.saturating_sub(self.offset);
        if remaining == 0 {
            self.truncated("file ends without a footer");
            return;
        }
        let mut head = [0u8; 9];
        if remaining < 9 || self.file.read_exact(&mut head).is_err() {
            self.truncated("record header cut off");
            return;
        }
        let op = head[0];
        let mut l = [0u8; 8];
        l.copy_from_slice(&head[1..]);
        let body_len = u64::from_le_bytes(l);
        if body_len > remaining - 9 {
            self.truncated(&format!(
                "record (opcode 0x{op:02x}) of {body_len} bytes cut off"
            ));
            return;
        }
        let Ok(n) = usize::try_from(body_len) else {
            self.truncated("record too large");
            return;
        };
        let mut body = std::mem::take(&mut self.body);
        body.resize(n, 0);
        if let Err(e) = self.file.read_exact(&mut body) {
            self.truncated(&format!("read failed: {e}"));
            self.body = body;
            return;
        }
        let at = self.offset;
        self.offset += 9 + body_len;
        // Only the records the reader uses are parsed, and only once their
        // length prefixes are known to fit: the mcap crate reserves what a
        // string or byte-array prefix claims before reading it, so a 1 KiB
        // record could otherwise ask for gigabytes (found by fuzzing).
        if !matches!(op, OP_FOOTER | OP_CHANNEL | OP_MESSAGE | OP_CHUNK) {
            self.body = body;
            return;
        }
        if let Err(e) = check_record(op, &body) {
            self.stats.messages_bad += 1;
            let msg = format!(
                "{}: byte {at}: bad record (opcode 0x{op:02x}): {e}",
                self.path.display()
            );
            self.stats.problem(msg);
            if op == OP_CHUNK {
                self.stats.chunks_bad += 1;
                if self.pending.take().is_some() {
                    self.stats.frames_incomplete += 1;
                }
            }
            self.body = body;
            return;
        }
        match mcap::read::parse_record(op, &body) {
            Ok(mcap::records::Record::Footer(_)) => {
                self.stats.has_footer = true;
                self.done = true;
            }
            Ok(mcap::records::Record::Chunk { header, data }) => self.read_chunk(at, header, &data),
            Ok(rec) => {
                if let Err(e) = self.take_record(rec) {
                    self.stats.messages_bad += 1;
                    let msg = format!("{}: byte {at}: {e}", self.path.display());
                    self.stats.problem(msg);
                }
            }
            Err(e) => {
                self.stats.messages_bad += 1;
                let msg = format!(
                    "{}: byte {at}: bad record (opcode 0x{op:02x}): {e}",
                    self.path.display()
                );
                self.stats.problem(msg);
            }
        }
        self.body = body;
    }

    fn read_chunk(&mut self, at: u64, header: mcap::records::ChunkHeader, data: &[u8]) {
        // Decode the whole chunk first: a chunk whose CRC fails is skipped
        // entirely rather than partly used.
        let records: Result<Vec<_>, _> = match mcap::read::ChunkReader::new(header, data) {
            Ok(r) => r.collect(),
            Err(e) => Err(e),
        };
        match records {
            Ok(records) => {
                self.stats.chunks_ok += 1;
                for rec in records {
                    if let Err(e) = self.take_record(rec) {
                        self.stats.messages_bad += 1;
                        let msg = format!("{}: chunk at byte {at}: {e}", self.path.display());
                        self.stats.problem(msg);
                    }
                }
            }
            Err(e) => {
                self.stats.chunks_bad += 1;
                let msg = format!("{}: chunk at byte {at}: skipped: {e}", self.path.display());
                self.stats.problem(msg);
                // A frame split across a lost chunk must not be completed
                // with parts from elsewhere.
                if self.pending.take().is_some() {
                    self.stats.frames_incomplete += 1;
                }
            }
        }
    }

    fn take_record(&mut self, rec: mcap::records::Record<'_>) -> Result<(), CdrError> {
        use mcap::records::Record;
        match rec {
            Record::Channel(c) => {
                if let Some(t) = topic_of(&c.topic) {
                    self.channels.insert(c.id, t);
                }
                Ok(())
            }
            Record::Message { header, data } => self.take_message(header, &data),
            _ => Ok(()),
        }
    }

    fn take_message(
        &mut self,
        header: mcap::records::MessageHeader,
        data: &[u8],
    ) -> Result<(), CdrError> {
        let Some(&topic) = self.channels.get(&header.channel_id) else {
            self.stats.messages_unknown += 1;
            return Ok(());
        };
        match topic {
            Topic::Header => {
                let h = decode_frame_header(data)?;
                if self.pending.replace(h).is_some() {
                    self.stats.frames_incomplete += 1;
                }
            }
            Topic::Points => {
                let mut points = Vec::new();
                decode_points(data, &mut points)?;
                match self.pending.take() {
                    Some(h)
                        if h.frame_id as u32 == header.sequence
                            && h.point_count as usize == points.len() =>
                    {
                        self.stats.frames += 1;
                        self.queue
                            .push_back(LogItem::Frame(RecordedFrame { header: h, points }));
                    }
                    _ => {
                        self.stats.frames_incomplete += 1;
                        return Err(CdrError::Content(
                            "points without a matching frame header (frame skipped)",
                        ));
                    }
                }
            }
            // The frame's pose is also in its header; the PoseStamped is for viewers.
            Topic::ScannerPose => {
                decode_pose_stamped(data)?;
            }
            Topic::TrackerPose => {
                let (t, p) = decode_pose_stamped(data)?;
                self.queue.push_back(LogItem::TrackerPose(t, p));
            }
            Topic::Lidar => {
                let m = decode_lidar(data)?;
                self.queue.push_back(LogItem::Lidar(Box::new(m)));
            }
            Topic::Events => {
                let e = decode_event(data)?;
                self.queue.push_back(LogItem::Event(e));
            }
            Topic::State => {
                let s = decode_robot_state(data)?;
                self.queue.push_back(LogItem::RobotState(s));
            }
        }
        Ok(())
    }
}

/// Reads a whole log into memory: its items in file order and the stats.
///
/// # Errors
/// [`ReadLogError`] (see [`LogReader::open`]).
pub fn read_log(path: &Path) -> Result<(Vec<LogItem>, ReadStats), ReadLogError> {
    let mut r = LogReader::open(path)?;
    let mut items = Vec::new();
    while let Some(i) = r.next_item() {
        items.push(i);
    }
    Ok((items, r.stats.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{event_kind, flags};

    fn frame(i: u64, n: usize) -> (FrameHeader, Vec<ScanPoint>) {
        let h = FrameHeader {
            frame_id: i,
            scanner_seq: i as u32 + 7,
            flags: flags::INTERPOLATED,
            device_time_ns: 1_000 + i,
            host_time_ns: 2_000_000_000 + i * 3_333_333,
            received_ns: 3,
            published_ns: 4,
            exposure_ns: 100_000,
            point_count: n as u32,
            tracker_from_marker: Pose3::from_xyz_rpy([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]),
            world_from_scanner: Pose3::from_xyz_rpy([-1.0, 0.5, 1.5, -0.1, 0.0, 2.0]),
            base_from_scanner: Pose3::from_xyz_rpy([0.6, -0.2, 1.1, 0.3, 1.2, -0.4]),
            pose_quality: 0.75,
            pose_gap_us: 1000,
            step: 3,
            reserved: 0,
        };
        let pts = (0..n)
            .map(|k| ScanPoint {
                point_in_scanner: [k as f32 * 1e-3, 0.0, 0.3 + i as f32 * 1e-4],
                intensity: k as u16,
                flags: (k % 3) as u16,
            })
            .collect();
        (h, pts)
    }

    fn write_log(path: &Path, frames: u64, chunk: u64) {
        let mut w = LogWriter::create(path, &LogWriterOptions { chunk_bytes: chunk }).unwrap();
        for i in 0..frames {
            let (h, p) = frame(i, 100 + i as usize);
            w.write_tracker_pose(h.host_time_ns - 1, &h.tracker_from_marker)
                .unwrap();
            w.write_frame(&h, &p).unwrap();
        }
        let mut lidar = LidarScanMsg {
            host_time_ns: 9,
            count: 3,
            angle_min: -1.0,
            angle_increment: 0.5,
            range_max: 20.0,
            ..LidarScanMsg::default()
        };
        lidar.ranges_mm[..3].copy_from_slice(&[1000, 0, 2500]);
        w.write_lidar(&lidar).unwrap();
        w.write_event(&MissionEvent {
            host_time_ns: 10,
            kind: event_kind::MISSION_COMPLETE,
            value: 0,
        })
        .unwrap();
        w.write_robot_state(&RobotState {
            host_time_ns: 11,
            cycle: 12,
            world_from_base: [1.0, 2.0, 0.5],
            arm_joints: [0.1; 6],
            phase: 2,
            steps_done: 4,
        })
        .unwrap();
        w.finish().unwrap();
    }

    #[test]
    fn a_log_is_not_readable_by_other_users_even_over_a_wider_file() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wide.mcap");
        std::fs::write(&path, b"old").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o666)).unwrap();
        write_log(&path, 2, 16 * 1024);
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o640, "{mode:o}");
        let (_, stats) = read_log(&path).unwrap();
        assert_eq!(stats.frames, 2);
    }

    #[test]
    fn roundtrip_every_item() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        write_log(&path, 50, 16 * 1024);
        let (items, stats) = read_log(&path).unwrap();
        assert!(stats.has_footer && !stats.truncated_tail, "{stats:?}");
        assert_eq!(stats.frames, 50);
        assert_eq!(stats.frames_incomplete, 0);
        assert!(stats.chunks_ok > 5);
        let frames: Vec<_> = items
            .iter()
            .filter_map(|i| match i {
                LogItem::Frame(f) => Some(f),
                _ => None,
            })
            .collect();
        for (i, f) in frames.iter().enumerate() {
            let (h, p) = frame(i as u64, 100 + i);
            assert_eq!(f.header, h);
            assert_eq!(f.points, p);
        }
        let tracker = items
            .iter()
            .filter(|i| matches!(i, LogItem::TrackerPose(..)))
            .count();
        assert_eq!(tracker, 50);
        let Some(LogItem::Lidar(l)) = items.iter().find(|i| matches!(i, LogItem::Lidar(_))) else {
            panic!("no lidar")
        };
        assert_eq!(&l.ranges_mm[..3], &[1000, 0, 2500]);
        assert!(
            items
                .iter()
                .any(|i| matches!(i, LogItem::Event(e) if e.kind == event_kind::MISSION_COMPLETE))
        );
        assert!(
            items
                .iter()
                .any(|i| matches!(i, LogItem::RobotState(s) if s.steps_done == 4))
        );
    }

    /// A header written before `base_from_scanner` existed (it ends after
    /// `step`) still decodes, with the identity and no `ARM_POSE` flag.
    #[test]
    fn a_header_from_before_the_arm_pose_decodes() {
        let (h, _) = frame(4, 10);
        let mut buf = Vec::new();
        encode_frame_header(&mut buf, &h);
        let new = decode_frame_header(&buf).unwrap();
        assert_eq!(new, h);
        // 4 bytes of alignment before the pose's first f64, then 56 bytes.
        let old = decode_frame_header(&buf[..buf.len() - 60]).unwrap();
        assert_eq!(old.base_from_scanner, Pose3::IDENTITY);
        assert_eq!(
            old,
            FrameHeader {
                base_from_scanner: Pose3::IDENTITY,
                ..h
            }
        );
        // Cut inside the pose: an error, not a guess.
        assert!(decode_frame_header(&buf[..buf.len() - 20]).is_err());
    }

    #[test]
    fn truncated_logs_keep_complete_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        write_log(&path, 200, 16 * 1024);
        let full = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.mcap");
        let mut last_frames = u64::MAX;
        // Every cut point after the header: never a panic, frames monotone
        // in the cut length, every frame read is exactly a written one.
        for len in (8..full.len() - 8).rev().step_by(997) {
            std::fs::write(&cut, &full[..len]).unwrap();
            let (items, stats) = read_log(&cut).unwrap();
            assert!(stats.truncated_tail, "{len}: {stats:?}");
            assert!(!stats.problems.is_empty());
            assert!(stats.frames <= last_frames);
            last_frames = stats.frames;
            for it in items {
                if let LogItem::Frame(f) = it {
                    let (h, p) = frame(f.header.frame_id, 100 + f.header.frame_id as usize);
                    assert_eq!(f.header, h);
                    assert_eq!(f.points, p);
                }
            }
        }
        // Cut in the middle of the data: all but the last chunk survive.
        std::fs::write(&cut, &full[..full.len() / 2]).unwrap();
        let (_, stats) = read_log(&cut).unwrap();
        assert!(stats.frames > 80, "{stats:?}");
    }

    #[test]
    fn corrupt_chunk_is_skipped_and_explained() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        write_log(&path, 100, 16 * 1024);
        let mut b = std::fs::read(&path).unwrap();
        let mid = b.len() / 2;
        b[mid] ^= 0xff;
        std::fs::write(&path, &b).unwrap();
        let (_, stats) = read_log(&path).unwrap();
        assert!(stats.chunks_bad + stats.messages_bad >= 1, "{stats:?}");
        assert!(stats.frames < 100 && stats.frames > 50, "{stats:?}");
        assert!(stats.problems.iter().any(|p| p.contains("byte")));
        // Not MCAP at all.
        std::fs::write(&path, b"hello world, not a log").unwrap();
        let e = LogReader::open(&path).unwrap_err().to_string();
        assert!(e.contains("not an MCAP file"), "{e}");
    }
}
