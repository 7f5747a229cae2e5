//! In-process SOR timing by stage, for tuning the neighbour engine.
//!
//! ```text
//! cargo bench -p mobiscan-algorithms --bench sor -- CLOUD [MODE K N] [--repeats R] [--check]
//! ```
//!
//! Prints, per repeat, the seconds spent indexing, searching and
//! classifying (the same stages `processing denoise` times as one), and the
//! number kept. `--check` also runs the plain kiddo engine on the same
//! points and compares every point's `d_i` bit for bit.

use std::time::Instant;

use anyhow::{Context, Result, bail};

use mobiscan_algorithms::denoise::sor::{
    SorMode, SorParams, classify, mean_neighbour_distances_with_stats,
};
use mobiscan_algorithms::io::{ReadOptions, read_cloud};
use mobiscan_algorithms::spatial::knn::{KdTreeSearch, NeighbourSearch, Real};

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let check = args.iter().any(|a| a == "--check");
    args.retain(|a| a != "--check");
    let mut repeats = 3;
    if let Some(at) = args.iter().position(|a| a == "--repeats") {
        repeats = args
            .get(at + 1)
            .context("--repeats needs a number")?
            .parse()
            .context("--repeats needs a number")?;
        args.drain(at..=at + 1);
    }
    let Some(path) = args.first() else {
        bail!("usage: sor CLOUD [MODE K N] [--repeats R] [--check]");
    };
    let mode: SorMode = args
        .get(1)
        .map_or("open3d", String::as_str)
        .parse()
        .map_err(anyhow::Error::msg)?;
    let k: usize = args.get(2).map_or(Ok(20), |v| v.parse())?;
    let std_ratio: f64 = args.get(3).map_or(Ok(2.0), |v| v.parse())?;
    let params = SorParams { k, std_ratio, mode };
    let loaded = read_cloud(
        std::path::Path::new(path),
        &ReadOptions {
            keep_f64: mode == SorMode::Open3d,
        },
    )?;
    match (&loaded.exact_positions, mode) {
        (Some(exact), SorMode::Open3d) => run(exact, &params, repeats, check),
        _ => run(loaded.cloud.positions(), &params, repeats, check),
    }
}

fn run<S: Real>(points: &[[S; 3]], params: &SorParams, repeats: usize, check: bool) -> Result<()> {
    println!(
        "{} points, {:?} k={} n={}, {} threads",
        points.len(),
        params.mode,
        params.k,
        params.std_ratio,
        rayon::current_num_threads()
    );
    let mut last = Vec::new();
    for _ in 0..repeats {
        let started = Instant::now();
        let search = NeighbourSearch::build(points)?;
        let built = started.elapsed().as_secs_f64();
        let (d, stats) =
            mean_neighbour_distances_with_stats(&search, params.k, params.mode, &|_| {})?;
        let searched = started.elapsed().as_secs_f64();
        let outcome = classify(d, params);
        let total = started.elapsed().as_secs_f64();
        let b = search.build_stats();
        println!(
            "index {built:.3} s (sort {:.3}, reorder {:.3})  search {:.3} s (leaves {:.3}, redo {:.3} for {} points ({} unbounded, {} searched), scatter {:.3}; {} leaves, {:.0} candidates per point)  classify {:.3} s  total {total:.3} s  kept {}",
            b.sort_s,
            b.reorder_s,
            searched - built,
            stats.leaf_pass_s,
            stats.redo_pass_s,
            stats.redone,
            stats.redone_unbounded,
            stats.redone_searched,
            stats.scatter_s,
            stats.leaves,
            stats.candidates_per_point,
            total - searched,
            outcome.kept.len()
        );
        last = outcome.mean_distances;
    }
    if check {
        let started = Instant::now();
        let plain = KdTreeSearch::build(points)?;
        let d = plain.map_k_nearest(
            if params.mode == SorMode::Open3d {
                params.k
            } else {
                params.k + 1
            },
            |d2| d2.iter().map(|&v| Into::<f64>::into(v)).sum::<f64>(),
            &|_| {},
        )?;
        let fast = NeighbourSearch::build(points)?.map_k_nearest(
            if params.mode == SorMode::Open3d {
                params.k
            } else {
                params.k + 1
            },
            |d2| d2.iter().map(|&v| Into::<f64>::into(v)).sum::<f64>(),
            &|_| {},
        )?;
        let differ = d.iter().zip(&fast).filter(|(a, b)| a != b).count();
        println!(
            "kiddo engine {:.3} s; {differ} of {} points differ in their squared neighbour distances",
            started.elapsed().as_secs_f64(),
            d.len()
        );
        if differ > 0 {
            bail!("the engines disagree on {differ} points");
        }
        let _ = last;
    }
    Ok(())
}
