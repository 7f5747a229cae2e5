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
//!
//! # Layout
//!
//! - `cdr`: the message encodings and schema texts.
//! - `writer`: [`LogWriter`].
//! - `reader`: [`LogReader`], [`read_log`].

mod cdr;
mod reader;
mod writer;

pub use cdr::{
    CdrError, FRAME_HEADER_MSG, decode_event, decode_frame_header, decode_lidar, decode_points,
    decode_pose_stamped, decode_robot_state,
};
pub use reader::{LogItem, LogReader, ReadLogError, ReadStats, RecordedFrame, read_log};
pub use writer::{LOG_MODE, LogWriter, LogWriterOptions, WriteLogError};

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

#[cfg(test)]
mod tests {
    use super::cdr::*;
    use super::reader::*;
    use super::writer::*;
    use crate::frame::{FrameHeader, LidarScanMsg, MissionEvent, RobotState, ScanPoint};
    use crate::pose::Pose3;
    use std::path::Path;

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
