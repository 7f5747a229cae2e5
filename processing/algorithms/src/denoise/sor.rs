//! Statistical Outlier Removal, exactly as the paper and as its two best-known
//! implementations define it.
//!
//! All three modes compute, for every point, a mean distance `d_i` to nearby
//! points, the mean `μ` and sample standard deviation `σ` of the `d_i`, and a
//! threshold `μ + n·σ`. They differ in details that change which points
//! survive:
//!
//! | | `paper` (eqs. 1–3) | `pcl` (PCL 1.13 `StatisticalOutlierRemoval`) | `open3d` (Open3D 0.20 `remove_statistical_outlier`) |
//! |---|---|---|---|
//! | neighbours | k nearest, the point itself excluded | `k + 1` nearest, the first (the point itself) dropped | `k` nearest **including the point itself** (so only `k − 1` real neighbours, divided by `k`) |
//! | arithmetic | `f32` squared distances, `f64` from there | `f32` squared distances and `d_i`, `f64` sums, one-pass variance `(Σd² − (Σd)²/n)/(n−1)` with `d²` rounded to `f32` | `f64` coordinates and distances, two-pass variance |
//! | σ | sample (`n − 1`) | sample (`n − 1`) | sample (`n − 1`) |
//! | removed | `d_i > μ + nσ` | `d_i > μ + nσ` | `d_i ≥ μ + nσ`, and every point whose `d_i` is 0 (all its neighbours coincide with it); those are also left out of `μ` and `σ`, though still counted in the divisor |
//!
//! Neighbour ties do not change any `d_i` (tied neighbours are at the same
//! distance) and every sum runs in point order, as the peers run it, so
//! `pcl` and `open3d` reproduce those libraries' kept sets point for point.
//! PCL switches to an approximate projective search for organized clouds
//! without NaNs; `pcl` mode always searches exactly, which is what PCL does
//! for every unorganized cloud (and for organized ones with NaNs, which its
//! `pcl_outlier_removal` tool first flattens).
//!
//! ```
//! use mobiscan_algorithms::denoise::{statistical_outlier_removal, SorMode, SorParams};
//! let mut points: Vec<[f32; 3]> = (0..400).map(|i| [(i % 20) as f32 * 0.01, (i / 20) as f32 * 0.01, 0.0]).collect();
//! points.push([0.1, 0.1, 1.0]); // an outlier a metre above the grid
//! let outcome = statistical_outlier_removal(&points, &SorParams { k: 8, std_ratio: 1.0, mode: SorMode::Paper }, &|_| {})?;
//! assert_eq!(outcome.kept.len(), 400);
//! assert!(!outcome.kept.contains(&400));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use serde::Serialize;

use crate::spatial::knn::{KnnError, NeighbourSearch, Real, SearchStats};

/// Which definition of SOR to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SorMode {
    /// The paper's equations 1–3.
    Paper,
    /// PCL 1.13's `StatisticalOutlierRemoval`.
    Pcl,
    /// Open3D 0.20's `remove_statistical_outlier`.
    Open3d,
}

impl std::str::FromStr for SorMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Self::Paper),
            "pcl" => Ok(Self::Pcl),
            "open3d" => Ok(Self::Open3d),
            other => Err(format!(
                "unknown SOR mode {other:?} (expected paper, pcl or open3d)"
            )),
        }
    }
}

/// SOR parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SorParams {
    /// Number of neighbours `k`.
    pub k: usize,
    /// Standard-deviation multiple `n`.
    pub std_ratio: f64,
    /// Definition to follow.
    pub mode: SorMode,
}

/// What SOR decided.
#[derive(Debug, Clone, PartialEq)]
pub struct SorOutcome {
    /// Indices of kept points, ascending.
    pub kept: Vec<u32>,
    /// Each point's mean neighbour distance `d_i` (as the mode computes it).
    pub mean_distances: Vec<f64>,
    /// Mean `μ` of the `d_i`.
    pub mean: f64,
    /// Sample standard deviation `σ` of the `d_i`.
    pub stddev: f64,
    /// The threshold `μ + n·σ`.
    pub threshold: f64,
}

/// SOR could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SorError {
    /// `k` must be at least 1.
    #[error("k must be at least 1")]
    ZeroK,
    /// The cloud must have more points than `k` (each needs k neighbours).
    #[error("the cloud has {points} points; SOR with k = {k} needs at least {needed}")]
    TooFewPoints {
        /// Points in the cloud.
        points: usize,
        /// Requested k.
        k: usize,
        /// Points needed.
        needed: usize,
    },
    /// The standard-deviation multiple must be finite.
    #[error("std ratio {0} is not a finite number")]
    BadStdRatio(f64),
    /// Open3D refuses a non-positive ratio; the open3d mode follows it.
    #[error("open3d mode needs a positive std ratio (Open3D refuses {0})")]
    NonPositiveStdRatio(f64),
    /// Tiles and halos must be positive lengths.
    #[error("tile {0} m and halo {1} m must both be positive")]
    BadTiles(f64, f64),
    /// The neighbour search failed.
    #[error(transparent)]
    Search(#[from] KnnError),
}

/// Runs SOR over `points` (`f32` or `f64`; the `open3d` mode expects the
/// `f64` coordinates Open3D would hold). `progress` receives points finished.
///
/// # Errors
/// Bad parameters, too few points, or non-finite coordinates.
pub fn statistical_outlier_removal<S: Real>(
    points: &[[S; 3]],
    params: &SorParams,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<SorOutcome, SorError> {
    validate(points.len(), params)?;
    let started = std::time::Instant::now();
    let search = NeighbourSearch::build(points)?;
    let built = started.elapsed();
    let mean_distances = mean_neighbour_distances(&search, params.k, params.mode, progress)?;
    let searched = started.elapsed();
    let outcome = classify(mean_distances, params);
    tracing::debug!(
        build_s = built.as_secs_f64(),
        search_s = (searched - built).as_secs_f64(),
        classify_s = (started.elapsed() - searched).as_secs_f64(),
        "sor stages"
    );
    Ok(outcome)
}

/// Checks parameters against a cloud of `points` points.
///
/// # Errors
/// As [`statistical_outlier_removal`].
pub fn validate(points: usize, params: &SorParams) -> Result<(), SorError> {
    if params.k == 0 {
        return Err(SorError::ZeroK);
    }
    if !params.std_ratio.is_finite() {
        return Err(SorError::BadStdRatio(params.std_ratio));
    }
    if params.mode == SorMode::Open3d && params.std_ratio <= 0.0 {
        return Err(SorError::NonPositiveStdRatio(params.std_ratio));
    }
    // Open3D averages over the k nearest including the point itself, so it
    // needs k points; the other definitions need k neighbours besides it.
    let needed = if params.mode == SorMode::Open3d {
        params.k.max(2)
    } else {
        params.k + 1
    };
    if points < needed {
        return Err(SorError::TooFewPoints {
            points,
            k: params.k,
            needed,
        });
    }
    Ok(())
}

/// Every point's `d_i` under `mode`, from an existing search index (so that
/// several `k` can be tried on one index).
///
/// # Errors
/// `k == 0`.
pub fn mean_neighbour_distances<S: Real>(
    search: &NeighbourSearch<'_, S>,
    k: usize,
    mode: SorMode,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<f64>, KnnError> {
    mean_neighbour_distances_with_stats(search, k, mode, progress).map(|(d, _)| d)
}

/// As [`mean_neighbour_distances`], with the search's stage timings.
///
/// # Errors
/// `k == 0`.
pub fn mean_neighbour_distances_with_stats<S: Real>(
    search: &NeighbourSearch<'_, S>,
    k: usize,
    mode: SorMode,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<f64>, SearchStats), KnnError> {
    search.map_k_nearest_with_stats(
        neighbours_queried(k, mode),
        |d2| mean_distance(mode, k, d2),
        progress,
    )
}

/// How many nearest points (the point itself included) `mode` asks the
/// search for.
pub fn neighbours_queried(k: usize, mode: SorMode) -> usize {
    match mode {
        SorMode::Paper | SorMode::Pcl => k + 1,
        SorMode::Open3d => k,
    }
}

/// A point's `d_i` under `mode` from the ascending squared distances to its
/// [`neighbours_queried`] nearest points (itself first).
#[inline]
pub fn mean_distance<S: Real>(mode: SorMode, k: usize, d2: &[S]) -> f64 {
    #[allow(clippy::cast_precision_loss)]
    let k_f64 = k as f64;
    match mode {
        SorMode::Paper => {
            let sum: f64 = d2[1..].iter().map(|&d| Into::<f64>::into(d).sqrt()).sum();
            sum / k_f64
        }
        SorMode::Pcl => {
            // PCL: float squared distances from FLANN, `sqrt` of each,
            // summed in double, the mean rounded to float.
            let mut sum = 0.0f64;
            for &d in &d2[1..] {
                sum += pcl_sqrt(d.into());
            }
            #[allow(clippy::cast_possible_truncation)]
            let mean = (sum / k_f64) as f32;
            f64::from(mean)
        }
        SorMode::Open3d => {
            let mut sum = 0.0f64;
            for &d in d2 {
                sum += Into::<f64>::into(d).sqrt();
            }
            #[allow(clippy::cast_precision_loss)]
            let len = d2.len() as f64;
            sum / len
        }
    }
}

/// The square root PCL takes of a float squared distance: the `float`
/// overload of `sqrt` (C++ picks it for a `float` argument), widened.
#[inline]
fn pcl_sqrt(d2: f64) -> f64 {
    #[allow(clippy::cast_possible_truncation)]
    let d2 = d2 as f32;
    f64::from(d2.sqrt())
}

/// Applies the mode's statistics and threshold to precomputed `d_i`.
pub fn classify(mean_distances: Vec<f64>, params: &SorParams) -> SorOutcome {
    let (mean, stddev) = match params.mode {
        SorMode::Paper => paper_stats(&mean_distances),
        SorMode::Pcl => pcl_stats(&mean_distances),
        SorMode::Open3d => open3d_stats(&mean_distances),
    };
    let threshold = mean + params.std_ratio * stddev;
    let keep = |d: f64| match params.mode {
        SorMode::Paper | SorMode::Pcl => d <= threshold,
        SorMode::Open3d => d > 0.0 && d < threshold,
    };
    let kept = mean_distances
        .iter()
        .enumerate()
        .filter(|&(_, &d)| keep(d))
        .map(|(i, _)| {
            #[allow(clippy::cast_possible_truncation)]
            let index = i as u32;
            index
        })
        .collect();
    SorOutcome {
        kept,
        mean_distances,
        mean,
        stddev,
        threshold,
    }
}

/// Mean and sample standard deviation, two-pass (the paper's eqs. 2–3).
pub fn paper_stats(d: &[f64]) -> (f64, f64) {
    #[allow(clippy::cast_precision_loss)]
    let n = d.len() as f64;
    let mean = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|&x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// PCL's one-pass statistics over float `d_i`.
fn pcl_stats(d: &[f64]) -> (f64, f64) {
    let mut sum = 0.0f64;
    let mut sq_sum = 0.0f64;
    for &x in d {
        #[allow(clippy::cast_possible_truncation)]
        let f = x as f32;
        sum += f64::from(f);
        sq_sum += f64::from(f * f);
    }
    #[allow(clippy::cast_precision_loss)]
    let n = d.len() as f64;
    let mean = sum / n;
    let variance = (sq_sum - sum * sum / n) / (n - 1.0);
    (mean, variance.sqrt())
}

/// Open3D's statistics: zero means are skipped in the sums but counted in
/// the divisor, exactly as `RemoveStatisticalOutliers` does.
fn open3d_stats(d: &[f64]) -> (f64, f64) {
    #[allow(clippy::cast_precision_loss)]
    let valid = d.len() as f64;
    let mut sum = 0.0f64;
    for &y in d {
        if y > 0.0 {
            sum += y;
        }
    }
    let mean = sum / valid;
    let mut sq_sum = 0.0f64;
    for &x in d {
        sq_sum += if x > 0.0 {
            (x - mean) * (x - mean)
        } else {
            0.0
        };
    }
    (mean, (sq_sum / (valid - 1.0)).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Brute-force SOR straight from the definitions, for small clouds.
    fn reference(points: &[[f32; 3]], params: &SorParams) -> Vec<u32> {
        let n = points.len();
        let d: Vec<f64> = (0..n)
            .map(|i| {
                let mut d2: Vec<f32> = points
                    .iter()
                    .map(|q| {
                        let p = points[i];
                        let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                        dx * dx + dy * dy + dz * dz
                    })
                    .collect();
                d2.sort_by(f32::total_cmp);
                match params.mode {
                    SorMode::Paper => {
                        d2[1..=params.k]
                            .iter()
                            .map(|&v| f64::from(v).sqrt())
                            .sum::<f64>()
                            / params.k as f64
                    }
                    SorMode::Pcl => {
                        let s: f64 = d2[1..=params.k].iter().map(|&v| f64::from(v.sqrt())).sum();
                        f64::from((s / params.k as f64) as f32)
                    }
                    SorMode::Open3d => {
                        // f64 distances from f64 coordinates.
                        let mut e: Vec<f64> = points
                            .iter()
                            .map(|q| {
                                let p = points[i].map(f64::from);
                                let q = q.map(f64::from);
                                let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                                dx * dx + dy * dy + dz * dz
                            })
                            .collect();
                        e.sort_by(f64::total_cmp);
                        e[..params.k].iter().map(|v| v.sqrt()).sum::<f64>() / params.k as f64
                    }
                }
            })
            .collect();
        let (mean, sd) = match params.mode {
            SorMode::Paper => {
                let m = d.iter().sum::<f64>() / n as f64;
                (
                    m,
                    (d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n as f64 - 1.0)).sqrt(),
                )
            }
            SorMode::Pcl => pcl_stats(&d),
            SorMode::Open3d => open3d_stats(&d),
        };
        let t = mean + params.std_ratio * sd;
        (0..n as u32)
            .filter(|&i| {
                let v = d[i as usize];
                match params.mode {
                    SorMode::Open3d => v > 0.0 && v < t,
                    _ => v <= t,
                }
            })
            .collect()
    }

    fn noisy_plane(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                if i % 40 == 3 {
                    [
                        rng.random_range(-1.0..2.0),
                        rng.random_range(-1.0..2.0),
                        rng.random_range(-0.5..0.5),
                    ]
                } else if i % 97 == 5 {
                    [0.3, 0.3, 0.0] // exact duplicates
                } else {
                    [rng.random(), rng.random(), 0.002 * rng.random::<f32>()]
                }
            })
            .collect()
    }

    #[test]
    fn every_mode_matches_its_brute_force_reference() {
        let points = noisy_plane(1200, 11);
        let points64: Vec<[f64; 3]> = points.iter().map(|p| p.map(f64::from)).collect();
        for mode in [SorMode::Paper, SorMode::Pcl, SorMode::Open3d] {
            for (k, std_ratio) in [(1, 0.5), (8, 1.0), (20, 2.0), (50, 1.0)] {
                let params = SorParams { k, std_ratio, mode };
                let got = if mode == SorMode::Open3d {
                    statistical_outlier_removal(&points64, &params, &|_| {}).unwrap()
                } else {
                    statistical_outlier_removal(&points, &params, &|_| {}).unwrap()
                };
                assert_eq!(
                    got.kept,
                    reference(&points, &params),
                    "{mode:?} k={k} n={std_ratio}"
                );
            }
        }
    }

    #[test]
    fn open3d_mode_removes_points_whose_neighbours_all_coincide() {
        let mut points = vec![[0.0f64, 0.0, 0.0]; 5];
        points.extend((0..50).map(|i| [f64::from(i) * 0.1, 1.0, 0.0]));
        let out = statistical_outlier_removal(
            &points,
            &SorParams {
                k: 3,
                std_ratio: 5.0,
                mode: SorMode::Open3d,
            },
            &|_| {},
        )
        .unwrap();
        assert!(out.kept.iter().all(|&i| i >= 5));
        // The paper's definition keeps them: their mean distance is 0.
        let paper = statistical_outlier_removal(
            &points,
            &SorParams {
                k: 3,
                std_ratio: 5.0,
                mode: SorMode::Paper,
            },
            &|_| {},
        )
        .unwrap();
        assert!(paper.kept.contains(&0));
    }

    #[test]
    fn parameters_are_checked() {
        let points = vec![[0.0f32; 3]; 5];
        let p = |k, std_ratio, mode| SorParams { k, std_ratio, mode };
        assert_eq!(
            statistical_outlier_removal(&points, &p(0, 1.0, SorMode::Paper), &|_| {}).unwrap_err(),
            SorError::ZeroK
        );
        assert!(matches!(
            statistical_outlier_removal(&points, &p(5, 1.0, SorMode::Paper), &|_| {}).unwrap_err(),
            SorError::TooFewPoints { needed: 6, .. }
        ));
        assert!(matches!(
            statistical_outlier_removal(&points, &p(2, f64::NAN, SorMode::Pcl), &|_| {})
                .unwrap_err(),
            SorError::BadStdRatio(_)
        ));
        assert!(matches!(
            statistical_outlier_removal(&points, &p(2, 0.0, SorMode::Open3d), &|_| {}).unwrap_err(),
            SorError::NonPositiveStdRatio(_)
        ));
    }
}
