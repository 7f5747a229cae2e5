//! Where the laser tracker stands: candidate positions on the free floor,
//! each robot station's sweeps checked against the tracker's range and line
//! of sight (ray cast against the part and the robot's base), and the
//! fewest moves along the station order.
//!
//! A tracker follows the scanner's marker only within its 6-DoF range and
//! only while nothing stands between them: the part blocks the far side of
//! a blade, the base blocks rays from low down. For every tracker candidate
//! and every robot station, the planner checks the marker at the start,
//! middle and end of each sweep. Walking the stations in their execution
//! order, it keeps the tracker where it is for as long as it sees the next
//! station, and when it does not, moves it to the candidate that sees the
//! longest run of stations from there: for a fixed station order this
//! makes the fewest moves (each candidate's run from a station is an
//! interval; the greedy choice is the classic optimal interval cover).
//! Every station must also see `min_targets` of the cell's reference
//! targets, and the bundle's covariance, computed on the planned
//! geometry, predicts how well each station will be tied into the world.
//!
//! Not modelled: the arm's links as occluders (the base is), and the
//! marker's angle of acceptance (an all-round marker, as on a T-Scan).
//!
//! ```
//! use mobiscan_algorithms::plan::tracker::ray_meets_box;
//! // A ray along x through a unit box centred at (2, 0, 0.5).
//! assert!(ray_meets_box([0.0, 0.0, 0.5], [4.0, 0.0, 0.5], [1.5, -0.5, 0.0], [2.5, 0.5, 1.0]));
//! assert!(!ray_meets_box([0.0, 0.0, 1.5], [4.0, 0.0, 1.5], [1.5, -0.5, 0.0], [2.5, 0.5, 1.0]));
//! ```

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use mobiscan_shared::mission::TrackerSpec;
use mobiscan_shared::plan::{Station, Sweep, TrackerStation};
use mobiscan_shared::pose::Pose3;

use super::grid::OccupancyGrid;
use crate::bundle::{self, BundleInput, BundleOptions, Observation, Target};
use crate::mesh::MeshQuery;

/// Radius of the tracker's stand on the floor, m.
const TRACKER_STAND_RADIUS_M: f64 = 0.3;

/// The robot as the tracker's line of sight meets it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotBody {
    /// Footprint length and width, m.
    pub footprint: (f64, f64),
    /// Height of the base's top, m.
    pub height: f64,
    /// `marker_from_scanner` (hand-eye).
    pub marker_from_scanner: Isometry3<f64>,
}

/// The tracker layout of a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerLayout {
    /// The tracker stations, in the order the tracker moves.
    pub stations: Vec<TrackerStation>,
    /// Per robot station (plan order), its tracker station.
    pub assignment: Vec<usize>,
    /// Candidate positions considered.
    pub candidates: usize,
}

/// Why no tracker layout exists.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TrackerLayoutError {
    /// No candidate position sees enough reference targets.
    #[error(
        "no tracker position on the free floor sees {need} reference targets within {range} m: add targets (tracker.targets) or lower tracker.min_targets"
    )]
    NoCandidate {
        /// Targets needed.
        need: usize,
        /// The tracker's range.
        range: f64,
    },
    /// The chosen stations share too few targets to be adjusted together.
    #[error(
        "the tracker stations do not form a rigid network ({0}): add reference targets (tracker.targets) that neighbouring tracker positions both see"
    )]
    NotRigid(String),
    /// A robot station is seen from nowhere.
    #[error(
        "no tracker position sees every sweep of station {station} at ({x:.2}, {y:.2}) within {range} m and in line of sight; of {candidates} candidate positions the best, at ({best_x:.1}, {best_y:.1}), follows {seen} of its {markers} marker positions (the others: {blocked_by_part} behind the part, {blocked_by_base} behind the base, {out_of_range} out of range): raise tracker.height or tracker.range, or add targets so more of the floor qualifies"
    )]
    Unseen {
        /// Candidate positions (free floor, enough targets).
        candidates: usize,
        /// Best candidate position.
        best_x: f64,
        /// Best candidate position.
        best_y: f64,
        /// Marker positions it follows.
        seen: usize,
        /// Marker positions of the station.
        markers: usize,
        /// Hidden by the part.
        blocked_by_part: usize,
        /// Hidden by the base.
        blocked_by_base: usize,
        /// Too far or too near.
        out_of_range: usize,
        /// The station (plan order).
        station: usize,
        /// Its position.
        x: f64,
        /// Its position.
        y: f64,
        /// The tracker's range.
        range: f64,
    },
}

/// Whether the segment `a`–`b` meets the axis-aligned box `lo`–`hi`
/// (slab test).
pub fn ray_meets_box(a: [f64; 3], b: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> bool {
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for k in 0..3 {
        let d = b[k] - a[k];
        if d.abs() < 1e-12 {
            if a[k] < lo[k] || a[k] > hi[k] {
                return false;
            }
            continue;
        }
        let (mut near, mut far) = ((lo[k] - a[k]) / d, (hi[k] - a[k]) / d);
        if near > far {
            std::mem::swap(&mut near, &mut far);
        }
        t0 = t0.max(near);
        t1 = t1.min(far);
        if t0 > t1 {
            return false;
        }
    }
    true
}

/// What stands between a tracker and a marker.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sight {
    /// In range and in line of sight.
    Clear,
    /// Too far or too near.
    OutOfRange,
    /// The robot's base is in the way.
    Base,
    /// The part is in the way.
    Part,
}

/// Whether the robot's base at `base_pose` (`[x, y, theta]`), a box over
/// its `footprint` (length, width) from the floor to `height`, stands
/// between `tracker` and `marker`.
pub fn base_hides(
    footprint: (f64, f64),
    height: f64,
    base_pose: [f64; 3],
    tracker: [f64; 3],
    marker: [f64; 3],
) -> bool {
    // In the base's own frame the box is axis-aligned.
    let (sin, cos) = base_pose[2].sin_cos();
    let to_base = |p: [f64; 3]| {
        let (dx, dy) = (p[0] - base_pose[0], p[1] - base_pose[1]);
        [cos * dx + sin * dy, -sin * dx + cos * dy, p[2]]
    };
    let (hl, hw) = (0.5 * footprint.0, 0.5 * footprint.1);
    ray_meets_box(
        to_base(tracker),
        to_base(marker),
        [-hl, -hw, 0.0],
        [hl, hw, height],
    )
}

/// Whether a tracker head at `tracker` follows a marker at `marker`: within
/// range and with neither the part nor the base (at `base_pose`) between.
pub fn sees_marker(
    spec: &TrackerSpec,
    part: &MeshQuery,
    body: &RobotBody,
    base_pose: [f64; 3],
    tracker: [f64; 3],
    marker: [f64; 3],
) -> bool {
    sight(spec, part, body, base_pose, tracker, marker) == Sight::Clear
}

/// As [`sees_marker`], saying what is in the way.
pub fn sight(
    spec: &TrackerSpec,
    part: &MeshQuery,
    body: &RobotBody,
    base_pose: [f64; 3],
    tracker: [f64; 3],
    marker: [f64; 3],
) -> Sight {
    let d = Vector3::from(marker) - Vector3::from(tracker);
    let distance = d.norm();
    if !(spec.min_range..=spec.range).contains(&distance) {
        return Sight::OutOfRange;
    }
    if base_hides(body.footprint, body.height, base_pose, tracker, marker) {
        return Sight::Base;
    }
    // Stop a centimetre short: the marker sits on the scanner, not on the part.
    if part.cast_ray(tracker, d.into(), distance - 0.01).is_some() {
        return Sight::Part;
    }
    Sight::Clear
}

/// Whether a tracker at `tracker` sees the reference target at `target`
/// (the robot parked elsewhere while the tracker measures the targets).
fn sees_target(spec: &TrackerSpec, part: &MeshQuery, tracker: [f64; 3], target: [f64; 3]) -> bool {
    let d = Vector3::from(target) - Vector3::from(tracker);
    let distance = d.norm();
    (spec.min_range..=spec.range).contains(&distance)
        && part.cast_ray(tracker, d.into(), distance - 0.01).is_none()
}

/// Marker positions along a sweep: start, middle, end.
fn sweep_markers(sweep: &Sweep, body: &RobotBody) -> [[f64; 3]; 3] {
    let start = Pose3::from_xyz_rpy(sweep.world_from_scanner_start).to_isometry();
    let end = Pose3::from_xyz_rpy(sweep.world_from_scanner_end).to_isometry();
    let middle = start.lerp_slerp(&end, 0.5);
    let scanner_from_marker = body.marker_from_scanner.inverse();
    [start, middle, end].map(|world_from_scanner| {
        let p = (world_from_scanner * scanner_from_marker)
            .translation
            .vector;
        [p.x, p.y, p.z]
    })
}

/// Candidate tracker positions: a grid over the cell's free floor, away
/// from the part, obstacles, the robot's stations and its paths.
fn candidate_positions(
    spec: &TrackerSpec,
    grid: &OccupancyGrid,
    cell: ([f64; 2], [f64; 2]),
    stations: &[Station],
) -> Vec<[f64; 3]> {
    let ([x0, y0], [x1, y1]) = cell;
    let step = spec.candidate_spacing;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let (nx, ny) = (
        ((x1 - x0) / step).floor() as usize,
        ((y1 - y0) / step).floor() as usize,
    );
    let segments: Vec<([f64; 2], [f64; 2])> = stations
        .iter()
        .flat_map(|st| {
            st.base_path
                .windows(2)
                .map(|w| ([w[0][0], w[0][1]], [w[1][0], w[1][1]]))
                .chain(std::iter::once((
                    [st.pose[0], st.pose[1]],
                    [st.pose[0], st.pose[1]],
                )))
        })
        .collect();
    let mut out = Vec::new();
    for i in 0..=nx {
        for j in 0..=ny {
            #[allow(clippy::cast_precision_loss)]
            let p = [x0 + i as f64 * step, y0 + j as f64 * step];
            // The stand's own footprint clear of walls, obstacles, the part.
            if grid.clearance(p) < TRACKER_STAND_RADIUS_M {
                continue;
            }
            if segments
                .iter()
                .any(|(a, b)| segment_distance(*a, *b, p) < spec.keep_out)
            {
                continue;
            }
            out.push([p[0], p[1], spec.height]);
        }
    }
    out
}

fn segment_distance(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 < 1e-12 {
        0.0
    } else {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    };
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

/// Chooses the tracker stations for `stations` (in execution order).
///
/// # Errors
/// [`TrackerLayoutError`] when no position sees enough targets or some
/// robot station is seen from nowhere.
pub fn plan_tracker(
    spec: &TrackerSpec,
    part: &MeshQuery,
    body: &RobotBody,
    grid: &OccupancyGrid,
    cell: ([f64; 2], [f64; 2]),
    stations: &[Station],
) -> Result<TrackerLayout, TrackerLayoutError> {
    let candidates: Vec<([f64; 3], Vec<usize>)> = candidate_positions(spec, grid, cell, stations)
        .into_par_iter()
        .filter_map(|c| {
            let targets: Vec<usize> = (0..spec.targets.len())
                .filter(|&t| sees_target(spec, part, c, spec.targets[t]))
                .collect();
            (targets.len() >= spec.min_targets).then_some((c, targets))
        })
        .collect();
    if candidates.is_empty() {
        return Err(TrackerLayoutError::NoCandidate {
            need: spec.min_targets,
            range: spec.range,
        });
    }
    let markers: Vec<Vec<[f64; 3]>> = stations
        .iter()
        .map(|st| {
            st.sweeps
                .iter()
                .flat_map(|sw| sweep_markers(sw, body))
                .collect()
        })
        .collect();
    // sees[c][s]: candidate c follows every sweep of station s.
    let sees: Vec<Vec<bool>> = candidates
        .par_iter()
        .map(|(c, _)| {
            stations
                .iter()
                .zip(&markers)
                .map(|(st, ms)| {
                    ms.iter()
                        .all(|m| sees_marker(spec, part, body, st.pose, *c, *m))
                })
                .collect()
        })
        .collect();
    let mut assignment = Vec::with_capacity(stations.len());
    let mut chosen: Vec<usize> = Vec::new();
    let mut s = 0;
    while s < stations.len() {
        let run = |c: usize| sees[c][s..].iter().take_while(|&&v| v).count();
        // Longest run; then more targets; then nearer (smaller errors).
        let best = (0..candidates.len())
            .map(|c| (c, run(c)))
            .filter(|&(_, r)| r > 0)
            .max_by(|a, b| {
                a.1.cmp(&b.1)
                    .then(candidates[a.0].1.len().cmp(&candidates[b.0].1.len()))
                    .then_with(|| {
                        mean_range(&candidates[b.0].0, &markers[s..s + b.1])
                            .total_cmp(&mean_range(&candidates[a.0].0, &markers[s..s + a.1]))
                    })
            });
        let Some((c, length)) = best else {
            return Err(unseen(
                spec,
                part,
                body,
                &candidates,
                &stations[s],
                &markers[s],
                s,
            ));
        };
        let id = chosen.len();
        chosen.push(c);
        assignment.extend(std::iter::repeat_n(id, length));
        s += length;
    }
    let positions: Vec<[f64; 3]> = chosen.iter().map(|&c| candidates[c].0).collect();
    let targets: Vec<Vec<usize>> = chosen.iter().map(|&c| candidates[c].1.clone()).collect();
    let sigmas = predicted_sigmas(spec, &positions, &targets)?;
    Ok(TrackerLayout {
        stations: positions
            .iter()
            .zip(targets)
            .zip(sigmas)
            .enumerate()
            .map(|(id, ((position, targets), (m, rad)))| TrackerStation {
                id,
                position: *position,
                targets,
                predicted_sigma_m: m,
                predicted_sigma_rad: rad,
            })
            .collect(),
        assignment,
        candidates: candidates.len(),
    })
}

/// The error for a station no candidate follows, naming the best candidate
/// and what hides the rest.
fn unseen(
    spec: &TrackerSpec,
    part: &MeshQuery,
    body: &RobotBody,
    candidates: &[([f64; 3], Vec<usize>)],
    station: &Station,
    markers: &[[f64; 3]],
    index: usize,
) -> TrackerLayoutError {
    let tally = |c: [f64; 3]| {
        let mut counts = [0usize; 4];
        for m in markers {
            let k = match sight(spec, part, body, station.pose, c, *m) {
                Sight::Clear => 0,
                Sight::Part => 1,
                Sight::Base => 2,
                Sight::OutOfRange => 3,
            };
            counts[k] += 1;
        }
        (c, counts)
    };
    let (best, counts) = candidates
        .iter()
        .map(|(c, _)| tally(*c))
        // Most followed; among equals, most within range.
        .max_by_key(|(_, counts)| (counts[0], counts[0] + counts[1] + counts[2]))
        .unwrap_or(([f64::NAN; 3], [0; 4]));
    TrackerLayoutError::Unseen {
        station: index,
        x: station.pose[0],
        y: station.pose[1],
        range: spec.range,
        candidates: candidates.len(),
        best_x: best[0],
        best_y: best[1],
        seen: counts[0],
        markers: markers.len(),
        blocked_by_part: counts[1],
        blocked_by_base: counts[2],
        out_of_range: counts[3],
    }
}

fn mean_range(tracker: &[f64; 3], markers: &[Vec<[f64; 3]>]) -> f64 {
    let (mut sum, mut n) = (0.0, 0.0);
    for m in markers.iter().flatten() {
        sum += (Vector3::from(*m) - Vector3::from(*tracker)).norm();
        n += 1.0;
    }
    if n > 0.0 { sum / n } else { f64::INFINITY }
}

/// Each station's predicted 1 σ (m, rad) after the bundle over the planned
/// geometry: the covariance of the adjustment with exact observations (it
/// depends on the geometry and the tracker's uncertainty, not on the noise
/// drawn), relative to the first station, the bundle's gauge.
fn predicted_sigmas(
    spec: &TrackerSpec,
    positions: &[[f64; 3]],
    targets: &[Vec<usize>],
) -> Result<Vec<(f64, f64)>, TrackerLayoutError> {
    // Each station looks along a different heading so the start poses are
    // found from the targets, not assumed.
    let world_from_tracker: Vec<Isometry3<f64>> = positions
        .iter()
        .enumerate()
        .map(|(i, p)| {
            #[allow(clippy::cast_precision_loss)]
            let yaw = 0.7 * i as f64;
            Isometry3::from_parts(
                Translation3::new(p[0], p[1], p[2]),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            )
        })
        .collect();
    let input = BundleInput {
        stations: (0..positions.len()).map(|i| format!("T{i}")).collect(),
        targets: spec
            .targets
            .iter()
            .enumerate()
            .map(|(i, t)| Target {
                name: format!("M{i}"),
                nominal_in_world: *t,
            })
            .collect(),
        observations: targets
            .iter()
            .enumerate()
            .flat_map(|(s, ts)| {
                let tracker_from_world = world_from_tracker[s].inverse();
                ts.iter().map(move |&t| {
                    let p = tracker_from_world * Point3::from(spec.targets[t]);
                    Observation {
                        station: s,
                        target: t,
                        target_in_tracker: [p.x, p.y, p.z],
                    }
                })
            })
            .collect(),
    };
    let options = BundleOptions {
        min_targets_per_station: spec.min_targets.min(4),
        ..BundleOptions::default()
    };
    let solution =
        bundle::solve(&input, &options).map_err(|e| TrackerLayoutError::NotRigid(e.to_string()))?;
    Ok((0..positions.len())
        .map(|s| solution.station_sigmas(s))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::TriangleMesh;
    use mobiscan_shared::plan::Sweep;

    /// An 11.6 m long, 2.5 m tall, 0.2 m thick wall along x at y = 0,
    /// across the whole cell but for 0.2 m at each end.
    fn wall() -> TriangleMesh {
        crate::mesh::shapes::cuboid([-5.8, -0.1, 0.0], [5.8, 0.1, 2.5])
    }

    fn open_cell(part: &TriangleMesh) -> OccupancyGrid {
        let mut grid = OccupancyGrid::new([-6.0, -6.0], [6.0, 6.0], 0.1).unwrap();
        for origin in [[0.0, -3.0], [0.0, 3.0], [-4.5, 0.0], [4.5, 0.0]] {
            // No return within 20 m in any direction: free floor.
            grid.integrate_scan([origin[0], origin[1], 0.0], 0.0, 0.005, 20.0, &[0.0; 1257]);
        }
        for t in 0..part.triangles().len() {
            let [a, b, c] = part.corners(t);
            grid.mark_triangle([a[0], a[1]], [b[0], b[1]], [c[0], c[1]]);
        }
        grid.finish(0.0);
        grid
    }

    /// A robot station at `(x, y, theta)` with one sweep whose scanner
    /// passes through `scanner` (looking along +y or −y at the wall).
    fn station(id: usize, pose: [f64; 3], scanner: [f64; 3]) -> Station {
        let s = [scanner[0], scanner[1], scanner[2], 0.0, 0.0, 0.0];
        let e = [scanner[0] + 0.3, scanner[1], scanner[2], 0.0, 0.0, 0.0];
        Station {
            id,
            pose,
            base_path: vec![pose],
            settle_s: 0.0,
            sweeps: vec![Sweep {
                view: 0,
                approach: Vec::new(),
                joints: vec![[0.0; 6], [0.0; 6]],
                flange_end_in_arm: [0.0; 3],
                world_from_scanner_start: s,
                world_from_scanner_end: e,
                speed_m_s: 0.1,
                coverage: 0.01,
            }],
            tracker_station: None,
        }
    }

    fn spec(range: f64) -> TrackerSpec {
        let mut targets = Vec::new();
        for x in [-5.0, -3.0, -1.0, 1.0, 3.0, 5.0] {
            targets.push([x, -5.5, 1.0]);
            targets.push([x, 5.5, 1.0]);
        }
        // High above the wall: seen from both sides, so the bundle ties
        // the two sides together.
        for (x, z) in [(-4.0, 3.5), (-2.0, 4.0), (0.0, 3.6), (4.0, 3.5)] {
            targets.push([x, 0.0, z]);
        }
        TrackerSpec {
            range,
            min_range: 1.0,
            height: 1.7,
            candidate_spacing: 1.0,
            keep_out: 1.0,
            min_targets: 6,
            relocation_s: 600.0,
            targets,
        }
    }

    fn body() -> RobotBody {
        RobotBody {
            footprint: (1.0, 0.7),
            height: 0.75,
            marker_from_scanner: Isometry3::identity(),
        }
    }

    #[test]
    fn the_part_hides_its_far_side_so_the_tracker_moves_once() {
        let part = wall();
        let query = part.to_query().unwrap();
        let grid = open_cell(&part);
        let stations = [
            station(0, [0.0, -1.5, 1.57], [0.0, -0.6, 1.2]),
            station(1, [1.0, -1.5, 1.57], [1.0, -0.6, 1.2]),
            station(2, [0.0, 1.5, -1.57], [0.0, 0.6, 1.2]),
        ];
        let layout = plan_tracker(
            &spec(8.0),
            &query,
            &body(),
            &grid,
            ([-6.0, -6.0], [6.0, 6.0]),
            &stations,
        )
        .unwrap();
        assert_eq!(layout.stations.len(), 2, "{layout:?}");
        assert_eq!(layout.assignment, vec![0, 0, 1]);
        for (s, &t) in stations.iter().zip(&layout.assignment) {
            let tracker = layout.stations[t].position;
            // Each station's tracker is on its side of the wall.
            assert_eq!(tracker[1].signum(), s.pose[1].signum(), "{tracker:?}");
            for m in sweep_markers(&s.sweeps[0], &body()) {
                assert!(sees_marker(&spec(8.0), &query, &body(), s.pose, tracker, m));
            }
        }
        let t1 = &layout.stations[1];
        assert!(t1.targets.len() >= 6);
        assert!(
            t1.predicted_sigma_m > 0.0 && t1.predicted_sigma_m < 1e-3,
            "{t1:?}"
        );
        assert_eq!(
            layout.stations[0].predicted_sigma_m, 0.0,
            "station 0 is the gauge"
        );
    }

    #[test]
    fn a_station_out_of_every_positions_reach_is_named() {
        let part = wall();
        let query = part.to_query().unwrap();
        let grid = open_cell(&part);
        let stations = [station(0, [0.0, -1.5, 1.57], [0.0, -0.6, 1.2])];
        let mut short = spec(8.0);
        short.min_targets = 3;
        short.range = 1.2;
        let err = plan_tracker(
            &short,
            &query,
            &body(),
            &grid,
            ([-6.0, -6.0], [6.0, 6.0]),
            &stations,
        )
        .unwrap_err();
        assert!(
            matches!(err, TrackerLayoutError::NoCandidate { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("tracker.targets"), "{err}");
    }

    #[test]
    fn the_base_and_the_part_block_the_line_of_sight() {
        let part = wall();
        let query = part.to_query().unwrap();
        let s = spec(8.0);
        let base = [0.0, -2.0, 0.0];
        let seen = |tracker, marker| sight(&s, &query, &body(), base, tracker, marker);
        // Low tracker behind the base, marker low in front of it.
        assert_eq!(seen([0.0, -4.5, 0.3], [0.0, -1.0, 0.4]), Sight::Base);
        // The same marker from above the base: clear.
        assert_eq!(seen([0.0, -4.5, 2.5], [0.0, -1.0, 0.4]), Sight::Clear);
        // From the far side of the wall.
        assert_eq!(seen([0.0, 4.0, 1.7], [0.0, -1.0, 1.0]), Sight::Part);
        assert_eq!(seen([0.0, -9.5, 1.7], [0.0, -1.0, 1.0]), Sight::OutOfRange);
    }
}
