//! Evaluation helpers shared by tests, benchmarks and studies: ground-truth
//! poses from a Stanford `bun.conf`, seeded random rigid perturbations, and
//! pose errors.
//!
//! `bun.conf` lines read `bmesh FILE tx ty tz qx qy qz qw`; the pose that
//! maps the scan into the common frame is `p = R(q') p_scan + t` with
//! `q' = (w = −qw, x, y, z)` (the file's quaternion conjugated; verified
//! numerically: with `qw` as written bun045 is off by about 3 cm). The
//! ground truth for registering `src` to `tgt` is `T_tgt⁻¹ T_src`.
//!
//! ```
//! use mobiscan_processing::register::eval::{parse_bun_conf, random_rigid};
//! let poses = parse_bun_conf("camera 0 0 0 0 0 0 1\nbmesh a.ply 1 2 3 0 0 0 1\n")?;
//! assert_eq!(poses[0].0, "a.ply");
//! assert!((poses[0].1.translation.vector.x - 1.0).abs() < 1e-12);
//! let (a, b) = (random_rigid(7, 0.5), random_rigid(7, 0.5));
//! assert_eq!(a, b);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::transform::{Rigid, apply, displacement_error, rotation_error_deg, translation_error};
use crate::cloud::PointCloud;

/// A `bun.conf` line cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {problem}")]
pub struct ConfError {
    /// 1-based line.
    pub line: usize,
    /// What is wrong.
    pub problem: String,
}

/// The `(file, world_from_scan)` poses of a `bun.conf`, in file order.
///
/// # Errors
/// A `bmesh` line without 7 numbers.
pub fn parse_bun_conf(text: &str) -> Result<Vec<(String, Rigid)>, ConfError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.first() != Some(&"bmesh") {
            continue;
        }
        let err = |problem: String| ConfError {
            line: n + 1,
            problem,
        };
        if fields.len() != 9 {
            return Err(err(format!("expected 9 fields, found {}", fields.len())));
        }
        let v: Vec<f64> = fields[2..]
            .iter()
            .map(|f| {
                f.parse::<f64>()
                    .map_err(|_| err(format!("{f:?} is not a number")))
            })
            .collect::<Result<_, _>>()?;
        let q = Quaternion::new(-v[6], v[3], v[4], v[5]);
        if q.norm().is_nan() || q.norm() <= 0.5 {
            return Err(err("the quaternion is not a rotation".into()));
        }
        let pose = Isometry3::from_parts(
            Translation3::new(v[0], v[1], v[2]),
            UnitQuaternion::from_quaternion(q),
        );
        out.push((fields[1].to_string(), pose));
    }
    Ok(out)
}

/// A seeded random rigid transform: rotation uniform over SO(3) (any
/// angle), translation uniform in a ball of radius `max_translation`.
pub fn random_rigid(seed: u64, max_translation: f64) -> Rigid {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // A normalised 4-D Gaussian is uniform on the unit quaternions.
    let q: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(&mut rng));
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
    let direction: [f64; 3] = std::array::from_fn(|_| StandardNormal.sample(&mut rng));
    let d = Vector3::from(direction);
    let radius = max_translation * rng.random::<f64>().cbrt();
    let t = if d.norm() > 0.0 {
        d / d.norm() * radius
    } else {
        d
    };
    Isometry3::from_parts(Translation3::from(t), rotation)
}

/// `perturbation` applied about `center`: `p ↦ R (p − c) + c + t`.
pub fn about_center(perturbation: &Rigid, center: [f64; 3]) -> Rigid {
    let c = Vector3::from(center);
    let shift = c + perturbation.translation.vector - perturbation.rotation * c;
    Isometry3::from_parts(Translation3::from(shift), perturbation.rotation)
}

/// A cloud with every point moved by `t` (in `f64`, origin kept).
pub fn transformed(cloud: &PointCloud, t: &Rigid) -> PointCloud {
    let o = cloud.origin();
    let positions: Vec<[f32; 3]> = (0..cloud.len())
        .map(|i| {
            let p = apply(t, cloud.point_in_frame(i));
            #[allow(clippy::cast_possible_truncation)]
            let local = [0, 1, 2].map(|a| (p[a] - o[a]) as f32);
            local
        })
        .collect();
    let mut out = PointCloud::with_origin(o);
    out.reserve(positions.len());
    for p in positions {
        out.push_local(p);
    }
    out
}

/// The centroid of a cloud in its frame.
pub fn centroid(cloud: &PointCloud) -> [f64; 3] {
    let mut s = [0.0; 3];
    for p in cloud.positions() {
        for a in 0..3 {
            s[a] += f64::from(p[a]);
        }
    }
    #[allow(clippy::cast_precision_loss)]
    let n = cloud.len().max(1) as f64;
    let o = cloud.origin();
    [0, 1, 2].map(|a| o[a] + s[a] / n)
}

/// How far an estimate is from the truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PoseError {
    /// Rotation angle between them, degrees.
    pub rotation_deg: f64,
    /// Distance between where they put the source centroid.
    pub displacement: f64,
    /// Distance between their translation parts.
    pub translation: f64,
}

impl PoseError {
    /// Compares `estimate` with `truth`, displacement taken at `at`.
    pub fn between(estimate: &Rigid, truth: &Rigid, at: [f64; 3]) -> Self {
        Self {
            rotation_deg: rotation_error_deg(estimate, truth),
            displacement: displacement_error(estimate, truth, at),
            translation: translation_error(estimate, truth),
        }
    }

    /// Within `deg` degrees and `distance` (displacement at the centroid).
    pub fn within(&self, deg: f64, distance: f64) -> bool {
        self.rotation_deg <= deg && self.displacement <= distance
    }
}
