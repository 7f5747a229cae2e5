//! `rt-control`: the deterministic control process.
//!
//! ```text
//! rt-control check-config FILE
//! rt-control run --config FILE [--plan PLAN.yaml]
//!                [--step base:X,Y,TH | arm-joints:Q1,..,Q6 | arm-line:X,Y,Z | wait:S]...
//!                [--goal X,Y,TH]... [--arm-line X,Y,Z]... [--sim-dir DIR] [--lockstep]
//!                [--lidar-bind ADDR] [--ctl-socket PATH] [--max-seconds S] [--exit-when-done]
//!                [--trace FILE] [--sensors [--tracker-bind ADDR] [--scanner-bind ADDR]]
//!                [--record LOG.mcap] [--json]
//! rt-control replay TRACE [--json]
//! rt-control listen [--seconds S] [--frames N] [--never-read] [--out FILE] [--ready FILE] [--json]
//! rt-control log-stats LOG.mcap [--json]
//! rt-control ctl SOCKET reset|quit|pause|resume|abort
//! ```

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use mobiscan_rt_control::alloc_count::CountingAlloc;
use mobiscan_rt_control::arm::ArmLink;
use mobiscan_rt_control::arm::serial::SerialLink;
use mobiscan_rt_control::can::CanBus;
use mobiscan_rt_control::can::replay::ReplayBus;
use mobiscan_rt_control::can::sim_bus::SimBus;
use mobiscan_rt_control::can::socketcan_bus::SocketCanBus;
use mobiscan_rt_control::clock::{Clock, MonotonicClock, SimClock};
use mobiscan_rt_control::controller::{Controller, CycleOutput, RunOptions, Step};
use mobiscan_rt_control::executive::{
    Executive, ExecutiveConfig, RunSummary, TimedEvent, TrackerSource,
};
use mobiscan_rt_control::lockstep::{LockstepClock, LockstepCounters, LockstepLink};
use mobiscan_rt_control::recorder::{Recorder, RecorderTx};
use mobiscan_rt_control::report::Event;
use mobiscan_rt_control::rt::{self, RtReport, RtRequest};
use mobiscan_rt_control::sensors::frame_tags::FrameTags;
use mobiscan_rt_control::sensors::gate::{ReceiveClock, SensorGate};
use mobiscan_rt_control::sensors::history::{ArmHistory, PoseHistory};
use mobiscan_rt_control::sensors::janitor::Janitor;
use mobiscan_rt_control::sensors::scanner::ScannerReceiver;
use mobiscan_rt_control::sensors::tracker::TrackerReceiver;
use mobiscan_rt_control::sensors::{SensorCounters, SensorSetup};
use mobiscan_rt_control::telemetry::{EventSink, Telemetry};
use mobiscan_rt_control::trace::{TraceReader, TraceWriter};
use mobiscan_shared::config::{CanBackendKind, RobotConfig};
use mobiscan_shared::mobile::Pose2;
use mobiscan_shared::systemd::{Notifier, Watchdog};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

#[derive(Parser, Debug)]
#[command(
    name = "rt-control",
    about = "mobiscan's deterministic control process for base and arm"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

// Parsed once at start-up: the size of the run arguments does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Cmd {
    /// Validate a robot configuration; exit 1 with the key named on error.
    CheckConfig {
        /// The YAML file.
        file: PathBuf,
    },
    /// Run the control cycle.
    Run(RunArgs),
    /// Re-run a recorded trace and check the outputs are bit-identical.
    Replay {
        /// The trace file.
        trace: PathBuf,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Subscribe to the frames stream (diagnostics and tests): counts,
    /// flags, gaps, latency; optionally one JSON line per frame.
    Listen(ListenArgs),
    /// Read a frame log (MCAP) and print what it holds and what was
    /// damaged (a log cut off by a crash still opens).
    LogStats {
        /// The log.
        log: PathBuf,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Send a command to a running rt-control's control socket.
    Ctl {
        /// The control socket.
        socket: PathBuf,
        /// reset | quit | pause | resume | abort
        command: String,
    },
}

#[derive(clap::Args, Debug)]
struct ListenArgs {
    /// Stop after this many seconds.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Stop after this many frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Subscribe but never read (a stalled consumer).
    #[arg(long)]
    never_read: bool,
    /// Stop once frames came and then none for this many seconds.
    #[arg(long)]
    idle_exit: Option<f64>,
    /// Write one JSON line per frame here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Create this file once subscribed.
    #[arg(long)]
    ready: Option<PathBuf>,
    /// Print one JSON summary object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Debug)]
struct RunArgs {
    /// Robot configuration.
    #[arg(long)]
    config: PathBuf,
    /// A scan plan from `processing plan` (validated against this robot's
    /// arm before anything moves); its steps come before any --step.
    #[arg(long)]
    plan: Option<PathBuf>,
    /// Where the base starts, world X,Y,THETA (default: the plan's start, or the origin).
    #[arg(long, allow_hyphen_values = true)]
    initial_pose: Option<String>,
    /// Mission steps in order: base:X,Y,THETA | arm-joints:Q1,...,Q6 | arm-line:X,Y,Z | wait:SECONDS.
    #[arg(long = "step")]
    steps: Vec<String>,
    /// Base goal X,Y,THETA (world frame), appended after --step.
    #[arg(long = "goal", allow_hyphen_values = true)]
    goals: Vec<String>,
    /// Arm Cartesian line to X,Y,Z (arm base frame, orientation kept), appended after --goal.
    #[arg(long = "arm-line", allow_hyphen_values = true)]
    arm_lines: Vec<String>,
    /// Use the simulator's sockets and pty in DIR (overrides the config's devices).
    #[arg(long)]
    sim_dir: Option<PathBuf>,
    /// Run in lockstep with the simulator (simulated clock; needs --sim-dir).
    #[arg(long)]
    lockstep: bool,
    /// In lockstep, let simulated time run no faster than the wall clock
    /// (for watching a mission live, e.g. on the operator page).
    #[arg(long, requires = "lockstep")]
    lockstep_paced: bool,
    /// LiDAR UDP bind address (overrides lidar.udp_bind).
    #[arg(long)]
    lidar_bind: Option<String>,
    /// Control socket path (default: DIR/rt-ctl.sock with --sim-dir).
    #[arg(long)]
    ctl_socket: Option<PathBuf>,
    /// End the run after this much (cycle-clock) time.
    #[arg(long)]
    max_seconds: Option<f64>,
    /// End the run when the mission is done or stopped on a fault.
    #[arg(long)]
    exit_when_done: bool,
    /// Record the inputs into this trace file (bit-identical replay).
    #[arg(long)]
    trace: Option<PathBuf>,
    /// Start the tracker and scanner receivers and publish frames, robot
    /// state, LiDAR scans and mission events over iceoryx2.
    #[arg(long)]
    sensors: bool,
    /// Tracker UDP bind address (overrides sensors.tracker.udp_bind).
    #[arg(long)]
    tracker_bind: Option<String>,
    /// Scanner UDP bind address (overrides sensors.scanner.udp_bind).
    #[arg(long)]
    scanner_bind: Option<String>,
    /// Record frames, poses, LiDAR scans, robot state and events to this
    /// MCAP log (ROS 2 encodings; see mobiscan_shared::record).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Scripted operator reset at this time (s since start; repeatable).
    #[arg(long = "reset-at")]
    reset_at: Vec<f64>,
    /// Free-running simulated clock (no sleeping; for candump-replay).
    #[arg(long)]
    sim_clock: bool,
    /// No arm link (an idle in-memory link; the arm never enables).
    #[arg(long)]
    no_arm: bool,
    /// Do not try SCHED_FIFO / mlockall / affinity.
    #[arg(long)]
    no_rt: bool,
    /// Print one JSON summary object on stdout.
    #[arg(long)]
    json: bool,
    /// Serve operator commands (pause, resume, abort, status) over
    /// iceoryx2 request-response (mobiscan_shared::command).
    #[arg(long)]
    operator: bool,
}

fn parse_floats(s: &str, n: usize, what: &str) -> Result<Vec<f64>> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what} {s:?}: expected {n} comma-separated numbers"))?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        bail!("{what} {s:?}: expected {n} finite comma-separated numbers");
    }
    Ok(v)
}

fn parse_step(s: &str) -> Result<Step> {
    let (kind, rest) = s
        .split_once(':')
        .with_context(|| format!("step {s:?}: expected KIND:VALUES"))?;
    Ok(match kind {
        "base" => {
            let v = parse_floats(rest, 3, "base step")?;
            Step::Base(Pose2 {
                x: v[0],
                y: v[1],
                theta: v[2],
            })
        }
        "arm-joints" => {
            let v = parse_floats(rest, 6, "arm-joints step")?;
            Step::ArmJoints([v[0], v[1], v[2], v[3], v[4], v[5]])
        }
        "arm-line" => {
            let v = parse_floats(rest, 3, "arm-line step")?;
            Step::ArmLine([v[0], v[1], v[2]])
        }
        "wait" => Step::Wait(parse_floats(rest, 1, "wait step")?[0].max(0.0)),
        other => bail!("step {s:?}: unknown kind {other:?} (base, arm-joints, arm-line, wait)"),
    })
}

/// Loads a plan, checks it against this robot's arm, and turns it into steps.
fn load_plan(
    path: &Path,
    cfg: &RobotConfig,
) -> Result<mobiscan_rt_control::plan_exec::PlanProgram> {
    let plan = mobiscan_shared::plan::Plan::load(path)?;
    let arm = cfg
        .arm_model()
        .map_err(|e| anyhow::anyhow!("{}: arm model: {e}", path.display()))?;
    plan.check_arm(&arm, &path.display().to_string())?;
    mobiscan_rt_control::plan_exec::PlanProgram::try_from_plan(&plan)
        .with_context(|| format!("{}", path.display()))
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

fn main() {
    init_logging();
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::CheckConfig { file } => check_config(&file).map(|()| RunEnd::Complete),
        Cmd::Run(args) => run(&args),
        Cmd::Replay { trace, json } => replay(&trace, json).map(|()| RunEnd::Complete),
        Cmd::Listen(args) => listen(&args).map(|()| RunEnd::Complete),
        Cmd::LogStats { log, json } => log_stats(&log, json).map(|()| RunEnd::Complete),
        Cmd::Ctl { socket, command } => ctl(&socket, &command).map(|()| RunEnd::Complete),
    };
    match result {
        Ok(RunEnd::Complete) => {}
        Ok(RunEnd::RecordingFailed) => std::process::exit(EXIT_RECORDING_FAILED),
        Err(e) => {
            eprintln!("rt-control: {e:#}");
            std::process::exit(1);
        }
    }
}

/// Exit status of a run whose recording stopped part-way (disk full, I/O
/// error): the mission itself ran to its end and its summary was printed,
/// but the log lacks its tail, which an unattended caller must notice. The
/// systemd unit does not restart on it (`RestartPreventExitStatus=3`).
const EXIT_RECORDING_FAILED: i32 = 3;

/// How a command that did not fail ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RunEnd {
    /// Everything asked for was done (the mission's own outcome, done or
    /// faulted, is in its summary).
    Complete,
    /// The run ended, but `--record` could not write the whole log.
    RecordingFailed,
}

fn check_config(file: &Path) -> Result<()> {
    let cfg = RobotConfig::load(file)?;
    println!(
        "{}: ok ({} wheels, {:?} base, {} ms cycle, CAN backend {:?})",
        file.display(),
        cfg.base.wheels.len(),
        cfg.base.kinematics,
        cfg.cycle.period_ms,
        cfg.can.backend
    );
    Ok(())
}

fn log_stats(path: &Path, json_out: bool) -> Result<()> {
    use mobiscan_shared::record::{LogItem, LogReader};
    let mut r = LogReader::open(path)?;
    let (mut frames, mut points, mut fusable, mut tracker, mut lidar, mut events, mut states) =
        (0u64, 0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let mut last_frame_id: Option<u64> = None;
    while let Some(item) = r.next_item() {
        match item {
            LogItem::Frame(f) => {
                frames += 1;
                points += f.points.len() as u64;
                fusable += u64::from(f.header.fusable());
                last_frame_id = Some(f.header.frame_id);
            }
            LogItem::TrackerPose(..) => tracker += 1,
            LogItem::Lidar(_) => lidar += 1,
            LogItem::Event(_) => events += 1,
            LogItem::RobotState(_) => states += 1,
        }
    }
    let st = r.stats();
    let v = json!({
        "frames": frames, "points": points, "fusable": fusable, "last_frame_id": last_frame_id,
        "tracker_poses": tracker, "lidar_scans": lidar, "events": events, "robot_states": states,
        "chunks_ok": st.chunks_ok, "chunks_bad": st.chunks_bad, "truncated_tail": st.truncated_tail,
        "bytes_lost": st.bytes_lost, "has_footer": st.has_footer, "frames_incomplete": st.frames_incomplete,
        "messages_bad": st.messages_bad, "problems": st.problems,
    });
    if json_out {
        println!("{v}");
    } else {
        eprintln!("{}: {v}", path.display());
    }
    Ok(())
}

fn listen(args: &ListenArgs) -> Result<()> {
    use mobiscan_shared::frame::{flags, service};
    use mobiscan_shared::ipc;
    use std::io::Write;
    let node = ipc::node("rt-control-listen")?;
    let svc = ipc::frames_service(&node, &ipc::scoped(service::FRAMES))?;
    let sub = svc
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("frames subscriber: {e}"))?;
    if let Some(r) = &args.ready {
        std::fs::write(r, b"ready").with_context(|| format!("cannot write {}", r.display()))?;
    }
    let mut out = match &args.out {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        )),
        None => None,
    };
    let t0 = std::time::Instant::now();
    let mut frames = 0u64;
    let mut points = 0u64;
    let mut gaps = 0u64;
    let mut fusable = 0u64;
    let mut last_id: Option<u64> = None;
    let mut flag_counts = [0u64; 6];
    let mut latency_us: Vec<u64> = Vec::new();
    let mut last_rx = std::time::Instant::now();
    while t0.elapsed().as_secs_f64() < args.seconds && args.frames.is_none_or(|n| frames < n) {
        if args.never_read {
            // Stay connected (as a consumer that hung after starting
            // would), but take nothing.
            use iceoryx2::port::update_connections::UpdateConnections;
            let _ = sub.update_connections();
            std::thread::sleep(std::time::Duration::from_millis(20));
            continue;
        }
        let sample = match sub.receive() {
            Ok(Some(s)) => s,
            Ok(None) => {
                if let Some(idle) = args.idle_exit
                    && frames > 0
                    && last_rx.elapsed().as_secs_f64() > idle
                {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_micros(500));
                continue;
            }
            Err(e) => bail!("frames: receive failed: {e}"),
        };
        let now = MonotonicClock.now();
        last_rx = std::time::Instant::now();
        let h = *sample.user_header();
        let pts = sample.payload();
        frames += 1;
        points += pts.len() as u64;
        if let Some(l) = last_id
            && h.frame_id > l + 1
        {
            gaps += h.frame_id - l - 1;
        }
        last_id = Some(h.frame_id);
        fusable += u64::from(h.fusable());
        for (k, c) in flag_counts.iter_mut().enumerate() {
            *c += u64::from(h.flags & (1 << k) != 0);
        }
        latency_us.push(now.saturating_sub(h.host_time_ns) / 1000);
        if let Some(o) = &mut out {
            let first = pts.first().map(|p| p.point_in_scanner);
            writeln!(
                o,
                "{}",
                json!({"frame_id": h.frame_id, "scanner_seq": h.scanner_seq, "flags": h.flags,
                       "host_time_ns": h.host_time_ns, "device_time_ns": h.device_time_ns,
                       "point_count": h.point_count, "points": pts.len(), "step": h.step,
                       "fusable": h.fusable(), "pose_quality": h.pose_quality, "pose_gap_us": h.pose_gap_us,
                       "world_from_scanner": {"translation": h.world_from_scanner.translation,
                                              "rotation": h.world_from_scanner.rotation},
                       "first_point": first})
            )?;
        }
    }
    if let Some(o) = &mut out {
        o.flush()?;
    }
    latency_us.sort_unstable();
    let pct = |q: f64| {
        latency_us
            .get(((latency_us.len() as f64 - 1.0) * q).round().max(0.0) as usize)
            .copied()
    };
    let names = [
        flags::INTERPOLATED,
        flags::EXTRAPOLATED,
        flags::POSE_LOST,
        flags::CLOCK_UNSYNCED,
        flags::SEQ_GAP,
        flags::TRUNCATED,
    ];
    debug_assert_eq!(names.len(), flag_counts.len());
    let v = json!({
        "frames": frames, "points": points, "frame_id_gaps": gaps, "fusable": fusable,
        "interpolated": flag_counts[0], "extrapolated": flag_counts[1], "pose_lost": flag_counts[2],
        "clock_unsynced": flag_counts[3], "seq_gap": flag_counts[4], "truncated": flag_counts[5],
        "latency_us_p50": pct(0.5), "latency_us_p99": pct(0.99),
        "seconds": t0.elapsed().as_secs_f64(),
    });
    if args.json {
        println!("{v}");
    } else {
        eprintln!("listen: {v}");
    }
    Ok(())
}

fn ctl(socket: &Path, command: &str) -> Result<()> {
    if !matches!(command, "reset" | "quit" | "pause" | "resume" | "abort") {
        bail!("unknown command {command:?} (reset, quit, pause, resume, abort)");
    }
    let s = std::os::unix::net::UnixDatagram::unbound()?;
    s.send_to(command.as_bytes(), socket)
        .with_context(|| format!("cannot reach {}", socket.display()))?;
    Ok(())
}

/// What the logger thread also does with mission events.
struct EventOut {
    publish: bool,
    recorder: Option<RecorderTx>,
}

fn spawn_logger(
    out: EventOut,
) -> (
    std::sync::mpsc::SyncSender<TimedEvent>,
    std::thread::JoinHandle<()>,
) {
    let (tx, rx) = std::sync::mpsc::sync_channel::<TimedEvent>(4096);
    let h = std::thread::Builder::new()
        .name("rt-log".into())
        .spawn(move || {
            let mut sink = match EventSink::new(out.publish, out.recorder) {
                Ok(s) => Some(s),
                Err(e) => {
                    tracing::warn!("mission events are not published: {e:#}");
                    None
                }
            };
            for (host_time_ns, e) in rx {
                if let Some(s) = &mut sink {
                    s.handle(&e, host_time_ns);
                }
                match e {
                    Event::FaultLatched(_) | Event::ResetRefused(_) => tracing::warn!("{e}"),
                    Event::BadInputFirst(..) => tracing::warn!("{e}"),
                    _ => tracing::info!("{e}"),
                }
            }
        })
        .unwrap_or_else(|_| std::thread::spawn(|| {}));
    (tx, h)
}

struct Backends {
    bus: Box<dyn CanBus>,
    link: Box<dyn ArmLink>,
}

fn open_backends(cfg: &RobotConfig, args: &RunArgs) -> Result<Backends> {
    let bus: Box<dyn CanBus> = match (&args.sim_dir, cfg.can.backend) {
        (Some(dir), _) => {
            Box::new(SimBus::builder(dir.join("can-rt.sock"), dir.join("can-sim.sock")).create()?)
        }
        (None, CanBackendKind::Sim) => {
            Box::new(SimBus::builder(&cfg.can.sim_socket, &cfg.can.sim_peer).create()?)
        }
        (None, CanBackendKind::Socketcan) => {
            Box::new(SocketCanBus::builder(&cfg.can.interface).create()?)
        }
        (None, CanBackendKind::CandumpReplay) => {
            let file = cfg
                .can
                .replay_file
                .as_deref()
                .context("can.replay_file is required for candump-replay")?;
            Box::new(ReplayBus::builder().file(file).create()?)
        }
    };
    let device = match &args.sim_dir {
        Some(dir) => dir.join("arm.pty").display().to_string(),
        None => cfg.arm.device.clone(),
    };
    let link: Box<dyn ArmLink> = if args.no_arm {
        Box::new(mobiscan_rt_control::arm::MemoryLink::default())
    } else {
        Box::new(SerialLink::builder(&device, cfg.arm.baud).open()?)
    };
    Ok(Backends { bus, link })
}

fn summary_json(
    exec_summary: &RunSummary,
    c: &Controller,
    rt_report: &RtReport,
    period_ns: u64,
    lockstep: bool,
) -> serde_json::Value {
    let r = c.report();
    let counters: serde_json::Map<String, serde_json::Value> = r
        .counters
        .nonzero()
        .map(|(k, n)| {
            (
                serde_json::to_value(k)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default(),
                json!(n),
            )
        })
        .collect();
    let p = c.pose();
    let stats = c.arm_client().decoder_stats();
    json!({
        "phase": c.phase(),
        "bus_phase": c.bus_phase(),
        "cycles": exec_summary.cycles,
        "period_ns": period_ns,
        "lockstep": lockstep,
        "steps_done": c.steps_done(),
        "faults_latched": r.latched().collect::<Vec<_>>(),
        "fault_history": r.history(),
        "bad_input": counters,
        "pose": {"x": p.x, "y": p.y, "theta": p.theta},
        "arm_joints": c.arm_joints(),
        "drives": c.drive_states().map(|(n, s)| json!({"node": n, "statusword": s})).collect::<Vec<_>>(),
        "metrics": c.metrics(),
        "arm_link": {"frames": stats.frames, "crc_errors": stats.crc_errors, "framing_errors": stats.framing_errors,
                      "discarded_bytes": stats.discarded_bytes, "acked_commands": c.arm_client().acked(), "retries": c.arm_client().retries()},
        "timing": exec_summary,
        "rt": rt_report,
    })
}

struct Parts {
    controller: Controller,
    lidar: std::net::UdpSocket,
    ctl: Option<std::os::unix::net::UnixDatagram>,
    operator: Option<Arc<mobiscan_rt_control::operator::OperatorLink>>,
    trace: Option<TraceWriter>,
    telemetry: Option<Arc<Telemetry>>,
    frame_tags: Option<Arc<FrameTags>>,
    tracker: Option<TrackerSource>,
    arm_poses: Option<Arc<ArmHistory>>,
    ecfg: ExecutiveConfig,
    progress: Arc<AtomicU64>,
}

fn execute<B: CanBus, L: ArmLink, C: Clock>(
    parts: Parts,
    bus: B,
    link: L,
    clock: C,
    events: &std::sync::mpsc::SyncSender<TimedEvent>,
    rt_report: &RtReport,
    on_end: impl FnOnce(&C),
) -> Result<(RunSummary, serde_json::Value, Option<TraceWriter>)> {
    let lockstep = std::any::type_name::<C>().contains("Lockstep");
    let mut b = Executive::builder(parts.controller, bus, link, clock)
        .config(parts.ecfg)
        .lidar(parts.lidar)
        .progress(parts.progress);
    if let Some(s) = parts.ctl {
        b = b.control(s);
    }
    if let Some(o) = parts.operator {
        b = b.operator(o);
    }
    if let Some(t) = parts.trace {
        b = b.trace(t);
    }
    if let Some(t) = parts.telemetry {
        b = b.telemetry(t);
    }
    if let Some(c) = parts.frame_tags {
        b = b.frame_tags(c);
    }
    if let Some(t) = parts.tracker {
        b = b.tracker(t);
    }
    if let Some(h) = parts.arm_poses {
        b = b.arm_poses(h);
    }
    let mut exec = b.create();
    let result = exec.run(events);
    on_end(exec.clock());
    let s = result?;
    let j = summary_json(
        &s,
        exec.controller(),
        rt_report,
        parts.ecfg.period_ns,
        lockstep,
    );
    Ok((s, j, exec.take_trace()))
}

/// The operator command link and its server thread, when enabled.
fn operator_link(
    enabled: bool,
) -> Result<(
    Option<Arc<mobiscan_rt_control::operator::OperatorLink>>,
    Option<mobiscan_rt_control::operator::OperatorServer>,
)> {
    if !enabled {
        return Ok((None, None));
    }
    let link = Arc::new(mobiscan_rt_control::operator::OperatorLink::new());
    let service = mobiscan_shared::command::service_name();
    let server = mobiscan_rt_control::operator::OperatorServer::spawn(link.clone(), &service)?;
    tracing::info!("operator commands on iceoryx2 service {service}");
    Ok((Some(link), Some(server)))
}

fn run(args: &RunArgs) -> Result<RunEnd> {
    let cfg_text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let mut cfg = RobotConfig::from_yaml_str(&cfg_text, &args.config.display().to_string())?;
    if let Some(b) = &args.lidar_bind {
        cfg.lidar.udp_bind = b.clone();
    }
    if args.lockstep && args.sim_dir.is_none() {
        bail!("--lockstep needs --sim-dir");
    }
    let mut opts = RunOptions {
        exit_when_done: args.exit_when_done,
        ..RunOptions::default()
    };
    let program = match &args.plan {
        Some(path) => Some(load_plan(path, &cfg)?),
        None => None,
    };
    if let Some(p) = &program {
        opts.steps = p.steps().clone();
        opts.initial_pose = p.initial_pose();
    }
    if let Some(text) = &args.initial_pose {
        let v = parse_floats(text, 3, "--initial-pose")?;
        opts.initial_pose = Pose2 {
            x: v[0],
            y: v[1],
            theta: v[2],
        };
    }
    let mut push = |s: Step| {
        opts.steps.push(s).map_err(|_| {
            anyhow::anyhow!(
                "at most {} mission steps",
                mobiscan_rt_control::controller::MAX_STEPS
            )
        })
    };
    for s in &args.steps {
        push(parse_step(s)?)?;
    }
    for g in &args.goals {
        push(parse_step(&format!("base:{g}"))?)?;
    }
    for l in &args.arm_lines {
        push(parse_step(&format!("arm-line:{l}"))?)?;
    }
    for t in &args.reset_at {
        if !(t.is_finite() && *t >= 0.0) {
            bail!("--reset-at {t}: expected seconds >= 0");
        }
        opts.scripted
            .push((
                (t * 1e9) as u64,
                mobiscan_rt_control::controller::Command::Reset,
            ))
            .map_err(|_| anyhow::anyhow!("at most 8 --reset-at"))?;
    }
    let period_ns = cfg.period_ns();
    let max_cycles = args
        .max_seconds
        .map(|s| (s * 1e9 / period_ns as f64).ceil() as u64);
    let controller = Controller::new(&cfg, opts.clone())?;
    let backends = open_backends(&cfg, args)?;
    let lidar = std::net::UdpSocket::bind(&cfg.lidar.udp_bind)
        .with_context(|| format!("cannot bind LiDAR socket {}", cfg.lidar.udp_bind))?;
    lidar.set_nonblocking(true)?;
    let ctl_path = args
        .ctl_socket
        .clone()
        .or_else(|| args.sim_dir.as_ref().map(|d| d.join("rt-ctl.sock")));
    let ctl = match &ctl_path {
        Some(p) => {
            let _ = std::fs::remove_file(p);
            let s = std::os::unix::net::UnixDatagram::bind(p)
                .with_context(|| format!("cannot bind control socket {}", p.display()))?;
            s.set_nonblocking(true)?;
            Some(s)
        }
        None => None,
    };
    let trace = args
        .trace
        .as_ref()
        .map(|_| TraceWriter::with_capacity(256 << 20, &cfg_text, &opts));
    if args.sim_clock && max_cycles.is_none() && !args.exit_when_done {
        bail!("--sim-clock runs as fast as it can: give --max-seconds or --exit-when-done");
    }
    let realtime = !(args.no_rt || args.lockstep || args.sim_clock);
    // Placement, step 1 (rt.rs): every thread started from here on (the
    // receivers, janitor, recorder, telemetry, logger, operator server)
    // inherits normal scheduling and the helper CPUs; the cycle's own
    // priority and CPU are applied last, just before the first cycle.
    let mut rt_report = if realtime {
        rt::apply_helpers(&rt::HelperRequest {
            cpus: cfg.cycle.helper_cpus.clone(),
            lock_memory: cfg.cycle.lock_memory,
            cycle_priority: cfg.cycle.rt_priority,
        })
    } else {
        RtReport::default()
    };
    // Receivers at SCHED_FIFO while the cycle is refused it would outrank
    // the cycle: then they stay at normal scheduling too.
    let raise_receivers = realtime && rt_report.cycle_fifo_permitted;
    if realtime && !raise_receivers && cfg.cycle.receiver_priority > 0 {
        tracing::warn!(
            "cycle.receiver_priority {} not applied: the cycle's SCHED_FIFO {} is not permitted, and the receivers must never outrank the cycle",
            cfg.cycle.receiver_priority,
            cfg.cycle.rt_priority
        );
    }
    // In lockstep the receivers run on the tick's time, and each tick waits
    // for them (sensors/gate.rs): the same plan gives the same frames.
    let sensor_gate = (args.lockstep && args.sensors).then(|| Arc::new(SensorGate::default()));
    let receive_clock = match &sensor_gate {
        Some(g) => ReceiveClock::Lockstep(g.clone()),
        None => ReceiveClock::Monotonic,
    };
    let mut streams = start_streams(&cfg, args, raise_receivers, &receive_clock)?;
    if let Some(p) = &program {
        // Before the first cycle: frames are tagged by station, and not
        // published while the scanner is off between sweeps.
        streams.frame_tags.set_plan(p.frame_tags().into());
    }
    let (events, logger) = spawn_logger(EventOut {
        publish: streams.publish,
        recorder: streams.recorder_tx.clone(),
    });
    streams.recorder_tx = None;
    // SIGTERM/SIGINT become a Quit at the next cycle (controlled stop,
    // drives off, then the run ends).
    mobiscan_shared::signals::install_termination_handlers();
    // The server thread lives until the end of the run.
    let (operator, _operator_server) = operator_link(args.operator)?;
    let ecfg = ExecutiveConfig {
        period_ns,
        max_cycles,
    };
    // systemd (Type=notify): READY once the first cycle has run, then a
    // status line now and then; the watchdog pings only while cycles complete.
    let notifier = Notifier::from_env();
    let progress = Arc::new(AtomicU64::new(0));
    let hz = 1e9 / period_ns.max(1) as f64;
    let _watchdog = Watchdog::builder(notifier, progress.clone())
        .ready_on_first_progress(format!("control cycle running at {hz:.0} Hz"))
        .status_every(std::time::Duration::from_secs(5), |cycles| {
            format!("{cycles} cycles")
        })
        .create()
        .context("cannot start the systemd watchdog thread")?;
    // Placement, step 3: every other thread is running; only the main
    // thread, which runs the cycle, gets SCHED_FIFO and the cycle's CPU.
    if realtime {
        rt_report.merge(rt::apply(&RtRequest {
            priority: cfg.cycle.rt_priority,
            cpu: cfg.cycle.cpu,
            lock_memory: false,
        }));
    }
    for w in rt_report.warnings() {
        tracing::warn!("{w}");
    }
    let (summary, json_value, trace) = if args.lockstep {
        let dir = args
            .sim_dir
            .as_deref()
            .context("--lockstep needs --sim-dir")?;
        let counters = Arc::new(LockstepCounters::default());
        let mut builder = LockstepClock::builder(
            dir.join("lockstep-rt.sock"),
            dir.join("lockstep-sim.sock"),
            counters.clone(),
        );
        if let Some(g) = &sensor_gate {
            builder = builder.sensors(g.clone());
        }
        let clock = builder.paced(args.lockstep_paced).create()?;
        let link = LockstepLink::new(backends.link, counters);
        let parts = Parts {
            controller,
            lidar,
            ctl,
            operator,
            trace,
            telemetry: streams.telemetry.clone(),
            frame_tags: Some(streams.frame_tags.clone()),
            tracker: streams.tracker.take(),
            arm_poses: streams.arm_poses.clone(),
            ecfg,
            progress,
        };
        execute(parts, backends.bus, link, clock, &events, &rt_report, |c| {
            c.quit();
        })?
    } else if args.sim_clock {
        let parts = Parts {
            controller,
            lidar,
            ctl,
            operator,
            trace,
            telemetry: streams.telemetry.clone(),
            frame_tags: Some(streams.frame_tags.clone()),
            tracker: streams.tracker.take(),
            arm_poses: streams.arm_poses.clone(),
            ecfg,
            progress,
        };
        execute(
            parts,
            backends.bus,
            backends.link,
            SimClock::new(0),
            &events,
            &rt_report,
            |_| {},
        )?
    } else {
        let parts = Parts {
            controller,
            lidar,
            ctl,
            operator,
            trace,
            telemetry: streams.telemetry.clone(),
            frame_tags: Some(streams.frame_tags.clone()),
            tracker: streams.tracker.take(),
            arm_poses: streams.arm_poses.clone(),
            ecfg,
            progress,
        };
        execute(
            parts,
            backends.bus,
            backends.link,
            MonotonicClock,
            &events,
            &rt_report,
            |_| {},
        )?
    };
    // A failed notification only matters to systemd, which then times out.
    let _ = notifier.stopping();
    drop(events);
    let _ = logger.join();
    let (sensors_json, record_json) = streams.stop()?;
    let mut json_value = json_value;
    json_value["sensors"] = sensors_json;
    json_value["recording"] = record_json;
    if let (Some(path), Some(t)) = (&args.trace, trace) {
        std::fs::write(path, t.bytes())
            .with_context(|| format!("cannot write trace {}", path.display()))?;
    }
    if let Some(p) = &ctl_path {
        let _ = std::fs::remove_file(p);
    }
    if args.json {
        println!("{json_value}");
    } else {
        eprintln!(
            "rt-control: {} cycles, phase {:?}, wake latency p50 {:.3} ms p99 {:.3} ms max {:.3} ms, {} overruns, {} allocations in cycle",
            summary.cycles,
            json_value["phase"],
            summary.wake_latency.p50_ns as f64 / 1e6,
            summary.wake_latency.p99_ns as f64 / 1e6,
            summary.wake_latency.max_ns as f64 / 1e6,
            summary.overruns,
            summary.cycle_allocations
        );
    }
    let recording = &json_value["recording"];
    if recording["stats"]["failed"] == true {
        // The cause was logged once when it happened ("recording stopped").
        eprintln!(
            "rt-control: recording {} is incomplete: {} of {} frames durable (exit status {EXIT_RECORDING_FAILED})",
            recording["path"].as_str().unwrap_or("?"),
            recording["stats"]["frames_durable"],
            recording["stats"]["frames"],
        );
        return Ok(RunEnd::RecordingFailed);
    }
    Ok(RunEnd::Complete)
}

/// The receiver, telemetry and recorder threads of one run.
struct Streams {
    publish: bool,
    counters: Option<Arc<SensorCounters>>,
    /// The mission state the cycle tags scanner frames with.
    frame_tags: Arc<FrameTags>,
    /// Messages the recorder's full queue refused.
    record_dropped: Arc<AtomicU64>,
    telemetry: Option<Arc<Telemetry>>,
    /// The tracker's pose history as the cycle's input (base localisation).
    tracker: Option<TrackerSource>,
    /// The arm's per-cycle forward kinematics, written by the cycle and
    /// read by the scanner thread.
    arm_poses: Option<Arc<ArmHistory>>,
    recorder: Option<Recorder>,
    recorder_tx: Option<RecorderTx>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

fn start_streams(
    cfg: &RobotConfig,
    args: &RunArgs,
    raise_receivers: bool,
    clock: &ReceiveClock,
) -> Result<Streams> {
    let counters = Arc::new(SensorCounters::new());
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut s = Streams {
        publish: args.sensors && cfg.pipeline.publish,
        counters: None,
        frame_tags: Arc::new(FrameTags::new()),
        record_dropped: Arc::default(),
        telemetry: None,
        tracker: None,
        arm_poses: None,
        recorder: None,
        recorder_tx: None,
        stop: stop.clone(),
        threads: Vec::new(),
    };
    if let Some(path) = &args.record {
        if cfg.recording.compress {
            tracing::warn!(
                "recording.compress: this build writes uncompressed chunks (no zstd); recording uncompressed"
            );
        }
        let opts = mobiscan_shared::record::LogWriterOptions {
            chunk_bytes: cfg.recording.chunk_bytes,
        };
        let pool = cfg.recording.queue.clamp(8, 256);
        let (rec, tx) = Recorder::start(
            path,
            &opts,
            cfg.recording.flush_ms,
            pool,
            cfg.recording.queue,
            s.record_dropped.clone(),
        )?;
        s.recorder = Some(rec);
        s.recorder_tx = Some(tx);
        s.counters = Some(counters.clone());
    }
    if !args.sensors && args.record.is_none() {
        return Ok(s);
    }
    let telemetry = Arc::new(Telemetry::new(cfg.pipeline.state_rate_hz, args.lockstep));
    s.threads.push(
        telemetry
            .clone()
            .spawn(s.publish, s.recorder_tx.clone(), stop.clone())?,
    );
    s.telemetry = Some(telemetry);
    if !args.sensors {
        return Ok(s);
    }
    s.counters = Some(counters.clone());
    let mut setup = SensorSetup::from_config(cfg);
    setup.publish = s.publish;
    if !raise_receivers {
        setup.receiver_priority = 0;
    }
    if let Some(b) = &args.tracker_bind {
        setup.tracker_bind = b.clone();
    }
    if let Some(b) = &args.scanner_bind {
        setup.scanner_bind = b.clone();
    }
    let tsock = std::net::UdpSocket::bind(&setup.tracker_bind)
        .with_context(|| format!("cannot bind tracker socket {}", setup.tracker_bind))?;
    let ssock = std::net::UdpSocket::bind(&setup.scanner_bind)
        .with_context(|| format!("cannot bind scanner socket {}", setup.scanner_bind))?;
    // Profiles are ~40 kB each: a deep receive buffer absorbs scheduling hiccups.
    set_rcvbuf(&ssock, 8 << 20);
    let history = Arc::new(PoseHistory::new(4096));
    s.tracker = Some(TrackerSource::new(
        history.clone(),
        &setup.world_from_tracker,
        &setup.marker_from_scanner,
    ));
    let tracker = TrackerReceiver::new(
        history.clone(),
        counters.clone(),
        setup.clock,
        setup.tracker_latency_ns,
        s.recorder_tx.clone(),
    );
    s.threads
        .push(tracker.spawn(tsock, stop.clone(), clock.clone(), setup.receiver_priority)?);
    let publishing = setup.publish;
    // Half a second of control cycles: a frame is decided within the
    // tracker wait (tens of ms) of its exposure.
    let arm_poses = Arc::new(ArmHistory::new(256));
    s.arm_poses = Some(arm_poses.clone());
    let scanner = ScannerReceiver::new(setup, history, counters.clone(), s.recorder_tx.clone())
        .with_arm_history(arm_poses)
        .with_frame_tags(s.frame_tags.clone());
    s.threads
        .push(scanner.spawn(ssock, stop.clone(), clock.clone())?);
    if publishing {
        // A kill -9ed subscriber's port is removed within a second.
        s.threads
            .push(Janitor::new(std::time::Duration::from_secs(1)).spawn(counters, stop)?);
    }
    Ok(s)
}

fn set_rcvbuf(sock: &std::net::UdpSocket, bytes: i32) {
    use std::os::fd::AsRawFd;
    // SAFETY: a valid socket fd and a pointer to an int of the stated size.
    let r = unsafe {
        libc::setsockopt(
            sock.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&bytes as *const i32).cast(),
            size_of::<i32>() as libc::socklen_t,
        )
    };
    if r != 0 {
        tracing::warn!("SO_RCVBUF {bytes}: {}", std::io::Error::last_os_error());
    }
}

impl Streams {
    /// Stops the threads, finishes the log; the sensor and recording reports.
    fn stop(mut self) -> Result<(serde_json::Value, serde_json::Value)> {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        self.recorder_tx = None;
        let mut sensors = self
            .counters
            .as_ref()
            .map_or(serde_json::Value::Null, |c| c.to_json());
        if let Some(m) = sensors.as_object_mut() {
            m.insert(
                "record_dropped".into(),
                self.record_dropped.load(Ordering::Relaxed).into(),
            );
        }
        let record = match self.recorder.take() {
            Some(r) => {
                let path = r.path().to_path_buf();
                let st = r
                    .finish()
                    .with_context(|| format!("recording {}", path.display()))?;
                json!({"path": path, "stats": st})
            }
            None => serde_json::Value::Null,
        };
        Ok((sensors, record))
    }
}

fn replay(path: &Path, json_out: bool) -> Result<()> {
    let data = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let reader = TraceReader::parse(data).with_context(|| format!("{}", path.display()))?;
    let cfg = RobotConfig::from_yaml_str(
        reader.config_yaml(),
        &format!("{} (embedded config)", path.display()),
    )?;
    let mut c = Controller::new(&cfg, reader.options().clone())?;
    let mut out = CycleOutput::default();
    let mut cycles = 0u64;
    let mut mismatches = 0u64;
    let mut first_mismatch: Option<u64> = None;
    let mut chain: u64 = 0xcbf2_9ce4_8422_2325;
    for rec in reader.cycles() {
        let rec = rec.with_context(|| format!("{}", path.display()))?;
        c.step(&rec.input(), &mut out);
        let _ = c.take_events();
        let h = out.hash();
        chain = (chain ^ h).wrapping_mul(0x0000_0100_0000_01B3);
        if h != rec.out_hash {
            mismatches += 1;
            first_mismatch.get_or_insert(rec.cycle);
        }
        cycles += 1;
    }
    let p = c.pose();
    let v = json!({
        "cycles": cycles,
        "mismatches": mismatches,
        "first_mismatch_cycle": first_mismatch,
        "output_chain_hash": format!("{chain:016x}"),
        "phase": c.phase(),
        "pose": {"x": p.x, "y": p.y, "theta": p.theta},
        "faults_latched": c.report().latched().collect::<Vec<_>>(),
    });
    if json_out {
        println!("{v}");
    } else {
        eprintln!("replayed {cycles} cycles: {mismatches} output mismatches (chain {chain:016x})");
    }
    if mismatches > 0 {
        bail!(
            "{}: {mismatches} cycles differ, first at cycle {:?}",
            path.display(),
            first_mismatch
        );
    }
    Ok(())
}
