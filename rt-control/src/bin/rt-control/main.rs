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
use mobiscan_shared::config::RobotConfig;
use std::path::{Path, PathBuf};

mod listen;
mod log_stats;
mod replay;
mod run;
mod streams;

use listen::{ListenArgs, listen};
use log_stats::log_stats;
use replay::replay;
use run::{RunArgs, run};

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
pub(crate) const EXIT_RECORDING_FAILED: i32 = 3;

/// How a command that did not fail ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum RunEnd {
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

fn ctl(socket: &Path, command: &str) -> Result<()> {
    if !matches!(command, "reset" | "quit" | "pause" | "resume" | "abort") {
        bail!("unknown command {command:?} (reset, quit, pause, resume, abort)");
    }
    let s = std::os::unix::net::UnixDatagram::unbound()?;
    s.send_to(command.as_bytes(), socket)
        .with_context(|| format!("cannot reach {}", socket.display()))?;
    Ok(())
}
