//! LiDAR safety fields: the protective field (footprint + margin, stretched
//! along the direction of travel by the stopping distance at the current
//! speed) and the warning field (further out, for a speed reduction).
//!
//! ```
//! use mobiscan_rt_control::safety::{FieldCheck, Fields};
//! use mobiscan_shared::lidar::LidarScan;
//! let fields = Fields { half_length: 0.5, half_width: 0.35, protective_margin: 0.15, reaction_time: 0.1,
//!     stop_decel: 2.0, warning_margin: 0.5, warning_time: 1.0, min_range: 0.05, base_from_lidar: [0.45, 0.0, 0.0] };
//! let mut scan = LidarScan::empty();
//! scan.count = 1;
//! scan.ranges_mm[0] = 350; // 0.35 m ahead of the LiDAR: 0.8 m from the base origin
//! let at_rest = fields.check(&scan, 0.0, 0.0);
//! assert_eq!(at_rest, FieldCheck { protective: 0, warning: 1 });
//! let fast = fields.check(&scan, 0.8, 0.0);
//! assert_eq!(fast.protective, 1);
//! ```

use mobiscan_shared::lidar::LidarScan;

/// Field geometry.
#[derive(Debug, Clone, Copy)]
pub struct Fields {
    /// Half footprint length, m.
    pub half_length: f64,
    /// Half footprint width, m.
    pub half_width: f64,
    /// m.
    pub protective_margin: f64,
    /// s.
    pub reaction_time: f64,
    /// m/s².
    pub stop_decel: f64,
    /// m beyond the protective field.
    pub warning_margin: f64,
    /// s of extra look-ahead.
    pub warning_time: f64,
    /// Returns closer than this are ignored, m.
    pub min_range: f64,
    /// LiDAR pose on the base (x, y, yaw).
    pub base_from_lidar: [f64; 3],
}

/// Returns counted inside each field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FieldCheck {
    /// Inside the protective field.
    pub protective: u16,
    /// Inside the warning field (includes protective ones).
    pub warning: u16,
}

fn in_swept_rect(px: f64, py: f64, hx: f64, hy: f64, ux: f64, uy: f64, ext: f64) -> bool {
    let inside = |x: f64, y: f64| x.abs() <= hx && y.abs() <= hy;
    if inside(px, py) {
        return true;
    }
    if ext <= 0.0 {
        return false;
    }
    let spacing = 0.5 * hx.min(hy);
    let n = ((ext / spacing).ceil() as usize).clamp(1, 64);
    (1..=n).any(|k| {
        let t = ext * k as f64 / n as f64;
        inside(px - t * ux, py - t * uy)
    })
}

impl Fields {
    /// Stopping distance (m) at speed `v` (m/s).
    pub fn protective_extension(&self, v: f64) -> f64 {
        let v = v.abs();
        v * self.reaction_time + v * v / (2.0 * self.stop_decel)
    }

    /// Counts scan returns inside the fields for base velocity (vx, vy).
    pub fn check(&self, scan: &LidarScan, vx: f64, vy: f64) -> FieldCheck {
        let speed = vx.hypot(vy);
        let (ux, uy) = if speed > 1e-6 {
            (vx / speed, vy / speed)
        } else {
            (1.0, 0.0)
        };
        let ext_p = self.protective_extension(speed);
        let ext_w = ext_p + speed * self.warning_time;
        let hx_p = self.half_length + self.protective_margin;
        let hy_p = self.half_width + self.protective_margin;
        let hx_w = hx_p + self.warning_margin;
        let hy_w = hy_p + self.warning_margin;
        let [lx, ly, lyaw] = self.base_from_lidar;
        let (sy, cy) = lyaw.sin_cos();
        let mut out = FieldCheck::default();
        let count = usize::from(scan.count).min(scan.ranges_mm.len());
        let rmax = f64::from(scan.range_max);
        for i in 0..count {
            let mm = scan.ranges_mm[i];
            if mm == 0 {
                continue;
            }
            let r = f64::from(mm) * 1e-3;
            if r < self.min_range || r > rmax {
                continue;
            }
            let a = f64::from(scan.angle(i));
            let (sa, ca) = a.sin_cos();
            let (xl, yl) = (r * ca, r * sa);
            let px = lx + cy * xl - sy * yl;
            let py = ly + sy * xl + cy * yl;
            if in_swept_rect(px, py, hx_w, hy_w, ux, uy, ext_w) {
                out.warning = out.warning.saturating_add(1);
                if in_swept_rect(px, py, hx_p, hy_p, ux, uy, ext_p) {
                    out.protective = out.protective.saturating_add(1);
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields() -> Fields {
        Fields {
            half_length: 0.5,
            half_width: 0.35,
            protective_margin: 0.15,
            reaction_time: 0.1,
            stop_decel: 2.0,
            warning_margin: 0.5,
            warning_time: 1.0,
            min_range: 0.05,
            base_from_lidar: [0.0, 0.0, 0.0],
        }
    }

    fn scan_at(angle: f32, range_m: f32) -> LidarScan {
        let mut s = LidarScan::empty();
        s.count = 1;
        s.angle_min = angle;
        s.ranges_mm[0] = (range_m * 1000.0) as u16;
        s
    }

    #[test]
    fn field_grows_along_travel_only() {
        let f = fields();
        // 1.0 m ahead: outside the static field (0.65 m), inside at 1 m/s
        // (0.65 + 0.1 + 0.25 = 1.0).
        assert_eq!(f.check(&scan_at(0.0, 0.95), 0.0, 0.0).protective, 0);
        assert_eq!(f.check(&scan_at(0.0, 0.95), 1.0, 0.0).protective, 1);
        // Behind the base is not stretched when driving forward.
        assert_eq!(
            f.check(&scan_at(core::f32::consts::PI, 0.95), 1.0, 0.0)
                .protective,
            0
        );
        // Sideways travel (mecanum) stretches sideways.
        assert_eq!(
            f.check(&scan_at(core::f32::consts::FRAC_PI_2, 0.8), 0.0, 1.0)
                .protective,
            1
        );
        // Too-close returns (own structure) and no-returns are ignored.
        assert_eq!(
            f.check(&scan_at(0.0, 0.01), 0.0, 0.0),
            FieldCheck::default()
        );
        assert_eq!(f.check(&scan_at(0.0, 0.0), 0.0, 0.0), FieldCheck::default());
    }

    #[test]
    fn warning_contains_protective() {
        let f = fields();
        for i in 0..200 {
            let r = 0.3 + 0.02 * f32::from(i as u8);
            for v in [0.0, 0.4, 0.8] {
                let c = f.check(&scan_at(0.3, r), v, 0.0);
                assert!(c.warning >= c.protective);
            }
        }
    }
}
