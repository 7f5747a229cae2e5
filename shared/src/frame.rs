//! The frame contract between rt-control and processing: what travels over
//! iceoryx2 shared memory, under which service names, with which QoS.
//!
//! A scanner frame is one laser-line profile: a slice of [`ScanPoint`]s
//! (coordinates in the scanner frame, `f32`, metres) with a [`FrameHeader`]
//! as the iceoryx2 user header (frame id, device and host exposure time,
//! the interpolated `tracker_from_marker` with its quality, the resulting
//! `world_from_scanner` in `f64`, flags, point count). Everything is
//! `repr(C)`, pointer-free and fixed-size, so it can live in shared memory
//! and be read by any process; with the `ipc` feature the types implement
//! iceoryx2's `ZeroCopySend`.
//!
//! Only frames whose header passes [`FrameHeader::fusable`] may be fused:
//! a frame whose pose was extrapolated, lost or whose clock mapping was not
//! settled is delivered (and recorded) but never fused.
//!
//! ```
//! use mobiscan_shared::frame::{FrameHeader, ScanPoint, flags, MAX_POINTS};
//! assert_eq!(size_of::<ScanPoint>(), 16);
//! let mut h = FrameHeader::default();
//! h.point_count = 3;
//! h.flags = flags::INTERPOLATED;
//! assert!(h.fusable());
//! h.flags |= flags::POSE_LOST;
//! assert!(!h.fusable());
//! assert!(MAX_POINTS >= 4000);
//! ```

use crate::pose::Pose3;
#[cfg(feature = "ipc")]
use iceoryx2::prelude::ZeroCopySend;

/// Largest number of points in one frame (one profile).
pub const MAX_POINTS: usize = 4096;

/// Frame flags ([`FrameHeader::flags`]).
pub mod flags {
    /// The pose was interpolated between two tracker samples that bracket
    /// the exposure midpoint within the allowed gap.
    pub const INTERPOLATED: u32 = 1 << 0;
    /// No later tracker sample arrived in time: the pose was extrapolated
    /// (bounded). Never fused.
    pub const EXTRAPOLATED: u32 = 1 << 1;
    /// No usable tracker pose near the exposure (line of sight lost, gap
    /// too long). Never fused.
    pub const POSE_LOST: u32 = 1 << 2;
    /// The scanner or tracker clock mapping was not settled (start-up or
    /// after a clock jump). Never fused.
    pub const CLOCK_UNSYNCED: u32 = 1 << 3;
    /// Frames were missing (sequence gap) before this one.
    pub const SEQ_GAP: u32 = 1 << 4;
    /// The profile datagram carried more points than fit ([`super::MAX_POINTS`]).
    pub const TRUNCATED: u32 = 1 << 5;
    /// [`super::FrameHeader::base_from_scanner`] holds the arm's forward
    /// kinematics at the exposure midpoint (measured joints of the control
    /// cycles that bracket it): a second pose source beside the tracker.
    pub const ARM_POSE: u32 = 1 << 6;
    /// Flags that forbid fusing.
    pub const NOT_FUSABLE: u32 = EXTRAPOLATED | POSE_LOST | CLOCK_UNSYNCED;
}

/// Per-point flags ([`ScanPoint::flags`]).
pub mod point_flags {
    /// The scanner marked the return as weak (low intensity).
    pub const WEAK: u16 = 1 << 0;
    /// The scanner marked the return as saturated.
    pub const SATURATED: u16 = 1 << 1;
}

/// One scanner point, in the scanner frame (x along the laser line, z along
/// the optical axis, y = 0 for a line scanner), metres. 16 bytes, no
/// padding (`repr(C)` with naturally aligned fields, checked at compile time).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct ScanPoint {
    /// Point in the scanner frame, m.
    pub point_in_scanner: [f32; 3],
    /// Return intensity (0..=65535).
    pub intensity: u16,
    /// [`point_flags`].
    pub flags: u16,
}

const _: () = assert!(size_of::<ScanPoint>() == 16);

/// The per-frame header, carried as the iceoryx2 user header.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct FrameHeader {
    /// Frame id, consecutive per rt-control run (gaps mean frames were not
    /// published at all).
    pub frame_id: u64,
    /// The scanner's own sequence number of the profile.
    pub scanner_seq: u32,
    /// [`flags`].
    pub flags: u32,
    /// Exposure midpoint on the scanner's device clock, ns.
    pub device_time_ns: u64,
    /// Exposure midpoint mapped to the host clock (`CLOCK_MONOTONIC`), ns.
    pub host_time_ns: u64,
    /// When rt-control received the datagram (host clock), ns.
    pub received_ns: u64,
    /// When rt-control published the frame (host clock), ns.
    pub published_ns: u64,
    /// Exposure duration, ns.
    pub exposure_ns: u32,
    /// Points in the slice.
    pub point_count: u32,
    /// Interpolated (or extrapolated) `tracker_from_marker` at the exposure midpoint.
    pub tracker_from_marker: Pose3,
    /// `world_from_tracker · tracker_from_marker · marker_from_scanner`.
    pub world_from_scanner: Pose3,
    /// `base_from_arm · base_from_flange(q) · flange_from_scanner` from the
    /// measured joints at the exposure midpoint, when [`flags::ARM_POSE`]
    /// is set. While the base stands still, `world_from_scanner ·
    /// base_from_scanner⁻¹` is the same for every frame of a station: a
    /// frame whose tracker pose was mis-measured breaks that agreement
    /// (processing's pose check), wherever on the part it is.
    pub base_from_scanner: Pose3,
    /// Pose quality 0..=1 (tracker quality of the bracketing samples,
    /// reduced with the gap between them; 0 when lost).
    pub pose_quality: f32,
    /// Time between the bracketing tracker samples, µs (0 if none).
    pub pose_gap_us: u32,
    /// Mission step index the frame was taken in (the station/sweep it
    /// belongs to; processing splits frames per station on it).
    /// [`NO_STEP`] outside any mission step.
    pub step: u32,
    /// Reserved (0): keeps the header a multiple of 8 bytes.
    pub reserved: u32,
}

/// [`FrameHeader::step`] of a frame taken outside any mission step.
pub const NO_STEP: u32 = u32::MAX;

impl FrameHeader {
    /// Whether the frame may be fused: interpolated pose, settled clocks,
    /// valid poses, a sane point count.
    pub fn fusable(&self) -> bool {
        self.flags & flags::INTERPOLATED != 0
            && self.flags & flags::NOT_FUSABLE == 0
            && self.world_from_scanner.is_valid()
            && self.point_count as usize <= MAX_POINTS
    }
}

/// Robot state snapshot (published at a low rate by rt-control).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct RobotState {
    /// Host time, ns.
    pub host_time_ns: u64,
    /// Control cycle index.
    pub cycle: u64,
    /// `world_from_base` from odometry: x, y (m), theta (rad).
    pub world_from_base: [f64; 3],
    /// Measured arm joints, rad (NaN when unknown).
    pub arm_joints: [f64; 6],
    /// Controller phase code (0 bring-up, 1 enabling, 2 running, 3 done, 4 stopping, 5 stopped).
    pub phase: u32,
    /// Mission steps completed.
    pub steps_done: u32,
}

/// Mission event kinds ([`MissionEvent::kind`]).
pub mod event_kind {
    /// A mission step started (`value` = step index).
    pub const STEP_STARTED: u32 = 1;
    /// A mission step finished (`value` = step index): a station boundary.
    pub const STEP_DONE: u32 = 2;
    /// The whole mission finished.
    pub const MISSION_COMPLETE: u32 = 3;
    /// A fault latched (`value` = fault code).
    pub const FAULT: u32 = 4;
    /// A controlled stop finished.
    pub const STOPPED: u32 = 5;
}

/// A mission event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct MissionEvent {
    /// Host time, ns.
    pub host_time_ns: u64,
    /// [`event_kind`].
    pub kind: u32,
    /// Kind-specific value.
    pub value: u32,
}

/// Beams in a [`LidarScanMsg`].
pub const LIDAR_BEAMS: usize = crate::lidar::MAX_BEAMS;

/// A 2D LiDAR scan as published over shared memory.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct LidarScanMsg {
    /// The cycle time at which rt-control read the scan, ns (the clock of
    /// [`RobotState::host_time_ns`]: the host's monotonic clock, the
    /// simulated one in lockstep).
    pub host_time_ns: u64,
    /// Sender stamp, ns.
    pub stamp_ns: u64,
    /// Sender sequence.
    pub seq: u32,
    /// Beams in use.
    pub count: u32,
    /// First beam angle, rad.
    pub angle_min: f32,
    /// Angle increment, rad.
    pub angle_increment: f32,
    /// Max range, m.
    pub range_max: f32,
    /// Padding (0).
    pub reserved: u32,
    /// Ranges, mm (0 = no return).
    pub ranges_mm: [u16; LIDAR_BEAMS],
}

impl Default for LidarScanMsg {
    fn default() -> Self {
        Self {
            host_time_ns: 0,
            stamp_ns: 0,
            seq: 0,
            count: 0,
            angle_min: 0.0,
            angle_increment: 0.0,
            range_max: 0.0,
            reserved: 0,
            ranges_mm: [0; LIDAR_BEAMS],
        }
    }
}

/// iceoryx2 service names and QoS, identical for both processes.
pub mod service {
    /// Scanner frames: `[ScanPoint]` slice + `FrameHeader` user header.
    pub const FRAMES: &str = "mobiscan/scanner/frames";
    /// LiDAR scans: `LidarScanMsg`.
    pub const LIDAR: &str = "mobiscan/lidar/scans";
    /// Robot state: `RobotState`.
    pub const ROBOT_STATE: &str = "mobiscan/robot/state";
    /// Mission events: `MissionEvent`.
    pub const MISSION_EVENTS: &str = "mobiscan/mission/events";

    /// Frames: subscriber queue depth (frames): 1.7 s at 300 Hz, so a
    /// subscriber that stalls for a second (a VM stall, a swap-in) loses
    /// nothing. The publisher's pool grows with it; see
    /// `ipc::frames_pool_bytes` for what it costs.
    pub const FRAMES_SUBSCRIBER_BUFFER: usize = 512;
    /// Frames: samples a subscriber may hold at once (the pipeline's stages).
    pub const FRAMES_MAX_BORROWED: usize = 32;
    /// Frames: samples the publisher may have loaned at once (frames
    /// waiting for their bracketing tracker sample).
    pub const FRAMES_MAX_LOANED: usize = 16;
    /// Frames: history for late joiners (none: a restarted processing
    /// continues from live frames).
    pub const FRAMES_HISTORY: usize = 0;
    /// Most subscribers of any service (processing + a recorder/tool).
    pub const MAX_SUBSCRIBERS: usize = 4;
    /// Most subscribers of the frames service: processing, a tool
    /// (`rt-control listen`), and a `kill -9`ed processing until its port
    /// is cleaned. Each costs the publisher a pool share of
    /// `FRAMES_SUBSCRIBER_BUFFER + FRAMES_MAX_BORROWED` frames.
    pub const FRAMES_MAX_SUBSCRIBERS: usize = 3;
    /// Most publishers of any service.
    pub const MAX_PUBLISHERS: usize = 2;
    /// Most nodes per service.
    pub const MAX_NODES: usize = 16;
    /// Small services (state, events, LiDAR): subscriber queue depth.
    pub const SMALL_SUBSCRIBER_BUFFER: usize = 64;
    /// Whether a full subscriber queue overwrites its oldest sample. It
    /// does not: the publisher discards the new sample for that subscriber
    /// and counts it as dropped, so nothing is lost silently.
    pub const SAFE_OVERFLOW: bool = false;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_stable() {
        assert_eq!(size_of::<Pose3>(), 56);
        assert_eq!(size_of::<FrameHeader>(), 240);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(size_of::<MissionEvent>(), 16);
        let h = FrameHeader {
            flags: flags::INTERPOLATED | flags::SEQ_GAP,
            ..FrameHeader::default()
        };
        assert!(h.fusable());
        for f in [flags::EXTRAPOLATED, flags::POSE_LOST, flags::CLOCK_UNSYNCED] {
            let h = FrameHeader {
                flags: flags::INTERPOLATED | f,
                ..FrameHeader::default()
            };
            assert!(!h.fusable());
        }
        assert!(!FrameHeader::default().fusable());
    }
}
