//! A simulated cell for the bundle: reference targets on the walls, floor
//! and stands of a long cell, tracker stations along the part, each seeing
//! the targets within its range with the tracker's noise; the nominals off
//! the truth by a few mm, and optionally a target that moves between two
//! stations.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::{BundleError, BundleInput, Observation, Target, TrackerUncertainty};

/// A target that is knocked between two stations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovedTarget {
    /// Which target.
    pub target: usize,
    /// It moves after this station measured it (stations after see it moved).
    pub after_station: usize,
    /// By how much, world, m.
    pub offset_m: [f64; 3],
}

/// The simulated cell.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    /// Random seed.
    pub seed: u64,
    /// Cell length along the part (x), m.
    pub cell_length_m: f64,
    /// Cell width (y), m.
    pub cell_width_m: f64,
    /// Tracker stations, spread along the part on one side.
    pub stations: usize,
    /// Reference targets, along both long walls at two heights.
    pub targets: usize,
    /// The tracker's range, m: targets further are not measured.
    pub range_m: f64,
    /// The tracker's uncertainty (the noise applied, 1 σ).
    pub uncertainty: TrackerUncertainty,
    /// How far each nominal is off the truth (1 σ per axis), m.
    pub nominal_error_m: f64,
    /// A target moved between stations.
    pub moved_target: Option<MovedTarget>,
}

impl Default for SimOptions {
    /// A cell for a 20 m blade: 26 m × 8 m, 5 tracker stations along the
    /// part, 48 targets (one every 1.1 m on each long wall), a tracker of
    /// 15 m range.
    fn default() -> Self {
        Self {
            seed: 1,
            cell_length_m: 26.0,
            cell_width_m: 8.0,
            stations: 5,
            targets: 48,
            range_m: 15.0,
            uncertainty: TrackerUncertainty::default(),
            nominal_error_m: 2e-3,
            moved_target: None,
        }
    }
}

/// A simulated bundle and its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleData {
    /// What the bundle is given.
    pub input: BundleInput,
    /// Where each station really is.
    pub truth_world_from_tracker: Vec<Isometry3<f64>>,
    /// Where each target really is (before any move).
    pub truth_target_in_world: Vec<[f64; 3]>,
}

/// The reference targets: on both long walls, alternating between 0.5 m
/// and 2.5 m high, evenly along the cell.
fn target_positions(o: &SimOptions) -> Vec<Vector3<f64>> {
    let per_wall = o.targets.div_ceil(2).max(1);
    (0..o.targets)
        .map(|i| {
            let wall = i % 2;
            let k = i / 2;
            let x = (k as f64 + 0.5) / per_wall as f64 * o.cell_length_m;
            let y = if wall == 0 { 0.0 } else { o.cell_width_m };
            let z = if k % 2 == 0 { 0.5 } else { 2.5 };
            Vector3::new(x, y, z)
        })
        .collect()
}

/// The stations: along the cell, 2 m in from the first wall, on a stand
/// 1.6 m high, each turned a little.
fn station_poses(o: &SimOptions, rng: &mut ChaCha8Rng) -> Vec<Isometry3<f64>> {
    (0..o.stations)
        .map(|s| {
            let x = (s as f64 + 0.5) / o.stations as f64 * o.cell_length_m;
            let position = Vector3::new(
                x + rng.random_range(-0.5..0.5),
                2.0 + rng.random_range(-0.3..0.3),
                1.6 + rng.random_range(-0.1..0.1),
            );
            let rotation = UnitQuaternion::from_euler_angles(
                rng.random_range(-0.01..0.01),
                rng.random_range(-0.01..0.01),
                rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            );
            Isometry3::from_parts(Translation3::from(position), rotation)
        })
        .collect()
}

/// Noise of one measurement at `target_in_tracker`: along and across the
/// line of sight.
fn noise(
    u: &TrackerUncertainty,
    target_in_tracker: &Vector3<f64>,
    rng: &mut ChaCha8Rng,
) -> Vector3<f64> {
    let d = target_in_tracker.norm();
    let (along, across) = u.sigmas(d);
    let los = target_in_tracker / d;
    let helper = if los.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let a = los.cross(&helper).normalize();
    let b = los.cross(&a);
    let g = |rng: &mut ChaCha8Rng| rng.sample::<f64, _>(StandardNormal);
    los * (along * g(rng)) + a * (across * g(rng)) + b * (across * g(rng))
}

/// Simulates a cell.
///
/// # Errors
/// [`BundleError::Empty`] when the options leave nothing to measure.
pub fn simulate(o: &SimOptions) -> Result<BundleData, BundleError> {
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let truth_targets = target_positions(o);
    let truth_stations = station_poses(o, &mut rng);
    let mut observations = Vec::new();
    for (s, world_from_tracker) in truth_stations.iter().enumerate() {
        for (t, target) in truth_targets.iter().enumerate() {
            let mut target_in_world = *target;
            if let Some(m) = o
                .moved_target
                .filter(|m| m.target == t && s > m.after_station)
            {
                target_in_world += Vector3::from(m.offset_m);
            }
            let target_in_tracker = world_from_tracker.inverse() * Point3::from(target_in_world);
            if target_in_tracker.coords.norm() > o.range_m {
                continue;
            }
            let measured = target_in_tracker.coords
                + noise(&o.uncertainty, &target_in_tracker.coords, &mut rng);
            observations.push(Observation {
                station: s,
                target: t,
                target_in_tracker: measured.into(),
            });
        }
    }
    if observations.is_empty() {
        return Err(BundleError::Empty {
            stations: o.stations,
            observations: 0,
        });
    }
    let targets = truth_targets
        .iter()
        .enumerate()
        .map(|(t, p)| {
            let mut e = || o.nominal_error_m * rng.sample::<f64, _>(StandardNormal);
            Target {
                name: format!("T{t:02}"),
                nominal_in_world: [p.x + e(), p.y + e(), p.z + e()],
            }
        })
        .collect();
    Ok(BundleData {
        input: BundleInput {
            stations: (0..o.stations).map(|s| format!("S{s}")).collect(),
            targets,
            observations,
        },
        truth_world_from_tracker: truth_stations,
        truth_target_in_world: truth_targets.iter().map(|p| (*p).into()).collect(),
    })
}
