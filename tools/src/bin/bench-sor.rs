//! `bench-sor`: Statistical Outlier Removal, mobiscan against Open3D and PCL,
//! side by side in one run, on the real scans and on seeded synthetic clouds
//! of 1 M and 10 M points.
//!
//! ```text
//! bench-sor [--sizes 1000000,10000000] [--repeats 3] [--json] [--skip-real]
//!           [--only "bun000,blade 1M"] [--peers open3d,pcl] [--generate-only]
//! ```
//!
//! `--only` and `--peers` split the table into several shorter runs (each
//! row still times mobiscan and its peer back to back in one run).
//!
//! Each tool runs as its own process on the same file (binary PCD, so every
//! reader sees the same `f32` values). Times are the SOR call alone (each
//! tool's own timer: mobiscan's `seconds`, Open3D's `remove_statistical_outlier`,
//! PCL's `[done, X ms]`), the median of the repeats; peak memory is the whole
//! process's maximum resident set (from `/usr/bin/time`). Agreement is the
//! kept set compared point for point: mobiscan `--mode open3d` against
//! Open3D with Open3D's defaults (k = 20, n = 2), `--mode pcl` against PCL
//! with PCL's (k = 50, n = 1).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};
use clap::Parser;
use serde_json::{Value, json};

use mobiscan_algorithms::cloud::PointCloud;
use mobiscan_algorithms::io::{ReadOptions, WriteOptions, read_cloud, write_cloud};
use mobiscan_algorithms::mesh::shapes::{BladeSpec, turbine_blade};
use mobiscan_algorithms::synth::{ScanConfig, scan_mesh};
use mobiscan_shared::data::DataDir;

#[derive(Parser, Debug)]
#[command(about = "SOR benchmark: mobiscan vs Open3D vs PCL")]
struct Args {
    /// Synthetic cloud sizes (points).
    #[arg(long, value_delimiter = ',', default_value = "1000000,10000000")]
    sizes: Vec<usize>,
    /// Timed repeats per tool (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Skip the real scans.
    #[arg(long)]
    skip_real: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Where generated clouds are cached.
    #[arg(long, default_value = "target/bench-data")]
    cache: PathBuf,
    /// Run only these datasets (names as in the table, e.g. `bun000,blade 1M`;
    /// default all), so that a long table can be measured in several runs.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Run only these peers' rows (`open3d`, `pcl`; default both).
    #[arg(long, value_delimiter = ',', default_value = "open3d,pcl")]
    peers: Vec<String>,
    /// Write the cached clouds and stop (no timing).
    #[arg(long)]
    generate_only: bool,
}

const REAL: &[&str] = &[
    "stanford_bunny_scans/bun000.ply",
    "pcl_scenes/table_scene_mug_stereo_textured.pcd",
    "pcl_scenes/office1.pcd",
    "pcl_scenes/room_scan1.pcd",
];

struct Run {
    seconds: f64,
    peak_mb: f64,
    kept: Vec<[f32; 3]>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.cache)
        .with_context(|| format!("cannot create {}", args.cache.display()))?;
    let processing = sibling_binary("processing")?;
    let have_open3d = Command::new("python3")
        .args(["-c", "import open3d"])
        .output()
        .is_ok_and(|o| o.status.success());
    let have_pcl = Command::new("pcl_outlier_removal").output().is_ok();
    let have_time = Path::new("/usr/bin/time").exists();
    if !have_open3d {
        eprintln!("SKIP Open3D: not installed (pip install open3d-cpu)");
    }
    if !have_pcl {
        eprintln!("SKIP PCL: pcl_outlier_removal not installed (apt-get install pcl-tools)");
    }
    if !have_time {
        eprintln!("note: /usr/bin/time missing (apt-get install time); peak memory not measured");
    }
    let mut datasets: Vec<(String, PathBuf)> = Vec::new();
    if !args.skip_real {
        let data = DataDir::locate();
        for file in REAL {
            if let Some(path) = data.try_require(file)? {
                let cloud = read_cloud(&path, &ReadOptions::default())?.cloud;
                let name = Path::new(file)
                    .file_stem()
                    .map_or_else(|| (*file).to_string(), |s| s.to_string_lossy().into_owned());
                let pcd = args.cache.join(format!("{name}.pcd"));
                write_cloud(&pcd, &cloud, &WriteOptions::default())?;
                datasets.push((name, pcd));
            }
        }
    }
    for &size in &args.sizes {
        let path = args.cache.join(format!("blade_{size}.pcd"));
        if !path.exists() {
            eprintln!("generating {} ...", path.display());
            let scan = scan_mesh(
                &turbine_blade(&BladeSpec::default()),
                &ScanConfig {
                    target_points: size,
                    ..ScanConfig::default()
                },
                7,
            )?;
            write_cloud(
                &path,
                &PointCloud::from_positions(scan.points),
                &WriteOptions::default(),
            )?;
        }
        datasets.push((format!("blade {}", human(size)), path));
    }
    if args.generate_only {
        return Ok(());
    }
    if !args.only.is_empty() {
        datasets.retain(|(name, _)| args.only.iter().any(|o| o == name));
        if datasets.is_empty() {
            bail!("--only {:?} matches no dataset", args.only);
        }
    }
    let mut rows = Vec::new();
    for (name, path) in &datasets {
        let cloud = read_cloud(path, &ReadOptions::default())?.cloud;
        eprintln!("{name}: {} points", cloud.len());
        for (peer, mode, k, ratio) in [
            ("open3d", "open3d", 20usize, 2.0f64),
            ("pcl", "pcl", 50, 1.0),
        ] {
            if !args.peers.iter().any(|p| p == peer) {
                continue;
            }
            let ours = median_of(args.repeats, || {
                run_ours(&processing, path, mode, k, ratio, &cloud, &args.cache)
            })?;
            let theirs = match peer {
                "open3d" if have_open3d => Some(median_of(args.repeats, || {
                    run_open3d(path, k, ratio, &cloud, &args.cache)
                })?),
                "pcl" if have_pcl => Some(median_of(args.repeats, || {
                    run_pcl(path, k, ratio, &args.cache)
                })?),
                _ => None,
            };
            let row = json!({
                "dataset": name,
                "points": cloud.len(),
                "peer": peer,
                "k": k,
                "std_ratio": ratio,
                "mobiscan_seconds": ours.seconds,
                "mobiscan_peak_mb": ours.peak_mb,
                "peer_seconds": theirs.as_ref().map(|t| t.seconds),
                "peer_peak_mb": theirs.as_ref().map(|t| t.peak_mb),
                "speedup": theirs.as_ref().map(|t| t.seconds / ours.seconds),
                "kept": ours.kept.len(),
                "identical": theirs.as_ref().map(|t| t.kept == ours.kept),
            });
            eprintln!("  {row}");
            rows.push(row);
        }
    }
    if args.json {
        println!(
            "{}",
            json!({ "threads": rayon::current_num_threads(), "rows": rows })
        );
    } else {
        print_table(&rows);
    }
    Ok(())
}

fn human(n: usize) -> String {
    if n >= 1_000_000 && n.is_multiple_of(1_000_000) {
        format!("{}M", n / 1_000_000)
    } else {
        n.to_string()
    }
}

/// Runs `run` `repeats` times and keeps the run with the median time (the
/// machine is shared: the median resists one slow or lucky run) and the
/// highest peak memory of all.
fn median_of(repeats: usize, mut run: impl FnMut() -> Result<Run>) -> Result<Run> {
    let mut runs = Vec::new();
    for _ in 0..repeats.max(1) {
        runs.push(run()?);
    }
    let peak_mb = runs.iter().map(|r| r.peak_mb).fold(0.0, f64::max);
    runs.sort_by(|a, b| a.seconds.total_cmp(&b.seconds));
    let middle = runs.len() / 2;
    let median = runs.into_iter().nth(middle).context("no runs")?;
    Ok(Run { peak_mb, ..median })
}

/// The path of another binary built beside this one.
fn sibling_binary(name: &str) -> Result<PathBuf> {
    let me = std::env::current_exe()?;
    let path = me.with_file_name(name);
    if !path.exists() {
        bail!(
            "{} not found: build it with `cargo build --release --workspace --bins`",
            path.display()
        );
    }
    Ok(path)
}

/// Runs `command` under `/usr/bin/time` when available; returns stdout,
/// stderr and the peak resident set in MB.
fn measured(mut command: Command, cache: &Path) -> Result<(String, String, f64)> {
    let time_out = cache.join("time.txt");
    let mut wrapped = if Path::new("/usr/bin/time").exists() {
        let mut w = Command::new("/usr/bin/time");
        w.args(["-f", "%M", "-o"])
            .arg(&time_out)
            .arg(command.get_program())
            .args(command.get_args());
        w
    } else {
        std::mem::replace(&mut command, Command::new("true"))
    };
    let output = wrapped.output().context("cannot start benchmark process")?;
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    if !output.status.success() {
        bail!("{:?} failed: {stderr}", wrapped.get_program());
    }
    let peak_kb: f64 = std::fs::read_to_string(&time_out)
        .ok()
        .and_then(|t| t.trim().lines().last().and_then(|l| l.trim().parse().ok()))
        .unwrap_or(0.0);
    Ok((stdout, stderr, peak_kb / 1024.0))
}

fn read_indices(path: &Path) -> Result<Vec<u32>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            l.trim()
                .parse::<u32>()
                .with_context(|| format!("{}: bad index {l:?}", path.display()))
        })
        .collect()
}

fn run_ours(
    processing: &Path,
    input: &Path,
    mode: &str,
    k: usize,
    ratio: f64,
    cloud: &PointCloud,
    cache: &Path,
) -> Result<Run> {
    let kept = cache.join("ours-kept.txt");
    let mut command = Command::new(processing);
    command
        .arg("denoise")
        .arg(input)
        .arg(cache.join("ours-out.pcd"));
    command
        .args([
            "--mode",
            mode,
            "--k",
            &k.to_string(),
            "--std-ratio",
            &ratio.to_string(),
            "--json",
            "--kept-indices",
        ])
        .arg(&kept);
    let (stdout, _, peak_mb) = measured(command, cache)?;
    let summary: Value =
        serde_json::from_str(stdout.trim()).context("processing printed no JSON")?;
    let seconds = summary["seconds"].as_f64().context("no seconds in JSON")?;
    Ok(Run {
        seconds,
        peak_mb,
        kept: cloud.select(&read_indices(&kept)?).positions().to_vec(),
    })
}

fn run_open3d(input: &Path, k: usize, ratio: f64, cloud: &PointCloud, cache: &Path) -> Result<Run> {
    let kept = cache.join("open3d-kept.txt");
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("peers")
        .join("open3d_sor.py");
    let mut command = Command::new("python3");
    command
        .arg(script)
        .arg(input)
        .arg(k.to_string())
        .arg(ratio.to_string())
        .arg(&kept)
        .arg("1");
    let (stdout, _, peak_mb) = measured(command, cache)?;
    let summary: Value = serde_json::from_str(stdout.trim().lines().last().unwrap_or(""))
        .context("open3d script printed no JSON")?;
    let seconds = summary["seconds"].as_f64().context("no seconds")?;
    Ok(Run {
        seconds,
        peak_mb,
        kept: cloud.select(&read_indices(&kept)?).positions().to_vec(),
    })
}

fn run_pcl(input: &Path, k: usize, ratio: f64, cache: &Path) -> Result<Run> {
    let out = cache.join("pcl-out.pcd");
    let mut command = Command::new("pcl_outlier_removal");
    command.arg(input).arg(&out).args([
        "-method",
        "statistical",
        "-mean_k",
        &k.to_string(),
        "-std_dev_mul",
        &ratio.to_string(),
    ]);
    let (stdout, stderr, peak_mb) = measured(command, cache)?;
    // The tool prints "[done, 1234.5 ms : N points]" after loading and after
    // filtering; the second is the filter.
    let text = format!("{stdout}{stderr}");
    let times: Vec<f64> = text
        .split("[done, ")
        .skip(1)
        .filter_map(|rest| rest.split(" ms").next()?.trim().parse::<f64>().ok())
        .collect();
    let ms = times
        .get(1)
        .copied()
        .context("cannot find PCL's filter time")?;
    let kept = read_cloud(&out, &ReadOptions::default())?
        .cloud
        .positions()
        .to_vec();
    Ok(Run {
        seconds: ms / 1000.0,
        peak_mb,
        kept,
    })
}

fn print_table(rows: &[Value]) {
    println!(
        "| data | points | peer (k, n) | mobiscan s | peer s | speed-up | identical kept set | mobiscan peak MB | peer peak MB |"
    );
    println!("|---|---:|---|---:|---:|---:|---|---:|---:|");
    for r in rows {
        let f = |v: &Value, d: usize| {
            v.as_f64()
                .map_or_else(|| "–".to_string(), |x| format!("{x:.d$}"))
        };
        println!(
            "| {} | {} | {} ({}, {}) | {} | {} | {} | {} | {} | {} |",
            r["dataset"].as_str().unwrap_or(""),
            r["points"],
            r["peer"].as_str().unwrap_or(""),
            r["k"],
            r["std_ratio"],
            f(&r["mobiscan_seconds"], 3),
            f(&r["peer_seconds"], 3),
            f(&r["speedup"], 1) + if r["speedup"].is_null() { "" } else { "×" },
            r["identical"]
                .as_bool()
                .map_or("–", |b| if b { "yes" } else { "NO" }),
            f(&r["mobiscan_peak_mb"], 0),
            f(&r["peer_peak_mb"], 0),
        );
    }
}
