//! SOR in spatial tiles: the neighbour index, the largest structure SOR
//! builds (about 40 bytes a point), is built over one tile and its halo at
//! a time, so its memory follows the tile, not the part; and the kept set
//! is exactly the one [`super::statistical_outlier_removal`] keeps.
//!
//! Exactness: a point's `k` nearest neighbours found among its tile and
//! halo are its true nearest neighbours whenever the farthest of them is
//! no farther than the halo's boundary (nothing outside the box can be
//! nearer). Points that fail the test (isolated outliers, whose neighbours
//! are far away, and points at the edge of a sparse region) are searched
//! again with the halo doubled, until every point passes or the halo holds
//! the whole cloud. The `d_i` are then the same numbers, and the global
//! statistics and threshold run over them in point order as before, so the
//! same points are kept in every mode.
//!
//! ```
//! use mobiscan_algorithms::denoise::{statistical_outlier_removal, SorMode, SorParams};
//! use mobiscan_algorithms::denoise::tiled::{tiled_statistical_outlier_removal, TileOptions};
//! let mut points: Vec<[f32; 3]> = (0..4000).map(|i| [(i % 100) as f32 * 0.01, (i / 100) as f32 * 0.01, 0.0]).collect();
//! points.push([0.5, 0.2, 0.3]); // 30 cm above the sheet
//! let params = SorParams { k: 8, std_ratio: 1.0, mode: SorMode::Paper };
//! let whole = statistical_outlier_removal(&points, &params, &|_| {})?;
//! let tiles = TileOptions { tile_m: 0.25, halo_m: 0.02 };
//! let (tiled, stats) = tiled_statistical_outlier_removal(&points, &params, &tiles)?;
//! assert_eq!(tiled.kept, whole.kept);
//! assert!(stats.tiles > 1 && stats.widened_points >= 1);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::HashMap;

use serde::Serialize;

use super::auto::{AutoChoice, AutoSorConfig, choose};
use super::sor::{
    SorError, SorMode, SorOutcome, SorParams, classify, mean_distance, neighbours_queried, validate,
};
use crate::spatial::knn::{KdTreeSearch, NeighbourSearch, Real};

/// How the cloud is cut.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TileOptions {
    /// Edge of a (cubic) tile, m.
    pub tile_m: f64,
    /// Halo around a tile searched for neighbours at first, m (about a few
    /// times the point spacing; widened where needed).
    pub halo_m: f64,
}

impl Default for TileOptions {
    /// Half-metre tiles with a 2 cm halo: on a 1 mm scan a tile of a blade's
    /// skin holds about half a million points.
    fn default() -> Self {
        Self {
            tile_m: 0.5,
            halo_m: 0.02,
        }
    }
}

/// What the tiling did.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct TiledStats {
    /// Non-empty tiles.
    pub tiles: usize,
    /// Most points one index held (a tile with its halo).
    pub largest_index_points: usize,
    /// Points searched again with a wider halo.
    pub widened_points: usize,
    /// The widest halo any tile needed, m.
    pub widest_halo_m: f64,
}

type TileKey = (i64, i64, i64);

/// Every point's `d_i` under `mode`, tile by tile, equal to
/// [`super::sor::mean_neighbour_distances`] over the whole cloud.
///
/// # Errors
/// As [`super::statistical_outlier_removal`].
pub fn tiled_mean_distances<S: Real>(
    points: &[[S; 3]],
    params: &SorParams,
    options: &TileOptions,
) -> Result<(Vec<f64>, TiledStats), SorError> {
    validate(points.len(), params)?;
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !(positive(options.tile_m) && positive(options.halo_m)) {
        return Err(SorError::BadTiles(options.tile_m, options.halo_m));
    }
    let (lo, hi) = bounds(points);
    let tile = options.tile_m;
    let key_of = |p: &[S; 3]| -> TileKey {
        let c = |a: usize| {
            let v: f64 = p[a].into();
            #[allow(clippy::cast_possible_truncation)]
            let k = ((v - lo[a]) / tile).floor() as i64;
            k
        };
        (c(0), c(1), c(2))
    };
    let mut tiles: HashMap<TileKey, Vec<u32>> = HashMap::new();
    for (i, p) in points.iter().enumerate() {
        #[allow(clippy::cast_possible_truncation)]
        tiles.entry(key_of(p)).or_default().push(i as u32);
    }
    let mut keys: Vec<TileKey> = tiles.keys().copied().collect();
    keys.sort_unstable();
    let mut out = vec![f64::NAN; points.len()];
    let mut stats = TiledStats {
        tiles: keys.len(),
        ..TiledStats::default()
    };
    let queried = neighbours_queried(params.k, params.mode);
    let whole_cloud = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    // The first halo of a tile: the option, or twice the median distance
    // to the k-th neighbour seen so far if that is wider (a k the halo was
    // not sized for would otherwise send most points round again).
    let mut first_halo = options.halo_m;
    for key in &keys {
        let Some(own) = tiles.get(key) else { continue };
        let tile_lo = [
            lo[0] + tile * key_as_f64(key.0),
            lo[1] + tile * key_as_f64(key.1),
            lo[2] + tile * key_as_f64(key.2),
        ];
        let mut pending: Vec<u32> = own.clone();
        let mut halo = first_halo;
        let mut farthest_solved: Vec<f64> = Vec::new();
        loop {
            let region_lo = tile_lo.map(|c| c - halo);
            let region_hi = tile_lo.map(|c| c + tile + halo);
            // The tile's pending points first, then every other point of
            // the region (from the tiles the region touches).
            let mut local: Vec<[S; 3]> = pending.iter().map(|&i| points[i as usize]).collect();
            let first_pass = pending.len() == own.len();
            let mut take = |neighbour: &TileKey, members: &Vec<u32>| {
                if neighbour == key {
                    // Pending ones are already in; the others (solved)
                    // still count as neighbours. `pending` is ascending.
                    if !first_pass {
                        for &i in members {
                            if pending.binary_search(&i).is_err() {
                                local.push(points[i as usize]);
                            }
                        }
                    }
                    return;
                }
                for &i in members {
                    let p = points[i as usize];
                    if inside(&p, region_lo, region_hi) {
                        local.push(p);
                    }
                }
            };
            #[allow(clippy::cast_possible_truncation)]
            let reach = (halo / tile).ceil() as i64;
            let span = 2 * reach + 1;
            if usize::try_from(span.saturating_mul(span).saturating_mul(span))
                .is_ok_and(|lookups| lookups <= keys.len())
            {
                for dx in -reach..=reach {
                    for dy in -reach..=reach {
                        for dz in -reach..=reach {
                            let neighbour = (key.0 + dx, key.1 + dy, key.2 + dz);
                            if let Some(members) = tiles.get(&neighbour) {
                                take(&neighbour, members);
                            }
                        }
                    }
                }
            } else {
                // A halo wider than the tiles there are: visit the tiles.
                for neighbour in &keys {
                    let near = (neighbour.0 - key.0).abs() <= reach
                        && (neighbour.1 - key.1).abs() <= reach
                        && (neighbour.2 - key.2).abs() <= reach;
                    if let (true, Some(members)) = (near, tiles.get(neighbour)) {
                        take(neighbour, members);
                    }
                }
            }
            stats.largest_index_points = stats.largest_index_points.max(local.len());
            let reduce = |d2: &[S]| {
                let farthest: f64 = d2.last().map_or(f64::INFINITY, |&d| d.into());
                (mean_distance(params.mode, params.k, d2), farthest, d2.len())
            };
            let results = if first_pass {
                // Every point of the tile: the batch engine over the region.
                NeighbourSearch::build(&local)?.map_k_nearest(queried, reduce, &|_| {})?
            } else {
                // A few points against a wider region: one k-d tree query
                // each, not a batch over the whole region.
                KdTreeSearch::build(&local)?.map_k_nearest_of(
                    &local[..pending.len()],
                    queried,
                    reduce,
                )?
            };
            let covers_all = halo >= whole_cloud;
            let mut still: Vec<u32> = Vec::new();
            for (slot, &i) in pending.iter().enumerate() {
                let (d, farthest_sq, found) = results[slot];
                let p = points[i as usize];
                let margin = boundary_distance(&p, region_lo, region_hi, lo, hi);
                // A few rounding units of slack on the comparison.
                let exact = found >= queried.min(points.len())
                    && farthest_sq.sqrt() * (1.0 + 1e-9) + 1e-12 < margin;
                if exact || covers_all {
                    out[i as usize] = d;
                    farthest_solved.push(farthest_sq);
                } else {
                    still.push(i);
                }
            }
            stats.widest_halo_m = stats.widest_halo_m.max(halo);
            if still.is_empty() {
                if !farthest_solved.is_empty() {
                    let middle = farthest_solved.len() / 2;
                    let (_, median, _) =
                        farthest_solved.select_nth_unstable_by(middle, f64::total_cmp);
                    first_halo = first_halo
                        .max(2.0 * median.sqrt())
                        .min(whole_cloud.max(tile));
                }
                break;
            }
            stats.widened_points += still.len();
            pending = still;
            // Capped at the cloud's extent: the next pass then covers all
            // and accepts every point, which ends the loop.
            halo = (2.0 * halo).min(whole_cloud.max(tile));
        }
    }
    Ok((out, stats))
}

/// [`super::statistical_outlier_removal`] tile by tile: the same kept set, with
/// the neighbour index never larger than a tile and its halo.
///
/// # Errors
/// As [`super::statistical_outlier_removal`], or tiles that are not positive.
pub fn tiled_statistical_outlier_removal<S: Real>(
    points: &[[S; 3]],
    params: &SorParams,
    options: &TileOptions,
) -> Result<(SorOutcome, TiledStats), SorError> {
    let (d, stats) = tiled_mean_distances(points, params, options)?;
    Ok((classify(d, params), stats))
}

/// [`super::auto_parameters`] tile by tile: the same choice and the same
/// kept set.
///
/// # Errors
/// As [`super::auto_parameters`], or tiles that are not positive.
pub fn tiled_auto_parameters<S: Real>(
    points: &[[S; 3]],
    config: &AutoSorConfig,
    options: &TileOptions,
) -> Result<(AutoChoice, SorOutcome, TiledStats), SorError> {
    let params = SorParams {
        k: config.k,
        std_ratio: 0.0,
        mode: SorMode::Paper,
    };
    let (d, stats) = tiled_mean_distances(points, &params, options)?;
    let (choice, outcome) = choose(d, config);
    Ok((choice, outcome, stats))
}

#[allow(clippy::cast_precision_loss)]
fn key_as_f64(k: i64) -> f64 {
    k as f64
}

fn bounds<S: Real>(points: &[[S; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            let v: f64 = p[a].into();
            lo[a] = lo[a].min(v);
            hi[a] = hi[a].max(v);
        }
    }
    (lo, hi)
}

fn inside<S: Real>(p: &[S; 3], lo: [f64; 3], hi: [f64; 3]) -> bool {
    (0..3).all(|a| {
        let v: f64 = p[a].into();
        v >= lo[a] && v <= hi[a]
    })
}

/// How far `p` is from the nearest face of the region that has cloud
/// beyond it (a face outside the cloud's bounds hides nothing).
fn boundary_distance<S: Real>(
    p: &[S; 3],
    region_lo: [f64; 3],
    region_hi: [f64; 3],
    cloud_lo: [f64; 3],
    cloud_hi: [f64; 3],
) -> f64 {
    let mut nearest = f64::INFINITY;
    for a in 0..3 {
        let v: f64 = p[a].into();
        if region_lo[a] > cloud_lo[a] {
            nearest = nearest.min(v - region_lo[a]);
        }
        if region_hi[a] < cloud_hi[a] {
            nearest = nearest.min(region_hi[a] - v);
        }
    }
    nearest
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::denoise::{auto_parameters, statistical_outlier_removal};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A wavy 3 m × 1 m sheet at ~5 mm spacing, with clustered and isolated
    /// outliers, the densest clusters well off the surface.
    fn cloud() -> Vec<[f32; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut points = Vec::new();
        for i in 0..600 {
            for j in 0..200 {
                let (x, y) = (f64::from(i) * 0.005, f64::from(j) * 0.005);
                let z = 0.05 * (3.0 * x).sin() + rng.random_range(-2e-4..2e-4);
                #[allow(clippy::cast_possible_truncation)]
                points.push([x as f32, y as f32, z as f32]);
            }
        }
        for _ in 0..300 {
            #[allow(clippy::cast_possible_truncation)]
            points.push([
                rng.random_range(0.0..3.0_f64) as f32,
                rng.random_range(0.0..1.0_f64) as f32,
                rng.random_range(-0.3..0.3_f64) as f32,
            ]);
        }
        for _ in 0..20 {
            let c = [
                rng.random_range(0.0..3.0_f64),
                rng.random_range(0.0..1.0_f64),
                rng.random_range(0.05..0.2_f64),
            ];
            for _ in 0..12 {
                #[allow(clippy::cast_possible_truncation)]
                points.push([
                    (c[0] + rng.random_range(-3e-3..3e-3)) as f32,
                    (c[1] + rng.random_range(-3e-3..3e-3)) as f32,
                    (c[2] + rng.random_range(-3e-3..3e-3)) as f32,
                ]);
            }
        }
        points
    }

    #[test]
    fn tiles_keep_exactly_what_the_whole_cloud_keeps_in_every_mode() {
        let points = cloud();
        let f64_points: Vec<[f64; 3]> = points.iter().map(|p| p.map(f64::from)).collect();
        for (mode, k, n) in [
            (SorMode::Paper, 10, 1.0),
            (SorMode::Pcl, 50, 1.0),
            (SorMode::Open3d, 20, 2.0),
        ] {
            let params = SorParams {
                k,
                std_ratio: n,
                mode,
            };
            for tiles in [
                TileOptions {
                    tile_m: 0.3,
                    halo_m: 0.01,
                },
                TileOptions {
                    tile_m: 1.0,
                    halo_m: 0.05,
                },
            ] {
                let (whole, tiled, stats) = if mode == SorMode::Open3d {
                    let whole = statistical_outlier_removal(&f64_points, &params, &|_| {}).unwrap();
                    let (tiled, stats) =
                        tiled_statistical_outlier_removal(&f64_points, &params, &tiles).unwrap();
                    (whole, tiled, stats)
                } else {
                    let whole = statistical_outlier_removal(&points, &params, &|_| {}).unwrap();
                    let (tiled, stats) =
                        tiled_statistical_outlier_removal(&points, &params, &tiles).unwrap();
                    (whole, tiled, stats)
                };
                assert_eq!(
                    tiled.mean_distances, whole.mean_distances,
                    "{mode:?} {tiles:?}"
                );
                assert_eq!(tiled.kept, whole.kept, "{mode:?} {tiles:?}");
                assert_eq!(tiled.threshold.to_bits(), whole.threshold.to_bits());
                assert!(stats.tiles > 1, "{stats:?}");
                assert!(
                    stats.largest_index_points < points.len(),
                    "{mode:?} {tiles:?}: one index held the whole cloud ({stats:?})"
                );
                assert!(stats.widened_points > 0, "the outliers need a wider halo");
                // Most of the cloud never needs the halo widened.
                assert!(stats.widened_points < points.len() / 20, "{stats:?}");
            }
        }
    }

    #[test]
    fn tiled_auto_sor_chooses_and_keeps_the_same() {
        let points = cloud();
        let config = AutoSorConfig::default();
        let (choice, whole) = auto_parameters(&points, &config, &|_| {}).unwrap();
        let (tiled_choice, tiled, _) = tiled_auto_parameters(
            &points,
            &config,
            &TileOptions {
                tile_m: 0.4,
                halo_m: 0.01,
            },
        )
        .unwrap();
        assert_eq!(tiled_choice, choice);
        assert_eq!(tiled.kept, whole.kept);
    }

    #[test]
    fn tiles_that_are_not_positive_are_refused() {
        let points = cloud();
        let params = SorParams {
            k: 8,
            std_ratio: 1.0,
            mode: SorMode::Paper,
        };
        let bad = TileOptions {
            tile_m: 0.0,
            halo_m: 0.01,
        };
        assert!(matches!(
            tiled_statistical_outlier_removal(&points, &params, &bad),
            Err(SorError::BadTiles(..))
        ));
    }
}
