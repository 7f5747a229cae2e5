//! `demo`: the main job, end to end, with no files needed.
//!
//! Today it scans the built-in part (a 2 m wind-turbine blade section with
//! NACA profiles, twist and taper) with the simulated line scanner, removes
//! outliers with the automatic SOR parameters and writes the results; the
//! full mission (simulator, rt-control and processing as separate processes,
//! survey → plan → execute → inspect) replaces this as those parts land.
//! The last line printed is the output directory.
//!
//! ```text
//! demo [--out out/demo] [--points 400000] [--seed 1]
//! ```

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use serde_json::json;

use mobiscan_processing::cloud::PointCloud;
use mobiscan_processing::denoise::auto::{AutoSorConfig, auto_parameters, score};
use mobiscan_processing::io::{WriteOptions, write_atomically, write_cloud};
use mobiscan_processing::mesh::shapes::{BladeSpec, turbine_blade};
use mobiscan_processing::mesh::write_stl;
use mobiscan_processing::synth::{ScanConfig, scan_mesh};

#[derive(Parser, Debug)]
#[command(about = "Run the main mobiscan job on the built-in part")]
struct Args {
    /// Output directory.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// About how many surface points to scan.
    #[arg(long, default_value_t = 400_000)]
    points: usize,
    /// Seed of the simulated scan.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn main() -> Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let started = Instant::now();
    let part = turbine_blade(&BladeSpec::default());
    write_stl(args.out.join("part.stl"), &part).context("cannot write the part")?;
    eprintln!(
        "scanning the built-in blade section ({} triangles) ...",
        part.triangles().len()
    );
    let scan = scan_mesh(
        &part,
        &ScanConfig {
            target_points: args.points,
            ..ScanConfig::default()
        },
        args.seed,
    )?;
    let raw = PointCloud::from_positions(scan.points.clone());
    write_cloud(args.out.join("scan.ply"), &raw, &WriteOptions::default())?;
    eprintln!(
        "denoising {} points with automatic SOR parameters ...",
        raw.len()
    );
    let (choice, outcome) = auto_parameters(raw.positions(), &AutoSorConfig::default(), &|_| {})?;
    let clean = raw.select(&outcome.kept);
    write_cloud(args.out.join("clean.ply"), &clean, &WriteOptions::default())?;
    let scores = score(&outcome.kept, &scan.outlier_mask());
    let summary = json!({
        "part": "built-in turbine blade section (2 m span, NACA 4-digit profiles, taper, twist)",
        "points_scanned": raw.len(),
        "outliers_injected": scan.labels.iter().filter(|l| l.is_outlier()).count(),
        "points_kept": clean.len(),
        "sor": choice,
        "outlier_precision": scores.precision,
        "outlier_recall": scores.recall,
        "surface_kept": scores.preserved,
        "seconds": started.elapsed().as_secs_f64(),
    });
    let text = serde_json::to_string_pretty(&summary)?;
    write_atomically(&args.out.join("summary.json"), |out| {
        std::io::Write::write_all(out, text.as_bytes())
    })
    .context("cannot write summary.json")?;
    eprintln!(
        "kept {} of {} points (k = {}, n = {:.3}); outliers found {:.1} %, surface kept {:.2} %",
        clean.len(),
        raw.len(),
        choice.k,
        choice.std_ratio,
        100.0 * scores.recall,
        100.0 * scores.preserved
    );
    println!("{}", args.out.display());
    Ok(())
}
