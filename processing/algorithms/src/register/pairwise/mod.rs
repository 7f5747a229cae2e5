//! Pairwise registration: validate, downsample, normals, key points,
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
//! directions, which are then reported (and, where the surfaces do not
//! constrain them at all, held at their coarse value).
//! Input that cannot be registered at all (empty, a single point,
//! collinear, non-finite) is an error.
//!
//! ```
//! use mobiscan_algorithms::cloud::PointCloud;
//! use mobiscan_algorithms::register::{register, RegisterConfig, Status};
//! use mobiscan_algorithms::register::transform::{apply, from_rotation_vector, rotation_error_deg};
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

mod coarse;

use coarse::{coarse_stage, describe};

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
    /// Weak-direction eigenvalue ratio (0 disables the report).
    pub degeneracy_ratio: f64,
    /// Directions below this eigenvalue ratio are held at the coarse (or
    /// initial) value by ICP.
    pub freeze_ratio: f64,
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
            freeze_ratio: icp::DEFAULT_FREEZE_RATIO,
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
    /// The point-to-plane normal matrix at the result, for pose graphs.
    pub information: Option<Information>,
    /// Time per stage.
    pub seconds: StageSeconds,
    /// The parameters used.
    pub parameters: UsedParameters,
}

/// How strongly a pairwise result constrains each motion: the ICP
/// point-to-plane normal matrix `Σ JᵀJ` (unscaled, rows
/// `[(p − c) × n, n]`) for a small motion of the source applied in the
/// target's frame about `center`. `xᵀ H x` approximates the increase of
/// the sum of squared point-to-plane residuals for that motion.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Information {
    /// The 6×6 matrix, rotation first.
    pub matrix: [[f64; 6]; 6],
    /// The centre of rotation (target frame).
    pub center: [f64; 3],
    /// Pairs it was summed over.
    pub pairs: usize,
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

/// Neighbours kept per point for ICP's correspondence walks.
const GRAPH: usize = 8;

/// Which roles a prepared view will play.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Roles {
    /// It will be moved onto others (needs the fine source points).
    pub source: bool,
    /// Others will be moved onto it (needs fine normals and their graph).
    pub target: bool,
}

/// Descriptors of a view's key points.
#[derive(Debug, Clone, PartialEq)]
enum Features {
    None,
    Rmfd(Vec<[f32; RMFD_DIM]>),
    Fpfh(Vec<[f32; FPFH_DIM]>),
}

/// Time spent preparing one view.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ViewSeconds {
    /// Downsampling and normals.
    pub preprocess: f64,
    /// Key points.
    pub keypoints: f64,
    /// Descriptors.
    pub descriptors: f64,
}

/// Everything registration needs that depends on one view only, computed
/// once (a multi-view run registers each view against several others).
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedView {
    origin: [f64; 3],
    points: usize,
    spacing: f64,
    voxel: f64,
    coarse: Vec<[f32; 3]>,
    coarse_normals: Vec<[f32; 3]>,
    coarse_graph: Vec<u32>,
    orientation: &'static str,
    keypoints: usize,
    /// Coarse points that have a descriptor, and the descriptors.
    feature_points: Vec<u32>,
    features: Features,
    fine_source: Vec<[f32; 3]>,
    fine_target: Vec<[f32; 3]>,
    fine_normals: Vec<[f32; 3]>,
    fine_graph: Vec<u32>,
    fine_spacing: f64,
    /// Time spent.
    pub seconds: ViewSeconds,
}

impl PreparedView {
    /// The cloud's point spacing.
    pub fn spacing(&self) -> f64 {
        self.spacing
    }

    /// The coarse voxel it was prepared with.
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    /// Points in the coarse cloud.
    pub fn coarse_len(&self) -> usize {
        self.coarse.len()
    }

    /// The cloud's origin.
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }

    /// Share of this view's coarse points within `distance` of `target`'s
    /// coarse points when moved by `target_from_self` (frames): a cheap
    /// overlap estimate before running ICP on a predicted pose.
    pub fn overlap_with(&self, target: &Self, target_from_self: &Rigid, distance: f64) -> f64 {
        let Ok(index) = PointIndex::build(&target.coarse) else {
            return 0.0;
        };
        let local = local_from_frame(target_from_self, self.origin, target.origin);
        let d2 = distance * distance;
        let near = self
            .coarse
            .iter()
            .filter(|p| {
                let q = crate::geometry::to_f32(super::transform::apply(&local, to_f64(**p)));
                index.nearest(&q).is_some_and(|(_, e)| f64::from(e) <= d2)
            })
            .count();
        #[allow(clippy::cast_precision_loss)]
        let share = near as f64 / self.coarse.len().max(1) as f64;
        share
    }
}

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
    if l[0].is_nan() || l[0] <= 0.0 || l[1] <= 1e-10 * l[0] {
        return Err(RegisterError::Collinear(which));
    }
    Ok(())
}

fn validate_config(config: &RegisterConfig) -> Result<(), RegisterError> {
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
    for (v, name) in [
        (config.fine_voxel, "fine_voxel"),
        (config.fine_target_voxel, "fine_target_voxel"),
    ] {
        if !(v >= 0.0 && v.is_finite()) {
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
    Ok(())
}

/// Checks a cloud and measures its point spacing.
///
/// # Errors
/// Empty, too few points, non-finite or collinear (`which` names the cloud
/// in the message).
pub fn check_and_measure(cloud: &PointCloud, which: &'static str) -> Result<f64, RegisterError> {
    validate(cloud, which)?;
    resolution::estimate(cloud.positions()).map_err(|e| stage("spacing")(&e))
}

/// The coarse voxel for a set of views: the size that leaves about `count`
/// points in the largest downsampled view. A first guess from the area
/// (`n s²`) is corrected once by the count it gave (a surface crosses more
/// voxels than its area in voxel faces, depending on its orientation and
/// roughness).
///
/// # Errors
/// A view that cannot be downsampled.
pub fn choose_voxel(views: &[(&PointCloud, f64)], count: usize) -> Result<f64, RegisterError> {
    let guess = views
        .iter()
        .map(|(c, s)| voxel::size_for_count(c.len(), *s, count))
        .fold(0.0, f64::max);
    let mut most = 0;
    for (cloud, _) in views {
        let n = voxel::downsample_groups(cloud.positions(), guess)
            .map_err(|e| stage("downsampling")(&e))?
            .len();
        most = most.max(n);
    }
    let spacing = views.iter().map(|(_, s)| *s).fold(0.0, f64::max);
    #[allow(clippy::cast_precision_loss)]
    let correction = (most as f64 / count.max(1) as f64).sqrt();
    // Never finer than the point spacing.
    Ok((guess * correction.max(1.0)).max(spacing))
}

/// Prepares one view: coarse cloud, oriented normals and their graph, key
/// points and descriptors (unless `config.initial` skips the coarse
/// stage), and the fine clouds its roles need.
///
/// # Errors
/// A step that fails on validated input (reported as a stage error).
#[allow(clippy::too_many_lines)]
pub fn prepare_view(
    cloud: &PointCloud,
    spacing: f64,
    voxel_size: f64,
    config: &RegisterConfig,
    viewpoint: Option<[f64; 3]>,
    roles: Roles,
) -> Result<PreparedView, RegisterError> {
    validate_config(config)?;
    if !(voxel_size > 0.0 && voxel_size.is_finite()) {
        return Err(RegisterError::BadParameter("voxel"));
    }
    let full = cloud.positions();
    let t0 = Instant::now();
    let groups =
        voxel::downsample_groups(full, voxel_size).map_err(|e| stage("downsampling")(&e))?;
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
    let coarse_normals = match orientation {
        Orientation::Consistent { .. } => {
            normals::orient_consistent_on(&coarse, estimate.normals, &coarse_graph, GRAPH)
        }
        _ => normals::orient(&coarse, estimate.normals, &orientation),
    }
    .map_err(|e| stage("normals")(&e))?;
    // Fine clouds for the roles this view plays.
    let fine_source = if roles.source {
        if config.fine_voxel > 0.0 {
            voxel::downsample(full, config.fine_voxel * spacing)
                .map_err(|e| stage("downsampling")(&e))?
        } else {
            full.to_vec()
        }
    } else {
        Vec::new()
    };
    let fine_spacing = if config.fine_target_voxel > 0.0 {
        config.fine_target_voxel * spacing
    } else {
        spacing
    };
    let (fine_target, fine_normals, fine_graph) = if roles.target && config.fine.is_some() {
        // The target a little thinned: point-to-plane needs planes, not
        // every sample, and voxel centroids average the noise.
        let points: Vec<[f32; 3]> = if config.fine_target_voxel > 0.0 {
            voxel::downsample(full, fine_spacing).map_err(|e| stage("downsampling")(&e))?
        } else {
            full.to_vec()
        };
        // Hybrid neighbourhoods of about 20 points, from the grid.
        let (estimate, graph) = normals::estimate_with_neighbours(
            &points,
            &NormalConfig {
                k: 20,
                radius: Some(3.0 * fine_spacing),
            },
            GRAPH,
        )
        .map_err(|e| stage("normals")(&e))?;
        (points, estimate.normals, graph)
    } else {
        (Vec::new(), Vec::new(), Vec::new())
    };
    let mut seconds = ViewSeconds {
        preprocess: t0.elapsed().as_secs_f64(),
        ..ViewSeconds::default()
    };
    // Key points and descriptors (none when an initial transform is given).
    let (keypoints, feature_points, features) = if config.initial.is_none() {
        describe(&coarse, &coarse_normals, voxel_size, config, &mut seconds)?
    } else {
        (0, Vec::new(), Features::None)
    };
    Ok(PreparedView {
        origin,
        points: full.len(),
        spacing,
        voxel: voxel_size,
        coarse,
        coarse_normals,
        coarse_graph,
        orientation: label,
        keypoints,
        feature_points,
        features,
        fine_source,
        fine_target,
        fine_normals,
        fine_graph,
        fine_spacing,
        seconds,
    })
}

/// Registers `source` to `target`.
///
/// # Errors
/// A [`RegisterError`] for input that cannot be registered at all; every
/// other problem gives a [`Registration`] with [`Status::Failed`].
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    config: &RegisterConfig,
) -> Result<Registration, RegisterError> {
    let started = Instant::now();
    validate_config(config)?;
    let t0 = Instant::now();
    let (spacing_s, spacing_t) = rayon::join(
        || check_and_measure(source, "source"),
        || check_and_measure(target, "target"),
    );
    let (spacing_s, spacing_t) = (spacing_s?, spacing_t?);
    let voxel_size = match config.voxel {
        Some(v) => v,
        None => choose_voxel(
            &[(source, spacing_s), (target, spacing_t)],
            config.coarse_points,
        )?,
    };
    let spacing_seconds = t0.elapsed().as_secs_f64();
    let (src, tgt) = rayon::join(
        || {
            prepare_view(
                source,
                spacing_s,
                voxel_size,
                config,
                config.source_viewpoint,
                Roles {
                    source: true,
                    target: false,
                },
            )
        },
        || {
            prepare_view(
                target,
                spacing_t,
                voxel_size,
                config,
                config.target_viewpoint,
                Roles {
                    source: false,
                    target: true,
                },
            )
        },
    );
    let (src, tgt) = (src?, tgt?);
    let mut result = register_prepared(&src, &tgt, config)?;
    // The two views were prepared in parallel: a stage took as long as the
    // slower of the two.
    let s = &mut result.seconds;
    s.preprocess = spacing_seconds + src.seconds.preprocess.max(tgt.seconds.preprocess);
    s.keypoints = src.seconds.keypoints.max(tgt.seconds.keypoints);
    s.descriptors = src.seconds.descriptors.max(tgt.seconds.descriptors);
    s.total = started.elapsed().as_secs_f64();
    Ok(result)
}

/// Two views prepared alike, in the roles the registration needs.
fn check_prepared(
    src: &PreparedView,
    tgt: &PreparedView,
    config: &RegisterConfig,
) -> Result<(), RegisterError> {
    validate_config(config)?;
    if (src.voxel - tgt.voxel).abs() > 1e-12 * src.voxel.max(tgt.voxel) {
        return Err(RegisterError::BadParameter(
            "voxel (views prepared differently)",
        ));
    }
    if src.fine_source.is_empty() && config.fine.is_some() {
        return Err(RegisterError::BadParameter(
            "roles (source not prepared as a source)",
        ));
    }
    if tgt.fine_target.is_empty() && config.fine.is_some() {
        return Err(RegisterError::BadParameter(
            "roles (target not prepared as a target)",
        ));
    }
    Ok(())
}

/// A registration that failed at a stage, with the figures up to there.
fn failed_registration(
    reason: String,
    seconds: StageSeconds,
    parameters: UsedParameters,
    coarse: Option<CoarseReport>,
) -> Registration {
    Registration {
        target_from_source: Rigid::identity(),
        status: Status::Failed,
        failure: Some(reason),
        fitness: 0.0,
        inlier_rmse: 0.0,
        iterations: 0,
        converged: false,
        coarse,
        degeneracy: None,
        information: None,
        seconds,
        parameters,
    }
}

/// ICP on the fine clouds from the coarse-scale result `stage1`. The outer
/// error is a target index that cannot be built; the inner, ICP's own.
fn fine_icp(
    src: &PreparedView,
    tgt: &PreparedView,
    stage1: &IcpOutcome,
    config: &RegisterConfig,
) -> Result<Result<IcpOutcome, icp::IcpError>, RegisterError> {
    let fine_index = PointIndex::build(&tgt.fine_target).map_err(|e| stage("index")(&e))?;
    // The final distance: twice the spacing of the original clouds
    // (from 3 mm instead of 1 mm a bunny pair with 35 % overlap slides).
    let floor = 2.0 * tgt.spacing.max(src.spacing).max(0.5 * tgt.fine_spacing);
    let fine_config = IcpConfig {
        mode: config.fine.unwrap_or(IcpMode::Plane),
        max_iterations: 40,
        max_distance: (3.0 * stage1.inlier_rmse).clamp(floor, (2.0 * src.voxel).max(floor)),
        min_distance: floor,
        degeneracy_ratio: config.degeneracy_ratio,
        freeze_ratio: config.freeze_ratio,
        ..IcpConfig::default()
    };
    let fine_target = IcpTarget {
        index: &fine_index,
        normals: Some(&tgt.fine_normals),
        neighbours: Some(icp::Neighbours {
            list: &tgt.fine_graph,
            stride: GRAPH,
        }),
    };
    Ok(icp::icp(
        &src.fine_source,
        &fine_target,
        &stage1.transform,
        &fine_config,
    ))
}

/// Registers two prepared views (same voxel). The reported seconds cover
/// matching, RANSAC and ICP; preparation times are in each view.
///
/// # Errors
/// Views prepared with different voxels, or a source prepared without the
/// source role (or a target without the target role, when ICP runs).
#[allow(clippy::too_many_lines)]
pub fn register_prepared(
    src: &PreparedView,
    tgt: &PreparedView,
    config: &RegisterConfig,
) -> Result<Registration, RegisterError> {
    let started = Instant::now();
    check_prepared(src, tgt, config)?;
    let voxel_size = src.voxel;
    let mut seconds = StageSeconds::default();
    let mut parameters = UsedParameters {
        resolution: [src.spacing, tgt.spacing],
        voxel: voxel_size,
        coarse_points: [src.coarse.len(), tgt.coarse.len()],
        descriptor_radius: config.descriptor_radius * voxel_size,
        ransac_distance: config.ransac_distance * voxel_size,
        fine_points: 0,
        orientation: [src.orientation, tgt.orientation],
        keypoints: config.initial.is_none().then(|| {
            config
                .keypoints
                .unwrap_or(config.method.default_keypoints())
        }),
    };
    let tgt_index = PointIndex::build(&tgt.coarse).map_err(|e| stage("index")(&e))?;
    // Coarse: a local transform from descriptors, or the initial one.
    let (start, coarse_report) = if let Some(init) = &config.initial {
        (local_from_frame(init, src.origin, tgt.origin), None)
    } else {
        match coarse_stage(src, tgt, &tgt_index, config, &parameters, &mut seconds) {
            Ok((t, report)) => (t, Some(report)),
            Err((reason, report)) => {
                seconds.total = started.elapsed().as_secs_f64();
                return Ok(failed_registration(
                    reason,
                    seconds,
                    parameters,
                    Some(report),
                ));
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
        freeze_ratio: config.freeze_ratio,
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
            return Ok(failed_registration(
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
        parameters.fine_points = src.fine_source.len();
        match fine_icp(src, tgt, &stage1, config)? {
            Ok(mut o) => {
                o.iterations += stage1.iterations;
                o
            }
            Err(e) => {
                seconds.icp = t0.elapsed().as_secs_f64();
                seconds.total = started.elapsed().as_secs_f64();
                return Ok(failed_registration(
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
    let target_from_source = frame_from_local(&outcome.transform, src.origin, tgt.origin);
    // Report weak directions and the information centre in the target's
    // frame.
    let o = tgt.origin;
    let degeneracy = outcome.degeneracy.map(|mut d| {
        for w in &mut d.weak {
            w.axis_point = [0, 1, 2].map(|a| w.axis_point[a] + o[a]);
        }
        d
    });
    let information = outcome
        .normal_matrix
        .map(|(matrix, center, pairs)| Information {
            matrix,
            center: [0, 1, 2].map(|a| center[a] + o[a]),
            pairs,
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
        information,
        seconds,
        parameters,
    })
}
