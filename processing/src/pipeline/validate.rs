//! Frame validation: which frames may be fused, and the bookkeeping of
//! frame ids (sequence gaps, out-of-order and duplicate frames).
//!
//! A frame is fused only when its header passes [`FrameHeader::fusable`]
//! (an interpolated pose, settled clocks, a valid `world_from_scanner`),
//! its point count matches the slice it came with, and its frame id has not
//! been seen before. Out-of-order frames carry their own pose, so they are
//! fused (and counted); duplicates would be counted twice, so they are not.
//!
//! ```
//! use mobiscan_processing::pipeline::validate::{Validator, Verdict, Rejection};
//! use mobiscan_shared::frame::{FrameHeader, flags};
//! let mut v = Validator::new(1024);
//! let h = FrameHeader { frame_id: 7, flags: flags::INTERPOLATED, ..FrameHeader::default() };
//! assert_eq!(v.check(&h, 0), Verdict::Fuse { out_of_order: false, missing_before: 0 });
//! assert_eq!(v.check(&h, 0), Verdict::Reject(Rejection::Duplicate));
//! let lost = FrameHeader { frame_id: 8, flags: flags::POSE_LOST, ..FrameHeader::default() };
//! assert_eq!(v.check(&lost, 0), Verdict::Reject(Rejection::PoseLost));
//! ```

use std::sync::atomic::Ordering;
use std::time::Instant;

use crossbeam::channel::{Receiver, Sender};
use mobiscan_shared::frame::{FrameHeader, MAX_POINTS, NO_STEP, flags};

use super::stats::PipelineStats;
use super::tap::WorldTap;
use super::{FrameData, Validated, elapsed_ns};

/// Why a frame is not fused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// No tracker pose near the exposure (`POSE_LOST`).
    PoseLost,
    /// The pose was extrapolated (`EXTRAPOLATED`).
    Extrapolated,
    /// Device clocks not settled (`CLOCK_UNSYNCED`).
    ClockUnsynced,
    /// Not flagged `INTERPOLATED` (no bracketing samples claimed).
    NotInterpolated,
    /// `world_from_scanner` or the quality figure is not finite / not a rotation.
    InvalidPose,
    /// `point_count` exceeds [`MAX_POINTS`] or differs from the slice length.
    BadPointCount,
    /// This frame id was already seen.
    Duplicate,
    /// The frame id lies further behind the newest than the duplicate
    /// window reaches, yet is not far enough to be a restart: it cannot be
    /// told from a duplicate.
    Stale,
}

impl Rejection {
    /// All variants, in reporting order.
    pub const ALL: [Self; 8] = [
        Self::PoseLost,
        Self::Extrapolated,
        Self::ClockUnsynced,
        Self::NotInterpolated,
        Self::InvalidPose,
        Self::BadPointCount,
        Self::Duplicate,
        Self::Stale,
    ];

    /// Stable name used in the JSON summary.
    pub fn name(self) -> &'static str {
        match self {
            Self::PoseLost => "pose_lost",
            Self::Extrapolated => "extrapolated",
            Self::ClockUnsynced => "clock_unsynced",
            Self::NotInterpolated => "not_interpolated",
            Self::InvalidPose => "invalid_pose",
            Self::BadPointCount => "bad_point_count",
            Self::Duplicate => "duplicate",
            Self::Stale => "stale",
        }
    }

    /// Index into [`Rejection::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// The validator's decision on one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Fuse it.
    Fuse {
        /// The id is below the newest seen (arrived late).
        out_of_order: bool,
        /// Frame ids skipped between the newest seen and this one.
        missing_before: u64,
    },
    /// Do not fuse it.
    Reject(Rejection),
}

/// Stateful frame validator (one per stream, fixed memory).
#[derive(Debug, Clone)]
pub struct Validator {
    /// Bit `id % window` set when `id` (within the window below `newest`) was seen.
    seen: Vec<u64>,
    window: u64,
    newest: Option<u64>,
    restarts: u64,
}

impl Validator {
    /// A validator remembering the last `window` frame ids (rounded up to
    /// a multiple of 64, at least 64).
    pub fn new(window: usize) -> Self {
        let words = window.div_ceil(64).max(1);
        Self {
            seen: vec![0; words],
            window: words as u64 * 64,
            newest: None,
            restarts: 0,
        }
    }

    /// How often the id stream restarted (an id far below the window: a
    /// restarted rt-control numbers from 0 again).
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    fn bit(&self, id: u64) -> (usize, u64) {
        let slot = id % self.window;
        ((slot / 64) as usize, 1u64 << (slot % 64))
    }

    /// Checks a frame header whose slice holds `slice_len` points
    /// (`0` = trust the header, for callers without a slice).
    pub fn check(&mut self, header: &FrameHeader, slice_len: usize) -> Verdict {
        // Pose and size checks first: they do not touch the id bookkeeping,
        // so a corrupt header cannot poison the duplicate window.
        if header.flags & flags::POSE_LOST != 0 {
            return Verdict::Reject(Rejection::PoseLost);
        }
        if header.flags & flags::EXTRAPOLATED != 0 {
            return Verdict::Reject(Rejection::Extrapolated);
        }
        if header.flags & flags::CLOCK_UNSYNCED != 0 {
            return Verdict::Reject(Rejection::ClockUnsynced);
        }
        if header.flags & flags::INTERPOLATED == 0 {
            return Verdict::Reject(Rejection::NotInterpolated);
        }
        let quality_ok =
            header.pose_quality.is_finite() && (0.0..=1.0).contains(&header.pose_quality);
        if !header.world_from_scanner.is_valid() || !quality_ok {
            return Verdict::Reject(Rejection::InvalidPose);
        }
        let count = header.point_count as usize;
        if count > MAX_POINTS || (slice_len != 0 && count != slice_len) {
            return Verdict::Reject(Rejection::BadPointCount);
        }
        // The header passed, so `fusable` must agree (one definition of
        // what may be fused, shared with rt-control).
        if !header.fusable() {
            return Verdict::Reject(Rejection::InvalidPose);
        }
        self.track_id(header.frame_id)
    }

    fn track_id(&mut self, id: u64) -> Verdict {
        let Some(newest) = self.newest else {
            self.start_at(id);
            return Verdict::Fuse {
                out_of_order: false,
                missing_before: 0,
            };
        };
        if id > newest {
            // Clear the slots the window slides over (ids newest+1..=id).
            let advance = id - newest;
            if advance >= self.window {
                self.seen.fill(0);
            } else {
                for skipped in newest + 1..=id {
                    let (w, b) = self.bit(skipped);
                    self.seen[w] &= !b;
                }
            }
            let (w, b) = self.bit(id);
            self.seen[w] |= b;
            self.newest = Some(id);
            return Verdict::Fuse {
                out_of_order: false,
                missing_before: advance - 1,
            };
        }
        let behind = newest - id;
        if behind >= 4 * self.window {
            // Far behind: the publisher restarted its numbering.
            self.restarts += 1;
            self.start_at(id);
            return Verdict::Fuse {
                out_of_order: false,
                missing_before: 0,
            };
        }
        if behind >= self.window {
            return Verdict::Reject(Rejection::Stale);
        }
        let (w, b) = self.bit(id);
        if self.seen[w] & b != 0 {
            return Verdict::Reject(Rejection::Duplicate);
        }
        self.seen[w] |= b;
        Verdict::Fuse {
            out_of_order: true,
            missing_before: 0,
        }
    }

    fn start_at(&mut self, id: u64) {
        self.seen.fill(0);
        let (w, b) = self.bit(id);
        self.seen[w] |= b;
        self.newest = Some(id);
    }
}

/// The validate stage: checks each frame's header and points, counts what
/// it sees, and numbers the frames it passes in the order they came
/// (`seq`), by which the accumulate stage later restores that order.
/// Runs until `input` closes or `output` does; returns how often the frame
/// ids restarted (a new rt-control run). A rejected frame whose pose is
/// still a valid transform goes to `tap` as its header alone (the live view
/// shows where the scanner is, and no line).
pub(super) fn run<F: FrameData>(
    input: Receiver<F>,
    output: &Sender<Validated<F>>,
    id_window: usize,
    stations: bool,
    tap: Option<&WorldTap>,
    stats: &PipelineStats,
) -> u64 {
    let mut validator = Validator::new(id_window);
    let mut seq = 0u64;
    for frame in input {
        let t = Instant::now();
        let h = *frame.header();
        stats.frames_in.fetch_add(1, Ordering::Relaxed);
        stats
            .points_received
            .fetch_add(frame.points().len() as u64, Ordering::Relaxed);
        if h.flags & flags::SEQ_GAP != 0 {
            stats.scanner_gaps.fetch_add(1, Ordering::Relaxed);
        }
        if h.flags & flags::TRUNCATED != 0 {
            stats.truncated.fetch_add(1, Ordering::Relaxed);
        }
        match validator.check(&h, frame.points().len()) {
            Verdict::Reject(why) => {
                stats.reject(why);
                stats.validate.done(elapsed_ns(t));
                if let Some(tap) = tap.filter(|_| h.world_from_scanner.is_valid()) {
                    tap.rejected(&h);
                }
                // `frame` drops here: a sample goes back at once.
            }
            Verdict::Fuse {
                out_of_order,
                missing_before,
            } => {
                stats.frames_valid.fetch_add(1, Ordering::Relaxed);
                if out_of_order {
                    stats.out_of_order.fetch_add(1, Ordering::Relaxed);
                }
                stats
                    .missing_ids
                    .fetch_add(missing_before, Ordering::Relaxed);
                let station = if stations { h.step } else { NO_STEP };
                stats.validate.done(elapsed_ns(t));
                if output
                    .send(Validated {
                        frame,
                        seq,
                        station,
                    })
                    .is_err()
                {
                    break;
                }
                seq += 1;
                stats.filter.note_depth(output.len());
            }
        }
    }
    validator.restarts()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mobiscan_shared::pose::Pose3;

    fn good(id: u64) -> FrameHeader {
        FrameHeader {
            frame_id: id,
            flags: flags::INTERPOLATED,
            point_count: 10,
            pose_quality: 1.0,
            ..FrameHeader::default()
        }
    }

    #[test]
    fn flags_and_counts() {
        let mut v = Validator::new(64);
        for (f, r) in [
            (flags::POSE_LOST, Rejection::PoseLost),
            (flags::EXTRAPOLATED, Rejection::Extrapolated),
            (flags::CLOCK_UNSYNCED, Rejection::ClockUnsynced),
        ] {
            let h = FrameHeader {
                flags: flags::INTERPOLATED | f,
                ..good(1)
            };
            assert_eq!(v.check(&h, 10), Verdict::Reject(r));
        }
        let h = FrameHeader {
            flags: 0,
            ..good(1)
        };
        assert_eq!(v.check(&h, 10), Verdict::Reject(Rejection::NotInterpolated));
        // SEQ_GAP and TRUNCATED are information, not a reason to drop.
        let h = FrameHeader {
            flags: flags::INTERPOLATED | flags::SEQ_GAP | flags::TRUNCATED,
            ..good(1)
        };
        assert!(matches!(v.check(&h, 10), Verdict::Fuse { .. }));
        assert_eq!(
            v.check(&good(2), 11),
            Verdict::Reject(Rejection::BadPointCount)
        );
        let h = FrameHeader {
            point_count: MAX_POINTS as u32 + 1,
            ..good(3)
        };
        assert_eq!(v.check(&h, 0), Verdict::Reject(Rejection::BadPointCount));
        let mut bad_pose = good(4);
        bad_pose.world_from_scanner = Pose3 {
            translation: [0.0, f64::INFINITY, 0.0],
            rotation: [0.0, 0.0, 0.0, 1.0],
        };
        assert_eq!(
            v.check(&bad_pose, 10),
            Verdict::Reject(Rejection::InvalidPose)
        );
        bad_pose.world_from_scanner = Pose3 {
            translation: [0.0; 3],
            rotation: [0.0, 0.0, 0.0, 2.0],
        };
        assert_eq!(
            v.check(&bad_pose, 10),
            Verdict::Reject(Rejection::InvalidPose)
        );
        let mut bad_quality = good(5);
        bad_quality.pose_quality = f32::NAN;
        assert_eq!(
            v.check(&bad_quality, 10),
            Verdict::Reject(Rejection::InvalidPose)
        );
        // None of the rejected ids were recorded: 4 is still new.
        assert!(matches!(v.check(&good(4), 10), Verdict::Fuse { .. }));
    }

    #[test]
    fn gaps_out_of_order_duplicates() {
        let mut v = Validator::new(128);
        assert_eq!(
            v.check(&good(10), 10),
            Verdict::Fuse {
                out_of_order: false,
                missing_before: 0
            }
        );
        assert_eq!(
            v.check(&good(14), 10),
            Verdict::Fuse {
                out_of_order: false,
                missing_before: 3
            }
        );
        assert_eq!(
            v.check(&good(12), 10),
            Verdict::Fuse {
                out_of_order: true,
                missing_before: 0
            }
        );
        assert_eq!(
            v.check(&good(12), 10),
            Verdict::Reject(Rejection::Duplicate)
        );
        assert_eq!(
            v.check(&good(14), 10),
            Verdict::Reject(Rejection::Duplicate)
        );
        assert_eq!(
            v.check(&good(10), 10),
            Verdict::Reject(Rejection::Duplicate)
        );
        // Slide the window well past 10..14: their slots are cleared as it
        // advances, and ids that old are stale rather than new.
        assert!(matches!(v.check(&good(200), 10), Verdict::Fuse { .. }));
        assert_eq!(v.check(&good(13), 10), Verdict::Reject(Rejection::Stale));
        // Within the window, a slot reused by a newer id does not make an
        // older unseen id look duplicate.
        assert!(matches!(
            v.check(&good(199), 10),
            Verdict::Fuse {
                out_of_order: true,
                ..
            }
        ));
        // A restart (ids from 0 again, far below).
        let mut v = Validator::new(64);
        assert!(matches!(v.check(&good(100_000), 10), Verdict::Fuse { .. }));
        assert!(matches!(
            v.check(&good(0), 10),
            Verdict::Fuse {
                out_of_order: false,
                ..
            }
        ));
        assert_eq!(v.restarts(), 1);
        assert_eq!(v.check(&good(0), 10), Verdict::Reject(Rejection::Duplicate));
    }

    #[test]
    fn window_jump_clears_everything() {
        let mut v = Validator::new(64);
        for id in 0..64 {
            assert!(matches!(v.check(&good(id), 10), Verdict::Fuse { .. }));
        }
        // Jump by more than the window: nothing of the old ids survives in
        // the bitmap, so the new neighbourhood starts clean.
        assert!(matches!(v.check(&good(1000), 10), Verdict::Fuse { .. }));
        assert!(matches!(
            v.check(&good(999), 10),
            Verdict::Fuse {
                out_of_order: true,
                ..
            }
        ));
        assert_eq!(
            v.check(&good(999), 10),
            Verdict::Reject(Rejection::Duplicate)
        );
    }
}
