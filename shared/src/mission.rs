//! The mission file (`config/missions/*.yaml`): what to scan, where it is,
//! with which scanner and robot, in which cell; validated on load with
//! errors that name the key (`docs/planning.md` documents every key).
//!
//! Units are metres, radians and seconds unless a key says otherwise
//! (`max_incidence_deg`). Unknown keys are errors. Relative paths resolve
//! against the folder holding the mission file; a path starting with
//! `data:` resolves against the test-data root ([`crate::data::DataDir`]:
//! `$MOBISCAN_DATA`, default `../shared/data`).
//!
//! ```
//! use mobiscan_shared::mission::{Mission, ModelSource};
//! let yaml = r#"
//! part: { model: { builtin: blade }, pose: [2.0, 0.0, 1.1, 0.0, 1.5707963, 0.0] }
//! scanner: { standoff: 0.3, line_length: 0.2, depth_of_field: 0.15, max_incidence_deg: 60, point_spacing: 0.001 }
//! robot: { config: ../robot.yaml }
//! cell: { min: [-1.0, -3.0], max: [5.0, 3.0], start: [0.0, -2.0, 0.0] }
//! "#;
//! let mission = Mission::from_yaml_str(yaml, "example.yaml", ".".as_ref()).unwrap();
//! assert!(matches!(mission.part.model, ModelSource::Builtin(_)));
//! let err = Mission::from_yaml_str(&yaml.replace("standoff", "stand_off"), "bad.yaml", ".".as_ref()).unwrap_err();
//! assert!(err.to_string().contains("scanner"), "{err}");
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::{Checks, ConfigError, parse_yaml, read_yaml_file};

/// A whole mission.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Mission {
    /// A name for logs and the plan (default: the file stem).
    #[serde(default)]
    pub name: String,
    /// The component: design model and approximate pose.
    pub part: PartSpec,
    /// Inspection tolerances and how well the part's pose is known.
    #[serde(default)]
    pub tolerances: Tolerances,
    /// The line scanner.
    pub scanner: ScannerModel,
    /// The robot (configuration file plus planning margins).
    pub robot: RobotSpec,
    /// The cell: bounds, start pose, known fixtures.
    pub cell: CellSpec,
    /// The LiDAR survey that builds the occupancy grid.
    #[serde(default)]
    pub survey: SurveySpec,
    /// Coverage planning parameters.
    #[serde(default)]
    pub planning: PlanningSpec,
    /// Optional base stations to prefer (`[x, y, theta]` in the world).
    #[serde(default)]
    pub stations: Vec<[f64; 3]>,
    /// The laser tracker's range, line of sight and the cell's reference
    /// targets: with it the planner chooses where the tracker stands and
    /// when it moves; without it one tracker sees the whole cell.
    #[serde(default)]
    pub tracker: Option<TrackerSpec>,
    /// Where results go.
    #[serde(default)]
    pub outputs: Outputs,
    /// The folder relative paths resolve against (set by the loader).
    #[serde(skip)]
    pub base_dir: PathBuf,
}

/// The component.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PartSpec {
    /// Design model: `{ builtin: blade }` (the 2 m section), `{ blade:
    /// { span: 20, chord: [1.8, 0.5], ... } }` (a blade of any size) or
    /// `{ file: PATH.stl|PATH.obj }`.
    pub model: ModelSource,
    /// Model units to metres (e.g. 0.001 for a model in millimetres).
    #[serde(default = "one")]
    pub scale: f64,
    /// `world_from_part` as `[x, y, z, roll, pitch, yaw]` (m, rad, fixed
    /// axes x, y, z), applied after scaling.
    pub pose: [f64; 6],
}

/// Where the design model comes from.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum ModelSource {
    /// A generated part (no file needed).
    Builtin(BuiltinPart),
    /// The built-in blade with its size and shape given.
    Blade(BladeParams),
    /// An STL or OBJ file.
    File(String),
}

/// The built-in blade's shape: NACA four-digit aerofoils stacked along the
/// span (model +z), chord along model x, linear taper, twist and thickness
/// from root to tip. Every key defaults to the 2 m demo section's value.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BladeParams {
    /// Span, m.
    pub span: f64,
    /// Chord at the root and at the tip, m.
    pub chord: [f64; 2],
    /// Twist at the root and at the tip about the span axis, degrees.
    pub twist_deg: [f64; 2],
    /// Thickness as a fraction of the chord at the root and at the tip.
    pub thickness: [f64; 2],
    /// Maximum camber as a fraction of the chord (NACA "m").
    pub camber: f64,
    /// Position of the maximum camber as a fraction of the chord (NACA "p").
    pub camber_position: f64,
    /// Spacing of the aerofoil sections along the span, m (the model is
    /// ruled between sections).
    pub section_spacing: f64,
}

impl Default for BladeParams {
    fn default() -> Self {
        Self {
            span: 2.0,
            chord: [0.8, 0.5],
            twist_deg: [12.0, 2.0],
            thickness: [0.24, 0.15],
            camber: 0.04,
            camber_position: 0.4,
            section_spacing: 0.05,
        }
    }
}

impl ModelSource {
    /// The blade's shape when the model is a built-in blade.
    pub fn blade(&self) -> Option<BladeParams> {
        match self {
            Self::Builtin(BuiltinPart::Blade) => Some(BladeParams::default()),
            Self::Blade(params) => Some(params.clone()),
            Self::File(_) => None,
        }
    }
}

/// Generated parts.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum BuiltinPart {
    /// The 2 m wind-turbine blade section (NACA profiles, twist, taper).
    Blade,
}

/// The laser tracker as the planner sees it: how far and from where it can
/// follow the scanner's marker, and the fixed reference targets (cell
/// monuments) every tracker station measures to tie itself into the world.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrackerSpec {
    /// Longest distance at which the tracker follows the marker in 6 DoF, m.
    pub range: f64,
    /// Shortest such distance, m.
    #[serde(default = "default_tracker_min_range")]
    pub min_range: f64,
    /// Height of the tracker's head on its stand, m.
    #[serde(default = "default_tracker_height")]
    pub height: f64,
    /// Spacing of the candidate tracker positions on the floor, m.
    #[serde(default = "default_tracker_spacing")]
    pub candidate_spacing: f64,
    /// How far the stand keeps from the robot's stations and paths and from
    /// the part, m.
    #[serde(default = "default_tracker_keep_out")]
    pub keep_out: f64,
    /// Reference targets each tracker station must measure.
    #[serde(default = "default_tracker_min_targets")]
    pub min_targets: usize,
    /// Moving the tracker and measuring the targets again, s (an operator
    /// step on the real cell).
    #[serde(default = "default_tracker_relocation_s")]
    pub relocation_s: f64,
    /// The reference targets' nominal positions `[x, y, z]` in the world
    /// (known to a few mm; the bundle finds where they really are).
    pub targets: Vec<[f64; 3]>,
}

fn default_tracker_min_range() -> f64 {
    1.5
}
fn default_tracker_height() -> f64 {
    1.7
}
fn default_tracker_spacing() -> f64 {
    1.0
}
fn default_tracker_keep_out() -> f64 {
    1.0
}
fn default_tracker_min_targets() -> usize {
    6
}
fn default_tracker_relocation_s() -> f64 {
    600.0
}

/// Tolerances.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Tolerances {
    /// Allowed surface deviation for the inspection, m.
    pub surface: f64,
    /// How far the real part may sit from `part.pose`, m: the arm keeps
    /// this much extra clearance and the base keeps out of this margin.
    pub placement: f64,
}

impl Default for Tolerances {
    fn default() -> Self {
        Self {
            surface: 0.5e-3,
            placement: 0.03,
        }
    }
}

/// The line scanner.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScannerModel {
    /// Distance from the scanner origin to the middle of the measuring
    /// range along its optical axis (+z of the scanner frame), m.
    pub standoff: f64,
    /// Laser-line length at the stand-off (along scanner x), m.
    pub line_length: f64,
    /// Depth of field centred on the stand-off, m.
    pub depth_of_field: f64,
    /// Largest angle between the beam and the surface normal, degrees.
    pub max_incidence_deg: f64,
    /// Point spacing along the line at the stand-off, m.
    pub point_spacing: f64,
    /// Length of one sweep (a line-scan pass along scanner y), m.
    #[serde(default = "default_sweep_length")]
    pub sweep_length: f64,
    /// Sweep speed, m/s.
    #[serde(default = "default_sweep_speed")]
    pub sweep_speed: f64,
    /// Radius of the capsule around the scanner body (flange to scanner
    /// origin) used for collision checks, m.
    #[serde(default = "default_body_radius")]
    pub body_radius: f64,
}

/// The robot.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// The robot configuration (arm model, base footprint, LiDAR and
    /// scanner mounting), e.g. `../robot.yaml`.
    pub config: String,
    /// Radius of the capsules around the arm links, m.
    #[serde(default = "default_link_radius")]
    pub link_radius: f64,
    /// Smallest distance kept between the arm (capsules) and the part, m.
    #[serde(default = "default_clearance")]
    pub clearance: f64,
    /// Time the base is given to settle at a station before sweeping, s.
    #[serde(default = "default_settle")]
    pub settle_s: f64,
    /// Arm joints while driving and the IK seed (rad).
    #[serde(default = "default_home")]
    pub home: [f64; 6],
}

/// A circular fixture or obstacle on the floor.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CircleObstacle {
    /// Centre x, m.
    pub x: f64,
    /// Centre y, m.
    pub y: f64,
    /// Radius, m.
    pub r: f64,
}

/// The cell.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CellSpec {
    /// Lower corner `[x, y]` of the floor area, m (walls stand on its edges).
    pub min: [f64; 2],
    /// Upper corner `[x, y]`, m.
    pub max: [f64; 2],
    /// Base pose at the start of the mission `[x, y, theta]`.
    pub start: [f64; 3],
    /// Known obstacles (used by the simulated survey when no scan log is given).
    #[serde(default)]
    pub obstacles: Vec<CircleObstacle>,
}

/// The LiDAR survey.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SurveySpec {
    /// A scan log ([`SurveyLog`] YAML) of LiDAR scans at known base poses.
    /// Without it the planner simulates the survey loop in-process from the
    /// cell's walls, obstacles and the part's footprint.
    pub scans: Option<String>,
    /// Occupancy-grid cell size, m.
    pub resolution: f64,
    /// Distance between simulated survey scans along the loop, m.
    pub spacing: f64,
    /// Simulated LiDAR: beams per scan and field of view (degrees).
    pub beams: u16,
    /// Simulated LiDAR field of view, degrees.
    pub fov_deg: f64,
    /// Simulated LiDAR maximum range, m.
    pub range_max: f64,
}

impl Default for SurveySpec {
    fn default() -> Self {
        Self {
            scans: None,
            resolution: 0.05,
            spacing: 0.5,
            beams: 540,
            fov_deg: 270.0,
            range_max: 20.0,
        }
    }
}

/// Coverage planning.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PlanningSpec {
    /// Share of the design surface area the plan must cover.
    pub coverage_target: f64,
    /// Share of every sweep's area also seen by another sweep (registration).
    pub overlap: f64,
    /// Area-weighted surface samples used to measure coverage.
    pub samples: usize,
    /// Spacing of candidate view centres over the surface, m (default: half
    /// the line length).
    pub candidate_spacing: Option<f64>,
    /// Tilt of the tilted candidate views from the normal, degrees.
    pub tilt_deg: f64,
    /// Spacing of candidate base stations, m.
    pub station_spacing: f64,
    /// Random seed (surface sampling).
    pub seed: u64,
}

impl Default for PlanningSpec {
    fn default() -> Self {
        Self {
            coverage_target: 0.98,
            overlap: 0.15,
            samples: 4000,
            candidate_spacing: None,
            tilt_deg: 30.0,
            station_spacing: 0.25,
            seed: 1,
        }
    }
}

/// Outputs.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Outputs {
    /// The plan file (`processing plan --out` overrides it).
    pub plan: String,
    /// Folder for the mission's results (clouds, report).
    pub dir: String,
}

impl Default for Outputs {
    fn default() -> Self {
        Self {
            plan: "plan.yaml".into(),
            dir: "out".into(),
        }
    }
}

fn one() -> f64 {
    1.0
}
fn default_sweep_length() -> f64 {
    0.3
}
fn default_sweep_speed() -> f64 {
    0.05
}
fn default_body_radius() -> f64 {
    0.05
}
fn default_link_radius() -> f64 {
    0.05
}
fn default_clearance() -> f64 {
    0.02
}
fn default_settle() -> f64 {
    2.0
}
fn default_home() -> [f64; 6] {
    [0.0, -0.6, 1.2, 0.0, 0.9, 0.0]
}

/// A recorded LiDAR survey: scans taken at known base poses.
///
/// ```
/// use mobiscan_shared::mission::SurveyLog;
/// let log = SurveyLog::from_yaml_str(
///     "scans: [{ base_pose: [0, 0, 0], angle_min: -1.0, angle_increment: 1.0, range_max: 10, ranges: [2.0, 0.0, 3.5] }]",
///     "survey.yaml",
/// ).unwrap();
/// assert_eq!(log.scans[0].ranges.len(), 3);
/// ```
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct SurveyLog {
    /// `base_from_lidar` `[x, y, yaw]`; default: the robot configuration's.
    #[serde(default)]
    pub base_from_lidar: Option<[f64; 3]>,
    /// The scans in the order taken.
    pub scans: Vec<SurveyScan>,
}

/// One LiDAR scan at a known base pose.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SurveyScan {
    /// `world_from_base` `[x, y, theta]` when the scan was taken.
    pub base_pose: [f64; 3],
    /// First beam angle in the LiDAR frame, rad.
    pub angle_min: f64,
    /// Angle between beams, rad.
    pub angle_increment: f64,
    /// Maximum range, m.
    pub range_max: f64,
    /// Ranges, m; 0 = no return.
    pub ranges: Vec<f64>,
}

impl SurveyLog {
    /// Loads and validates a survey log.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let text = read_yaml_file(path)?;
        Self::from_yaml_str(&text, &file)
    }

    /// Parses and validates YAML text; `file` names it in errors.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn from_yaml_str(text: &str, file: &str) -> Result<Self, ConfigError> {
        let log: Self = parse_yaml(text, file)?;
        let bad = |key: String, message: &str| ConfigError::Invalid {
            file: file.to_string(),
            key,
            message: message.to_string(),
        };
        if log.scans.is_empty() {
            return Err(bad("scans".into(), "needs at least one scan"));
        }
        for (i, s) in log.scans.iter().enumerate() {
            if !s.base_pose.iter().all(|v| v.is_finite()) {
                return Err(bad(format!("scans[{i}].base_pose"), "must be finite"));
            }
            if !(s.angle_min.is_finite() && s.angle_increment.is_finite()) {
                return Err(bad(format!("scans[{i}].angle_min"), "must be finite"));
            }
            if !(s.range_max.is_finite() && s.range_max > 0.0) {
                return Err(bad(format!("scans[{i}].range_max"), "must be positive"));
            }
            if let Some(j) = s.ranges.iter().position(|r| !r.is_finite() || *r < 0.0) {
                return Err(bad(
                    format!("scans[{i}].ranges[{j}]"),
                    "must be a non-negative number (0 = no return)",
                ));
            }
        }
        Ok(log)
    }
}

impl Mission {
    /// Loads and validates a mission; relative paths then resolve against
    /// the file's folder.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let text = read_yaml_file(path)?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        let mut mission = Self::from_yaml_str(&text, &file, base)?;
        if mission.name.is_empty() {
            mission.name = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
        }
        Ok(mission)
    }

    /// Parses and validates YAML text; `file` names it in errors and
    /// `base_dir` is where relative paths resolve.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn from_yaml_str(text: &str, file: &str, base_dir: &Path) -> Result<Self, ConfigError> {
        let mut mission: Self = parse_yaml(text, file)?;
        mission.base_dir = base_dir.to_path_buf();
        mission.validate(file)?;
        Ok(mission)
    }

    /// Resolves a path from the mission: `data:REL` under the test-data
    /// root, absolute as is, otherwise against the mission's folder.
    pub fn resolve(&self, path: &str) -> PathBuf {
        if let Some(rest) = path.strip_prefix("data:") {
            return crate::data::DataDir::locate().root().join(rest);
        }
        let p = Path::new(path);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }

    fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let check = Checks::new(file);
        if let ModelSource::File(path) = &self.part.model {
            let ext = Path::new(path)
                .extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase());
            if !matches!(ext.as_deref(), Some("stl" | "obj")) {
                return Err(check.bad(
                    "part.model.file",
                    format!("{path:?}: give an .stl or .obj file"),
                ));
            }
        }
        if let ModelSource::Blade(b) = &self.part.model {
            let key = |k: &str| format!("part.model.blade.{k}");
            check.positive(&key("span"), b.span)?;
            for (name, pair) in [("chord", b.chord), ("thickness", b.thickness)] {
                for v in pair {
                    check.positive(&key(name), v)?;
                }
            }
            if b.thickness.iter().any(|t| *t >= 1.0) {
                return Err(check.bad(&key("thickness"), "a fraction of the chord, below 1".into()));
            }
            check.finite(&key("twist_deg"), &b.twist_deg)?;
            if !(0.0..0.2).contains(&b.camber) {
                return Err(check.bad(&key("camber"), format!("{} is not in [0, 0.2)", b.camber)));
            }
            if !(b.camber_position > 0.0 && b.camber_position < 1.0) {
                return Err(check.bad(
                    &key("camber_position"),
                    format!("{} is not in (0, 1)", b.camber_position),
                ));
            }
            check.positive(&key("section_spacing"), b.section_spacing)?;
            if b.span / b.section_spacing > 100_000.0 {
                return Err(check.bad(
                    &key("section_spacing"),
                    format!(
                        "{} m gives more than 100000 sections over the span",
                        b.section_spacing
                    ),
                ));
            }
        }
        if let Some(t) = &self.tracker {
            check.positive("tracker.range", t.range)?;
            check.positive("tracker.min_range", t.min_range)?;
            if t.min_range >= t.range {
                return Err(check.bad(
                    "tracker.min_range",
                    format!(
                        "{} m is not below tracker.range ({} m)",
                        t.min_range, t.range
                    ),
                ));
            }
            check.positive("tracker.height", t.height)?;
            check.positive("tracker.candidate_spacing", t.candidate_spacing)?;
            check.non_negative("tracker.keep_out", t.keep_out)?;
            check.non_negative("tracker.relocation_s", t.relocation_s)?;
            if t.min_targets < 3 {
                return Err(check.bad(
                    "tracker.min_targets",
                    "a station needs at least 3 targets to fix its 6 degrees of freedom".into(),
                ));
            }
            if t.targets.len() < t.min_targets {
                return Err(check.bad(
                    "tracker.targets",
                    format!(
                        "{} targets, fewer than tracker.min_targets ({}) one station must see",
                        t.targets.len(),
                        t.min_targets
                    ),
                ));
            }
            for (i, p) in t.targets.iter().enumerate() {
                check.finite(&format!("tracker.targets[{i}]"), p)?;
            }
        }
        check.positive("part.scale", self.part.scale)?;
        check.finite("part.pose", &self.part.pose)?;
        check.positive("tolerances.surface", self.tolerances.surface)?;
        check.non_negative("tolerances.placement", self.tolerances.placement)?;
        let s = &self.scanner;
        check.positive("scanner.standoff", s.standoff)?;
        check.positive("scanner.line_length", s.line_length)?;
        check.positive("scanner.depth_of_field", s.depth_of_field)?;
        if s.depth_of_field >= 2.0 * s.standoff {
            return Err(check.bad(
                "scanner.depth_of_field",
                format!(
                    "{} m reaches behind the scanner: keep it below twice scanner.standoff ({} m)",
                    s.depth_of_field, s.standoff
                ),
            ));
        }
        if !(s.max_incidence_deg.is_finite()
            && s.max_incidence_deg > 0.0
            && s.max_incidence_deg < 90.0)
        {
            return Err(check.bad(
                "scanner.max_incidence_deg",
                format!("must be in (0, 90) degrees, got {}", s.max_incidence_deg),
            ));
        }
        check.positive("scanner.point_spacing", s.point_spacing)?;
        if s.point_spacing >= s.line_length {
            return Err(check.bad(
                "scanner.point_spacing",
                "must be smaller than scanner.line_length".into(),
            ));
        }
        check.positive("scanner.sweep_length", s.sweep_length)?;
        check.positive("scanner.sweep_speed", s.sweep_speed)?;
        check.positive("scanner.body_radius", s.body_radius)?;
        let r = &self.robot;
        if r.config.is_empty() {
            return Err(check.bad("robot.config", "give the robot configuration file".into()));
        }
        check.positive("robot.link_radius", r.link_radius)?;
        check.non_negative("robot.clearance", r.clearance)?;
        check.non_negative("robot.settle_s", r.settle_s)?;
        check.finite("robot.home", &r.home)?;
        let c = &self.cell;
        check.finite("cell.min", &c.min)?;
        check.finite("cell.max", &c.max)?;
        check.finite("cell.start", &c.start)?;
        if !(c.min[0] < c.max[0] && c.min[1] < c.max[1]) {
            return Err(check.bad("cell.max", "must exceed cell.min in x and in y".into()));
        }
        let inside = |x: f64, y: f64| x > c.min[0] && x < c.max[0] && y > c.min[1] && y < c.max[1];
        if !inside(c.start[0], c.start[1]) {
            return Err(check.bad(
                "cell.start",
                format!(
                    "({}, {}) lies outside the cell ({:?}..{:?}): move the start inside",
                    c.start[0], c.start[1], c.min, c.max
                ),
            ));
        }
        for (i, o) in c.obstacles.iter().enumerate() {
            check.finite(&format!("cell.obstacles[{i}]"), &[o.x, o.y])?;
            check.positive(&format!("cell.obstacles[{i}].r"), o.r)?;
        }
        let v = &self.survey;
        check.positive("survey.resolution", v.resolution)?;
        if v.resolution > 0.5 {
            return Err(check.bad(
                "survey.resolution",
                "must be at most 0.5 m (the base needs a finer grid)".into(),
            ));
        }
        let cells = ((c.max[0] - c.min[0]) / v.resolution) * ((c.max[1] - c.min[1]) / v.resolution);
        if cells > 16.0e6 {
            return Err(check.bad(
                "survey.resolution",
                format!("gives {cells:.0} grid cells: use a coarser resolution"),
            ));
        }
        check.positive("survey.spacing", v.spacing)?;
        if v.beams < 8 || usize::from(v.beams) > crate::lidar::MAX_BEAMS {
            return Err(check.bad(
                "survey.beams",
                format!("must be 8..={}", crate::lidar::MAX_BEAMS),
            ));
        }
        if !(v.fov_deg.is_finite() && v.fov_deg > 0.0 && v.fov_deg <= 360.0) {
            return Err(check.bad("survey.fov_deg", "must be in (0, 360]".into()));
        }
        check.positive("survey.range_max", v.range_max)?;
        let p = &self.planning;
        if !(p.coverage_target.is_finite() && p.coverage_target > 0.0 && p.coverage_target <= 1.0) {
            return Err(check.bad(
                "planning.coverage_target",
                format!("must be in (0, 1], got {}", p.coverage_target),
            ));
        }
        if !(p.overlap.is_finite() && (0.0..0.9).contains(&p.overlap)) {
            return Err(check.bad(
                "planning.overlap",
                format!("must be in [0, 0.9), got {}", p.overlap),
            ));
        }
        if !(200..=200_000).contains(&p.samples) {
            return Err(check.bad(
                "planning.samples",
                format!("must be 200..=200000, got {}", p.samples),
            ));
        }
        if let Some(sp) = p.candidate_spacing {
            check.positive("planning.candidate_spacing", sp)?;
        }
        if !(p.tilt_deg.is_finite() && (0.0..80.0).contains(&p.tilt_deg)) {
            return Err(check.bad("planning.tilt_deg", "must be in [0, 80) degrees".into()));
        }
        check.positive("planning.station_spacing", p.station_spacing)?;
        for (i, st) in self.stations.iter().enumerate() {
            check.finite(&format!("stations[{i}]"), st)?;
            if !inside(st[0], st[1]) {
                return Err(check.bad(
                    &format!("stations[{i}]"),
                    "lies outside the cell: move the hint inside cell.min..cell.max".into(),
                ));
            }
        }
        if self.outputs.plan.is_empty() {
            return Err(check.bad("outputs.plan", "must not be empty".into()));
        }
        Ok(())
    }
}
