//! The simulated optical tracker and laser line scanner: their own thread,
//! their own device clocks (offset + drift, injectable jumps), UDP
//! datagrams in the `mobiscan_shared::sensors` formats.
//!
//! - Tracker (~1 kHz): the true `tracker_from_marker` (base pose + arm FK +
//!   mount + hand-eye, through the fixed `world_from_tracker`) with
//!   Gaussian noise, a fixed transport latency plus exponential jitter,
//!   random line-of-sight occlusions (status "not visible"), and with a
//!   [`TrackerSight`] the marker seen only within the tracker's range and
//!   while neither the part nor the robot's base is in the way (ray cast,
//!   the planner's model: `mobiscan_algorithms::plan::tracker`).
//! - Scanner (~300 Hz × ~4000 points): a fan of rays in the scanner's x–z
//!   plane ray-cast against the part mesh from the scanner's true pose;
//!   range noise along the ray, dropouts that grow with the incidence angle,
//!   and dust outliers (returns in front of the surface) whose indices are
//!   written as ground truth on request, together with each frame's true
//!   host exposure time and `world_from_scanner`.
//!
//! Ray casting uses parry3d-f64's BVH; consecutive rays of a profile
//! usually hit the same triangle, so each ray first tries the previous
//! ray's triangle (exact Möller–Trumbore test) and every 16th ray is cast
//! through the BVH regardless, so an occluding edge is found within 16 rays.
//! Parts are read with the algorithms library's mesh readers; the
//! simulator never depends on rt-control or the processing service.
//!
//! ```
//! use mobiscan_sim::sensors::{Part, ScannerModel};
//! use nalgebra::{Isometry3, Vector3};
//! let world_from_scanner = Isometry3::identity();
//! let part = Part::panel_facing(&world_from_scanner, 0.25).unwrap();
//! let mut model = ScannerModel::default();
//! let hits = model.cast_profile(&part, &world_from_scanner);
//! assert!(hits.iter().filter(|h| h.is_some()).count() > 3900);
//! let r = hits[2000].unwrap();
//! assert!((r - 0.25).abs() < 0.03);
//! ```

use anyhow::{Context, Result};
use mobiscan_algorithms::mesh::TriangleMesh;
use mobiscan_algorithms::plan::tracker::{Sight, base_hides};
use mobiscan_shared::clock::monotonic_ns;
use mobiscan_shared::pose::Pose3;
use mobiscan_shared::sensors::{
    PROFILE_MAX_LEN, ProfileHeader, ProfilePoint, TRACKER_LEN, TrackerPacket, encode_profile,
};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d_f64::math::Vector as PVec;
use parry3d_f64::query::{Ray, RayCast};
use parry3d_f64::shape::TriMesh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::collections::VecDeque;
use std::io::Write;
use std::net::UdpSocket;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The part in the cell: a triangle mesh in world coordinates.
#[derive(Debug)]
pub struct Part {
    mesh: TriMesh,
    tris: Vec<[Vector3<f64>; 3]>,
    /// Triangles sharing an edge with each triangle.
    neighbours: Vec<[u32; 3]>,
}

impl Part {
    /// A 1.5 m × 1.0 m wavy panel (±20 mm waves, 30 000 triangles) facing
    /// the scanner pose `world_from_scanner` at `standoff` metres along its
    /// optical axis.
    ///
    /// # Errors
    /// The mesh could not be built.
    pub fn panel_facing(world_from_scanner: &Isometry3<f64>, standoff: f64) -> Result<Self> {
        let world_from_part = world_from_scanner
            * Isometry3::from_parts(
                Translation3::new(0.0, 0.0, standoff),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
            );
        let (nx, ny) = (150usize, 100usize);
        let mut verts = Vec::with_capacity((nx + 1) * (ny + 1));
        for j in 0..=ny {
            for i in 0..=nx {
                let x = -0.75 + 1.5 * i as f64 / nx as f64;
                // A third of a cell off centre: the scan plane of a scanner
                // square to the panel never runs exactly along a grid line.
                let y = -0.5 + (j as f64 + 1.0 / 3.0) / ny as f64;
                let z = 0.02
                    * (std::f64::consts::TAU * x / 0.5).sin()
                    * (std::f64::consts::TAU * y / 0.7).cos();
                verts.push(world_from_part * Point3::new(x, y, z));
            }
        }
        let mut idx = Vec::with_capacity(nx * ny * 2);
        let id = |i: usize, j: usize| (j * (nx + 1) + i) as u32;
        for j in 0..ny {
            for i in 0..nx {
                idx.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                idx.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        Self::from_mesh(&verts, &idx)
    }

    /// A part read from an STL file (binary or ASCII, metres; read by
    /// [`TriangleMesh::read`], which merges shared corners so neighbouring
    /// triangles are found), placed in the world by `world_from_part`.
    ///
    /// # Errors
    /// The file cannot be read or is not a valid STL (the message names the
    /// file and the byte or line), or it has no triangle with three
    /// distinct corners.
    pub fn from_stl(path: &std::path::Path, world_from_part: &Isometry3<f64>) -> Result<Self> {
        let mesh = TriangleMesh::read(path).with_context(|| format!("part {}", path.display()))?;
        let vertices_in_world: Vec<Point3<f64>> = mesh
            .vertices()
            .iter()
            .map(|v| world_from_part * Point3::from(*v))
            .collect();
        // Degenerate triangles (two corners equal) carry no surface.
        let triangles: Vec<[u32; 3]> = mesh
            .triangles()
            .iter()
            .copied()
            .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
            .collect();
        if triangles.is_empty() {
            anyhow::bail!("{}: no triangles", path.display());
        }
        Self::from_mesh(&vertices_in_world, &triangles)
    }

    /// From world-frame vertices and triangles.
    ///
    /// # Errors
    /// The mesh could not be built.
    pub fn from_mesh(verts: &[Point3<f64>], idx: &[[u32; 3]]) -> Result<Self> {
        let tris = idx
            .iter()
            .map(|t| t.map(|i| verts[i as usize].coords))
            .collect();
        let pv = verts.iter().map(|p| PVec::new(p.x, p.y, p.z)).collect();
        let mesh = TriMesh::new(pv, idx.to_vec()).context("part mesh")?;
        let mut edges: std::collections::HashMap<(u32, u32), Vec<u32>> = Default::default();
        for (t, tri) in idx.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                edges
                    .entry((a.min(b), a.max(b)))
                    .or_default()
                    .push(t as u32);
            }
        }
        let neighbours = idx
            .iter()
            .enumerate()
            .map(|(t, tri)| {
                let mut n = [u32::MAX; 3];
                for k in 0..3 {
                    let (a, b) = (tri[k], tri[(k + 1) % 3]);
                    if let Some(v) = edges.get(&(a.min(b), a.max(b))) {
                        n[k] = v
                            .iter()
                            .copied()
                            .find(|&o| o != t as u32)
                            .unwrap_or(u32::MAX);
                    }
                }
                n
            })
            .collect();
        Ok(Self {
            mesh,
            tris,
            neighbours,
        })
    }

    /// The hit on triangle `tri` or one of its neighbours (and theirs).
    fn cast_near(&self, tri: u32, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, u32)> {
        if let Some(r) = self.cast_tri(tri, o, d) {
            return Some((r, tri));
        }
        let n1 = self.neighbours.get(tri as usize)?;
        for &a in n1 {
            if let Some(r) = self.cast_tri(a, o, d) {
                return Some((r, a));
            }
        }
        for &a in n1 {
            for &b in self.neighbours.get(a as usize).into_iter().flatten() {
                if b != tri
                    && let Some(r) = self.cast_tri(b, o, d)
                {
                    return Some((r, b));
                }
            }
        }
        None
    }

    fn cast(&self, o: &Vector3<f64>, d: &Vector3<f64>, max: f64) -> Option<(f64, u32)> {
        let ray = Ray::new(PVec::new(o.x, o.y, o.z), PVec::new(d.x, d.y, d.z));
        let hit = self.mesh.cast_local_ray_and_get_normal(&ray, max, false)?;
        let f = match hit.feature {
            parry3d_f64::shape::FeatureId::Face(f) => f,
            _ => 0,
        } % self.tris.len().max(1) as u32;
        Some((hit.time_of_impact, f))
    }

    /// Möller–Trumbore against one triangle.
    fn cast_tri(&self, tri: u32, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let [a, b, c] = self.tris.get(tri as usize)?;
        let e1 = b - a;
        let e2 = c - a;
        let p = d.cross(&e2);
        let det = e1.dot(&p);
        if det.abs() < 1e-15 {
            return None;
        }
        let inv = 1.0 / det;
        let s = o - a;
        // A ray through a shared edge or vertex must hit one of the
        // triangles there: accept a hair outside the barycentric bounds.
        const EDGE: f64 = 1e-9;
        let u = s.dot(&p) * inv;
        if !(-EDGE..=1.0 + EDGE).contains(&u) {
            return None;
        }
        let q = s.cross(&e1);
        let v = d.dot(&q) * inv;
        if v < -EDGE || u + v > 1.0 + EDGE {
            return None;
        }
        let t = e2.dot(&q) * inv;
        (t > 0.0).then_some(t)
    }

    /// Unit normal of a triangle.
    fn normal(&self, tri: u32) -> Vector3<f64> {
        self.tris
            .get(tri as usize)
            .map_or(Vector3::z(), |[a, b, c]| {
                (b - a)
                    .cross(&(c - a))
                    .try_normalize(1e-18)
                    .unwrap_or(Vector3::z())
            })
    }
}

/// Line-scanner geometry and error model.
#[derive(Debug, Clone)]
pub struct ScannerModel {
    /// Points per profile.
    pub points: usize,
    /// Half opening angle of the laser fan, rad.
    pub half_angle: f64,
    /// Measuring range, m.
    pub min_range: f64,
    /// Measuring range, m.
    pub max_range: f64,
    /// Range noise σ along the ray, m.
    pub range_sigma: f64,
    /// Incidence angle where dropouts start, rad.
    pub dropout_start: f64,
    /// Incidence angle where every return drops out, rad.
    pub dropout_full: f64,
    /// Probability of a dust return per point.
    pub dust_rate: f64,
    last_tri: Option<u32>,
    normals: Vec<Option<Vector3<f64>>>,
    dirs: Vec<Vector3<f64>>,
}

impl Default for ScannerModel {
    fn default() -> Self {
        Self {
            points: 4000,
            // A 0.20 m line at the 0.30 m stand-off, as the demo missions'
            // scanner section says (planning and the simulated sensor agree).
            half_angle: (0.10f64 / 0.30).atan(),
            min_range: 0.1,
            max_range: 0.45,
            range_sigma: 30e-6,
            dropout_start: 60f64.to_radians(),
            dropout_full: 85f64.to_radians(),
            dust_rate: 0.002,
            last_tri: None,
            normals: Vec::new(),
            dirs: Vec::new(),
        }
    }
}

impl ScannerModel {
    /// Direction of ray `i` in the scanner frame.
    pub fn ray_in_scanner(&self, i: usize) -> Vector3<f64> {
        let n = self.points.max(2);
        let a = -self.half_angle + 2.0 * self.half_angle * i as f64 / (n - 1) as f64;
        Vector3::new(a.sin(), 0.0, a.cos())
    }

    /// Exact ranges of every ray (no noise), `None` for no hit.
    pub fn cast_profile(
        &mut self,
        part: &Part,
        world_from_scanner: &Isometry3<f64>,
    ) -> Vec<Option<f64>> {
        let o = world_from_scanner.translation.vector;
        self.last_tri = None;
        self.normals.clear();
        if self.dirs.len() != self.points {
            self.dirs = (0..self.points).map(|i| self.ray_in_scanner(i)).collect();
        }
        (0..self.points)
            .map(|i| {
                let d = world_from_scanner.rotation * self.dirs[i];
                let coherent = if i % 128 == 0 {
                    None
                } else {
                    self.last_tri.and_then(|t| part.cast_near(t, &o, &d))
                };
                let hit = coherent.or_else(|| part.cast(&o, &d, self.max_range));
                self.last_tri = hit.map(|h| h.1);
                let hit = hit.filter(|(r, _)| *r >= self.min_range && *r <= self.max_range);
                self.normals.push(hit.map(|(_, t)| part.normal(t)));
                hit.map(|(r, _)| r)
            })
            .collect()
    }

    /// A noisy profile: points (µm), and the indices of dust outliers.
    pub fn measure(
        &mut self,
        part: &Part,
        world_from_scanner: &Isometry3<f64>,
        rng: &mut ChaCha8Rng,
        out: &mut Vec<ProfilePoint>,
        dust: &mut Vec<u32>,
    ) {
        out.clear();
        dust.clear();
        let ranges = self.cast_profile(part, world_from_scanner);
        for (i, r) in ranges.iter().enumerate() {
            let Some(r) = *r else { continue };
            let d_s = self.dirs[i];
            let d_w = world_from_scanner.rotation * d_s;
            let n = self.normals[i].unwrap_or(Vector3::z());
            let inc = n.dot(&-d_w).abs().clamp(0.0, 1.0).acos();
            let p_drop = ((inc - self.dropout_start) / (self.dropout_full - self.dropout_start))
                .clamp(0.0, 1.0);
            if rng.random::<f64>() < p_drop {
                continue;
            }
            let (range, is_dust) = if rng.random::<f64>() < self.dust_rate {
                (r * (0.3 + 0.6 * rng.random::<f64>()), true)
            } else {
                (
                    r + self.range_sigma * rng.sample::<f64, _>(StandardNormal),
                    false,
                )
            };
            let p = d_s * range;
            let intensity = (255.0 * inc.cos()).clamp(1.0, 255.0) as u8;
            if is_dust {
                dust.push(out.len() as u32);
            }
            out.push(ProfilePoint {
                x_um: (p.x * 1e6).round() as i32,
                z_um: (p.z * 1e6).round() as i32,
                intensity,
                flags: u8::from(intensity < 20),
            });
        }
    }
}

/// The robot's true state, written by the physics loop with the host time
/// it holds for and the rates it is moving at.
///
/// The physics loop runs every 0.5 ms, but on a loaded machine it wakes
/// late: between two of its updates the stored state is a step function of
/// time, while a real robot moves on. Sensors therefore read the state
/// through [`TruthState::at`], which carries it forward (or back) at its
/// rates to the instant of their exposure, so the truth they sample is
/// continuous. (Without it, a tracker sample taken just before a late
/// physics update and one just after bracket a scanner exposure that saw
/// either the old or the new pose, and their interpolation is off by the
/// distance travelled during the stall: 1-3 mm at sweep speed, far more
/// than the stamping error being tested.)
///
/// ```
/// use mobiscan_sim::sensors::TruthState;
/// let s = TruthState { host_ns: 1_000_000_000, base_twist: [0.5, 0.0, 0.0], ..TruthState::default() };
/// let later = s.at(1_010_000_000);
/// assert!((later.base[0] - 0.005).abs() < 1e-12);
/// assert_eq!(later.host_ns, 1_010_000_000);
/// ```
#[derive(Debug, Clone, Copy, Default)]
pub struct TruthState {
    /// Host time (`CLOCK_MONOTONIC`, ns) the state holds for.
    pub host_ns: u64,
    /// `world_from_base`: x, y, theta.
    pub base: [f64; 3],
    /// Base twist in the base frame: forward, left (m/s), counter-clockwise (rad/s).
    pub base_twist: [f64; 3],
    /// Arm joints, rad.
    pub q: [f64; 6],
    /// Arm joint rates, rad/s.
    pub qd: [f64; 6],
}

impl TruthState {
    /// Longest stretch the state is carried forward or back, s: beyond it
    /// the physics loop is not late but stopped, and the robot with it.
    pub const MAX_CARRY_S: f64 = 0.1;

    /// The state at host time `host_ns`, carried at constant rates from
    /// the stored one (at most [`Self::MAX_CARRY_S`]).
    pub fn at(&self, host_ns: u64) -> Self {
        let dt = ((i128::from(host_ns) - i128::from(self.host_ns)) as f64 * 1e-9)
            .clamp(-Self::MAX_CARRY_S, Self::MAX_CARRY_S);
        let mut base = mobiscan_shared::mobile::Pose2 {
            x: self.base[0],
            y: self.base[1],
            theta: self.base[2],
        };
        let [vx, vy, wz] = self.base_twist;
        base.integrate(&mobiscan_shared::mobile::Twist2 { vx, vy, wz }, dt);
        let mut q = self.q;
        for (q, qd) in q.iter_mut().zip(self.qd) {
            *q += qd * dt;
        }
        Self {
            host_ns,
            base: [base.x, base.y, base.theta],
            q,
            ..*self
        }
    }
}

/// A device clock: `device = (host − t0)·(1 + drift) + offset + jumps`.
#[derive(Debug, Clone, Copy)]
pub struct DeviceClock {
    /// Host time the clock counts from, ns.
    pub t0: u64,
    /// ns.
    pub offset_ns: u64,
    /// Fractional rate error.
    pub drift: f64,
    /// Accumulated jumps, ns (may be negative).
    pub jump_ns: i64,
}

impl DeviceClock {
    /// Device time at host time `h`.
    pub fn at(&self, h: u64) -> u64 {
        let d = h.saturating_sub(self.t0) as f64 * (1.0 + self.drift);
        (d as i64 + self.offset_ns as i64 + self.jump_ns).max(0) as u64
    }
}

/// Faults the sensor thread applies.
#[derive(Debug, Clone, Default)]
pub struct SensorFaults {
    /// Marker hidden until this host time.
    pub occluded_until: u64,
    /// Tracker clock jump to apply, ns.
    pub tracker_jump_ns: i64,
    /// Scanner clock jump to apply, ns.
    pub scanner_jump_ns: i64,
    /// Send the next N datagrams twice.
    pub duplicate: u32,
    /// Truncate the next N profile datagrams.
    pub truncate: u32,
    /// Stop the tracker (all packets lost) until this host time.
    pub tracker_silent_until: u64,
    /// Lose the next N profile datagrams (never sent).
    pub scanner_drop: u32,
    /// Hold each of the next N profile datagrams back until after the one
    /// that follows it (delivered out of order).
    pub scanner_reorder: u32,
    /// Send the next N profile datagrams twice.
    pub scanner_duplicate: u32,
    /// Tracker poses read displaced along the scanner's optical axis until
    /// this time, by this many metres (`tracker-pose-offset`).
    pub pose_offset: Option<(u64, f64)>,
}

/// Sensor simulation settings.
#[derive(Debug, Clone)]
pub struct SensorOptions {
    /// Tracker datagrams go here.
    pub tracker_addr: String,
    /// Profile datagrams go here.
    pub scanner_addr: String,
    /// Tracker rate, Hz.
    pub tracker_hz: f64,
    /// Profile rate, Hz.
    pub scanner_hz: f64,
    /// Points per profile.
    pub points: usize,
    /// Tracker fixed latency, ns (matches the datasheet value in the config).
    pub tracker_latency_ns: u64,
    /// Scanner fixed latency, ns.
    pub scanner_latency_ns: u64,
    /// Random occlusions per second.
    pub occlusion_rate: f64,
    /// Dust rate per point.
    pub dust_rate: f64,
    /// Ground truth (one JSON line per profile: seq, host time, pose, dust indices).
    pub truth_out: Option<PathBuf>,
    /// Seed.
    pub seed: u64,
    /// The part: an STL file (metres) and `world_from_part` as
    /// x, y, z, roll, pitch, yaw; `None`: a panel facing the start pose.
    pub part: Option<(PathBuf, [f64; 6])>,
    /// The tracker's range and line of sight (`None`: it sees the marker
    /// everywhere but for the random occlusions).
    pub tracker_sight: Option<TrackerSight>,
}

/// What the tracker can see: the marker within `range_m`, with neither
/// the part nor the base (a box over the footprint, from the floor to
/// `base_height_m`) between.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerSight {
    /// Longest 6-DoF distance, m.
    pub range_m: f64,
    /// Base footprint length and width, m.
    pub footprint_m: (f64, f64),
    /// Height of the base's top, m.
    pub base_height_m: f64,
}

impl TrackerSight {
    /// Whether the tracker at `world_from_tracker` sees the marker at
    /// `marker_in_world` with the base at `base` (`[x, y, theta]`).
    fn sees(
        &self,
        part: &Part,
        world_from_tracker: &Isometry3<f64>,
        marker_in_world: &Vector3<f64>,
        base: [f64; 3],
    ) -> Sight {
        let tracker = world_from_tracker.translation.vector;
        let d = marker_in_world - tracker;
        let distance = d.norm();
        if distance > self.range_m {
            return Sight::OutOfRange;
        }
        if base_hides(
            self.footprint_m,
            self.base_height_m,
            base,
            tracker.into(),
            (*marker_in_world).into(),
        ) {
            return Sight::Base;
        }
        // A centimetre short of the marker: it sits on the scanner.
        if distance > 0.01
            && part
                .cast(&tracker, &(d / distance), distance - 0.01)
                .is_some()
        {
            return Sight::Part;
        }
        Sight::Clear
    }
}

impl Default for SensorOptions {
    fn default() -> Self {
        Self {
            tracker_addr: "127.0.0.1:7502".into(),
            scanner_addr: "127.0.0.1:7503".into(),
            tracker_hz: 1000.0,
            scanner_hz: 300.0,
            points: 4000,
            tracker_latency_ns: 2_000_000,
            scanner_latency_ns: 1_000_000,
            occlusion_rate: 0.0,
            dust_rate: 0.002,
            truth_out: None,
            seed: 11,
            part: None,
            tracker_sight: None,
        }
    }
}

/// Counters reported in the simulator summary.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct SensorStats {
    /// Tracker datagrams sent.
    pub tracker_sent: u64,
    /// Of which "not visible".
    pub tracker_occluded: u64,
    /// Of those, beyond the tracker's range ([`TrackerSight`]).
    pub tracker_out_of_range: u64,
    /// Of those, with the part in the way.
    pub tracker_behind_part: u64,
    /// Of those, with the robot's base in the way.
    pub tracker_behind_base: u64,
    /// Profiles sent.
    pub profiles_sent: u64,
    /// Points sent.
    pub points_sent: u64,
    /// Dust outliers sent.
    pub dust_sent: u64,
    /// Duplicated datagrams sent.
    pub duplicated: u64,
    /// Truncated datagrams sent.
    pub truncated: u64,
    /// Profile datagrams lost on purpose (`scanner-drop`).
    pub profiles_dropped: u64,
    /// Profile datagrams delivered after their successor (`scanner-reorder`).
    pub profiles_reordered: u64,
    /// Tracker datagrams that went out (duplicates included, silent ones not).
    pub tracker_datagrams: u64,
    /// Profile datagrams that went out (duplicates included, dropped ones not).
    pub scanner_datagrams: u64,
    /// Largest time a profile took to ray-cast, µs.
    pub max_cast_us: u64,
    /// Total ray-casting time, µs.
    pub cast_us_total: u64,
}

/// The fixed geometry the sensors need.
#[derive(Debug, Clone)]
pub struct Rig {
    /// Arm model.
    pub arm: mobiscan_shared::kinematics::Arm,
    /// `base_from_arm`.
    pub base_from_arm: Isometry3<f64>,
    /// `flange_from_scanner`.
    pub flange_from_scanner: Isometry3<f64>,
    /// True `marker_from_scanner`.
    pub marker_from_scanner: Isometry3<f64>,
    /// `world_from_tracker`.
    pub world_from_tracker: Isometry3<f64>,
}

impl Rig {
    /// True `world_from_scanner`.
    pub fn world_from_scanner(&self, s: &TruthState) -> Isometry3<f64> {
        let world_from_base = Isometry3::from_parts(
            Translation3::new(s.base[0], s.base[1], 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, s.base[2]),
        );
        world_from_base
            * self.base_from_arm
            * self.arm.base_from_flange(&s.q)
            * self.flange_from_scanner
    }

    /// True `tracker_from_marker`.
    pub fn tracker_from_marker(&self, s: &TruthState) -> Isometry3<f64> {
        self.world_from_tracker.inverse()
            * self.world_from_scanner(s)
            * self.marker_from_scanner.inverse()
    }
}

#[derive(Debug)]
struct Pending {
    due: u64,
    bytes: Vec<u8>,
}

fn sleep_until(t: u64) {
    let now = monotonic_ns();
    if t > now {
        std::thread::sleep(Duration::from_nanos((t - now).min(2_000_000)));
    }
}

/// Everything the sensor threads share.
#[derive(Debug, Clone)]
pub struct SensorShared {
    /// The robot's true state.
    pub truth: Arc<Mutex<TruthState>>,
    /// Injected faults.
    pub faults: Arc<Mutex<SensorFaults>>,
    /// Counters.
    pub stats: Arc<Mutex<SensorStats>>,
    /// Set to end the threads.
    pub stop: Arc<AtomicBool>,
}

/// Sends the queued datagrams due by `now` (in due order), each twice
/// while `dup` lasts; returns how many datagrams went out.
fn send_due(
    sock: &UdpSocket,
    addr: &str,
    now: u64,
    queue: &mut VecDeque<Pending>,
    dup: &mut u32,
    stats: &Mutex<SensorStats>,
) -> u64 {
    let mut sent = 0;
    queue.make_contiguous().sort_by_key(|p| p.due);
    while queue.front().is_some_and(|p| p.due <= now) {
        let Some(p) = queue.pop_front() else { break };
        let _ = sock.send_to(&p.bytes, addr);
        sent += 1;
        if *dup > 0 {
            *dup -= 1;
            let _ = sock.send_to(&p.bytes, addr);
            sent += 1;
            if let Ok(mut s) = stats.lock() {
                s.duplicated += 1;
            }
        }
    }
    sent
}

/// The simulated optical tracker: its device clock, noise, occlusions,
/// pose faults and transport latency. Time is whatever the caller runs on
/// (host `CLOCK_MONOTONIC` when free-running, simulated time in lockstep):
/// the same code gives the same datagrams for the same instants.
#[derive(Debug)]
pub struct TrackerDevice {
    clock: DeviceClock,
    rng: ChaCha8Rng,
    period: u64,
    next: u64,
    seq: u32,
    queue: VecDeque<Pending>,
    occluded_until: u64,
    silent_until: u64,
    dup: u32,
    offset_until: u64,
    offset_m: f64,
    occlusion_rate: f64,
    sight: Option<TrackerSight>,
    latency_ns: u64,
    /// Mean of the exponential transport jitter, ns.
    jitter_mean_ns: f64,
}

/// Why a stepped (lockstep) sensor has no random transport jitter: the
/// tick already delivers each datagram up to one tick late, which is the
/// jitter; a random one on top would make the rare datagram whose jitter
/// rounds to zero and lands exactly on a tick a lone low outlier, and the
/// receivers' minimum-latency clock maps would take it as the clock's
/// offset for the 8 s it stays in their fit (1 ms off, seen as a 1 ms
/// disagreement between the tracker's and the arm's pose).
const STEPPED_JITTER_NS: f64 = 0.0;

impl TrackerDevice {
    /// A tracker whose clock starts at `t0`, first sample one period later.
    pub fn new(opts: &SensorOptions, t0: u64) -> Self {
        let period = (1e9 / opts.tracker_hz) as u64;
        Self {
            clock: DeviceClock {
                t0,
                offset_ns: 7_000_000_000,
                drift: 50e-6,
                jump_ns: 0,
            },
            rng: ChaCha8Rng::seed_from_u64(opts.seed),
            period,
            next: t0 + period,
            seq: 0,
            queue: VecDeque::new(),
            occluded_until: 0,
            silent_until: 0,
            dup: 0,
            offset_until: 0,
            offset_m: 0.0,
            occlusion_rate: opts.occlusion_rate,
            sight: opts.tracker_sight,
            latency_ns: opts.tracker_latency_ns,
            jitter_mean_ns: 200e3,
        }
    }

    /// Stepped on simulated time: no random jitter ([`STEPPED_JITTER_NS`]).
    pub fn stepped(mut self) -> Self {
        self.jitter_mean_ns = STEPPED_JITTER_NS;
        self
    }

    /// When the next sample is due.
    pub fn next_due(&self) -> u64 {
        self.next
    }

    /// The earliest queued datagram's due time.
    fn first_due(&self) -> Option<u64> {
        self.queue.iter().map(|p| p.due).min()
    }

    /// Takes the faults aimed at the tracker.
    fn take_faults(&mut self, f: &mut SensorFaults) {
        self.occluded_until = self
            .occluded_until
            .max(std::mem::take(&mut f.occluded_until));
        self.silent_until = self
            .silent_until
            .max(std::mem::take(&mut f.tracker_silent_until));
        self.clock.jump_ns += std::mem::take(&mut f.tracker_jump_ns);
        self.dup += std::mem::take(&mut f.duplicate);
        if let Some((until, m)) = f.pose_offset.take() {
            self.offset_until = until;
            self.offset_m = m;
        }
    }

    /// Samples the marker at `t` (the truth already carried to `t`) and
    /// queues the datagram for `t` + latency + jitter.
    fn sample(
        &mut self,
        t: u64,
        truth: &TruthState,
        rig: &Rig,
        part: &Part,
        stats: &Mutex<SensorStats>,
    ) {
        self.next = (self.next + self.period).max(t);
        let rng = &mut self.rng;
        if self.occlusion_rate > 0.0
            && rng.random::<f64>() < self.occlusion_rate * self.period as f64 * 1e-9
        {
            self.occluded_until = t + (20e6 + 130e6 * rng.random::<f64>()) as u64;
        }
        let true_pose = rig.tracker_from_marker(truth);
        let seen = self.sight.map_or(Sight::Clear, |sight| {
            let marker_in_world = (rig.world_from_tracker * true_pose).translation.vector;
            sight.sees(part, &rig.world_from_tracker, &marker_in_world, truth.base)
        });
        let visible = t >= self.occluded_until && seen == Sight::Clear;
        let mut translation = true_pose.translation.vector
            + Vector3::<f64>::from_fn(|_, _| rng.sample(StandardNormal)) * 20e-6;
        if t < self.offset_until {
            // A mis-posed stretch (`tracker-pose-offset`): the pose reads
            // displaced along the scanner's optical axis, which moves the
            // measured surface off the true one by the same amount.
            let tracker_from_scanner = true_pose * rig.marker_from_scanner;
            translation += tracker_from_scanner.rotation * Vector3::z() * self.offset_m;
        }
        let noisy = Isometry3::from_parts(
            Translation3::from(translation),
            UnitQuaternion::from_scaled_axis(
                Vector3::<f64>::from_fn(|_, _| rng.sample(StandardNormal)) * 20e-6,
            ) * true_pose.rotation,
        );
        let p = TrackerPacket {
            seq: self.seq,
            device_time_ns: self.clock.at(t),
            visible,
            quality: if visible {
                0.9 + 0.1 * rng.random::<f64>() as f32
            } else {
                0.0
            },
            tracker_from_marker: Pose3::from_isometry(&noisy),
        };
        self.seq = self.seq.wrapping_add(1);
        let mut b = [0u8; TRACKER_LEN];
        p.encode(&mut b);
        if let Ok(mut st) = stats.lock() {
            st.tracker_sent += 1;
            st.tracker_occluded += u64::from(!visible);
            st.tracker_out_of_range += u64::from(seen == Sight::OutOfRange);
            st.tracker_behind_part += u64::from(seen == Sight::Part);
            st.tracker_behind_base += u64::from(seen == Sight::Base);
        }
        if self.silent_until <= t {
            let jitter = (-(rng.random::<f64>().max(1e-12)).ln() * self.jitter_mean_ns) as u64;
            self.queue.push_back(Pending {
                due: t + self.latency_ns + jitter,
                bytes: b.to_vec(),
            });
        }
    }

    /// Sends what is due by `now`; returns the datagrams sent.
    fn send_due(
        &mut self,
        sock: &UdpSocket,
        addr: &str,
        now: u64,
        stats: &Mutex<SensorStats>,
    ) -> u64 {
        let n = send_due(sock, addr, now, &mut self.queue, &mut self.dup, stats);
        if let Ok(mut st) = stats.lock() {
            st.tracker_datagrams += n;
        }
        n
    }
}

/// The simulated line scanner: its device clock, ray casting against the
/// part, noise and dust, datagram faults, latency, and the ground-truth
/// file. Time as for [`TrackerDevice`].
#[derive(Debug)]
pub struct ScannerDevice {
    clock: DeviceClock,
    rng: ChaCha8Rng,
    model: ScannerModel,
    period: u64,
    next: u64,
    seq: u32,
    queue: VecDeque<Pending>,
    pts: Vec<ProfilePoint>,
    dust: Vec<u32>,
    buf: Vec<u8>,
    dup: u32,
    trunc: u32,
    drop_n: u32,
    reorder: u32,
    swapped: bool,
    latency_ns: u64,
    /// Mean of the exponential transport jitter, ns.
    jitter_mean_ns: f64,
    truth_out: Option<std::io::BufWriter<std::fs::File>>,
}

impl ScannerDevice {
    /// A scanner whose clock starts at `t0`, first profile one period later.
    ///
    /// # Errors
    /// The ground-truth file cannot be created.
    pub fn new(opts: &SensorOptions, t0: u64) -> Result<Self> {
        let truth_out = match &opts.truth_out {
            Some(p) => Some(std::io::BufWriter::new(
                std::fs::File::create(p)
                    .with_context(|| format!("cannot create {}", p.display()))?,
            )),
            None => None,
        };
        let period = (1e9 / opts.scanner_hz) as u64;
        Ok(Self {
            clock: DeviceClock {
                t0,
                offset_ns: 123_000_000_000,
                drift: -30e-6,
                jump_ns: 0,
            },
            rng: ChaCha8Rng::seed_from_u64(opts.seed ^ 0xABCD),
            model: ScannerModel {
                points: opts.points,
                dust_rate: opts.dust_rate,
                ..ScannerModel::default()
            },
            period,
            next: t0 + period,
            seq: 0,
            queue: VecDeque::new(),
            pts: Vec::new(),
            dust: Vec::new(),
            buf: vec![0u8; PROFILE_MAX_LEN],
            dup: 0,
            trunc: 0,
            drop_n: 0,
            reorder: 0,
            swapped: false,
            latency_ns: opts.scanner_latency_ns,
            jitter_mean_ns: 100e3,
            truth_out,
        })
    }

    /// Stepped on simulated time: no random jitter ([`STEPPED_JITTER_NS`]).
    pub fn stepped(mut self) -> Self {
        self.jitter_mean_ns = STEPPED_JITTER_NS;
        self
    }

    /// When the next profile is due.
    pub fn next_due(&self) -> u64 {
        self.next
    }

    fn first_due(&self) -> Option<u64> {
        self.queue.iter().map(|p| p.due).min()
    }

    /// Takes the faults aimed at the scanner.
    fn take_faults(&mut self, f: &mut SensorFaults) {
        self.clock.jump_ns += std::mem::take(&mut f.scanner_jump_ns);
        self.trunc += std::mem::take(&mut f.truncate);
        self.drop_n += std::mem::take(&mut f.scanner_drop);
        self.reorder += std::mem::take(&mut f.scanner_reorder);
        self.dup += std::mem::take(&mut f.scanner_duplicate);
    }

    /// Measures a profile exposed at `t` from `world_from_scanner` and
    /// queues its datagram. `cast_done` is when the ray casting finished on
    /// the caller's clock (free-running: a slow cast delays the datagram
    /// further, never the exposure stamp; lockstep: `t`).
    fn measure(
        &mut self,
        t: u64,
        world_from_scanner: &Isometry3<f64>,
        part: &Part,
        stats: &Mutex<SensorStats>,
        cast_done: impl FnOnce() -> u64,
    ) {
        self.next = (self.next + self.period).max(t);
        let c0 = monotonic_ns();
        self.model.measure(
            part,
            world_from_scanner,
            &mut self.rng,
            &mut self.pts,
            &mut self.dust,
        );
        let cast_us = (monotonic_ns() - c0) / 1000;
        let done = cast_done();
        let header = ProfileHeader {
            seq: self.seq,
            device_time_ns: self.clock.at(t),
            exposure_ns: 200_000,
            count: self.pts.len() as u16,
        };
        self.seq = self.seq.wrapping_add(1);
        if let Ok(mut n) = encode_profile(&header, &self.pts, &mut self.buf) {
            let mut st = stats.lock().map(|s| *s).unwrap_or_default();
            if self.trunc > 0 {
                self.trunc -= 1;
                n = n.saturating_sub(7);
                st.truncated += 1;
            }
            let jitter = (-(self.rng.random::<f64>().max(1e-12)).ln() * self.jitter_mean_ns) as u64;
            let mut due = (t + self.latency_ns).max(done) + jitter;
            if self.reorder > 0 && !self.swapped {
                // Held back one and a half periods: it leaves after the
                // next profile, which itself goes out on time (a swapped pair).
                self.reorder -= 1;
                due += self.period + self.period / 2;
                st.profiles_reordered += 1;
                self.swapped = true;
            } else {
                self.swapped = false;
            }
            if self.drop_n > 0 {
                // Lost on the wire: measured (and in the truth file), never sent.
                self.drop_n -= 1;
                st.profiles_dropped += 1;
            } else {
                self.queue.push_back(Pending {
                    due,
                    bytes: self.buf[..n].to_vec(),
                });
            }
            st.profiles_sent += 1;
            st.points_sent += self.pts.len() as u64;
            st.dust_sent += self.dust.len() as u64;
            st.max_cast_us = st.max_cast_us.max(cast_us);
            st.cast_us_total += cast_us;
            if let Ok(mut g) = stats.lock() {
                // The tracker's counters move on their own thread.
                *g = SensorStats {
                    tracker_sent: g.tracker_sent,
                    tracker_occluded: g.tracker_occluded,
                    tracker_out_of_range: g.tracker_out_of_range,
                    tracker_behind_part: g.tracker_behind_part,
                    tracker_behind_base: g.tracker_behind_base,
                    tracker_datagrams: g.tracker_datagrams,
                    duplicated: g.duplicated,
                    ..st
                };
            }
        }
        if let Some(wr) = &mut self.truth_out {
            let p = Pose3::from_isometry(world_from_scanner);
            let _ = writeln!(
                wr,
                "{{\"seq\":{},\"host_time_ns\":{},\"world_from_scanner\":{{\"translation\":{:?},\"rotation\":{:?}}},\"points\":{},\"dust\":{:?}}}",
                header.seq,
                t,
                p.translation,
                p.rotation,
                self.pts.len(),
                self.dust
            );
        }
    }

    /// Sends what is due by `now`; returns the datagrams sent.
    fn send_due(
        &mut self,
        sock: &UdpSocket,
        addr: &str,
        now: u64,
        stats: &Mutex<SensorStats>,
    ) -> u64 {
        let n = send_due(sock, addr, now, &mut self.queue, &mut self.dup, stats);
        if let Ok(mut st) = stats.lock() {
            st.scanner_datagrams += n;
        }
        n
    }

    fn flush(&mut self) {
        if let Some(w) = &mut self.truth_out {
            let _ = w.flush();
        }
    }
}

/// Starts the tracker and scanner threads (they run until `shared.stop`),
/// free-running on the host's `CLOCK_MONOTONIC`.
///
/// # Errors
/// Socket or file errors at start.
pub fn spawn(
    rig: Rig,
    part: Arc<Part>,
    opts: SensorOptions,
    shared: SensorShared,
) -> Result<Vec<std::thread::JoinHandle<()>>> {
    let t0 = monotonic_ns();
    let mut tracker = TrackerDevice::new(&opts, t0);
    let mut scanner = ScannerDevice::new(&opts, t0)?;
    let tsock = UdpSocket::bind("127.0.0.1:0")?;
    let ssock = UdpSocket::bind("127.0.0.1:0")?;
    let mut handles = Vec::new();
    {
        let (rig, opts, sh) = (rig.clone(), opts.clone(), shared.clone());
        let tracker_part = Arc::clone(&part);
        handles.push(
            std::thread::Builder::new()
                .name("sim-tracker".into())
                .spawn(move || {
                    while !sh.stop.load(Ordering::Relaxed) {
                        let now = monotonic_ns();
                        if let Ok(mut f) = sh.faults.lock() {
                            tracker.take_faults(&mut f);
                        }
                        if now >= tracker.next_due() {
                            // Stamp the sample when the truth is read (a late
                            // wake-up must not label a later pose with the
                            // scheduled time).
                            let s = sh.truth.lock().map(|s| s.at(now)).unwrap_or_default();
                            tracker.sample(now, &s, &rig, &tracker_part, &sh.stats);
                        }
                        tracker.send_due(&tsock, &opts.tracker_addr, monotonic_ns(), &sh.stats);
                        let next = tracker.next_due();
                        sleep_until(tracker.first_due().map_or(next, |d| d.min(next)));
                    }
                })?,
        );
    }
    {
        let sh = shared;
        handles.push(
            std::thread::Builder::new()
                .name("sim-scanner".into())
                .spawn(move || {
                    while !sh.stop.load(Ordering::Relaxed) {
                        let now = monotonic_ns();
                        if let Ok(mut f) = sh.faults.lock() {
                            scanner.take_faults(&mut f);
                        }
                        if now >= scanner.next_due() {
                            let s = sh.truth.lock().map(|s| s.at(now)).unwrap_or_default();
                            let w = rig.world_from_scanner(&s);
                            scanner.measure(now, &w, &part, &sh.stats, monotonic_ns);
                        }
                        scanner.send_due(&ssock, &opts.scanner_addr, monotonic_ns(), &sh.stats);
                        let next = scanner.next_due();
                        sleep_until(scanner.first_due().map_or(next, |d| d.min(next)));
                    }
                    scanner.flush();
                })?,
        );
    }
    Ok(handles)
}

/// Both sensors stepped on simulated time, inside the simulator's lockstep
/// tick: each tracker sample and each profile at its exact instant, the
/// truth carried to it from the end of the tick, every datagram due by the
/// end of the tick sent before the tick is answered. Nothing depends on
/// how fast the host runs.
#[derive(Debug)]
pub struct SensorStepper {
    rig: Rig,
    part: Arc<Part>,
    opts: SensorOptions,
    tracker: TrackerDevice,
    scanner: ScannerDevice,
    tsock: UdpSocket,
    ssock: UdpSocket,
}

impl SensorStepper {
    /// Sensors whose clocks start at simulated time `t0`.
    ///
    /// # Errors
    /// Socket or file errors.
    pub fn create(rig: Rig, part: Arc<Part>, opts: SensorOptions, t0: u64) -> Result<Self> {
        Ok(Self {
            tracker: TrackerDevice::new(&opts, t0).stepped(),
            scanner: ScannerDevice::new(&opts, t0)?.stepped(),
            tsock: UdpSocket::bind("127.0.0.1:0")?,
            ssock: UdpSocket::bind("127.0.0.1:0")?,
            rig,
            part,
            opts,
        })
    }

    /// Samples both sensors at every instant up to `to_ns` (the truth given
    /// for `to_ns`, with its rates) and sends what is due by then.
    pub fn advance(
        &mut self,
        to_ns: u64,
        truth: &TruthState,
        faults: &Mutex<SensorFaults>,
        stats: &Mutex<SensorStats>,
    ) {
        if let Ok(mut f) = faults.lock() {
            self.tracker.take_faults(&mut f);
            self.scanner.take_faults(&mut f);
        }
        // Interleaved in time order, so a datagram of one never waits for
        // the other's later instants.
        loop {
            let (tn, sn) = (self.tracker.next_due(), self.scanner.next_due());
            if tn.min(sn) > to_ns {
                break;
            }
            if tn <= sn {
                self.tracker
                    .sample(tn, &truth.at(tn), &self.rig, &self.part, stats);
            } else {
                let w = self.rig.world_from_scanner(&truth.at(sn));
                self.scanner.measure(sn, &w, &self.part, stats, || sn);
            }
        }
        self.tracker
            .send_due(&self.tsock, &self.opts.tracker_addr, to_ns, stats);
        self.scanner
            .send_due(&self.ssock, &self.opts.scanner_addr, to_ns, stats);
    }

    /// Flushes the ground-truth file.
    pub fn flush(&mut self) {
        self.scanner.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 6 m long, 2.5 m tall wall along x at y = 0.
    fn wall() -> Part {
        let mesh = mobiscan_algorithms::mesh::shapes::cuboid([-3.0, -0.1, 0.0], [3.0, 0.1, 2.5]);
        let verts: Vec<Point3<f64>> = mesh.vertices().iter().map(|v| Point3::from(*v)).collect();
        Part::from_mesh(&verts, mesh.triangles()).unwrap()
    }

    fn at(x: f64, y: f64, z: f64) -> Isometry3<f64> {
        Isometry3::translation(x, y, z)
    }

    #[test]
    fn the_tracker_sees_the_marker_only_in_range_and_in_line_of_sight() {
        let part = wall();
        let sight = TrackerSight {
            range_m: 7.0,
            footprint_m: (1.0, 0.7),
            base_height_m: 0.75,
        };
        let base = [0.0, -2.0, 0.0];
        // Over the base to a marker at arm height on the near side.
        let marker = Vector3::new(0.0, -1.0, 1.0);
        assert_eq!(
            sight.sees(&part, &at(0.0, -4.0, 1.7), &marker, base),
            Sight::Clear
        );
        // A low tracker behind the base, a low marker in front of it.
        let low = Vector3::new(0.0, -1.0, 0.4);
        assert_eq!(
            sight.sees(&part, &at(0.0, -4.0, 0.3), &low, base),
            Sight::Base
        );
        // From the far side of the wall.
        assert_eq!(
            sight.sees(&part, &at(0.0, 4.0, 1.7), &marker, base),
            Sight::Part
        );
        // Past the wall's end it is in view again, and beyond the range not.
        assert_eq!(
            sight.sees(&part, &at(6.0, 0.5, 1.7), &marker, base),
            Sight::Clear
        );
        assert_eq!(
            sight.sees(&part, &at(0.0, -8.5, 1.7), &marker, base),
            Sight::OutOfRange
        );
    }
}
