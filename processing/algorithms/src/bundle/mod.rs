//! Tracker stations tied into one world frame: the bundle.
//!
//! One laser tracker position cannot see a part of tens of metres, so the
//! tracker is moved (or several are used). At every tracker station it
//! measures fixed reference targets of the cell (monuments), whose nominal
//! positions are known only roughly (a few mm). One weighted least-squares
//! adjustment over every station and every target gives each station's
//! `world_from_tracker` with its covariance and every target's position:
//!
//! - **Unknowns**: each station's pose (6 DoF, a right perturbation
//!   `world_from_tracker · Exp([ω; v])`) and each target's position
//!   (3 DoF). Station 0 is held where it starts: it is the network's
//!   gauge, so the covariances are relative to station 0.
//! - **Observations**: `target_in_tracker` per (station, target), weighted
//!   by the tracker's own uncertainty ([`TrackerUncertainty`]): along the
//!   line of sight (the distance meter) and across it (the angle
//!   encoders), each `a + b · distance`.
//! - **Solution**: Gauss–Newton on the normal equations, solved by
//!   Cholesky with `faer`; covariances from their inverse.
//! - **Outliers**: a target that moved between stations (knocked, or on a
//!   floor that settled) cannot agree with every station at once. After
//!   each solution the observation with the largest normalised residual is
//!   tested against [`BundleOptions::outlier_sigma`]; when it fails, its
//!   target is left out and the network solved again. Left-out targets are
//!   reported.
//! - **Datum**: the adjusted network is put into the world by the rigid
//!   best fit of its targets onto their nominal positions; the residual of
//!   that fit is reported (it measures the nominals, not the tracker).
//!
//! ```
//! use mobiscan_algorithms::bundle::{solve, simulate, truth_aligned_errors, BundleOptions, SimOptions};
//! let data = simulate(&SimOptions::default())?;
//! let solution = solve(&data.input, &BundleOptions::default())?;
//! // Every station against the simulator's truth (the network put onto
//! // the true targets: the datum is only as good as the nominals).
//! for error in truth_aligned_errors(&data, &solution) {
//!     assert!(error.translation.vector.norm() < 20e-6);
//!     assert!(error.rotation.angle() < 10e-6);
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod io;
mod sim;

pub use io::{ReadBundleError, read_input, write_input, write_solution_json};
pub use sim::{BundleData, MovedTarget, SimOptions, simulate};

use faer::Mat;
use faer::linalg::solvers::{DenseSolveCore, Solve};
use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3};

use crate::register::kabsch::kabsch;

/// The tracker's measurement uncertainty (1 σ), each component `a + b · d`
/// at distance `d`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerUncertainty {
    /// Along the line of sight, m.
    pub radial_m: f64,
    /// Along the line of sight, growth per metre of distance.
    pub radial_per_m: f64,
    /// Across the line of sight, m.
    pub transverse_m: f64,
    /// Across the line of sight, growth per metre of distance.
    pub transverse_per_m: f64,
}

impl Default for TrackerUncertainty {
    /// A laser tracker's data sheet gives maximum permissible errors at
    /// k = 2: ±15 µm + 6 µm/m in position (angle-limited, across the beam)
    /// and ±10 µm + 0.5 µm/m for the absolute distance meter (along it).
    /// One σ is half of each.
    fn default() -> Self {
        Self {
            radial_m: 5e-6,
            radial_per_m: 0.25e-6,
            transverse_m: 7.5e-6,
            transverse_per_m: 3e-6,
        }
    }
}

impl TrackerUncertainty {
    /// `(σ along, σ across)` at `distance_m`.
    pub fn sigmas(&self, distance_m: f64) -> (f64, f64) {
        (
            self.radial_m + self.radial_per_m * distance_m,
            self.transverse_m + self.transverse_per_m * distance_m,
        )
    }

    /// The whitening matrix `Σ^-½` of a measurement at `target_in_tracker`.
    fn whitening(&self, target_in_tracker: &Vector3<f64>) -> Matrix3<f64> {
        let d = target_in_tracker.norm();
        let (along, across) = self.sigmas(d);
        let u = target_in_tracker / d.max(1e-9);
        let uu = u * u.transpose();
        uu / along + (Matrix3::identity() - uu) / across
    }

    /// The covariance `Σ` of a measurement at `target_in_tracker`.
    pub fn covariance(&self, target_in_tracker: &Vector3<f64>) -> Matrix3<f64> {
        let d = target_in_tracker.norm();
        let (along, across) = self.sigmas(d);
        let u = target_in_tracker / d.max(1e-9);
        let uu = u * u.transpose();
        uu * along * along + (Matrix3::identity() - uu) * across * across
    }
}

/// One measurement: a target as a tracker station saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Index into [`BundleInput::stations`].
    pub station: usize,
    /// Index into [`BundleInput::targets`].
    pub target: usize,
    /// The target in the tracker's frame, m.
    pub target_in_tracker: [f64; 3],
}

/// A reference target of the cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// Its name (as the tracker software labels it).
    pub name: String,
    /// Where the cell's drawing puts it (world, m): known roughly.
    pub nominal_in_world: [f64; 3],
}

/// What the bundle is given.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BundleInput {
    /// Tracker station names, in order (station 0 is the gauge).
    pub stations: Vec<String>,
    /// The reference targets.
    pub targets: Vec<Target>,
    /// Every measurement.
    pub observations: Vec<Observation>,
}

/// How the bundle is solved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BundleOptions {
    /// The tracker's uncertainty model.
    pub uncertainty: TrackerUncertainty,
    /// An observation whose normalised residual (`|Σ^-½ r|`, in σ) is above
    /// this leaves its target out. 5 σ: a 3-DoF residual that large comes
    /// by chance about once in 30 000 observations.
    pub outlier_sigma: f64,
    /// Fewest targets a station must keep (at least 3 fix a pose; more
    /// let a moved one be found).
    pub min_targets_per_station: usize,
    /// Gauss–Newton iterations at most, per solution.
    pub max_iterations: usize,
    /// Converged when no station moves more than this (m, or rad × 1 m).
    pub tolerance: f64,
}

impl Default for BundleOptions {
    fn default() -> Self {
        Self {
            uncertainty: TrackerUncertainty::default(),
            outlier_sigma: 5.0,
            min_targets_per_station: 4,
            max_iterations: 30,
            tolerance: 1e-10,
        }
    }
}

/// The bundle cannot be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BundleError {
    /// No stations, or no observations.
    #[error("nothing to adjust: {stations} stations, {observations} observations")]
    Empty {
        /// Stations given.
        stations: usize,
        /// Observations given.
        observations: usize,
    },
    /// An observation names a station or target that does not exist.
    #[error(
        "observation {index} refers to station {station} / target {target}, which do not exist"
    )]
    BadIndex {
        /// Its place in the input.
        index: usize,
        /// Its station index.
        station: usize,
        /// Its target index.
        target: usize,
    },
    /// A coordinate is not finite.
    #[error("observation {0} has a coordinate that is not finite")]
    NonFinite(usize),
    /// A station sees too few usable targets.
    #[error(
        "tracker station `{station}` sees {seen} usable reference targets, needs at least {need}"
    )]
    TooFewTargets {
        /// Station name.
        station: String,
        /// Targets it still has.
        seen: usize,
        /// The minimum.
        need: usize,
    },
    /// The normal equations are singular: a station is tied to the rest by
    /// too few shared targets (or they are collinear).
    #[error(
        "the network is not rigid: some tracker station shares too few targets with the others ({0})"
    )]
    Singular(String),
    /// The start pose of a station could not be found from the nominals.
    #[error("tracker station `{station}`: no start pose from the nominal targets: {cause}")]
    NoStart {
        /// Station name.
        station: String,
        /// Why.
        cause: String,
    },
}

/// One observation after the adjustment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Residual {
    /// Station index.
    pub station: usize,
    /// Target index.
    pub target: usize,
    /// Measured minus adjusted, in the tracker frame, m.
    pub residual_m: [f64; 3],
    /// `|Σ^-½ r|`: the residual in units of the tracker's σ.
    pub normalized: f64,
    /// Whether it was used (its target was not left out).
    pub used: bool,
}

/// The adjusted network.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleSolution {
    /// Each station's pose in the world.
    pub world_from_tracker: Vec<Isometry3<f64>>,
    /// Each station's covariance relative to station 0 (a priori: σ₀ = 1),
    /// in its tangent `[ω (rad); v (m)]` on the right of
    /// `world_from_tracker`; zero for station 0.
    pub station_covariance: Vec<Matrix6<f64>>,
    /// Each target in the world (`None`: left out or never seen).
    pub target_in_world: Vec<Option<[f64; 3]>>,
    /// Each target's covariance (m², network frame), zero when left out.
    pub target_covariance: Vec<Matrix3<f64>>,
    /// Targets left out (moved between stations), by index.
    pub rejected_targets: Vec<usize>,
    /// Every observation's residual.
    pub residuals: Vec<Residual>,
    /// A posteriori standard deviation of unit weight (≈ 1 when the model
    /// and the uncertainty fit the data).
    pub sigma0: f64,
    /// Redundancy: observations × 3 − unknowns.
    pub redundancy: usize,
    /// RMS of the targets' distances to their nominals after the datum fit, m.
    pub datum_rms_m: f64,
    /// Gauss–Newton iterations of the last solution.
    pub iterations: usize,
}

impl BundleSolution {
    /// A station's 1 σ position and rotation uncertainty relative to
    /// station 0: `(m, rad)`, the square roots of the largest eigenvalues of
    /// the translation and rotation blocks.
    pub fn station_sigmas(&self, station: usize) -> (f64, f64) {
        let Some(c) = self.station_covariance.get(station) else {
            return (f64::NAN, f64::NAN);
        };
        let largest = |m: Matrix3<f64>| m.symmetric_eigenvalues().max().max(0.0).sqrt();
        (
            largest(c.fixed_view::<3, 3>(3, 3).into_owned()),
            largest(c.fixed_view::<3, 3>(0, 0).into_owned()),
        )
    }
}

/// Adjusts the network.
///
/// # Errors
/// [`BundleError`]: bad input, a station with too few targets (also after
/// leaving out moved ones), or a network that is not rigid.
pub fn solve(input: &BundleInput, options: &BundleOptions) -> Result<BundleSolution, BundleError> {
    check_input(input)?;
    let mut rejected = vec![false; input.targets.len()];
    let mut poses = start_poses(input, &rejected, options)?;
    let mut targets: Vec<Vector3<f64>> = input
        .targets
        .iter()
        .map(|t| Vector3::from(t.nominal_in_world))
        .collect();
    // Left-out targets at most: a third of them (beyond that the data, not
    // a few targets, is wrong).
    let most_rejected = input.targets.len() / 3;
    loop {
        let adjusted = adjust(input, &rejected, &mut poses, &mut targets, options)?;
        let residuals = residuals(input, &rejected, &poses, &targets, options);
        let worst = residuals
            .iter()
            .filter(|r| r.used)
            .max_by(|a, b| a.normalized.total_cmp(&b.normalized))
            .copied();
        let count = rejected.iter().filter(|&&r| r).count();
        match worst {
            Some(w) if w.normalized > options.outlier_sigma && count < most_rejected => {
                tracing::debug!(
                    "bundle: target `{}` leaves ({:.1} σ at station `{}`)",
                    input.targets[w.target].name,
                    w.normalized,
                    input.stations[w.station]
                );
                rejected[w.target] = true;
                check_coverage(input, &rejected, options)?;
            }
            _ => {
                return Ok(finish(
                    input, &rejected, &poses, &targets, &adjusted, residuals,
                ));
            }
        }
    }
}

fn check_input(input: &BundleInput) -> Result<(), BundleError> {
    if input.stations.is_empty() || input.observations.is_empty() {
        return Err(BundleError::Empty {
            stations: input.stations.len(),
            observations: input.observations.len(),
        });
    }
    for (i, o) in input.observations.iter().enumerate() {
        if o.station >= input.stations.len() || o.target >= input.targets.len() {
            return Err(BundleError::BadIndex {
                index: i,
                station: o.station,
                target: o.target,
            });
        }
        if !o.target_in_tracker.iter().all(|v| v.is_finite()) {
            return Err(BundleError::NonFinite(i));
        }
    }
    Ok(())
}

/// Every station keeps at least the minimum of targets.
fn check_coverage(
    input: &BundleInput,
    rejected: &[bool],
    options: &BundleOptions,
) -> Result<(), BundleError> {
    let need = options.min_targets_per_station.max(3);
    for (s, name) in input.stations.iter().enumerate() {
        let mut seen: Vec<usize> = input
            .observations
            .iter()
            .filter(|o| o.station == s && !rejected[o.target])
            .map(|o| o.target)
            .collect();
        seen.sort_unstable();
        seen.dedup();
        if seen.len() < need {
            return Err(BundleError::TooFewTargets {
                station: name.clone(),
                seen: seen.len(),
                need,
            });
        }
    }
    Ok(())
}

/// Each station's start: the rigid fit of what it saw onto the nominals.
fn start_poses(
    input: &BundleInput,
    rejected: &[bool],
    options: &BundleOptions,
) -> Result<Vec<Isometry3<f64>>, BundleError> {
    check_coverage(input, rejected, options)?;
    input
        .stations
        .iter()
        .enumerate()
        .map(|(s, name)| {
            let (seen, nominal): (Vec<[f64; 3]>, Vec<[f64; 3]>) = input
                .observations
                .iter()
                .filter(|o| o.station == s && !rejected[o.target])
                .map(|o| {
                    (
                        o.target_in_tracker,
                        input.targets[o.target].nominal_in_world,
                    )
                })
                .unzip();
            kabsch(&seen, &nominal).map_err(|e| BundleError::NoStart {
                station: name.clone(),
                cause: e.to_string(),
            })
        })
        .collect()
}

/// The unknowns' layout: stations 1.. (6 each), then used targets (3 each).
struct Layout {
    target_column: Vec<Option<usize>>,
    unknowns: usize,
}

impl Layout {
    fn new(input: &BundleInput, rejected: &[bool]) -> Self {
        let mut used = vec![false; input.targets.len()];
        for o in &input.observations {
            if !rejected[o.target] {
                used[o.target] = true;
            }
        }
        let mut next = 6 * (input.stations.len() - 1);
        let target_column = used
            .iter()
            .map(|&u| {
                u.then(|| {
                    let c = next;
                    next += 3;
                    c
                })
            })
            .collect();
        Self {
            target_column,
            unknowns: next,
        }
    }

    fn station_column(station: usize) -> Option<usize> {
        station.checked_sub(1).map(|s| 6 * s)
    }
}

/// What the last Gauss–Newton solution leaves: the inverse of the normal
/// matrix (the a priori covariance) and the iteration count.
struct Adjusted {
    layout: Layout,
    covariance: Mat<f64>,
    iterations: usize,
    observations: usize,
}

/// Where a station at `world_from_tracker` should see a target:
/// `tracker_from_world · target_in_world`, the observation's model.
fn target_in_tracker(
    world_from_tracker: &Isometry3<f64>,
    target_in_world: &Vector3<f64>,
) -> Vector3<f64> {
    world_from_tracker
        .inverse_transform_vector(&(target_in_world - world_from_tracker.translation.vector))
}

/// `[y]×`, the cross-product matrix.
fn skew(y: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -y.z, y.y, y.z, 0.0, -y.x, -y.y, y.x, 0.0)
}

/// Gauss–Newton to convergence over the targets not rejected.
fn adjust(
    input: &BundleInput,
    rejected: &[bool],
    poses: &mut [Isometry3<f64>],
    targets: &mut [Vector3<f64>],
    options: &BundleOptions,
) -> Result<Adjusted, BundleError> {
    let layout = Layout::new(input, rejected);
    let n = layout.unknowns;
    let mut iterations = 0;
    loop {
        iterations += 1;
        let mut normal = Mat::<f64>::zeros(n, n);
        let mut rhs = Mat::<f64>::zeros(n, 1);
        let mut observations = 0;
        for o in input.observations.iter().filter(|o| !rejected[o.target]) {
            let Some(tc) = layout.target_column[o.target] else {
                continue;
            };
            observations += 1;
            let pose = &poses[o.station];
            let measured = Vector3::from(o.target_in_tracker);
            let predicted = target_in_tracker(pose, &targets[o.target]);
            let w = options.uncertainty.whitening(&measured);
            let r = w * (measured - predicted);
            // ∂r/∂[ω v] = [−[y]×, I], ∂r/∂X = −Rᵀ, whitened.
            let rt = pose.rotation.to_rotation_matrix().matrix().transpose();
            let j_target = w * (-rt);
            let mut blocks: Vec<(usize, nalgebra::Matrix3xX<f64>)> = Vec::with_capacity(2);
            if let Some(sc) = Layout::station_column(o.station) {
                let mut j = nalgebra::Matrix3xX::<f64>::zeros(6);
                j.fixed_view_mut::<3, 3>(0, 0)
                    .copy_from(&(w * (-skew(&predicted))));
                j.fixed_view_mut::<3, 3>(0, 3).copy_from(&w);
                blocks.push((sc, j));
            }
            blocks.push((
                tc,
                nalgebra::Matrix3xX::from_column_slice(j_target.as_slice()),
            ));
            for (ca, ja) in &blocks {
                let g = ja.transpose() * r;
                for (i, gi) in g.iter().enumerate() {
                    rhs[(ca + i, 0)] += gi;
                }
                for (cb, jb) in &blocks {
                    let h = ja.transpose() * jb;
                    for i in 0..h.nrows() {
                        for k in 0..h.ncols() {
                            normal[(ca + i, cb + k)] += h[(i, k)];
                        }
                    }
                }
            }
        }
        let llt = normal
            .llt(faer::Side::Lower)
            .map_err(|e| BundleError::Singular(format!("{e:?}")))?;
        let step = llt.solve(&rhs);
        // δ solves (JᵀJ) δ = −Jᵀ r with r = measured − predicted, J = ∂r/∂x.
        let mut largest = 0f64;
        for (s, pose) in poses.iter_mut().enumerate().skip(1) {
            let c = 6 * (s - 1);
            let omega = -Vector3::new(step[(c, 0)], step[(c + 1, 0)], step[(c + 2, 0)]);
            let v = -Vector3::new(step[(c + 3, 0)], step[(c + 4, 0)], step[(c + 5, 0)]);
            largest = largest.max(omega.norm()).max(v.norm());
            let delta = Isometry3::from_parts(
                Translation3::from(v),
                UnitQuaternion::from_scaled_axis(omega),
            );
            *pose *= delta;
        }
        for (t, column) in layout.target_column.iter().enumerate() {
            if let Some(c) = column {
                let dx = -Vector3::new(step[(*c, 0)], step[(c + 1, 0)], step[(c + 2, 0)]);
                targets[t] += dx;
            }
        }
        if largest < options.tolerance || iterations >= options.max_iterations {
            return Ok(Adjusted {
                covariance: llt.inverse(),
                layout,
                iterations,
                observations,
            });
        }
    }
}

fn residuals(
    input: &BundleInput,
    rejected: &[bool],
    poses: &[Isometry3<f64>],
    targets: &[Vector3<f64>],
    options: &BundleOptions,
) -> Vec<Residual> {
    input
        .observations
        .iter()
        .map(|o| {
            let pose = &poses[o.station];
            let measured = Vector3::from(o.target_in_tracker);
            let predicted = target_in_tracker(pose, &targets[o.target]);
            let r = measured - predicted;
            Residual {
                station: o.station,
                target: o.target,
                residual_m: r.into(),
                normalized: (options.uncertainty.whitening(&measured) * r).norm(),
                used: !rejected[o.target],
            }
        })
        .collect()
}

/// The datum (network onto nominals), covariances and figures.
fn finish(
    input: &BundleInput,
    rejected: &[bool],
    poses: &[Isometry3<f64>],
    targets: &[Vector3<f64>],
    adjusted: &Adjusted,
    residuals: Vec<Residual>,
) -> BundleSolution {
    let layout = &adjusted.layout;
    let used: Vec<usize> = (0..input.targets.len())
        .filter(|&t| layout.target_column[t].is_some())
        .collect();
    let network: Vec<[f64; 3]> = used.iter().map(|&t| targets[t].into()).collect();
    let nominal: Vec<[f64; 3]> = used
        .iter()
        .map(|&t| input.targets[t].nominal_in_world)
        .collect();
    // At least three targets per station were checked, so the fit exists;
    // an identity datum would only leave the network where station 0 put it.
    let world_from_network = kabsch(&network, &nominal).unwrap_or_else(|_| Isometry3::identity());
    let datum_rms_m = (network
        .iter()
        .zip(&nominal)
        .map(|(p, q)| (world_from_network * Point3::from(*p) - Point3::from(*q)).norm_squared())
        .sum::<f64>()
        / network.len().max(1) as f64)
        .sqrt();
    let cov = &adjusted.covariance;
    let block = |c: usize, k: usize| {
        let mut m = nalgebra::DMatrix::<f64>::zeros(k, k);
        for i in 0..k {
            for j in 0..k {
                m[(i, j)] = cov[(c + i, c + j)];
            }
        }
        m
    };
    let station_covariance = (0..poses.len())
        .map(|s| {
            Layout::station_column(s).map_or_else(Matrix6::zeros, |c| {
                Matrix6::from_iterator(block(c, 6).iter().copied())
            })
        })
        .collect();
    let target_covariance = layout
        .target_column
        .iter()
        .map(|c| {
            c.map_or_else(Matrix3::zeros, |c| {
                Matrix3::from_iterator(block(c, 3).iter().copied())
            })
        })
        .collect();
    let redundancy = (3 * adjusted.observations).saturating_sub(layout.unknowns);
    let weighted: f64 = residuals
        .iter()
        .filter(|r| r.used)
        .map(|r| r.normalized * r.normalized)
        .sum();
    BundleSolution {
        world_from_tracker: poses.iter().map(|p| world_from_network * p).collect(),
        station_covariance,
        target_in_world: layout
            .target_column
            .iter()
            .enumerate()
            .map(|(t, c)| {
                c.map(|_| {
                    (world_from_network * Point3::from(targets[t]))
                        .coords
                        .into()
                })
            })
            .collect(),
        target_covariance,
        rejected_targets: (0..rejected.len()).filter(|&t| rejected[t]).collect(),
        residuals,
        sigma0: if redundancy > 0 {
            (weighted / redundancy as f64).sqrt()
        } else {
            f64::NAN
        },
        redundancy,
        datum_rms_m,
        iterations: adjusted.iterations,
    }
}

/// Each station's error against the simulator's truth, `truth⁻¹ · found`,
/// with the adjusted network first put onto the true targets by a rigid
/// best fit: what is left is the network's own error, not the datum's (the
/// nominals', a few mm).
pub fn truth_aligned_errors(data: &BundleData, solution: &BundleSolution) -> Vec<Isometry3<f64>> {
    let (found, truth): (Vec<[f64; 3]>, Vec<[f64; 3]>) = solution
        .target_in_world
        .iter()
        .zip(&data.truth_target_in_world)
        .filter_map(|(f, t)| f.map(|f| (f, *t)))
        .unzip();
    let truth_from_found = kabsch(&found, &truth).unwrap_or_else(|_| Isometry3::identity());
    solution
        .world_from_tracker
        .iter()
        .zip(&data.truth_world_from_tracker)
        .map(|(f, t)| t.inverse() * truth_from_found * f)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Station `s` against the truth, with the network put onto the true
    /// targets (the datum is the nominals' business, not the tracker's).
    fn station_error(data: &BundleData, solution: &BundleSolution, s: usize) -> (f64, f64) {
        let e = truth_aligned_errors(data, solution)[s];
        (e.translation.vector.norm(), e.rotation.angle())
    }

    #[test]
    fn stations_match_the_truth_within_the_trackers_uncertainty() {
        for seed in 1..=5 {
            let data = simulate(&SimOptions {
                seed,
                ..SimOptions::default()
            })
            .unwrap();
            let solution = solve(&data.input, &BundleOptions::default()).unwrap();
            assert!(solution.rejected_targets.is_empty(), "seed {seed}");
            assert!(
                (0.6..1.5).contains(&solution.sigma0),
                "σ₀ {}",
                solution.sigma0
            );
            for s in 0..data.input.stations.len() {
                let (dt, dr) = station_error(&data, &solution, s);
                assert!(
                    dt < 20e-6 && dr < 10e-6,
                    "seed {seed} station {s}: {dt} m {dr} rad"
                );
            }
            // The covariance (relative to station 0) is of the size of the
            // errors: none beyond 4 σ of its largest direction.
            for s in 1..data.input.stations.len() {
                let truth =
                    data.truth_world_from_tracker[0].inverse() * data.truth_world_from_tracker[s];
                let found =
                    solution.world_from_tracker[0].inverse() * solution.world_from_tracker[s];
                let e = truth.inverse() * found;
                let (st, sr) = solution.station_sigmas(s);
                let (dt, dr) = (e.translation.vector.norm(), e.rotation.angle());
                assert!(
                    dt < 4.0 * st * 3f64.sqrt(),
                    "seed {seed} station {s}: {dt} m vs σ {st}"
                );
                assert!(
                    dr < 4.0 * sr * 3f64.sqrt(),
                    "seed {seed} station {s}: {dr} rad vs σ {sr}"
                );
            }
            // The datum is the nominals' accuracy, not the tracker's.
            assert!(solution.datum_rms_m < 4.0 * SimOptions::default().nominal_error_m);
        }
    }

    #[test]
    fn a_target_moved_between_stations_is_found_and_left_out() {
        let data = simulate(&SimOptions {
            seed: 11,
            moved_target: Some(MovedTarget {
                target: 4,
                after_station: 1,
                // A knocked target: 1 mm.
                offset_m: [0.0, 0.8e-3, -0.6e-3],
            }),
            ..SimOptions::default()
        })
        .unwrap();
        // It was seen before and after the move.
        let stations_seeing = |t: usize| {
            let mut s: Vec<usize> = data
                .input
                .observations
                .iter()
                .filter(|o| o.target == t)
                .map(|o| o.station)
                .collect();
            s.dedup();
            s
        };
        let seen = stations_seeing(4);
        assert!(
            seen.iter().any(|&s| s <= 1) && seen.iter().any(|&s| s > 1),
            "{seen:?}"
        );
        let solution = solve(&data.input, &BundleOptions::default()).unwrap();
        assert_eq!(solution.rejected_targets, vec![4]);
        for s in 0..data.input.stations.len() {
            let (dt, dr) = station_error(&data, &solution, s);
            assert!(dt < 20e-6 && dr < 10e-6, "station {s}: {dt} m {dr} rad");
        }
        // Kept in, it spoils the network.
        let kept = solve(
            &data.input,
            &BundleOptions {
                outlier_sigma: f64::INFINITY,
                ..BundleOptions::default()
            },
        )
        .unwrap();
        assert!(
            kept.sigma0 > 1.3 && solution.sigma0 < 1.2,
            "σ₀ {} / {}",
            kept.sigma0,
            solution.sigma0
        );
        let worst = kept
            .residuals
            .iter()
            .max_by(|a, b| a.normalized.total_cmp(&b.normalized))
            .unwrap();
        assert_eq!(worst.target, 4);
        assert!(worst.normalized > BundleOptions::default().outlier_sigma);
    }

    #[test]
    fn a_station_with_too_few_targets_is_named() {
        let mut data = simulate(&SimOptions::default()).unwrap();
        let mut kept = 0;
        data.input.observations.retain(|o| {
            if o.station != 2 {
                return true;
            }
            kept += 1;
            kept <= 2
        });
        let e = solve(&data.input, &BundleOptions::default()).unwrap_err();
        assert_eq!(
            e,
            BundleError::TooFewTargets {
                station: data.input.stations[2].clone(),
                seen: 2,
                need: 4
            }
        );
    }
}
