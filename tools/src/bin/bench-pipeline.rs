//! `bench-pipeline`: scanner frames through the zero-copy hand-off into
//! `processing serve` at the scanner's rate, with the control cycle's
//! jitter measured at the same time and again without the stream, and the
//! iceoryx2 hand-off compared with a plain Unix-socket copy of the same
//! frames.
//!
//! ```text
//! bench-pipeline [--seconds 10] [--points 4000] [--hz 300] [--config config/robot.yaml]
//!                [--no-rt] [--no-control] [--compare-frames 2000] [--json]
//! ```
//!
//! The stream: a publisher in this process plays rt-control's scanner
//! thread (loans a slice from shared memory, fills the profile in place,
//! writes the header, sends; never blocks: a full subscriber queue is a
//! counted drop) at absolute deadlines `--hz` per second, each frame's
//! exposure midpoint being its deadline. `processing serve` runs as its own
//! process and reports what it received and fused, and the latency from
//! exposure to accumulated. Meanwhile `sim` + `rt-control` run their 500 Hz
//! cycle (as in `bench-control`), once during the stream and once without.
//!
//! The comparison: the same frames (header + 4000 points, 64 184 bytes)
//! from this process to a receiver process of this binary, over iceoryx2
//! (the receiver reads the slice in place) and over a Unix stream socket
//! (the receiver copies it into its own buffer); both receivers touch every
//! point. Throughput unpaced, latency (send → received and read) paced at
//! `--hz`.

use anyhow::{Context, Result, bail};
use clap::Parser;
use iceoryx2::prelude::*;
use mobiscan_processing::pipeline::mono_ns;
use mobiscan_processing::pipeline::stats::LatencyHistogram;
use mobiscan_shared::frame::{FrameHeader, MAX_POINTS, ScanPoint, flags, service};
use mobiscan_shared::ipc;
use mobiscan_shared::pose::Pose3;
use mobiscan_tools::launch::{Running, SimLaunch, SimRig, sibling};
use serde_json::{Value, json};
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

#[derive(Parser, Debug, Clone)]
#[command(
    name = "bench-pipeline",
    about = "frames through the zero-copy hand-off into processing serve; control jitter with and without; iceoryx2 vs Unix socket"
)]
struct Cli {
    /// Seconds of streaming (and of each control run).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Points per frame.
    #[arg(long, default_value_t = 4000)]
    points: usize,
    /// Frames per second.
    #[arg(long, default_value_t = 300.0)]
    hz: f64,
    /// Robot configuration.
    #[arg(long, default_value = "config/robot.yaml")]
    config: PathBuf,
    /// Run rt-control without SCHED_FIFO/mlockall/affinity.
    #[arg(long)]
    no_rt: bool,
    /// Skip the control-jitter runs.
    #[arg(long)]
    no_control: bool,
    /// Frames per transport in the hand-off comparison (0: skip it).
    #[arg(long, default_value_t = 2000)]
    compare_frames: usize,
    /// One JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Internal: run as the comparison receiver (`ipc` or `uds`).
    #[arg(long, hide = true)]
    receiver: Option<String>,
    /// Internal: the receiver's service name or socket path.
    #[arg(long, hide = true)]
    endpoint: Option<String>,
    /// Internal: frames the receiver expects.
    #[arg(long, hide = true, default_value_t = 0)]
    frames: usize,
}

/// The profile of frame `k`: a wavy surface ~0.3 m in front of the
/// scanner, a dust return every 500 points, filled straight into `out`.
fn profile_point(k: u64, i: usize, n: usize) -> ScanPoint {
    let x = (i as f32 - n as f32 / 2.0) * (0.2 / n as f32);
    let phase = (k % 997) as f32 * 0.01;
    let z = 0.3 + 0.004 * (x * 40.0 + phase).sin();
    let dust = i % 500 == 250;
    ScanPoint {
        point_in_scanner: [x, 0.0, if dust { z - 0.03 } else { z }],
        intensity: 800 + (i % 200) as u16,
        flags: 0,
    }
}

/// Sweeps of 1 m along world y at 0.1 m/s, stepping 0.15 m in x after each.
fn world_from_scanner(k: u64, hz: f64) -> Pose3 {
    let t = k as f64 / hz;
    let sweep = (t / 10.0).floor();
    let y = (t % 10.0) * 0.1;
    Pose3::from_xyz_rpy([
        2.0 + 0.15 * sweep,
        -1.0 + y,
        0.8,
        std::f64::consts::PI,
        0.0,
        0.0,
    ])
}

fn header(k: u64, n: usize, host_time_ns: u64, hz: f64) -> FrameHeader {
    FrameHeader {
        frame_id: k,
        scanner_seq: k as u32,
        flags: flags::INTERPOLATED,
        device_time_ns: host_time_ns,
        host_time_ns,
        received_ns: host_time_ns,
        published_ns: 0,
        exposure_ns: 100_000,
        point_count: n as u32,
        tracker_from_marker: Pose3::IDENTITY,
        world_from_scanner: world_from_scanner(k, hz),
        pose_quality: 1.0,
        pose_gap_us: 1000,
        step: (k / (hz as u64 * 10).max(1)) as u32,
        reserved: 0,
    }
}

fn sleep_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now {
        std::thread::sleep(deadline - now);
    }
}

// ------------------------------------------------------------------ control

/// sim + rt-control for `seconds`: the cycle's wake-up latency figures.
fn control_run(cli: &Cli, tag: &str) -> Result<Value> {
    let mut rig = SimRig::start(
        &format!("bench-pipeline-{tag}"),
        &SimLaunch {
            config: cli.config.clone(),
            sensors: false,
            args: Vec::new(),
            // The simulator stands in for hardware with its own CPUs (as in bench-control).
            fifo_priority: (!cli.no_rt).then_some(70),
        },
    )?;
    let mut rt = rig.rt_command()?;
    rt.args([
        "--json",
        "--max-seconds",
        &cli.seconds.to_string(),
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
    let out = Running::spawn("rt-control", &mut rt, rig.dir())?
        .wait_json(Duration::from_secs_f64(cli.seconds + 120.0));
    let _ = rig.quit();
    let v = out?;
    Ok(json!({
        "cycles": v["timing"]["cycles"],
        "wake_latency": v["timing"]["wake_latency"],
        "overruns": v["timing"]["overruns"],
        "late_cycles": v["metrics"]["late_cycles"],
        "sched_fifo": v["rt"]["sched_fifo"],
    }))
}

fn p99_us(run: &Value) -> Option<f64> {
    run["wake_latency"]["p99_ns"].as_f64().map(|ns| ns / 1e3)
}

// ------------------------------------------------------------------- stream

struct StreamResult {
    sent: u64,
    dropped: u64,
    loan_failures: u64,
    seconds: f64,
    late_max_us: f64,
}

/// Publishes frames at `hz` for `seconds` on `frames_name`; never blocks
/// on the subscriber.
fn stream(cli: &Cli, frames_name: &str) -> Result<StreamResult> {
    let node = ipc::node(&format!("bench-pipeline-{}", std::process::id()))?;
    let svc = ipc::frames_service(&node, frames_name)?;
    let dropped = Arc::new(AtomicU64::new(0));
    let counter = Arc::clone(&dropped);
    let publisher = svc
        .publisher_builder()
        .initial_max_slice_len(MAX_POINTS)
        .max_loaned_samples(service::FRAMES_MAX_LOANED)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .set_backpressure_handler(move |_info: &iceoryx2::port::BackpressureInfo| {
            counter.fetch_add(1, Ordering::Relaxed);
            iceoryx2::port::BackpressureAction::DiscardData
        })
        .create()
        .map_err(|e| anyhow::anyhow!("frames publisher: {e}"))?;
    let t0 = Instant::now();
    while svc.dynamic_config().number_of_subscribers() == 0 {
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("processing serve never subscribed to {frames_name}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let n = cli.points.clamp(1, MAX_POINTS);
    let period = Duration::from_secs_f64(1.0 / cli.hz);
    let frames = (cli.seconds * cli.hz).round() as u64;
    let start = Instant::now() + Duration::from_millis(50);
    let start_mono = mono_ns() + 50_000_000;
    let (mut sent, mut loan_failures) = (0u64, 0u64);
    let mut late_max = Duration::ZERO;
    for k in 0..frames {
        let deadline = start + period * k as u32;
        sleep_until(deadline);
        late_max = late_max.max(Instant::now().saturating_duration_since(deadline));
        let exposure = start_mono + (period.as_nanos() as u64) * k;
        let Ok(mut sample) = publisher.loan_slice_uninit(n) else {
            // Every sample still held by the subscriber: a drop at the source.
            loan_failures += 1;
            continue;
        };
        *sample.user_header_mut() = header(k, n, exposure, cli.hz);
        let mut sample = sample.write_from_fn(|i| profile_point(k, i, n));
        sample.user_header_mut().published_ns = mono_ns();
        if sample.send().is_ok() {
            sent += 1;
        } else {
            loan_failures += 1;
        }
    }
    Ok(StreamResult {
        sent,
        dropped: dropped.load(Ordering::Relaxed) + loan_failures,
        loan_failures,
        seconds: start.elapsed().as_secs_f64(),
        late_max_us: late_max.as_secs_f64() * 1e6,
    })
}

fn wait_child(child: &mut Child, limit: Duration) -> Result<()> {
    let t0 = Instant::now();
    while child.try_wait()?.is_none() {
        if t0.elapsed() > limit {
            let _ = child.kill();
            bail!("child did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

fn pipeline_run(cli: &Cli, prefix: &str, out_dir: &Path) -> Result<(StreamResult, Value)> {
    let mut serve = Command::new(sibling("processing")?)
        .args(["serve", "--config"])
        .arg(&cli.config)
        .arg("--out")
        .arg(out_dir)
        .args(["--no-sor", "--json", "--service-prefix", prefix])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("cannot start processing serve")?;
    let frames_name = format!("{prefix}/{}", service::FRAMES);
    let result = stream(cli, &frames_name);
    // Let serve drain its queues, then stop it as an operator would.
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: plain syscall on our child's pid.
    unsafe { libc::kill(serve.id() as libc::pid_t, libc::SIGTERM) };
    wait_child(&mut serve, Duration::from_secs(300))?;
    let out = serve.wait_with_output()?;
    let result = result?;
    if !out.status.success() {
        bail!(
            "processing serve failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let summary: Value = serde_json::from_slice(&out.stdout).context("processing serve JSON")?;
    Ok((result, summary))
}

// --------------------------------------------------------------- comparison

const HEADER_BYTES: usize = size_of::<FrameHeader>();

fn header_bytes(h: &FrameHeader) -> &[u8] {
    // SAFETY: FrameHeader is repr(C), Copy, without padding bytes that
    // matter here (the receiver only reads the fields back from bytes it
    // was sent); viewing it as bytes for the socket is what a plain copy
    // transport does.
    unsafe { std::slice::from_raw_parts((h as *const FrameHeader).cast::<u8>(), HEADER_BYTES) }
}

fn points_bytes(p: &[ScanPoint]) -> &[u8] {
    // SAFETY: ScanPoint is repr(C), 16 bytes, no padding (checked in shared).
    unsafe { std::slice::from_raw_parts(p.as_ptr().cast::<u8>(), size_of_val(p)) }
}

fn touch(points: &[ScanPoint]) -> u64 {
    points.iter().fold(0u64, |acc, p| {
        acc.wrapping_add(u64::from(p.intensity))
            .wrapping_add(u64::from(p.point_in_scanner[2].to_bits()))
    })
}

/// Receiver process: counts frames, latency from `published_ns`, touches
/// every point; prints one JSON object.
fn receiver(kind: &str, endpoint: &str, frames: usize) -> Result<()> {
    let hist = LatencyHistogram::new();
    let mut checksum = 0u64;
    let mut first: Option<Instant> = None;
    let mut got = 0usize;
    match kind {
        "ipc" => {
            let node = ipc::node(&format!("bench-recv-{}", std::process::id()))?;
            let svc = ipc::frames_service(&node, endpoint)?;
            let sub = svc
                .subscriber_builder()
                .buffer_size(service::FRAMES_SUBSCRIBER_BUFFER)
                .create()
                .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?;
            println!("ready");
            std::io::stdout().flush()?;
            let t0 = Instant::now();
            while got < frames {
                match sub
                    .receive()
                    .map_err(|e| anyhow::anyhow!("receive: {e:?}"))?
                {
                    Some(sample) => {
                        checksum = checksum.wrapping_add(touch(sample.payload()));
                        let now = mono_ns();
                        hist.record_ns(now.saturating_sub(sample.user_header().published_ns));
                        first.get_or_insert_with(Instant::now);
                        got += 1;
                    }
                    None => {
                        if t0.elapsed() > Duration::from_secs(120) {
                            break;
                        }
                        std::hint::spin_loop();
                    }
                }
            }
        }
        "uds" => {
            let listener = UnixListener::bind(endpoint)?;
            println!("ready");
            std::io::stdout().flush()?;
            let (mut stream, _) = listener.accept()?;
            let mut hbuf = [0u8; HEADER_BYTES];
            let mut points = vec![ScanPoint::default(); MAX_POINTS];
            while got < frames {
                if stream.read_exact(&mut hbuf).is_err() {
                    break;
                }
                // SAFETY: HEADER_BYTES bytes of a FrameHeader written by the sender.
                let h: FrameHeader = unsafe { std::ptr::read_unaligned(hbuf.as_ptr().cast()) };
                let n = (h.point_count as usize).min(MAX_POINTS);
                // SAFETY: the Vec holds MAX_POINTS ScanPoints; any bytes are valid for them.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(points.as_mut_ptr().cast::<u8>(), n * 16)
                };
                stream.read_exact(dst)?;
                checksum = checksum.wrapping_add(touch(&points[..n]));
                hist.record_ns(mono_ns().saturating_sub(h.published_ns));
                first.get_or_insert_with(Instant::now);
                got += 1;
            }
        }
        other => bail!("unknown receiver {other}"),
    }
    let seconds = first.map_or(0.0, |t| t.elapsed().as_secs_f64());
    println!(
        "{}",
        json!({
            "frames": got,
            "seconds_first_to_last": seconds,
            "latency_ms_p50": hist.quantile_ms(0.5),
            "latency_ms_p99": hist.quantile_ms(0.99),
            "latency_ms_max": hist.max_ms(),
            "checksum": checksum,
        })
    );
    Ok(())
}

fn spawn_receiver(
    kind: &str,
    endpoint: &str,
    frames: usize,
) -> Result<(Child, std::io::BufReader<std::process::ChildStdout>)> {
    let mut child = Command::new(std::env::current_exe()?)
        .args(["--receiver", kind, "--endpoint", endpoint, "--frames"])
        .arg(frames.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?;
    let stdout = child.stdout.take().context("receiver stdout")?;
    let mut reader = std::io::BufReader::new(stdout);
    let mut line = String::new();
    std::io::BufRead::read_line(&mut reader, &mut line)?;
    if line.trim() != "ready" {
        bail!("receiver {kind} did not start: {line}");
    }
    Ok((child, reader))
}

fn finish_receiver(
    mut child: Child,
    mut reader: std::io::BufReader<std::process::ChildStdout>,
) -> Result<Value> {
    wait_child(&mut child, Duration::from_secs(180))?;
    let mut rest = String::new();
    reader.read_to_string(&mut rest)?;
    serde_json::from_str(rest.trim()).context("receiver JSON")
}

/// One transport, one mode: `paced` at hz (latency) or flat out (throughput).
fn compare_one(cli: &Cli, kind: &str, paced: bool, frames: usize) -> Result<Value> {
    let n = cli.points.clamp(1, MAX_POINTS);
    let tag = format!("{}-{kind}-{}", std::process::id(), u8::from(paced));
    let period = Duration::from_secs_f64(1.0 / cli.hz);
    let source: Vec<ScanPoint> = (0..n).map(|i| profile_point(0, i, n)).collect();
    let started;
    match kind {
        "ipc" => {
            let name = format!("bench-cmp-{tag}/frames");
            let node = ipc::node(&format!("bench-cmp-pub-{tag}"))?;
            let svc = ipc::frames_service(&node, &name)?;
            // Throughput: wait for room rather than drop, like the socket.
            let publisher = svc
                .publisher_builder()
                .initial_max_slice_len(MAX_POINTS)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .create()
                .map_err(|e| anyhow::anyhow!("publisher: {e}"))?;
            let (child, reader) = spawn_receiver("ipc", &name, frames)?;
            while svc.dynamic_config().number_of_subscribers() == 0 {
                std::thread::sleep(Duration::from_millis(5));
            }
            started = Instant::now();
            for k in 0..frames {
                if paced {
                    sleep_until(started + period * k as u32);
                }
                let mut sample = loop {
                    match publisher.loan_slice_uninit(n) {
                        Ok(s) => break s,
                        // All samples in flight: the receiver still holds them.
                        Err(_) => std::thread::yield_now(),
                    }
                };
                *sample.user_header_mut() = header(k as u64, n, 0, cli.hz);
                // The same bytes the socket sender writes: one copy of the
                // profile into shared memory, as rt-control fills a frame.
                let mut sample = sample.write_from_slice(&source);
                sample.user_header_mut().published_ns = mono_ns();
                sample.send().map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
            }
            let elapsed = started.elapsed().as_secs_f64();
            let mut r = finish_receiver(child, reader)?;
            r["sender_seconds"] = json!(elapsed);
            Ok(r)
        }
        _ => {
            let path = std::env::temp_dir().join(format!("bench-cmp-{tag}.sock"));
            let _ = std::fs::remove_file(&path);
            let (child, reader) = spawn_receiver("uds", &path.to_string_lossy(), frames)?;
            let mut stream = UnixStream::connect(&path)?;
            started = Instant::now();
            for k in 0..frames {
                if paced {
                    sleep_until(started + period * k as u32);
                }
                let mut h = header(k as u64, n, 0, cli.hz);
                h.published_ns = mono_ns();
                stream.write_all(header_bytes(&h))?;
                stream.write_all(points_bytes(&source))?;
            }
            let elapsed = started.elapsed().as_secs_f64();
            drop(stream);
            let mut r = finish_receiver(child, reader)?;
            let _ = std::fs::remove_file(&path);
            r["sender_seconds"] = json!(elapsed);
            Ok(r)
        }
    }
}

fn comparison(cli: &Cli) -> Result<Value> {
    let frames = cli.compare_frames;
    let bytes = HEADER_BYTES + cli.points.clamp(1, MAX_POINTS) * 16;
    let mut out = serde_json::Map::new();
    for kind in ["ipc", "uds"] {
        let flat = compare_one(cli, kind, false, frames)?;
        let paced = compare_one(cli, kind, true, frames.min((cli.hz * 5.0) as usize).max(1))?;
        let secs = flat["seconds_first_to_last"].as_f64().unwrap_or(0.0);
        let got = flat["frames"].as_f64().unwrap_or(0.0);
        let fps = if secs > 0.0 {
            (got - 1.0).max(0.0) / secs
        } else {
            f64::NAN
        };
        out.insert(
            kind.into(),
            json!({
                "throughput_frames_per_s": fps,
                "throughput_gb_per_s": fps * bytes as f64 / 1e9,
                "throughput_points_per_s": fps * cli.points as f64,
                "flat_out": flat,
                "paced_latency_ms_p50": paced["latency_ms_p50"],
                "paced_latency_ms_p99": paced["latency_ms_p99"],
                "paced_latency_ms_max": paced["latency_ms_max"],
                "paced": paced,
            }),
        );
    }
    out.insert("frame_bytes".into(), bytes.into());
    out.insert("frames".into(), frames.into());
    Ok(Value::Object(out))
}

// --------------------------------------------------------------------- main

fn main() {
    if let Err(e) = real_main() {
        eprintln!("bench-pipeline: {e:#}");
        std::process::exit(1);
    }
}

fn real_main() -> Result<()> {
    let cli = Cli::parse();
    if let Some(kind) = &cli.receiver {
        return receiver(kind, cli.endpoint.as_deref().unwrap_or(""), cli.frames);
    }
    if !cli.config.exists() {
        bail!("{}: no such config", cli.config.display());
    }
    if !(cli.hz > 0.0 && cli.seconds > 0.0) {
        bail!("--hz and --seconds must be positive");
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    eprintln!(
        "bench-pipeline: {} s at {} Hz x {} points ({:.2} M points/s), {cores} cores",
        cli.seconds,
        cli.hz,
        cli.points,
        cli.hz * cli.points as f64 / 1e6
    );
    let prefix = format!("bench-pipeline-{}", std::process::id());
    let out_dir = std::env::temp_dir().join(format!("{prefix}-fused"));
    // Control runs beside the stream on their own thread.
    let control = if cli.no_control {
        None
    } else {
        let cli_for_control = cli.clone();
        Some(std::thread::spawn(move || {
            control_run(&cli_for_control, "stream")
        }))
    };
    let (stream, serve) = pipeline_run(&cli, &prefix, &out_dir)?;
    let with_stream = match control {
        Some(h) => Some(
            h.join()
                .map_err(|_| anyhow::anyhow!("control thread failed"))??,
        ),
        None => None,
    };
    let idle = if cli.no_control {
        None
    } else {
        Some(control_run(&cli, "idle")?)
    };
    let _ = std::fs::remove_dir_all(&out_dir);
    let compare = if cli.compare_frames > 0 {
        Some(comparison(&cli)?)
    } else {
        None
    };
    let received = serve["frames"]["received"].as_u64().unwrap_or(0);
    let fused_points = serve["points"]["fused"].as_u64().unwrap_or(0);
    let points_in = serve["points"]["in_valid_frames"].as_u64().unwrap_or(0);
    let seconds = stream.seconds.max(1e-9);
    let jitter_stream = with_stream.as_ref().and_then(p99_us);
    let jitter_idle = idle.as_ref().and_then(p99_us);
    let result = json!({
        "seconds": cli.seconds,
        "hz": cli.hz,
        "points_per_frame": cli.points,
        "cores": cores,
        "source": "bench publisher (rt-control's scanner thread role) -> iceoryx2 -> processing serve",
        "frames_sent": stream.sent,
        "frames_received": received,
        "frames_dropped": stream.dropped,
        "frames_lost_in_between": stream.sent.saturating_sub(received),
        "loan_failures": stream.loan_failures,
        "publisher_late_max_us": stream.late_max_us,
        "points_per_second": points_in as f64 / seconds,
        "fused_points_per_second": fused_points as f64 / seconds,
        "latency_ms_p50": serve["latency_ms"]["p50"],
        "latency_ms_p99": serve["latency_ms"]["p99"],
        "latency_ms_max": serve["latency_ms"]["max"],
        "cycle_jitter_us_p99": jitter_stream,
        "cycle_jitter_us_p99_without_stream": jitter_idle,
        "cycle_jitter_ratio_p99": match (jitter_stream, jitter_idle) {
            (Some(a), Some(b)) if b > 0.0 => json!(a / b),
            _ => Value::Null,
        },
        "control_with_stream": with_stream,
        "control_without_stream": idle,
        "serve": serve,
        "handoff_comparison": compare,
    });
    if cli.json {
        println!("{result}");
        return Ok(());
    }
    let f = |v: &Value| v.as_f64().map_or_else(|| "-".into(), |x| format!("{x:.3}"));
    println!("| figure | value |");
    println!("|---|---|");
    for key in [
        "frames_sent",
        "frames_received",
        "frames_dropped",
        "points_per_second",
        "latency_ms_p50",
        "latency_ms_p99",
        "cycle_jitter_us_p99",
        "cycle_jitter_us_p99_without_stream",
    ] {
        println!("| {key} | {} |", f(&result[key]));
    }
    if let Some(c) = &result["handoff_comparison"].as_object() {
        println!();
        println!(
            "| hand-off ({} B frames) | frames/s flat out | GB/s | latency p50 ms (at {} Hz) | p99 ms |",
            c["frame_bytes"], cli.hz
        );
        println!("|---|---|---|---|---|");
        for kind in ["ipc", "uds"] {
            let r = &c[kind];
            println!(
                "| {} | {} | {} | {} | {} |",
                if kind == "ipc" {
                    "iceoryx2 (in place)"
                } else {
                    "Unix socket (copy)"
                },
                f(&r["throughput_frames_per_s"]),
                f(&r["throughput_gb_per_s"]),
                f(&r["paced_latency_ms_p50"]),
                f(&r["paced_latency_ms_p99"])
            );
        }
    }
    Ok(())
}
