//! Mission planning (`processing plan MISSION.yaml --out PLAN.yaml`): the
//! environment model from a LiDAR survey, candidate sweeps over the design
//! surface, a set cover to the coverage target with overlap, base stations
//! the arm reaches its sweeps from (IK, capsules against the part), the
//! station tour (nearest neighbour + 2-opt), base paths (A* + shortcuts)
//! and the predicted coverage, path length and time. See `docs/planning.md`.
//!
//! - [`grid`]: occupancy grid, clearance field, A*.
//! - [`coverage`]: surface samples, candidate sweeps, visibility, set cover.
//! - [`reach`]: robot geometry, IK along a sweep, collision checks.
//! - [`order`]: station tour and sweep order.
//!
//! ```no_run
//! use mobiscan_algorithms::plan::plan_mission;
//! use mobiscan_shared::mission::Mission;
//! let file = "config/missions/default-blade.yaml";
//! let mission = Mission::load(file)?;
//! let outcome = plan_mission(&mission, file)?;
//! println!("{} views, coverage {:.1} %", outcome.report.views, 100.0 * outcome.report.predicted_coverage);
//! std::fs::write("plan.yaml", outcome.plan.to_yaml()?)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod coverage;
pub mod grid;
pub mod order;
pub mod reach;
pub mod tracker;

use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;
use serde::Serialize;

use mobiscan_shared::config::{ConfigError, RobotConfig};
use mobiscan_shared::kinematics::{JointMove, Joints, Trapezoid};
use mobiscan_shared::mission::{BuiltinPart, Mission, ModelSource, SurveyLog};
use mobiscan_shared::mobile::wrap_angle;
use mobiscan_shared::plan::{
    PLAN_VERSION, Plan, PlanJointLimits, PlanSummary, Station, Sweep, TrackerStation,
    tracker_relocations,
};
use mobiscan_shared::pose::Pose3;

use crate::mesh::TriangleMesh;
use crate::mesh::shapes::{BladeSpec, turbine_blade};
use coverage::{Surface, SweepModel, View};
use grid::{GridError, OccupancyGrid};
use reach::{Collider, RobotModel, SweepSolution};

/// Why a mission could not be planned. Every message says what to change.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// The robot configuration named by `robot.config` did not load.
    #[error("{file}: key `robot.config`: {cause}")]
    Robot {
        /// Mission file.
        file: String,
        /// Why.
        cause: ConfigError,
    },
    /// The arm model in the robot configuration is invalid.
    #[error("{file}: key `robot.config`: the arm model is invalid: {message}")]
    Arm {
        /// Mission file.
        file: String,
        /// Why.
        message: String,
    },
    /// The design model did not load.
    #[error("{file}: key `part.model`: {message}")]
    Model {
        /// Mission file.
        file: String,
        /// Why.
        message: String,
    },
    /// The survey log did not load.
    #[error("{file}: key `survey.scans`: {cause}")]
    Survey {
        /// Mission file.
        file: String,
        /// Why.
        cause: ConfigError,
    },
    /// A value the planner cannot work with.
    #[error("{file}: key `{key}`: {message}")]
    Mission {
        /// Mission file.
        file: String,
        /// The key to change.
        key: String,
        /// What is wrong and what to change.
        message: String,
    },
    /// No tracker layout follows every station (`tracker` in the mission).
    #[error("{file}: key `tracker`: {cause}")]
    Tracker {
        /// Mission file.
        file: String,
        /// Why (boxed: the station-by-station detail is large).
        cause: Box<tracker::TrackerLayoutError>,
    },
    /// A base path between stations could not be found.
    #[error("{file}: station {station} at ({:.2}, {:.2}): {cause}; clear the way or add a `stations` hint elsewhere", at[0], at[1])]
    NoPath {
        /// Mission file.
        file: String,
        /// Station (execution order).
        station: usize,
        /// Where.
        at: [f64; 2],
        /// Why.
        cause: GridError,
    },
}

/// What the planner found and chose (printed, and `--json`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PlanReport {
    /// Mission name.
    pub mission: String,
    /// Design surface area, m².
    pub surface_area_m2: f64,
    /// Surface samples.
    pub samples: usize,
    /// Candidate sweeps generated.
    pub candidates: usize,
    /// Candidate sweeps some station reaches.
    pub reachable_candidates: usize,
    /// Candidate base stations (free, near the part).
    pub candidate_stations: usize,
    /// Share of the surface the reachable sweeps can cover at best.
    pub coverable: f64,
    /// Sweeps in the plan.
    pub views: usize,
    /// Stations in the plan.
    pub stations: usize,
    /// Predicted coverage.
    pub predicted_coverage: f64,
    /// Smallest overlap share of a sweep with the others.
    pub min_view_overlap: f64,
    /// Base path length, m.
    pub base_path_length_m: f64,
    /// Predicted mission time, s.
    pub predicted_time_s: f64,
    /// Tracker stations (0: one tracker from the robot configuration).
    pub tracker_stations: usize,
    /// Times the tracker moves.
    pub tracker_relocations: usize,
    /// Time one move takes (`tracker.relocation_s`), s.
    pub tracker_relocation_s: f64,
    /// LiDAR scans in the survey.
    pub survey_scans: usize,
    /// Grid cells: free, occupied, part, unknown.
    pub grid_cells: [usize; 4],
}

/// The plan and what it was made from.
#[derive(Debug)]
pub struct PlanOutcome {
    /// The plan.
    pub plan: Plan,
    /// Figures.
    pub report: PlanReport,
    /// The environment model.
    pub grid: OccupancyGrid,
    /// The design model placed in the world.
    pub part: TriangleMesh,
    /// The robot used.
    pub robot: RobotModel,
    /// Base clearance used for paths, m.
    pub drive_radius: f64,
}

/// The design model placed in the world (`world_from_part`, scaled).
///
/// # Errors
/// [`PlanError::Model`] when the file does not load.
pub fn load_part(mission: &Mission, file: &str) -> Result<TriangleMesh, PlanError> {
    let mut mesh = match &mission.part.model {
        ModelSource::Builtin(BuiltinPart::Blade) => turbine_blade(&BladeSpec::default()),
        ModelSource::Blade(params) => turbine_blade(&BladeSpec::from(params)),
        ModelSource::File(path) => {
            let resolved = mission.resolve(path);
            TriangleMesh::read(&resolved).map_err(|e| PlanError::Model {
                file: file.into(),
                message: format!("{}: {e}", resolved.display()),
            })?
        }
    };
    let scale = mission.part.scale;
    let world_from_part = Pose3::from_xyz_rpy(mission.part.pose).to_isometry();
    mesh.map_vertices(|v| {
        let p = world_from_part * Point3::new(v[0] * scale, v[1] * scale, v[2] * scale);
        [p.x, p.y, p.z]
    });
    Ok(mesh)
}

/// 2-D convex hull (monotone chain), counter-clockwise.
fn convex_hull(mut pts: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

fn ray_segment(o: [f64; 2], d: [f64; 2], a: [f64; 2], b: [f64; 2]) -> Option<f64> {
    let e = [b[0] - a[0], b[1] - a[1]];
    let den = d[0] * e[1] - d[1] * e[0];
    if den.abs() < 1e-12 {
        return None;
    }
    let w = [a[0] - o[0], a[1] - o[1]];
    let t = (w[0] * e[1] - w[1] * e[0]) / den;
    let u = (w[0] * d[1] - w[1] * d[0]) / den;
    (t > 0.0 && (0.0..=1.0).contains(&u)).then_some(t)
}

/// The simulated survey: the base drives a loop around the part and its
/// LiDAR sees the walls (the cell's edges), the obstacles and the part's
/// stand (its footprint hull). Returns the scan log.
fn simulated_survey(
    mission: &Mission,
    cfg: &RobotConfig,
    hull: &[[f64; 2]],
    drive: f64,
) -> SurveyLog {
    let c = &mission.cell;
    let s = &mission.survey;
    let (lo, hi) = hull.iter().fold(
        ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
        |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1])],
                [hi[0].max(p[0]), hi[1].max(p[1])],
            )
        },
    );
    let margin = drive + 0.8;
    let x0 = (lo[0] - margin).max(c.min[0] + drive);
    let x1 = (hi[0] + margin).min(c.max[0] - drive);
    let y0 = (lo[1] - margin).max(c.min[1] + drive);
    let y1 = (hi[1] + margin).min(c.max[1] - drive);
    let mut segments: Vec<([f64; 2], [f64; 2])> = vec![
        ([c.min[0], c.min[1]], [c.max[0], c.min[1]]),
        ([c.max[0], c.min[1]], [c.max[0], c.max[1]]),
        ([c.max[0], c.max[1]], [c.min[0], c.max[1]]),
        ([c.min[0], c.max[1]], [c.min[0], c.min[1]]),
    ];
    for k in 0..hull.len() {
        segments.push((hull[k], hull[(k + 1) % hull.len()]));
    }
    let mut poses = vec![c.start];
    let corners = [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]];
    for w in corners.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
        let n = (len / s.spacing).ceil().max(1.0);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        for k in 0..n as usize {
            #[allow(clippy::cast_precision_loss)]
            let t = k as f64 / n;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let inside_obstacle = c
                .obstacles
                .iter()
                .any(|o| (p[0] - o.x).hypot(p[1] - o.y) < o.r + drive);
            if !inside_obstacle {
                poses.push([p[0], p[1], heading]);
            }
        }
    }
    let fov = s.fov_deg.to_radians();
    let beams = usize::from(s.beams);
    #[allow(clippy::cast_precision_loss)]
    let increment = fov / beams as f64;
    let angle_min = -0.5 * fov;
    let [lx, ly, lyaw] = cfg.lidar.base_from_lidar;
    let scans = poses
        .iter()
        .map(|pose| {
            let (sn, cs) = pose[2].sin_cos();
            let origin = [pose[0] + cs * lx - sn * ly, pose[1] + sn * lx + cs * ly];
            let ranges = (0..beams)
                .map(|i| {
                    #[allow(clippy::cast_precision_loss)]
                    let angle = pose[2] + lyaw + angle_min + i as f64 * increment;
                    let d = [angle.cos(), angle.sin()];
                    let mut best = f64::INFINITY;
                    for (a, b) in &segments {
                        if let Some(t) = ray_segment(origin, d, *a, *b) {
                            best = best.min(t);
                        }
                    }
                    for o in &c.obstacles {
                        let f = [origin[0] - o.x, origin[1] - o.y];
                        let bb = f[0] * d[0] + f[1] * d[1];
                        let disc = bb * bb - (f[0] * f[0] + f[1] * f[1] - o.r * o.r);
                        if disc >= 0.0 {
                            let t = -bb - disc.sqrt();
                            if t > 0.0 {
                                best = best.min(t);
                            }
                        }
                    }
                    if best < s.range_max { best } else { 0.0 }
                })
                .collect();
            mobiscan_shared::mission::SurveyScan {
                base_pose: *pose,
                angle_min,
                angle_increment: increment,
                range_max: s.range_max,
                ranges,
            }
        })
        .collect();
    SurveyLog {
        base_from_lidar: Some(cfg.lidar.base_from_lidar),
        scans,
    }
}

/// Builds the occupancy grid from the survey (the log named by
/// `survey.scans`, or the simulated loop) and the part's footprint.
///
/// # Errors
/// A survey log that does not load, or unusable cell bounds.
pub fn build_grid(
    mission: &Mission,
    file: &str,
    cfg: &RobotConfig,
    part: &TriangleMesh,
    drive_radius: f64,
) -> Result<(OccupancyGrid, usize), PlanError> {
    let c = &mission.cell;
    let mut grid = OccupancyGrid::new(c.min, c.max, mission.survey.resolution).map_err(|e| {
        PlanError::Mission {
            file: file.into(),
            key: "cell".into(),
            message: e.to_string(),
        }
    })?;
    let log = match &mission.survey.scans {
        Some(path) => {
            SurveyLog::load(mission.resolve(path)).map_err(|cause| PlanError::Survey {
                file: file.into(),
                cause,
            })?
        }
        None => {
            let hull = convex_hull(part.vertices().iter().map(|v| [v[0], v[1]]).collect());
            simulated_survey(mission, cfg, &hull, drive_radius)
        }
    };
    let [lx, ly, lyaw] = log.base_from_lidar.unwrap_or(cfg.lidar.base_from_lidar);
    for scan in &log.scans {
        let [x, y, th] = scan.base_pose;
        let (s, co) = th.sin_cos();
        grid.integrate_scan(
            [x + co * lx - s * ly, y + s * lx + co * ly, th + lyaw],
            scan.angle_min,
            scan.angle_increment,
            scan.range_max,
            &scan.ranges,
        );
    }
    for t in 0..part.triangles().len() {
        let [a, b, cc] = part.corners(t);
        grid.mark_triangle([a[0], a[1]], [b[0], b[1]], [cc[0], cc[1]]);
    }
    grid.finish(mission.tolerances.placement);
    Ok((grid, log.scans.len()))
}

fn xyz_rpy(iso: &Isometry3<f64>) -> [f64; 6] {
    let t = iso.translation.vector;
    let (r, p, y) = iso.rotation.euler_angles();
    [t.x, t.y, t.z, r, p, y]
}

/// Candidate stations: a lattice over the cell, kept where the base can
/// turn in place and the part is within reach; heading towards the part.
fn candidate_stations(
    mission: &Mission,
    grid: &OccupancyGrid,
    robot: &RobotModel,
    part: &TriangleMesh,
) -> Vec<[f64; 3]> {
    let c = &mission.cell;
    let spacing = mission.planning.station_spacing;
    let mut footprint: Vec<[f64; 2]> = part.vertices().iter().map(|v| [v[0], v[1]]).collect();
    // Thin the projected vertices: distances need ~1 cm, not every vertex.
    footprint.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    footprint.dedup_by(|a, b| (a[0] - b[0]).hypot(a[1] - b[1]) < 0.01);
    let max_distance = robot.reach() + mission.scanner.standoff + 0.6;
    let need = robot.station_radius();
    let mut out: Vec<[f64; 3]> = mission.stations.clone();
    let mut x = c.min[0] + 0.5 * spacing;
    while x < c.max[0] {
        let mut y = c.min[1] + 0.5 * spacing;
        while y < c.max[1] {
            if grid.clearance([x, y]) >= need {
                let nearest = footprint
                    .iter()
                    .map(|p| ((p[0] - x).hypot(p[1] - y), *p))
                    .fold(
                        (f64::INFINITY, [0.0, 0.0]),
                        |b, c| if c.0 < b.0 { c } else { b },
                    );
                if nearest.0 <= max_distance {
                    out.push([x, y, (nearest.1[1] - y).atan2(nearest.1[0] - x)]);
                }
            }
            y += spacing;
        }
        x += spacing;
    }
    out
}

/// Stations (by index) whose shoulder is within reach of the sweep's
/// wrist centres, most comfortable first.
fn stations_in_reach(
    view: &View,
    robot: &RobotModel,
    shoulders: &[nalgebra::Vector3<f64>],
) -> Vec<usize> {
    let ends = [
        robot.wrist_centre(&view.world_from_scanner_at(0.0)),
        robot.wrist_centre(&view.world_from_scanner_at(1.0)),
    ];
    let reach = robot.reach() + 0.05;
    let mut list: Vec<(f64, usize)> = shoulders
        .iter()
        .enumerate()
        .filter_map(|(i, s)| {
            let far = ends.iter().map(|e| (e - s).norm()).fold(0.0, f64::max);
            (far <= reach).then_some(((far - 0.7 * reach).abs(), i))
        })
        .collect();
    list.sort_by(|a, b| a.0.total_cmp(&b.0));
    list.into_iter().map(|(_, i)| i).collect()
}

fn bounds_message(lo: [f64; 3], hi: [f64; 3]) -> String {
    format!(
        "x {:.2}..{:.2}, y {:.2}..{:.2}, z {:.2}..{:.2}",
        lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]
    )
}

/// Which of the `n` surface samples the views `allowed` see.
fn covered_by(seen: &[Vec<u32>], allowed: &[usize], n: usize) -> Vec<bool> {
    let mut union = vec![false; n];
    for &i in allowed {
        for &k in &seen[i] {
            union[k as usize] = true;
        }
    }
    union
}

/// The number of surface samples the plan must cover
/// (`planning.coverage_target`), or an error naming where the reachable
/// sweeps (`union`) fall short and what to change.
fn coverage_target(
    mission: &Mission,
    file: &str,
    surface: &Surface,
    union: &[bool],
    (lo, hi): ([f64; 3], [f64; 3]),
) -> Result<usize, PlanError> {
    let bad = |key: &str, message: String| PlanError::Mission {
        file: file.into(),
        key: key.into(),
        message,
    };
    let p = &mission.planning;
    let n = union.len();
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss
    )]
    let target = (p.coverage_target * n as f64).ceil() as usize;
    let coverable_count = union.iter().filter(|&&c| c).count();
    #[allow(clippy::cast_precision_loss)]
    let coverable = coverable_count as f64 / n as f64;
    if coverable_count < target {
        let (ulo, uhi) = (0..n).filter(|&k| !union[k]).fold(
            ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |(lo, hi), k| {
                let q = surface.points[k];
                (
                    [lo[0].min(q.x), lo[1].min(q.y), lo[2].min(q.z)],
                    [hi[0].max(q.x), hi[1].max(q.y), hi[2].max(q.z)],
                )
            },
        );
        return Err(bad(
            "planning.coverage_target",
            format!(
                "the robot can cover at most {:.1} % of the part's surface ({:.2} m²), the target is {:.1} %: the part (spans {}) is larger than the stations can cover; the uncovered area lies within {}. Move or turn the part (part.pose) so that area faces open floor within reach, use a scanner with a longer stand-off or line, or lower planning.coverage_target",
                100.0 * coverable,
                surface.area,
                100.0 * p.coverage_target,
                bounds_message(lo, hi),
                bounds_message(ulo, uhi)
            ),
        ));
    }
    Ok(target)
}

/// The surface samples, the candidate sweeps over them and what each sees,
/// and the part as an obstacle for the arm.
struct Candidates {
    surface: Surface,
    views: Vec<View>,
    seen: Vec<Vec<u32>>,
    collider: Collider,
}

/// Samples the part's surface and proposes sweeps over it.
fn candidates(mission: &Mission, file: &str, part: &TriangleMesh) -> Result<Candidates, PlanError> {
    let s = &mission.scanner;
    let model = SweepModel {
        standoff: s.standoff,
        depth_of_field: s.depth_of_field,
        line_length: s.line_length,
        sweep_length: s.sweep_length,
        max_incidence_deg: s.max_incidence_deg,
    };
    let p = &mission.planning;
    let surface = Surface::sample(part, p.samples, p.seed);
    let query = part.to_query().map_err(|e| PlanError::Model {
        file: file.into(),
        message: e.to_string(),
    })?;
    let collider = Collider::new(part).ok_or_else(|| PlanError::Model {
        file: file.into(),
        message: "the design model has no triangles".into(),
    })?;
    let spacing = p.candidate_spacing.unwrap_or(0.5 * s.line_length);
    let views = coverage::candidate_views(&surface, &model, spacing, p.tilt_deg);
    let seen = coverage::visible_all(&views, &surface, &query, &model);
    Ok(Candidates {
        surface,
        views,
        seen,
        collider,
    })
}

/// For each picked view, every candidate station that can sweep it, with
/// the arm's solution there.
fn solve_picks(
    picks: &[usize],
    views: &[View],
    robot: &RobotModel,
    stations: &[[f64; 3]],
    collider: &Collider,
) -> Vec<Vec<(usize, SweepSolution)>> {
    let shoulders: Vec<_> = stations.iter().map(|st| robot.shoulder(*st)).collect();
    picks
        .par_iter()
        .map(|&v| {
            stations_in_reach(&views[v], robot, &shoulders)
                .into_iter()
                .filter_map(|i| {
                    robot
                        .solve_sweep(stations[i], &views[v], collider)
                        .map(|s| (i, s))
                })
                .collect()
        })
        .collect()
}

/// The picked views assigned to `station`, with its solution for each.
fn sweeps_of_station<'a>(
    station: usize,
    assigned: &[Option<usize>],
    solutions: &'a [Vec<(usize, SweepSolution)>],
    picks: &[usize],
) -> Vec<(usize, &'a SweepSolution)> {
    assigned
        .iter()
        .enumerate()
        .filter(|(_, a)| **a == Some(station))
        .filter_map(|(k, _)| {
            solutions[k]
                .iter()
                .find(|(i, _)| *i == station)
                .map(|(_, s)| (picks[k], s))
        })
        .collect()
}

/// The planned tour: its stations in execution order and what they add up to.
struct Tour {
    stations: Vec<Station>,
    totals: Totals,
    /// Base path length, m.
    path_length: f64,
    /// Where the tracker stands (empty: one tracker for the whole cell).
    tracker_stations: Vec<TrackerStation>,
}

/// How many candidates each planning stage had, for the report.
struct CandidateCounts {
    samples: usize,
    surface_area_m2: f64,
    candidates: usize,
    reachable_candidates: usize,
    candidate_stations: usize,
    coverable: f64,
}

/// The plan and its report from the tour.
fn assemble(
    mission: &Mission,
    setting: Setting,
    seen: &[Vec<u32>],
    tour: Tour,
    counts: &CandidateCounts,
) -> PlanOutcome {
    let limits = setting.robot.arm.limits();
    #[allow(clippy::cast_precision_loss)]
    let predicted =
        tour.totals.covered.iter().filter(|&&c| c).count() as f64 / counts.samples as f64;
    let min_overlap = coverage::overlaps(seen, &tour.totals.picks, counts.samples)
        .into_iter()
        .fold(1.0, f64::min);
    let views_total: usize = tour.stations.iter().map(|st| st.sweeps.len()).sum();
    let plan = Plan {
        version: PLAN_VERSION,
        mission: mission.name.clone(),
        robot_config: setting.robot_path.display().to_string(),
        joint_limits: PlanJointLimits {
            min: limits.min,
            max: limits.max,
        },
        start: mission.cell.start,
        home: setting.robot.home,
        summary: PlanSummary {
            views: views_total,
            stations: tour.stations.len(),
            predicted_coverage: predicted,
            coverage_target: mission.planning.coverage_target,
            min_view_overlap: min_overlap,
            base_path_length_m: tour.path_length,
            sweep_length_m: tour.totals.sweep_length,
            predicted_time_s: tour.totals.time,
            tracker_stations: tour.tracker_stations.len(),
            tracker_relocations: tracker_relocations(&tour.stations),
        },
        stations: tour.stations,
        tracker_stations: tour.tracker_stations,
    };
    let (free, occupied, part_cells, unknown) = setting.grid.counts();
    let report = PlanReport {
        mission: mission.name.clone(),
        surface_area_m2: counts.surface_area_m2,
        samples: counts.samples,
        candidates: counts.candidates,
        reachable_candidates: counts.reachable_candidates,
        candidate_stations: counts.candidate_stations,
        coverable: counts.coverable,
        views: views_total,
        stations: plan.stations.len(),
        predicted_coverage: predicted,
        min_view_overlap: min_overlap,
        base_path_length_m: tour.path_length,
        predicted_time_s: tour.totals.time,
        tracker_stations: plan.summary.tracker_stations,
        tracker_relocations: plan.summary.tracker_relocations,
        tracker_relocation_s: mission.tracker.as_ref().map_or(0.0, |t| t.relocation_s),
        survey_scans: setting.survey_scans,
        grid_cells: [free, occupied, part_cells, unknown],
    };
    PlanOutcome {
        plan,
        report,
        grid: setting.grid,
        part: setting.part,
        robot: setting.robot,
        drive_radius: setting.drive,
    }
}

/// What the plan adds up as it goes: time, sweep length, and which surface
/// samples and views its sweeps cover.
struct Totals {
    /// Predicted mission time, s.
    time: f64,
    /// Length swept, m.
    sweep_length: f64,
    /// Surface samples seen by a planned sweep.
    covered: Vec<bool>,
    /// The views planned, in execution order.
    picks: Vec<usize>,
}

/// Turns a station's sweep solutions into the plan's sweeps: in joint-space
/// order from home, each approached directly when the transit is clear and
/// via home otherwise.
struct Sweeper<'a> {
    robot: &'a RobotModel,
    views: &'a [View],
    seen: &'a [Vec<u32>],
    collider: &'a Collider,
    sweep_speed: f64,
}

impl Sweeper<'_> {
    /// Time for the arm's joint move from `a` to `b`, s.
    fn joint_time(&self, a: &Joints, b: &Joints) -> f64 {
        JointMove::try_new(a, b, self.robot.arm.limits()).map_or(0.0, |m| m.duration())
    }

    /// The sweeps `mine` (view index, solution) at the station `pose`,
    /// ending back at home; their time, length and coverage go to `totals`.
    fn sweeps_at(
        &self,
        pose: [f64; 3],
        mine: &[(usize, &SweepSolution)],
        totals: &mut Totals,
    ) -> Vec<Sweep> {
        let ends: Vec<(Joints, Joints)> = mine
            .iter()
            .filter_map(|(_, s)| Some((*s.joints.first()?, *s.joints.last()?)))
            .collect();
        let robot = self.robot;
        let world_from_arm = robot.world_from_arm(pose);
        let mut q_now = robot.home;
        let mut sweeps = Vec::with_capacity(mine.len());
        for (k, reversed) in order::order_sweeps(&robot.home, &ends) {
            let (view_index, sol) = mine[k];
            let view = &self.views[view_index];
            let mut joints = sol.joints.clone();
            let (mut from, mut to) = (
                view.world_from_scanner_at(0.0),
                view.world_from_scanner_at(1.0),
            );
            if reversed {
                joints.reverse();
                std::mem::swap(&mut from, &mut to);
            }
            let (Some(first), Some(last)) = (joints.first().copied(), joints.last().copied())
            else {
                continue;
            };
            // Straight to the start when that is clear, else back via home.
            let approach = if robot.transit_is_clear(&world_from_arm, &q_now, &first, self.collider)
            {
                Vec::new()
            } else {
                vec![robot.home]
            };
            let mut q = q_now;
            for a in approach.iter().chain(std::iter::once(&first)) {
                totals.time += self.joint_time(&q, a);
                q = *a;
            }
            totals.time += view.length / self.sweep_speed;
            totals.sweep_length += view.length;
            let flange_end = robot.arm.base_from_flange(&last).translation.vector;
            for &k in &self.seen[view_index] {
                totals.covered[k as usize] = true;
            }
            totals.picks.push(view_index);
            #[allow(clippy::cast_precision_loss)]
            let share = self.seen[view_index].len() as f64 / totals.covered.len() as f64;
            sweeps.push(Sweep {
                view: view_index,
                approach,
                joints,
                flange_end_in_arm: [flange_end.x, flange_end.y, flange_end.z],
                world_from_scanner_start: xyz_rpy(&from),
                world_from_scanner_end: xyz_rpy(&to),
                speed_m_s: self.sweep_speed,
                coverage: share,
            });
            q_now = last;
        }
        totals.time += self.joint_time(&q_now, &robot.home);
        sweeps
    }
}

/// The base's drives between stations: paths on the grid and their
/// duration, at the speeds rt-control will use (slowed wherever its warning
/// field would see the part or an obstacle).
struct BaseMotion<'a> {
    grid: &'a OccupancyGrid,
    robot: &'a RobotModel,
    /// Base clearance for paths, m.
    drive: f64,
}

/// One drive from a station (or the start) to the next station.
struct Leg {
    /// Waypoints with headings, from `at` to the station's pose.
    path: Vec<[f64; 3]>,
    /// Driving and turning time, s (settling not included).
    time: f64,
    /// Path length, m.
    length: f64,
}

/// Time for a trapezoidal move over `d` at speed `v`, acceleration `a`.
fn trapezoid(d: f64, v: f64, a: f64) -> f64 {
    if d <= 1e-9 {
        0.0
    } else {
        Trapezoid::try_new(d, v, a).map_or(d / v, |t| t.duration())
    }
}

impl BaseMotion<'_> {
    /// The speed factor rt-control applies along `points` (a segment, or a
    /// turn in place at one point).
    fn speed_scale(&self, points: &[[f64; 2]]) -> f64 {
        let slow_zone = self.robot.slow_zone_radius();
        let near = match points {
            [a, b] => !self.grid.segment_is_clear(*a, *b, slow_zone),
            _ => points.iter().any(|p| self.grid.clearance(*p) < slow_zone),
        };
        if near {
            self.robot.warning_speed_scale
        } else {
            1.0
        }
    }

    /// The drive from `at` to the station pose `pose`.
    fn drive_to(&self, at: [f64; 3], pose: [f64; 3]) -> Result<Leg, GridError> {
        let raw = self
            .grid
            .find_path([at[0], at[1]], [pose[0], pose[1]], self.drive)?;
        let [v_lin, a_lin, v_ang, a_ang] = self.robot.base_limits;
        let (mut time, mut length) = (0.0, 0.0);
        let mut base_path = vec![at];
        let mut heading = at[2];
        for w in raw.windows(2) {
            let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            if len < 1e-6 {
                continue;
            }
            // rt-control caps the speeds while its warning field sees
            // anything: the segment (and a turn at its start) runs slow
            // wherever it comes that close to the part or an obstacle.
            let drive_scale = self.speed_scale(&[w[0], w[1]]);
            if self.robot.holonomic {
                // Turns to the station's heading while it drives the first
                // segment, then keeps it.
                let turn = wrap_angle(pose[2] - heading).abs();
                time += trapezoid(len, v_lin * drive_scale, a_lin).max(trapezoid(
                    turn,
                    v_ang * drive_scale,
                    a_ang,
                ));
                heading = pose[2];
            } else {
                // Turns in place towards each waypoint, then drives.
                let h = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
                time += trapezoid(
                    wrap_angle(h - heading).abs(),
                    v_ang * self.speed_scale(&[w[0]]),
                    a_ang,
                ) + trapezoid(len, v_lin * drive_scale, a_lin);
                heading = h;
            }
            length += len;
            base_path.push([w[1][0], w[1][1], heading]);
        }
        time += trapezoid(
            wrap_angle(pose[2] - heading).abs(),
            v_ang * self.speed_scale(&[[pose[0], pose[1]]]),
            a_ang,
        );
        if base_path.len() > 1 {
            let last = base_path.len() - 1;
            base_path[last] = pose;
        } else {
            base_path.push(pose);
        }
        Ok(Leg {
            path: base_path,
            time,
            length,
        })
    }
}

/// Chooses stations until every picked sweep has one that reaches it:
/// each round takes the station that reaches the most unassigned sweeps
/// (the mission's station hints, the first `hints` candidates, win ties).
/// Returns each sweep's station and the stations in the order chosen.
fn cover_with_stations(
    solutions: &[Vec<(usize, SweepSolution)>],
    station_count: usize,
    hints: usize,
) -> (Vec<Option<usize>>, Vec<usize>) {
    let mut assigned: Vec<Option<usize>> = vec![None; solutions.len()];
    let mut chosen: Vec<usize> = Vec::new();
    loop {
        let mut count = vec![0.0f64; station_count];
        for (k, sols) in solutions.iter().enumerate() {
            if assigned[k].is_none() {
                for (i, _) in sols {
                    count[*i] += 1.0;
                }
            }
        }
        for c in count.iter_mut().take(hints) {
            if *c > 0.0 {
                *c += 0.5; // a hint wins ties
            }
        }
        let Some((best, &c)) = count
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
        else {
            break;
        };
        if c <= 0.0 {
            break;
        }
        chosen.push(best);
        for (k, sols) in solutions.iter().enumerate() {
            if assigned[k].is_none() && sols.iter().any(|(i, _)| *i == best) {
                assigned[k] = Some(best);
            }
        }
    }
    (assigned, chosen)
}

/// What the plan is made in: the robot, the placed part and the cell's
/// occupancy grid, each checked against the mission before any view is
/// planned.
struct Setting {
    robot_path: std::path::PathBuf,
    robot: RobotModel,
    part: TriangleMesh,
    grid: OccupancyGrid,
    survey_scans: usize,
    /// Base clearance for paths, m.
    drive: f64,
    /// The base's start on the floor.
    start2: [f64; 2],
}

/// Loads the robot and the part, builds the grid, and checks that the part
/// fits the cell and the base can leave its start.
fn load_setting(mission: &Mission, file: &str) -> Result<Setting, PlanError> {
    let bad = |key: &str, message: String| PlanError::Mission {
        file: file.into(),
        key: key.into(),
        message,
    };
    let robot_path = mission.resolve(&mission.robot.config);
    let cfg = RobotConfig::load(&robot_path).map_err(|cause| PlanError::Robot {
        file: file.into(),
        cause,
    })?;
    let robot = RobotModel::from_config(
        &cfg,
        mission.robot.link_radius,
        mission.scanner.body_radius,
        mission.robot.clearance + mission.tolerances.placement,
        mission.robot.home,
    )
    .map_err(|e| PlanError::Arm {
        file: file.into(),
        message: e.to_string(),
    })?;
    if !robot.arm.limits().contains(&robot.home) {
        return Err(bad(
            "robot.home",
            "lies outside the arm's joint limits: choose joints within robot.config's arm.limits"
                .into(),
        ));
    }
    let part = load_part(mission, file)?;
    let (lo, hi) = part.bounds();
    let cell = &mission.cell;
    if lo[0] < cell.min[0] || lo[1] < cell.min[1] || hi[0] > cell.max[0] || hi[1] > cell.max[1] {
        return Err(bad(
            "part.pose",
            format!(
                "the part spans {} but the cell is x {:.2}..{:.2}, y {:.2}..{:.2}: move the part (part.pose) or enlarge the cell (cell.min, cell.max)",
                bounds_message(lo, hi),
                cell.min[0],
                cell.max[0],
                cell.min[1],
                cell.max[1]
            ),
        ));
    }
    if lo[2] < -0.01 {
        return Err(bad(
            "part.pose",
            format!(
                "the part spans {}: it reaches below the floor (z < 0); raise part.pose z by {:.2} m",
                bounds_message(lo, hi),
                -lo[2]
            ),
        ));
    }
    let drive = robot.drive_radius();
    let (grid, survey_scans) = build_grid(mission, file, &cfg, &part, drive)?;
    let start2 = [cell.start[0], cell.start[1]];
    if grid.clearance(start2) < drive {
        return Err(bad(
            "cell.start",
            format!(
                "the base at ({:.2}, {:.2}) has {:.2} m clearance, it needs {drive:.2} m: move the start into open floor",
                start2[0],
                start2[1],
                grid.clearance(start2)
            ),
        ));
    }
    Ok(Setting {
        robot_path,
        robot,
        part,
        grid,
        survey_scans,
        drive,
        start2,
    })
}

/// Plans a mission; `file` names the mission in errors.
///
/// # Errors
/// [`PlanError`], each naming the key to change.
pub fn plan_mission(mission: &Mission, file: &str) -> Result<PlanOutcome, PlanError> {
    let bad = |key: &str, message: String| PlanError::Mission {
        file: file.into(),
        key: key.into(),
        message,
    };
    let setting = load_setting(mission, file)?;
    let (robot, part, grid) = (&setting.robot, &setting.part, &setting.grid);
    let ((lo, hi), drive) = (part.bounds(), setting.drive);
    let cell = &mission.cell;

    // Coverage candidates.
    let s = &mission.scanner;
    let p = &mission.planning;
    let Candidates {
        surface,
        views,
        seen,
        collider,
    } = candidates(mission, file, part)?;
    let n = surface.len();

    // Stations and reachability.
    let stations = candidate_stations(mission, grid, robot, part);
    if stations.is_empty() {
        return Err(bad(
            "part.pose",
            format!(
                "no free base station lies within {:.2} m of the part (the base needs {:.2} m clearance to turn): clear the floor around the part or move it into open space",
                robot.reach() + s.standoff + 0.6,
                robot.station_radius()
            ),
        ));
    }
    let shoulders: Vec<_> = stations.iter().map(|st| robot.shoulder(*st)).collect();
    let reachable: Vec<bool> = views
        .par_iter()
        .zip(&seen)
        .map(|(v, sn)| {
            !sn.is_empty()
                && stations_in_reach(v, robot, &shoulders)
                    .into_iter()
                    .any(|i| robot.solve_sweep(stations[i], v, &collider).is_some())
        })
        .collect();
    let allowed: Vec<usize> = (0..views.len()).filter(|&i| reachable[i]).collect();
    let union = covered_by(&seen, &allowed, n);
    let coverable_count = union.iter().filter(|&&c| c).count();
    #[allow(clippy::cast_precision_loss)]
    let coverable = coverable_count as f64 / n as f64;
    if allowed.is_empty() {
        return Err(bad(
            "part.pose",
            format!(
                "the arm reaches no sweep over the part (part spans {}; arm reach {:.2} m from a shoulder {:.2} m above the floor, scanner stand-off {:.2} m): move the part within reach (lower or nearer open floor), or check robot.config",
                bounds_message(lo, hi),
                robot.reach(),
                shoulders[0].z,
                s.standoff
            ),
        ));
    }
    let target = coverage_target(mission, file, &surface, &union, (lo, hi))?;
    let (picks, _) = coverage::greedy_cover(&seen, &allowed, n, target);
    let picks = coverage::ensure_overlap(&seen, &allowed, picks, n, p.overlap);

    // Every station that reaches each picked sweep, then a station cover.
    let solutions = solve_picks(&picks, &views, robot, &stations, &collider);
    let (assigned, chosen) =
        cover_with_stations(&solutions, stations.len(), mission.stations.len());

    // Station tour and base paths.
    let points: Vec<[f64; 2]> = chosen
        .iter()
        .map(|&i| [stations[i][0], stations[i][1]])
        .collect();
    let tour = order::open_tour(setting.start2, &points);
    let _limits = robot.arm.limits();
    let motion = BaseMotion { grid, robot, drive };
    let mut plan_stations = Vec::with_capacity(tour.len());
    let mut at = cell.start;
    let mut path_length = 0.0;
    let mut totals = Totals {
        time: 0.0,
        sweep_length: 0.0,
        covered: vec![false; n],
        picks: Vec::new(),
    };
    let sweeper = Sweeper {
        robot,
        views: &views,
        seen: &seen,
        collider: &collider,
        sweep_speed: s.sweep_speed,
    };
    for (order_index, &t) in tour.iter().enumerate() {
        let station_index = chosen[t];
        let pose = stations[station_index];
        let leg = motion
            .drive_to(at, pose)
            .map_err(|cause| PlanError::NoPath {
                file: file.into(),
                station: order_index,
                at: [pose[0], pose[1]],
                cause,
            })?;
        path_length += leg.length;
        totals.time += leg.time;
        let base_path = leg.path;
        totals.time += mission.robot.settle_s;

        // Sweeps at this station, nearest first in joint space.
        let mine = sweeps_of_station(station_index, &assigned, &solutions, &picks);
        let sweeps = sweeper.sweeps_at(pose, &mine, &mut totals);
        plan_stations.push(Station {
            id: order_index,
            pose,
            base_path,
            settle_s: mission.robot.settle_s,
            sweeps,
            tracker_station: None,
        });
        at = pose;
    }
    let tracker_stations = match &mission.tracker {
        Some(spec) => {
            let query = part.to_query().map_err(|e| PlanError::Model {
                file: file.into(),
                message: e.to_string(),
            })?;
            let body = tracker::RobotBody {
                footprint: robot.footprint,
                height: robot.base_from_arm.translation.vector.z,
                marker_from_scanner: robot.marker_from_scanner,
            };
            let layout = tracker::plan_tracker(
                spec,
                &query,
                &body,
                grid,
                (cell.min, cell.max),
                &plan_stations,
            )
            .map_err(|cause| PlanError::Tracker {
                file: file.into(),
                cause: Box::new(cause),
            })?;
            for (st, t) in plan_stations.iter_mut().zip(&layout.assignment) {
                st.tracker_station = Some(*t);
            }
            #[allow(clippy::cast_precision_loss)]
            let moves = tracker_relocations(&plan_stations) as f64;
            totals.time += moves * spec.relocation_s;
            layout.stations
        }
        None => Vec::new(),
    };
    let counts = CandidateCounts {
        samples: n,
        surface_area_m2: surface.area,
        candidates: views.len(),
        reachable_candidates: allowed.len(),
        candidate_stations: stations.len(),
        coverable,
    };
    Ok(assemble(
        mission,
        setting,
        &seen,
        Tour {
            stations: plan_stations,
            totals,
            path_length,
            tracker_stations,
        },
        &counts,
    ))
}
