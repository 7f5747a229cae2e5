//! `bench-control`: control-cycle jitter of rt-control at its configured
//! rate (500 Hz), idle and with every core loaded by a processing-like
//! workload (k-d tree builds and k-nearest-neighbour queries over a point
//! cloud, on all cores through rayon), against the free-running simulator.
//!
//! Jitter is the wake-up latency of each cycle: actual start minus its
//! absolute deadline. Beside each rt-control run the table gives the
//! machine's own jitter in the same conditions: a bare thread that only
//! sleeps to absolute 2 ms deadlines (`clock_nanosleep(TIMER_ABSTIME)`,
//! SCHED_FIFO at rt-control's priority unless `--no-rt`, as `cyclictest`
//! does), so what rt-control adds to the host is told apart from what the
//! host does. Printed as a table, or one JSON object with `--json`.
//!
//! ```text
//! bench-control [--seconds 10] [--config config/robot.yaml] [--no-rt] [--json]
//! ```

use anyhow::{Result, bail};
use clap::Parser;
use mobiscan_algorithms::spatial::knn::KdTreeSearch;
use mobiscan_tools::launch::{Running, SimLaunch, SimRig};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "bench-control",
    about = "rt-control cycle jitter, idle and under a processing-like load"
)]
struct Cli {
    /// Seconds per scenario.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Robot configuration.
    #[arg(long, default_value = "config/robot.yaml")]
    config: PathBuf,
    /// Run rt-control without SCHED_FIFO/mlockall/affinity.
    #[arg(long)]
    no_rt: bool,
    /// Points in the load's cloud.
    #[arg(long, default_value_t = 200_000)]
    load_points: usize,
    /// One JSON object on stdout.
    #[arg(long)]
    json: bool,
}

/// Repeated k-d tree build + 16-NN over a pseudo-random cloud until `stop`.
fn load(stop: &AtomicBool, rounds: &AtomicU64, n: usize) {
    let mut s = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let points: Vec<[f64; 3]> = (0..n)
        .map(|_| [next() * 10.0, next() * 10.0, next() * 0.5])
        .collect();
    while !stop.load(Ordering::Relaxed) {
        if let Ok(tree) = KdTreeSearch::<f64>::build(&points) {
            let _ = tree.map_k_nearest(16, |d: &[f64]| d.iter().sum::<f64>(), &|_| {});
        }
        rounds.fetch_add(1, Ordering::Relaxed);
    }
}

/// The processing-like load on every core, while a scenario runs.
struct Background {
    stop: Arc<AtomicBool>,
    rounds: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Background {
    /// Starts the load (when `loaded`) and lets it reach full occupancy.
    fn start(loaded: bool, points: usize) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let rounds = Arc::new(AtomicU64::new(0));
        let thread = loaded.then(|| {
            let (s, r) = (stop.clone(), rounds.clone());
            std::thread::spawn(move || load(&s, &r, points))
        });
        if loaded {
            std::thread::sleep(Duration::from_millis(500));
        }
        Self {
            stop,
            rounds,
            thread,
        }
    }

    /// Stops the load; returns the rounds it completed.
    fn finish(self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.thread {
            let _ = h.join();
        }
        self.rounds.load(Ordering::Relaxed)
    }
}

/// rt-control's SCHED_FIFO priority (`config/robot.yaml`, `cycle.rt_priority`).
const RT_PRIORITY: i32 = 80;

/// The machine's own wake-up latency: a thread that does nothing but sleep
/// to absolute deadlines every `period`, for `seconds`. Returns the sorted
/// latencies in ns and whether SCHED_FIFO was granted.
fn baseline_latencies(seconds: f64, period: Duration, fifo: bool) -> (Vec<u64>, bool) {
    let handle = std::thread::spawn(move || {
        let mut granted = false;
        if fifo {
            let param = libc::sched_param {
                sched_priority: RT_PRIORITY,
            };
            // SAFETY: plain syscall on the calling thread with a valid param.
            granted = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0;
        }
        let now = mobiscan_shared::clock::monotonic_ns;
        let period_ns = period.as_nanos() as u64;
        let cycles = (seconds * 1e9 / period_ns as f64) as usize;
        let mut latencies = Vec::with_capacity(cycles);
        let mut deadline = now() + period_ns;
        for _ in 0..cycles {
            let ts = libc::timespec {
                tv_sec: (deadline / 1_000_000_000) as libc::time_t,
                tv_nsec: (deadline % 1_000_000_000) as libc::c_long,
            };
            // SAFETY: valid timespec; a signal interrupting the sleep only
            // makes this cycle's latency negative-clamped below.
            unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            latencies.push(now().saturating_sub(deadline));
            deadline += period_ns;
        }
        latencies.sort_unstable();
        (latencies, granted)
    });
    handle.join().unwrap_or_default()
}

fn percentile(sorted: &[u64], q: f64) -> Option<u64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i).copied()
}

/// The baseline scenario, in the JSON shape of an rt-control scenario.
fn baseline(cli: &Cli, loaded: bool) -> Value {
    let background = Background::start(loaded, cli.load_points);
    let steal0 = steal_ticks();
    let (lat, fifo) = baseline_latencies(cli.seconds, Duration::from_millis(2), !cli.no_rt);
    let steal = steal_ticks().saturating_sub(steal0);
    let load_rounds = background.finish();
    let overruns = lat.iter().filter(|&&l| l > 2_000_000).count();
    json!({
        "scenario": if loaded { "machine, loaded" } else { "machine, idle" },
        "cycles": lat.len(),
        "wake_latency": {
            "p50_ns": percentile(&lat, 0.5),
            "p99_ns": percentile(&lat, 0.99),
            "p999_ns": percentile(&lat, 0.999),
            "max_ns": lat.last(),
        },
        "exec_time": {"p99_ns": null},
        "overruns": overruns,
        "sched_fifo": fifo,
        "load_rounds": load_rounds,
        "steal_ms": steal * 10,
        "rt_warnings": [],
        "faults": [],
    })
}

/// Hypervisor steal time so far, in clock ticks (USER_HZ, 10 ms), all CPUs.
fn steal_ticks() -> u64 {
    std::fs::read_to_string("/proc/stat")
        .ok()
        .and_then(|s| s.lines().next().map(str::to_string))
        .and_then(|l| l.split_whitespace().nth(8).and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

fn scenario(cli: &Cli, loaded: bool) -> Result<Value> {
    let mut rig = SimRig::start(
        if loaded {
            "bench-control-loaded"
        } else {
            "bench-control-idle"
        },
        &SimLaunch {
            config: cli.config.clone(),
            sensors: false,
            args: Vec::new(),
            // The simulator stands in for hardware that has its own CPUs:
            // SCHED_FIFO below rt-control so the load starves neither.
            fifo_priority: (!cli.no_rt).then_some(70),
        },
    )?;
    if let Some(w) = &rig.priority_warning {
        eprintln!("bench-control: {w}");
    }
    let background = Background::start(loaded, cli.load_points);
    let mut rt = rig.rt_command()?;
    rt.args(["--json", "--max-seconds", &cli.seconds.to_string()])
        .args([
            "--step",
            "base:1.0,0,0",
            "--step",
            "arm-line:0.5,0.1,0.6",
            "--step",
            "base:0,0,0",
            "--step",
            "wait:1000",
        ]);
    if cli.no_rt {
        rt.arg("--no-rt");
    }
    let steal0 = steal_ticks();
    let rt = Running::spawn("rt-control", &mut rt, rig.dir())?;
    let out = rt.wait_json(Duration::from_secs_f64(cli.seconds + 120.0));
    let steal = steal_ticks().saturating_sub(steal0);
    let load_rounds = background.finish();
    let _ = rig.quit();
    let v = out?;
    let warnings: Vec<Value> = v["rt"]["warnings"].as_array().cloned().unwrap_or_default();
    Ok(json!({
        "scenario": if loaded { "loaded" } else { "idle" },
        "cycles": v["timing"]["cycles"],
        "wake_latency": v["timing"]["wake_latency"],
        "exec_time": v["timing"]["exec_time"],
        "overruns": v["timing"]["overruns"],
        "skipped_deadlines": v["timing"]["skipped_deadlines"],
        "cycle_allocations": v["timing"]["cycle_allocations"],
        "late_cycles": v["metrics"]["late_cycles"],
        "faults": v["fault_history"],
        "sched_fifo": v["rt"]["sched_fifo"],
        "memory_locked": v["rt"]["memory_locked"],
        "pinned_cpu": v["rt"]["pinned_cpu"],
        "rt_warnings": warnings,
        "load_rounds": load_rounds,
        "steal_ms": steal * 10,
    }))
}

fn ms(v: &Value) -> String {
    v.as_f64()
        .map_or_else(|| "-".into(), |ns| format!("{:.3}", ns / 1e6))
}

fn main() {
    if let Err(e) = real_main() {
        eprintln!("bench-control: {e:#}");
        std::process::exit(1);
    }
}

fn real_main() -> Result<()> {
    let cli = Cli::parse();
    if !Path::new(&cli.config).exists() {
        bail!("{}: no such config", cli.config.display());
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    eprintln!(
        "bench-control: {} s per scenario, {cores} cores, 500 Hz target",
        cli.seconds
    );
    let machine_idle = baseline(&cli, false);
    let idle = scenario(&cli, false)?;
    let machine_loaded = baseline(&cli, true);
    let loaded = scenario(&cli, true)?;
    let ratio = |k: &str| {
        let a = idle["wake_latency"][k].as_f64().unwrap_or(0.0);
        let b = loaded["wake_latency"][k].as_f64().unwrap_or(0.0);
        if a > 0.0 { b / a } else { f64::NAN }
    };
    let result = json!({
        "period_ms": 2.0,
        "seconds": cli.seconds,
        "cores": cores,
        "idle": idle,
        "loaded": loaded,
        "machine_idle": machine_idle,
        "machine_loaded": machine_loaded,
        "ratio_loaded_over_idle": {"p50": ratio("p50_ns"), "p99": ratio("p99_ns"), "p999": ratio("p999_ns"), "max": ratio("max_ns")},
    });
    if cli.json {
        println!("{result}");
        return Ok(());
    }
    println!(
        "wake-up latency (actual start − absolute deadline), ms; period 2 ms; \
         \"machine\" rows: a bare thread sleeping to the same deadlines"
    );
    println!(
        "| scenario | cycles | p50 | p99 | p99.9 | max | overruns | exec p99 | SCHED_FIFO | load rounds | steal ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for s in [&machine_idle, &idle, &machine_loaded, &loaded] {
        let w = &s["wake_latency"];
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            s["scenario"].as_str().unwrap_or(""),
            s["cycles"],
            ms(&w["p50_ns"]),
            ms(&w["p99_ns"]),
            ms(&w["p999_ns"]),
            ms(&w["max_ns"]),
            s["overruns"],
            ms(&s["exec_time"]["p99_ns"]),
            s["sched_fifo"],
            s["load_rounds"],
            s["steal_ms"],
        );
    }
    let r = &result["ratio_loaded_over_idle"];
    println!(
        "loaded/idle: p50 {:.2}x, p99 {:.2}x, p99.9 {:.2}x, max {:.2}x",
        r["p50"].as_f64().unwrap_or(f64::NAN),
        r["p99"].as_f64().unwrap_or(f64::NAN),
        r["p999"].as_f64().unwrap_or(f64::NAN),
        r["max"].as_f64().unwrap_or(f64::NAN)
    );
    for s in [&idle, &loaded] {
        for w in s["rt_warnings"].as_array().into_iter().flatten() {
            eprintln!(
                "{}: {}",
                s["scenario"].as_str().unwrap_or(""),
                w.as_str().unwrap_or("")
            );
        }
        if s["faults"].as_array().is_some_and(|f| !f.is_empty()) {
            eprintln!(
                "{}: faults during the run: {}",
                s["scenario"].as_str().unwrap_or(""),
                s["faults"]
            );
        }
    }
    Ok(())
}
