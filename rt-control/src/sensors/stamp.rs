//! Stamping a scanner frame with the tracker pose at its exposure
//! midpoint: pure logic on a [`PoseHistory`] and an injected "now", so it is
//! tested without threads or clocks.
//!
//! - Both bracketing samples present, visible, of one settled clock epoch,
//!   at most `max_gap` apart: translation lerp + rotation slerp
//!   (`try_slerp`) → `INTERPOLATED` (fusable).
//! - No later sample yet and the frame is younger than `max_wait`:
//!   [`Stamp::Wait`] (the caller holds the loaned sample and retries).
//! - No later sample after `max_wait`: extrapolated from the last two
//!   samples if the last one is at most `max_extrapolation` older than the
//!   exposure → `EXTRAPOLATED` (never fused), else `POSE_LOST`.
//! - A gap longer than `max_gap`, an invisible marker, opposite rotations,
//!   nothing before the exposure: `POSE_LOST`.
//! - An unsettled or jumped tracker clock adds `CLOCK_UNSYNCED`.
//!
//! ```
//! use mobiscan_rt_control::sensors::history::{PoseHistory, TrackerSample};
//! use mobiscan_rt_control::sensors::stamp::{stamp, Stamp, StampConfig};
//! use mobiscan_shared::frame::flags;
//! use mobiscan_shared::pose::Pose3;
//! let h = PoseHistory::new(64);
//! let cfg = StampConfig { max_gap_ns: 5_000_000, max_wait_ns: 40_000_000, max_extrapolation_ns: 5_000_000 };
//! for i in 0..3u64 {
//!     let p = Pose3 { translation: [i as f64, 0.0, 0.0], rotation: [0.0, 0.0, 0.0, 1.0] };
//!     h.push(&TrackerSample { host_ns: i * 1_000_000, tracker_from_marker: p, ..TrackerSample::default() });
//! }
//! let Stamp::Ready(s) = stamp(&h, 1_250_000, 3_000_000, &cfg) else { panic!() };
//! assert_eq!(s.flags, flags::INTERPOLATED);
//! assert!((s.tracker_from_marker.translation[0] - 1.25).abs() < 1e-12);
//! // After the newest sample: wait first, then extrapolate.
//! assert_eq!(stamp(&h, 2_500_000, 3_000_000, &cfg), Stamp::Wait);
//! let Stamp::Ready(s) = stamp(&h, 2_500_000, 50_000_000, &cfg) else { panic!() };
//! assert_eq!(s.flags, flags::EXTRAPOLATED);
//! ```

use super::history::{ArmHistory, PoseHistory, TrackerSample};
use mobiscan_shared::frame::flags;
use mobiscan_shared::pose::{Pose3, interpolate};

/// Limits (from `sensors.scanner` in the config).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampConfig {
    /// Bracketing samples further apart than this: pose lost, ns.
    pub max_gap_ns: u64,
    /// A frame waits at most this long for its later sample, ns.
    pub max_wait_ns: u64,
    /// Extrapolation at most this far past the newest sample, ns.
    pub max_extrapolation_ns: u64,
}

/// The pose part of a stamped frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped {
    /// `tracker_from_marker` at the exposure (the nearest sample when lost).
    pub tracker_from_marker: Pose3,
    /// Frame flags (pose and clock part).
    pub flags: u32,
    /// Quality 0..=1 (0 when lost).
    pub quality: f32,
    /// Time between the bracketing samples, µs (0 if none).
    pub gap_us: u32,
}

/// The outcome for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stamp {
    /// Decided.
    Ready(Stamped),
    /// The later sample may still arrive: hold the frame.
    Wait,
}

fn lost(near: Option<&TrackerSample>, extra: u32) -> Stamp {
    Stamp::Ready(Stamped {
        tracker_from_marker: near.map_or(Pose3::IDENTITY, |s| s.tracker_from_marker),
        flags: flags::POSE_LOST | extra,
        quality: 0.0,
        gap_us: 0,
    })
}

fn unsynced(a: &TrackerSample, b: &TrackerSample) -> u32 {
    if a.settled && b.settled && a.epoch == b.epoch {
        0
    } else {
        flags::CLOCK_UNSYNCED
    }
}

/// The arm's `base_from_scanner` at host time `t`, interpolated between
/// the two control cycles around it when they are at most `max_gap_ns`
/// apart; `None` otherwise (no arm state, a link gap, or no later cycle
/// yet).
pub fn arm_pose(h: &ArmHistory, t: u64, max_gap_ns: u64) -> Option<Pose3> {
    let b = h.bracket(t);
    let (a, c) = (b.before?, b.after?);
    let gap = c.host_ns.saturating_sub(a.host_ns);
    if gap > max_gap_ns {
        return None;
    }
    let frac = if gap == 0 {
        0.0
    } else {
        (t - a.host_ns) as f64 / gap as f64
    };
    interpolate(&a.base_from_scanner, &c.base_from_scanner, frac)
}

/// Stamps a frame exposed at host time `t`, deciding at host time `now`.
pub fn stamp(h: &PoseHistory, t: u64, now: u64, cfg: &StampConfig) -> Stamp {
    let b = h.bracket(t);
    match (b.before, b.after) {
        (Some(a), Some(c)) => {
            let extra = unsynced(&a, &c);
            let gap = c.host_ns.saturating_sub(a.host_ns);
            if !(a.visible && c.visible) || gap > cfg.max_gap_ns {
                let near = if t - a.host_ns <= c.host_ns - t {
                    &a
                } else {
                    &c
                };
                return lost(Some(near), extra);
            }
            let frac = if gap == 0 {
                0.0
            } else {
                (t - a.host_ns) as f64 / gap as f64
            };
            match interpolate(&a.tracker_from_marker, &c.tracker_from_marker, frac) {
                Some(p) => Stamp::Ready(Stamped {
                    tracker_from_marker: p,
                    flags: flags::INTERPOLATED | extra,
                    // Worst of the two samples, reduced as the gap approaches the limit.
                    quality: a.quality.min(c.quality)
                        * (1.0 - 0.5 * gap as f32 / cfg.max_gap_ns.max(1) as f32),
                    gap_us: (gap / 1000).min(u64::from(u32::MAX)) as u32,
                }),
                None => lost(Some(&a), extra),
            }
        }
        (Some(a), None) => {
            if now < t.saturating_add(cfg.max_wait_ns) {
                return Stamp::Wait;
            }
            let Some(p) = b.before2 else {
                return lost(Some(&a), 0);
            };
            let extra = unsynced(&p, &a);
            let gap = a.host_ns.saturating_sub(p.host_ns);
            if t - a.host_ns > cfg.max_extrapolation_ns
                || !(a.visible && p.visible)
                || gap == 0
                || gap > cfg.max_gap_ns
            {
                return lost(Some(&a), extra);
            }
            let frac = (t - p.host_ns) as f64 / gap as f64;
            match interpolate(&p.tracker_from_marker, &a.tracker_from_marker, frac) {
                Some(pose) => Stamp::Ready(Stamped {
                    tracker_from_marker: pose,
                    flags: flags::EXTRAPOLATED | extra,
                    quality: 0.0,
                    gap_us: (gap / 1000).min(u64::from(u32::MAX)) as u32,
                }),
                None => lost(Some(&a), extra),
            }
        }
        (None, after) => lost(after.as_ref(), 0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    const CFG: StampConfig = StampConfig {
        max_gap_ns: 5_000_000,
        max_wait_ns: 40_000_000,
        max_extrapolation_ns: 5_000_000,
    };

    fn pose_at(t_ns: u64) -> Pose3 {
        // Constant linear and angular velocity.
        let s = t_ns as f64 * 1e-9;
        Pose3::from_isometry(&Isometry3::new(
            Vector3::new(0.5 * s, -0.2 * s, 1.0),
            Vector3::new(0.0, 0.0, 0.8 * s),
        ))
    }

    fn history(times: &[u64]) -> PoseHistory {
        let h = PoseHistory::new(256);
        for &t in times {
            h.push(&TrackerSample {
                host_ns: t,
                tracker_from_marker: pose_at(t),
                quality: 0.9,
                ..TrackerSample::default()
            });
        }
        h
    }

    fn ready(s: Stamp) -> Stamped {
        match s {
            Stamp::Ready(s) => s,
            Stamp::Wait => panic!("waiting"),
        }
    }

    #[test]
    fn interpolates_the_true_motion() {
        let times: Vec<u64> = (0..100).map(|i| 1_000_000_000 + i * 1_000_000).collect();
        let h = history(&times);
        for k in 0..50u64 {
            let t = 1_010_000_000 + k * 1_234_567;
            let s = ready(stamp(&h, t, t + 1_000_000, &CFG));
            assert_eq!(s.flags, flags::INTERPOLATED);
            let truth = pose_at(t).to_isometry();
            let got = s.tracker_from_marker.to_isometry();
            assert!((got.translation.vector - truth.translation.vector).norm() < 1e-12);
            assert!(got.rotation.angle_to(&truth.rotation) < 1e-9);
            assert_eq!(s.gap_us, 1000);
            assert!(s.quality > 0.7 && s.quality <= 0.9);
        }
    }

    #[test]
    fn gaps_waits_extrapolation_and_loss() {
        // Samples every ms to 1.010 s, then a 20 ms dropout, then more.
        let mut times: Vec<u64> = (0..=10).map(|i| 1_000_000_000 + i * 1_000_000).collect();
        times.extend((30..40).map(|i| 1_000_000_000 + i * 1_000_000));
        let h = history(&times);
        let t = 1_020_000_000;
        let s = ready(stamp(&h, t, t, &CFG));
        assert_eq!(s.flags, flags::POSE_LOST);
        assert_eq!(s.quality, 0.0);
        // Past the newest sample: wait until max_wait, then extrapolate
        // (close) or lose (far).
        let t = 1_041_000_000;
        assert_eq!(stamp(&h, t, t + 39_000_000, &CFG), Stamp::Wait);
        let s = ready(stamp(&h, t, t + 40_000_000, &CFG));
        assert_eq!(s.flags, flags::EXTRAPOLATED);
        let truth = pose_at(t).to_isometry();
        assert!(
            (s.tracker_from_marker.to_isometry().translation.vector - truth.translation.vector)
                .norm()
                < 1e-9
        );
        let t = 1_050_000_000;
        assert_eq!(
            ready(stamp(&h, t, t + 40_000_000, &CFG)).flags,
            flags::POSE_LOST
        );
        // Before the oldest sample.
        assert_eq!(ready(stamp(&h, 10, 20, &CFG)).flags, flags::POSE_LOST);
        // Empty history.
        let e = PoseHistory::new(8);
        assert_eq!(ready(stamp(&e, 10, 10, &CFG)).flags, flags::POSE_LOST);
    }

    #[test]
    fn invisible_and_unsynced_samples() {
        let h = PoseHistory::new(64);
        for i in 0..10u64 {
            h.push(&TrackerSample {
                host_ns: i * 1_000_000,
                tracker_from_marker: pose_at(i * 1_000_000),
                visible: i != 5,
                settled: i < 7,
                epoch: u32::from(i >= 8),
                ..TrackerSample::default()
            });
        }
        assert_eq!(ready(stamp(&h, 4_500_000, 0, &CFG)).flags, flags::POSE_LOST);
        assert_eq!(
            ready(stamp(&h, 3_500_000, 0, &CFG)).flags,
            flags::INTERPOLATED
        );
        assert_eq!(
            ready(stamp(&h, 6_500_000, 0, &CFG)).flags,
            flags::INTERPOLATED | flags::CLOCK_UNSYNCED
        );
        assert_eq!(
            ready(stamp(&h, 7_500_000, 0, &CFG)).flags,
            flags::INTERPOLATED | flags::CLOCK_UNSYNCED
        );
    }
}
