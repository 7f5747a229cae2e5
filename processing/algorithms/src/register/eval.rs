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
//! use mobiscan_algorithms::register::eval::{parse_bun_conf, random_rigid};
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

/// A synthetic registration problem: two partial scans of one part with a
/// known overlap, the source moved by a known transform.
#[derive(Debug, Clone)]
pub struct ScanPair {
    /// The moved view.
    pub source: PointCloud,
    /// The fixed view (in the part's frame).
    pub target: PointCloud,
    /// The true `target_from_source`.
    pub truth: Rigid,
    /// Where the source was scanned from, in the source's (moved) frame.
    pub source_viewpoint: [f64; 3],
    /// Where the target was scanned from.
    pub target_viewpoint: [f64; 3],
    /// Share of the source's points within two spacings of the target's
    /// when aligned.
    pub overlap: f64,
    /// Point spacing of the scans.
    pub spacing: f64,
}

/// Scanner settings of the low-feature study: clean returns (outliers are
/// SOR's business), range noise `noise` (model units).
pub fn study_scan_config(noise: f64) -> crate::synth::ScanConfig {
    crate::synth::ScanConfig {
        isolated_rate: 0.0,
        dust_rate: 0.0,
        noise_sigma: Some(noise),
        ..crate::synth::ScanConfig::default()
    }
}

/// Share of `a`'s points with a point of `b` within `distance`.
pub fn overlap_share(a: &[[f32; 3]], b: &[[f32; 3]], distance: f64) -> f64 {
    let Ok(index) = crate::geometry::search::PointIndex::build(b) else {
        return 0.0;
    };
    let d2 = distance * distance;
    let near = a
        .iter()
        .filter(|p| index.nearest(p).is_some_and(|(_, e)| f64::from(e) <= d2))
        .count();
    #[allow(clippy::cast_precision_loss)]
    let share = near as f64 / a.len().max(1) as f64;
    share
}

/// Two views of `mesh` from `a` and `b`, the second moved by a seeded
/// random rigid transform (any rotation, translation up to
/// `max_translation`) about its centroid.
///
/// # Errors
/// The mesh has no triangles.
pub fn scan_pair(
    mesh: &crate::mesh::TriangleMesh,
    config: &crate::synth::ScanConfig,
    views: [crate::synth::Viewpoint; 2],
    spacing: f64,
    seed: u64,
    max_translation: f64,
) -> Result<ScanPair, crate::mesh::MeshError> {
    let target = crate::synth::scan_from(mesh, config, &views[0..1], spacing, seed)?;
    let source = crate::synth::scan_from(mesh, config, &views[1..2], spacing, seed ^ 0xB0B)?;
    let overlap = overlap_share(&source.points, &target.points, 2.0 * spacing);
    let source_cloud = PointCloud::from_positions(source.points);
    let move_by = about_center(
        &random_rigid(seed.wrapping_mul(0x9E37_79B9) ^ 0x51, max_translation),
        centroid(&source_cloud),
    );
    Ok(ScanPair {
        source: transformed(&source_cloud, &move_by),
        target: PointCloud::from_positions(target.points),
        truth: move_by.inverse(),
        source_viewpoint: apply(&move_by, views[1].origin),
        target_viewpoint: views[0].origin,
        overlap,
        spacing,
    })
}

/// A scanner `standoff` from the surface point `aim` along the outward
/// direction `out`, looking back at it with the given fan half-angle.
pub fn looking_at(
    aim: [f64; 3],
    out: [f64; 3],
    standoff: f64,
    half_angle_deg: f64,
) -> crate::synth::Viewpoint {
    let l = (out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
        .sqrt()
        .max(1e-300);
    let o = out.map(|c| c / l);
    crate::synth::Viewpoint {
        origin: [0, 1, 2].map(|a| aim[a] + standoff * o[a]),
        forward: o.map(|c| -c),
        half_angle_deg,
    }
}

/// The large low-feature parts of the study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StudyPart {
    /// A 4 m fuselage-like barrel section: radius 2 m, 120° of arc.
    Barrel,
    /// The turbine-blade STL scaled ×100 (about 5 × 9 × 6 m).
    Blade,
}

/// The study's barrel mesh.
pub fn study_barrel() -> crate::mesh::TriangleMesh {
    crate::mesh::shapes::barrel(2.0, 4.0, 120.0, 480, 80)
}

/// Point spacing of the study's scans of `part`.
pub fn study_spacing(part: StudyPart) -> f64 {
    match part {
        StudyPart::Barrel => 0.008,
        StudyPart::Blade => 0.02,
    }
}

/// Range noise of the study's scans (0.3 mm, a laser line scanner at a
/// metre or two).
pub const STUDY_NOISE: f64 = 0.0003;

/// One seeded pair of the low-feature study, or `None` when its overlap
/// falls outside `overlap` (callers try the next seed). Barrel views look
/// radially at the section from 1.2 m, shifted along and around it; blade
/// views look at the part's centre from 9 m, 25–70° apart.
///
/// # Errors
/// The mesh has no triangles.
pub fn study_pair(
    part: StudyPart,
    mesh: &crate::mesh::TriangleMesh,
    seed: u64,
    overlap: std::ops::RangeInclusive<f64>,
) -> Result<Option<ScanPair>, crate::mesh::MeshError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5717_D1E5);
    let views = match part {
        StudyPart::Barrel => {
            let a0 = rng.random_range(-25.0f64..25.0).to_radians();
            let x0 = rng.random_range(1.0..1.5);
            let shift = rng.random_range(0.4..0.85);
            let aim = |x: f64, a: f64| [x, 2.0 * a.sin(), 2.0 * a.cos()];
            let out = |a: f64| [0.0, a.sin(), a.cos()];
            let a1 = a0 + 0.3 * shift * if rng.random::<bool>() { 1.0 } else { -1.0 };
            let x1 = x0 + 1.3 * shift;
            [
                looking_at(aim(x0, a0), out(a0), 1.2, 33.0),
                looking_at(aim(x1, a1), out(a1), 1.2, 33.0),
            ]
        }
        StudyPart::Blade => {
            let (lo, hi) = mesh.bounds();
            let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
            let unit = |v: [f64; 3]| {
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-300);
                v.map(|x| x / l)
            };
            let d0 = unit(std::array::from_fn(|_| StandardNormal.sample(&mut rng)));
            let r: [f64; 3] = std::array::from_fn(|_| StandardNormal.sample(&mut rng));
            // A direction perpendicular to d0.
            let dot = r[0] * d0[0] + r[1] * d0[1] + r[2] * d0[2];
            let perp = unit([0, 1, 2].map(|a| r[a] - dot * d0[a]));
            let angle = rng.random_range(25.0f64..70.0).to_radians();
            let d1 = [0, 1, 2].map(|a| d0[a] * angle.cos() + perp[a] * angle.sin());
            let view = |d: [f64; 3]| crate::synth::Viewpoint {
                origin: [0, 1, 2].map(|a| c[a] + 9.0 * d[a]),
                forward: d.map(|x| -x),
                half_angle_deg: 16.0,
            };
            [view(d0), view(d1)]
        }
    };
    let pair = scan_pair(
        mesh,
        &study_scan_config(STUDY_NOISE),
        views,
        study_spacing(part),
        seed,
        1.0,
    )?;
    if pair.source.len() < 1000 || pair.target.len() < 1000 || !overlap.contains(&pair.overlap) {
        return Ok(None);
    }
    Ok(Some(pair))
}
