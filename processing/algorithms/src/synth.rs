//! Seeded synthetic scans of a mesh, with outliers whose labels are known.
//!
//! A line scanner is modelled as a fan of rays from a viewpoint, swept
//! profile by profile, so that points come out in scan order as a real
//! scanner delivers them. Each ray is cast against the mesh; the return gets
//! range noise that grows with the incidence angle, and is lost beyond the
//! maximum incidence or, near it, with rising probability. Outliers of three
//! kinds are mixed in where a scanner produces them:
//!
//! - *air*: dust or a reflection in the beam, somewhere between scanner and
//!   surface;
//! - *near*: mixed pixels and multipath, a few point spacings off the surface;
//! - *far*: stray returns anywhere in the part's bounding box;
//! - *dust clusters*: a handful of returns from one dust particle, clustered
//!   within about a point spacing, in the beam.
//!
//! Everything is derived from the seed, per profile, so the result does not
//! depend on how many threads ran it.
//!
//! ```
//! use mobiscan_algorithms::mesh::TriangleMesh;
//! use mobiscan_algorithms::synth::{scan_mesh, ScanConfig};
//! let plate = TriangleMesh::try_new(
//!     vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
//!     vec![[0, 1, 2], [0, 2, 3]],
//! )?;
//! let scan = scan_mesh(&plate, &ScanConfig { target_points: 5_000, ..ScanConfig::default() }, 1)?;
//! assert!(scan.points.len() > 1_000);
//! assert_eq!(scan.points.len(), scan.labels.len());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::mesh::{MeshError, MeshQuery, TriangleMesh, cross, dot, norm, sub};

/// What a synthetic point is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Label {
    /// A return from the surface (with noise).
    Surface,
    /// Dust or a reflection in the beam.
    Air,
    /// A few spacings off the surface.
    Near,
    /// Anywhere in the bounding box.
    Far,
    /// One of a small cluster of returns from a dust particle.
    Dust,
}

impl Label {
    /// Whether the point is an outlier.
    pub fn is_outlier(self) -> bool {
        self != Self::Surface
    }
}

/// Scanner and outlier model.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanConfig {
    /// About how many surface points to produce (sets the point spacing).
    pub target_points: usize,
    /// Number of viewpoints, spread evenly around the part.
    pub views: usize,
    /// Distance of the scanner from the part's centre, in bounding radii.
    pub standoff_radii: f64,
    /// Range noise σ as a fraction of the point spacing.
    pub noise_spacings: f64,
    /// Returns beyond this incidence angle (degrees) are lost.
    pub max_incidence_deg: f64,
    /// Chance of losing a return at the maximum incidence (rising as the
    /// fourth power of the angle's share of it).
    pub dropout_at_max: f64,
    /// Isolated outliers per surface point (shared among air, near, far as
    /// 40 %, 20 %, 40 %).
    pub isolated_rate: f64,
    /// Dust-cluster points per surface point.
    pub dust_rate: f64,
    /// Points per dust cluster (inclusive range).
    pub dust_cluster_size: (usize, usize),
    /// Range noise σ in model units, overriding `noise_spacings`.
    pub noise_sigma: Option<f64>,
    /// Scan only the first this many of the `views` directions (a partial
    /// scan); all when `None`.
    pub views_used: Option<usize>,
}

impl Default for ScanConfig {
    fn default() -> Self {
        Self {
            target_points: 200_000,
            views: 14,
            standoff_radii: 2.5,
            noise_spacings: 0.15,
            max_incidence_deg: 75.0,
            dropout_at_max: 0.6,
            isolated_rate: 0.01,
            dust_rate: 0.01,
            dust_cluster_size: (3, 8),
            noise_sigma: None,
            views_used: None,
        }
    }
}

/// A synthetic scan.
#[derive(Debug, Clone, Default)]
pub struct SyntheticScan {
    /// Points in scan order.
    pub points: Vec<[f32; 3]>,
    /// What each point is.
    pub labels: Vec<Label>,
    /// The point spacing used.
    pub spacing: f64,
    /// The range-noise σ used.
    pub noise_sigma: f64,
}

impl SyntheticScan {
    /// Whether each point is an outlier.
    pub fn outlier_mask(&self) -> Vec<bool> {
        self.labels.iter().map(|l| l.is_outlier()).collect()
    }
}

/// Scans `mesh` from `config.views` viewpoints.
///
/// # Errors
/// When the mesh has no triangles.
pub fn scan_mesh(
    mesh: &TriangleMesh,
    config: &ScanConfig,
    seed: u64,
) -> Result<SyntheticScan, MeshError> {
    let query = mesh.to_query()?;
    let plan = ScanPlan::new(mesh, config);
    let ScanPlan {
        center,
        radius,
        spacing,
        half_angle,
        rays_per_axis,
        ..
    } = plan;
    let (lo, hi) = mesh.bounds();
    let noise_sigma = config
        .noise_sigma
        .unwrap_or(config.noise_spacings * spacing);
    let model = Model {
        query: &query,
        config,
        center,
        radius,
        spacing,
        noise_sigma,
        lo,
        hi,
    };
    let mut scan = SyntheticScan {
        spacing,
        noise_sigma,
        ..SyntheticScan::default()
    };
    for (v, view) in plan.views.iter().enumerate() {
        let (origin, forward) = (view.origin, view.forward);
        let (u, w) = basis(forward);
        let profiles: Vec<Vec<([f32; 3], Label)>> = (0..rays_per_axis)
            .into_par_iter()
            .map(|profile| {
                let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, v as u64, profile as u64));
                #[allow(clippy::cast_precision_loss)]
                let b =
                    (profile as f64 / (rays_per_axis - 1) as f64 * 2.0 - 1.0) * half_angle.tan();
                let mut out = Vec::new();
                for j in 0..rays_per_axis {
                    #[allow(clippy::cast_precision_loss)]
                    let a = (j as f64 / (rays_per_axis - 1) as f64 * 2.0 - 1.0) * half_angle.tan();
                    let ray = [
                        forward[0] + a * u[0] + b * w[0],
                        forward[1] + a * u[1] + b * w[1],
                        forward[2] + a * u[2] + b * w[2],
                    ];
                    let len = norm(ray);
                    model.shoot(origin, ray.map(|c| c / len), &mut rng, &mut out);
                }
                out
            })
            .collect();
        for (p, label) in profiles.into_iter().flatten() {
            scan.points.push(p);
            scan.labels.push(label);
        }
    }
    Ok(scan)
}

/// One viewpoint of a synthetic scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanView {
    /// Scanner position.
    pub origin: [f64; 3],
    /// Unit direction of the fan's centre ray.
    pub forward: [f64; 3],
}

/// The geometry of a synthetic scan: where the views are and how the fans
/// are sampled. [`scan_mesh`] follows it; tests use it to know what the
/// scanner could see.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanPlan {
    /// Centre of the part's bounding box.
    pub center: [f64; 3],
    /// Half the bounding-box diagonal.
    pub radius: f64,
    /// Point spacing on the surface at the stand-off.
    pub spacing: f64,
    /// Half-angle of each fan (both directions).
    pub half_angle: f64,
    /// Rays per fan axis.
    pub rays_per_axis: usize,
    /// The views scanned.
    pub views: Vec<ScanView>,
}

impl ScanPlan {
    /// The plan [`scan_mesh`] uses for `mesh` and `config`.
    pub fn new(mesh: &TriangleMesh, config: &ScanConfig) -> Self {
        let (lo, hi) = mesh.bounds();
        let center = [
            0.5 * (lo[0] + hi[0]),
            0.5 * (lo[1] + hi[1]),
            0.5 * (lo[2] + hi[2]),
        ];
        let radius = 0.5 * norm(sub(hi, lo));
        // With the default views each surface element is seen about 3.2 times
        // (measured), so that many points per spacing² of area.
        #[allow(clippy::cast_precision_loss)]
        let spacing = (3.2 * mesh.area() / config.target_points.max(1) as f64).sqrt();
        let distance = config.standoff_radii * radius;
        let half_angle = (1.05 * radius / distance).atan();
        let step = spacing / distance;
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let rays_per_axis = ((2.0 * half_angle.tan() / step).ceil() as usize).max(2);
        let all = fibonacci_sphere(config.views.max(1));
        let used = config.views_used.unwrap_or(all.len()).min(all.len());
        let views = all[..used]
            .iter()
            .map(|dir| ScanView {
                origin: [
                    center[0] + distance * dir[0],
                    center[1] + distance * dir[1],
                    center[2] + distance * dir[2],
                ],
                forward: dir.map(|c| -c),
            })
            .collect();
        Self {
            center,
            radius,
            spacing,
            half_angle,
            rays_per_axis,
            views,
        }
    }

    /// Whether some view of the plan sees surface point `p` of the mesh
    /// behind `query`: inside a fan, not hidden by other surface, within the
    /// maximum incidence. (Dropouts near the maximum incidence are random
    /// and not modelled here.)
    pub fn sees(&self, query: &MeshQuery, p: [f64; 3], max_incidence_deg: f64) -> bool {
        let limit = self.half_angle.tan();
        self.views.iter().any(|view| {
            let to = sub(p, view.origin);
            let along = dot(to, view.forward);
            if along <= 0.0 {
                return false;
            }
            let (u, w) = basis(view.forward);
            if (dot(to, u) / along).abs() > limit || (dot(to, w) / along).abs() > limit {
                return false;
            }
            let range = norm(to);
            let dir = to.map(|c| c / range);
            query
                .cast_ray(view.origin, dir, range * 1.001)
                .is_some_and(|hit| {
                    let incidence = dot(hit.normal, dir)
                        .abs()
                        .clamp(0.0, 1.0)
                        .acos()
                        .to_degrees();
                    (hit.distance - range).abs() <= 1e-6 * self.radius + 1e-9
                        && incidence <= max_incidence_deg
                })
        })
    }
}

struct Model<'a> {
    query: &'a MeshQuery,
    config: &'a ScanConfig,
    center: [f64; 3],
    radius: f64,
    spacing: f64,
    noise_sigma: f64,
    lo: [f64; 3],
    hi: [f64; 3],
}

impl Model<'_> {
    fn shoot(
        &self,
        origin: [f64; 3],
        dir: [f64; 3],
        rng: &mut ChaCha8Rng,
        out: &mut Vec<([f32; 3], Label)>,
    ) {
        let reach = norm(sub(self.center, origin)) + 2.0 * self.radius;
        let Some(hit) = self.query.cast_ray(origin, dir, reach) else {
            return;
        };
        let cos_incidence = dot(hit.normal, dir).abs().clamp(0.0, 1.0);
        let incidence = cos_incidence.acos().to_degrees();
        if incidence > self.config.max_incidence_deg {
            return;
        }
        let share = incidence / self.config.max_incidence_deg;
        if rng.random::<f64>() < self.config.dropout_at_max * share.powi(4) {
            return;
        }
        let at = |t: f64| {
            [
                origin[0] + t * dir[0],
                origin[1] + t * dir[1],
                origin[2] + t * dir[2],
            ]
        };
        let sigma = self.noise_sigma / cos_incidence.max(0.3);
        let noise = Normal::new(0.0, sigma).map_or(0.0, |n| n.sample(rng));
        out.push((to_f32(at(hit.distance + noise)), Label::Surface));
        let cfg = self.config;
        if rng.random::<f64>() < cfg.isolated_rate {
            let kind = rng.random::<f64>();
            if kind < 0.4 {
                let t = hit.distance * rng.random_range(0.3..0.97);
                out.push((to_f32(at(t)), Label::Air));
            } else if kind < 0.6 {
                let offset = self.spacing
                    * rng.random_range(3.0..10.0)
                    * if rng.random::<bool>() { 1.0 } else { -1.0 };
                let p = at(hit.distance);
                let n = hit.normal;
                out.push((
                    to_f32([
                        p[0] + offset * n[0],
                        p[1] + offset * n[1],
                        p[2] + offset * n[2],
                    ]),
                    Label::Near,
                ));
            } else {
                let pad = 0.2 * self.radius;
                let p = [0, 1, 2].map(|a| rng.random_range(self.lo[a] - pad..self.hi[a] + pad));
                out.push((to_f32(p), Label::Far));
            }
        }
        #[allow(clippy::cast_precision_loss)]
        let mean_cluster = (cfg.dust_cluster_size.0 + cfg.dust_cluster_size.1) as f64 / 2.0;
        if rng.random::<f64>() < cfg.dust_rate / mean_cluster {
            let t = hit.distance * rng.random_range(0.3..0.95);
            let c = at(t);
            let size = rng.random_range(
                cfg.dust_cluster_size.0..=cfg.dust_cluster_size.1.max(cfg.dust_cluster_size.0),
            );
            let spread = Normal::new(0.0, self.spacing).ok();
            for _ in 0..size {
                let jitter = [0, 1, 2].map(|_| spread.map_or(0.0, |s| s.sample(rng)));
                out.push((
                    to_f32([c[0] + jitter[0], c[1] + jitter[1], c[2] + jitter[2]]),
                    Label::Dust,
                ));
            }
        }
    }
}

#[allow(clippy::cast_possible_truncation)]
fn to_f32(p: [f64; 3]) -> [f32; 3] {
    p.map(|c| c as f32)
}

/// `n` unit vectors spread evenly over the sphere.
pub fn fibonacci_sphere(n: usize) -> Vec<[f64; 3]> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            #[allow(clippy::cast_precision_loss)]
            let (i, n) = (i as f64, n as f64);
            let z = 1.0 - 2.0 * (i + 0.5) / n;
            let r = (1.0 - z * z).sqrt();
            let theta = golden * i;
            [r * theta.cos(), r * theta.sin(), z]
        })
        .collect()
}

/// Two unit vectors completing `forward` to an orthonormal basis.
fn basis(forward: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let helper = if forward[2].abs() < 0.9 {
        [0.0, 0.0, 1.0]
    } else {
        [1.0, 0.0, 0.0]
    };
    let u = cross(forward, helper);
    let lu = norm(u);
    let u = u.map(|c| c / lu);
    let w = cross(forward, u);
    (u, w)
}

/// A seed for one profile of one view (SplitMix64 of the inputs).
fn mix(seed: u64, view: u64, profile: u64) -> u64 {
    let mut z = seed
        ^ view.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ profile.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube() -> TriangleMesh {
        let v = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0],
            [0.0, 1.0, 1.0],
        ];
        let t = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ];
        TriangleMesh::try_new(v, t).unwrap()
    }

    #[test]
    fn same_seed_same_scan_and_labels_are_sane() {
        let config = ScanConfig {
            target_points: 20_000,
            ..ScanConfig::default()
        };
        let a = scan_mesh(&cube(), &config, 42).unwrap();
        let b = scan_mesh(&cube(), &config, 42).unwrap();
        assert_eq!(a.points, b.points);
        let surface: Vec<&[f32; 3]> = a
            .points
            .iter()
            .zip(&a.labels)
            .filter(|(_, l)| **l == Label::Surface)
            .map(|(p, _)| p)
            .collect();
        assert!(surface.len() > 10_000, "{}", surface.len());
        // Surface points lie on the cube's faces within a few noise sigmas.
        let tol = 8.0 * a.noise_sigma / 0.3;
        for p in surface {
            let d = p
                .iter()
                .map(|&c| f64::from(c).abs().min((f64::from(c) - 1.0).abs()))
                .fold(f64::INFINITY, f64::min);
            assert!(d < tol, "{p:?} is {d} from the surface");
        }
        let outliers = a.labels.iter().filter(|l| l.is_outlier()).count();
        assert!(outliers > 100);
    }
}

/// A scanner pose for [`scan_from`]: where the scanner is, where its fan
/// points, and how wide the fan opens.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Viewpoint {
    /// Scanner position.
    pub origin: [f64; 3],
    /// Direction of the fan's centre ray (need not be unit).
    pub forward: [f64; 3],
    /// Half-angle of the square fan, degrees.
    pub half_angle_deg: f64,
}

/// Scans `mesh` from the given scanner poses only, at about `spacing`
/// between points where the centre ray meets the surface: a partial view
/// with a known scanner position, for registration tests. Noise, dropout
/// and outliers follow `config` (its `target_points`, `views` and
/// `views_used` are not used). Points come view by view, profile by
/// profile; everything derives from the seed.
///
/// # Errors
/// When the mesh has no triangles.
pub fn scan_from(
    mesh: &TriangleMesh,
    config: &ScanConfig,
    viewpoints: &[Viewpoint],
    spacing: f64,
    seed: u64,
) -> Result<SyntheticScan, MeshError> {
    let query = mesh.to_query()?;
    let (lo, hi) = mesh.bounds();
    let center = [
        0.5 * (lo[0] + hi[0]),
        0.5 * (lo[1] + hi[1]),
        0.5 * (lo[2] + hi[2]),
    ];
    let radius = 0.5 * norm(sub(hi, lo));
    let noise_sigma = config
        .noise_sigma
        .unwrap_or(config.noise_spacings * spacing);
    let model = Model {
        query: &query,
        config,
        center,
        radius,
        spacing,
        noise_sigma,
        lo,
        hi,
    };
    let mut scan = SyntheticScan {
        spacing,
        noise_sigma,
        ..SyntheticScan::default()
    };
    for (v, view) in viewpoints.iter().enumerate() {
        let length = norm(view.forward);
        if !(length > 0.0 && length.is_finite() && spacing > 0.0 && spacing.is_finite()) {
            continue;
        }
        let forward = view.forward.map(|c| c / length);
        let origin = view.origin;
        // Angular step from the range at which the centre ray meets the part.
        let range = query
            .cast_ray(origin, forward, norm(sub(center, origin)) + 2.0 * radius)
            .map_or_else(|| norm(sub(center, origin)), |hit| hit.distance);
        let half = view.half_angle_deg.clamp(0.1, 80.0).to_radians().tan();
        let step = spacing / range.max(1e-12);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let rays = ((2.0 * half / step).ceil() as usize).clamp(2, 20_000);
        let (u, w) = basis(forward);
        // Seeds differ from `scan_mesh`'s by the view index offset.
        let salt = 0x5ca9_0000_u64 + v as u64;
        let profiles: Vec<Vec<([f32; 3], Label)>> = (0..rays)
            .into_par_iter()
            .map(|profile| {
                let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, salt, profile as u64));
                #[allow(clippy::cast_precision_loss)]
                let b = (profile as f64 / (rays - 1) as f64 * 2.0 - 1.0) * half;
                let mut out = Vec::new();
                for j in 0..rays {
                    #[allow(clippy::cast_precision_loss)]
                    let a = (j as f64 / (rays - 1) as f64 * 2.0 - 1.0) * half;
                    let ray = [
                        forward[0] + a * u[0] + b * w[0],
                        forward[1] + a * u[1] + b * w[1],
                        forward[2] + a * u[2] + b * w[2],
                    ];
                    let len = norm(ray);
                    model.shoot(origin, ray.map(|c| c / len), &mut rng, &mut out);
                }
                out
            })
            .collect();
        for (p, label) in profiles.into_iter().flatten() {
            scan.points.push(p);
            scan.labels.push(label);
        }
    }
    Ok(scan)
}

#[cfg(test)]
mod scan_from_tests {
    use super::*;

    #[test]
    fn a_narrow_fan_sees_a_patch_at_the_requested_spacing() {
        let plate = TriangleMesh::try_new(
            vec![
                [0.0, 0.0, 0.0],
                [10.0, 0.0, 0.0],
                [10.0, 10.0, 0.0],
                [0.0, 10.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .unwrap();
        let config = ScanConfig {
            isolated_rate: 0.0,
            dust_rate: 0.0,
            noise_sigma: Some(0.0),
            ..ScanConfig::default()
        };
        let view = Viewpoint {
            origin: [5.0, 5.0, 2.0],
            forward: [0.0, 0.0, -1.0],
            half_angle_deg: 26.565, // tan = 0.5: a 2 x 2 patch
        };
        let scan = scan_from(&plate, &config, &[view], 0.02, 3).unwrap();
        assert!(scan.labels.iter().all(|l| *l == Label::Surface));
        for p in &scan.points {
            assert!(
                (p[0] - 5.0).abs() <= 1.001 && (p[1] - 5.0).abs() <= 1.001,
                "{p:?}"
            );
        }
        // About (2 / 0.02)^2 points.
        assert!(
            (9_000..11_000).contains(&scan.points.len()),
            "{}",
            scan.points.len()
        );
        let again = scan_from(&plate, &config, &[view], 0.02, 3).unwrap();
        assert_eq!(scan.points, again.points);
    }
}
