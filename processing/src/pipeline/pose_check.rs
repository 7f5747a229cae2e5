//! Tracker-against-arm pose check: does the tracker's pose of a frame agree
//! with the arm's joints?
//!
//! Every frame carries two poses of the scanner: the tracker's
//! `world_from_scanner` and, with [`flags::ARM_POSE`], the arm's forward
//! kinematics `base_from_scanner` at the same exposure. While the base
//! stands at a station, `world_from_base = world_from_scanner ·
//! base_from_scanner⁻¹` is one pose for every frame of the station. A frame
//! whose tracker pose was mis-measured (a tracker glitch, a clock step that
//! paired the exposure with the wrong instant) breaks that agreement. Unlike
//! the frame-to-map check ([`super::map_check`]) this needs no surface
//! measured before: it catches a mis-posed sweep that is the first to cover
//! its patch, which no map can.
//!
//! The station's `world_from_base` is the per-component median over its
//! frames so far (a robust estimate while fewer than half of them are
//! mis-posed); a frame's offset is how far the two poses put the two ends
//! of its laser line apart, the larger of the two (so a rotation counts as
//! much as it moves the surface). A frame whose offset exceeds
//! `max_offset_m` is rejected and counted.
//!
//! What bounds `max_offset_m` on a real robot: the arm's accuracy over one
//! station's reach (a calibrated arm: 0.1–0.3 mm), the base's compliance
//! under the arm's reaction forces, and the tracker's noise.
//!
//! ```
//! use mobiscan_processing::pipeline::pose_check::{ArmPose, PoseCheck, PoseCheckParams};
//! use nalgebra::{Isometry3, Vector3};
//! let world_from_base = Isometry3::translation(2.0, 1.0, 0.0);
//! let probes = [Vector3::new(-0.05, 0.0, 0.3), Vector3::new(0.05, 0.0, 0.3)];
//! let frame = |x: f64, tracker_error_m: f64| {
//!     let base_from_scanner = Isometry3::translation(x, 0.0, 1.0);
//!     ArmPose {
//!         world_from_scanner: Isometry3::translation(0.0, 0.0, tracker_error_m)
//!             * world_from_base
//!             * base_from_scanner,
//!         base_from_scanner,
//!         probes_in_scanner: probes,
//!     }
//! };
//! let mut check = PoseCheck::new(PoseCheckParams::default());
//! for i in 0..100 {
//!     check.observe(7, &frame(f64::from(i) * 1e-3, 0.0));
//! }
//! let mis_posed = frame(0.05, 0.003);
//! check.observe(7, &mis_posed);
//! let reference = check.reference().unwrap();
//! assert!((PoseCheck::offset_m(&reference, &mis_posed) - 0.003).abs() < 1e-9);
//! assert!(PoseCheck::offset_m(&reference, &frame(0.02, 0.0)) < 1e-9);
//! ```
//!
//! [`flags::ARM_POSE`]: mobiscan_shared::frame::flags::ARM_POSE

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// Settings (`pipeline.pose_check*` in the robot configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseCheckParams {
    /// Check frames at all.
    pub enabled: bool,
    /// A frame whose tracker and arm poses put its line this far apart is
    /// mis-posed, m.
    pub max_offset_m: f64,
    /// Frames of a station needed before its reference is trusted.
    pub min_frames: usize,
}

impl Default for PoseCheckParams {
    fn default() -> Self {
        Self {
            enabled: true,
            max_offset_m: 3e-4,
            min_frames: 20,
        }
    }
}

/// The two poses of one frame and where its line is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmPose {
    /// The tracker's pose of the scanner.
    pub world_from_scanner: Isometry3<f64>,
    /// The arm's forward kinematics at the same exposure.
    pub base_from_scanner: Isometry3<f64>,
    /// The two ends of the frame's laser line, in the scanner frame.
    pub probes_in_scanner: [Vector3<f64>; 2],
}

impl ArmPose {
    /// `world_from_base` as this frame's two poses imply it.
    pub fn world_from_base(&self) -> Isometry3<f64> {
        self.world_from_scanner * self.base_from_scanner.inverse()
    }
}

/// The check's state: the current station's evidence (cleared at a new
/// station, so it does not grow with the part).
#[derive(Debug)]
pub struct PoseCheck {
    params: PoseCheckParams,
    station: Option<u32>,
    /// The station's first implied rotation: the others are stored as
    /// rotation vectors relative to it (small, so a per-component median
    /// is meaningful).
    anchor: UnitQuaternion<f64>,
    /// Per frame: translation and rotation vector of `world_from_base`.
    evidence: Vec<[f64; 6]>,
    scratch: Vec<f64>,
}

impl PoseCheck {
    /// A check with these settings.
    pub fn new(params: PoseCheckParams) -> Self {
        Self {
            params,
            station: None,
            anchor: UnitQuaternion::identity(),
            evidence: Vec::with_capacity(1 << 14),
            scratch: Vec::with_capacity(1 << 14),
        }
    }

    /// The settings.
    pub fn params(&self) -> &PoseCheckParams {
        &self.params
    }

    /// Adds one frame of `station` to the evidence (a new station starts
    /// afresh).
    pub fn observe(&mut self, station: u32, pose: &ArmPose) {
        let world_from_base = pose.world_from_base();
        if self.station != Some(station) {
            self.station = Some(station);
            self.evidence.clear();
            self.anchor = world_from_base.rotation;
        }
        let t = world_from_base.translation.vector;
        let r = (self.anchor.inverse() * world_from_base.rotation).scaled_axis();
        self.evidence.push([t.x, t.y, t.z, r.x, r.y, r.z]);
    }

    /// Frames of the current station observed so far.
    pub fn observed(&self) -> usize {
        self.evidence.len()
    }

    /// The current station's `world_from_base`: the per-component median
    /// of the evidence, `None` with fewer than `min_frames` frames.
    pub fn reference(&mut self) -> Option<Isometry3<f64>> {
        if self.evidence.len() < self.params.min_frames.max(1) {
            return None;
        }
        let mut m = [0.0; 6];
        for (k, mk) in m.iter_mut().enumerate() {
            self.scratch.clear();
            self.scratch.extend(self.evidence.iter().map(|e| e[k]));
            let mid = self.scratch.len() / 2;
            let (_, v, _) = self.scratch.select_nth_unstable_by(mid, f64::total_cmp);
            *mk = *v;
        }
        Some(Isometry3::from_parts(
            Translation3::new(m[0], m[1], m[2]),
            self.anchor * UnitQuaternion::from_scaled_axis(Vector3::new(m[3], m[4], m[5])),
        ))
    }

    /// How far the tracker's pose and the arm's (on the reference base)
    /// put the ends of the frame's line apart, the larger of the two, m.
    pub fn offset_m(world_from_base: &Isometry3<f64>, pose: &ArmPose) -> f64 {
        let by_arm = world_from_base * pose.base_from_scanner;
        pose.probes_in_scanner
            .iter()
            .map(|p| {
                let p = Point3::from(*p);
                (pose.world_from_scanner * p - by_arm * p).norm()
            })
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(world_from_base: &Isometry3<f64>, i: usize, error: Isometry3<f64>) -> ArmPose {
        let a = i as f64 * 0.01;
        let base_from_scanner = Isometry3::new(
            Vector3::new(0.5 + a.sin() * 0.3, a.cos() * 0.2, 1.2),
            Vector3::new(0.2 * a.sin(), 1.4, 0.1 * a),
        );
        ArmPose {
            world_from_scanner: error * world_from_base * base_from_scanner,
            base_from_scanner,
            probes_in_scanner: [
                Vector3::new(-0.06, 0.0, 0.28),
                Vector3::new(0.06, 0.0, 0.33),
            ],
        }
    }

    #[test]
    fn a_mis_posed_stretch_stands_out_and_the_rest_agrees() {
        let world_from_base = Isometry3::new(Vector3::new(12.0, -3.0, 0.0), Vector3::z() * 2.5);
        let mut check = PoseCheck::new(PoseCheckParams::default());
        let glitch = Isometry3::translation(0.0015, 0.0, -0.001);
        let frames: Vec<ArmPose> = (0..600)
            .map(|i| {
                let e = if (200..330).contains(&i) {
                    glitch
                } else {
                    Isometry3::identity()
                };
                frame(&world_from_base, i, e)
            })
            .collect();
        for f in &frames {
            check.observe(4, f);
        }
        let reference = check.reference().unwrap();
        let moved = (reference.translation.vector - world_from_base.translation.vector).norm();
        assert!(moved < 1e-9, "{moved}");
        for (i, f) in frames.iter().enumerate() {
            let off = PoseCheck::offset_m(&reference, f);
            if (200..330).contains(&i) {
                assert!((off - 0.0015f64.hypot(0.001)).abs() < 1e-9, "{i}: {off}");
            } else {
                assert!(off < 1e-9, "{i}: {off}");
            }
        }
    }

    #[test]
    fn a_rotation_counts_by_how_far_it_moves_the_line() {
        let world_from_base = Isometry3::identity();
        let mut check = PoseCheck::new(PoseCheckParams::default());
        for i in 0..50 {
            check.observe(1, &frame(&world_from_base, i, Isometry3::identity()));
        }
        let reference = check.reference().unwrap();
        let good = frame(&world_from_base, 10, Isometry3::identity());
        // 2 mrad about the scanner's own optical axis at the line's end
        // (6 cm from the axis) moves it 0.12 mm.
        let twisted = ArmPose {
            world_from_scanner: good.world_from_scanner * Isometry3::rotation(Vector3::z() * 0.002),
            ..good
        };
        let off = PoseCheck::offset_m(&reference, &twisted);
        assert!((off - 0.06 * 0.002).abs() < 1e-6, "{off}");
    }

    #[test]
    fn too_few_frames_or_a_new_station_give_no_reference_yet() {
        let mut check = PoseCheck::new(PoseCheckParams::default());
        for i in 0..19 {
            check.observe(1, &frame(&Isometry3::identity(), i, Isometry3::identity()));
        }
        assert!(check.reference().is_none());
        check.observe(1, &frame(&Isometry3::identity(), 19, Isometry3::identity()));
        assert!(check.reference().is_some());
        check.observe(2, &frame(&Isometry3::identity(), 0, Isometry3::identity()));
        assert_eq!(check.observed(), 1);
        assert!(check.reference().is_none());
    }
}
