//! The log writer: chunked MCAP with CRCs, the chunk in progress closed
//! every flush so a crash loses at most that chunk; the file is created
//! with [`LOG_MODE`] (no access for other users).

use super::cdr::{
    EVENT_MSG, FRAME_HEADER_MSG, ROBOT_STATE_MSG, encode_event, encode_frame_header, encode_lidar,
    encode_points, encode_pose_stamped, encode_robot_state, laser_scan_msg, point_cloud2_msg,
    pose_stamped_msg,
};
use super::topics;
use crate::frame::{FrameHeader, LidarScanMsg, MissionEvent, RobotState, ScanPoint};
use crate::pose::Pose3;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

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

pub(super) fn open_log_file(path: &Path) -> std::io::Result<File> {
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
