//! The read phase: what the received frames say about the drives and the
//! E-stop, fault monitoring, and odometry from the wheel encoders.

use super::*;

impl Controller {
    pub(super) fn on_tpdo(&mut self, pdo: u8, node: u8, f: &CanFrame, now: u64) {
        if node == self.d.estop_node {
            if pdo == 0 && f.len >= 1 {
                self.estop_ok = f.bytes[0] & 0x01 != 0;
                self.estop_ns = Some(now);
            } else {
                self.report.bad_input(BadInput::BadCanPayload, f.id);
            }
            return;
        }
        let Some(d) = self.drives.iter_mut().find(|d| d.node() == node) else {
            self.report.bad_input(BadInput::UnexpectedNode, f.id);
            return;
        };
        let r = match pdo {
            0 => d.on_tpdo1(f.data(), now),
            1 => d.on_tpdo2(f.data()),
            _ => {
                self.report.bad_input(BadInput::IgnoredCan, f.id);
                return;
            }
        };
        if r.is_err() {
            self.report.bad_input(BadInput::BadCanPayload, f.id);
        }
    }

    pub(super) fn monitor(&mut self, now: u64, cycle: u64) {
        let operational = self.master.operational();
        for d in &self.drives {
            if d.faulted() && operational {
                self.report
                    .latch(Fault::DriveFault, cycle, u32::from(d.node()) << 16);
            }
        }
        if operational && self.phase != Phase::BusBringup {
            let stale = self
                .estop_ns
                .is_none_or(|t| now.saturating_sub(t) > self.d.estop_timeout_ns);
            if !self.estop_ok || stale {
                self.report.latch(Fault::EStop, cycle, u32::from(stale));
            }
        }
        self.arm.check_timeout(now, cycle, &mut self.report);
        if !matches!(self.phase, Phase::BusBringup) {
            let base = self.last_scan_ns.unwrap_or(self.step_t0.min(now));
            if self.last_scan_ns.is_none() && self.phase == Phase::Enabling {
                // Waiting for the first scan is part of enabling.
            } else if now.saturating_sub(base) > self.d.lidar_timeout_ns {
                self.report.latch(Fault::LidarTimeout, cycle, 0);
            }
        }
        if self.arm_enabled
            && matches!(self.phase, Phase::Running | Phase::Done)
            && let Some(q) = self.q_meas
        {
            let err = q
                .iter()
                .zip(&self.q_cmd)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            if err > self.d.max_tracking {
                self.report
                    .latch(Fault::TrackingError, cycle, (err * 1e6) as u32);
            }
        }
    }

    pub(super) fn update_odometry(&mut self, now_ns: u64) {
        if !self.master.operational() {
            return;
        }
        let mut delta = [0.0f64; 4];
        let mut per_role = [0u32; 4];
        let cycle = self.cycles.saturating_sub(1);
        for i in 0..self.drives.len() {
            let fresh = self.drives[i].take_fresh();
            let sample = fresh.then(|| {
                (
                    self.drives[i].position(),
                    f64::from(self.drives[i].velocity()),
                )
            });
            let lim = TrackLimits {
                counts_per_rad: self.d.counts_per_rad,
                dt: self.d.dt,
                max_extrapolation: self.d.max_extrapolation,
                max_wheel_speed: self.d.max_wheel_speed,
            };
            let (d, missing) = self.tracks[i].update(sample, now_ns, &lim);
            if missing > self.d.max_extrapolation {
                self.report.latch(
                    Fault::StaleFeedback,
                    cycle,
                    u32::from(self.drives[i].node()),
                );
            }
            let r = self.roles[i];
            delta[r] += d;
            per_role[r] += 1;
        }
        for r in 0..4 {
            if per_role[r] > 1 {
                delta[r] /= f64::from(per_role[r]);
            }
        }
        self.odo.update(&delta);
    }
}
