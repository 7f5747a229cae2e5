//! `bench-pipeline`: scanner frames through the zero-copy hand-off into
//! `processing serve` at the scanner's rate, with the control cycle's
//! jitter measured at the same time and again without the stream, and the
//! iceoryx2 hand-off compared with a plain Unix-socket copy of the same
//! frames.
//!
//! ```text
//! bench-pipeline [--seconds 10] [--points 4000] [--hz 300] [--config config/robot.yaml]
//!                [--no-rt] [--no-control] [--compare-frames 2000] [--stall-serve-ms MS]
//!                [--sim-priority P] [--sim-cpus LIST] [--serve-cpus LIST] [--json]
//! ```
//!
//! The stream is the real chain, as processes: `sim run --sensors` (the
//! tracker at ~1 kHz and the line scanner at `--hz` × `--points`, every
//! profile ray-cast against the part) → `rt-control run --sensors` (clock
//! maps, pose interpolation, `world_from_scanner`, points written straight
//! into a loaned iceoryx2 slice, sent and signalled without ever blocking;
//! refusals counted at the source) → `processing serve` (waits on the
//! frames event, reads in place, fuses). rt-control's own 500 Hz cycle is
//! measured in the same run, and again in a run of the same mission with
//! the sensors off (the jitter without the stream). Sent, dropped and
//! received are the processes' own counters; latency is serve's, exposure
//! midpoint → accumulated.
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
use mobiscan_shared::clock::monotonic_ns;
use mobiscan_shared::frame::{FrameHeader, MAX_POINTS, ScanPoint, flags, service};
use mobiscan_shared::histogram::AtomicHistogram;
use mobiscan_shared::ipc;
use mobiscan_shared::pose::Pose3;
use mobiscan_tools::launch::{Running, SimLaunch, SimRig};
use serde_json::{Value, json};
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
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
    /// SCHED_FIFO priority of every simulator thread (0: normal
    /// scheduling). It stands in for devices with CPUs of their own; below
    /// rt-control's cycle (80) either way.
    #[arg(long, default_value_t = 0)]
    sim_priority: i32,
    /// Pin every simulator thread to these CPUs (comma-separated; empty:
    /// no pinning).
    #[arg(long, default_value = "")]
    sim_cpus: String,
    /// Pin every `processing serve` thread to these CPUs (empty: no pinning).
    #[arg(long, default_value = "")]
    serve_cpus: String,
    /// Skip the control-jitter runs.
    #[arg(long)]
    no_control: bool,
    /// Frames per transport in the hand-off comparison (0: skip it).
    #[arg(long, default_value_t = 2000)]
    compare_frames: usize,
    /// Stop `processing serve` (SIGSTOP) for this many ms in the middle of
    /// the stream, as a VM stall or a swapped-out process would (0: no
    /// stall). The frames meanwhile must wait in its queue, not be dropped.
    #[arg(long, default_value_t = 0)]
    stall_serve_ms: u64,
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
        base_from_scanner: Pose3::IDENTITY,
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

// -------------------------------------------------------------------- chain

/// What one run of the chain reported.
struct ChainRun {
    /// rt-control's JSON summary.
    rt: Value,
    /// processing serve's JSON summary (with the stream).
    serve: Option<Value>,
    /// The simulator's JSON summary.
    sim: Value,
    /// Wall seconds of the rt-control run.
    seconds: f64,
}

/// `sim` (+ `--sensors`: the tracker and the line scanner, ray-cast against
/// the part, at `--hz` × `--points`) → `rt-control run` (`--sensors`:
/// stamps and publishes every profile zero-copy) → `processing serve`, all
/// as processes, for `--seconds` of mission; without `stream` the same
/// simulator and rt-control with the sensors off (the control cycle's
/// jitter without the stream).
fn chain_run(cli: &Cli, stream: bool) -> Result<ChainRun> {
    let n = cli.points.clamp(1, MAX_POINTS);
    let mut rig = SimRig::start(
        if stream {
            "bench-pipeline-stream"
        } else {
            "bench-pipeline-idle"
        },
        &SimLaunch {
            config: cli.config.clone(),
            sensors: stream,
            args: [
                "--points".to_string(),
                n.to_string(),
                "--scanner-hz".to_string(),
                cli.hz.to_string(),
            ]
            .into_iter()
            .filter(|_| stream)
            .collect(),
            // Placed below, every thread of it (the launcher would set the
            // main thread only, racing the sensor threads it starts).
            fifo_priority: None,
        },
    )?;
    let sim_cpus = cpu_list(&cli.sim_cpus)?;
    if let Some(pid) = child_named("sim") {
        // The sensor threads start just after the ready flag.
        wait_for_thread(pid, if stream { "sim-scanner" } else { "" });
        for w in place_process(pid, cli.sim_priority, &sim_cpus) {
            eprintln!("bench-pipeline: sim: {w}");
        }
    }
    let serve = if stream {
        let mut cmd = rig.command("processing")?;
        cmd.args(["serve", "--config"])
            .arg(&cli.config)
            .arg("--out")
            .arg(rig.dir().join("fused"))
            // One mission, one summary: serve drains what is queued when
            // rt-control's mission-complete event arrives, writes, exits.
            .args(["--no-sor", "--exit-on-complete", "--json"]);
        let serve = Running::spawn("serve", &mut cmd, rig.dir())?;
        let serve_cpus = cpu_list(&cli.serve_cpus)?;
        let serve_pid = serve.id();
        // rt-control publishes from its first profile: have serve
        // subscribed first, or those frames go to nobody.
        let probe = ipc::node(&format!("bench-pipeline-probe-{}", std::process::id()))?;
        let name = ServiceName::new(&format!("{}/{}", rig.prefix(), service::FRAMES))
            .map_err(|e| anyhow::anyhow!("service name: {e:?}"))?;
        let t0 = Instant::now();
        loop {
            // Opened, never created, and without QoS of its own: serve
            // creates the service with whatever its build's contract says
            // (so an older serve can be measured with this bench too).
            let subscribed = probe
                .service_builder(&name)
                .publish_subscribe::<[ScanPoint]>()
                .user_header::<FrameHeader>()
                .open()
                .is_ok_and(|svc| svc.dynamic_config().number_of_subscribers() > 0);
            if subscribed {
                break;
            }
            if t0.elapsed() > Duration::from_secs(60) {
                bail!(
                    "processing serve never subscribed: {}",
                    serve.last_log_line()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        // All of serve's stage threads exist once it has subscribed.
        // Normal scheduling always (the processing side must never compete
        // with the cycle); pinned only when asked.
        for w in place_process(serve_pid, 0, &serve_cpus) {
            eprintln!("bench-pipeline: serve: {w}");
        }
        Some(serve)
    } else {
        None
    };
    let mut rt = rig.rt_command()?;
    rt.args([
        "--json",
        "--exit-when-done",
        "--step",
        &format!("wait:{}", cli.seconds),
    ]);
    if cli.no_rt {
        rt.arg("--no-rt");
    }
    let t0 = Instant::now();
    let rt = Running::spawn("rt-control", &mut rt, rig.dir())?;
    let stall = match (&serve, cli.stall_serve_ms) {
        (Some(serve), ms) if ms > 0 => {
            let pid = serve.id() as libc::pid_t;
            let at = Duration::from_secs_f64(cli.seconds / 2.0);
            Some(std::thread::spawn(move || {
                std::thread::sleep(at);
                // SAFETY: plain syscalls on our own child's pid.
                unsafe { libc::kill(pid, libc::SIGSTOP) };
                std::thread::sleep(Duration::from_millis(ms));
                // SAFETY: as above.
                unsafe { libc::kill(pid, libc::SIGCONT) };
            }))
        }
        _ => None,
    };
    let rt = rt.wait_json(Duration::from_secs_f64(cli.seconds + 120.0));
    if let Some(stall) = stall {
        let _ = stall.join();
    }
    let seconds = t0.elapsed().as_secs_f64();
    let serve = match serve {
        Some(mut serve) => {
            // rt-control has exited; serve ends on its mission-complete
            // event after draining its queue (sent − dropped − published
            // after that event = received). Should the event have been
            // lost, stop it as an operator would (it drains on SIGTERM).
            let t0 = Instant::now();
            while serve.try_wait()?.is_none() && t0.elapsed() < Duration::from_secs(30) {
                std::thread::sleep(Duration::from_millis(50));
            }
            if serve.try_wait()?.is_none() {
                serve.signal(libc::SIGTERM);
            }
            Some(serve.wait_json(Duration::from_secs(300))?)
        }
        None => None,
    };
    let sim = rig.quit().unwrap_or(Value::Null);
    Ok(ChainRun {
        rt: rt?,
        serve,
        sim,
        seconds,
    })
}

/// `"0,1"` → `[0, 1]`; empty → none.
fn cpu_list(s: &str) -> Result<Vec<usize>> {
    s.split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<usize>()
                .with_context(|| format!("bad CPU number `{t}` in `{s}`"))
        })
        .collect()
}

/// The pid of our child process whose command name is `name` (the
/// launcher keeps the simulator's handle to itself).
fn child_named(name: &str) -> Option<u32> {
    let me = std::process::id();
    std::fs::read_dir("/proc").ok()?.find_map(|e| {
        let pid = e.ok()?.file_name().to_str()?.parse::<u32>().ok()?;
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        // `pid (comm) state ppid ...`; comm may hold spaces, so split at the last ')'.
        let (head, tail) = stat.rsplit_once(')')?;
        let comm = head.split_once('(')?.1;
        let ppid = tail.split_whitespace().nth(1)?.parse::<u32>().ok()?;
        (ppid == me && comm == name).then_some(pid)
    })
}

/// Thread ids of process `pid`.
fn threads_of(pid: u32) -> Vec<(libc::pid_t, String)> {
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    dir.filter_map(|e| {
        let e = e.ok()?;
        let tid = e.file_name().to_str()?.parse::<libc::pid_t>().ok()?;
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        Some((tid, comm.trim().to_string()))
    })
    .collect()
}

/// Waits (up to 10 s) until process `pid` has a thread named `name`.
fn wait_for_thread(pid: u32, name: &str) {
    let t0 = Instant::now();
    while !name.is_empty()
        && t0.elapsed() < Duration::from_secs(10)
        && !threads_of(pid).iter().any(|(_, c)| c == name)
    {
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Every thread of `pid`: SCHED_FIFO at `priority` (0: SCHED_OTHER) and
/// pinned to `cpus` (empty: left alone). Returns what was refused.
fn place_process(pid: u32, priority: i32, cpus: &[usize]) -> Vec<String> {
    let mut warnings = Vec::new();
    for (tid, comm) in threads_of(pid) {
        let param = libc::sched_param {
            sched_priority: priority.max(0),
        };
        let policy = if priority > 0 {
            libc::SCHED_FIFO
        } else {
            libc::SCHED_OTHER
        };
        // SAFETY: plain syscalls on a thread id of our child with valid
        // pointers; cpu_set_t is plain data and CPU_SET stays within it
        // for CPU numbers below CPU_SETSIZE (checked).
        unsafe {
            if libc::sched_setscheduler(tid, policy, &param) != 0 {
                warnings.push(format!(
                    "{comm} ({tid}): scheduling policy: {}",
                    std::io::Error::last_os_error()
                ));
            }
            if !cpus.is_empty() {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                for &c in cpus.iter().filter(|&&c| c < libc::CPU_SETSIZE as usize) {
                    libc::CPU_SET(c, &mut set);
                }
                if libc::sched_setaffinity(tid, size_of::<libc::cpu_set_t>(), &set) != 0 {
                    warnings.push(format!(
                        "{comm} ({tid}): CPUs {cpus:?}: {}",
                        std::io::Error::last_os_error()
                    ));
                }
            }
        }
    }
    warnings
}

fn control_figures(v: &Value) -> Value {
    json!({
        "cycles": v["timing"]["cycles"],
        "wake_latency": v["timing"]["wake_latency"],
        "overruns": v["timing"]["overruns"],
        "late_cycles": v["metrics"]["late_cycles"],
        "sched_fifo": v["rt"]["sched_fifo"],
        "pinned_cpu": v["rt"]["pinned_cpu"],
        "helper_cpus": v["rt"]["helper_cpus"],
        "phase": v["phase"],
        "faults": v["fault_history"],
    })
}

fn p99_us(run: &Value) -> Option<f64> {
    run["wake_latency"]["p99_ns"].as_f64().map(|ns| ns / 1e3)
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
    let hist = AtomicHistogram::new();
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
            let listener = ipc::frames_event_service(&node, endpoint)?
                .listener_builder()
                .create()
                .map_err(|e| anyhow::anyhow!("listener: {e}"))?;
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
                        let now = monotonic_ns();
                        hist.record_ns(now.saturating_sub(sample.user_header().published_ns));
                        first.get_or_insert_with(Instant::now);
                        got += 1;
                    }
                    None => {
                        if t0.elapsed() > Duration::from_secs(120) {
                            break;
                        }
                        // Sleep in the kernel until the sender signals
                        // (as processing serve does), bounded.
                        let _ = listener.timed_wait(|_| {}, Duration::from_millis(10));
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
                hist.record_ns(monotonic_ns().saturating_sub(h.published_ns));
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
            let notifier = ipc::frames_event_service(&node, &name)?
                .notifier_builder()
                .create()
                .map_err(|e| anyhow::anyhow!("notifier: {e}"))?;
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
                sample.user_header_mut().published_ns = monotonic_ns();
                sample.send().map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
                let _ = notifier.notify();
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
                h.published_ns = monotonic_ns();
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

/// The headline figures and the hand-off comparison as Markdown tables.
fn print_tables(result: &Value, hz: f64) {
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
            c["frame_bytes"], hz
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
    let chain = chain_run(&cli, true)?;
    let idle = if cli.no_control {
        None
    } else {
        Some(chain_run(&cli, false)?)
    };
    let compare = if cli.compare_frames > 0 {
        Some(comparison(&cli)?)
    } else {
        None
    };
    let serve = chain.serve.clone().unwrap_or(Value::Null);
    let s = &chain.rt["sensors"];
    let count = |v: &Value| v.as_u64().unwrap_or(0);
    let sent = count(&s["frames_published"]);
    // Counted at the source: refused by a full subscriber queue, or not
    // loaned at all (every sample still held by processing).
    let dropped = count(&s["frames_dropped_at_source"]) + count(&s["frames_loan_failed"]);
    let received = count(&serve["frames"]["received"]);
    let seconds = chain.seconds.max(1e-9);
    let with_stream = control_figures(&chain.rt);
    let without = idle.as_ref().map(|r| control_figures(&r.rt));
    let jitter_stream = p99_us(&with_stream);
    let jitter_idle = without.as_ref().and_then(p99_us);
    let result = json!({
        "seconds": cli.seconds,
        "run_seconds": chain.seconds,
        "hz": cli.hz,
        "points_per_frame": cli.points,
        "cores": cores,
        "source": "sim --sensors (ray-cast profiles) -> rt-control run --sensors (stamp, zero-copy publish) -> iceoryx2 -> processing serve",
        "frames_sent": sent,
        "frames_received": received,
        "frames_dropped": dropped,
        // Stamped before the mission completed but sent after its event
        // (they waited for their tracker sample): serve, which stops at
        // that event, may not take them.
        "frames_published_after_mission": s["frames_published_after_mission"],
        "frames_lost_in_between": sent
            .saturating_sub(dropped)
            .saturating_sub(count(&s["frames_published_after_mission"]))
            .saturating_sub(received),
        // Frames that followed lost profiles (a full kernel receive
        // buffer on rt-control's scanner socket): those profiles never
        // became frames, so they are not in frames_dropped. (The sim's
        // profiles_sent also counts those sent before rt-control bound
        // its socket.)
        "scanner_seq_gaps": s["flag_seq_gap"],
        "frames_loan_failed": s["frames_loan_failed"],
        "frames_dropped_at_source": s["frames_dropped_at_source"],
        "frames_without_subscriber": s["frames_without_subscriber"],
        "frames_unfusable": s["frames_unfusable"],
        "scanner_packets": s["scanner_packets"],
        "sim_profiles_sent": chain.sim["sensors"]["profiles_sent"],
        "sim_points_per_second": count(&chain.sim["sensors"]["points_sent"]) as f64 / seconds,
        "sim_cast_us_max": chain.sim["sensors"]["max_cast_us"],
        "sim_cast_seconds_total": count(&chain.sim["sensors"]["cast_us_total"]) as f64 / 1e6,
        "points_per_second": count(&serve["points"]["received"]) as f64 / seconds,
        "points_published_per_second": count(&s["points"]) as f64 / seconds,
        "fused_points_per_second": count(&serve["points"]["fused"]) as f64 / seconds,
        "latency_ms_p50": serve["latency_ms"]["p50"],
        "latency_ms_p99": serve["latency_ms"]["p99"],
        "latency_ms_max": serve["latency_ms"]["max"],
        "cycle_jitter_us_p99": jitter_stream,
        "cycle_jitter_us_p99_without_stream": jitter_idle,
        "cycle_jitter_ratio_p99": match (jitter_stream, jitter_idle) {
            (Some(a), Some(b)) if b > 0.0 => json!(a / b),
            _ => Value::Null,
        },
        "handoff_ms": compare.as_ref().map(|c| json!({
            "iceoryx2_p50": c["ipc"]["paced_latency_ms_p50"],
            "iceoryx2_p99": c["ipc"]["paced_latency_ms_p99"],
            "unix_socket_p50": c["uds"]["paced_latency_ms_p50"],
            "unix_socket_p99": c["uds"]["paced_latency_ms_p99"],
        })),
        "serve_stalled_ms": cli.stall_serve_ms,
        "placement": {
            "sim_priority": cli.sim_priority,
            "sim_cpus": cli.sim_cpus,
            "serve_cpus": cli.serve_cpus,
            "config": cli.config,
        },
        "control_with_stream": with_stream,
        "control_without_stream": without,
        "rt_sensors": s,
        "sim": chain.sim,
        "serve": serve,
        "handoff_comparison": compare,
    });
    if cli.json {
        println!("{result}");
        return Ok(());
    }
    print_tables(&result, cli.hz);
    Ok(())
}
