//! The coarse stage of pairwise registration: key points and their
//! descriptors for each view ([`describe`]), then matching and RANSAC
//! between two views ([`coarse_stage`]).

use super::*;

/// A view's key points (ISS, or every coarse point) and their descriptors
/// (FPFH, RMFD, or the paper's RMFD): how many key points, the ones with a
/// valid descriptor, and the descriptors. Times go into `seconds`.
pub(super) fn describe(
    coarse: &[[f32; 3]],
    coarse_normals: &[[f32; 3]],
    voxel_size: f64,
    config: &RegisterConfig,
    seconds: &mut ViewSeconds,
) -> Result<(usize, Vec<u32>, Features), RegisterError> {
    let t0 = Instant::now();
    let kind = config
        .keypoints
        .unwrap_or(config.method.default_keypoints());
    let keys: Vec<u32> = match kind {
        Keypoints::All => {
            #[allow(clippy::cast_possible_truncation)]
            let all = (0..coarse.len() as u32).collect();
            all
        }
        Keypoints::Iss => iss::keypoints(coarse, &IssConfig::for_resolution(voxel_size))
            .map_err(|e| stage("ISS key points")(&e))?,
    };
    seconds.keypoints = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let radius = config.descriptor_radius * voxel_size;
    let grid = Grid::build(coarse, radius).map_err(|e| stage("descriptors")(&e))?;
    let input = DescriptorInput {
        grid: &grid,
        normals: coarse_normals,
        radius,
    };
    let (points, features) = match config.method {
        Method::Fpfh => {
            let (p, d) = valid(&keys, descriptor::fpfh(&input, &keys, 100));
            (p, Features::Fpfh(d))
        }
        Method::Rmfd => {
            let (p, d) = valid(&keys, descriptor::rmfd(&input, &keys));
            (p, Features::Rmfd(d))
        }
        Method::RmfdPaper => {
            let (p, d) = valid(&keys, descriptor::rmfd_paper(&input, &keys));
            (p, Features::Rmfd(d))
        }
    };
    seconds.descriptors = t0.elapsed().as_secs_f64();
    Ok((keys.len(), points, features))
}

/// Matching, then RANSAC. Errors carry the reason and the report so far.
pub(super) fn coarse_stage(
    src: &PreparedView,
    tgt: &PreparedView,
    tgt_index: &PointIndex<'_>,
    config: &RegisterConfig,
    parameters: &UsedParameters,
    seconds: &mut StageSeconds,
) -> Result<(Rigid, CoarseReport), (String, CoarseReport)> {
    let mut report = CoarseReport {
        keypoints: [src.keypoints, tgt.keypoints],
        descriptors: [src.feature_points.len(), tgt.feature_points.len()],
        ..CoarseReport::default()
    };
    let match_config = MatchConfig {
        ratio: config.ratio,
        ..MatchConfig::default()
    };
    let t0 = Instant::now();
    let matches = match (&src.features, &tgt.features) {
        (Features::Fpfh(a), Features::Fpfh(b)) => matching::match_descriptors(a, b, &match_config),
        (Features::Rmfd(a), Features::Rmfd(b)) => {
            if config.method == Method::Rmfd {
                // The repaired descriptor's dimensions have different
                // natural ranges: scale them alike for both clouds.
                let (mut a, mut b) = (a.clone(), b.clone());
                matching::normalise_pooled(&mut a, &mut b);
                matching::match_descriptors(&a, &b, &match_config)
            } else {
                matching::match_descriptors(a, b, &match_config)
            }
        }
        _ => {
            return Err((
                "coarse registration: the views were prepared without descriptors or with different methods".into(),
                report,
            ));
        }
    };
    seconds.matching = t0.elapsed().as_secs_f64();
    let pairs: Vec<(u32, u32)> = matches
        .iter()
        .map(|m| {
            (
                src.feature_points[m.source as usize],
                tgt.feature_points[m.target as usize],
            )
        })
        .collect();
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
                let q = crate::geometry::to_f32(crate::register::transform::apply(t, to_f64(**p)));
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
