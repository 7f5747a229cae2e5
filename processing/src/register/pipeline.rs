//! The registration pipeline: validate, downsample, normals, key points,
//! descriptors, matching, RANSAC, then ICP at two scales.
//!
//! Every length is derived from the clouds' point spacing `s` (median
//! nearest-neighbour distance) and the coarse voxel `v`, chosen so that
//! each cloud keeps about `coarse_points` points (`v = sqrt(n s² / N)`):
//!
//! | stage | parameter | default |
//! |---|---|---|
//! | normals (coarse) | radius, neighbours | `2v`, 30 |
//! | descriptors | radius | `5v` (FPFH, RMFD) |
//! | ISS | salient, non-max radius | `6v`, `4v` (Open3D's multiples of the spacing) |
//! | RANSAC | inlier distance | `1.5v` |
//! | ICP, coarse | rejection distance | `2v` → `v` (`4v` from `--init`) |
//! | ICP, fine | source voxel; rejection | `1.5s`; `≤2v` → `2s` |
//!
//! A result is `failed` (never a silent identity) when the coarse stage finds
//! no consensus, ICP finds no overlap, or the final fitness is below
//! `min_fitness`; it is `degenerate` when ICP's normal matrix has weak
//! directions, which are then reported and held at their coarse value.
//! Input that cannot be registered at all (empty, a single point,
//! collinear, non-finite) is an error.
//!
//! ```
//! use mobiscan_processing::cloud::PointCloud;
//! use mobiscan_processing::register::{register, RegisterConfig, Status};
//! use mobiscan_processing::register::transform::{apply, from_rotation_vector, rotation_error_deg};
//! // A bumpy sheet and a rotated, shifted copy of it.
//! let sheet: Vec<[f32; 3]> = (0..40_000)
//!     .map(|i| {
//!         let (x, y) = ((i % 200) as f64 * 0.005, (i / 200) as f64 * 0.005);
//!         let z = 0.05 * (7.0 * x).sin() * (5.0 * y).cos() + 0.03 * (13.0 * x * y).sin();
//!         [x as f32, y as f32, z as f32]
//!     })
//!     .collect();
//! let truth = from_rotation_vector([0.3, -2.0, 0.7], [1.0, 2.0, -0.5]);
//! let moved: Vec<[f32; 3]> = sheet
//!     .iter()
//!     .map(|p| apply(&truth.inverse(), p.map(f64::from)).map(|c| c as f32))
//!     .collect();
//! let result = register(
//!     &PointCloud::from_positions(moved),
//!     &PointCloud::from_positions(sheet),
//!     &RegisterConfig::default(),
//! )?;
//! assert_eq!(result.status, Status::Ok);
//! assert!(rotation_error_deg(&result.target_from_source, &truth) < 0.05);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::time::Instant;

use serde::Serialize;

use super::descriptor::{self, DescriptorInput, FPFH_DIM, RMFD_DIM};
use super::icp::{self, Degeneracy, IcpConfig, IcpMode, IcpOutcome, IcpTarget};
use super::matching::{self, MatchConfig};
use super::ransac::{self, RansacConfig};
use super::transform::{Rigid, frame_from_local, local_from_frame};
use crate::cloud::PointCloud;
use crate::geometry::grid::Grid;
use crate::geometry::iss::{self, IssConfig};
use crate::geometry::normals::{self, NormalConfig, Orientation};
use crate::geometry::search::PointIndex;
use crate::geometry::{Moments, diff, eigen_sym3, resolution, to_f64, voxel};

/// The coarse method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Method {
    /// The repaired RMFD (see [`descriptor`]).
    #[serde(rename = "rmfd")]
    Rmfd,
    /// RMFD exactly as the paper states it.
    #[serde(rename = "rmfd-paper")]
    RmfdPaper,
    /// FPFH, the baseline.
    #[serde(rename = "fpfh")]
    Fpfh,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "rmfd" => Ok(Self::Rmfd),
            "rmfd-paper" => Ok(Self::RmfdPaper),
            "fpfh" => Ok(Self::Fpfh),
            other => Err(format!(
                "unknown method {other:?} (expected rmfd, rmfd-paper or fpfh)"
            )),
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Rmfd => "rmfd",
            Self::RmfdPaper => "rmfd-paper",
            Self::Fpfh => "fpfh",
        })
    }
}

/// Where descriptors are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Keypoints {
    /// ISS key points of the downsampled cloud.
    Iss,
    /// Every point of the downsampled cloud.
    All,
}

impl Method {
    /// The key points each method uses unless told otherwise: the paper
    /// puts RMFD on ISS key points; FPFH is used densely, as Open3D's
    /// pipeline does.
    pub fn default_keypoints(self) -> Keypoints {
        match self {
            Self::RmfdPaper => Keypoints::Iss,
            Self::Rmfd | Self::Fpfh => Keypoints::All,
        }
    }
}

/// Registration parameters (see the module table for what they scale).
#[derive(Debug, Clone, PartialEq)]
pub struct RegisterConfig {
    /// Coarse method.
    pub method: Method,
    /// Key points (default: the method's).
    pub keypoints: Option<Keypoints>,
    /// Fine stage metric; `None` skips ICP.
    pub fine: Option<IcpMode>,
    /// A starting `target_from_source` (frames); skips the coarse stage.
    pub initial: Option<Rigid>,
    /// Points per cloud after coarse downsampling.
    pub coarse_points: usize,
    /// Coarse voxel (overrides `coarse_points`).
    pub voxel: Option<f64>,
    /// Descriptor radius in voxels.
    pub descriptor_radius: f64,
    /// Normal radius in voxels.
    pub normal_radius: f64,
    /// Ratio test threshold.
    pub ratio: f32,
    /// RANSAC inlier distance in voxels.
    pub ransac_distance: f64,
    /// RANSAC hypotheses at most.
    pub ransac_iterations: usize,
    /// The coarse stage fails with fewer RANSAC inliers than this...
    pub min_inliers: usize,
    /// ...or than this share of the correspondences (a wrong pose on a
    /// smooth part gathers a few percent by chance; measured on the bunny:
    /// 1–2 % for a pair with 6 % true overlap, 6–9 % for one with 35 %).
    pub min_inlier_ratio: f64,
    /// Fine source voxel in point spacings (0 keeps every point).
    pub fine_voxel: f64,
    /// Fine target voxel in point spacings (0 keeps every point).
    pub fine_target_voxel: f64,
    /// Results whose fitness is below this fail.
    pub min_fitness: f64,
    /// Where the source was scanned from (source frame), for normal signs.
    pub source_viewpoint: Option<[f64; 3]>,
    /// Where the target was scanned from (target frame).
    pub target_viewpoint: Option<[f64; 3]>,
    /// Weak-direction eigenvalue ratio (0 disables the test).
    pub degeneracy_ratio: f64,
    /// Seed for RANSAC.
    pub seed: u64,
}

impl Default for RegisterConfig {
    fn default() -> Self {
        Self {
            method: Method::Rmfd,
            keypoints: None,
            fine: Some(IcpMode::Plane),
            initial: None,
            coarse_points: 4000,
            voxel: None,
            descriptor_radius: 5.0,
            normal_radius: 2.0,
            ratio: 0.9,
            ransac_distance: 1.5,
            ransac_iterations: 100_000,
            min_inliers: 12,
            min_inlier_ratio: 0.03,
            fine_voxel: 3.0,
            fine_target_voxel: 1.5,
            min_fitness: 0.1,
            source_viewpoint: None,
            target_viewpoint: None,
            degeneracy_ratio: icp::DEFAULT_DEGENERACY_RATIO,
            seed: 0x5eed,
        }
    }
}

/// The outcome class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Registered, well constrained.
    Ok,
    /// Registered, but some directions are weakly constrained (see
    /// [`Registration::degeneracy`]); the transform along them is the
    /// coarse stage's (or the initial one's) and should not be trusted.
    Degenerate,
    /// Not registered; see [`Registration::failure`].
    Failed,
}

/// Seconds spent per stage.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageSeconds {
    /// Spacing estimate, downsampling, normals.
    pub preprocess: f64,
    /// Key points.
    pub keypoints: f64,
    /// Descriptors.
    pub descriptors: f64,
    /// Matching.
    pub matching: f64,
    /// RANSAC.
    pub ransac: f64,
    /// ICP (both scales, with the fine normals).
    pub icp: f64,
    /// Everything.
    pub total: f64,
}

impl StageSeconds {
    /// Coarse registration time (key points, descriptors, matching, RANSAC).
    pub fn coarse(&self) -> f64 {
        self.keypoints + self.descriptors + self.matching + self.ransac
    }
}

/// What the coarse stage did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CoarseReport {
    /// Key points in source and target.
    pub keypoints: [usize; 2],
    /// Descriptors computed (key points with a valid neighbourhood).
    pub descriptors: [usize; 2],
    /// Correspondences after ratio test and mutual check.
    pub correspondences: usize,
    /// RANSAC inliers among them.
    pub inliers: usize,
    /// RANSAC hypotheses drawn.
    pub ransac_iterations: usize,
    /// Share of the downsampled source within the inlier distance.
    pub fitness: f64,
}

/// The parameters actually used.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct UsedParameters {
    /// Point spacing of source and target.
    pub resolution: [f64; 2],
    /// Coarse voxel.
    pub voxel: f64,
    /// Points after coarse downsampling.
    pub coarse_points: [usize; 2],
    /// Descriptor radius.
    pub descriptor_radius: f64,
    /// RANSAC inlier distance.
    pub ransac_distance: f64,
    /// Source points in the fine ICP.
    pub fine_points: usize,
    /// How normals were oriented (source, target).
    pub orientation: [&'static str; 2],
    /// Key points used.
    pub keypoints: Option<Keypoints>,
}

/// A registration result.
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    /// Maps source points (source frame) into the target frame.
    pub target_from_source: Rigid,
    /// Outcome class.
    pub status: Status,
    /// Why it failed.
    pub failure: Option<String>,
    /// Share of (fine) source points within the final ICP distance of the
    /// target.
    pub fitness: f64,
    /// RMS distance of those pairs.
    pub inlier_rmse: f64,
    /// ICP iterations (both scales).
    pub iterations: usize,
    /// Whether the fine ICP converged.
    pub converged: bool,
    /// The coarse stage (absent with an initial transform).
    pub coarse: Option<CoarseReport>,
    /// Constraint analysis at the result.
    pub degeneracy: Option<Degeneracy>,
    /// Time per stage.
    pub seconds: StageSeconds,
    /// The parameters used.
    pub parameters: UsedParameters,
}

/// Clouds that cannot be registered at all.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RegisterError {
    /// A cloud has no points.
    #[error("the {0} cloud has no points")]
    Empty(&'static str),
    /// A cloud has too few points.
    #[error("the {which} cloud has {points} points; registration needs at least {MIN_POINTS}")]
    TooFewPoints {
        /// Source or target.
        which: &'static str,
        /// Its points.
        points: usize,
    },
    /// A coordinate is not finite.
    #[error("the {which} cloud's point {index} has a coordinate that is not finite")]
    NonFinite {
        /// Source or target.
        which: &'static str,
        /// The point.
        index: usize,
    },
    /// The points lie on a line (or coincide): no rotation about it is
    /// observable.
    #[error(
        "the {0} cloud's points are collinear or coincident: the rotation about their line cannot be determined"
    )]
    Collinear(&'static str),
    /// A parameter is out of range.
    #[error("registration parameter {0} is out of range")]
    BadParameter(&'static str),
    /// A viewpoint or initial transform is not finite.
    #[error("the {0} is not finite")]
    NonFiniteInput(&'static str),
    /// An internal step failed on input that passed validation.
    #[error("{stage}: {message}")]
    Stage {
        /// Which step.
        stage: &'static str,
        /// What happened.
        message: String,
    },
}

/// Fewest points a cloud must have.
pub const MIN_POINTS: usize = 10;

fn stage(stage: &'static str) -> impl Fn(&dyn std::fmt::Display) -> RegisterError {
    move |e| RegisterError::Stage {
        stage,
        message: e.to_string(),
    }
}

/// One side, prepared.
struct Side<'a> {
    full: &'a [[f32; 3]],
    spacing: f64,
    coarse: Vec<[f32; 3]>,
    coarse_normals: Vec<[f32; 3]>,
    coarse_graph: Vec<u32>,
    orientation: &'static str,
}

/// Neighbours kept per point for ICP's correspondence walks.
const GRAPH: usize = 8;

fn validate(cloud: &PointCloud, which: &'static str) -> Result<(), RegisterError> {
    let p = cloud.positions();
    if p.is_empty() {
        return Err(RegisterError::Empty(which));
    }
    if let Some(index) = p.iter().position(|q| !crate::geometry::finite(q)) {
        return Err(RegisterError::NonFinite { which, index });
    }
    if p.len() < MIN_POINTS {
        return Err(RegisterError::TooFewPoints {
            which,
            points: p.len(),
        });
    }
    let mut m = Moments::default();
    for q in p {
        m.add(diff(*q, p[0]));
    }
    let (l, _) = eigen_sym3(m.covariance());
    if !(l[0] > 0.0) || l[1] <= 1e-10 * l[0] {
        return Err(RegisterError::Collinear(which));
    }
    Ok(())
}

fn prepare<'a>(
    cloud: &'a PointCloud,
    voxel_size: f64,
    config: &RegisterConfig,
    viewpoint: Option<[f64; 3]>,
    spacing: f64,
) -> Result<Side<'a>, RegisterError> {
    let full = cloud.positions();
    let tp = Instant::now();
    let groups =
        voxel::downsample_groups(full, voxel_size).map_err(|e| stage("downsampling")(&e))?;
    let t_voxel = tp.elapsed().as_secs_f64();
    let coarse: Vec<[f32; 3]> = groups.iter().map(|g| g.centroid).collect();
    let (estimate, coarse_graph) = normals::estimate_with_neighbours(
        &coarse,
        &NormalConfig {
            k: 30,
            radius: Some(config.normal_radius * voxel_size),
        },
        GRAPH,
    )
    .map_err(|e| stage("normals")(&e))?;
    let given: Option<Vec<[f32; 3]>> = cloud.normals().map(|n| {
        groups
            .iter()
            .map(|g| n[g.representative as usize])
            .collect()
    });
    let origin = cloud.origin();
    let (orientation, label) = match (viewpoint, &given) {
        (Some(v), _) => (
            Orientation::TowardsViewpoint([v[0] - origin[0], v[1] - origin[1], v[2] - origin[2]]),
            "viewpoint",
        ),
        (None, Some(g)) => (Orientation::Like(g), "input-normals"),
        (None, None) => (Orientation::Consistent { k: 10 }, "consistent"),
    };
    let t_normals = tp.elapsed().as_secs_f64();
    let coarse_normals = match orientation {
        Orientation::Consistent { .. } => {
            normals::orient_consistent_on(&coarse, estimate.normals, &coarse_graph, GRAPH)
        }
        _ => normals::orient(&coarse, estimate.normals, &orientation),
    }
    .map_err(|e| stage("normals")(&e))?;
    if std::env::var_os("REG_DEBUG").is_some() {
        eprintln!(
            "prepare: voxel {t_voxel:.4} normals {t_normals:.4} orient {:.4}",
            tp.elapsed().as_secs_f64()
        );
    }
    Ok(Side {
        full,
        spacing,
        coarse,
        coarse_normals,
        coarse_graph,
        orientation: label,
    })
}

/// Registers `source` to `target`.
///
/// # Errors
/// A [`RegisterError`] for input that cannot be registered at all; every
/// other problem gives a [`Registration`] with [`Status::Failed`].
#[allow(clippy::too_many_lines)]
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    config: &RegisterConfig,
) -> Result<Registration, RegisterError> {
    let started = Instant::now();
    validate(source, "source")?;
    validate(target, "target")?;
    if config.coarse_points < 10 {
        return Err(RegisterError::BadParameter("coarse_points"));
    }
    for (v, name) in [
        (config.descriptor_radius, "descriptor_radius"),
        (config.normal_radius, "normal_radius"),
        (config.ransac_distance, "ransac_distance"),
    ] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(RegisterError::BadParameter(name));
        }
    }
    if let Some(v) = config.voxel
        && !(v > 0.0 && v.is_finite())
    {
        return Err(RegisterError::BadParameter("voxel"));
    }
    for (v, name) in [
        (config.source_viewpoint, "source viewpoint"),
        (config.target_viewpoint, "target viewpoint"),
    ] {
        if v.is_some_and(|v| !v.iter().all(|c| c.is_finite())) {
            return Err(RegisterError::NonFiniteInput(name));
        }
    }
    if let Some(t) = &config.initial {
        let ok = t.translation.vector.iter().all(|v| v.is_finite())
            && t.rotation.coords.iter().all(|v| v.is_finite());
        if !ok {
            return Err(RegisterError::NonFiniteInput("initial transform"));
        }
    }
    let mut seconds = StageSeconds::default();
    let t0 = Instant::now();
    let spacing_s = resolution::estimate(source.positions()).map_err(|e| stage("spacing")(&e))?;
    let spacing_t = resolution::estimate(target.positions()).map_err(|e| stage("spacing")(&e))?;
    let voxel_size = match config.voxel {
        Some(v) => v,
        None => coarse_voxel(source, target, spacing_s, spacing_t, config.coarse_points)?,
    };
    if std::env::var_os("REG_DEBUG").is_some() {
        eprintln!("spacing+voxel {:.4}", t0.elapsed().as_secs_f64());
    }
    let (src, tgt) = rayon::join(
        || {
            prepare(
                source,
                voxel_size,
                config,
                config.source_viewpoint,
                spacing_s,
            )
        },
        || {
            prepare(
                target,
                voxel_size,
                config,
                config.target_viewpoint,
                spacing_t,
            )
        },
    );
    let (src, tgt) = (src?, tgt?);
    seconds.preprocess = t0.elapsed().as_secs_f64();
    let keypoints = config
        .keypoints
        .unwrap_or(config.method.default_keypoints());
    let mut parameters = UsedParameters {
        resolution: [spacing_s, spacing_t],
        voxel: voxel_size,
        coarse_points: [src.coarse.len(), tgt.coarse.len()],
        descriptor_radius: config.descriptor_radius * voxel_size,
        ransac_distance: config.ransac_distance * voxel_size,
        fine_points: 0,
        orientation: [src.orientation, tgt.orientation],
        keypoints: config.initial.is_none().then_some(keypoints),
    };
    let src_index = PointIndex::build(&src.coarse).map_err(|e| stage("index")(&e))?;
    let tgt_index = PointIndex::build(&tgt.coarse).map_err(|e| stage("index")(&e))?;
    let failed =
        |reason: String, seconds: StageSeconds, parameters: UsedParameters, coarse| Registration {
            target_from_source: Rigid::identity(),
            status: Status::Failed,
            failure: Some(reason),
            fitness: 0.0,
            inlier_rmse: 0.0,
            iterations: 0,
            converged: false,
            coarse,
            degeneracy: None,
            seconds,
            parameters,
        };
    // Coarse: a local transform from descriptors, or the initial one.
    let (start, coarse_report) = if let Some(init) = &config.initial {
        (
            local_from_frame(init, source.origin(), target.origin()),
            None,
        )
    } else {
        match coarse_stage(
            &src,
            &tgt,
            &src_index,
            &tgt_index,
            keypoints,
            config,
            &parameters,
            &mut seconds,
        ) {
            Ok((t, report)) => (t, Some(report)),
            Err((reason, report)) => {
                seconds.total = started.elapsed().as_secs_f64();
                return Ok(failed(reason, seconds, parameters, Some(report)));
            }
        }
    };
    // Fine: ICP on the coarse clouds, then on the fine ones.
    let t0 = Instant::now();
    let mode = config.fine;
    let coarse_icp = IcpConfig {
        mode: mode.unwrap_or(IcpMode::Plane),
        max_iterations: if mode.is_some() { 30 } else { 0 },
        max_distance: if config.initial.is_some() { 4.0 } else { 2.0 } * voxel_size,
        min_distance: voxel_size,
        degeneracy_ratio: config.degeneracy_ratio,
        ..IcpConfig::default()
    };
    let coarse_target = IcpTarget {
        index: &tgt_index,
        normals: Some(&tgt.coarse_normals),
        neighbours: Some(icp::Neighbours {
            list: &tgt.coarse_graph,
            stride: GRAPH,
        }),
    };
    let stage1 = match icp::icp(&src.coarse, &coarse_target, &start, &coarse_icp) {
        Ok(o) => o,
        Err(e) => {
            seconds.icp = t0.elapsed().as_secs_f64();
            seconds.total = started.elapsed().as_secs_f64();
            return Ok(failed(
                format!("ICP (coarse scale): {e}"),
                seconds,
                parameters,
                coarse_report,
            ));
        }
    };
    let outcome: IcpOutcome = if mode.is_none() {
        stage1
    } else {
        let fine_source: Vec<[f32; 3]> = if config.fine_voxel > 0.0 {
            voxel::downsample(src.full, config.fine_voxel * src.spacing)
                .map_err(|e| stage("downsampling")(&e))?
        } else {
            src.full.to_vec()
        };
        parameters.fine_points = fine_source.len();
        // The target at the same density: point-to-plane needs planes, not
        // every sample, and voxel centroids average the noise.
        let fine_target_points: Vec<[f32; 3]> = if config.fine_target_voxel > 0.0 {
            voxel::downsample(tgt.full, config.fine_target_voxel * tgt.spacing)
                .map_err(|e| stage("downsampling")(&e))?
        } else {
            tgt.full.to_vec()
        };
        let fine_index = PointIndex::build(&fine_target_points).map_err(|e| stage("index")(&e))?;
        let tn = Instant::now();
        // Hybrid neighbourhoods: about 20 points at the cloud's spacing,
        // from the grid (several times faster than 20 k-d tree neighbours).
        let fine_spacing = if config.fine_target_voxel > 0.0 {
            config.fine_target_voxel * tgt.spacing
        } else {
            tgt.spacing
        };
        let (fine_estimate, fine_graph) = normals::estimate_with_neighbours(
            &fine_target_points,
            &NormalConfig {
                k: 20,
                radius: Some(3.0 * fine_spacing),
            },
            GRAPH,
        )
        .map_err(|e| stage("normals")(&e))?;
        let fine_normals = fine_estimate.normals;
        if std::env::var_os("REG_DEBUG").is_some() {
            eprintln!(
                "stage1 {:.3}s it {} ; fine normals {:.3}s ({} pts), src fine {}",
                t0.elapsed().as_secs_f64(),
                stage1.iterations,
                tn.elapsed().as_secs_f64(),
                tgt.full.len(),
                fine_source.len()
            );
        }
        let floor = 2.0 * tgt.spacing.max(src.spacing);
        let fine_icp = IcpConfig {
            mode: mode.unwrap_or(IcpMode::Plane),
            max_iterations: 40,
            max_distance: (3.0 * stage1.inlier_rmse).clamp(floor, (2.0 * voxel_size).max(floor)),
            min_distance: floor,
            degeneracy_ratio: config.degeneracy_ratio,
            ..IcpConfig::default()
        };
        let fine_target = IcpTarget {
            index: &fine_index,
            normals: Some(&fine_normals),
            neighbours: Some(icp::Neighbours {
                list: &fine_graph,
                stride: GRAPH,
            }),
        };
        let tf = Instant::now();
        let fine_result = icp::icp(&fine_source, &fine_target, &stage1.transform, &fine_icp);
        if std::env::var_os("REG_DEBUG").is_some() {
            eprintln!(
                "stage2 {:.3}s it {:?}",
                tf.elapsed().as_secs_f64(),
                fine_result.as_ref().map(|o| o.iterations)
            );
        }
        match fine_result {
            Ok(mut o) => {
                o.iterations += stage1.iterations;
                o
            }
            Err(e) => {
                seconds.icp = t0.elapsed().as_secs_f64();
                seconds.total = started.elapsed().as_secs_f64();
                return Ok(failed(
                    format!("ICP (fine scale): {e}"),
                    seconds,
                    parameters,
                    coarse_report,
                ));
            }
        }
    };
    seconds.icp = t0.elapsed().as_secs_f64();
    seconds.total = started.elapsed().as_secs_f64();
    let target_from_source = frame_from_local(&outcome.transform, source.origin(), target.origin());
    // Report weak directions in the target's frame.
    let degeneracy = outcome.degeneracy.map(|mut d| {
        let o = target.origin();
        for w in &mut d.weak {
            w.axis_point = [0, 1, 2].map(|a| w.axis_point[a] + o[a]);
        }
        d
    });
    let (status, failure) = if outcome.fitness < config.min_fitness {
        (
            Status::Failed,
            Some(format!(
                "only {:.1} % of the source lies within {:.3e} of the target after ICP (minimum {:.1} %): the clouds do not overlap enough, or the coarse stage found a wrong pose",
                100.0 * outcome.fitness,
                outcome.final_distance,
                100.0 * config.min_fitness
            )),
        )
    } else if degeneracy.as_ref().is_some_and(|d| d.degenerate) {
        (Status::Degenerate, None)
    } else {
        (Status::Ok, None)
    };
    Ok(Registration {
        target_from_source,
        status,
        failure,
        fitness: outcome.fitness,
        inlier_rmse: outcome.inlier_rmse,
        iterations: outcome.iterations,
        converged: outcome.converged,
        coarse: coarse_report,
        degeneracy,
        seconds,
        parameters,
    })
}

/// The voxel that leaves about `count` points in the larger downsampled
/// cloud: a first guess from the area (`n s²`), corrected once by the count
/// it gave (a surface crosses more voxels than its area in voxel faces,
/// depending on its orientation and roughness).
fn coarse_voxel(
    source: &PointCloud,
    target: &PointCloud,
    spacing_s: f64,
    spacing_t: f64,
    count: usize,
) -> Result<f64, RegisterError> {
    let guess = voxel::size_for_count(source.len(), spacing_s, count).max(voxel::size_for_count(
        target.len(),
        spacing_t,
        count,
    ));
    let kept = |cloud: &PointCloud| {
        voxel::downsample_groups(cloud.positions(), guess)
            .map(|g| g.len())
            .map_err(|e| stage("downsampling")(&e))
    };
    let (a, b) = rayon::join(|| kept(source), || kept(target));
    let most = a?.max(b?);
    #[allow(clippy::cast_precision_loss)]
    let correction = (most as f64 / count as f64).sqrt();
    // Never finer than the point spacing.
    Ok((guess * correction.max(1.0)).max(spacing_s.max(spacing_t)))
}

/// Descriptors at key points, matched, then RANSAC. Errors carry the reason
/// and what was done so far.
#[allow(clippy::too_many_arguments)]
fn coarse_stage(
    src: &Side<'_>,
    tgt: &Side<'_>,
    src_index: &PointIndex<'_>,
    tgt_index: &PointIndex<'_>,
    keypoints: Keypoints,
    config: &RegisterConfig,
    parameters: &UsedParameters,
    seconds: &mut StageSeconds,
) -> Result<(Rigid, CoarseReport), (String, CoarseReport)> {
    let mut report = CoarseReport::default();
    let t0 = Instant::now();
    let pick = |index: &PointIndex<'_>| -> Result<Vec<u32>, String> {
        match keypoints {
            Keypoints::All => {
                #[allow(clippy::cast_possible_truncation)]
                let all = (0..index.len() as u32).collect();
                Ok(all)
            }
            Keypoints::Iss => {
                iss::keypoints(index.points(), &IssConfig::for_resolution(parameters.voxel))
                    .map_err(|e| format!("ISS key points: {e}"))
            }
        }
    };
    let (ks, kt) = rayon::join(|| pick(src_index), || pick(tgt_index));
    let (ks, kt) = (
        ks.map_err(|e| (e, report.clone()))?,
        kt.map_err(|e| (e, report.clone()))?,
    );
    report.keypoints = [ks.len(), kt.len()];
    seconds.keypoints = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let grids = rayon::join(
        || Grid::build(&src.coarse, parameters.descriptor_radius),
        || Grid::build(&tgt.coarse, parameters.descriptor_radius),
    );
    let (grid_s, grid_t) = match grids {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => return Err((format!("descriptors: {e}"), report)),
    };
    let in_s = DescriptorInput {
        grid: &grid_s,
        normals: &src.coarse_normals,
        radius: parameters.descriptor_radius,
    };
    let in_t = DescriptorInput {
        grid: &grid_t,
        normals: &tgt.coarse_normals,
        radius: parameters.descriptor_radius,
    };
    let match_config = MatchConfig {
        ratio: config.ratio,
        ..MatchConfig::default()
    };
    // (source key point, target key point) pairs.
    let pairs: Vec<(u32, u32)> = match config.method {
        Method::Fpfh => {
            let (ds, dt) = rayon::join(
                || descriptor::fpfh(&in_s, &ks, 100),
                || descriptor::fpfh(&in_t, &kt, 100),
            );
            let (ps, vs) = valid::<FPFH_DIM>(&ks, ds);
            let (pt, vt) = valid::<FPFH_DIM>(&kt, dt);
            report.descriptors = [ps.len(), pt.len()];
            seconds.descriptors = t0.elapsed().as_secs_f64();
            let t0 = Instant::now();
            let m = matching::match_descriptors(&vs, &vt, &match_config);
            seconds.matching = t0.elapsed().as_secs_f64();
            m.iter()
                .map(|m| (ps[m.source as usize], pt[m.target as usize]))
                .collect()
        }
        Method::Rmfd | Method::RmfdPaper => {
            let paper = config.method == Method::RmfdPaper;
            let describe = |input: &DescriptorInput<'_>, k: &[u32]| {
                if paper {
                    descriptor::rmfd_paper(input, k)
                } else {
                    descriptor::rmfd(input, k)
                }
            };
            let (ds, dt) = rayon::join(|| describe(&in_s, &ks), || describe(&in_t, &kt));
            let (ps, mut vs) = valid::<RMFD_DIM>(&ks, ds);
            let (pt, mut vt) = valid::<RMFD_DIM>(&kt, dt);
            if !paper {
                matching::normalise_pooled(&mut vs, &mut vt);
            }
            report.descriptors = [ps.len(), pt.len()];
            seconds.descriptors = t0.elapsed().as_secs_f64();
            let t0 = Instant::now();
            let m = matching::match_descriptors(&vs, &vt, &match_config);
            seconds.matching = t0.elapsed().as_secs_f64();
            m.iter()
                .map(|m| (ps[m.source as usize], pt[m.target as usize]))
                .collect()
        }
    };
    report.correspondences = pairs.len();
    if pairs.len() < 3 {
        return Err((
            format!(
                "coarse registration: only {} correspondences between {} and {} descriptors (too few distinctive features)",
                pairs.len(),
                report.descriptors[0],
                report.descriptors[1]
            ),
            report,
        ));
    }
    let t0 = Instant::now();
    let ps: Vec<[f64; 3]> = pairs
        .iter()
        .map(|&(s, _)| to_f64(src.coarse[s as usize]))
        .collect();
    let pt: Vec<[f64; 3]> = pairs
        .iter()
        .map(|&(_, t)| to_f64(tgt.coarse[t as usize]))
        .collect();
    let distance = parameters.ransac_distance;
    let d2 = distance * distance;
    // Candidates are ranked by how much of the whole downsampled source
    // they bring within the inlier distance of the target.
    let fitness = |t: &Rigid| -> f64 {
        let hits = src
            .coarse
            .iter()
            .filter(|p| {
                let q = crate::geometry::to_f32(super::transform::apply(t, to_f64(**p)));
                tgt_index
                    .nearest(&q)
                    .is_some_and(|(_, e)| f64::from(e) <= d2)
            })
            .count();
        #[allow(clippy::cast_precision_loss)]
        let f = hits as f64 / src.coarse.len() as f64;
        f
    };
    let result = ransac::ransac(
        &ps,
        &pt,
        &RansacConfig {
            distance,
            max_iterations: config.ransac_iterations,
            seed: config.seed,
            ..RansacConfig::default()
        },
        fitness,
    );
    seconds.ransac = t0.elapsed().as_secs_f64();
    match result {
        Ok(found) => {
            report.inliers = found.inliers.len();
            report.ransac_iterations = found.iterations;
            report.fitness = found.score;
            #[allow(clippy::cast_precision_loss)]
            let share = found.inliers.len() as f64 / pairs.len() as f64;
            if found.inliers.len() < config.min_inliers || share < config.min_inlier_ratio {
                return Err((
                    format!(
                        "coarse registration: the best pose explains only {} of {} correspondences ({:.1} %; at least {} and {:.1} % are needed): the clouds overlap too little or are too featureless to register",
                        found.inliers.len(),
                        pairs.len(),
                        100.0 * share,
                        config.min_inliers,
                        100.0 * config.min_inlier_ratio
                    ),
                    report,
                ));
            }
            Ok((found.transform, report))
        }
        Err(e) => Err((format!("coarse registration: {e}"), report)),
    }
}

/// The key points with a descriptor, and their descriptors.
fn valid<const D: usize>(
    keys: &[u32],
    descriptors: Vec<Option<[f32; D]>>,
) -> (Vec<u32>, Vec<[f32; D]>) {
    keys.iter()
        .zip(descriptors)
        .filter_map(|(&k, d)| d.map(|d| (k, d)))
        .unzip()
}
