//! RANSAC over putative correspondences, with early exit, then the SVD.
//!
//! Each hypothesis draws three correspondences, rejects the triple unless
//! its edge lengths agree between source and target within `edge_ratio`
//! (Open3D's `CorrespondenceCheckerBasedOnEdgeLength`, 0.9) and its source
//! edges are at least two inlier distances long (a tiny triangle fixes no
//! rotation), solves the rotation by Kabsch and counts the correspondences
//! it brings within `distance`. The number of hypotheses adapts to the best
//! inlier share `w` found so far, `ln(1 − confidence) / ln(1 − w³)`, so an
//! easy pair stops after a few hundred and a hard one runs to
//! `max_iterations`. Hypotheses are drawn in batches on the rayon pool, each
//! from its own seeded generator, so the result depends only on the seed.
//!
//! Counting inliers among correspondences can be fooled on repetitive or
//! smooth surfaces, so the `candidates` best hypotheses are each refined
//! (Kabsch on their inliers, repeated) and the final choice is made by a
//! caller-supplied `score`: in the pipeline, the share of the whole
//! (downsampled) source that lands within `distance` of the target.
//!
//! ```
//! use mobiscan_algorithms::register::ransac::{ransac, RansacConfig};
//! use mobiscan_algorithms::register::transform::{apply, from_rotation_vector};
//! let truth = from_rotation_vector([0.0, 0.0, 2.0], [1.0, 0.0, 0.0]);
//! let source: Vec<[f64; 3]> = (0..200)
//!     .map(|i| { let t = i as f64 * 0.1; [t.cos() * 3.0, t.sin() * 2.0, (3.0 * t).sin()] })
//!     .collect();
//! let mut target: Vec<[f64; 3]> = source.iter().map(|p| apply(&truth, *p)).collect();
//! // Half the correspondences are wrong.
//! for i in (0..200).step_by(2) { target[i] = [i as f64, -(i as f64), 0.5]; }
//! let found = ransac(&source, &target, &RansacConfig { distance: 0.05, ..RansacConfig::default() }, |_| 0.0)?;
//! assert!(found.inliers.len() >= 100);
//! assert!((found.transform.translation.vector - truth.translation.vector).norm() < 1e-9);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::kabsch::kabsch;
use super::transform::{Rigid, apply, rotation_error_deg};

/// RANSAC parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacConfig {
    /// Inlier distance.
    pub distance: f64,
    /// Edge-length agreement (a ratio in (0, 1]).
    pub edge_ratio: f64,
    /// Probability of having drawn an all-inlier sample when stopping.
    pub confidence: f64,
    /// Upper bound on hypotheses.
    pub max_iterations: usize,
    /// Hypotheses drawn at least.
    pub min_iterations: usize,
    /// Best hypotheses refined and scored at the end.
    pub candidates: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            distance: 1.0,
            edge_ratio: 0.9,
            confidence: 0.999,
            max_iterations: 100_000,
            min_iterations: 1_000,
            candidates: 12,
            seed: 0x5eed,
        }
    }
}

/// A RANSAC result.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacOutcome {
    /// The refined transform (source to target).
    pub transform: Rigid,
    /// Indices of the inlier correspondences.
    pub inliers: Vec<u32>,
    /// Hypotheses drawn.
    pub iterations: usize,
    /// Hypotheses that passed the edge checks.
    pub valid_hypotheses: usize,
    /// The score of the chosen candidate.
    pub score: f64,
}

/// RANSAC found no transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RansacError {
    /// Fewer than three correspondences.
    #[error("RANSAC needs at least 3 correspondences, got {0}")]
    TooFewCorrespondences(usize),
    /// Lengths differ.
    #[error("{0} source points but {1} target points")]
    LengthMismatch(usize, usize),
    /// No triple passed the checks or none had 3 inliers.
    #[error(
        "no consistent set of correspondences after {iterations} hypotheses ({valid} passed the edge-length check)"
    )]
    NoConsensus {
        /// Hypotheses drawn.
        iterations: usize,
        /// That passed the checks.
        valid: usize,
    },
    /// A parameter is out of range.
    #[error("RANSAC parameter {0} is out of range")]
    BadParameter(&'static str),
}

/// One scored hypothesis.
#[derive(Debug, Clone)]
struct Hypothesis {
    transform: Rigid,
    inliers: usize,
    sse: f64,
}

const BATCH: usize = 512;

/// Runs RANSAC on correspondences `source[i] ↔ target[i]`; `score` ranks
/// the refined candidates (higher is better; ties go to more inliers).
///
/// # Errors
/// Too few correspondences, bad parameters, or no consensus.
pub fn ransac(
    source: &[[f64; 3]],
    target: &[[f64; 3]],
    config: &RansacConfig,
    score: impl Fn(&Rigid) -> f64 + Sync,
) -> Result<RansacOutcome, RansacError> {
    if source.len() != target.len() {
        return Err(RansacError::LengthMismatch(source.len(), target.len()));
    }
    let n = source.len();
    if n < 3 {
        return Err(RansacError::TooFewCorrespondences(n));
    }
    if !(config.distance > 0.0 && config.distance.is_finite()) {
        return Err(RansacError::BadParameter("distance"));
    }
    if !(config.edge_ratio > 0.0 && config.edge_ratio <= 1.0) {
        return Err(RansacError::BadParameter("edge_ratio"));
    }
    if !(config.confidence > 0.0 && config.confidence < 1.0) {
        return Err(RansacError::BadParameter("confidence"));
    }
    let d2 = config.distance * config.distance;
    let min_edge = 2.0 * config.distance;
    let keep = config.candidates.max(1);
    let mut best: Vec<Hypothesis> = Vec::new();
    let mut drawn = 0usize;
    let mut valid = 0usize;
    let mut needed = config
        .min_iterations
        .max(1)
        .min(config.max_iterations.max(1));
    while drawn < needed && drawn < config.max_iterations.max(1) {
        let batch = BATCH.min(config.max_iterations - drawn);
        let found: Vec<Option<Hypothesis>> = (drawn..drawn + batch)
            .into_par_iter()
            .map(|h| {
                let mut rng = ChaCha8Rng::seed_from_u64(mix(config.seed, h as u64));
                let pick = sample3(&mut rng, n);
                let s = pick.map(|i| source[i]);
                let t = pick.map(|i| target[i]);
                for (a, b) in [(0, 1), (1, 2), (0, 2)] {
                    let ls = dist(s[a], s[b]);
                    let lt = dist(t[a], t[b]);
                    if ls < min_edge || lt < config.edge_ratio * ls || ls < config.edge_ratio * lt {
                        return None;
                    }
                }
                let transform = kabsch(&s, &t).ok()?;
                let (inliers, sse) = count(source, target, &transform, d2);
                Some(Hypothesis {
                    transform,
                    inliers,
                    sse,
                })
            })
            .collect();
        drawn += batch;
        for h in found.into_iter().flatten() {
            valid += 1;
            if h.inliers < 3 {
                continue;
            }
            best.push(h);
        }
        best.sort_by(|a, b| b.inliers.cmp(&a.inliers).then(a.sse.total_cmp(&b.sse)));
        best.truncate(keep * 4);
        // Until some hypothesis has inliers, keep drawing up to the bound.
        if best.is_empty() {
            needed = config.max_iterations;
        }
        if let Some(top) = best.first() {
            #[allow(clippy::cast_precision_loss)]
            let w = top.inliers as f64 / n as f64;
            let p_good = w.powi(3);
            let required = if p_good >= 1.0 {
                1.0
            } else {
                (1.0 - config.confidence).ln() / (1.0 - p_good).ln()
            };
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let required = required.ceil().min(1e12) as usize;
            needed = required
                .max(config.min_iterations)
                .min(config.max_iterations);
        }
    }
    if best.is_empty() {
        return Err(RansacError::NoConsensus {
            iterations: drawn,
            valid,
        });
    }
    // Refine distinct candidates on their inliers and let `score` choose.
    let mut distinct: Vec<Hypothesis> = Vec::new();
    for h in best {
        let same = distinct.iter().any(|d| {
            rotation_error_deg(&d.transform, &h.transform) < 1.0
                && (d.transform.translation.vector - h.transform.translation.vector).norm()
                    < config.distance
        });
        if !same {
            distinct.push(h);
        }
        if distinct.len() == keep {
            break;
        }
    }
    let refined: Vec<(Rigid, Vec<u32>, f64)> = distinct
        .par_iter()
        .map(|h| {
            let (transform, inliers) = refine(source, target, &h.transform, d2);
            let s = score(&transform);
            (transform, inliers, s)
        })
        .collect();
    let chosen = refined
        .into_iter()
        .max_by(|a, b| a.2.total_cmp(&b.2).then(a.1.len().cmp(&b.1.len())))
        .ok_or(RansacError::NoConsensus {
            iterations: drawn,
            valid,
        })?;
    Ok(RansacOutcome {
        transform: chosen.0,
        inliers: chosen.1,
        iterations: drawn,
        valid_hypotheses: valid,
        score: chosen.2,
    })
}

/// Kabsch on the inliers, repeated until the inlier set stops growing.
fn refine(source: &[[f64; 3]], target: &[[f64; 3]], start: &Rigid, d2: f64) -> (Rigid, Vec<u32>) {
    let mut transform = *start;
    let mut inliers = inlier_indices(source, target, &transform, d2);
    for _ in 0..5 {
        let s: Vec<[f64; 3]> = inliers.iter().map(|&i| source[i as usize]).collect();
        let t: Vec<[f64; 3]> = inliers.iter().map(|&i| target[i as usize]).collect();
        let Ok(next) = kabsch(&s, &t) else {
            break;
        };
        let next_inliers = inlier_indices(source, target, &next, d2);
        if next_inliers.len() < inliers.len() {
            break;
        }
        let done = next_inliers == inliers;
        transform = next;
        inliers = next_inliers;
        if done {
            break;
        }
    }
    (transform, inliers)
}

fn inlier_indices(source: &[[f64; 3]], target: &[[f64; 3]], t: &Rigid, d2: f64) -> Vec<u32> {
    (0..source.len())
        .filter(|&i| dist2(apply(t, source[i]), target[i]) <= d2)
        .map(|i| {
            #[allow(clippy::cast_possible_truncation)]
            let i = i as u32;
            i
        })
        .collect()
}

fn count(source: &[[f64; 3]], target: &[[f64; 3]], t: &Rigid, d2: f64) -> (usize, f64) {
    let mut n = 0;
    let mut sse = 0.0;
    for (s, q) in source.iter().zip(target) {
        let e = dist2(apply(t, *s), *q);
        if e <= d2 {
            n += 1;
            sse += e;
        }
    }
    (n, sse)
}

fn sample3(rng: &mut ChaCha8Rng, n: usize) -> [usize; 3] {
    let a = rng.random_range(0..n);
    let mut b = rng.random_range(0..n - 1);
    if b >= a {
        b += 1;
    }
    let mut c = rng.random_range(0..n - 2);
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    if c >= lo {
        c += 1;
    }
    if c >= hi {
        c += 1;
    }
    [a, b, c]
}

#[inline]
fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

#[inline]
fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    dist2(a, b).sqrt()
}

/// SplitMix64 of the seed and the hypothesis number.
fn mix(seed: u64, h: u64) -> u64 {
    let mut z = seed ^ h.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::transform::from_rotation_vector;

    fn spiral(n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.13;
                [t.cos() * 2.0, t.sin() * 1.5, (2.0 * t).sin()]
            })
            .collect()
    }

    #[test]
    fn finds_the_transform_among_many_outliers_deterministically() {
        let truth = from_rotation_vector([1.0, 2.0, -0.5], [5.0, -1.0, 0.2]);
        let source = spiral(300);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let target: Vec<[f64; 3]> = source
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if i % 10 < 8 {
                    [0, 1, 2].map(|_| rng.random_range(-5.0..5.0))
                } else {
                    apply(&truth, *p)
                }
            })
            .collect();
        let config = RansacConfig {
            distance: 0.05,
            ..RansacConfig::default()
        };
        let a = ransac(&source, &target, &config, |_| 0.0).unwrap();
        assert!(rotation_error_deg(&a.transform, &truth) < 1e-6);
        assert_eq!(a.inliers.len(), 60);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| ransac(&source, &target, &config, |_| 0.0).unwrap());
        assert_eq!(a, b);
    }

    #[test]
    fn degenerate_input_is_an_error() {
        let line: Vec<[f64; 3]> = (0..20).map(|i| [f64::from(i), 0.0, 0.0]).collect();
        let config = RansacConfig {
            distance: 0.1,
            max_iterations: 2000,
            ..RansacConfig::default()
        };
        assert!(matches!(
            ransac(&line, &line, &config, |_| 0.0),
            Err(RansacError::NoConsensus { .. })
        ));
        assert_eq!(
            ransac(&line[..2], &line[..2], &config, |_| 0.0).unwrap_err(),
            RansacError::TooFewCorrespondences(2)
        );
    }
}
