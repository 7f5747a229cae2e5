//! The CDR (little-endian, ROS 2) encodings of the log's messages and
//! their `ros2msg` schema texts: one encoder and one decoder per message,
//! each the exact inverse of the other (round-trip tested in
//! [`super`]'s tests and fuzzed).

use crate::frame::{FrameHeader, LIDAR_BEAMS, LidarScanMsg, MissionEvent, RobotState, ScanPoint};
use crate::pose::Pose3;

pub(super) const SEP: &str =
    "================================================================================\n";

pub(super) const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
pub(super) const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";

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

pub(super) const EVENT_MSG: &str = "\
# mobiscan mission event (shared/src/frame.rs MissionEvent, event_kind)
uint64 host_time_ns
uint32 kind
uint32 value
";

pub(super) const ROBOT_STATE_MSG: &str = "\
# mobiscan robot state (shared/src/frame.rs RobotState)
uint64 host_time_ns
uint64 cycle
float64[3] world_from_base
float64[6] arm_joints
uint32 phase
uint32 steps_done
";

pub(super) fn point_cloud2_msg() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n{SEP}MSG: std_msgs/Header\n{HEADER_MSG}{SEP}MSG: builtin_interfaces/Time\n{TIME_MSG}{SEP}MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n"
    )
}

pub(super) fn pose_stamped_msg() -> String {
    format!(
        "std_msgs/Header header\nPose pose\n{SEP}MSG: std_msgs/Header\n{HEADER_MSG}{SEP}MSG: builtin_interfaces/Time\n{TIME_MSG}{SEP}MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n{SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n{SEP}MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
    )
}

pub(super) fn laser_scan_msg() -> String {
    format!(
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities\n{SEP}MSG: std_msgs/Header\n{HEADER_MSG}{SEP}MSG: builtin_interfaces/Time\n{TIME_MSG}"
    )
}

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
pub(super) fn encode_frame_header(buf: &mut Vec<u8>, h: &FrameHeader) {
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

pub(super) const POINT_FIELDS: [(&str, u32, u8); 5] = [
    ("x", 0, 7),
    ("y", 4, 7),
    ("z", 8, 7),
    ("intensity", 12, 4),
    ("flags", 14, 4),
];

pub(super) fn encode_points(buf: &mut Vec<u8>, stamp_ns: u64, points: &[ScanPoint]) {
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

pub(super) fn encode_pose_stamped(buf: &mut Vec<u8>, stamp_ns: u64, frame: &str, p: &Pose3) {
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

pub(super) fn encode_lidar(buf: &mut Vec<u8>, s: &LidarScanMsg) {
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

pub(super) fn encode_event(buf: &mut Vec<u8>, e: &MissionEvent) {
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

pub(super) fn encode_robot_state(buf: &mut Vec<u8>, s: &RobotState) {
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
