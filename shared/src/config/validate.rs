//! Validation of a parsed [`RobotConfig`]: one function per section, each
//! naming the key it rejects and why, so an operator's typo is reported as
//! `file: key: reason` before anything moves.

use super::*;

/// Builds the errors of one file's checks (the robot configuration, a
/// mission, a plan): each names the file and the key.
pub(crate) struct Checks<'a> {
    file: &'a str,
}

impl<'a> Checks<'a> {
    /// Checks of the file named `file` in errors.
    pub(crate) fn new(file: &'a str) -> Self {
        Self { file }
    }

    /// `key` is wrong, and why.
    pub(crate) fn bad(&self, key: &str, message: String) -> ConfigError {
        ConfigError::Invalid {
            file: self.file.to_string(),
            key: key.to_string(),
            message,
        }
    }

    /// `v` must be a finite number above zero.
    pub(crate) fn positive(&self, key: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(self.bad(key, format!("must be a positive number, got {v}")))
        }
    }

    /// `v` must be a finite number, zero or more.
    pub(crate) fn non_negative(&self, key: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(self.bad(key, format!("must be a non-negative number, got {v}")))
        }
    }

    /// Every one of `v` must be finite.
    pub(crate) fn finite(&self, key: &str, v: &[f64]) -> Result<(), ConfigError> {
        if v.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(self.bad(key, "must be finite numbers".into()))
        }
    }
}

impl RobotConfig {
    /// Checks every section of the configuration read from `file`.
    pub(super) fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let check = Checks::new(file);
        self.validate_cycle(&check)?;
        self.validate_can(&check)?;
        self.validate_base(&check)?;
        self.validate_arm(&check)?;
        self.validate_lidar(&check)?;
        self.validate_safety(&check)?;
        self.validate_sensors(&check)?;
        self.validate_pipeline(&check)?;
        self.validate_recording(&check)?;
        Ok(())
    }

    fn validate_cycle(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let c = &self.cycle;
        if !(c.period_ms.is_finite() && (0.1..=100.0).contains(&c.period_ms)) {
            return Err(check.bad(
                "cycle.period_ms",
                format!("must be in 0.1..=100 ms, got {}", c.period_ms),
            ));
        }
        if !(c.late_cycle_stop_ms.is_finite() && c.late_cycle_stop_ms > c.period_ms) {
            return Err(check.bad(
                "cycle.late_cycle_stop_ms",
                "must exceed cycle.period_ms".into(),
            ));
        }
        if !(0..=99).contains(&c.rt_priority) {
            return Err(check.bad(
                "cycle.rt_priority",
                format!("must be 0..=99, got {}", c.rt_priority),
            ));
        }
        if !(0..=99).contains(&c.receiver_priority) {
            return Err(check.bad(
                "cycle.receiver_priority",
                format!("must be 0..=99, got {}", c.receiver_priority),
            ));
        }
        if c.receiver_priority > 0 && c.receiver_priority >= c.rt_priority {
            return Err(check.bad(
                "cycle.receiver_priority",
                format!(
                    "must be below cycle.rt_priority ({}) so the receivers never hold up the cycle, got {}",
                    c.rt_priority, c.receiver_priority
                ),
            ));
        }
        if let Some(cpus) = &c.helper_cpus {
            // CPU_SETSIZE: the largest set sched_setaffinity takes here.
            if cpus.is_empty() {
                return Err(check.bad(
                    "cycle.helper_cpus",
                    "must list at least one CPU (omit the key for no pinning)".into(),
                ));
            }
            if let Some(cpu) = cpus.iter().find(|&&cpu| cpu >= 1024) {
                return Err(check.bad(
                    "cycle.helper_cpus",
                    format!("CPU numbers must be below 1024, got {cpu}"),
                ));
            }
        }
        if let Some(cpu) = c.cpu
            && cpu >= 1024
        {
            return Err(check.bad(
                "cycle.cpu",
                format!("CPU numbers must be below 1024, got {cpu}"),
            ));
        }
        if let Some(cpus) = &c.helper_cpus {
            // Without a CPU of its own the cycle would stay where step 1 of
            // the placement put the main thread: on the helper CPUs.
            match c.cpu {
                None => {
                    return Err(check.bad(
                        "cycle.helper_cpus",
                        "needs cycle.cpu (the cycle's own CPU, not in this list); omit both for no pinning".into(),
                    ));
                }
                Some(cpu) if cpus.contains(&cpu) => {
                    return Err(check.bad(
                        "cycle.helper_cpus",
                        format!(
                            "must not include cycle.cpu ({cpu}): the helper threads would share the cycle's CPU"
                        ),
                    ));
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    fn validate_can(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let can = &self.can;
        if can.backend == CanBackendKind::CandumpReplay && can.replay_file.is_none() {
            return Err(check.bad(
                "can.replay_file",
                "required when can.backend is candump-replay".into(),
            ));
        }
        if can.interface.is_empty() || can.interface.len() > 15 {
            return Err(check.bad("can.interface", "must be 1..=15 characters".into()));
        }
        if can.heartbeat_producer_ms == 0 {
            return Err(check.bad("can.heartbeat_producer_ms", "must be > 0".into()));
        }
        if can.heartbeat_timeout_ms <= u32::from(can.heartbeat_producer_ms) {
            return Err(check.bad(
                "can.heartbeat_timeout_ms",
                "must exceed can.heartbeat_producer_ms".into(),
            ));
        }
        if can.sdo_timeout_ms == 0 {
            return Err(check.bad("can.sdo_timeout_ms", "must be > 0".into()));
        }
        if can.estop_node == 0 || can.estop_node > 127 {
            return Err(check.bad(
                "can.estop_node",
                format!("node id must be 1..=127, got {}", can.estop_node),
            ));
        }
        Ok(())
    }

    fn validate_base(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let can = &self.can;
        let b = &self.base;
        check.positive("base.wheel_radius", b.wheel_radius)?;
        check.positive("base.gear_ratio", b.gear_ratio)?;
        if b.encoder_counts_per_rev == 0 {
            return Err(check.bad("base.encoder_counts_per_rev", "must be > 0".into()));
        }
        let roles: &[WheelRole] = match b.kinematics {
            KinematicsKind::Differential => {
                check.positive("base.track_width", b.track_width)?;
                &[WheelRole::Left, WheelRole::Right]
            }
            KinematicsKind::Mecanum => {
                check.positive("base.half_length", b.half_length)?;
                check.positive("base.half_width", b.half_width)?;
                &[
                    WheelRole::FrontLeft,
                    WheelRole::FrontRight,
                    WheelRole::RearLeft,
                    WheelRole::RearRight,
                ]
            }
        };
        if b.wheels.is_empty() || b.wheels.len() > 8 {
            return Err(check.bad(
                "base.wheels",
                format!("1..=8 wheels expected, got {}", b.wheels.len()),
            ));
        }
        let mut seen = [false; 128];
        seen[usize::from(can.estop_node)] = true;
        for (i, w) in b.wheels.iter().enumerate() {
            if w.node == 0 || w.node > 127 {
                return Err(check.bad(
                    &format!("base.wheels[{i}].node"),
                    format!("node id must be 1..=127, got {}", w.node),
                ));
            }
            if std::mem::replace(&mut seen[usize::from(w.node)], true) {
                return Err(check.bad(
                    &format!("base.wheels[{i}].node"),
                    format!(
                        "node id {} used twice (wheels and can.estop_node must differ)",
                        w.node
                    ),
                ));
            }
            if !roles.contains(&w.role) {
                return Err(check.bad(
                    &format!("base.wheels[{i}].role"),
                    format!("{:?} does not fit {:?} kinematics", w.role, b.kinematics),
                ));
            }
        }
        for r in roles {
            if !b.wheels.iter().any(|w| w.role == *r) {
                return Err(check.bad("base.wheels", format!("no wheel has role {r:?}")));
            }
        }
        let l = &b.limits;
        check.positive("base.limits.max_linear_speed", l.max_linear_speed)?;
        check.positive("base.limits.max_angular_speed", l.max_angular_speed)?;
        check.positive("base.limits.max_linear_accel", l.max_linear_accel)?;
        check.positive("base.limits.max_angular_accel", l.max_angular_accel)?;
        check.positive("base.limits.stop_decel", l.stop_decel)?;
        check.positive("base.limits.max_wheel_speed", l.max_wheel_speed)?;
        let k = &b.controller;
        check.positive("base.controller.k_rho", k.k_rho)?;
        check.positive("base.controller.k_alpha", k.k_alpha)?;
        check.positive("base.controller.k_theta", k.k_theta)?;
        check.positive("base.controller.position_tolerance", k.position_tolerance)?;
        check.positive("base.controller.heading_tolerance", k.heading_tolerance)?;
        check.positive("base.footprint.length", b.footprint.length)?;
        check.positive("base.footprint.width", b.footprint.width)?;
        Ok(())
    }

    fn validate_arm(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let a = &self.arm;
        if a.device.is_empty() {
            return Err(check.bad("arm.device", "must not be empty".into()));
        }
        if a.baud == 0 {
            return Err(check.bad("arm.baud", "must be > 0".into()));
        }
        if a.timeout_ms == 0 {
            return Err(check.bad("arm.timeout_ms", "must be > 0".into()));
        }
        if a.ack_timeout_ms == 0 || a.ack_timeout_ms >= a.timeout_ms {
            return Err(check.bad(
                "arm.ack_timeout_ms",
                "must be > 0 and below arm.timeout_ms".into(),
            ));
        }
        // A few late cycles must not stop the arm.
        check.non_negative("arm.state_latency_ms", a.state_latency_ms)?;
        if f64::from(a.setpoint_watchdog_ms) < 5.0 * self.cycle.period_ms {
            return Err(check.bad(
                "arm.setpoint_watchdog_ms",
                format!(
                    "{} ms is less than five control cycles ({} ms each)",
                    a.setpoint_watchdog_ms, self.cycle.period_ms
                ),
            ));
        }
        if a.dh.len() != 6 {
            return Err(check.bad("arm.dh", format!("six rows expected, got {}", a.dh.len())));
        }
        check.positive(
            "arm.cartesian.max_linear_speed",
            a.cartesian.max_linear_speed,
        )?;
        check.positive(
            "arm.cartesian.max_linear_accel",
            a.cartesian.max_linear_accel,
        )?;
        check.positive(
            "arm.cartesian.max_angular_speed",
            a.cartesian.max_angular_speed,
        )?;
        check.positive("arm.max_tracking_error", a.max_tracking_error)?;
        if let Err(e) = self.arm_model() {
            let key = match e {
                ArmBuildError::NonFinite(i) => format!("arm.dh[{i}]"),
                ArmBuildError::BadLimits(i) => format!("arm.limits (joint {i})"),
            };
            return Err(check.bad(&key, e.to_string()));
        }
        Ok(())
    }

    fn validate_lidar(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let li = &self.lidar;
        if li.udp_bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(check.bad(
                "lidar.udp_bind",
                format!("not an address:port: {:?}", li.udp_bind),
            ));
        }
        if !li.base_from_lidar.iter().all(|v| v.is_finite()) {
            return Err(check.bad("lidar.base_from_lidar", "must be finite".into()));
        }
        if li.timeout_ms == 0 {
            return Err(check.bad("lidar.timeout_ms", "must be > 0".into()));
        }
        check.non_negative("lidar.min_range", li.min_range)?;
        Ok(())
    }

    fn validate_safety(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let s = &self.safety;
        check.non_negative("safety.protective_margin", s.protective_margin)?;
        check.non_negative("safety.reaction_time", s.reaction_time)?;
        check.non_negative("safety.warning_margin", s.warning_margin)?;
        check.non_negative("safety.warning_time", s.warning_time)?;
        if !(s.warning_speed_scale > 0.0 && s.warning_speed_scale <= 1.0) {
            return Err(check.bad("safety.warning_speed_scale", "must be in (0, 1]".into()));
        }
        Ok(())
    }

    fn validate_sensors(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let se = &self.sensors;
        for (key, addr) in [
            ("sensors.tracker.udp_bind", &se.tracker.udp_bind),
            ("sensors.scanner.udp_bind", &se.scanner.udp_bind),
        ] {
            if !addr.is_empty() && addr.parse::<std::net::SocketAddr>().is_err() {
                return Err(check.bad(key, format!("not an address:port: {addr:?}")));
            }
        }
        for (key, v) in [
            ("sensors.base_from_arm", &se.base_from_arm),
            ("sensors.flange_from_scanner", &se.flange_from_scanner),
            ("sensors.marker_from_scanner", &se.marker_from_scanner),
            (
                "sensors.tracker.world_from_tracker",
                &se.tracker.world_from_tracker,
            ),
        ] {
            if !v.iter().all(|x| x.is_finite()) {
                return Err(check.bad(key, "must be six finite numbers".into()));
            }
        }
        check.non_negative("sensors.tracker.latency_ms", se.tracker.latency_ms)?;
        check.positive(
            "sensors.tracker.localise_max_correction_m",
            se.tracker.localise_max_correction_m,
        )?;
        check.non_negative("sensors.scanner.latency_ms", se.scanner.latency_ms)?;
        check.positive(
            "sensors.scanner.max_pose_gap_ms",
            se.scanner.max_pose_gap_ms,
        )?;
        check.positive("sensors.scanner.max_wait_ms", se.scanner.max_wait_ms)?;
        check.non_negative(
            "sensors.scanner.max_extrapolation_ms",
            se.scanner.max_extrapolation_ms,
        )?;
        check.positive("sensors.clock_window_ms", se.clock_window_ms)?;
        Ok(())
    }

    fn validate_pipeline(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let p = &self.pipeline;
        check.positive("pipeline.map_check_max_offset_m", p.map_check_max_offset_m)?;
        check.positive(
            "pipeline.pose_check_max_offset_m",
            p.pose_check_max_offset_m,
        )?;
        check.positive("pipeline.state_rate_hz", p.state_rate_hz)?;
        check.positive("pipeline.voxel_m", p.voxel_m)?;
        check.non_negative("pipeline.min_range_m", p.min_range_m)?;
        if !(p.max_range_m.is_finite() && p.max_range_m > p.min_range_m) {
            return Err(check.bad(
                "pipeline.max_range_m",
                "must exceed pipeline.min_range_m".into(),
            ));
        }
        check.positive("pipeline.isolated_jump_m", p.isolated_jump_m)?;
        if !(1..=64).contains(&p.workers) {
            return Err(check.bad("pipeline.workers", "must be 1..=64".into()));
        }
        if !(1..=4096).contains(&p.queue_depth) {
            return Err(check.bad("pipeline.queue_depth", "must be 1..=4096".into()));
        }
        Ok(())
    }

    fn validate_recording(&self, check: &Checks<'_>) -> Result<(), ConfigError> {
        let r = &self.recording;
        if r.chunk_bytes < 4096 {
            return Err(check.bad("recording.chunk_bytes", "must be >= 4096".into()));
        }
        if r.flush_ms == 0 || r.queue == 0 {
            return Err(check.bad(
                if r.flush_ms == 0 {
                    "recording.flush_ms"
                } else {
                    "recording.queue"
                },
                "must be > 0".into(),
            ));
        }
        Ok(())
    }
}
