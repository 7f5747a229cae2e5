//! `sor-calibrate`: chooses the automatic SOR constants (k, z) on labelled
//! synthetic scans of the STL parts, and measures the choice against PCL's
//! and Open3D's fixed defaults by leave-one-part-out cross-validation.
//!
//! ```text
//! sor-calibrate [--points 150000] [--seed 1] [--min-preserved 0.995] [--json]
//! ```
//!
//! Each part is scaled to a 1 m bounding diagonal and scanned by the
//! simulated line scanner (`mobiscan_algorithms::synth`) from 14 views with
//! range noise, incidence dropouts, 1 % isolated outliers (in the beam, a few
//! spacings off the surface, anywhere in the box) and 1 % dust-cluster
//! points (clusters of 3–8). For every k in the grid the mean neighbour
//! distances are computed once; every z is then a threshold on them. The
//! objective is the mean F1 over the training parts, subject to keeping at
//! least `--min-preserved` of the surface points on every training part.

use std::path::Path;

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::json;

use mobiscan_algorithms::denoise::auto::{AutoSorConfig, CALIBRATED, Scores, choose, score};
use mobiscan_algorithms::denoise::sor::{SorMode, SorParams, classify, mean_neighbour_distances};
use mobiscan_algorithms::spatial::knn::NeighbourSearch;
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};
use mobiscan_shared::data::DataDir;
use mobiscan_tools::parts::load_part;

#[derive(Parser, Debug)]
#[command(about = "Calibrate and evaluate automatic SOR parameters")]
struct Args {
    /// Surface points per synthetic scan.
    #[arg(long, default_value_t = 150_000)]
    points: usize,
    /// Seed of the first part's scan (others follow).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Share of surface points every training part must keep.
    #[arg(long, default_value_t = 0.995)]
    min_preserved: f64,
    /// Print JSON instead of tables.
    #[arg(long)]
    json: bool,
}

const PARTS: &[&str] = &[
    "jigsaw_blade.stl",
    "jigsaw_bracket-3.stl",
    "jigsaw_fandisk.stl",
    "jigsaw_rocker.stl",
    "trimesh_1002_tray_bottom.stl",
    "trimesh_featuretype.stl",
];
const KS: &[usize] = &[6, 8, 10, 12, 16, 20, 24, 32, 48];

fn zs() -> Vec<f64> {
    (0..=42).map(|i| 1.5 + 0.25 * f64::from(i)).collect()
}

struct Part {
    name: String,
    /// scores[k index][z index]
    grid: Vec<Vec<Scores>>,
    pcl: Scores,
    open3d: Scores,
    points: usize,
    outliers: usize,
}

/// Scans one part (with labelled outliers) and scores every (k, z) of the
/// grid, and PCL's and Open3D's defaults, against the labels.
fn score_part(file: &str, path: &Path, args: &Args, index: u64, zs: &[f64]) -> Result<Part> {
    let mesh = load_part(path.to_str().context("non-UTF-8 path")?, Some(1.0))?;
    let scan = scan_mesh(
        &mesh,
        &ScanConfig {
            target_points: args.points,
            ..ScanConfig::default()
        },
        args.seed + index,
    )?;
    let labels = scan.outlier_mask();
    let search = NeighbourSearch::build(&scan.points)?;
    let mut grid = Vec::new();
    for &k in KS {
        let d = mean_neighbour_distances(&search, k, SorMode::Paper, &|_| {})?;
        let (median, spread) = mobiscan_algorithms::denoise::auto::robust_log_spread(&d);
        eprintln!(
            "  k={k}: median d {:.3e}, 1.4826 MAD of ln d {spread:.4}",
            median.exp()
        );
        let row = zs
            .iter()
            .map(|&z| {
                let (_, outcome) = choose(d.clone(), &AutoSorConfig { k, z, ..CALIBRATED });
                score(&outcome.kept, &labels)
            })
            .collect();
        grid.push(row);
    }
    let pcl = {
        let d = mean_neighbour_distances(&search, 50, SorMode::Pcl, &|_| {})?;
        score(
            &classify(
                d,
                &SorParams {
                    k: 50,
                    std_ratio: 1.0,
                    mode: SorMode::Pcl,
                },
            )
            .kept,
            &labels,
        )
    };
    let points64: Vec<[f64; 3]> = scan.points.iter().map(|p| p.map(f64::from)).collect();
    let open3d = {
        let search64 = NeighbourSearch::build(&points64)?;
        let d = mean_neighbour_distances(&search64, 20, SorMode::Open3d, &|_| {})?;
        score(
            &classify(
                d,
                &SorParams {
                    k: 20,
                    std_ratio: 2.0,
                    mode: SorMode::Open3d,
                },
            )
            .kept,
            &labels,
        )
    };
    eprintln!(
        "{file}: {} points, {} outliers",
        scan.points.len(),
        labels.iter().filter(|&&o| o).count()
    );
    Ok(Part {
        name: file.trim_end_matches(".stl").to_string(),
        grid,
        pcl,
        open3d,
        points: scan.points.len(),
        outliers: labels.iter().filter(|&&o| o).count(),
    })
}

fn main() -> Result<()> {
    let args = Args::parse();
    let data = DataDir::locate();
    let zs = zs();
    let mut parts = Vec::new();
    for (i, file) in PARTS.iter().enumerate() {
        let Some(path) = data.try_require(&format!("cad_models/{file}"))? else {
            bail!(
                "the calibration needs the STL parts in {}",
                data.root().display()
            );
        };
        parts.push(score_part(file, &path, &args, i as u64, &zs)?);
    }
    // Leave one part out: choose on the others, score on it.
    let mut held_out = Vec::new();
    for (h, part) in parts.iter().enumerate() {
        let training: Vec<&Part> = parts
            .iter()
            .enumerate()
            .filter(|&(i, _)| i != h)
            .map(|(_, p)| p)
            .collect();
        let (ki, zi) = best(&training, zs.len(), args.min_preserved)
            .context("no (k, z) keeps enough surface on the training parts")?;
        held_out.push((part, KS[ki], zs[zi], part.grid[ki][zi]));
    }
    let all: Vec<&Part> = parts.iter().collect();
    let (ki, zi) =
        best(&all, zs.len(), args.min_preserved).context("no (k, z) keeps enough surface")?;
    let chosen = (KS[ki], zs[zi]);
    if args.json {
        let rows: Vec<_> = held_out
            .iter()
            .map(|(p, k, z, s)| json!({"part": p.name, "points": p.points, "outliers": p.outliers, "auto": {"k": k, "z": z, "scores": s}, "pcl": p.pcl, "open3d": p.open3d}))
            .collect();
        println!(
            "{}",
            json!({"chosen": {"k": chosen.0, "z": chosen.1}, "shipped": CALIBRATED, "held_out": rows})
        );
        return Ok(());
    }
    println!(
        "Chosen on all six parts: k = {}, z = {} (shipped constants: k = {}, z = {})\n",
        chosen.0, chosen.1, CALIBRATED.k, CALIBRATED.z
    );
    println!(
        "| part (held out) | points | outliers | method | precision | recall | F1 | surface kept |"
    );
    println!("|---|---:|---:|---|---:|---:|---:|---:|");
    let mut sums = [[0.0f64; 4]; 3];
    for (p, k, z, s) in &held_out {
        for (m, (label, sc)) in [
            (format!("auto (k={k}, z={z})"), *s),
            ("PCL (50, 1.0)".into(), p.pcl),
            ("Open3D (20, 2.0)".into(), p.open3d),
        ]
        .into_iter()
        .enumerate()
        {
            println!(
                "| {} | {} | {} | {label} | {:.3} | {:.3} | {:.3} | {:.4} |",
                p.name, p.points, p.outliers, sc.precision, sc.recall, sc.f1, sc.preserved
            );
            for (slot, v) in sums[m]
                .iter_mut()
                .zip([sc.precision, sc.recall, sc.f1, sc.preserved])
            {
                *slot += v / held_out.len() as f64;
            }
        }
    }
    for (label, s) in ["auto (held out)", "PCL (50, 1.0)", "Open3D (20, 2.0)"]
        .iter()
        .zip(sums)
    {
        println!(
            "| **mean** | | | {label} | {:.3} | {:.3} | {:.3} | {:.4} |",
            s[0], s[1], s[2], s[3]
        );
    }
    Ok(())
}

/// The (k, z) grid cell with the best mean F1 among those keeping enough
/// surface on every part.
fn best(parts: &[&Part], nz: usize, min_preserved: f64) -> Option<(usize, usize)> {
    let mut best: Option<((usize, usize), f64)> = None;
    for ki in 0..KS.len() {
        for zi in 0..nz {
            let ok = parts
                .iter()
                .all(|p| p.grid[ki][zi].preserved >= min_preserved);
            if !ok {
                continue;
            }
            let f1 = parts.iter().map(|p| p.grid[ki][zi].f1).sum::<f64>() / parts.len() as f64;
            if best.is_none_or(|(_, b)| f1 > b) {
                best = Some(((ki, zi), f1));
            }
        }
    }
    best.map(|(cell, _)| cell)
}
