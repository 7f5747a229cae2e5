//! `processing denoise IN OUT`: Statistical Outlier Removal.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::json;

use mobiscan_algorithms::denoise::{self, AutoSorConfig, SorMode, SorParams};
use mobiscan_algorithms::io::{self, Encoding, ReadOptions, WriteOptions};

use crate::progress_bar;

#[derive(Args, Debug)]
pub(crate) struct DenoiseArgs {
    /// Input cloud (.ply, .pcd, .xyz, .xyzn).
    input: PathBuf,
    /// Output cloud; its extension picks the format.
    output: PathBuf,
    /// Number of neighbours (default: 50 in pcl mode, 20 otherwise; with --auto, the calibrated 10).
    #[arg(long)]
    k: Option<usize>,
    /// Standard-deviation multiple n (default: 1.0 in pcl mode, 2.0 otherwise).
    #[arg(long, conflicts_with = "auto")]
    std_ratio: Option<f64>,
    /// Choose k and n automatically (robust threshold, calibrated constants).
    #[arg(long)]
    auto: bool,
    /// Which SOR definition to follow.
    #[arg(long, default_value = "paper", value_parser = ["paper", "pcl", "open3d"])]
    mode: String,
    /// Write the 0-based indices of kept points (among IN's finite points), one per line.
    #[arg(long)]
    kept_indices: Option<PathBuf>,
    /// Output body encoding.
    #[arg(long, default_value = "binary", value_parser = ["ascii", "binary", "binary-big-endian", "compressed"])]
    encoding: String,
    /// Print one JSON object with the figures on stdout.
    #[arg(long)]
    json: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

pub(crate) fn run(args: &DenoiseArgs) -> Result<()> {
    if let Some(threads) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .context("cannot set up worker threads")?;
    }
    let mode: SorMode = args.mode.parse().map_err(anyhow::Error::msg)?;
    if args.auto && mode != SorMode::Paper {
        bail!(
            "--auto chooses parameters for the paper's definition; drop --mode {}",
            args.mode
        );
    }
    let encoding = match args.encoding.as_str() {
        "ascii" => Encoding::Ascii,
        "binary-big-endian" => Encoding::BinaryBigEndian,
        "compressed" => Encoding::Compressed,
        _ => Encoding::Binary,
    };
    if io::CloudFormat::from_path(&args.output).is_none() {
        bail!(
            "{}: unknown output format (expected .ply, .pcd, .xyz or .xyzn)",
            args.output.display()
        );
    }
    let started = Instant::now();
    let loaded = io::read_cloud(
        &args.input,
        &ReadOptions {
            keep_f64: mode == SorMode::Open3d,
        },
    )?;
    let read_seconds = started.elapsed().as_secs_f64();
    let cloud = &loaded.cloud;
    let bar = progress_bar(
        cloud.len() as u64,
        !args.json || std::io::IsTerminal::is_terminal(&std::io::stderr()),
        "denoise",
    );
    let tick = |n: u64| bar.inc(n);
    let sor_started = Instant::now();
    let (params, outcome) = if args.auto {
        let mut config = AutoSorConfig::default();
        if let Some(k) = args.k {
            config.k = k;
        }
        let (choice, outcome) = denoise::auto_parameters(cloud.positions(), &config, &tick)
            .with_context(|| format!("{}: SOR failed", args.input.display()))?;
        (
            SorParams {
                k: choice.k,
                std_ratio: choice.std_ratio,
                mode,
            },
            outcome,
        )
    } else {
        let (default_k, default_ratio) = match mode {
            SorMode::Pcl => (50, 1.0),
            SorMode::Open3d => (20, 2.0),
            SorMode::Paper => (20, 2.0),
        };
        let params = SorParams {
            k: args.k.unwrap_or(default_k),
            std_ratio: args.std_ratio.unwrap_or(default_ratio),
            mode,
        };
        let outcome = match (&loaded.exact_positions, mode) {
            (Some(exact), SorMode::Open3d) => {
                denoise::statistical_outlier_removal(exact, &params, &tick)
            }
            _ => denoise::statistical_outlier_removal(cloud.positions(), &params, &tick),
        }
        .with_context(|| format!("{}: SOR failed", args.input.display()))?;
        (params, outcome)
    };
    bar.finish_and_clear();
    let sor_seconds = sor_started.elapsed().as_secs_f64();
    let write_started = Instant::now();
    let kept_cloud = cloud.select(&outcome.kept);
    io::write_cloud(&args.output, &kept_cloud, &WriteOptions { encoding })?;
    if let Some(path) = &args.kept_indices {
        write_indices(path, &outcome.kept)?;
    }
    let write_seconds = write_started.elapsed().as_secs_f64();
    let summary = json!({
        "input": args.input,
        "output": args.output,
        "points_in": cloud.len(),
        "points_out": outcome.kept.len(),
        "points_removed": cloud.len() - outcome.kept.len(),
        "non_finite_dropped": loaded.dropped_non_finite,
        "mode": mode,
        "auto": args.auto,
        "k": params.k,
        "std_ratio": params.std_ratio,
        "mean": outcome.mean,
        "stddev": outcome.stddev,
        "threshold": outcome.threshold,
        "seconds": sor_seconds,
        "seconds_by_stage": { "read": read_seconds, "sor": sor_seconds, "write": write_seconds },
        "threads": rayon::current_num_threads(),
    });
    if args.json {
        println!("{summary}");
    } else {
        eprintln!(
            "{}: kept {} of {} points ({} removed, {} non-finite dropped on read); k = {}, n = {:.4}, threshold {:.6} (mean {:.6}, sd {:.6}); SOR {:.3} s",
            args.output.display(),
            outcome.kept.len(),
            cloud.len(),
            cloud.len() - outcome.kept.len(),
            loaded.dropped_non_finite,
            params.k,
            params.std_ratio,
            outcome.threshold,
            outcome.mean,
            outcome.stddev,
            sor_seconds
        );
    }
    Ok(())
}

fn write_indices(path: &Path, kept: &[u32]) -> Result<()> {
    use std::io::Write;
    io::write_atomically(path, |out| {
        for i in kept {
            writeln!(out, "{i}")?;
        }
        Ok(())
    })
    .with_context(|| format!("{}: cannot write kept indices", path.display()))
}
