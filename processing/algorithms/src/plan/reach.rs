//! Reaching views from base stations: the robot's geometry (arm model,
//! mounting, footprint), inverse kinematics along a sweep, and collision
//! checks of the arm (links as capsules) against the part.
//!
//! ```
//! use mobiscan_algorithms::plan::reach::RobotModel;
//! use mobiscan_shared::config::RobotConfig;
//! let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "robot.yaml").unwrap();
//! let robot = RobotModel::from_config(&cfg, 0.05, 0.05, 0.02, [0.0, -0.6, 1.2, 0.0, 0.9, 0.0]).unwrap();
//! // The flange where the home joints put it, in the world, for a base at the origin.
//! let world_from_flange = robot.world_from_arm([0.0, 0.0, 0.0]) * robot.arm.base_from_flange(&robot.home);
//! assert!(world_from_flange.translation.z > 0.5);
//! ```

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d_f64::math::{Pose, Vector};
use parry3d_f64::shape::{Capsule, TriMesh};

use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::kinematics::{Arm, ArmBuildError, Joints};
use mobiscan_shared::plan::MAX_WAYPOINT_STEP;
use mobiscan_shared::pose::Pose3;

use super::coverage::View;
use crate::mesh::TriangleMesh;

/// Path-following error allowed for on top of the protective field, m
/// (the base controller settles within 1 cm of a goal; survey noise and
/// the grid's cell size take the rest).
pub const TRACKING_MARGIN: f64 = 0.05;

/// IK waypoints per sweep (start, end and evenly between).
pub const SWEEP_WAYPOINTS: usize = 5;

/// The robot as planning needs it.
#[derive(Debug, Clone)]
pub struct RobotModel {
    /// The arm.
    pub arm: Arm,
    /// Arm base on the mobile base.
    pub base_from_arm: Isometry3<f64>,
    /// Scanner on the flange.
    pub flange_from_scanner: Isometry3<f64>,
    /// The tracker's marker on the scanner (hand-eye).
    pub marker_from_scanner: Isometry3<f64>,
    /// Footprint length and width, m.
    pub footprint: (f64, f64),
    /// The safety field's margin around the footprint, m.
    pub protective_margin: f64,
    /// Capsule radius of the links, m.
    pub link_radius: f64,
    /// Capsule radius of the scanner body, m.
    pub body_radius: f64,
    /// Distance kept from the part, m.
    pub clearance: f64,
    /// Joints while driving; the IK seed.
    pub home: Joints,
    /// Base speed and acceleration limits (linear m/s, m/s²; angular rad/s, rad/s²).
    pub base_limits: [f64; 4],
    /// How far beyond the protective field the warning field reaches at
    /// rest, m: anything closer slows the base.
    pub warning_margin: f64,
    /// The fraction of the speed limits allowed inside the warning field.
    pub warning_speed_scale: f64,
    /// An omnidirectional (mecanum) base: it drives in any direction and
    /// turns while it drives, instead of turning in place towards each
    /// waypoint.
    pub holonomic: bool,
}

/// A sweep solved from a station.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSolution {
    /// IK waypoints, start to end.
    pub joints: Vec<Joints>,
}

/// The part as a collision shape.
pub struct Collider {
    mesh: TriMesh,
}

impl std::fmt::Debug for Collider {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Collider")
            .field("triangles", &self.mesh.num_triangles())
            .finish()
    }
}

impl Collider {
    /// The collision shape of a (world-placed) mesh, or `None` when parry
    /// refuses it (no triangles).
    pub fn new(mesh: &TriangleMesh) -> Option<Self> {
        let vertices = mesh
            .vertices()
            .iter()
            .map(|v| Vector::new(v[0], v[1], v[2]))
            .collect();
        TriMesh::new(vertices, mesh.triangles().to_vec())
            .ok()
            .map(|mesh| Self { mesh })
    }

    /// Whether a capsule from `a` to `b` of `radius` touches the part.
    pub fn capsule_hits(&self, a: &Vector3<f64>, b: &Vector3<f64>, radius: f64) -> bool {
        let capsule = Capsule::new(
            Vector::new(a.x, a.y, a.z),
            Vector::new(b.x, b.y, b.z),
            radius,
        );
        // An unsupported pair cannot happen for capsule/trimesh; treat it as a hit.
        parry3d_f64::query::intersection_test(
            &Pose::IDENTITY,
            &capsule,
            &Pose::IDENTITY,
            &self.mesh,
        )
        .map_or(true, |hit| hit.intersecting)
    }
}

fn iso_from(v: [f64; 6]) -> Isometry3<f64> {
    Pose3::from_xyz_rpy(v).to_isometry()
}

impl RobotModel {
    /// From the robot configuration and the mission's margins.
    ///
    /// # Errors
    /// When the arm model is invalid.
    pub fn from_config(
        cfg: &RobotConfig,
        link_radius: f64,
        body_radius: f64,
        clearance: f64,
        home: Joints,
    ) -> Result<Self, ArmBuildError> {
        let l = &cfg.base.limits;
        Ok(Self {
            arm: cfg.arm_model()?,
            base_from_arm: iso_from(cfg.sensors.base_from_arm),
            flange_from_scanner: iso_from(cfg.sensors.flange_from_scanner),
            marker_from_scanner: iso_from(cfg.sensors.marker_from_scanner),
            footprint: (cfg.base.footprint.length, cfg.base.footprint.width),
            protective_margin: cfg.safety.protective_margin,
            link_radius,
            body_radius,
            clearance,
            home,
            base_limits: [
                l.max_linear_speed,
                l.max_linear_accel,
                l.max_angular_speed,
                l.max_angular_accel,
            ],
            warning_margin: cfg.safety.warning_margin,
            warning_speed_scale: cfg.safety.warning_speed_scale,
            holonomic: cfg.base_kinematics().holonomic(),
        })
    }

    /// `world_from_arm` for the base at `[x, y, theta]`.
    pub fn world_from_arm(&self, station: [f64; 3]) -> Isometry3<f64> {
        let world_from_base = Isometry3::from_parts(
            Translation3::new(station[0], station[1], 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, station[2]),
        );
        world_from_base * self.base_from_arm
    }

    /// Half-diagonal of the LiDAR protective field at rest (the footprint
    /// grown by the safety margin on every side): the distance its corners
    /// sweep when the base turns in place.
    pub fn protective_field_radius(&self) -> f64 {
        (0.5 * self.footprint.0 + self.protective_margin)
            .hypot(0.5 * self.footprint.1 + self.protective_margin)
    }

    /// Clearance below which the LiDAR's warning field sees something and
    /// the base runs at its reduced speed limits.
    pub fn slow_zone_radius(&self) -> f64 {
        self.protective_field_radius() + self.warning_margin
    }

    /// Clearance a base path needs. The base turns in place at every
    /// waypoint, so the whole protective field must stay clear of
    /// everything the survey saw, plus room for path-following error.
    pub fn drive_radius(&self) -> f64 {
        self.protective_field_radius() + TRACKING_MARGIN
    }

    /// Clearance a station needs: the base turns in place there and stands
    /// still while the arm sweeps, so the same as a path.
    pub fn station_radius(&self) -> f64 {
        self.drive_radius()
    }

    /// Longest distance from the shoulder (joint 2) to the wrist centre.
    pub fn reach(&self) -> f64 {
        let l = self.arm.links();
        l[1].a.abs() + l[2].a.hypot(l[3].d)
    }

    /// Wrist centre for a scanner pose, world.
    pub fn wrist_centre(&self, world_from_scanner: &Isometry3<f64>) -> Vector3<f64> {
        let world_from_flange = world_from_scanner * self.flange_from_scanner.inverse();
        let d6 = self.arm.links()[5].d;
        (world_from_flange * Point3::new(0.0, 0.0, -d6)).coords
    }

    /// Shoulder position (joint 2 axis, for q1 = 0), world.
    pub fn shoulder(&self, station: [f64; 3]) -> Vector3<f64> {
        let l = self.arm.links();
        (self.world_from_arm(station) * Point3::new(l[0].a, 0.0, l[0].d)).coords
    }

    /// IK for a scanner pose from a station, nearest to `seed`.
    pub fn solve(
        &self,
        world_from_arm: &Isometry3<f64>,
        world_from_scanner: &Isometry3<f64>,
        seed: &Joints,
    ) -> Option<Joints> {
        let arm_from_flange =
            world_from_arm.inverse() * world_from_scanner * self.flange_from_scanner.inverse();
        self.arm.ik(&arm_from_flange, seed).ok()
    }

    /// `world_from_scanner` for joints `q` from a station.
    pub fn world_from_scanner(
        &self,
        world_from_arm: &Isometry3<f64>,
        q: &Joints,
    ) -> Isometry3<f64> {
        world_from_arm * self.arm.base_from_flange(q) * self.flange_from_scanner
    }

    /// Whether the arm at `q` keeps its clearance from the part and stays
    /// above the floor.
    pub fn arm_is_clear(
        &self,
        world_from_arm: &Isometry3<f64>,
        q: &Joints,
        part: &Collider,
    ) -> bool {
        let frames = self.arm.frames(q);
        let origins: Vec<Vector3<f64>> = frames
            .iter()
            .map(|f| (world_from_arm * f).translation.vector)
            .collect();
        if origins.iter().skip(2).any(|o| o.z < 0.05) {
            return false;
        }
        let r = self.link_radius + self.clearance;
        // The column (frames 0–1) stands on the base, far from the part.
        for pair in origins.windows(2).skip(1) {
            if part.capsule_hits(&pair[0], &pair[1], r) {
                return false;
            }
        }
        let flange = origins[origins.len() - 1];
        let scanner = self
            .world_from_scanner(world_from_arm, q)
            .translation
            .vector;
        !part.capsule_hits(&flange, &scanner, self.body_radius + self.clearance)
    }

    /// Whether the joint-space move `a` → `b` stays clear (sampled).
    pub fn transit_is_clear(
        &self,
        world_from_arm: &Isometry3<f64>,
        a: &Joints,
        b: &Joints,
        part: &Collider,
    ) -> bool {
        let span = (0..6).map(|j| (b[j] - a[j]).abs()).fold(0.0, f64::max);
        let n = (span / 0.1).ceil().max(1.0);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let steps = n as usize;
        (1..steps).all(|k| {
            #[allow(clippy::cast_precision_loss)]
            let t = k as f64 / n;
            let q: Joints = std::array::from_fn(|j| a[j] + t * (b[j] - a[j]));
            self.arm_is_clear(world_from_arm, &q, part)
        })
    }

    /// Solves a sweep from a station: IK at [`SWEEP_WAYPOINTS`] points
    /// (each seeded by the previous, no branch flips), every waypoint and
    /// the transit from home clear of the part.
    pub fn solve_sweep(
        &self,
        station: [f64; 3],
        view: &View,
        part: &Collider,
    ) -> Option<SweepSolution> {
        let world_from_arm = self.world_from_arm(station);
        let mut joints = Vec::with_capacity(SWEEP_WAYPOINTS);
        let mut seed = self.home;
        for k in 0..SWEEP_WAYPOINTS {
            #[allow(clippy::cast_precision_loss)]
            let t = k as f64 / (SWEEP_WAYPOINTS - 1) as f64;
            let q = self.solve(&world_from_arm, &view.world_from_scanner_at(t), &seed)?;
            if k > 0 {
                let step = (0..6).map(|j| (q[j] - seed[j]).abs()).fold(0.0, f64::max);
                if step > 0.8 * MAX_WAYPOINT_STEP {
                    return None;
                }
            }
            joints.push(q);
            seed = q;
        }
        if !joints
            .iter()
            .all(|q| self.arm_is_clear(&world_from_arm, q, part))
        {
            return None;
        }
        if !self.transit_is_clear(&world_from_arm, &self.home, &joints[0], part) {
            return None;
        }
        Some(SweepSolution { joints })
    }
}
