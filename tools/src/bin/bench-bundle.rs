//! `bench-bundle`: how the tracker-station bundle
//! ([`mobiscan_algorithms::bundle`]) scales with the cell, and how close it
//! gets to the truth, on simulated cells of growing length.
//!
//! ```text
//! bench-bundle [--seeds 10] [--json]
//! ```
//!
//! Each row is a cell of `5.2 m × stations` length (one tracker station per
//! 5.2 m of part, about 10 reference targets per station on the long
//! walls), simulated with the data-sheet tracker noise
//! (`TrackerUncertainty::default`) and nominals 2 mm off; the figures are
//! the worst station error over the seeds (the network put onto the true
//! targets), the mean σ₀ and the median solve time. No peer: the tools
//! users have for this (SpatialAnalyzer's USMN, PolyWorks' tracker
//! alignment) are closed and not on this machine.

use std::time::Instant;

use anyhow::Result;
use clap::Parser;
use serde_json::json;

use mobiscan_algorithms::bundle::{
    BundleOptions, SimOptions, simulate, solve, truth_aligned_errors,
};

#[derive(Parser, Debug)]
#[command(about = "Accuracy and time of the tracker-station bundle against cell size")]
struct Args {
    /// Simulated cells per row.
    #[arg(long, default_value_t = 10)]
    seeds: u64,
    /// One JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let mut rows = Vec::new();
    if !args.json {
        println!(
            "| stations | targets | cell length | observations | worst station error | σ₀ (mean) | solve (median) |"
        );
        println!("|---:|---:|---:|---:|---:|---:|---:|");
    }
    for stations in [3usize, 5, 10, 20, 40] {
        let targets = 10 * stations;
        let cell_length_m = 5.2 * stations as f64;
        let mut worst = (0f64, 0f64);
        let mut sigma0 = 0.0;
        let mut times = Vec::new();
        let mut observations = 0;
        for seed in 1..=args.seeds {
            let data = simulate(&SimOptions {
                seed,
                stations,
                targets,
                cell_length_m,
                ..SimOptions::default()
            })?;
            observations = data.input.observations.len();
            let t = Instant::now();
            let solution = solve(&data.input, &BundleOptions::default())?;
            times.push(t.elapsed().as_secs_f64());
            for e in truth_aligned_errors(&data, &solution) {
                worst.0 = worst.0.max(e.translation.vector.norm());
                worst.1 = worst.1.max(e.rotation.angle());
            }
            sigma0 += solution.sigma0 / args.seeds as f64;
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        if !args.json {
            println!(
                "| {stations} | {targets} | {cell_length_m:.0} m | {observations} | {:.1} µm / {:.2} µrad | {sigma0:.2} | {:.1} ms |",
                worst.0 * 1e6,
                worst.1 * 1e6,
                median * 1e3
            );
        }
        rows.push(json!({
            "stations": stations, "targets": targets, "cell_length_m": cell_length_m,
            "observations": observations, "worst_translation_m": worst.0,
            "worst_rotation_rad": worst.1, "sigma0": sigma0, "median_seconds": median,
        }));
    }
    if args.json {
        println!("{}", json!({ "seeds": args.seeds, "rows": rows }));
    }
    Ok(())
}
