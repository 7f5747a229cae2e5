//! The LiDAR survey from a recorded frame log: every LiDAR scan paired with
//! the base pose at its reception time, as the planner's [`SurveyLog`].
//!
//! rt-control records LiDAR scans and robot states (odometry, ~50 Hz) in
//! the same log with host-clock stamps; a scan's `world_from_base` is
//! interpolated between the two robot states that bracket it (linear in
//! x and y, shortest arc in θ). Scans outside the recorded states, or
//! bracketed by states further apart than `max_gap_ns`, are left out and
//! counted: a survey scan with a guessed pose would draw obstacles in the
//! wrong place.
//!
//! ```
//! use mobiscan_algorithms::survey::{survey_from_items, SurveyOptions};
//! use mobiscan_shared::frame::{LidarScanMsg, RobotState};
//! use mobiscan_shared::record::LogItem;
//! let state = |t: u64, x: f64| LogItem::RobotState(RobotState {
//!     host_time_ns: t, world_from_base: [x, 0.0, 0.0], ..RobotState::default()
//! });
//! let mut scan = LidarScanMsg { host_time_ns: 15, count: 3, range_max: 10.0,
//!     angle_min: -1.0, angle_increment: 1.0, ..LidarScanMsg::default() };
//! scan.ranges_mm[..3].copy_from_slice(&[2000, 0, 3500]);
//! let items = vec![state(10, 1.0), LogItem::Lidar(Box::new(scan)), state(20, 2.0)];
//! let (log, report) = survey_from_items(&items, &SurveyOptions::default());
//! assert_eq!(log.scans.len(), 1);
//! assert!((log.scans[0].base_pose[0] - 1.5).abs() < 1e-12);
//! assert_eq!(log.scans[0].ranges, vec![2.0, 0.0, 3.5]);
//! assert_eq!(report.scans_without_pose, 0);
//! ```

use mobiscan_shared::frame::{LidarScanMsg, RobotState};
use mobiscan_shared::mission::{SurveyLog, SurveyScan};
use mobiscan_shared::record::LogItem;

/// Robot states further apart than this do not bracket a scan by default,
/// ns (rt-control publishes them at `pipeline.state_rate_hz`).
pub const DEFAULT_MAX_GAP_NS: u64 = 200_000_000;

/// How scans are paired with poses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurveyOptions {
    /// Robot states further apart than this do not bracket a scan, ns.
    pub max_gap_ns: u64,
    /// Keep every n-th usable scan (1: all).
    pub every: usize,
}

impl Default for SurveyOptions {
    fn default() -> Self {
        Self {
            max_gap_ns: DEFAULT_MAX_GAP_NS,
            every: 1,
        }
    }
}

/// What the conversion found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SurveyReport {
    /// LiDAR scans in the log.
    pub scans_in_log: usize,
    /// Robot states in the log.
    pub robot_states: usize,
    /// Scans kept.
    pub scans_kept: usize,
    /// Scans left out: no bracketing robot states within the gap.
    pub scans_without_pose: usize,
}

/// Pairs the log's LiDAR scans with interpolated base poses.
pub fn survey_from_items(items: &[LogItem], options: &SurveyOptions) -> (SurveyLog, SurveyReport) {
    let mut states: Vec<&RobotState> = items
        .iter()
        .filter_map(|item| match item {
            LogItem::RobotState(s) if s.world_from_base.iter().all(|v| v.is_finite()) => Some(s),
            _ => None,
        })
        .collect();
    states.sort_by_key(|s| s.host_time_ns);
    let scans: Vec<&LidarScanMsg> = items
        .iter()
        .filter_map(|item| match item {
            LogItem::Lidar(scan) => Some(scan.as_ref()),
            _ => None,
        })
        .collect();
    let mut report = SurveyReport {
        scans_in_log: scans.len(),
        robot_states: states.len(),
        ..SurveyReport::default()
    };
    let mut log = SurveyLog::default();
    let mut usable = 0usize;
    for scan in scans {
        let Some(base_pose) = pose_at(&states, scan.host_time_ns, options.max_gap_ns) else {
            report.scans_without_pose += 1;
            continue;
        };
        usable += 1;
        if !(usable - 1).is_multiple_of(options.every.max(1)) {
            continue;
        }
        let count = (scan.count as usize).min(scan.ranges_mm.len());
        log.scans.push(SurveyScan {
            base_pose,
            angle_min: f64::from(scan.angle_min),
            angle_increment: f64::from(scan.angle_increment),
            range_max: f64::from(scan.range_max),
            ranges: scan.ranges_mm[..count]
                .iter()
                .map(|&mm| f64::from(mm) * 1e-3)
                .collect(),
        });
    }
    report.scans_kept = log.scans.len();
    (log, report)
}

/// `world_from_base` at `t`, interpolated between the bracketing states.
fn pose_at(states: &[&RobotState], t: u64, max_gap_ns: u64) -> Option<[f64; 3]> {
    let after = states.partition_point(|s| s.host_time_ns < t);
    let b = states.get(after)?;
    if b.host_time_ns == t {
        return Some(b.world_from_base);
    }
    let a = states.get(after.checked_sub(1)?)?;
    interpolate_base_pose(
        (a.host_time_ns, a.world_from_base),
        (b.host_time_ns, b.world_from_base),
        t,
        max_gap_ns,
    )
}

/// `world_from_base` `[x, y, θ]` at `t` between the states `a` and `b`
/// (times in ns, `a.0 < t < b.0`): linear in x and y, the short way round
/// in θ; `None` when they are more than `max_gap_ns` apart. The survey and
/// the operator's live LiDAR view both place scans with it.
pub fn interpolate_base_pose(
    a: (u64, [f64; 3]),
    b: (u64, [f64; 3]),
    t: u64,
    max_gap_ns: u64,
) -> Option<[f64; 3]> {
    let gap = b.0.checked_sub(a.0)?;
    if gap > max_gap_ns || gap == 0 {
        return None;
    }
    #[allow(clippy::cast_precision_loss)]
    let s = t.saturating_sub(a.0) as f64 / gap as f64;
    let [ax, ay, at] = a.1;
    let [bx, by, bt] = b.1;
    let dt =
        (bt - at + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    Some([ax + s * (bx - ax), ay + s * (by - ay), at + s * dt])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(t: u64, pose: [f64; 3]) -> LogItem {
        LogItem::RobotState(RobotState {
            host_time_ns: t,
            world_from_base: pose,
            ..RobotState::default()
        })
    }

    fn scan(t: u64) -> LogItem {
        LogItem::Lidar(Box::new(LidarScanMsg {
            host_time_ns: t,
            count: 2,
            ..LidarScanMsg::default()
        }))
    }

    #[test]
    fn headings_interpolate_across_the_wrap_and_gaps_drop_scans() {
        let pi = std::f64::consts::PI;
        let items = vec![
            state(0, [0.0, 0.0, pi - 0.1]),
            scan(50),
            state(100, [1.0, 0.0, -pi + 0.1]),
            scan(150),
            state(1_000_000_000, [2.0, 0.0, 0.0]),
            scan(2_000_000_000),
        ];
        let (log, report) = survey_from_items(&items, &SurveyOptions::default());
        assert_eq!(report.scans_in_log, 3);
        assert_eq!(report.scans_kept, 1);
        assert_eq!(report.scans_without_pose, 2);
        let theta = log.scans[0].base_pose[2];
        // Halfway between π − 0.1 and −π + 0.1 the short way round is ±π.
        assert!((theta.abs() - pi).abs() < 1e-9, "{theta}");
        assert!((log.scans[0].base_pose[0] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn every_nth_scan_is_kept() {
        let mut items = vec![state(0, [0.0; 3]), state(1_000, [1.0, 0.0, 0.0])];
        items.extend((1..10).map(|i| scan(i * 100)));
        let options = SurveyOptions {
            every: 3,
            ..SurveyOptions::default()
        };
        let (log, report) = survey_from_items(&items, &options);
        assert_eq!(report.scans_kept, 3);
        assert_eq!(log.scans.len(), 3);
    }
}
