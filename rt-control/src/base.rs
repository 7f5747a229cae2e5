//! Mobile base control: encoder odometry, a go-to-pose controller for
//! differential and holonomic (mecanum) bases, and an acceleration-limited
//! command shaper with a controlled-stop ramp.
//!
//! ```
//! use mobiscan_rt_control::base::{PoseController, PoseControllerConfig};
//! use mobiscan_shared::mobile::{Pose2, Twist2};
//! let c = PoseController::new(PoseControllerConfig::example(), false);
//! let (twist, done) = c.command(&Pose2::default(), &Pose2 { x: 1.0, y: 0.0, theta: 0.0 });
//! assert!(twist.vx > 0.0 && !done);
//! ```

use mobiscan_shared::mobile::{Pose2, Twist2, wrap_angle};

/// Gains, limits and tolerances.
#[derive(Debug, Clone, Copy)]
pub struct PoseControllerConfig {
    /// 1/s.
    pub k_rho: f64,
    /// 1/s.
    pub k_alpha: f64,
    /// 1/s.
    pub k_theta: f64,
    /// m.
    pub position_tolerance: f64,
    /// rad.
    pub heading_tolerance: f64,
    /// m/s.
    pub max_linear: f64,
    /// rad/s.
    pub max_angular: f64,
    /// m/s² (used to slow down towards the goal).
    pub max_linear_accel: f64,
    /// rad/s².
    pub max_angular_accel: f64,
}

impl PoseControllerConfig {
    /// Values like `config/robot.yaml`.
    pub fn example() -> Self {
        Self {
            k_rho: 1.2,
            k_alpha: 4.0,
            k_theta: 3.0,
            position_tolerance: 0.01,
            heading_tolerance: 0.01,
            max_linear: 0.8,
            max_angular: 1.0,
            max_linear_accel: 0.8,
            max_angular_accel: 2.0,
        }
    }
}

/// Go-to-pose controller.
#[derive(Debug, Clone, Copy)]
pub struct PoseController {
    cfg: PoseControllerConfig,
    holonomic: bool,
}

fn brake_limit(err: f64, accel: f64) -> f64 {
    // Fastest speed from which a stop at `accel` still ends at the goal,
    // at 70 % of the acceleration limit to leave margin for the shaper.
    (2.0 * 0.7 * accel * err.abs()).sqrt()
}

impl PoseController {
    /// A controller; `holonomic` for mecanum bases.
    pub fn new(cfg: PoseControllerConfig, holonomic: bool) -> Self {
        Self { cfg, holonomic }
    }

    /// The body twist that moves `pose` towards `goal`, and whether the
    /// goal is reached within tolerance.
    pub fn command(&self, pose: &Pose2, goal: &Pose2) -> (Twist2, bool) {
        let c = &self.cfg;
        let (dx_b, dy_b) = pose.base_from_world((goal.x, goal.y));
        let rho = dx_b.hypot(dy_b);
        let heading_err = wrap_angle(goal.theta - pose.theta);
        if rho <= c.position_tolerance {
            if heading_err.abs() <= c.heading_tolerance {
                return (Twist2::default(), true);
            }
            let w = (c.k_theta * heading_err)
                .clamp(-c.max_angular, c.max_angular)
                .clamp(
                    -brake_limit(heading_err, c.max_angular_accel),
                    brake_limit(heading_err, c.max_angular_accel),
                );
            let w = if w.abs() < 0.02 {
                0.02 * heading_err.signum()
            } else {
                w
            };
            return (
                Twist2 {
                    vx: 0.0,
                    vy: 0.0,
                    wz: w,
                },
                false,
            );
        }
        let v_lim = c.max_linear.min(brake_limit(rho, c.max_linear_accel));
        if self.holonomic {
            let v = (c.k_rho * rho).max(0.02).min(v_lim);
            let w = (c.k_theta * heading_err).clamp(-c.max_angular, c.max_angular);
            return (
                Twist2 {
                    vx: v * dx_b / rho,
                    vy: v * dy_b / rho,
                    wz: w,
                },
                false,
            );
        }
        let alpha = dy_b.atan2(dx_b);
        let w = (c.k_alpha * alpha).clamp(-c.max_angular, c.max_angular);
        let v = if alpha.abs() > 0.6 {
            0.0 // turn towards the goal first
        } else {
            (c.k_rho * rho * alpha.cos()).max(0.02).min(v_lim)
        };
        (
            Twist2 {
                vx: v,
                vy: 0.0,
                wz: w,
            },
            false,
        )
    }
}

/// Acceleration-limited twist shaper; also performs controlled stops.
#[derive(Debug, Clone, Copy, Default)]
pub struct TwistShaper {
    current: Twist2,
}

fn step_towards(cur: f64, target: f64, max_step: f64) -> f64 {
    if target > cur {
        (cur + max_step).min(target)
    } else {
        (cur - max_step).max(target)
    }
}

impl TwistShaper {
    /// The shaped command.
    pub fn current(&self) -> Twist2 {
        self.current
    }

    /// Moves towards `target` within the acceleration limits over `dt`.
    pub fn step(&mut self, target: &Twist2, lin_accel: f64, ang_accel: f64, dt: f64) -> Twist2 {
        let c = &mut self.current;
        c.vx = step_towards(c.vx, target.vx, lin_accel * dt);
        c.vy = step_towards(c.vy, target.vy, lin_accel * dt);
        c.wz = step_towards(c.wz, target.wz, ang_accel * dt);
        *c
    }

    /// Whether the command is zero.
    pub fn at_rest(&self) -> bool {
        self.current.vx == 0.0 && self.current.vy == 0.0 && self.current.wz == 0.0
    }

    /// Resets to zero (after a stop).
    pub fn reset(&mut self) {
        self.current = Twist2::default();
    }
}

/// Per-wheel encoder tracking with bounded extrapolation.
#[derive(Debug, Clone, Copy, Default)]
pub struct WheelTrack {
    last_counts: Option<i32>,
    /// Cycle time of `last_counts`, ns.
    last_fresh_ns: Option<u64>,
    extrapolated_rad: f64,
    missing: u32,
    last_speed_rad_s: f64,
}

/// Limits for [`WheelTrack::update`].
#[derive(Debug, Clone, Copy)]
pub struct TrackLimits {
    /// Increments per wheel radian.
    pub counts_per_rad: f64,
    /// Cycle period, s.
    pub dt: f64,
    /// Cycles bridged by extrapolation; after that the wheel is assumed
    /// stopped (no phantom motion) until feedback returns.
    pub max_extrapolation: u32,
    /// Fastest physically possible wheel speed, rad/s: a larger jump when
    /// feedback returns is a counter discontinuity (e.g. the drive
    /// rebooted) and is discarded.
    pub max_wheel_speed: f64,
}

impl WheelTrack {
    /// Angle increment this cycle (rad) from a fresh position, or a bounded
    /// extrapolation from the last speed when none arrived. Returns the
    /// increment and the consecutive missing count. When feedback returns,
    /// the increment covers the whole gap minus what was extrapolated.
    /// `now_ns` is the cycle's time: a jump is judged against the time that
    /// really passed since the last position, not the cycles counted (a
    /// cycle that runs 50 ms late with fresh feedback covers 25 periods of
    /// travel; judged by one period it was discarded as a counter jump,
    /// and that travel was lost from the odometry).
    pub fn update(
        &mut self,
        fresh: Option<(i32, f64)>,
        now_ns: u64,
        lim: &TrackLimits,
    ) -> (f64, u32) {
        match fresh {
            Some((counts, speed_counts)) => {
                self.last_speed_rad_s = speed_counts / lim.counts_per_rad;
                let gap_cycles = f64::from(self.missing + 1);
                #[allow(clippy::cast_precision_loss)]
                let elapsed_s = self
                    .last_fresh_ns
                    .map_or(0.0, |t| now_ns.saturating_sub(t) as f64 * 1e-9);
                let window_s = (gap_cycles * lim.dt).max(elapsed_s);
                let d = match self.last_counts {
                    Some(prev) => f64::from(counts.wrapping_sub(prev)) / lim.counts_per_rad,
                    None => 0.0,
                };
                let plausible = d.abs() <= lim.max_wheel_speed * 1.5 * window_s + 1e-3;
                self.last_counts = Some(counts);
                self.last_fresh_ns = Some(now_ns);
                self.missing = 0;
                let corrected = if plausible {
                    d - self.extrapolated_rad
                } else {
                    0.0
                };
                self.extrapolated_rad = 0.0;
                (corrected, 0)
            }
            None => {
                if self.last_counts.is_none() {
                    return (0.0, 0);
                }
                self.missing = self.missing.saturating_add(1);
                if self.missing > lim.max_extrapolation {
                    return (0.0, self.missing);
                }
                let d = self.last_speed_rad_s * lim.dt;
                self.extrapolated_rad += d;
                (d, self.missing)
            }
        }
    }

    /// Last measured wheel speed, rad/s.
    pub fn speed(&self) -> f64 {
        self.last_speed_rad_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mobiscan_shared::mobile::{BaseKinematics, Odometry};

    /// Closed loop with ideal wheels: the controller reaches the goal.
    fn simulate(goal: Pose2, holonomic: bool) -> (Pose2, usize) {
        let kin = if holonomic {
            BaseKinematics::Mecanum {
                wheel_radius: 0.1,
                half_length: 0.3,
                half_width: 0.25,
            }
        } else {
            BaseKinematics::Differential {
                wheel_radius: 0.1,
                track_width: 0.5,
            }
        };
        let ctl = PoseController::new(PoseControllerConfig::example(), holonomic);
        let mut shaper = TwistShaper::default();
        let mut odo = Odometry::new(kin, Pose2::default());
        let dt = 0.002;
        for i in 0..20_000 {
            let (t, done) = ctl.command(&odo.pose(), &goal);
            if done && shaper.at_rest() {
                return (odo.pose(), i);
            }
            let s = shaper.step(&t, 0.8, 2.0, dt);
            let w = kin.wheel_speeds(&s);
            odo.update(&w.map(|x| x * dt));
        }
        (odo.pose(), 20_000)
    }

    #[test]
    fn differential_reaches_goals() {
        for goal in [
            Pose2 {
                x: 2.0,
                y: 0.0,
                theta: 0.0,
            },
            Pose2 {
                x: 1.0,
                y: 1.0,
                theta: 1.5,
            },
            Pose2 {
                x: -1.0,
                y: 0.5,
                theta: -2.0,
            },
        ] {
            let (p, steps) = simulate(goal, false);
            assert!(steps < 20_000, "{goal:?} not reached: {p:?}");
            assert!((p.x - goal.x).hypot(p.y - goal.y) < 0.011, "{p:?}");
            assert!(wrap_angle(p.theta - goal.theta).abs() < 0.011);
        }
    }

    #[test]
    fn mecanum_reaches_goals() {
        let goal = Pose2 {
            x: 0.5,
            y: -1.0,
            theta: 0.7,
        };
        let (p, steps) = simulate(goal, true);
        assert!(steps < 20_000, "{p:?}");
        assert!((p.x - goal.x).hypot(p.y - goal.y) < 0.011);
    }

    #[test]
    fn wheel_track_extrapolates_and_corrects() {
        let lim = TrackLimits {
            counts_per_rad: 1000.0,
            dt: 0.002,
            max_extrapolation: 3,
            max_wheel_speed: 10.0,
        };
        // One call per 2 ms cycle.
        let mut now = 0u64;
        let mut tick = || {
            now += 2_000_000;
            now
        };
        let mut w = WheelTrack::default();
        assert_eq!(w.update(Some((0, 1000.0)), tick(), &lim).0, 0.0);
        let (d, m) = w.update(None, tick(), &lim);
        assert!((d - 0.002).abs() < 1e-12 && m == 1);
        // Real position arrives: 4 counts moved over two cycles.
        let (d2, m2) = w.update(Some((4, 1000.0)), tick(), &lim);
        assert!((d2 - 0.002).abs() < 1e-12 && m2 == 0);
        // Extrapolation stops after the bound: no phantom motion.
        for i in 1..=3 {
            assert!(w.update(None, tick(), &lim).0 > 0.0, "cycle {i}");
        }
        assert_eq!(w.update(None, tick(), &lim), (0.0, 4));
        assert_eq!(w.update(None, tick(), &lim), (0.0, 5));
        // Feedback returns: the true travel minus the extrapolated part.
        let (d3, _) = w.update(Some((4 + 20, 0.0)), tick(), &lim);
        assert!((d3 - (0.020 - 0.006)).abs() < 1e-12, "{d3}");
        // An impossible jump (counter reset) is discarded.
        w.update(None, tick(), &lim);
        assert_eq!(w.update(Some((-5_000_000, 0.0)), tick(), &lim).0, 0.0);
        // Counter wrap-around.
        let mut w = WheelTrack::default();
        w.update(Some((i32::MAX, 0.0)), tick(), &lim);
        let (d, _) = w.update(Some((i32::MIN, 0.0)), tick(), &lim);
        assert!((d - 0.001).abs() < 1e-12);
    }

    #[test]
    fn a_late_cycle_keeps_the_travel_it_covers() {
        let lim = TrackLimits {
            counts_per_rad: 1000.0,
            dt: 0.002,
            max_extrapolation: 3,
            max_wheel_speed: 10.0,
        };
        let mut w = WheelTrack::default();
        w.update(Some((0, 5000.0)), 0, &lim);
        // The next cycle ran 50 ms late, with fresh feedback: 5 rad/s for
        // 50 ms is 0.25 rad, far beyond one period's worth (0.031 rad).
        let (d, missing) = w.update(Some((250, 5000.0)), 50_000_000, &lim);
        assert!((d - 0.25).abs() < 1e-12, "{d}");
        assert_eq!(missing, 0);
        // A counter reset is still a jump no wheel can make in that time.
        assert_eq!(w.update(Some((-5_000_000, 0.0)), 100_000_000, &lim).0, 0.0);
    }
}
