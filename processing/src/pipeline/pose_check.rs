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
//! mis-posed). A fixed latency between the tracker's stamps and the arm's
//! that neither clock map knows of shows as a displacement along the
//! scanner's velocity; it is fitted per station ([`Reference::lag_s`]) and
//! taken out. A frame's offset is how far the two poses put the two ends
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
//! for i in 0..100u64 {
//!     check.observe(7, i * 5_000_000, &frame(i as f64 * 1e-3, 0.0));
//! }
//! let mis_posed = frame(0.05, 0.003);
//! let k = check.observe(7, 100 * 5_000_000, &mis_posed);
//! let reference = check.reference().unwrap();
//! assert!((check.offset_m(&reference, k, &mis_posed) - 0.003).abs() < 1e-6);
//! assert!(check.offset_m(&reference, 20, &frame(0.02, 0.0)) < 1e-6);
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

/// One frame's evidence.
#[derive(Debug, Clone, Copy)]
struct Evidence {
    host_ns: u64,
    /// Translation and rotation vector (relative to the anchor) of the
    /// implied `world_from_base`.
    base: [f64; 6],
    /// The scanner's pose on the base by the arm.
    base_from_scanner: Isometry3<f64>,
}

/// A station's reference: where its base stands, and how far the tracker's
/// stamps lead the arm's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// The per-component median of the implied `world_from_base`, after
    /// the lag is taken out.
    pub world_from_base: Isometry3<f64>,
    /// The tracker's pose is the arm's of this much later, s (a fixed
    /// latency neither clock map knows of; fitted per station, so the
    /// configured latencies need not be exact for the check to hold).
    pub lag_s: f64,
}

/// Neighbouring frames further apart than this are not used for the
/// scanner's velocity, ns.
const VELOCITY_GAP_NS: u64 = 20_000_000;
/// The lag is fitted only when the scanner's velocity varies over the
/// station by at least this much (RMS), m/s.
const LAG_FIT_MIN_SPEED: f64 = 0.05;
/// The largest lag believed, s.
const MAX_LAG_S: f64 = 0.01;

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
    evidence: Vec<Evidence>,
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

    /// Adds one frame of `station`, exposed at `host_ns`, to the evidence
    /// (a new station starts afresh); returns its index for
    /// [`PoseCheck::offset_m`].
    pub fn observe(&mut self, station: u32, host_ns: u64, pose: &ArmPose) -> usize {
        let world_from_base = pose.world_from_base();
        if self.station != Some(station) {
            self.station = Some(station);
            self.evidence.clear();
            self.anchor = world_from_base.rotation;
        }
        let t = world_from_base.translation.vector;
        let r = (self.anchor.inverse() * world_from_base.rotation).scaled_axis();
        self.evidence.push(Evidence {
            host_ns,
            base: [t.x, t.y, t.z, r.x, r.y, r.z],
            base_from_scanner: pose.base_from_scanner,
        });
        self.evidence.len() - 1
    }

    /// Frames of the current station observed so far.
    pub fn observed(&self) -> usize {
        self.evidence.len()
    }

    /// The scanner's velocity on the base at evidence `k`, from its
    /// neighbours in time, m/s.
    fn velocity_in_base(&self, k: usize) -> Vector3<f64> {
        let e = &self.evidence;
        let near = |j: usize| {
            e.get(j)
                .filter(|n| n.host_ns.abs_diff(e[k].host_ns) <= VELOCITY_GAP_NS)
                .copied()
        };
        let before = k.checked_sub(1).and_then(near).unwrap_or(e[k]);
        let after = near(k + 1).unwrap_or(e[k]);
        if after.host_ns <= before.host_ns {
            return Vector3::zeros();
        }
        (after.base_from_scanner.translation.vector - before.base_from_scanner.translation.vector)
            / ((after.host_ns - before.host_ns) as f64 * 1e-9)
    }

    /// The arm's pose of evidence `k` carried `lag_s` forward in time,
    /// rotation included, along its neighbours (extrapolated past the
    /// last): a lag matters most while the arm turns the scanner.
    fn base_from_scanner_at(&self, k: usize, lag_s: f64) -> Option<Isometry3<f64>> {
        let e = &self.evidence;
        let here = e.get(k)?;
        let near = |j: usize| {
            e.get(j)
                .filter(|n| n.host_ns.abs_diff(here.host_ns) <= VELOCITY_GAP_NS)
        };
        let other = if lag_s >= 0.0 {
            near(k + 1).or_else(|| k.checked_sub(1).and_then(near))
        } else {
            k.checked_sub(1).and_then(near).or_else(|| near(k + 1))
        };
        let Some(other) = other.filter(|o| o.host_ns != here.host_ns) else {
            return Some(here.base_from_scanner);
        };
        let f = lag_s * 1e9 / (other.host_ns as f64 - here.host_ns as f64);
        let (a, b) = (&here.base_from_scanner, &other.base_from_scanner);
        let turn = (a.rotation.inverse() * b.rotation).scaled_axis() * f;
        Some(Isometry3::from_parts(
            Translation3::from(a.translation.vector.lerp(&b.translation.vector, f)),
            a.rotation * UnitQuaternion::from_scaled_axis(turn),
        ))
    }

    fn median(&mut self, value: impl Fn(usize, &Evidence) -> f64) -> f64 {
        self.scratch.clear();
        for (k, e) in self.evidence.iter().enumerate() {
            self.scratch.push(value(k, e));
        }
        let mid = self.scratch.len() / 2;
        let (_, v, _) = self.scratch.select_nth_unstable_by(mid, f64::total_cmp);
        *v
    }

    /// The current station's reference, `None` with fewer than
    /// `min_frames` frames. The lag is the least-squares slope of the
    /// implied base's displacement against the scanner's velocity (frames
    /// far off the median are left out of the first pass and frames more
    /// than `max_offset_m` off its fit out of the second, so a mis-posed
    /// stretch does not bend it).
    pub fn reference(&mut self) -> Option<Reference> {
        if self.evidence.len() < self.params.min_frames.max(1) {
            return None;
        }
        let rotation_median = |me: &mut Self| {
            let r = [3, 4, 5].map(|c| me.median(|_, e| e.base[c]));
            me.anchor * UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2]))
        };
        let rotation = rotation_median(self);
        let velocities: Vec<Vector3<f64>> = (0..self.evidence.len())
            .map(|k| rotation * self.velocity_in_base(k))
            .collect();
        // Y = c + v·lag over the station: the lag is the slope of the
        // implied base's displacement against the scanner's velocity. With
        // one speed and direction only it cannot be told from a base
        // offset, and it needs not be: the median absorbs it.
        let centre0 = [0, 1, 2].map(|c| self.median(|_, e| e.base[c]));
        let y: Vec<Vector3<f64>> = self
            .evidence
            .iter()
            .map(|e| {
                Vector3::new(
                    e.base[0] - centre0[0],
                    e.base[1] - centre0[1],
                    e.base[2] - centre0[2],
                )
            })
            .collect();
        let max_off = self.params.max_offset_m;
        let (mut lag_s, mut c) = (0.0, Vector3::zeros());
        for pass in 0..2 {
            let used = |k: usize| {
                if pass == 0 {
                    y[k].norm() <= 4.0 * max_off
                } else {
                    (y[k] - c - velocities[k] * lag_s).norm() <= max_off
                }
            };
            let (mut n, mut y_sum, mut v_sum) = (0.0, Vector3::zeros(), Vector3::zeros());
            for k in (0..y.len()).filter(|&k| used(k)) {
                n += 1.0;
                y_sum += y[k];
                v_sum += velocities[k];
            }
            if n < 2.0 {
                break;
            }
            let (y_mean, v_mean) = (y_sum / n, v_sum / n);
            let (mut cov, mut var) = (0.0, 0.0);
            for k in (0..y.len()).filter(|&k| used(k)) {
                let dv = velocities[k] - v_mean;
                cov += (y[k] - y_mean).dot(&dv);
                var += dv.dot(&dv);
            }
            lag_s = if var > n * LAG_FIT_MIN_SPEED * LAG_FIT_MIN_SPEED {
                (cov / var).clamp(-MAX_LAG_S, MAX_LAG_S)
            } else {
                0.0
            };
            c = y_mean - v_mean * lag_s;
        }
        let centre = [0, 1, 2].map(|i| self.median(|k, e| e.base[i] - velocities[k][i] * lag_s));
        Some(Reference {
            world_from_base: Isometry3::from_parts(
                Translation3::new(centre[0], centre[1], centre[2]),
                rotation,
            ),
            lag_s,
        })
    }

    /// How far the tracker's pose and the arm's (on the reference base, at
    /// the lag) put the ends of frame `k`'s line apart, the larger of the
    /// two, m.
    pub fn offset_m(&self, reference: &Reference, k: usize, pose: &ArmPose) -> f64 {
        let base_from_scanner = self
            .base_from_scanner_at(k, reference.lag_s)
            .unwrap_or(pose.base_from_scanner);
        let by_arm = reference.world_from_base * base_from_scanner;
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

    /// Frame `i` of sweeps at 200 Hz; the tracker reads the scanner's pose
    /// `lag_s` later than the arm's stamp, plus `error`.
    fn frame(
        world_from_base: &Isometry3<f64>,
        i: u64,
        lag_s: f64,
        error: Isometry3<f64>,
    ) -> (u64, ArmPose) {
        // Back and forth along x at up to 0.4 m/s (a period of 1.5 s),
        // drifting sideways, turning slowly.
        let base_from_scanner_at = |t: f64| {
            let w = std::f64::consts::TAU / 1.5;
            Isometry3::new(
                Vector3::new(0.5 + 0.4 / w * (w * t).sin(), 0.05 * t, 1.2),
                Vector3::new(0.05 * t, 1.4, 0.02 * t),
            )
        };
        let t = i as f64 * 0.005;
        let base_from_scanner = base_from_scanner_at(t);
        let tracker_sees = base_from_scanner_at(t + lag_s);
        (
            i * 5_000_000,
            ArmPose {
                world_from_scanner: error * world_from_base * tracker_sees,
                base_from_scanner,
                probes_in_scanner: [
                    Vector3::new(-0.06, 0.0, 0.28),
                    Vector3::new(0.06, 0.0, 0.33),
                ],
            },
        )
    }

    fn run(
        lag_s: f64,
        stretch: std::ops::Range<u64>,
        error: Isometry3<f64>,
    ) -> (Reference, Vec<f64>) {
        let world_from_base = Isometry3::new(Vector3::new(12.0, -3.0, 0.0), Vector3::z() * 2.5);
        let mut check = PoseCheck::new(PoseCheckParams::default());
        let frames: Vec<(usize, ArmPose)> = (0..600)
            .map(|i| {
                let e = if stretch.contains(&i) {
                    error
                } else {
                    Isometry3::identity()
                };
                let (t, f) = frame(&world_from_base, i, lag_s, e);
                (check.observe(4, t, &f), f)
            })
            .collect();
        let reference = check.reference().unwrap();
        let offsets = frames
            .iter()
            .map(|(k, f)| check.offset_m(&reference, *k, f))
            .collect();
        (reference, offsets)
    }

    #[test]
    fn a_mis_posed_stretch_stands_out_and_the_rest_agrees() {
        let glitch = Isometry3::translation(0.0015, 0.0, -0.001);
        let (reference, offsets) = run(0.0, 200..330, glitch);
        assert!(reference.lag_s.abs() < 1e-5, "{}", reference.lag_s);
        for (i, off) in offsets.iter().enumerate() {
            if (200..330).contains(&i) {
                assert!((off - 0.0015f64.hypot(0.001)).abs() < 2e-5, "{i}: {off}");
            } else {
                assert!(*off < 2e-5, "{i}: {off}");
            }
        }
    }

    /// The tracker's stamps 3 ms behind the arm's (up to 1.2 mm along the
    /// sweeps at 0.4 m/s): fitted and taken out, so the good frames agree
    /// and a 1 mm stretch still stands out.
    #[test]
    fn a_fixed_lag_is_fitted_and_taken_out() {
        let (reference, offsets) = run(0.003, 400..480, Isometry3::translation(0.0, 0.0, 0.001));
        assert!(
            (reference.lag_s - 0.003).abs() < 1e-4,
            "{}",
            reference.lag_s
        );
        for (i, off) in offsets.iter().enumerate() {
            if (400..480).contains(&i) {
                assert!(*off > 8e-4, "{i}: {off}");
            } else if i > 0 && i < 599 {
                assert!(*off < 5e-5, "{i}: {off}");
            }
        }
    }

    #[test]
    fn a_rotation_counts_by_how_far_it_moves_the_line() {
        let world_from_base = Isometry3::identity();
        let mut check = PoseCheck::new(PoseCheckParams::default());
        for i in 0..50 {
            let (t, f) = frame(&world_from_base, i, 0.0, Isometry3::identity());
            check.observe(1, t, &f);
        }
        let reference = check.reference().unwrap();
        let (_, good) = frame(&world_from_base, 10, 0.0, Isometry3::identity());
        // 2 mrad about the scanner's own optical axis at the line's end
        // (6 cm from the axis) moves it 0.12 mm.
        let twisted = ArmPose {
            world_from_scanner: good.world_from_scanner * Isometry3::rotation(Vector3::z() * 0.002),
            ..good
        };
        let off = check.offset_m(&reference, 10, &twisted);
        assert!((off - 0.06 * 0.002).abs() < 2e-6, "{off}");
    }

    #[test]
    fn too_few_frames_or_a_new_station_give_no_reference_yet() {
        let mut check = PoseCheck::new(PoseCheckParams::default());
        let f = |i| frame(&Isometry3::identity(), i, 0.0, Isometry3::identity());
        for i in 0..19 {
            let (t, p) = f(i);
            check.observe(1, t, &p);
        }
        assert!(check.reference().is_none());
        let (t, p) = f(19);
        check.observe(1, t, &p);
        assert!(check.reference().is_some());
        let (t, p) = f(0);
        assert_eq!(check.observe(2, t, &p), 0);
        assert_eq!(check.observed(), 1);
        assert!(check.reference().is_none());
    }
}
