//! The scan plan (`PLAN.yaml`): what `processing plan` writes and
//! `rt-control run --plan` executes. Loading validates it (finite numbers,
//! joint limits, station order, continuity of the base paths), so that a
//! hand-edited plan is refused before anything moves.
//!
//! A plan is a list of stations in execution order. Each station has a base
//! path (world `[x, y, theta]` waypoints from the previous station, or from
//! the mission start, ending at the station pose) and arm sweeps. A sweep is
//! one line-scan pass: a joint-space move to `joints[0]`, scanner on, a
//! Cartesian line of the flange to `flange_end_in_arm` (arm base frame,
//! orientation kept; `joints` lists IK waypoints along it), scanner off.
//! [`Plan::to_steps`] spells this out as [`PlanStep`]s.
//!
//! ```
//! use mobiscan_shared::plan::{Plan, PlanStep};
//! let plan = Plan::from_yaml_str(Plan::EXAMPLE_YAML, "example").unwrap();
//! let steps = plan.to_steps();
//! assert!(matches!(steps[0], PlanStep::Base { .. }));
//! assert!(steps.contains(&PlanStep::ScannerOn));
//! let bad = Plan::EXAMPLE_YAML.replace("id: 0", "id: 3");
//! let err = Plan::from_yaml_str(&bad, "edited.yaml").unwrap_err();
//! assert!(err.to_string().contains("stations[0].id"), "{err}");
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{Checks, ConfigError};
use crate::config::{parse_yaml, read_yaml_file};
use crate::kinematics::{Arm, Joints};

/// Plan format version written by this code.
pub const PLAN_VERSION: u32 = 1;

/// Largest joint change between consecutive sweep waypoints, rad: a larger
/// step means an IK branch flip, which a line sweep must never contain.
pub const MAX_WAYPOINT_STEP: f64 = 0.5;

/// Most controller steps one mission may take: a 20 m blade needs a few
/// thousand, an 80 m one tens of thousands. rt-control holds a mission's
/// steps in one allocation made when it loads the mission (the cycle only
/// indexes it), and step indices are `u32` in its events and frame tags;
/// the bound keeps that allocation to tens of MB. [`Plan::validate`]
/// refuses a larger plan, so the planner and the controller agree.
pub const MAX_MISSION_STEPS: usize = 1 << 20;

/// A scan plan.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// Format version ([`PLAN_VERSION`]).
    pub version: u32,
    /// The mission the plan was made for.
    pub mission: String,
    /// The robot configuration the plan was made for.
    pub robot_config: String,
    /// Joint limits the plan was checked against (rad).
    pub joint_limits: PlanJointLimits,
    /// Base pose at the start `[x, y, theta]`.
    pub start: [f64; 3],
    /// Arm joints while the base drives (rad).
    pub home: Joints,
    /// Figures.
    pub summary: PlanSummary,
    /// Stations in execution order.
    pub stations: Vec<Station>,
    /// Where the laser tracker stands, in the order it moves (empty: one
    /// tracker, placed by the robot configuration, sees the whole cell).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tracker_stations: Vec<TrackerStation>,
}

/// One place the laser tracker stands during the mission.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrackerStation {
    /// Position in the plan (0, 1, 2, …).
    pub id: usize,
    /// Where its head is, world, m.
    pub position: [f64; 3],
    /// The reference targets it measures (indices into the mission's
    /// `tracker.targets`).
    pub targets: Vec<usize>,
    /// Predicted 1 σ of its position after the bundle, m.
    pub predicted_sigma_m: f64,
    /// Predicted 1 σ of its rotation after the bundle, rad.
    pub predicted_sigma_rad: f64,
}

/// Joint position limits.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlanJointLimits {
    /// Lower limits, rad.
    pub min: Joints,
    /// Upper limits, rad.
    pub max: Joints,
}

/// Predicted figures.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlanSummary {
    /// Sweeps (views) in the plan.
    pub views: usize,
    /// Stations in the plan.
    pub stations: usize,
    /// Predicted share of the design surface area covered.
    pub predicted_coverage: f64,
    /// The mission's target.
    pub coverage_target: f64,
    /// Smallest share of a sweep's area that another sweep also sees.
    pub min_view_overlap: f64,
    /// Total base path length, m.
    pub base_path_length_m: f64,
    /// Total sweep length, m.
    pub sweep_length_m: f64,
    /// Predicted mission time, s (tracker relocations included).
    pub predicted_time_s: f64,
    /// Tracker stations (0: the robot configuration's one tracker).
    #[serde(default)]
    pub tracker_stations: usize,
    /// Times the tracker moves during the mission.
    #[serde(default)]
    pub tracker_relocations: usize,
}

/// One base station.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Station {
    /// Position in the plan (0, 1, 2, …).
    pub id: usize,
    /// `world_from_base` `[x, y, theta]`.
    pub pose: [f64; 3],
    /// Waypoints from the previous station (or the start), ending at `pose`.
    pub base_path: Vec<[f64; 3]>,
    /// Wait after arriving before the first sweep, s.
    pub settle_s: f64,
    /// Sweeps in execution order.
    pub sweeps: Vec<Sweep>,
    /// The tracker station that follows the scanner here (an index into
    /// the plan's `tracker_stations`; absent with one tracker).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracker_station: Option<usize>,
}

/// One line-scan pass.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Sweep {
    /// Index of the view in the planner's candidate set (for reports).
    pub view: usize,
    /// Joint waypoints visited before the start (e.g. home, where the
    /// direct joint move from the previous sweep would meet the part).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub approach: Vec<Joints>,
    /// IK waypoints along the sweep, first = start, last = end (rad).
    pub joints: Vec<Joints>,
    /// Flange position at the end of the sweep, arm base frame, m.
    pub flange_end_in_arm: [f64; 3],
    /// `world_from_scanner` at the start `[x, y, z, roll, pitch, yaw]`.
    pub world_from_scanner_start: [f64; 6],
    /// `world_from_scanner` at the end.
    pub world_from_scanner_end: [f64; 6],
    /// Sweep speed, m/s.
    pub speed_m_s: f64,
    /// Share of the design surface this sweep sees.
    pub coverage: f64,
}

/// One step of plan execution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlanStep {
    /// Drive the base to a world pose.
    Base {
        /// m.
        x: f64,
        /// m.
        y: f64,
        /// rad.
        theta: f64,
    },
    /// Hold for this many seconds (the base settles).
    Wait(f64),
    /// The base is at station `id`: per-station cloud starts.
    StationStart(usize),
    /// Joint-space move of the arm.
    ArmJoints(Joints),
    /// Scanner on (frames are fused).
    ScannerOn,
    /// Cartesian line of the flange to a position in the arm base frame,
    /// keeping the orientation.
    ArmLine([f64; 3]),
    /// Scanner off.
    ScannerOff,
    /// Station `id` is done: its cloud is complete.
    StationEnd(usize),
}

impl PlanStep {
    /// Whether the controller runs it as a step of its own (it moves or
    /// waits); the scanner switches and station marks become frame tags.
    pub fn is_controller_step(&self) -> bool {
        !matches!(
            self,
            Self::ScannerOn | Self::ScannerOff | Self::StationStart(_) | Self::StationEnd(_)
        )
    }
}

impl Plan {
    /// A small valid plan (two stations), for examples and tests.
    pub const EXAMPLE_YAML: &'static str = r"version: 1
mission: example
robot_config: config/robot.yaml
joint_limits: { min: [-2.9, -2.0, -2.0, -3.0, -2.0, -3.0], max: [2.9, 2.0, 2.6, 3.0, 2.0, 3.0] }
start: [0.0, 0.0, 0.0]
home: [0.0, -0.6, 1.2, 0.0, 0.9, 0.0]
summary: { views: 2, stations: 2, predicted_coverage: 0.5, coverage_target: 0.98, min_view_overlap: 0.2, base_path_length_m: 2.0, sweep_length_m: 0.6, predicted_time_s: 40.0 }
stations:
  - id: 0
    pose: [1.0, 0.0, 0.0]
    base_path: [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    settle_s: 2.0
    sweeps:
      - view: 4
        joints: [[0.0, 0.1, 0.5, 0.0, 0.9, 0.0], [0.1, 0.1, 0.5, 0.0, 0.9, 0.1]]
        flange_end_in_arm: [0.5, 0.05, 0.3]
        world_from_scanner_start: [2.0, 0.0, 0.8, 0.0, 1.57, 0.0]
        world_from_scanner_end: [2.0, 0.3, 0.8, 0.0, 1.57, 0.0]
        speed_m_s: 0.05
        coverage: 0.25
  - id: 1
    pose: [1.0, 1.0, 0.0]
    base_path: [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]
    settle_s: 2.0
    sweeps:
      - view: 9
        joints: [[0.0, 0.1, 0.5, 0.0, 0.9, 0.0], [-0.1, 0.1, 0.5, 0.0, 0.9, -0.1]]
        flange_end_in_arm: [0.5, -0.05, 0.3]
        world_from_scanner_start: [2.0, 1.0, 0.8, 0.0, 1.57, 0.0]
        world_from_scanner_end: [2.0, 1.3, 0.8, 0.0, 1.57, 0.0]
        speed_m_s: 0.05
        coverage: 0.25
";

    /// Loads and validates a plan file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = read_yaml_file(path)?;
        Self::from_yaml_str(&text, &path.display().to_string())
    }

    /// Parses and validates YAML text; `file` names it in errors.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn from_yaml_str(text: &str, file: &str) -> Result<Self, ConfigError> {
        let plan: Self = parse_yaml(text, file)?;
        plan.validate(file)?;
        Ok(plan)
    }

    /// The plan as YAML.
    ///
    /// # Errors
    /// When serialisation fails (it does not for finite plans).
    pub fn to_yaml(&self) -> Result<String, serde_saphyr::SerializeError> {
        serde_saphyr::to_string(self)
    }

    /// Checks the plan's internal consistency; `file` names it in errors.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first offending key.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        // Keys built at run time (`stations[3].sweeps[1].joints[2]`).
        let check = Checks::new(file);
        let bad = |key: String, message: String| check.bad(&key, message);
        let finite = |key: String, v: &[f64]| check.finite(&key, v);
        if self.version != PLAN_VERSION {
            return Err(bad(
                "version".into(),
                format!(
                    "is {}, this build reads {PLAN_VERSION}: re-run `processing plan`",
                    self.version
                ),
            ));
        }
        let lim = &self.joint_limits;
        finite("joint_limits.min".into(), &lim.min)?;
        finite("joint_limits.max".into(), &lim.max)?;
        if let Some(j) = (0..6).find(|&j| lim.min[j] > lim.max[j]) {
            return Err(bad(
                format!("joint_limits.min[{j}]"),
                "exceeds joint_limits.max".into(),
            ));
        }
        finite("start".into(), &self.start)?;
        lim.check_holds(&check, "home", &self.home)?;
        let s = &self.summary;
        for (key, v) in [
            ("summary.predicted_coverage", s.predicted_coverage),
            ("summary.coverage_target", s.coverage_target),
            ("summary.min_view_overlap", s.min_view_overlap),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(bad(
                    key.into(),
                    format!("must be a share in [0, 1], got {v}"),
                ));
            }
        }
        for (key, v) in [
            ("summary.base_path_length_m", s.base_path_length_m),
            ("summary.sweep_length_m", s.sweep_length_m),
            ("summary.predicted_time_s", s.predicted_time_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(
                    key.into(),
                    format!("must be a non-negative number, got {v}"),
                ));
            }
        }
        if self.stations.is_empty() {
            return Err(bad("stations".into(), "the plan has no stations".into()));
        }
        let needed = self.controller_steps();
        if needed > MAX_MISSION_STEPS {
            return Err(bad(
                "stations".into(),
                format!(
                    "the plan needs {needed} controller steps, at most {MAX_MISSION_STEPS} run: split the mission"
                ),
            ));
        }
        if s.stations != self.stations.len() {
            return Err(bad(
                "summary.stations".into(),
                format!(
                    "says {} but the plan lists {} stations",
                    s.stations,
                    self.stations.len()
                ),
            ));
        }
        let views: usize = self.stations.iter().map(|st| st.sweeps.len()).sum();
        if s.views != views {
            return Err(bad(
                "summary.views".into(),
                format!("says {} but the plan lists {views} sweeps", s.views),
            ));
        }
        let mut previous = self.start;
        for (i, st) in self.stations.iter().enumerate() {
            let key = |rest: &str| format!("stations[{i}].{rest}");
            if st.id != i {
                return Err(bad(
                    key("id"),
                    format!(
                        "is {} but stations must be numbered 0, 1, 2, … in execution order (expected {i})",
                        st.id
                    ),
                ));
            }
            finite(key("pose"), &st.pose)?;
            if !(st.settle_s.is_finite() && st.settle_s >= 0.0) {
                return Err(bad(key("settle_s"), "must be a non-negative number".into()));
            }
            let (Some(first), Some(last)) = (st.base_path.first(), st.base_path.last()) else {
                return Err(bad(key("base_path"), "needs at least one waypoint".into()));
            };
            for (k, w) in st.base_path.iter().enumerate() {
                finite(key(&format!("base_path[{k}]")), w)?;
            }
            if planar_gap(first, &previous) > 1e-3 {
                return Err(bad(
                    key("base_path[0]"),
                    format!(
                        "starts at ({:.3}, {:.3}) but the base is at ({:.3}, {:.3}) (previous station or start): the path must continue from there",
                        first[0], first[1], previous[0], previous[1]
                    ),
                ));
            }
            if planar_gap(last, &st.pose) > 1e-3 || angle_gap(last[2], st.pose[2]) > 1e-3 {
                return Err(bad(key("base_path"), "must end at the station pose".into()));
            }
            if st.sweeps.is_empty() {
                return Err(bad(
                    key("sweeps"),
                    "a station needs at least one sweep".into(),
                ));
            }
            for (k, sw) in st.sweeps.iter().enumerate() {
                sw.validate(&check, lim, &format!("stations[{i}].sweeps[{k}]"))?;
            }
            match (st.tracker_station, self.tracker_stations.len()) {
                (None, 0) => {}
                (Some(t), n) if t < n => {}
                (Some(t), n) => {
                    return Err(bad(
                        key("tracker_station"),
                        format!("is {t} but the plan lists {n} tracker stations"),
                    ));
                }
                (None, _) => {
                    return Err(bad(
                        key("tracker_station"),
                        "is missing: the plan lists tracker stations, so each station names the one that follows it".into(),
                    ));
                }
            }
            previous = st.pose;
        }
        for (i, t) in self.tracker_stations.iter().enumerate() {
            let key = |rest: &str| format!("tracker_stations[{i}].{rest}");
            if t.id != i {
                return Err(bad(key("id"), format!("is {} (expected {i})", t.id)));
            }
            finite(key("position"), &t.position)?;
            if t.targets.len() < 3 {
                return Err(bad(
                    key("targets"),
                    "a tracker station needs at least 3 reference targets".into(),
                ));
            }
        }
        let relocations = tracker_relocations(&self.stations);
        if s.tracker_stations != self.tracker_stations.len() || s.tracker_relocations != relocations
        {
            return Err(bad(
                "summary.tracker_relocations".into(),
                format!(
                    "says {} tracker stations and {} relocations but the plan has {} and {relocations}",
                    s.tracker_stations,
                    s.tracker_relocations,
                    self.tracker_stations.len()
                ),
            ));
        }
        Ok(())
    }

    /// Checks the plan against the arm that will run it: its joint limits
    /// must hold every waypoint and the sweep ends must match forward
    /// kinematics (within 5 mm).
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first offending key.
    pub fn check_arm(&self, arm: &Arm, file: &str) -> Result<(), ConfigError> {
        let bad = |key: String, message: String| ConfigError::Invalid {
            file: file.to_string(),
            key,
            message,
        };
        let limits = arm.limits();
        for (i, st) in self.stations.iter().enumerate() {
            for (k, sw) in st.sweeps.iter().enumerate() {
                for (w, q) in sw.joints.iter().enumerate() {
                    if !limits.contains(q) {
                        return Err(bad(
                            format!("stations[{i}].sweeps[{k}].joints[{w}]"),
                            "is outside this robot's joint limits: re-plan with its configuration"
                                .into(),
                        ));
                    }
                }
                if let Some(q) = sw.joints.last() {
                    let end = arm.base_from_flange(q).translation.vector;
                    let e = sw.flange_end_in_arm;
                    let gap =
                        ((end.x - e[0]).powi(2) + (end.y - e[1]).powi(2) + (end.z - e[2]).powi(2))
                            .sqrt();
                    if gap > 5e-3 {
                        return Err(bad(
                            format!("stations[{i}].sweeps[{k}].flange_end_in_arm"),
                            format!(
                                "is {gap:.3} m from where the last waypoint puts the flange: re-plan with this robot's configuration"
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// How many steps the controller runs for this plan: those of
    /// [`Plan::to_steps`] that move or wait (the scanner switches and
    /// station marks become frame tags, not steps).
    pub fn controller_steps(&self) -> usize {
        self.to_steps()
            .iter()
            .filter(|s| s.is_controller_step())
            .count()
    }

    /// The plan as execution steps: per station, the base path, a settle
    /// wait, then per sweep a joint move to its start, scanner on, the line,
    /// scanner off; the arm returns to `home` before the base drives on.
    pub fn to_steps(&self) -> Vec<PlanStep> {
        let mut steps = Vec::new();
        for st in &self.stations {
            // The first waypoint is where the base already is.
            for w in st.base_path.iter().skip(1) {
                steps.push(PlanStep::Base {
                    x: w[0],
                    y: w[1],
                    theta: w[2],
                });
            }
            if st.base_path.len() == 1 {
                steps.push(PlanStep::Base {
                    x: st.pose[0],
                    y: st.pose[1],
                    theta: st.pose[2],
                });
            }
            steps.push(PlanStep::Wait(st.settle_s));
            steps.push(PlanStep::StationStart(st.id));
            for sw in &st.sweeps {
                for q in &sw.approach {
                    steps.push(PlanStep::ArmJoints(*q));
                }
                if let Some(q) = sw.joints.first() {
                    steps.push(PlanStep::ArmJoints(*q));
                }
                steps.push(PlanStep::ScannerOn);
                steps.push(PlanStep::ArmLine(sw.flange_end_in_arm));
                steps.push(PlanStep::ScannerOff);
            }
            steps.push(PlanStep::ArmJoints(self.home));
            steps.push(PlanStep::StationEnd(st.id));
        }
        steps
    }
}

impl PlanJointLimits {
    /// `q` (the joints at `key`) must be finite and within the limits.
    fn check_holds(&self, check: &Checks<'_>, key: &str, q: &Joints) -> Result<(), ConfigError> {
        check.finite(key, q)?;
        match (0..6).find(|&j| q[j] < self.min[j] - 1e-9 || q[j] > self.max[j] + 1e-9) {
            Some(j) => Err(check.bad(
                &format!("{key}[{j}]"),
                format!(
                    "{:.4} rad is outside the joint limits {:.4}..{:.4}",
                    q[j], self.min[j], self.max[j]
                ),
            )),
            None => Ok(()),
        }
    }
}

impl Sweep {
    /// The sweep at `prefix` (`stations[i].sweeps[k]`): its waypoints within
    /// `lim` and continuous, its poses finite, speed and share in range.
    fn validate(
        &self,
        check: &Checks<'_>,
        lim: &PlanJointLimits,
        prefix: &str,
    ) -> Result<(), ConfigError> {
        let key = |rest: &str| format!("{prefix}.{rest}");
        if self.joints.len() < 2 {
            return Err(check.bad(&key("joints"), "needs a start and an end waypoint".into()));
        }
        for (w, q) in self.approach.iter().enumerate() {
            lim.check_holds(check, &key(&format!("approach[{w}]")), q)?;
        }
        for (w, q) in self.joints.iter().enumerate() {
            lim.check_holds(check, &key(&format!("joints[{w}]")), q)?;
        }
        for (w, pair) in self.joints.windows(2).enumerate() {
            let step = (0..6)
                .map(|j| (pair[1][j] - pair[0][j]).abs())
                .fold(0.0, f64::max);
            if step > MAX_WAYPOINT_STEP {
                return Err(check.bad(
                    &key(&format!("joints[{}]", w + 1)),
                    format!(
                        "jumps {step:.3} rad from the previous waypoint (at most {MAX_WAYPOINT_STEP}): a sweep is one continuous line"
                    ),
                ));
            }
        }
        check.finite(&key("flange_end_in_arm"), &self.flange_end_in_arm)?;
        check.finite(
            &key("world_from_scanner_start"),
            &self.world_from_scanner_start,
        )?;
        check.finite(&key("world_from_scanner_end"), &self.world_from_scanner_end)?;
        if !(self.speed_m_s.is_finite() && self.speed_m_s > 0.0 && self.speed_m_s <= 1.0) {
            return Err(check.bad(&key("speed_m_s"), "must be in (0, 1] m/s".into()));
        }
        if !(self.coverage.is_finite() && (0.0..=1.0).contains(&self.coverage)) {
            return Err(check.bad(&key("coverage"), "must be a share in [0, 1]".into()));
        }
        Ok(())
    }
}

/// How many times the tracker moves along `stations` (in execution order):
/// once between two stations followed by different tracker stations.
pub fn tracker_relocations(stations: &[Station]) -> usize {
    stations
        .windows(2)
        .filter(|w| w[0].tracker_station != w[1].tracker_station)
        .count()
}

fn planar_gap(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn angle_gap(a: f64, b: f64) -> f64 {
    crate::mobile::wrap_angle(a - b).abs()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> Plan {
        Plan::from_yaml_str(Plan::EXAMPLE_YAML, "example").unwrap()
    }

    #[test]
    fn round_trips_through_yaml() {
        let plan = example();
        let text = plan.to_yaml().unwrap();
        assert_eq!(Plan::from_yaml_str(&text, "again").unwrap(), plan);
    }

    #[test]
    fn hand_edits_are_refused_naming_the_key() {
        let cases = [
            (
                "predicted_coverage: 0.5",
                "predicted_coverage: 1.5",
                "summary.predicted_coverage",
            ),
            (
                "[0.1, 0.1, 0.5, 0.0, 0.9, 0.1]",
                "[0.1, 0.1, 3.5, 0.0, 0.9, 0.1]",
                "stations[0].sweeps[0].joints[1][2]",
            ),
            (
                "base_path: [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]",
                "base_path: [[5.0, 0.0, 0.0], [1.0, 1.0, 0.0]]",
                "stations[1].base_path[0]",
            ),
            ("views: 2", "views: 3", "summary.views"),
            (
                "speed_m_s: 0.05\n        coverage: 0.25\n  - id: 1",
                "speed_m_s: .nan\n        coverage: 0.25\n  - id: 1",
                "stations[0].sweeps[0].speed_m_s",
            ),
            (
                "settle_s: 2.0\n    sweeps:\n      - view: 4",
                "settle_s: 2.0\n    colour: red\n    sweeps:\n      - view: 4",
                "stations[0]",
            ),
            ("version: 1", "version: 7", "version"),
        ];
        for (from, to, key) in cases {
            let text = Plan::EXAMPLE_YAML.replacen(from, to, 1);
            assert_ne!(text, Plan::EXAMPLE_YAML, "{from}");
            let err = Plan::from_yaml_str(&text, "edited.yaml").unwrap_err();
            let msg = err.to_string();
            assert!(msg.starts_with("edited.yaml: key `"), "{msg}");
            assert!(msg.contains(key), "{key}: {msg}");
        }
    }

    #[test]
    fn steps_follow_the_plan() {
        let steps = example().to_steps();
        let starts: Vec<usize> = steps
            .iter()
            .filter_map(|s| match s {
                PlanStep::StationStart(i) => Some(*i),
                _ => None,
            })
            .collect();
        assert_eq!(starts, vec![0, 1]);
        let on = steps.iter().filter(|s| **s == PlanStep::ScannerOn).count();
        assert_eq!(on, 2);
        assert_eq!(
            steps[0],
            PlanStep::Base {
                x: 1.0,
                y: 0.0,
                theta: 0.0
            }
        );
    }
}
