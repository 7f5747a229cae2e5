//! Correspondences from descriptors: nearest neighbours in descriptor space,
//! Lowe's ratio test and a mutual check.
//!
//! For each source descriptor the two nearest target descriptors are found
//! (a k-d tree in descriptor space, kiddo, any dimension); the match to the
//! nearest is kept when it is *mutual* (that target descriptor's nearest
//! source descriptor is this one) and *distinctive* (nearest distance below
//! `ratio` × second-nearest distance). Matches are returned best ratio first.
//! When fewer than `min_matches` pass the ratio test, the best mutual
//! matches by ratio make up the number: on low-feature surfaces nearly every
//! descriptor has a close second, and the robust estimator downstream is
//! better placed to sort them out than a hard threshold.
//!
//! ```
//! use mobiscan_algorithms::register::matching::{match_descriptors, MatchConfig};
//! let source = vec![[0.0f32, 0.0], [1.0, 0.0], [0.0, 5.0]];
//! let target = vec![[0.0f32, 5.1], [0.05, 0.0], [1.02, 0.0]];
//! let matches = match_descriptors(&source, &target, &MatchConfig::default());
//! let pairs: Vec<(u32, u32)> = matches.iter().map(|m| (m.source, m.target)).collect();
//! assert!(pairs.contains(&(0, 1)) && pairs.contains(&(1, 2)) && pairs.contains(&(2, 0)));
//! ```

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// Matching parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchConfig {
    /// Largest accepted nearest / second-nearest distance ratio.
    pub ratio: f32,
    /// Keep only mutual nearest neighbours.
    pub mutual: bool,
    /// When fewer pass the ratio test, take this many best mutual matches.
    pub min_matches: usize,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            ratio: 0.9,
            mutual: true,
            min_matches: 40,
        }
    }
}

/// One correspondence between descriptor lists.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index into the source descriptors.
    pub source: u32,
    /// Index into the target descriptors.
    pub target: u32,
    /// Nearest / second-nearest distance (1 when there is no second).
    pub ratio: f32,
}

/// Matches `source` descriptors to `target` descriptors.
pub fn match_descriptors<const D: usize>(
    source: &[[f32; D]],
    target: &[[f32; D]],
    config: &MatchConfig,
) -> Vec<Match> {
    if source.is_empty() || target.is_empty() || source.len() >= u32::MAX as usize {
        return Vec::new();
    }
    let finite = |d: &[f32; D]| d.iter().all(|v| v.is_finite());
    if !source.iter().all(finite) || !target.iter().all(finite) {
        return Vec::new();
    }
    if D > KD_TREE_MAX_DIM {
        let (forward, backward) = brute_force(source, target);
        return finish(&forward, |j| backward[j as usize], config);
    }
    let Ok(target_tree) = ImmutableKdTree::<f32, D>::new_from_slice(target) else {
        return Vec::new();
    };
    let Ok(source_tree) = ImmutableKdTree::<f32, D>::new_from_slice(source) else {
        return Vec::new();
    };
    let two = NonZero::new(2usize.min(target.len())).unwrap_or(NonZero::<usize>::MIN);
    let forward: Vec<(u32, f32)> = source
        .par_iter()
        .map(|d| {
            let found = target_tree
                .query(d)
                .nearest_n::<SquaredEuclidean<f32>>(two)
                .execute();
            let first = found[0];
            let ratio = match found.get(1) {
                Some(second) if second.distance > 0.0 => (first.distance / second.distance).sqrt(),
                Some(_) => 1.0,
                None => 1.0,
            };
            (first.item, ratio)
        })
        .collect();
    let back = |j: u32| {
        let found = source_tree
            .query(&target[j as usize])
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        (found.item, found.distance)
    };
    // Ties count as mutual: equal descriptors are equally good.
    let own = |i: u32, j: u32| -> f32 {
        let (d, t) = (&source[i as usize], &target[j as usize]);
        (0..D).map(|a| (d[a] - t[a]) * (d[a] - t[a])).sum()
    };
    let backward: Vec<(u32, f32)> = (0..target.len())
        .into_par_iter()
        .map(|j| {
            #[allow(clippy::cast_possible_truncation)]
            let j = j as u32;
            back(j)
        })
        .collect();
    let forward: Vec<(u32, f32, f32)> = forward
        .iter()
        .enumerate()
        .map(|(i, &(j, ratio))| {
            #[allow(clippy::cast_possible_truncation)]
            let d = own(i as u32, j);
            (j, ratio, d)
        })
        .collect();
    finish(&forward, |j| backward[j as usize], config)
}

/// A source's nearest target, its ratio and squared distance.
type Forward = (u32, f32, f32);
/// A target's nearest source and squared distance.
type Backward = (u32, f32);

/// Descriptor dimensions above which a k-d tree is slower than a scan.
const KD_TREE_MAX_DIM: usize = 12;

/// Applies the mutual check and the ratio test. `forward[i]` is source
/// `i`'s nearest target, its ratio and squared distance; `backward(j)` is
/// target `j`'s nearest source and squared distance.
fn finish(
    forward: &[(u32, f32, f32)],
    backward: impl Fn(u32) -> (u32, f32),
    config: &MatchConfig,
) -> Vec<Match> {
    let mut matches: Vec<Match> = forward
        .iter()
        .enumerate()
        .filter_map(|(i, &(j, ratio, d2))| {
            #[allow(clippy::cast_possible_truncation)]
            let i = i as u32;
            if config.mutual {
                let (best, best_d2) = backward(j);
                if best != i && d2 > best_d2 {
                    return None;
                }
            }
            Some(Match {
                source: i,
                target: j,
                ratio,
            })
        })
        .collect();
    matches.sort_by(|a, b| a.ratio.total_cmp(&b.ratio).then(a.source.cmp(&b.source)));
    let passing = matches.partition_point(|m| m.ratio < config.ratio);
    matches.truncate(passing.max(config.min_matches.min(matches.len())));
    matches
}

/// Exhaustive nearest neighbours both ways, with squared distances as
/// `|a|² + |b|² − 2 a·b`: the target descriptors are stored dimension by
/// dimension so that the inner loop runs over contiguous targets and
/// vectorises. Returns, per source, (nearest target, ratio, squared
/// distance), and per target, (nearest source, squared distance).
fn brute_force<const D: usize>(
    source: &[[f32; D]],
    target: &[[f32; D]],
) -> (Vec<Forward>, Vec<Backward>) {
    let m = target.len();
    let mut columns = vec![0.0f32; D * m];
    for (j, t) in target.iter().enumerate() {
        for d in 0..D {
            columns[d * m + j] = t[d];
        }
    }
    let norms: Vec<f32> = target
        .iter()
        .map(|t| t.iter().map(|v| v * v).sum())
        .collect();
    const ROWS: usize = 64;
    let parts: Vec<(Vec<Forward>, Vec<Backward>)> = source
        .par_chunks(ROWS)
        .enumerate()
        .map(|(chunk, rows)| {
            let mut dist = vec![0.0f32; m];
            let mut best_back = vec![(u32::MAX, f32::INFINITY); m];
            let mut out = Vec::with_capacity(rows.len());
            for (r, a) in rows.iter().enumerate() {
                let na: f32 = a.iter().map(|v| v * v).sum();
                dist.copy_from_slice(&norms);
                for d in 0..D {
                    let w = -2.0 * a[d];
                    let col = &columns[d * m..(d + 1) * m];
                    for (x, c) in dist.iter_mut().zip(col) {
                        *x += w * c;
                    }
                }
                #[allow(clippy::cast_possible_truncation)]
                let i = (chunk * ROWS + r) as u32;
                let (mut b1, mut d1, mut d2) = (0u32, f32::INFINITY, f32::INFINITY);
                for (j, &x) in dist.iter().enumerate() {
                    let x = (x + na).max(0.0);
                    if x < d1 {
                        d2 = d1;
                        d1 = x;
                        #[allow(clippy::cast_possible_truncation)]
                        {
                            b1 = j as u32;
                        }
                    } else if x < d2 {
                        d2 = x;
                    }
                    if x < best_back[j].1 {
                        best_back[j] = (i, x);
                    }
                }
                let ratio = if d2.is_finite() && d2 > 0.0 {
                    (d1 / d2).sqrt()
                } else {
                    1.0
                };
                out.push((b1, ratio, d1));
            }
            (out, best_back)
        })
        .collect();
    let mut forward = Vec::with_capacity(source.len());
    let mut backward = vec![(u32::MAX, f32::INFINITY); m];
    for (f, b) in parts {
        forward.extend(f);
        for (slot, cand) in backward.iter_mut().zip(b) {
            // Lower distance wins; ties go to the lower source index, as a
            // sequential scan would.
            if cand.1 < slot.1 || (cand.1 == slot.1 && cand.0 < slot.0) {
                *slot = cand;
            }
        }
    }
    (forward, backward)
}

/// Scales each dimension of both descriptor sets by the inverse of its
/// spread over both (pooled median absolute deviation, falling back to the
/// standard deviation), so that no dimension dominates the distance.
pub fn normalise_pooled<const D: usize>(a: &mut [[f32; D]], b: &mut [[f32; D]]) {
    let n = a.len() + b.len();
    if n < 2 {
        return;
    }
    for dim in 0..D {
        let mut values: Vec<f32> = a.iter().chain(b.iter()).map(|d| d[dim]).collect();
        let mid = values.len() / 2;
        let median = *values.select_nth_unstable_by(mid, f32::total_cmp).1;
        let mut dev: Vec<f32> = values.iter().map(|v| (v - median).abs()).collect();
        let mad = *dev.select_nth_unstable_by(mid, f32::total_cmp).1;
        let scale = if mad > 0.0 {
            1.4826 * mad
        } else {
            #[allow(clippy::cast_precision_loss)]
            let nf = values.len() as f32;
            let mean = values.iter().sum::<f32>() / nf;
            (values.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / nf).sqrt()
        };
        if scale > 0.0 && scale.is_finite() {
            for d in a.iter_mut().chain(b.iter_mut()) {
                d[dim] /= scale;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratio_test_and_mutual_check() {
        // Source 0 has two equally close targets: ambiguous, ratio ~1.
        let source = vec![[0.0f32; 3], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]];
        let target = vec![
            [0.0f32, 1.0, 0.0],
            [0.0, -1.0, 0.0],
            [10.0, 0.1, 0.0],
            [20.1, 0.0, 0.0],
        ];
        let config = MatchConfig {
            min_matches: 0,
            ..MatchConfig::default()
        };
        let m = match_descriptors(&source, &target, &config);
        assert_eq!(m.len(), 2);
        assert!(m.iter().all(|m| m.source != 0));
        // With a minimum, the ambiguous one is added last.
        let m = match_descriptors(&source, &target, &MatchConfig::default());
        assert_eq!(m.len(), 3);
        assert_eq!(m[2].source, 0);
        // Non-finite descriptors: nothing, not a panic.
        let bad = vec![[f32::NAN; 3]];
        assert!(match_descriptors(&bad, &target, &config).is_empty());
        assert!(match_descriptors::<3>(&[], &target, &config).is_empty());
    }

    #[test]
    fn the_scan_agrees_with_a_naive_search_in_high_dimension() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut make = |n: usize| -> Vec<[f32; 20]> {
            (0..n)
                .map(|_| std::array::from_fn(|_| rng.random_range(0.0..10.0)))
                .collect()
        };
        let (a, b) = (make(300), make(250));
        let d2 = |x: &[f32; 20], y: &[f32; 20]| -> f32 {
            x.iter().zip(y).map(|(p, q)| (p - q) * (p - q)).sum()
        };
        let (forward, backward) = brute_force(&a, &b);
        for (i, x) in a.iter().enumerate() {
            let best = (0..b.len())
                .min_by(|&p, &q| d2(x, &b[p]).total_cmp(&d2(x, &b[q])))
                .unwrap();
            assert_eq!(forward[i].0 as usize, best);
            assert!((forward[i].2 - d2(x, &b[best])).abs() < 1e-2);
        }
        for (j, y) in b.iter().enumerate() {
            let best = (0..a.len())
                .min_by(|&p, &q| d2(y, &a[p]).total_cmp(&d2(y, &a[q])))
                .unwrap();
            assert_eq!(backward[j].0 as usize, best);
        }
    }

    #[test]
    fn pooled_normalisation_equalises_dimensions() {
        let mut a: Vec<[f32; 2]> = (0..100).map(|i| [i as f32, 1000.0 * i as f32]).collect();
        let mut b = a.clone();
        normalise_pooled(&mut a, &mut b);
        let spread = |d: usize| a[99][d] - a[0][d];
        assert!((spread(0) - spread(1)).abs() < 1e-3 * spread(0));
    }
}
