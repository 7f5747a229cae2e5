//! `bench-tiles`: time and peak memory of SOR over the whole cloud against
//! SOR in tiles ([`mobiscan_algorithms::denoise::tiled`]) as the part gets
//! longer, each run in a process of its own so its peak RSS is its own.
//!
//! ```text
//! bench-tiles [--sizes 1000000,4000000,10000000] [--k 10] [--json]
//! ```
//!
//! The cloud is a blade-like shell (a tube of 0.5 m radius at 1 mm point
//! spacing, growing in length with the point count, so 10 M points are a
//! 3.2 m long skin) with 0.5 % outliers 1–5 cm off the surface, generated
//! in the child itself. Both methods must keep the same points; the table
//! says so per row. The cloud (12 B a point) and the `d_i` (8 B) are in
//! memory either way; what the tiles bound is the neighbour index.

use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::{Value, json};

use mobiscan_algorithms::denoise::tiled::{TileOptions, tiled_statistical_outlier_removal};
use mobiscan_algorithms::denoise::{SorMode, SorParams, statistical_outlier_removal};

#[derive(Parser, Debug)]
#[command(about = "SOR whole against SOR in tiles: time and peak RSS against cloud size")]
struct Args {
    /// Cloud sizes (points), comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [1_000_000usize, 4_000_000, 10_000_000])]
    sizes: Vec<usize>,
    /// SOR's k.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// One JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
    /// Internal: run one measurement (`whole` or `tiled`) on `--points`.
    #[arg(long, hide = true)]
    child: Option<String>,
    /// Internal: the child's cloud size.
    #[arg(long, hide = true)]
    points: Option<usize>,
}

/// A deterministic blade-like shell of `n` points with 0.5 % outliers.
fn shell(n: usize) -> Vec<[f32; 3]> {
    let radius = 0.5;
    let spacing = 1e-3;
    let around = (2.0 * std::f64::consts::PI * radius / spacing).round();
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut uniform = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        #[allow(clippy::cast_precision_loss)]
        let u = (state >> 11) as f64 / (1u64 << 53) as f64;
        u
    };
    (0..n)
        .map(|i| {
            #[allow(clippy::cast_precision_loss)]
            let (ring, slot) = ((i as f64 / around).floor(), i as f64 % around);
            let angle = 2.0 * std::f64::consts::PI * (slot + 0.3 * uniform()) / around;
            let x = spacing * (ring + 0.3 * uniform());
            let off = if uniform() < 0.005 {
                0.01 + 0.04 * uniform()
            } else {
                1e-4 * (uniform() - 0.5)
            };
            let r = radius + off;
            #[allow(clippy::cast_possible_truncation)]
            let p = [x as f32, (r * angle.cos()) as f32, (r * angle.sin()) as f32];
            p
        })
        .collect()
}

fn child(method: &str, n: usize, k: usize) -> Result<()> {
    let points = shell(n);
    let params = SorParams {
        k,
        std_ratio: 1.0,
        mode: SorMode::Paper,
    };
    let started = Instant::now();
    let (kept, tiles) = match method {
        "whole" => (
            statistical_outlier_removal(&points, &params, &|_| {})?.kept,
            Value::Null,
        ),
        "tiled" => {
            let (outcome, stats) =
                tiled_statistical_outlier_removal(&points, &params, &TileOptions::default())?;
            (outcome.kept, serde_json::to_value(stats)?)
        }
        other => bail!("unknown method {other}"),
    };
    let seconds = started.elapsed().as_secs_f64();
    // A digest of the kept set, so the parent can compare the two methods.
    let digest = kept.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, &i| {
        (h ^ u64::from(i)).wrapping_mul(0x0100_0000_01b3)
    });
    println!(
        "{}",
        json!({
            "method": method,
            "points": n,
            "seconds": seconds,
            "kept": kept.len(),
            "digest": format!("{digest:016x}"),
            "peak_rss_mib": mobiscan_processing::memory::peak_rss_mib(),
            "tiles": tiles,
        })
    );
    Ok(())
}

fn main() -> Result<()> {
    let args = Args::parse();
    if let (Some(method), Some(n)) = (&args.child, args.points) {
        return child(method, n, args.k);
    }
    let me = std::env::current_exe().context("cannot find this binary")?;
    let mut rows = Vec::new();
    if !args.json {
        println!(
            "| points | whole: time | whole: peak RSS | tiled: time | tiled: peak RSS | tiled: largest index | same kept set |"
        );
        println!("|---:|---:|---:|---:|---:|---:|:--:|");
    }
    for &n in &args.sizes {
        let mut runs = Vec::new();
        for method in ["whole", "tiled"] {
            let out = Command::new(&me)
                .args(["--child", method, "--points", &n.to_string(), "--k"])
                .arg(args.k.to_string())
                .output()
                .with_context(|| format!("cannot run {}", me.display()))?;
            if !out.status.success() {
                bail!(
                    "{method} on {n} points failed: {}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            let v: Value = serde_json::from_slice(&out.stdout).context("child output")?;
            runs.push(v);
        }
        let same = runs[0]["digest"] == runs[1]["digest"] && runs[0]["kept"] == runs[1]["kept"];
        let f = |v: &Value, key: &str| v[key].as_f64().unwrap_or(f64::NAN);
        if !args.json {
            println!(
                "| {n} | {:.2} s | {:.0} MiB | {:.2} s | {:.0} MiB | {} | {} |",
                f(&runs[0], "seconds"),
                f(&runs[0], "peak_rss_mib"),
                f(&runs[1], "seconds"),
                f(&runs[1], "peak_rss_mib"),
                runs[1]["tiles"]["largest_index_points"],
                if same { "yes" } else { "NO" }
            );
        }
        rows.push(
            json!({ "points": n, "whole": runs[0], "tiled": runs[1], "same_kept_set": same }),
        );
        if !same {
            bail!("the tiled kept set differs from the whole cloud's at {n} points");
        }
    }
    if args.json {
        println!("{}", json!({ "rows": rows }));
    }
    Ok(())
}
