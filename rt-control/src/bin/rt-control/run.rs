//! `rt-control run`: one mission. Opens the CAN and arm backends, starts
//! the receiver, telemetry and recorder threads (`streams`), builds the
//! executive around the controller on the chosen clock (monotonic, or the
//! simulator's lockstep) and runs it to the end; prints the summary.

use crate::streams::start_streams;
use crate::{EXIT_RECORDING_FAILED, RunEnd};
use anyhow::{Context, Result, bail};
use mobiscan_rt_control::arm::ArmLink;
use mobiscan_rt_control::arm::serial::SerialLink;
use mobiscan_rt_control::can::CanBus;
use mobiscan_rt_control::can::replay::ReplayBus;
use mobiscan_rt_control::can::sim_bus::SimBus;
use mobiscan_rt_control::can::socketcan_bus::SocketCanBus;
use mobiscan_rt_control::clock::{Clock, MonotonicClock, SimClock};
use mobiscan_rt_control::controller::{Controller, RunOptions, Step};
use mobiscan_rt_control::executive::{
    Executive, ExecutiveConfig, RunSummary, TimedEvent, TrackerSource,
};
use mobiscan_rt_control::lockstep::{LockstepClock, LockstepCounters, LockstepLink};
use mobiscan_rt_control::recorder::RecorderTx;
use mobiscan_rt_control::report::Event;
use mobiscan_rt_control::rt::{self, RtReport, RtRequest};
use mobiscan_rt_control::sensors::frame_tags::FrameTags;
use mobiscan_rt_control::sensors::gate::{ReceiveClock, SensorGate};
use mobiscan_rt_control::sensors::history::ArmHistory;
use mobiscan_rt_control::telemetry::{EventSink, Telemetry};
use mobiscan_rt_control::trace::TraceWriter;
use mobiscan_shared::config::{CanBackendKind, RobotConfig};
use mobiscan_shared::mobile::Pose2;
use mobiscan_shared::systemd::{Notifier, Watchdog};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicU64;

#[derive(clap::Args, Debug)]
pub(crate) struct RunArgs {
    /// Robot configuration.
    #[arg(long)]
    pub(crate) config: PathBuf,
    /// A scan plan from `processing plan` (validated against this robot's
    /// arm before anything moves); its steps come before any --step.
    #[arg(long)]
    pub(crate) plan: Option<PathBuf>,
    /// Where the base starts, world X,Y,THETA (default: the plan's start, or the origin).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) initial_pose: Option<String>,
    /// Mission steps in order: base:X,Y,THETA | arm-joints:Q1,...,Q6 | arm-line:X,Y,Z | wait:SECONDS.
    #[arg(long = "step")]
    pub(crate) steps: Vec<String>,
    /// Base goal X,Y,THETA (world frame), appended after --step.
    #[arg(long = "goal", allow_hyphen_values = true)]
    pub(crate) goals: Vec<String>,
    /// Arm Cartesian line to X,Y,Z (arm base frame, orientation kept), appended after --goal.
    #[arg(long = "arm-line", allow_hyphen_values = true)]
    pub(crate) arm_lines: Vec<String>,
    /// Use the simulator's sockets and pty in DIR (overrides the config's devices).
    #[arg(long)]
    pub(crate) sim_dir: Option<PathBuf>,
    /// Run in lockstep with the simulator (simulated clock; needs --sim-dir).
    #[arg(long)]
    pub(crate) lockstep: bool,
    /// In lockstep, let simulated time run no faster than the wall clock
    /// (for watching a mission live, e.g. on the operator page).
    #[arg(long, requires = "lockstep")]
    pub(crate) lockstep_paced: bool,
    /// LiDAR UDP bind address (overrides lidar.udp_bind).
    #[arg(long)]
    pub(crate) lidar_bind: Option<String>,
    /// Control socket path (default: DIR/rt-ctl.sock with --sim-dir).
    #[arg(long)]
    pub(crate) ctl_socket: Option<PathBuf>,
    /// End the run after this much (cycle-clock) time.
    #[arg(long)]
    pub(crate) max_seconds: Option<f64>,
    /// End the run when the mission is done or stopped on a fault.
    #[arg(long)]
    pub(crate) exit_when_done: bool,
    /// Record the inputs into this trace file (bit-identical replay).
    #[arg(long)]
    pub(crate) trace: Option<PathBuf>,
    /// Start the tracker and scanner receivers and publish frames, robot
    /// state, LiDAR scans and mission events over iceoryx2.
    #[arg(long)]
    pub(crate) sensors: bool,
    /// Tracker UDP bind address (overrides sensors.tracker.udp_bind).
    #[arg(long)]
    pub(crate) tracker_bind: Option<String>,
    /// Scanner UDP bind address (overrides sensors.scanner.udp_bind).
    #[arg(long)]
    pub(crate) scanner_bind: Option<String>,
    /// Record frames, poses, LiDAR scans, robot state and events to this
    /// MCAP log (ROS 2 encodings; see mobiscan_shared::record).
    #[arg(long)]
    pub(crate) record: Option<PathBuf>,
    /// Scripted operator reset at this time (s since start; repeatable).
    #[arg(long = "reset-at")]
    pub(crate) reset_at: Vec<f64>,
    /// Free-running simulated clock (no sleeping; for candump-replay).
    #[arg(long)]
    pub(crate) sim_clock: bool,
    /// No arm link (an idle in-memory link; the arm never enables).
    #[arg(long)]
    pub(crate) no_arm: bool,
    /// Do not try SCHED_FIFO / mlockall / affinity.
    #[arg(long)]
    pub(crate) no_rt: bool,
    /// Print one JSON summary object on stdout.
    #[arg(long)]
    pub(crate) json: bool,
    /// Serve operator commands (pause, resume, abort, status) over
    /// iceoryx2 request-response (mobiscan_shared::command).
    #[arg(long)]
    pub(crate) operator: bool,
}

pub(crate) fn parse_floats(s: &str, n: usize, what: &str) -> Result<Vec<f64>> {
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

pub(crate) fn parse_step(s: &str) -> Result<Step> {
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
pub(crate) fn load_plan(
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

/// What the logger thread also does with mission events.
pub(crate) struct EventOut {
    publish: bool,
    recorder: Option<RecorderTx>,
}

pub(crate) fn spawn_logger(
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

pub(crate) struct Backends {
    bus: Box<dyn CanBus>,
    link: Box<dyn ArmLink>,
}

pub(crate) fn open_backends(cfg: &RobotConfig, args: &RunArgs) -> Result<Backends> {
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

pub(crate) fn summary_json(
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

pub(crate) struct Parts {
    controller: Controller,
    lidar: std::net::UdpSocket,
    ctl: Option<std::os::unix::net::UnixDatagram>,
    operator: Option<Arc<mobiscan_rt_control::command_server::CommandLink>>,
    trace: Option<TraceWriter>,
    telemetry: Option<Arc<Telemetry>>,
    frame_tags: Arc<FrameTags>,
    tracker: Option<TrackerSource>,
    arm_poses: Option<Arc<ArmHistory>>,
    ecfg: ExecutiveConfig,
    progress: Arc<AtomicU64>,
}

pub(crate) fn execute<B: CanBus, L: ArmLink, C: Clock>(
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
        .frame_tags(parts.frame_tags)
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
pub(crate) fn operator_link(
    enabled: bool,
) -> Result<(
    Option<Arc<mobiscan_rt_control::command_server::CommandLink>>,
    Option<mobiscan_rt_control::command_server::CommandServer>,
)> {
    if !enabled {
        return Ok((None, None));
    }
    let link = Arc::new(mobiscan_rt_control::command_server::CommandLink::new());
    let service = mobiscan_shared::command::service_name();
    let server = mobiscan_rt_control::command_server::CommandServer::spawn(link.clone(), &service)?;
    tracing::info!("operator commands on iceoryx2 service {service}");
    Ok((Some(link), Some(server)))
}

/// The controller's options from the command line and the plan: its steps
/// (the plan's, then `--step`, `--goal`, `--arm-line`), the start pose and
/// scripted resets.
fn run_options(
    args: &RunArgs,
    program: Option<&mobiscan_rt_control::plan_exec::PlanProgram>,
) -> Result<RunOptions> {
    let mut opts = RunOptions {
        exit_when_done: args.exit_when_done,
        ..RunOptions::default()
    };
    if let Some(p) = program {
        opts.steps = p.steps().to_vec();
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
        if opts.steps.len() >= mobiscan_rt_control::controller::MAX_STEPS {
            anyhow::bail!(
                "at most {} mission steps",
                mobiscan_rt_control::controller::MAX_STEPS
            );
        }
        opts.steps.push(s);
        Ok(())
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
    Ok(opts)
}

/// The control socket (`rt-control ctl`, and the simulator's lockstep
/// runs): `--ctl-socket`, else `rt-ctl.sock` in `--sim-dir`, else none.
fn bind_control_socket(
    args: &RunArgs,
) -> Result<(Option<PathBuf>, Option<std::os::unix::net::UnixDatagram>)> {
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
    Ok((ctl_path, ctl))
}

/// Placement, step 1 (rt.rs): every thread started from here on (the
/// receivers, janitor, recorder, telemetry, logger, operator server)
/// inherits normal scheduling and the helper CPUs; the cycle's own priority
/// and CPU are applied last, just before the first cycle. Returns the
/// report so far and whether the receivers may be raised to SCHED_FIFO.
fn place_helpers(realtime: bool, cfg: &RobotConfig) -> (RtReport, bool) {
    let rt_report = if realtime {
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
    (rt_report, raise_receivers)
}

/// The run's summary: one JSON object on stdout with `--json`, else a line
/// on stderr.
fn print_summary(json: bool, summary: &RunSummary, json_value: &serde_json::Value) {
    if json {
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
}

/// Runs the executive to the end on the clock the command line chose: the
/// simulator's lockstep ticks (`--lockstep`), a simulated clock that jumps
/// to each deadline (`--sim-clock`), or the host's monotonic clock.
fn execute_on_clock(
    args: &RunArgs,
    parts: Parts,
    backends: Backends,
    sensor_gate: Option<&Arc<SensorGate>>,
    events: &std::sync::mpsc::SyncSender<TimedEvent>,
    rt_report: &RtReport,
) -> Result<(RunSummary, serde_json::Value, Option<TraceWriter>)> {
    Ok(if args.lockstep {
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
        if let Some(g) = sensor_gate {
            builder = builder.sensors(g.clone());
        }
        let clock = builder.paced(args.lockstep_paced).create()?;
        let link = LockstepLink::new(backends.link, counters);
        execute(parts, backends.bus, link, clock, events, rt_report, |c| {
            c.quit();
        })?
    } else if args.sim_clock {
        execute(
            parts,
            backends.bus,
            backends.link,
            SimClock::new(0),
            events,
            rt_report,
            |_| {},
        )?
    } else {
        execute(
            parts,
            backends.bus,
            backends.link,
            MonotonicClock,
            events,
            rt_report,
            |_| {},
        )?
    })
}

pub(crate) fn run(args: &RunArgs) -> Result<RunEnd> {
    let cfg_text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let mut cfg = RobotConfig::from_yaml_str(&cfg_text, &args.config.display().to_string())?;
    if let Some(b) = &args.lidar_bind {
        cfg.lidar.udp_bind = b.clone();
    }
    if args.lockstep && args.sim_dir.is_none() {
        bail!("--lockstep needs --sim-dir");
    }
    let program = match &args.plan {
        Some(path) => Some(load_plan(path, &cfg)?),
        None => None,
    };
    let opts = run_options(args, program.as_ref())?;
    let period_ns = cfg.period_ns();
    let max_cycles = args
        .max_seconds
        .map(|s| (s * 1e9 / period_ns as f64).ceil() as u64);
    let controller = Controller::new(&cfg, opts.clone())?;
    let backends = open_backends(&cfg, args)?;
    let lidar = std::net::UdpSocket::bind(&cfg.lidar.udp_bind)
        .with_context(|| format!("cannot bind LiDAR socket {}", cfg.lidar.udp_bind))?;
    lidar.set_nonblocking(true)?;
    let (ctl_path, ctl) = bind_control_socket(args)?;
    let trace = args
        .trace
        .as_ref()
        .map(|_| TraceWriter::with_capacity(256 << 20, &cfg_text, &opts));
    if args.sim_clock && max_cycles.is_none() && !args.exit_when_done {
        bail!("--sim-clock runs as fast as it can: give --max-seconds or --exit-when-done");
    }
    let realtime = !(args.no_rt || args.lockstep || args.sim_clock);
    let (mut rt_report, raise_receivers) = place_helpers(realtime, &cfg);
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
    let parts = Parts {
        controller,
        lidar,
        ctl,
        operator,
        trace,
        telemetry: streams.telemetry.clone(),
        frame_tags: streams.frame_tags.clone(),
        tracker: streams.tracker.take(),
        arm_poses: streams.arm_poses.clone(),
        ecfg,
        progress,
    };
    let (summary, json_value, trace) = execute_on_clock(
        args,
        parts,
        backends,
        sensor_gate.as_ref(),
        &events,
        &rt_report,
    )?;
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
    print_summary(args.json, &summary, &json_value);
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
