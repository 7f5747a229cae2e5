//! The write phase: the drives' RPDOs and SYNC, and the arm's frame, from
//! the twist the update phase chose.

use super::*;

impl Controller {
    pub(super) fn write_outputs(
        &mut self,
        target: &Twist2,
        now: u64,
        cycle: u64,
        tx: &mut TxQueue,
        out: &mut CycleOutput,
    ) {
        // Base: shape the twist, then wheel speeds.
        let stopping = self.phase == Phase::Stopping || self.phase == Phase::Stopped;
        let shaped = if stopping {
            self.shaper.step(
                &Twist2::default(),
                self.d.stop_decel,
                self.d.stop_decel,
                self.d.dt,
            )
        } else if self.phase == Phase::Running {
            self.shaper
                .step(target, self.d.lin_accel, self.d.ang_accel, self.d.dt)
        } else {
            self.shaper.reset();
            Twist2::default()
        };
        let mut w = self.kin.wheel_speeds(&shaped);
        let peak = w.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if peak > self.d.max_wheel_speed {
            let s = self.d.max_wheel_speed / peak;
            w.iter_mut().for_each(|v| *v *= s);
        }
        if peak.is_finite() && peak > self.metrics.max_wheel_cmd_rad_s {
            self.metrics.max_wheel_cmd_rad_s = peak.min(self.d.max_wheel_speed);
        }
        let request = if self.stop.quick {
            DriveRequest::QuickStop
        } else if self.stop.done || self.phase == Phase::BusBringup {
            DriveRequest::Off
        } else if self.report.is_latched(Fault::EStop) {
            DriveRequest::QuickStop
        } else {
            DriveRequest::Enable
        };
        if self.master.operational() {
            for i in 0..self.drives.len() {
                let r = if self.drives[i].faulted() && self.report.any_fault() {
                    DriveRequest::Off
                } else {
                    request
                };
                let cw = self.drives[i].controlword(r);
                let rad_s = if self.drives[i].enabled() && r == DriveRequest::Enable {
                    w[self.roles[i]]
                } else {
                    0.0
                };
                self.wheel_cmd[i] = rad_s;
                let counts = rad_s * self.d.counts_per_rad;
                let counts = if counts.is_finite() {
                    counts.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
                } else {
                    self.report
                        .latch(Fault::BadCommand, cycle, u32::from(self.drives[i].node()));
                    0
                };
                let _ = out.can.push(self.drives[i].rpdo1(cw, counts));
            }
        }
        for f in tx.iter() {
            let _ = out.can.push(*f);
        }
        tx.clear();
        let _ = out.can.push(sync());
        // Arm. Once enabled it gets a setpoint every cycle, holding still
        // while the drives are still enabling: an arm controller disables
        // itself when its setpoints stop (the simulator's after 60 ms), and
        // bringing up four drives can take longer than that.
        let stream = self.arm_enabled
            && matches!(self.phase, Phase::Enabling | Phase::Running | Phase::Done)
            && !self.report.any_fault();
        let target = if stream {
            self.arm_setpoint(cycle);
            let mut t = JointTarget::default();
            let mut ok = true;
            for i in 0..DOF {
                match (rad_to_urad(self.q_cmd[i]), rad_to_urad(self.v_cmd[i])) {
                    (Some(p), Some(v)) => {
                        t.position_urad[i] = p;
                        t.velocity_urad_s[i] = v;
                    }
                    _ => ok = false,
                }
            }
            if ok {
                Some(t)
            } else {
                self.report.latch(Fault::BadCommand, cycle, 0x100);
                None
            }
        } else {
            None
        };
        self.arm
            .emit(now, target.as_ref(), &mut out.arm, &mut self.report, cycle);
    }
}
