//! Automatic SOR parameters (`--auto`).
//!
//! The paper says it optimises k and n but gives no method. Ours has two
//! parts, each measurable:
//!
//! 1. **A robust threshold per cloud.** The paper's threshold `μ + nσ` is
//!    pulled up by the very outliers it should remove (they inflate σ), so a
//!    fixed n removes too little from a dirty scan and too much from a clean
//!    one. We instead describe the inliers' spread of `ln d_i` by its median
//!    `m` and its median absolute deviation (scaled by 1.4826 to match σ for
//!    a normal distribution), neither of which outliers can move much, and cut
//!    at `d_i > exp(m + z·1.4826·MAD)`. The logarithm makes the rule
//!    independent of units and point density. The cut is reported as the
//!    paper's `n` that gives the same threshold, `n = (T − μ)/σ`, so the
//!    result is exactly SOR with that (k, n).
//! 2. **k and z calibrated on labelled data.** `tools/src/bin/sor-calibrate`
//!    scans the six STL parts in the test data with the simulated scanner
//!    ([`crate::synth`]), injects labelled outliers (air, near-surface, far,
//!    dust clusters), and chooses the (k, z) that maximises F1 while keeping
//!    at least 99.5 % of surface points on every part; it reports the choice
//!    by leave-one-part-out cross-validation, so the figures in the README
//!    are for parts the constants were not fitted on.

use serde::Serialize;

use super::sor::{
    SorError, SorMode, SorOutcome, SorParams, classify, mean_neighbour_distances, paper_stats,
    validate,
};
use crate::spatial::knn::{NeighbourSearch, Real};

/// Constants of the automatic rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AutoSorConfig {
    /// Number of neighbours.
    pub k: usize,
    /// Robust z: how many (MAD-estimated) standard deviations of `ln d_i`
    /// above the median the cut sits.
    pub z: f64,
    /// Floor on the spread of `ln d_i`: a perfectly regular grid has none,
    /// and a zero-width cut would remove half of it.
    pub min_log_scale: f64,
}

/// Calibrated by `sor-calibrate` (see the README's SOR table).
pub const CALIBRATED: AutoSorConfig = AutoSorConfig {
    k: 10,
    z: 11.5,
    min_log_scale: 0.02,
};

impl Default for AutoSorConfig {
    fn default() -> Self {
        CALIBRATED
    }
}

/// What the automatic rule chose.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AutoChoice {
    /// The k used.
    pub k: usize,
    /// The paper's n equivalent to the chosen threshold.
    pub std_ratio: f64,
    /// The threshold on `d_i`.
    pub threshold: f64,
    /// Median of `ln d_i`.
    pub log_median: f64,
    /// 1.4826 × MAD of `ln d_i`.
    pub log_scale: f64,
}

/// Runs SOR with automatically chosen parameters (paper definition of `d_i`).
///
/// # Errors
/// Too few points or bad coordinates.
pub fn auto_parameters<S: Real>(
    points: &[[S; 3]],
    config: &AutoSorConfig,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(AutoChoice, SorOutcome), SorError> {
    let params = SorParams {
        k: config.k,
        std_ratio: 0.0,
        mode: SorMode::Paper,
    };
    validate(points.len(), &params)?;
    let search = NeighbourSearch::build(points)?;
    let d = mean_neighbour_distances(&search, config.k, SorMode::Paper, progress)?;
    Ok(choose(d, config))
}

/// Applies the robust rule to precomputed paper-mode `d_i`.
pub fn choose(mean_distances: Vec<f64>, config: &AutoSorConfig) -> (AutoChoice, SorOutcome) {
    let (log_median, measured_scale) = robust_log_spread(&mean_distances);
    let log_scale = measured_scale.max(config.min_log_scale);
    let threshold = (log_median + config.z * log_scale).exp();
    let (mean, stddev) = paper_stats(&mean_distances);
    let std_ratio = if stddev > 0.0 {
        (threshold - mean) / stddev
    } else {
        0.0
    };
    let mut outcome = classify(
        mean_distances,
        &SorParams {
            k: config.k,
            std_ratio,
            mode: SorMode::Paper,
        },
    );
    // Decide on the threshold itself, not on μ + nσ recomputed (which can
    // differ from it in the last bit).
    outcome.threshold = threshold;
    outcome.kept = outcome
        .mean_distances
        .iter()
        .enumerate()
        .filter(|&(_, &d)| d <= threshold)
        .map(|(i, _)| {
            #[allow(clippy::cast_possible_truncation)]
            let index = i as u32;
            index
        })
        .collect();
    (
        AutoChoice {
            k: config.k,
            std_ratio,
            threshold,
            log_median,
            log_scale,
        },
        outcome,
    )
}

/// Median and 1.4826 × MAD of `ln d` over the positive `d`.
pub fn robust_log_spread(d: &[f64]) -> (f64, f64) {
    let mut logs: Vec<f64> = d.iter().filter(|&&v| v > 0.0).map(|v| v.ln()).collect();
    if logs.is_empty() {
        return (f64::NEG_INFINITY, 0.0);
    }
    let median = median_in_place(&mut logs);
    for v in &mut logs {
        *v = (*v - median).abs();
    }
    let mad = median_in_place(&mut logs);
    (median, 1.4826 * mad)
}

fn median_in_place(v: &mut [f64]) -> f64 {
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Detection quality against known labels (positive = outlier removed).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Scores {
    /// Removed points that were outliers.
    pub precision: f64,
    /// Outliers that were removed.
    pub recall: f64,
    /// Harmonic mean of precision and recall.
    pub f1: f64,
    /// Surface points that were kept.
    pub preserved: f64,
}

/// Scores a kept set (ascending indices) against an outlier mask.
pub fn score(kept: &[u32], is_outlier: &[bool]) -> Scores {
    let mut kept_mask = vec![false; is_outlier.len()];
    for &i in kept {
        if let Some(slot) = kept_mask.get_mut(i as usize) {
            *slot = true;
        }
    }
    let (mut tp, mut fp, mut fneg, mut surface, mut surface_kept) = (0u64, 0u64, 0u64, 0u64, 0u64);
    for (&outlier, &kept) in is_outlier.iter().zip(&kept_mask) {
        match (outlier, kept) {
            (true, false) => tp += 1,
            (true, true) => fneg += 1,
            (false, false) => {
                fp += 1;
                surface += 1;
            }
            (false, true) => {
                surface += 1;
                surface_kept += 1;
            }
        }
    }
    #[allow(clippy::cast_precision_loss)]
    let ratio = |a: u64, b: u64| if b == 0 { 1.0 } else { a as f64 / b as f64 };
    let precision = ratio(tp, tp + fp);
    let recall = ratio(tp, tp + fneg);
    let f1 = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    Scores {
        precision,
        recall,
        f1,
        preserved: ratio(surface_kept, surface),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robust_spread_ignores_a_heavy_tail() {
        let mut d: Vec<f64> = (0..1000).map(|i| 1.0 + 0.001 * f64::from(i % 10)).collect();
        d.extend(std::iter::repeat_n(1e6, 100));
        let (m, s) = robust_log_spread(&d);
        assert!((m - 1.004f64.ln()).abs() < 0.002);
        assert!(s < 0.01);
    }

    #[test]
    fn scores_count_correctly() {
        // Points 0, 1 outliers; keep 1, 2, 3 of 4.
        let s = score(&[1, 2, 3], &[true, true, false, false]);
        assert_eq!(s.precision, 1.0);
        assert_eq!(s.recall, 0.5);
        assert_eq!(s.preserved, 1.0);
        assert!((s.f1 - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn auto_removes_far_outliers_from_a_plane() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut jitter = || rng.random_range(-0.002f32..0.002);
        let mut points: Vec<[f32; 3]> = (0..2500)
            .map(|i| {
                [
                    (i % 50) as f32 * 0.01 + jitter(),
                    (i / 50) as f32 * 0.01 + jitter(),
                    jitter() * 0.1,
                ]
            })
            .collect();
        points.extend((0..10).map(|i| [0.1 * i as f32, 0.2, 0.5 + 0.05 * i as f32]));
        let (choice, out) = auto_parameters(&points, &AutoSorConfig::default(), &|_| {}).unwrap();
        assert_eq!(choice.k, CALIBRATED.k);
        assert!(out.kept.iter().all(|&i| i < 2500));
        // The grid's edges and corners have larger d_i but are kept.
        assert!(out.kept.len() >= 2490, "kept {}", out.kept.len());
    }
}
