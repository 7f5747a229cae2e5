//! Mobile-base kinematics: differential drive and mecanum, wheel odometry.
//!
//! Wheel speeds are in rad/s at the wheel, positive when the wheel rolls the
//! base forward (+x) on its own side; mounting inversions are the drive
//! layer's business. Twists are in the base frame (`vx` forward, `vy` left,
//! `wz` counter-clockwise).
//!
//! ```
//! use mobiscan_shared::mobile::{BaseKinematics, Pose2, Twist2};
//! let k = BaseKinematics::Differential { wheel_radius: 0.1, track_width: 0.5 };
//! let w = k.wheel_speeds(&Twist2 { vx: 0.5, vy: 0.0, wz: 0.0 });
//! assert_eq!(&w[..2], &[5.0, 5.0]);
//! let mut pose = Pose2::default();
//! pose.integrate(&k.twist(&w), 1.0);
//! assert!((pose.x - 0.5).abs() < 1e-12);
//! ```

/// Planar pose of the base in the world (`world_from_base`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose2 {
    /// m.
    pub x: f64,
    /// m.
    pub y: f64,
    /// rad, wrapped to (-π, π].
    pub theta: f64,
}

/// Planar velocity in the base frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Twist2 {
    /// Forward, m/s.
    pub vx: f64,
    /// Left, m/s (zero for a differential drive).
    pub vy: f64,
    /// Counter-clockwise, rad/s.
    pub wz: f64,
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let tau = core::f64::consts::TAU;
    let mut x = a % tau;
    if x > core::f64::consts::PI {
        x -= tau;
    } else if x <= -core::f64::consts::PI {
        x += tau;
    }
    x
}

impl Pose2 {
    /// Integrates a constant body twist over `dt` exactly (arc motion).
    pub fn integrate(&mut self, twist: &Twist2, dt: f64) {
        let dth = twist.wz * dt;
        let (dx, dy) = if dth.abs() < 1e-9 {
            (twist.vx * dt, twist.vy * dt)
        } else {
            let s = dth.sin() / twist.wz;
            let c = (1.0 - dth.cos()) / twist.wz;
            (s * twist.vx - c * twist.vy, c * twist.vx + s * twist.vy)
        };
        let (st, ct) = self.theta.sin_cos();
        self.x += ct * dx - st * dy;
        self.y += st * dx + ct * dy;
        self.theta = wrap_angle(self.theta + dth);
    }

    /// Transforms a point from the base frame into the world frame.
    pub fn world_from_base(&self, point_in_base: (f64, f64)) -> (f64, f64) {
        let (st, ct) = self.theta.sin_cos();
        (
            self.x + ct * point_in_base.0 - st * point_in_base.1,
            self.y + st * point_in_base.0 + ct * point_in_base.1,
        )
    }

    /// Transforms a world point into the base frame.
    pub fn base_from_world(&self, point_in_world: (f64, f64)) -> (f64, f64) {
        let (st, ct) = self.theta.sin_cos();
        let dx = point_in_world.0 - self.x;
        let dy = point_in_world.1 - self.y;
        (ct * dx + st * dy, -st * dx + ct * dy)
    }
}

/// Wheel roles, which index a wheel-speed array.
pub mod wheel {
    /// Differential: left side.
    pub const LEFT: usize = 0;
    /// Differential: right side.
    pub const RIGHT: usize = 1;
    /// Mecanum: front left.
    pub const FRONT_LEFT: usize = 0;
    /// Mecanum: front right.
    pub const FRONT_RIGHT: usize = 1;
    /// Mecanum: rear left.
    pub const REAR_LEFT: usize = 2;
    /// Mecanum: rear right.
    pub const REAR_RIGHT: usize = 3;
}

/// Base kinematic model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BaseKinematics {
    /// Two wheel groups (left, right), `track_width` between them.
    Differential {
        /// m.
        wheel_radius: f64,
        /// m.
        track_width: f64,
    },
    /// Four mecanum wheels with rollers at 45°, in X configuration.
    Mecanum {
        /// m.
        wheel_radius: f64,
        /// Half the wheelbase (front–rear), m.
        half_length: f64,
        /// Half the track (left–right), m.
        half_width: f64,
    },
}

impl BaseKinematics {
    /// Number of wheel roles (2 or 4).
    pub fn roles(&self) -> usize {
        match self {
            Self::Differential { .. } => 2,
            Self::Mecanum { .. } => 4,
        }
    }

    /// Whether the base can move sideways.
    pub fn holonomic(&self) -> bool {
        matches!(self, Self::Mecanum { .. })
    }

    /// Inverse kinematics: wheel speeds (rad/s) per role for a twist.
    /// Unused entries are zero. A differential drive ignores `vy`.
    pub fn wheel_speeds(&self, t: &Twist2) -> [f64; 4] {
        match *self {
            Self::Differential {
                wheel_radius: r,
                track_width: b,
            } => [
                (t.vx - t.wz * b / 2.0) / r,
                (t.vx + t.wz * b / 2.0) / r,
                0.0,
                0.0,
            ],
            Self::Mecanum {
                wheel_radius: r,
                half_length: lx,
                half_width: ly,
            } => {
                let k = lx + ly;
                [
                    (t.vx - t.vy - k * t.wz) / r,
                    (t.vx + t.vy + k * t.wz) / r,
                    (t.vx + t.vy - k * t.wz) / r,
                    (t.vx - t.vy + k * t.wz) / r,
                ]
            }
        }
    }

    /// Forward kinematics: the twist from wheel speeds per role (rad/s).
    pub fn twist(&self, w: &[f64; 4]) -> Twist2 {
        match *self {
            Self::Differential {
                wheel_radius: r,
                track_width: b,
            } => Twist2 {
                vx: r * (w[0] + w[1]) / 2.0,
                vy: 0.0,
                wz: r * (w[1] - w[0]) / b,
            },
            Self::Mecanum {
                wheel_radius: r,
                half_length: lx,
                half_width: ly,
            } => Twist2 {
                vx: r * (w[0] + w[1] + w[2] + w[3]) / 4.0,
                vy: r * (-w[0] + w[1] + w[2] - w[3]) / 4.0,
                wz: r * (-w[0] + w[1] - w[2] + w[3]) / (4.0 * (lx + ly)),
            },
        }
    }
}

/// Wheel odometry: integrates wheel angle increments into `world_from_base`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry {
    kinematics: BaseKinematics,
    pose: Pose2,
}

impl Odometry {
    /// Starts at `pose`.
    pub fn new(kinematics: BaseKinematics, pose: Pose2) -> Self {
        Self { kinematics, pose }
    }

    /// The current estimate.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// Replaces the estimate with an absolute fix (e.g. the base pose a
    /// tracker measured); later wheel increments add to it.
    pub fn set_pose(&mut self, pose: Pose2) {
        self.pose = pose;
    }

    /// Adds wheel angle increments (rad per role) measured over one step.
    pub fn update(&mut self, wheel_delta: &[f64; 4]) {
        // The increment twist over a unit "time" is the displacement.
        let d = self.kinematics.twist(wheel_delta);
        self.pose.integrate(&d, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn differential_turn_in_place() {
        let k = BaseKinematics::Differential {
            wheel_radius: 0.1,
            track_width: 0.5,
        };
        let w = k.wheel_speeds(&Twist2 {
            vx: 0.0,
            vy: 0.0,
            wz: 1.0,
        });
        assert!((w[0] + 2.5).abs() < 1e-12 && (w[1] - 2.5).abs() < 1e-12);
    }

    #[test]
    fn circle_closes() {
        let k = BaseKinematics::Differential {
            wheel_radius: 0.1,
            track_width: 0.5,
        };
        let mut odo = Odometry::new(k, Pose2::default());
        let w = k.wheel_speeds(&Twist2 {
            vx: 1.0,
            vy: 0.0,
            wz: 0.5,
        });
        let steps = 6000;
        let dt = core::f64::consts::TAU / 0.5 / f64::from(steps);
        for _ in 0..steps {
            odo.update(&[w[0] * dt, w[1] * dt, 0.0, 0.0]);
        }
        let p = odo.pose();
        assert!(p.x.abs() < 1e-6 && p.y.abs() < 1e-6, "{p:?}");
    }

    #[test]
    fn frames_round_trip() {
        let p = Pose2 {
            x: 1.0,
            y: 2.0,
            theta: 0.7,
        };
        let w = p.world_from_base((0.3, -0.4));
        let b = p.base_from_world(w);
        assert!((b.0 - 0.3).abs() < 1e-12 && (b.1 + 0.4).abs() < 1e-12);
    }

    proptest! {
        #[test]
        fn mecanum_round_trip(vx in -1.0f64..1.0, vy in -1.0f64..1.0, wz in -1.0f64..1.0) {
            let k = BaseKinematics::Mecanum { wheel_radius: 0.1, half_length: 0.3, half_width: 0.25 };
            let t = Twist2 { vx, vy, wz };
            let back = k.twist(&k.wheel_speeds(&t));
            prop_assert!((back.vx - vx).abs() < 1e-12 && (back.vy - vy).abs() < 1e-12 && (back.wz - wz).abs() < 1e-12);
        }

        #[test]
        fn differential_round_trip(vx in -1.0f64..1.0, wz in -1.0f64..1.0) {
            let k = BaseKinematics::Differential { wheel_radius: 0.15, track_width: 0.6 };
            let t = Twist2 { vx, vy: 0.0, wz };
            let back = k.twist(&k.wheel_speeds(&t));
            prop_assert!((back.vx - vx).abs() < 1e-12 && (back.wz - wz).abs() < 1e-12);
        }

        #[test]
        fn wrap_is_in_range(a in -100.0f64..100.0) {
            let w = wrap_angle(a);
            prop_assert!(w > -core::f64::consts::PI - 1e-12 && w <= core::f64::consts::PI + 1e-12);
            prop_assert!(((a - w) / core::f64::consts::TAU - ((a - w) / core::f64::consts::TAU).round()).abs() < 1e-9);
        }
    }
}
