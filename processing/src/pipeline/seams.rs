//! Closing the seams between stations at the end of a mission: the
//! registration step of the data path.
//!
//! Every station's cloud is placed in the world by the tracker. Where two
//! stations overlap, a tracker relocation error or a drift shows as a seam:
//! the two surfaces a little apart. At mission end (serve, and replay of a
//! log) each station's map is registered to its overlapping neighbours by
//! ICP, starting where the tracker put them
//! ([`register_multi`] with [`MultiConfig::in_place`]), one pose graph over
//! all stations weighs every seam by its ICP information matrix and
//! distributes the residual, and each station's map is moved by its
//! correction ([`VoxelMap::moved`]) before the fused map is made again from
//! them ([`VoxelMap::merge`]). The station with the most points is the
//! gauge: it stays where the tracker put it.
//!
//! Two faces: ICP pairs points by distance only, so where two stations
//! see the two faces of a thin edge from opposite sides it would pull
//! those faces together. The voxels keep the direction they were seen
//! from, so before registering, every voxel within [`FACE_REACH_VOXELS`]
//! of a voxel of another station seen from the opposite side (a thin edge
//! seen from both sides) is left out of the registration and of the seam
//! measure ([`same_side_clouds`]); it is still moved with its station.
//!
//! Known limit, why `pipeline.close_seams` is off by default: on a smooth
//! part (the demo blade) ICP's estimate *along* the surface from a partial
//! overlap is biased, and the tracker prior does not hold it: on the
//! single-tracker demo, where there is nothing to correct, one station
//! moved 3.9 mm along the span and the deviation RMS rose from 0.0227 to
//! 0.139 mm.
//!
//! The summary's `seams` object gives, per overlapping pair, how far apart
//! the two surfaces are across the seam, before and after: the RMS and the
//! mean of the distances from one station's points in the overlap to the
//! plane through their nearest neighbours in the other ([`seam_offset`]).
//! That is the offset an inspection sees; a slide *along* a smooth surface
//! changes neither it nor the deviations, and ICP holds such weakly
//! constrained directions at the tracker's value. Also per pair: the
//! pair's own ICP motion (at the centre of its first station), and per
//! station its correction. A station no seam ties to the others keeps its
//! tracker pose and is listed.
//!
//! ```
//! use mobiscan_processing::pipeline::seams::{close_seams, SeamOptions};
//! use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
//! let mut fusion = Pipeline::<OwnedFrame>::try_start(&PipelineParams::default()).unwrap().finish().unwrap();
//! // No stations: nothing to close, and the summary says why.
//! let options = SeamOptions { enabled: true, ..SeamOptions::default() };
//! let report = close_seams(&mut fusion, &options);
//! assert_eq!(report["closed"], false);
//! ```

use std::collections::BTreeMap;

use nalgebra::Isometry3;
use serde_json::{Value, json};

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::geometry::search::PointIndex;
use mobiscan_algorithms::register::multi::{MultiConfig, PosePrior, register_multi};
use nalgebra::{Matrix3, Vector3};

use super::Fusion;
use super::voxel::VoxelMap;

/// How seams are closed.
#[derive(Debug, Clone, PartialEq)]
pub struct SeamOptions {
    /// Close them at all (`pipeline.close_seams`, off by default; see
    /// its documentation).
    pub enabled: bool,
    /// Stations with fewer voxels take no part (and are not moved).
    pub min_station_voxels: usize,
    /// The multi-view registration's parameters (`in_place` is forced
    /// on; `prior` is each station's tracker placement).
    pub multi: MultiConfig,
}

impl Default for SeamOptions {
    /// The tracker's placement of a station as a prior of 0.1 mm and
    /// 0.05 mrad (a relocation the bundle measured to tens of µm, with room
    /// for the bias it could not see); the surfaces' noise is the
    /// simulated scanner's, 0.03 mm.
    fn default() -> Self {
        Self {
            enabled: false,
            min_station_voxels: 2000,
            multi: MultiConfig {
                prior: Some(PosePrior {
                    rotation_rad: 0.05e-3,
                    translation_m: 0.1e-3,
                    surface_sigma_m: 30e-6,
                }),
                ..MultiConfig::default()
            },
        }
    }
}

/// How far apart two clouds' surfaces are where they overlap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeamOffset {
    /// Points of the first cloud in the overlap (sampled).
    pub points: usize,
    /// RMS of their distances to the second cloud's local planes, m.
    pub rms_m: f64,
    /// Mean of the signed distances, m (a gap or step across the seam).
    pub mean_m: f64,
}

/// Neighbours that make a local plane.
const PLANE_NEIGHBOURS: usize = 8;
/// Points of the first cloud sampled at most.
const SEAM_SAMPLES: usize = 20_000;

/// The offset across the seam between `a` and `b` (world): every point of
/// `a` (up to [`SEAM_SAMPLES`], evenly) whose nearest point of `b` is
/// within `reach_m`, measured to the plane through its
/// [`PLANE_NEIGHBOURS`] nearest points of `b`. `None` without overlap.
pub fn seam_offset(a: &PointCloud, b: &PointCloud, reach_m: f64) -> Option<SeamOffset> {
    // Both in b's local frame, in f32 near the origin.
    let o = b.origin();
    let local = |c: &PointCloud, i: usize| {
        let p = c.point_in_frame(i);
        #[allow(clippy::cast_possible_truncation)]
        [
            (p[0] - o[0]) as f32,
            (p[1] - o[1]) as f32,
            (p[2] - o[2]) as f32,
        ]
    };
    let b_points: Vec<[f32; 3]> = (0..b.len()).map(|i| local(b, i)).collect();
    let index = PointIndex::build(&b_points).ok()?;
    let stride = a.len().div_ceil(SEAM_SAMPLES).max(1);
    let mut near = Vec::with_capacity(PLANE_NEIGHBOURS);
    let (mut n, mut sum, mut sum_sq) = (0usize, 0.0f64, 0.0f64);
    for i in (0..a.len()).step_by(stride) {
        let q = local(a, i);
        let Some((_, d2)) = index.nearest(&q) else {
            continue;
        };
        if f64::from(d2).sqrt() > reach_m {
            continue;
        }
        index.k_nearest(&q, PLANE_NEIGHBOURS, &mut near);
        if near.len() < 3 {
            continue;
        }
        let pts: Vec<Vector3<f64>> = near
            .iter()
            .map(|&k| Vector3::from(b_points[k as usize].map(f64::from)))
            .collect();
        let centre = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
        let cov = pts
            .iter()
            .map(|p| (p - centre) * (p - centre).transpose())
            .sum::<Matrix3<f64>>();
        let eig = cov.symmetric_eigen();
        let k = eig.eigenvalues.imin();
        let mut normal = eig.eigenvectors.column(k).into_owned();
        // One side for every plane, so the mean is a step, not noise.
        if normal.z < 0.0 {
            normal = -normal;
        }
        let d = (Vector3::from(q.map(f64::from)) - centre).dot(&normal);
        n += 1;
        sum += d;
        sum_sq += d * d;
    }
    (n > 0).then(|| SeamOffset {
        points: n,
        rms_m: (sum_sq / n as f64).sqrt(),
        mean_m: sum / n as f64,
    })
}

/// Voxels this close (in voxel edges) to a voxel of another station seen
/// from the opposite side take no part in the registration.
pub const FACE_REACH_VOXELS: f64 = 3.0;

/// Each station's voxel centroids without those near a voxel of another
/// station that faces the other way (`view · view < 0`): what is left are
/// surfaces only seen from one side, which ICP may pair.
pub fn same_side_clouds(maps: &[&VoxelMap], voxel_m: f64) -> Vec<PointCloud> {
    let clouds: Vec<PointCloud> = maps.iter().map(|m| m.centroids()).collect();
    let views: Vec<Vec<[f32; 3]>> = maps.iter().map(|m| m.view_directions()).collect();
    // Every station's voxels in one index, in a common local frame.
    let origin = clouds.first().map_or([0.0; 3], PointCloud::origin);
    let mut all: Vec<[f32; 3]> = Vec::new();
    let mut owner: Vec<(usize, usize)> = Vec::new();
    for (s, c) in clouds.iter().enumerate() {
        for i in 0..c.len() {
            let p = c.point_in_frame(i);
            #[allow(clippy::cast_possible_truncation)]
            all.push([0, 1, 2].map(|a| (p[a] - origin[a]) as f32));
            owner.push((s, i));
        }
    }
    let Ok(index) = PointIndex::build(&all) else {
        return clouds;
    };
    #[allow(clippy::cast_possible_truncation)]
    let reach = (FACE_REACH_VOXELS * voxel_m) as f32;
    let mut keep: Vec<Vec<bool>> = clouds.iter().map(|c| vec![true; c.len()]).collect();
    let mut near = Vec::new();
    for (k, q) in all.iter().enumerate() {
        let (s, i) = owner[k];
        let v = views[s][i];
        if v == [0.0; 3] {
            continue;
        }
        index.within(q, reach, &mut near);
        let opposed = near.iter().any(|&j| {
            let (t, m) = owner[j as usize];
            let w = views[t][m];
            t != s && v[0] * w[0] + v[1] * w[1] + v[2] * w[2] < 0.0
        });
        if opposed {
            keep[s][i] = false;
        }
    }
    clouds
        .iter()
        .zip(&keep)
        .map(|(c, keep)| {
            let o = c.origin();
            let mut out = PointCloud::with_origin(o);
            for (i, k) in keep.iter().enumerate() {
                if *k {
                    let p = c.point_in_frame(i);
                    #[allow(clippy::cast_possible_truncation)]
                    out.push_local([0, 1, 2].map(|a| (p[a] - o[a]) as f32));
                }
            }
            out
        })
        .collect()
}

fn pose_json(t: &Isometry3<f64>) -> Value {
    let v = t.translation.vector;
    json!({
        "translation_mm": [v.x * 1e3, v.y * 1e3, v.z * 1e3],
        "rotation_mrad": t.rotation.angle() * 1e3,
    })
}

/// Closes the seams of `fusion` in place (its stations and its fused map
/// are replaced by the corrected ones) and returns the summary's `seams`
/// object. Never fails the mission: when the seams cannot be closed the
/// maps stay as fused and the object says why.
pub fn close_seams(fusion: &mut Fusion, options: &SeamOptions) -> Value {
    let not_closed = |reason: String| json!({ "closed": false, "reason": reason });
    if !options.enabled {
        return not_closed("pipeline.close_seams is off".into());
    }
    let ids: Vec<u32> = fusion
        .stations
        .iter()
        .filter(|(_, m)| m.len() >= options.min_station_voxels)
        .map(|(id, _)| *id)
        .collect();
    if ids.len() < 2 {
        return not_closed(format!(
            "{} station(s) with at least {} voxels: no seam to close",
            ids.len(),
            options.min_station_voxels
        ));
    }
    let in_stations: u64 = fusion.stations.values().map(VoxelMap::points).sum();
    if in_stations != fusion.map.points() {
        return not_closed(format!(
            "{} of {} fused points belong to no station: the fused map cannot be made again from the stations",
            fusion.map.points() - in_stations,
            fusion.map.points()
        ));
    }
    let voxel_m = fusion.map.voxel_m();
    let maps: Vec<&VoxelMap> = ids.iter().map(|id| &fusion.stations[id]).collect();
    let views = same_side_clouds(&maps, voxel_m);
    let left_out: usize = maps
        .iter()
        .zip(&views)
        .map(|(m, v)| m.len() - v.len())
        .sum();
    let reference = (0..ids.len())
        .max_by_key(|&k| (views[k].len(), std::cmp::Reverse(k)))
        .unwrap_or(0);
    let config = MultiConfig {
        in_place: true,
        reference,
        ..options.multi.clone()
    };
    let result = match register_multi(&views, &config) {
        Ok(r) => r,
        Err(e) => return not_closed(format!("registration: {e}")),
    };
    let mut corrected: BTreeMap<u32, VoxelMap> = BTreeMap::new();
    let mut corrections = Vec::new();
    let mut untied = Vec::new();
    for (k, id) in ids.iter().enumerate() {
        match result.world_from_view[k] {
            Some(t) => {
                corrections.push(json!({ "station": id, "correction": pose_json(&t) }));
                corrected.insert(*id, fusion.stations[id].moved(&t));
            }
            None => untied.push(*id),
        }
    }
    let after_maps: Vec<&VoxelMap> = ids
        .iter()
        .map(|id| corrected.get(id).unwrap_or(&fusion.stations[id]))
        .collect();
    let after_views = same_side_clouds(&after_maps, voxel_m);
    // Across a seam, twice the voxel: the two surfaces' centroids are
    // within a voxel of each other where they overlap.
    let reach = 2.0 * voxel_m;
    let offset_json = |o: Option<SeamOffset>| {
        o.map(|o| json!({ "rms_mm": o.rms_m * 1e3, "mean_mm": o.mean_m * 1e3, "points": o.points }))
    };
    let seams: Vec<Value> = result
        .edges
        .iter()
        .filter(|e| e.used)
        .map(|e| {
            let before = seam_offset(&views[e.source], &views[e.target], reach);
            let after = seam_offset(&after_views[e.source], &after_views[e.target], reach);
            json!({
                "stations": [ids[e.source], ids[e.target]],
                "overlap": e.fitness,
                "before": offset_json(before),
                "after": offset_json(after),
                "icp_motion_mm": e.measured_displacement * 1e3,
                "icp_motion_mrad": e.measured_deg.to_radians() * 1e3,
                "graph_residual_mm": e.residual_displacement * 1e3,
            })
        })
        .collect();
    let worst = |key: &str| {
        seams
            .iter()
            .filter_map(|s| s[key]["rms_mm"].as_f64())
            .fold(0.0f64, f64::max)
    };
    let (worst_before, worst_after) = (worst("before"), worst("after"));
    // The fused map again, from the stations as corrected (those left
    // untied as they were).
    let mut map = VoxelMap::new(fusion.map.voxel_m());
    for (id, m) in &fusion.stations {
        map.merge(corrected.get(id).unwrap_or(m));
    }
    for (id, m) in corrected {
        fusion.stations.insert(id, m);
    }
    fusion.map = map;
    json!({
        "closed": true,
        "reference_station": ids[reference],
        "stations": ids.len(),
        "two_sided_voxels_left_out": left_out,
        "seams": seams,
        "worst_rms_before_mm": worst_before,
        "worst_rms_after_mm": worst_after,
        "corrections": corrections,
        "untied_stations": untied,
        "seconds": result.seconds.total,
    })
}
