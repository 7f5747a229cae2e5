//! Surface reconstruction: a triangle mesh of the measured surface from a
//! fused cloud, by TSDF fusion on a sparse voxel hash and marching
//! tetrahedra.
//!
//! 1. **Directions.** Each point needs the direction from the surface to free
//!    space. With scanner positions ([`Viewpoints::Runs`]) that is the ray
//!    back to the scanner, exact and free. Without them, the cloud's own
//!    normals are used when it has them (a cloud written by the pipeline,
//!    which knew the poses), else PCA normals made consistent over the
//!    surface and turned outwards
//!    ([`geometry::normals`](crate::geometry::normals)).
//! 2. **Fusion** ([`tsdf`]): every point writes its signed distance along that
//!    direction into the voxels of a truncated band around it (±τ along the
//!    direction, a footprint of about a voxel across it, weight falling off
//!    across the footprint and behind the surface). Blocks of 8³ voxels are
//!    allocated only where a band reaches, so memory follows the surface
//!    area, not the bounding volume.
//! 3. **Extraction** ([`extract`]): marching tetrahedra over cubes whose eight
//!    corners all carry enough weight, giving a crack-free, consistently
//!    oriented mesh that stops at the edge of the measured area.
//! 4. **Cleaning**: connected pieces smaller than a share of the whole (dust,
//!    stray returns that survived denoising) are dropped.
//!
//! The mesh is for looking at and for downstream CAD work; inspection
//! figures are computed on the aligned cloud, never on this mesh, because the
//! fusion smooths over a voxel and would hide exactly the small deviations
//! an inspection is after.
//!
//! ```
//! use mobiscan_algorithms::cloud::PointCloud;
//! use mobiscan_algorithms::reconstruct::{reconstruct, ReconstructConfig, Viewpoints};
//! use mobiscan_algorithms::synth::fibonacci_sphere;
//! // 20 000 points on a unit sphere, their normals outwards.
//! let points: Vec<[f32; 3]> = fibonacci_sphere(20_000)
//!     .iter()
//!     .map(|p| p.map(|c| c as f32))
//!     .collect();
//! let mut cloud = PointCloud::from_positions(points.clone());
//! cloud.set_normals(Some(points))?;
//! let config = ReconstructConfig { voxel: Some(0.05), ..ReconstructConfig::default() };
//! let result = reconstruct(&cloud, Viewpoints::None, &config)?;
//! assert_eq!(result.stats.boundary_edges, 0); // closed
//! let worst = result.mesh.vertices().iter()
//!     .map(|v| ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() - 1.0).abs())
//!     .fold(0.0, f64::max);
//! assert!(worst < 0.01, "{worst}");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod extract;
pub mod tsdf;

use std::collections::HashMap;
use std::time::Instant;

use serde::Serialize;

use crate::cloud::PointCloud;
use crate::geometry::normals::{self, NormalConfig, NormalError, Orientation};
use crate::geometry::resolution::{self, ResolutionError};
use crate::geometry::search::PointIndex;
use crate::geometry::voxel;
use crate::mesh::{MeshError, TriangleMesh};
use extract::{ExtractConfig, components};
use tsdf::{Band, Sample, TsdfVolume, VolumeError};

/// Where the scanner was for each point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Viewpoints<'a> {
    /// Unknown: directions come from normals.
    None,
    /// Runs of points seen from one scanner position: `(end, origin)` means
    /// the points from the previous run's end up to `end` (exclusive) were
    /// seen from `origin` (in the cloud's frame). Ends must increase and
    /// the last must be the number of points.
    Runs(&'a [(usize, [f64; 3])]),
}

/// Reconstruction settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ReconstructConfig {
    /// Voxel size (model units); `None`: twice the surface spacing (see
    /// [`surface_spacing`]).
    pub voxel: Option<f64>,
    /// Truncation distance τ in voxels: it must exceed the noise (about
    /// 3 σ) and stay below the thickness of thin walls.
    pub truncation_voxels: f64,
    /// Radius of a point's footprint across its direction, in voxels; it is
    /// never taken below two surface spacings, so that sparse points still
    /// fill the band.
    pub footprint_voxels: f64,
    /// A cube is meshed only when all its corners have at least this
    /// weight (one point's footprint gives at most 1).
    pub min_weight: f32,
    /// Pieces with fewer than this share of all triangles are dropped.
    pub min_component_share: f64,
    /// Neighbours for PCA normals (when they must be estimated).
    pub normal_neighbours: usize,
}

impl Default for ReconstructConfig {
    fn default() -> Self {
        Self {
            voxel: None,
            truncation_voxels: 3.0,
            footprint_voxels: 1.0,
            min_weight: 1.0,
            min_component_share: 0.01,
            normal_neighbours: 20,
        }
    }
}

/// How the directions were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DirectionSource {
    /// Rays back to the scanner positions.
    Viewpoints,
    /// The cloud's own normals.
    CloudNormals,
    /// PCA normals, oriented consistently and outwards.
    EstimatedNormals,
}

/// What the reconstruction did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReconstructStats {
    /// Points in the cloud.
    pub points: usize,
    /// Points fused (the rest had no direction).
    pub points_fused: usize,
    /// Where the directions came from.
    pub directions: DirectionSource,
    /// Median nearest-neighbour distance (model units).
    pub point_spacing: f64,
    /// Spacing of a grid with the cloud's surface density (model units); the
    /// default voxel is twice this.
    pub surface_spacing: f64,
    /// Voxel size used (model units).
    pub voxel: f64,
    /// Truncation distance used (model units).
    pub truncation: f64,
    /// Footprint radius used (model units).
    pub footprint: f64,
    /// Blocks of 8³ voxels allocated.
    pub blocks: usize,
    /// Voxels with a positive weight.
    pub observed_voxels: usize,
    /// Bytes held by the volume.
    pub volume_bytes: usize,
    /// Triangles in the mesh.
    pub triangles: usize,
    /// Vertices in the mesh.
    pub vertices: usize,
    /// Surface area of the mesh (model units²).
    pub area: f64,
    /// Connected pieces kept.
    pub components: usize,
    /// Pieces dropped as fragments.
    pub components_dropped: usize,
    /// Triangles in the dropped pieces.
    pub triangles_dropped: usize,
    /// Edges with one triangle (0: the mesh is closed).
    pub boundary_edges: usize,
    /// Seconds by stage.
    pub seconds: HashMap<String, f64>,
}

/// A reconstructed surface.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// The mesh, in the cloud's frame, outward normals.
    pub mesh: TriangleMesh,
    /// What was done.
    pub stats: ReconstructStats,
}

/// The surface could not be reconstructed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ReconstructError {
    /// The cloud has no points.
    #[error("the cloud has no points")]
    EmptyCloud,
    /// A setting is out of range.
    #[error("{name} = {value} is out of range ({expected})")]
    BadParameter {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        expected: &'static str,
    },
    /// The viewpoint runs do not cover the points.
    #[error("viewpoint runs: {0}")]
    BadViewpoints(String),
    /// The point spacing could not be estimated.
    #[error("point spacing: {0}")]
    Spacing(#[from] ResolutionError),
    /// Normals could not be estimated.
    #[error("normals: {0}")]
    Normals(#[from] NormalError),
    /// The volume could not take the points.
    #[error("volume: {0}")]
    Volume(#[from] VolumeError),
    /// Nothing was left to mesh.
    #[error(
        "no surface: no cube had all corners observed with weight ≥ {min_weight} (points too sparse for voxel {voxel}? try a larger --voxel)"
    )]
    NoSurface {
        /// The voxel size.
        voxel: f64,
        /// The weight threshold.
        min_weight: f32,
    },
    /// The mesh could not be built.
    #[error("mesh: {0}")]
    Mesh(#[from] MeshError),
}

fn check(
    name: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), ReconstructError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(ReconstructError::BadParameter {
            name,
            value,
            expected,
        })
    }
}

fn unit(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n > 0.0 && n.is_finite()).then(|| v.map(|c| c / n))
}

/// Every figure of `config` in its range.
fn check_config(config: &ReconstructConfig) -> Result<(), ReconstructError> {
    check(
        "truncation_voxels",
        config.truncation_voxels,
        config.truncation_voxels >= 1.0,
        "at least 1",
    )?;
    check(
        "footprint_voxels",
        config.footprint_voxels,
        config.footprint_voxels > 0.0,
        "positive",
    )?;
    check(
        "min_weight",
        f64::from(config.min_weight),
        config.min_weight > 0.0,
        "positive",
    )?;
    check(
        "min_component_share",
        config.min_component_share,
        (0.0..1.0).contains(&config.min_component_share),
        "in [0, 1)",
    )?;
    if let Some(v) = config.voxel {
        check("voxel", v, v > 0.0, "positive")?;
    }
    Ok(())
}

/// The viewpoint runs must cover the `n` points in order, from finite origins.
fn check_runs(runs: &[(usize, [f64; 3])], n: usize) -> Result<(), ReconstructError> {
    let mut previous = 0;
    for (i, &(end, origin)) in runs.iter().enumerate() {
        if end < previous || end > n {
            return Err(ReconstructError::BadViewpoints(format!(
                "run {i} ends at {end}, after {previous}, for {n} points"
            )));
        }
        if origin.iter().any(|c| !c.is_finite()) {
            return Err(ReconstructError::BadViewpoints(format!(
                "run {i} has a non-finite origin"
            )));
        }
        previous = end;
    }
    if previous != n {
        return Err(ReconstructError::BadViewpoints(format!(
            "the runs cover {previous} of {n} points"
        )));
    }
    Ok(())
}

/// The extracted surface without its small pieces.
struct Kept {
    vertices: Vec<[f64; 3]>,
    triangles: Vec<[u32; 3]>,
    components_kept: usize,
    components_dropped: usize,
}

/// Drops the connected components with fewer than `min_share` of the
/// triangles (floaters from noise) and moves the kept vertices by
/// `to_frame` (the volume's frame to the cloud's).
fn largest_components(
    raw: &extract::RawSurface,
    min_share: f64,
    to_frame: impl Fn([f64; 3]) -> [f64; 3],
) -> Kept {
    let (ids, sizes) = components(raw.vertices.len(), &raw.triangles);
    #[allow(clippy::cast_precision_loss)]
    let threshold = min_share * raw.triangles.len() as f64;
    #[allow(clippy::cast_precision_loss)]
    let keep_component: Vec<bool> = sizes.iter().map(|&s| s as f64 >= threshold).collect();
    let mut remap = vec![u32::MAX; raw.vertices.len()];
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for (t, tri) in raw.triangles.iter().enumerate() {
        if !keep_component[ids[t] as usize] {
            continue;
        }
        triangles.push(tri.map(|v| {
            let slot = &mut remap[v as usize];
            if *slot == u32::MAX {
                #[allow(clippy::cast_possible_truncation)]
                {
                    *slot = vertices.len() as u32;
                }
                let p = raw.vertices[v as usize];
                vertices.push(to_frame(p));
            }
            *slot
        }));
    }
    let components_kept = keep_component.iter().filter(|&&k| k).count();
    Kept {
        vertices,
        triangles,
        components_kept,
        components_dropped: sizes.len() - components_kept,
    }
}

/// Reconstructs the surface of `cloud`.
///
/// # Errors
/// An empty cloud, settings out of range, viewpoint runs that do not cover
/// the points, too few points for a spacing or normals, coordinates beyond
/// the volume's range, or nothing to mesh.
pub fn reconstruct(
    cloud: &PointCloud,
    viewpoints: Viewpoints<'_>,
    config: &ReconstructConfig,
) -> Result<Reconstruction, ReconstructError> {
    let started = Instant::now();
    let mut seconds = HashMap::new();
    let Some((lo, _)) = cloud.local_bounds() else {
        return Err(ReconstructError::EmptyCloud);
    };
    check_config(config)?;
    let positions = cloud.positions();
    let n = positions.len();
    if let Viewpoints::Runs(runs) = viewpoints {
        check_runs(runs, n)?;
    }
    let index = PointIndex::build(positions).map_err(ResolutionError::from)?;
    let spacing = resolution::estimate_with(&index)?;
    let surface_spacing = surface_spacing(&index).max(spacing);
    let voxel = config.voxel.unwrap_or(2.0 * surface_spacing);
    let truncation = config.truncation_voxels * voxel;
    let footprint = (config.footprint_voxels * voxel).max(2.0 * surface_spacing);
    seconds.insert("spacing".into(), started.elapsed().as_secs_f64());

    // The volume's local frame starts at the cloud's lower corner, so that
    // block coordinates stay small wherever the part stands.
    let shift = lo.map(f64::from);
    let to_volume = |p: [f32; 3]| [0, 1, 2].map(|k| f64::from(p[k]) - shift[k]);
    let frame_origin = cloud.origin();

    let directions_started = Instant::now();
    let (source, axes): (DirectionSource, Option<Vec<[f32; 3]>>) = match viewpoints {
        Viewpoints::Runs(_) => (DirectionSource::Viewpoints, None),
        Viewpoints::None => match cloud.normals() {
            Some(given) if given.iter().any(|n| *n != [0.0; 3]) => {
                (DirectionSource::CloudNormals, Some(given.to_vec()))
            }
            _ => (
                DirectionSource::EstimatedNormals,
                Some(estimated_normals(
                    positions,
                    &index,
                    voxel,
                    config.normal_neighbours,
                )?),
            ),
        },
    };
    seconds.insert(
        "directions".into(),
        directions_started.elapsed().as_secs_f64(),
    );

    let fuse_started = Instant::now();
    let mut volume = TsdfVolume::new(voxel, truncation)?;
    let band = Band {
        truncation,
        footprint,
    };
    let runs: Vec<(usize, [f64; 3])> = match viewpoints {
        Viewpoints::Runs(runs) => runs
            .iter()
            .map(|&(end, o)| {
                // Scanner positions into the volume's frame.
                (end, [0, 1, 2].map(|k| o[k] - frame_origin[k] - shift[k]))
            })
            .collect(),
        Viewpoints::None => Vec::new(),
    };
    let sample = |i: usize| -> Option<Sample> {
        let point = to_volume(positions[i]);
        let axis = match &axes {
            Some(axes) => unit(axes[i].map(f64::from))?,
            None => {
                let run = runs.partition_point(|&(end, _)| end <= i);
                let origin = runs.get(run)?.1;
                unit([0, 1, 2].map(|k| origin[k] - point[k]))?
            }
        };
        Some(Sample {
            point,
            axis,
            weight: 1.0,
        })
    };
    let fused = (0..n).filter(|&i| sample(i).is_some()).count();
    volume.integrate(n, band, sample)?;
    seconds.insert("fuse".into(), fuse_started.elapsed().as_secs_f64());

    let extract_started = Instant::now();
    let raw = extract::extract(
        &volume,
        &ExtractConfig {
            min_weight: config.min_weight,
        },
    );
    if raw.triangles.is_empty() {
        return Err(ReconstructError::NoSurface {
            voxel,
            min_weight: config.min_weight,
        });
    }
    let kept = largest_components(&raw, config.min_component_share, |p| {
        [0, 1, 2].map(|k| frame_origin[k] + shift[k] + p[k])
    });
    let triangles_dropped = raw.triangles.len() - kept.triangles.len();
    let (vertices, triangles) = (kept.vertices, kept.triangles);
    let mesh = TriangleMesh::try_new(vertices, triangles)?;
    let boundary_edges = boundary_edges(mesh.triangles());
    seconds.insert("extract".into(), extract_started.elapsed().as_secs_f64());
    seconds.insert("total".into(), started.elapsed().as_secs_f64());
    let stats = ReconstructStats {
        points: n,
        points_fused: fused,
        directions: source,
        point_spacing: spacing,
        surface_spacing,
        voxel,
        truncation,
        footprint,
        blocks: volume.block_count(),
        observed_voxels: volume.observed_voxels(),
        volume_bytes: volume.heap_bytes(),
        triangles: mesh.triangles().len(),
        vertices: mesh.vertices().len(),
        area: mesh.area(),
        components: kept.components_kept,
        components_dropped: kept.components_dropped,
        triangles_dropped,
        boundary_edges,
        seconds,
    };
    Ok(Reconstruction { mesh, stats })
}

/// Normals for fusion when the cloud has none: PCA normals made consistent
/// over the surface and turned outwards.
///
/// The sign propagation walks a spanning tree of the whole neighbour graph,
/// the slow part on millions of points; fusion needs directions only at the
/// scale of a voxel, so on a large cloud the normals are estimated and
/// oriented on the cloud downsampled to one centroid per voxel (a few points
/// each), and every point takes the normal of its nearest centroid.
fn estimated_normals(
    positions: &[[f32; 3]],
    index: &PointIndex<'_>,
    voxel: f64,
    k: usize,
) -> Result<Vec<[f32; 3]>, ReconstructError> {
    use rayon::prelude::*;
    let config = NormalConfig { k, radius: None };
    let coarse = voxel::downsample(positions, voxel).ok();
    let Some(coarse) = coarse.filter(|c| c.len() > 4 * k && 2 * c.len() <= positions.len()) else {
        let estimate = normals::estimate_with(index, &config)?;
        return Ok(normals::orient(
            positions,
            estimate.normals,
            &Orientation::Consistent { k: 10 },
        )?);
    };
    let estimate = normals::estimate(&coarse, &config)?;
    let oriented = normals::orient(
        &coarse,
        estimate.normals,
        &Orientation::Consistent { k: 10 },
    )?;
    let coarse_index = PointIndex::build(&coarse).map_err(NormalError::from)?;
    Ok(positions
        .par_iter()
        .map(|p| {
            coarse_index
                .nearest(p)
                .map_or([0.0; 3], |(i, _)| oriented[i as usize])
        })
        .collect())
}

/// The spacing of a square grid with the cloud's surface density: from the
/// radius `r` holding the [`DENSITY_NEIGHBOURS`] nearest points, density
/// `k / (π r²)`, spacing `r √(π / k)` (median over an even sample).
///
/// The nearest-neighbour distance alone underestimates it badly on a fused
/// cloud: overlapping views put points of different views close together at
/// random, while the area each point stands for is what decides whether a
/// voxel's footprint is filled.
pub fn surface_spacing(index: &PointIndex<'_>) -> f64 {
    use rayon::prelude::*;
    let points = index.points();
    let stride = points.len().div_ceil(5_000).max(1);
    let mut spacings: Vec<f64> = (0..points.len())
        .into_par_iter()
        .step_by(stride)
        .map_init(Vec::new, |near, i| {
            let p = points[i];
            index.k_nearest(&p, DENSITY_NEIGHBOURS, near);
            let far = *near.last()?;
            (near.len() == DENSITY_NEIGHBOURS).then(|| {
                let q = points[far as usize];
                let r = (0..3)
                    .map(|k| (f64::from(p[k]) - f64::from(q[k])).powi(2))
                    .sum::<f64>()
                    .sqrt();
                #[allow(clippy::cast_precision_loss)]
                let k = DENSITY_NEIGHBOURS as f64;
                r * (std::f64::consts::PI / k).sqrt()
            })
        })
        .flatten()
        .collect();
    if spacings.is_empty() {
        return 0.0;
    }
    let mid = spacings.len() / 2;
    *spacings.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Neighbours counted for the surface density (the point itself included).
pub const DENSITY_NEIGHBOURS: usize = 16;

/// Edges used by exactly one triangle.
pub fn boundary_edges(triangles: &[[u32; 3]]) -> usize {
    let mut count: HashMap<(u32, u32), u32> = HashMap::with_capacity(triangles.len() * 3 / 2);
    for t in triangles {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            *count.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    count.values().filter(|&&c| c == 1).count()
}
