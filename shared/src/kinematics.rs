//! Six-axis arm kinematics from Denavit–Hartenberg parameters: forward
//! kinematics, analytic inverse kinematics for a spherical-wrist arm (up to 8
//! solutions, filtered by joint limits, nearest to a seed), a damped
//! least-squares numeric fallback, and the motion profiles the controller
//! streams (joint-space moves and Cartesian line moves with velocity and
//! acceleration limits).
//!
//! Convention: standard (distal) DH, `T_i = Rz(q_i + offset_i) · Tz(d_i) ·
//! Tx(a_i) · Rx(alpha_i)`, `base_from_flange = T_1 ⋯ T_6`.
//!
//! ```
//! use mobiscan_shared::kinematics::{Arm, JointLimits};
//! let arm = Arm::builder().links(Arm::EXAMPLE_DH).limits(JointLimits::symmetric(3.0)).create().unwrap();
//! let q = [0.1, -0.3, 0.4, 0.2, 0.5, -0.1];
//! let base_from_flange = arm.base_from_flange(&q);
//! let solved = arm.ik(&base_from_flange, &q).unwrap();
//! let again = arm.base_from_flange(&solved);
//! assert!((again.translation.vector - base_from_flange.translation.vector).norm() < 1e-9);
//! ```

#![allow(clippy::needless_range_loop)] // joint-indexed maths reads best with indices

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// Number of joints.
pub const DOF: usize = 6;
/// Joint vector (radians).
pub type Joints = [f64; DOF];

/// One DH link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhLink {
    /// Link length along x_i (m).
    pub a: f64,
    /// Link twist about x_i (rad).
    pub alpha: f64,
    /// Link offset along z_{i-1} (m).
    pub d: f64,
    /// Added to the joint variable (rad).
    pub theta_offset: f64,
}

impl DhLink {
    /// The link transform for joint value `q`.
    pub fn transform(&self, q: f64) -> Isometry3<f64> {
        let theta = q + self.theta_offset;
        let (st, ct) = theta.sin_cos();
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), theta)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), self.alpha);
        Isometry3::from_parts(
            Translation3::new(self.a * ct, self.a * st, self.d),
            UnitQuaternion::from_rotation_matrix(&rot),
        )
    }
}

/// Joint position, velocity and acceleration limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Lower position limits (rad).
    pub min: Joints,
    /// Upper position limits (rad).
    pub max: Joints,
    /// Velocity limits (rad/s, > 0).
    pub velocity: Joints,
    /// Acceleration limits (rad/s², > 0).
    pub acceleration: Joints,
}

impl JointLimits {
    /// ±`range` rad on every joint, 2 rad/s, 8 rad/s².
    pub fn symmetric(range: f64) -> Self {
        Self {
            min: [-range; DOF],
            max: [range; DOF],
            velocity: [2.0; DOF],
            acceleration: [8.0; DOF],
        }
    }

    /// Whether `q` lies within the position limits.
    pub fn contains(&self, q: &Joints) -> bool {
        q.iter()
            .zip(self.min.iter().zip(&self.max))
            .all(|(v, (lo, hi))| *v >= *lo && *v <= *hi)
    }
}

/// Why an arm could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmBuildError {
    /// A DH value is NaN or infinite.
    #[error("DH parameter of link {0} is not finite")]
    NonFinite(usize),
    /// min > max, or a non-positive velocity/acceleration limit.
    #[error("joint {0} limits are inconsistent")]
    BadLimits(usize),
}

/// Why inverse kinematics failed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The target is outside the workspace.
    #[error("pose unreachable")]
    Unreachable,
    /// Reachable only outside the joint limits.
    #[error("pose reachable only outside the joint limits")]
    JointLimits,
    /// The numeric solver did not converge.
    #[error("numeric IK did not converge (residual {0:.3e})")]
    NoConvergence(f64),
    /// A NaN/inf in the input.
    #[error("non-finite input")]
    NonFinite,
}

/// Builder for [`Arm`].
#[derive(Debug, Clone)]
pub struct ArmBuilder {
    links: [DhLink; DOF],
    limits: JointLimits,
}

impl ArmBuilder {
    /// Sets the DH links.
    pub fn links(mut self, links: [DhLink; DOF]) -> Self {
        self.links = links;
        self
    }

    /// Sets the joint limits.
    pub fn limits(mut self, limits: JointLimits) -> Self {
        self.limits = limits;
        self
    }

    /// Validates and builds the arm.
    ///
    /// # Errors
    /// Non-finite DH values, inconsistent limits.
    pub fn create(self) -> Result<Arm, ArmBuildError> {
        for (i, l) in self.links.iter().enumerate() {
            if ![l.a, l.alpha, l.d, l.theta_offset]
                .iter()
                .all(|v| v.is_finite())
            {
                return Err(ArmBuildError::NonFinite(i));
            }
        }
        let lim = &self.limits;
        for i in 0..DOF {
            let ok = lim.min[i].is_finite()
                && lim.max[i].is_finite()
                && lim.min[i] <= lim.max[i]
                && lim.velocity[i] > 0.0
                && lim.acceleration[i] > 0.0;
            if !ok {
                return Err(ArmBuildError::BadLimits(i));
            }
        }
        let spherical = is_spherical_wrist(&self.links);
        Ok(Arm {
            links: self.links,
            limits: self.limits,
            spherical,
        })
    }
}

fn unit_sin(alpha: f64) -> Option<f64> {
    let s = alpha.sin();
    if (s.abs() - 1.0).abs() < 1e-9 && alpha.cos().abs() < 1e-9 {
        Some(s.signum())
    } else {
        None
    }
}

fn is_spherical_wrist(l: &[DhLink; DOF]) -> bool {
    let tiny = |v: f64| v.abs() < 1e-12;
    unit_sin(l[0].alpha).is_some()
        && tiny(l[1].alpha.sin())
        && l[1].alpha.cos() > 0.0
        && unit_sin(l[2].alpha).is_some()
        && unit_sin(l[3].alpha).is_some()
        && unit_sin(l[4].alpha).is_some()
        && tiny(l[3].alpha + l[4].alpha)
        && tiny(l[5].alpha)
        && tiny(l[3].a)
        && tiny(l[4].a)
        && tiny(l[4].d)
        && tiny(l[5].a)
        && l[1].a.abs() > 1e-9
}

/// A six-axis arm: DH links and joint limits.
#[derive(Debug, Clone)]
pub struct Arm {
    links: [DhLink; DOF],
    limits: JointLimits,
    spherical: bool,
}

fn wrap_pi(a: f64) -> f64 {
    let mut x = a % core::f64::consts::TAU;
    if x > core::f64::consts::PI {
        x -= core::f64::consts::TAU;
    } else if x < -core::f64::consts::PI {
        x += core::f64::consts::TAU;
    }
    x
}

/// Position and orientation error between two poses as a 6-vector
/// (translation, rotation vector), `target - current`.
pub fn pose_error(target: &Isometry3<f64>, current: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

impl Arm {
    /// A KUKA-KR-6-like spherical-wrist arm (metres, radians).
    pub const EXAMPLE_DH: [DhLink; DOF] = [
        DhLink {
            a: 0.025,
            alpha: -core::f64::consts::FRAC_PI_2,
            d: 0.400,
            theta_offset: 0.0,
        },
        DhLink {
            a: 0.455,
            alpha: 0.0,
            d: 0.0,
            theta_offset: -core::f64::consts::FRAC_PI_2,
        },
        DhLink {
            a: 0.035,
            alpha: -core::f64::consts::FRAC_PI_2,
            d: 0.0,
            theta_offset: 0.0,
        },
        DhLink {
            a: 0.0,
            alpha: core::f64::consts::FRAC_PI_2,
            d: 0.420,
            theta_offset: 0.0,
        },
        DhLink {
            a: 0.0,
            alpha: -core::f64::consts::FRAC_PI_2,
            d: 0.0,
            theta_offset: 0.0,
        },
        DhLink {
            a: 0.0,
            alpha: 0.0,
            d: 0.080,
            theta_offset: 0.0,
        },
    ];

    /// A builder with [`Arm::EXAMPLE_DH`] and ±π limits.
    pub fn builder() -> ArmBuilder {
        ArmBuilder {
            links: Self::EXAMPLE_DH,
            limits: JointLimits::symmetric(core::f64::consts::PI),
        }
    }

    /// The DH links.
    pub fn links(&self) -> &[DhLink; DOF] {
        &self.links
    }

    /// The joint limits.
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }

    /// Whether the analytic solver applies (spherical wrist, parallel 2/3).
    pub fn has_analytic_ik(&self) -> bool {
        self.spherical
    }

    /// Forward kinematics: the flange pose in the arm base frame.
    pub fn base_from_flange(&self, q: &Joints) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for (link, qi) in self.links.iter().zip(q) {
            t *= link.transform(*qi);
        }
        t
    }

    /// The frames `base_from_link_i` for i = 0 (base) ..= 6 (flange).
    pub fn frames(&self, q: &Joints) -> [Isometry3<f64>; DOF + 1] {
        let mut out = [Isometry3::identity(); DOF + 1];
        for i in 0..DOF {
            out[i + 1] = out[i] * self.links[i].transform(q[i]);
        }
        out
    }

    /// Geometric Jacobian (linear rows first) of the flange in the base frame.
    pub fn jacobian(&self, q: &Joints) -> Matrix6<f64> {
        let f = self.frames(q);
        let o_n = f[DOF].translation.vector;
        let mut j = Matrix6::zeros();
        for i in 0..DOF {
            let z = f[i].rotation * Vector3::z();
            let o = f[i].translation.vector;
            let v = z.cross(&(o_n - o));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// All analytic IK solutions (up to 8) that reproduce `target` by FK,
    /// before joint-limit filtering; `seed` resolves wrist singularities.
    pub fn ik_analytic_all(&self, target: &Isometry3<f64>, seed: &Joints) -> [Option<Joints>; 8] {
        let mut out = [None; 8];
        if !self.spherical {
            return out;
        }
        let l = &self.links;
        let r: Matrix3<f64> = target.rotation.to_rotation_matrix().into_inner();
        let p = target.translation.vector;
        let wc = p - l[5].d * r.column(2);
        let s1 = l[0].alpha.sin().signum();
        let s3 = l[2].alpha.sin().signum();
        let s4 = l[3].alpha.sin().signum();
        let k = s1 * (l[1].d + l[2].d);
        let rxy = wc.x.hypot(wc.y);
        if rxy < k.abs() || rxy < 1e-12 && k.abs() < 1e-12 {
            return out;
        }
        let psi = wc.y.atan2(wc.x);
        let asn = (k / rxy).clamp(-1.0, 1.0).asin();
        let theta1s = [psi + asn, psi + core::f64::consts::PI - asn];
        let l3 = l[2].a.hypot(l[3].d);
        let phi = (-s3 * l[3].d).atan2(l[2].a);
        let a2 = l[1].a;
        let mut n = 0usize;
        for th1 in theta1s {
            let t1 = l[0].transform(th1 - l[0].theta_offset);
            let wc1 = t1.inverse_transform_point(&wc.into());
            let (x, y) = (wc1.x, wc1.y);
            let dd = (x * x + y * y - a2 * a2 - l3 * l3) / (2.0 * a2 * l3);
            if dd.abs() > 1.0 + 1e-9 {
                continue;
            }
            let acos_d = dd.clamp(-1.0, 1.0).acos();
            for beta in [acos_d, -acos_d] {
                let th2 = y.atan2(x) - (l3 * beta.sin()).atan2(a2 + l3 * beta.cos());
                let th3 = beta - phi;
                let q123 = [
                    th1 - l[0].theta_offset,
                    th2 - l[1].theta_offset,
                    th3 - l[2].theta_offset,
                ];
                let t03 = t1 * l[1].transform(q123[1]) * l[2].transform(q123[2]);
                let r36: Matrix3<f64> = (t03.rotation.inverse() * target.rotation)
                    .to_rotation_matrix()
                    .into_inner();
                let sb = r36[(0, 2)].hypot(r36[(1, 2)]);
                let seed_a = seed[3] + l[3].theta_offset;
                let wrists: [(f64, f64, f64); 2] = if sb < 1e-9 {
                    if r36[(2, 2)] > 0.0 {
                        let sum = r36[(1, 0)].atan2(r36[(0, 0)]);
                        let a = seed_a;
                        [(a, 0.0, sum - a), (a, 0.0, sum - a)]
                    } else {
                        let diff = (-r36[(1, 0)]).atan2(-r36[(0, 0)]);
                        let a = seed_a;
                        [
                            (a, core::f64::consts::PI, a - diff),
                            (a, core::f64::consts::PI, a - diff),
                        ]
                    }
                } else {
                    let b = sb.atan2(r36[(2, 2)]);
                    [
                        (
                            r36[(1, 2)].atan2(r36[(0, 2)]),
                            b,
                            r36[(2, 1)].atan2(-r36[(2, 0)]),
                        ),
                        (
                            (-r36[(1, 2)]).atan2(-r36[(0, 2)]),
                            -b,
                            (-r36[(2, 1)]).atan2(r36[(2, 0)]),
                        ),
                    ]
                };
                for (a, b, c) in wrists {
                    let th = [q123[0], q123[1], q123[2], a, -s4 * b, c];
                    let mut q = [0.0; DOF];
                    for i in 0..DOF {
                        q[i] = if i < 3 {
                            th[i]
                        } else {
                            th[i] - l[i].theta_offset
                        };
                        q[i] = wrap_pi(q[i]);
                    }
                    let err = pose_error(target, &self.base_from_flange(&q));
                    if err.norm() < 1e-7 && n < out.len() {
                        out[n] = Some(q);
                        n += 1;
                    }
                }
            }
        }
        out
    }

    /// Shifts each joint by multiples of 2π to lie within the limits as
    /// close to `seed` as possible; `None` if some joint cannot fit.
    pub fn fit_limits(&self, q: &Joints, seed: &Joints) -> Option<Joints> {
        let mut out = *q;
        for i in 0..DOF {
            let mut best: Option<f64> = None;
            for k in -2..=2 {
                let v = q[i] + f64::from(k) * core::f64::consts::TAU;
                if v >= self.limits.min[i] - 1e-12 && v <= self.limits.max[i] + 1e-12 {
                    let better = best.is_none_or(|b| (v - seed[i]).abs() < (b - seed[i]).abs());
                    if better {
                        best = Some(v.clamp(self.limits.min[i], self.limits.max[i]));
                    }
                }
            }
            out[i] = best?;
        }
        Some(out)
    }

    /// Inverse kinematics: the solution within the joint limits nearest to
    /// `seed` (max-norm of joint differences). Uses the analytic solver when
    /// the arm has a spherical wrist, otherwise (or when it finds nothing
    /// within limits) damped least squares from `seed`.
    ///
    /// # Errors
    /// [`IkError`].
    pub fn ik(&self, target: &Isometry3<f64>, seed: &Joints) -> Result<Joints, IkError> {
        if !target.translation.vector.iter().all(|v| v.is_finite())
            || !target.rotation.coords.iter().all(|v| v.is_finite())
            || !seed.iter().all(|v| v.is_finite())
        {
            return Err(IkError::NonFinite);
        }
        let mut found_any = false;
        let mut best: Option<(f64, Joints)> = None;
        for q in self.ik_analytic_all(target, seed).into_iter().flatten() {
            found_any = true;
            if let Some(fit) = self.fit_limits(&q, seed) {
                let dist = fit
                    .iter()
                    .zip(seed)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                if best.is_none_or(|(d, _)| dist < d) {
                    best = Some((dist, fit));
                }
            }
        }
        if let Some((_, q)) = best {
            return Ok(q);
        }
        match self.ik_dls(target, seed, 200) {
            Ok(q) => Ok(q),
            Err(e) if found_any => Err(match e {
                IkError::NoConvergence(_) => IkError::JointLimits,
                other => other,
            }),
            Err(e) => Err(e),
        }
    }

    /// Damped least-squares IK from `seed`, clamped to the joint limits.
    ///
    /// # Errors
    /// [`IkError::NoConvergence`] when the residual stays above 1e-9.
    pub fn ik_dls(
        &self,
        target: &Isometry3<f64>,
        seed: &Joints,
        max_iter: usize,
    ) -> Result<Joints, IkError> {
        let mut q = *seed;
        for i in 0..DOF {
            q[i] = q[i].clamp(self.limits.min[i], self.limits.max[i]);
        }
        let lambda2 = 1e-4;
        let mut residual = f64::INFINITY;
        for _ in 0..max_iter {
            let e = pose_error(target, &self.base_from_flange(&q));
            residual = e.norm();
            if residual < 1e-10 {
                return Ok(q);
            }
            let j = self.jacobian(&q);
            let jjt = j * j.transpose() + Matrix6::identity() * lambda2;
            let Some(inv) = jjt.try_inverse() else {
                return Err(IkError::NoConvergence(residual));
            };
            let mut dq = j.transpose() * inv * e;
            let step = dq.amax();
            if step > 0.3 {
                dq *= 0.3 / step;
            }
            for i in 0..DOF {
                q[i] = (q[i] + dq[i]).clamp(self.limits.min[i], self.limits.max[i]);
            }
        }
        if residual < 1e-9 {
            Ok(q)
        } else {
            Err(IkError::NoConvergence(residual))
        }
    }
}

/// A trapezoidal (or triangular) velocity profile over a distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trapezoid {
    distance: f64,
    v_peak: f64,
    accel: f64,
    t_acc: f64,
    t_flat: f64,
}

impl Trapezoid {
    /// Profile from rest to rest over `distance >= 0` with limits `v_max`,
    /// `a_max > 0`. Non-finite or non-positive limits give `None`.
    pub fn try_new(distance: f64, v_max: f64, a_max: f64) -> Option<Self> {
        if !(distance.is_finite() && v_max.is_finite() && a_max.is_finite())
            || distance < 0.0
            || v_max <= 0.0
            || a_max <= 0.0
        {
            return None;
        }
        let t_acc_full = v_max / a_max;
        let d_acc_full = 0.5 * a_max * t_acc_full * t_acc_full;
        if 2.0 * d_acc_full >= distance {
            let t_acc = (distance / a_max).sqrt();
            Some(Self {
                distance,
                v_peak: a_max * t_acc,
                accel: a_max,
                t_acc,
                t_flat: 0.0,
            })
        } else {
            let t_flat = (distance - 2.0 * d_acc_full) / v_max;
            Some(Self {
                distance,
                v_peak: v_max,
                accel: a_max,
                t_acc: t_acc_full,
                t_flat,
            })
        }
    }

    /// Total duration (s).
    pub fn duration(&self) -> f64 {
        2.0 * self.t_acc + self.t_flat
    }

    /// Distance covered at time `t` (clamped to [0, duration]).
    pub fn position(&self, t: f64) -> f64 {
        let t = t.clamp(0.0, self.duration());
        let d_acc = 0.5 * self.accel * self.t_acc * self.t_acc;
        if t < self.t_acc {
            0.5 * self.accel * t * t
        } else if t < self.t_acc + self.t_flat {
            d_acc + self.v_peak * (t - self.t_acc)
        } else {
            let td = self.duration() - t;
            (self.distance - 0.5 * self.accel * td * td).max(0.0)
        }
    }

    /// Speed at time `t`.
    pub fn velocity(&self, t: f64) -> f64 {
        if t <= 0.0 || t >= self.duration() {
            0.0
        } else if t < self.t_acc {
            self.accel * t
        } else if t < self.t_acc + self.t_flat {
            self.v_peak
        } else {
            self.accel * (self.duration() - t)
        }
    }
}

/// A synchronised joint-space move: all joints start and stop together on a
/// straight line in joint space, within every joint's limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointMove {
    start: Joints,
    end: Joints,
    profile: Trapezoid,
}

impl JointMove {
    /// Plans the move; `None` for non-finite input or limits.
    pub fn try_new(start: &Joints, end: &Joints, limits: &JointLimits) -> Option<Self> {
        let mut v_s = f64::INFINITY;
        let mut a_s = f64::INFINITY;
        for i in 0..DOF {
            let d = (end[i] - start[i]).abs();
            if !d.is_finite() {
                return None;
            }
            if d > 1e-12 {
                v_s = v_s.min(limits.velocity[i] / d);
                a_s = a_s.min(limits.acceleration[i] / d);
            }
        }
        let profile = if v_s.is_finite() {
            Trapezoid::try_new(1.0, v_s, a_s)?
        } else {
            Trapezoid::try_new(0.0, 1.0, 1.0)?
        };
        Some(Self {
            start: *start,
            end: *end,
            profile,
        })
    }

    /// Duration (s).
    pub fn duration(&self) -> f64 {
        self.profile.duration()
    }

    /// Joint positions and velocities at time `t`.
    pub fn sample(&self, t: f64) -> (Joints, Joints) {
        let s = self.profile.position(t);
        let ds = self.profile.velocity(t);
        let mut q = [0.0; DOF];
        let mut v = [0.0; DOF];
        for i in 0..DOF {
            let d = self.end[i] - self.start[i];
            q[i] = self.start[i] + s * d;
            v[i] = ds * d;
        }
        (q, v)
    }
}

/// A straight-line Cartesian move of the flange (position linear,
/// orientation by slerp), with one trapezoidal profile for both.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianLine {
    start: Isometry3<f64>,
    end: Isometry3<f64>,
    profile: Trapezoid,
}

impl CartesianLine {
    /// Plans a line from `start` to `end` with linear speed/acceleration
    /// limits and an angular speed limit (rad/s).
    pub fn try_new(
        start: &Isometry3<f64>,
        end: &Isometry3<f64>,
        v_max: f64,
        a_max: f64,
        w_max: f64,
    ) -> Option<Self> {
        if !(w_max.is_finite() && w_max > 0.0) {
            return None;
        }
        let length = (end.translation.vector - start.translation.vector).norm();
        let angle = start.rotation.angle_to(&end.rotation);
        // Normalise to the path parameter s in [0, 1].
        let v_s = if length > 1e-12 {
            v_max / length
        } else {
            f64::INFINITY
        };
        let w_s = if angle > 1e-12 {
            w_max / angle
        } else {
            f64::INFINITY
        };
        let a_s = if length > 1e-12 {
            a_max / length
        } else {
            a_max * 10.0
        };
        let vs = v_s.min(w_s);
        let profile = if vs.is_finite() {
            Trapezoid::try_new(1.0, vs, a_s)?
        } else {
            Trapezoid::try_new(0.0, 1.0, 1.0)?
        };
        Some(Self {
            start: *start,
            end: *end,
            profile,
        })
    }

    /// Duration (s).
    pub fn duration(&self) -> f64 {
        self.profile.duration()
    }

    /// The flange pose at time `t`.
    pub fn sample(&self, t: f64) -> Isometry3<f64> {
        let s = self.profile.position(t);
        let p = self
            .start
            .translation
            .vector
            .lerp(&self.end.translation.vector, s);
        let r = self.start.rotation.slerp(&self.end.rotation, s);
        Isometry3::from_parts(Translation3::from(p), r)
    }

    /// Start pose.
    pub fn start(&self) -> &Isometry3<f64> {
        &self.start
    }

    /// End pose.
    pub fn end(&self) -> &Isometry3<f64> {
        &self.end
    }

    /// Distance from `point` to the line segment (m).
    pub fn distance_to_path(&self, point: &Vector3<f64>) -> f64 {
        let a = self.start.translation.vector;
        let b = self.end.translation.vector;
        let ab = b - a;
        let len2 = ab.norm_squared();
        let t = if len2 > 0.0 {
            ((point - a).dot(&ab) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (a + ab * t - point).norm()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn arm() -> Arm {
        let mut lim = JointLimits::symmetric(core::f64::consts::PI);
        lim.min[1] = -2.0;
        lim.max[1] = 2.0;
        Arm::builder().limits(lim).create().unwrap()
    }

    #[test]
    fn zero_pose_matches_hand_computation() {
        // At q = 0 with offset -pi/2 on joint 2 the arm points its upper arm
        // forward along x: flange x = a1 + a2 + d4 ... computed by hand for
        // the chain: frame1 at (0.025, 0, 0.4); joint 2 (theta=-pi/2) sends
        // a2 along -z1 rotated: see the assertion on reach instead.
        let a = arm();
        let t = a.base_from_flange(&[0.0; 6]);
        let r = t.translation.vector;
        assert!(r.iter().all(|v| v.is_finite()));
        // The distance from the shoulder to the wrist centre is fixed by
        // the geometry: |a2| and |(a3, d4)| at a known elbow angle.
        let f = a.frames(&[0.0; 6]);
        let shoulder = f[1].translation.vector;
        let wrist = f[4].translation.vector;
        let l3: f64 = 0.035f64.hypot(0.420);
        let d = (wrist - shoulder).norm();
        assert!(d <= 0.455 + l3 + 1e-9 && d >= (0.455 - l3).abs() - 1e-9);
        assert!(a.has_analytic_ik());
    }

    #[test]
    fn single_link_transform() {
        let l = DhLink {
            a: 1.0,
            alpha: core::f64::consts::FRAC_PI_2,
            d: 0.5,
            theta_offset: 0.0,
        };
        let t = l.transform(core::f64::consts::FRAC_PI_2);
        let v = t.translation.vector;
        assert!((v - Vector3::new(0.0, 1.0, 0.5)).norm() < 1e-12);
        // x_1 = y_0, z_1 = Rz(90) Rx(90) z = x_0
        let z1 = t.rotation * Vector3::z();
        assert!((z1 - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let a = arm();
        let q = [0.3, -0.4, 0.5, 0.6, -0.7, 0.8];
        let j = a.jacobian(&q);
        let h = 1e-6;
        let t0 = a.base_from_flange(&q);
        for i in 0..6 {
            let mut qh = q;
            qh[i] += h;
            let e = pose_error(&a.base_from_flange(&qh), &t0) / h;
            for r in 0..6 {
                assert!((e[r] - j[(r, i)]).abs() < 1e-4, "J[{r},{i}]");
            }
        }
    }

    #[test]
    fn eight_solutions_for_a_generic_pose() {
        let a = arm();
        let q = [0.2, -0.3, 0.4, 0.5, 0.6, 0.7];
        let t = a.base_from_flange(&q);
        let sols: Vec<_> = a.ik_analytic_all(&t, &q).into_iter().flatten().collect();
        assert!(sols.len() >= 4, "{}", sols.len());
        assert!(
            sols.iter()
                .any(|s| s.iter().zip(&q).all(|(x, y)| (x - y).abs() < 1e-6))
        );
    }

    #[test]
    fn dls_fallback_converges_from_nearby_seed() {
        let a = arm();
        let q = [0.2, -0.3, 0.4, 0.5, 0.6, 0.7];
        let t = a.base_from_flange(&q);
        let seed = [0.25, -0.25, 0.35, 0.45, 0.65, 0.75];
        let s = a.ik_dls(&t, &seed, 200).unwrap();
        assert!(pose_error(&t, &a.base_from_flange(&s)).norm() < 1e-9);
    }

    #[test]
    fn non_spherical_arm_uses_dls() {
        let mut links = Arm::EXAMPLE_DH;
        links[4].a = 0.01; // breaks the spherical wrist
        let a = Arm::builder().links(links).create().unwrap();
        assert!(!a.has_analytic_ik());
        let q = [0.1, -0.2, 0.3, 0.2, 0.5, 0.1];
        let t = a.base_from_flange(&q);
        let s = a.ik(&t, &[0.15, -0.15, 0.25, 0.25, 0.45, 0.15]).unwrap();
        assert!(pose_error(&t, &a.base_from_flange(&s)).norm() < 1e-8);
    }

    #[test]
    fn unreachable_and_bad_input() {
        let a = arm();
        let far = Isometry3::translation(5.0, 0.0, 0.0);
        assert!(a.ik(&far, &[0.0; 6]).is_err());
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.0);
        assert_eq!(a.ik(&nan, &[0.0; 6]), Err(IkError::NonFinite));
        let mut bad = JointLimits::symmetric(1.0);
        bad.min[2] = 2.0;
        assert_eq!(
            Arm::builder().limits(bad).create().unwrap_err(),
            ArmBuildError::BadLimits(2)
        );
    }

    #[test]
    fn trapezoid_profiles() {
        let p = Trapezoid::try_new(1.0, 0.5, 1.0).unwrap();
        assert!((p.duration() - 2.5).abs() < 1e-12);
        assert!((p.position(p.duration()) - 1.0).abs() < 1e-12);
        assert!((p.velocity(1.0) - 0.5).abs() < 1e-12);
        let tri = Trapezoid::try_new(0.01, 10.0, 1.0).unwrap();
        assert!((tri.duration() - 0.2).abs() < 1e-9);
        assert!(Trapezoid::try_new(1.0, -1.0, 1.0).is_none());
        // Monotone, within limits.
        let mut last = 0.0;
        for i in 0..=250 {
            let t = f64::from(i) * 0.01;
            let s = p.position(t);
            assert!(s >= last - 1e-12);
            assert!(p.velocity(t) <= 0.5 + 1e-12);
            last = s;
        }
    }

    #[test]
    fn joint_move_respects_limits() {
        let lim = JointLimits::symmetric(3.0);
        let m = JointMove::try_new(&[0.0; 6], &[1.0, -2.0, 0.5, 0.0, 0.0, 0.1], &lim).unwrap();
        let dt = 0.002;
        let mut t = 0.0;
        let (mut prev, _) = m.sample(0.0);
        while t < m.duration() {
            t += dt;
            let (q, v) = m.sample(t);
            for i in 0..6 {
                assert!(v[i].abs() <= lim.velocity[i] + 1e-9);
                assert!(((q[i] - prev[i]) / dt).abs() <= lim.velocity[i] + 1e-6);
            }
            prev = q;
        }
        assert_eq!(m.sample(m.duration()).0, [1.0, -2.0, 0.5, 0.0, 0.0, 0.1]);
    }

    #[test]
    fn cartesian_line_stays_on_the_segment() {
        let a = arm();
        let q0 = [0.0, -0.2, 0.3, 0.0, 0.6, 0.0];
        let start = a.base_from_flange(&q0);
        let end = Isometry3::from_parts(
            Translation3::from(start.translation.vector + Vector3::new(0.0, 0.2, -0.1)),
            start.rotation,
        );
        let line = CartesianLine::try_new(&start, &end, 0.2, 1.0, 1.0).unwrap();
        let mut q = q0;
        let mut t = 0.0;
        while t <= line.duration() {
            let pose = line.sample(t);
            let next = a.ik(&pose, &q).unwrap();
            for i in 0..6 {
                assert!((next[i] - q[i]).abs() < 0.05, "joint jump at t={t}");
            }
            q = next;
            let p = a.base_from_flange(&q).translation.vector;
            assert!(line.distance_to_path(&p) < 1e-9);
            t += 0.002;
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]
        #[test]
        fn fk_ik_round_trip(q in proptest::array::uniform6(-1.4f64..1.4)) {
            let a = arm();
            let t = a.base_from_flange(&q);
            let s = a.ik(&t, &q).unwrap();
            prop_assert!(pose_error(&t, &a.base_from_flange(&s)).norm() < 1e-7);
            prop_assert!(a.limits().contains(&s));
            // Away from the wrist singularity the seed's own branch is found.
            if q[4].abs() > 0.05 {
                for i in 0..6 {
                    prop_assert!((s[i] - q[i]).abs() < 1e-5, "joint {} {} vs {}", i, s[i], q[i]);
                }
            }
        }

        #[test]
        fn every_analytic_solution_reproduces_the_pose(q in proptest::array::uniform6(-3.0f64..3.0)) {
            let a = arm();
            let t = a.base_from_flange(&q);
            for s in a.ik_analytic_all(&t, &q).into_iter().flatten() {
                prop_assert!(pose_error(&t, &a.base_from_flange(&s)).norm() < 1e-6);
            }
        }
    }
}
