//! `processing`: the command-line front of mobiscan's processing side.
//!
//! Each subcommand lives in its own module; they share error reporting
//! (one line naming the file and position, exit status 1) and progress bars.

mod calibrate_hand_eye;
mod denoise;
mod inspect;
mod operator;
mod plan;
mod reconstruct;
mod register;
mod register_multi;
mod replay;
mod serve;
mod survey;
mod tracker_bundle;

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser, Debug)]
#[command(
    name = "processing",
    version,
    about = "mobiscan processing: denoise, register, fuse, inspect"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Hand-eye calibration (AX = XB): tracker marker on the flange from arm and tracker poses.
    CalibrateHandEye(calibrate_hand_eye::CalibrateHandEyeArgs),
    /// Statistical Outlier Removal (paper §3.1).
    Denoise(denoise::DenoiseArgs),
    /// Compare a measured cloud with its design model and write the report.
    Inspect(inspect::InspectArgs),
    /// Mesh the measured surface (TSDF fusion, marching tetrahedra).
    Reconstruct(reconstruct::ReconstructArgs),
    /// Register SOURCE to TARGET: RMFD or FPFH + RANSAC, then ICP (paper §3.2).
    Register(register::RegisterArgs),
    /// Bring overlapping views into one frame (pairwise edges + pose graph).
    RegisterMulti(register_multi::RegisterMultiArgs),
    /// Serve the operator page for a report (and forward commands to rt-control).
    Operator(operator::OperatorArgs),
    /// Fuse live frames from iceoryx2 shared memory (validate, filter, world, voxel map).
    Serve(serve::ServeArgs),
    /// Plan a mission: environment model, coverage sweeps, stations, base paths (PLAN.yaml).
    Plan(plan::PlanArgs),
    /// Run the serve pipeline post hoc on a recorded frame log (MCAP).
    Replay(replay::ReplayArgs),
    /// LiDAR survey scans with their base poses from a recorded log, for `plan`.
    Survey(survey::SurveyArgs),
    /// Tie tracker stations into one world by the reference targets each measured (the bundle).
    TrackerBundle(tracker_bundle::TrackerBundleArgs),
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("MOBISCAN_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::CalibrateHandEye(args) => calibrate_hand_eye::run(&args),
        Command::Denoise(args) => denoise::run(&args),
        Command::Inspect(args) => inspect::run(&args),
        Command::Reconstruct(args) => reconstruct::run(&args),
        Command::Register(args) => register::run(&args),
        Command::RegisterMulti(args) => register_multi::run(&args),
        Command::Operator(args) => operator::run(&args),
        Command::Serve(args) => serve::run(&args),
        Command::Plan(args) => plan::run(&args),
        Command::Replay(args) => replay::run(&args),
        Command::Survey(args) => survey::run(&args),
        Command::TrackerBundle(args) => tracker_bundle::run(&args),
    };
    if let Err(error) = result {
        // One line: the chain of causes, outermost first.
        let chain: Vec<String> = error.chain().map(ToString::to_string).collect();
        eprintln!("error: {}", dedupe(&chain).join(": "));
        std::process::exit(1);
    }
}

/// Drops causes already spelled out by the message before them.
fn dedupe(chain: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for message in chain {
        if out
            .last()
            .is_none_or(|prev| !prev.contains(message.as_str()))
        {
            out.push(message.clone());
        }
    }
    out
}

/// A progress bar on stderr for long work (hidden for small jobs and when
/// `enabled` is false).
pub(crate) fn progress_bar(total: u64, enabled: bool, label: &str) -> ProgressBar {
    if !enabled || total < 200_000 {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    let style = ProgressStyle::with_template("{prefix} [{bar:40}] {pos}/{len} points ({eta})")
        .map(|s| s.progress_chars("=> "))
        .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_prefix(label.to_string());
    bar
}
