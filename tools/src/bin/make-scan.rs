//! `make-scan`: a seeded synthetic scan of a part, with labelled outliers.
//!
//! ```text
//! make-scan --part blade --points 1000000 --seed 1 --out scan.ply [--labels labels.txt]
//! make-scan --part path/to/part.stl --diagonal 1.0 --points 200000 --out scan.pcd
//! ```

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{WriteOptions, write_atomically, write_cloud};
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};
use mobiscan_tools::parts::load_part;

#[derive(Parser, Debug)]
#[command(about = "Write a seeded synthetic scan of a part with labelled outliers")]
struct Args {
    /// `blade` (the built-in turbine blade section) or an STL file.
    #[arg(long, default_value = "blade")]
    part: String,
    /// Scale an STL part so its bounding-box diagonal is this long (metres).
    #[arg(long)]
    diagonal: Option<f64>,
    /// About how many surface points.
    #[arg(long, default_value_t = 1_000_000)]
    points: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Isolated outliers per surface point.
    #[arg(long, default_value_t = 0.01)]
    isolated_rate: f64,
    /// Dust-cluster points per surface point.
    #[arg(long, default_value_t = 0.01)]
    dust_rate: f64,
    /// Output cloud.
    #[arg(long)]
    out: PathBuf,
    /// Also write one label per point (surface, air, near, far, dust).
    #[arg(long)]
    labels: Option<PathBuf>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let mesh = load_part(&args.part, args.diagonal)?;
    let config = ScanConfig {
        target_points: args.points,
        isolated_rate: args.isolated_rate,
        dust_rate: args.dust_rate,
        ..ScanConfig::default()
    };
    let scan = scan_mesh(&mesh, &config, args.seed).context("cannot scan the part")?;
    let cloud = PointCloud::from_positions(scan.points.clone());
    write_cloud(&args.out, &cloud, &WriteOptions::default())?;
    if let Some(path) = &args.labels {
        write_atomically(path, |out| {
            for label in &scan.labels {
                writeln!(out, "{}", format!("{label:?}").to_lowercase())?;
            }
            Ok(())
        })
        .with_context(|| format!("{}: cannot write labels", path.display()))?;
    }
    let outliers = scan.labels.iter().filter(|l| l.is_outlier()).count();
    eprintln!(
        "{}: {} points ({} outliers), spacing {:.3} mm, noise sigma {:.3} mm",
        args.out.display(),
        scan.points.len(),
        outliers,
        scan.spacing * 1e3,
        scan.noise_sigma * 1e3
    );
    Ok(())
}
