//! The update phase: controlled stops and resets, the mission state
//! machine (steps, stations, sweeps), base localisation from the tracker,
//! and the arm's motions and setpoints.

use super::*;

impl Controller {
    pub(super) fn begin_stop(&mut self, cycle: u64) {
        self.stop = StopState {
            active: true,
            started_cycle: cycle,
            done: false,
            quick: self.report.is_latched(Fault::EStop),
            arm_stop_sent: false,
        };
        self.motion = ArmMotion::Hold;
        self.v_cmd = [0.0; DOF];
        self.phase = Phase::Stopping;
        self.report
            .event(Event::Milestone("controlled stop started", cycle as u32));
    }

    pub(super) fn try_reset(&mut self, now: u64) {
        if !self.report.any_fault() {
            return;
        }
        if !self.stop.done {
            self.report
                .event(Event::Milestone("reset ignored: stop still in progress", 0));
            return;
        }
        let refuse = if !self.estop_ok
            || self
                .estop_ns
                .is_none_or(|t| now.saturating_sub(t) > self.d.estop_timeout_ns)
        {
            Some(Fault::EStop)
        } else if self.arm.timed_out() || self.arm.state_time().is_none() {
            Some(Fault::SerialTimeout)
        } else if self
            .last_scan_ns
            .is_none_or(|t| now.saturating_sub(t) > self.d.lidar_timeout_ns)
        {
            Some(Fault::LidarTimeout)
        } else if self.field.protective >= self.d.min_points {
            Some(Fault::ProtectiveField)
        } else {
            None
        };
        if let Some(f) = refuse {
            self.report.event(Event::ResetRefused(f));
            return;
        }
        self.report.clear_faults();
        self.master.rearm(now);
        self.stop = StopState::default();
        self.shaper.reset();
        self.arm_enabled = false;
        self.step_started = false;
        if self.master.all_healthy(now) {
            self.phase = Phase::Enabling;
        } else {
            // A node is silent, rebooted or left Operational: run the whole
            // bring-up again (it latches a fault if the node stays away).
            self.master.restart();
            self.phase = Phase::BusBringup;
            self.estop_ns = None;
            self.report
                .event(Event::Milestone("reset: bus bring-up restarts", 0));
        }
        if self.arm.state().is_some_and(|s| s.mode == ArmMode::Fault) {
            self.arm.request(Message::ResetFault);
        }
    }

    pub(super) fn all_standstill(&self) -> bool {
        let lost = |node: u8| self.master.node_lost(node);
        self.shaper.at_rest()
            && self
                .drives
                .iter()
                .zip(&self.tracks)
                .all(|(d, t)| lost(d.node()) || d.faulted() || t.speed().abs() < 0.05)
    }

    /// Mission/phase logic; returns the base twist target.
    pub(super) fn advance(&mut self, now: u64, cycle: u64) -> Twist2 {
        match self.phase {
            Phase::BusBringup => {
                if self.master.operational() {
                    self.phase = Phase::Enabling;
                    self.step_t0 = now;
                    self.report
                        .event(Event::Milestone("enabling drives and arm", 0));
                }
                Twist2::default()
            }
            Phase::Enabling => {
                self.enable_arm();
                let drives_on = self.drives.iter().all(Drive402::enabled);
                if drives_on && self.arm_enabled && self.last_scan_ns.is_some() {
                    self.phase = Phase::Running;
                    self.report.event(Event::Milestone(
                        "running mission, steps",
                        self.steps.len() as u32,
                    ));
                }
                Twist2::default()
            }
            Phase::Running => self.run_mission(now, cycle),
            Phase::Done => {
                self.done_cycles += 1;
                if self.opts_exit && self.done_cycles > 50 {
                    self.finished = true;
                }
                Twist2::default()
            }
            Phase::Stopping => {
                if !self.stop.arm_stop_sent && !self.arm.timed_out() {
                    self.arm.request(Message::Stop);
                    self.stop.arm_stop_sent = true;
                }
                if self.stop.quick {
                    self.shaper.reset();
                }
                let elapsed = cycle - self.stop.started_cycle;
                if self.all_standstill() && !self.arm.command_pending() {
                    self.finish_stop(cycle);
                } else if elapsed > self.d.stop_bound {
                    self.report.latch(Fault::StopOverrun, cycle, elapsed as u32);
                    self.shaper.reset();
                    self.finish_stop(cycle);
                }
                Twist2::default()
            }
            Phase::Stopped => {
                self.done_cycles += 1;
                // On quit, end once the drives have been sent "off" a few times.
                if self.quit_requested && self.done_cycles > 5 {
                    self.finished = true;
                }
                let scripted_pending = self.next_scripted < self.scripted.len();
                if self.opts_exit && self.done_cycles > 50 && !scripted_pending {
                    self.finished = true;
                }
                Twist2::default()
            }
        }
    }

    pub(super) fn finish_stop(&mut self, cycle: u64) {
        self.stop.done = true;
        self.arm_enabled = false;
        let n = cycle - self.stop.started_cycle;
        self.metrics.stop_cycles = Some(n);
        self.report.event(Event::StopComplete(n));
        self.phase = Phase::Stopped;
        self.done_cycles = 0;
    }

    pub(super) fn enable_arm(&mut self) {
        if self.arm_enabled || self.arm.command_pending() {
            return;
        }
        let Some(s) = self.arm.state() else { return };
        match s.mode {
            ArmMode::Enabled => {
                if let Some(q) = self.q_meas {
                    self.q_cmd = q;
                    self.v_cmd = [0.0; DOF];
                    self.arm_enabled = true;
                    self.motion = ArmMotion::Hold;
                }
            }
            ArmMode::Disabled | ArmMode::Stopping => self.arm.request(Message::Enable),
            ArmMode::Fault => {}
        }
    }

    pub(super) fn run_mission(&mut self, now: u64, cycle: u64) -> Twist2 {
        if self.paused {
            // Hold: no new step, a zero base target (the shaper ramps down)
            // and the step's own clock frozen so a wait does not run out.
            self.step_t0 = self.step_t0.saturating_add((self.cycle_dt * 1e9) as u64);
            return Twist2::default();
        }
        let Some(step) = self.steps.get(self.step_idx).copied() else {
            self.phase = Phase::Done;
            self.done_cycles = 0;
            self.report
                .event(Event::Milestone("mission complete", self.step_idx as u32));
            return Twist2::default();
        };
        if !self.step_started {
            self.step_started = true;
            self.step_t0 = now;
            self.report.event(Event::StepStarted(self.step_idx as u32));
            match step {
                Step::ArmJoints(q) => {
                    match JointMove::try_new(&self.q_cmd, &q, self.arm_model.limits()) {
                        Some(mv) if self.arm_model.limits().contains(&q) => {
                            self.motion = ArmMotion::Joint { mv, t: 0.0 }
                        }
                        _ => {
                            self.report
                                .latch(Fault::IkFailure, cycle, self.step_idx as u32);
                            return Twist2::default();
                        }
                    }
                }
                Step::ArmLine(p) => {
                    let start = self.arm_model.base_from_flange(&self.q_cmd);
                    let end = Isometry3::from_parts(
                        Translation3::from(Vector3::new(p[0], p[1], p[2])),
                        start.rotation,
                    );
                    match CartesianLine::try_new(
                        &start,
                        &end,
                        self.d.cart_v,
                        self.d.cart_a,
                        self.d.cart_w,
                    ) {
                        Some(line) => {
                            self.motion = ArmMotion::Line { line, t: 0.0 };
                            self.metrics.arm_line_max_deviation_m = 0.0;
                        }
                        None => {
                            self.report
                                .latch(Fault::IkFailure, cycle, self.step_idx as u32);
                            return Twist2::default();
                        }
                    }
                }
                Step::Base(_) | Step::Wait(_) => {}
            }
        }
        let t = (now - self.step_t0) as f64 * 1e-9;
        let (twist, done) = match step {
            Step::Base(goal) => {
                let (tw, at_goal) = self.pose_ctl.command(&self.odo.pose(), &goal);
                let done = at_goal && self.shaper.at_rest() && self.localised(now);
                if done {
                    self.localising = Localising::default();
                    let p = self.odo.pose();
                    self.metrics.base_goal_error_m = (p.x - goal.x).hypot(p.y - goal.y);
                    self.metrics.base_goals_done += 1;
                }
                (tw, done)
            }
            Step::Wait(s) => (Twist2::default(), t >= s),
            Step::ArmJoints(_) | Step::ArmLine(_) => (Twist2::default(), self.arm_motion_done()),
        };
        if done {
            self.report.event(Event::StepDone(self.step_idx as u32));
            self.step_idx += 1;
            self.step_started = false;
        }
        // Inside the warning field the speed limits shrink to a fraction of
        // their maximum. The command is capped, not multiplied: scaling the
        // pose controller's proportional output would also stretch its
        // final approach (the slow exponential tail) by the same factor.
        let scale = if self.field.warning >= self.d.min_points {
            self.d.warning_scale
        } else {
            1.0
        };
        cap_twist(
            twist,
            scale * self.d.max_linear,
            scale * self.d.max_angular,
            self.kin.holonomic(),
        )
    }

    /// At a base goal, standing still: whether odometry agrees with the
    /// tracker (or no fix can be had), so the step may finish. Otherwise
    /// odometry takes the tracker's base pose and the pose controller
    /// finishes the approach from there (at most [`LOCALISE_ATTEMPTS`]
    /// times per station).
    pub(super) fn localised(&mut self, now: u64) -> bool {
        let Some(max_m) = self.d.localise_max_m else {
            return true;
        };
        if self.last_fix.is_none() {
            // No tracker in this run (or not yet seen): nothing to wait for.
            return true;
        }
        let l = &mut self.localising;
        if l.attempts >= LOCALISE_ATTEMPTS {
            return true;
        }
        let rest_since = *l.rest_since.get_or_insert(now);
        let fix = self
            .last_fix
            .filter(|f| f.host_ns >= rest_since + LOCALISE_SETTLE_NS);
        let (Some(fix), Some(q)) = (fix, self.q_meas) else {
            // Keep waiting for a fix taken at rest, but not for ever.
            return now.saturating_sub(rest_since) > LOCALISE_WAIT_NS;
        };
        if !matches!(self.motion, ArmMotion::Hold) {
            return true;
        }
        let base_from_scanner =
            self.d.base_from_arm * self.arm_model.base_from_flange(&q) * self.d.flange_from_scanner;
        let world_from_base = fix.world_from_scanner.to_isometry() * base_from_scanner.inverse();
        let x_axis = world_from_base.rotation * Vector3::x();
        let measured = Pose2 {
            x: world_from_base.translation.x,
            y: world_from_base.translation.y,
            theta: x_axis.y.atan2(x_axis.x),
        };
        let odo = self.odo.pose();
        let (dx, dy) = (measured.x - odo.x, measured.y - odo.y);
        let dtheta = mobiscan_shared::mobile::wrap_angle(measured.theta - odo.theta);
        let distance = dx.hypot(dy);
        let step = self.step_idx as u32;
        l.attempts += 1;
        l.rest_since = None;
        if distance > max_m {
            l.attempts = LOCALISE_ATTEMPTS;
            self.report.event(Event::BaseLocalisationRejected {
                step,
                distance_mm: (distance * 1e3).round() as i32,
            });
            return true;
        }
        // Sub-millimetre agreement: nothing to correct.
        if distance < 5e-4 && dtheta.abs() < 5e-4 {
            return true;
        }
        self.odo.set_pose(measured);
        self.metrics.base_localisations += 1;
        self.metrics.base_localisation_max_m = self.metrics.base_localisation_max_m.max(distance);
        self.report.event(Event::BaseLocalised {
            step,
            dx_mm: (dx * 1e3).round() as i32,
            dy_mm: (dy * 1e3).round() as i32,
            dtheta_mrad: (dtheta * 1e3).round() as i32,
        });
        false
    }

    pub(super) fn arm_motion_done(&mut self) -> bool {
        let (t, duration) = match self.motion {
            ArmMotion::Hold => return true,
            ArmMotion::Joint { mv, t } => (t, mv.duration()),
            ArmMotion::Line { line, t } => (t, line.duration()),
        };
        if t < duration {
            return false;
        }
        let settled = self
            .q_meas
            .is_some_and(|q| q.iter().zip(&self.q_cmd).all(|(a, b)| (a - b).abs() < 2e-4));
        if settled || t > duration + 1.0 {
            if let ArmMotion::Line { line, .. } = self.motion {
                if let Some(q) = self.q_meas {
                    let p = self.arm_model.base_from_flange(&q).translation.vector;
                    self.metrics.arm_line_final_error_m =
                        (p - line.end().translation.vector).norm();
                }
                self.metrics.arm_lines_done += 1;
            }
            self.motion = ArmMotion::Hold;
            self.v_cmd = [0.0; DOF];
            return true;
        }
        false
    }

    /// Advances the arm set-point for this cycle.
    pub(super) fn arm_setpoint(&mut self, cycle: u64) {
        let dt = self.cycle_dt;
        let next = match &mut self.motion {
            ArmMotion::Hold => {
                self.v_cmd = [0.0; DOF];
                return;
            }
            ArmMotion::Joint { mv, t } => {
                *t += dt * self.pace;
                let (q, v) = mv.sample(*t);
                self.q_cmd = q;
                self.v_cmd = v.map(|vi| vi * self.pace);
                return;
            }
            ArmMotion::Line { line, t } => {
                *t += dt * self.pace;
                let line = *line;
                let pose = line.sample(*t);
                if let Some(q) = self.q_meas {
                    let p = self.arm_model.base_from_flange(&q).translation.vector;
                    let dev = line.distance_to_path(&p);
                    if dev > self.metrics.arm_line_max_deviation_m {
                        self.metrics.arm_line_max_deviation_m = dev;
                    }
                }
                self.arm_model.ik(&pose, &self.q_cmd)
            }
        };
        match next {
            Ok(q) => {
                let lim = self.arm_model.limits();
                let jump = (0..DOF)
                    .any(|i| (q[i] - self.q_cmd[i]).abs() > lim.velocity[i] * dt * 1.5 + 1e-9);
                if jump {
                    self.report.latch(Fault::IkFailure, cycle, 1);
                    self.motion = ArmMotion::Hold;
                    self.v_cmd = [0.0; DOF];
                    return;
                }
                for i in 0..DOF {
                    self.v_cmd[i] = (q[i] - self.q_cmd[i]) / dt;
                }
                self.q_cmd = q;
            }
            Err(_) => {
                self.report.latch(Fault::IkFailure, cycle, 2);
                self.motion = ArmMotion::Hold;
                self.v_cmd = [0.0; DOF];
            }
        }
    }
}
