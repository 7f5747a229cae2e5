//! `processing survey LOG.mcap --out SURVEY.yaml`: the LiDAR scans of a
//! recorded survey drive, each with its interpolated base pose, as the
//! planner's survey log (`survey.scans` in a mission).

use std::path::PathBuf;

use std::io::Write;

use anyhow::{Context, Result, bail};
use clap::Args;
use mobiscan_algorithms::survey::{SurveyOptions, survey_from_items};
use mobiscan_shared::record::read_log;

#[derive(Args, Debug)]
pub struct SurveyArgs {
    /// The frame log (MCAP) recorded during the survey drive.
    log: PathBuf,
    /// The survey log to write (YAML).
    #[arg(long)]
    out: PathBuf,
    /// Keep every n-th scan.
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// Print one JSON object with the counts.
    #[arg(long)]
    json: bool,
}

pub fn run(args: &SurveyArgs) -> Result<()> {
    let (items, stats) = read_log(&args.log).with_context(|| format!("{}", args.log.display()))?;
    let options = SurveyOptions {
        every: args.every.max(1),
        ..SurveyOptions::default()
    };
    let (log, report) = survey_from_items(&items, &options);
    if log.scans.is_empty() {
        bail!(
            "{}: no LiDAR scan with a known base pose ({} scans, {} robot states in the log)",
            args.log.display(),
            report.scans_in_log,
            report.robot_states
        );
    }
    let text = serde_saphyr::to_string(&log).context("cannot encode the survey log")?;
    mobiscan_algorithms::io::write_atomically(&args.out, |w| w.write_all(text.as_bytes()))
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "scans_in_log": report.scans_in_log,
                "scans_kept": report.scans_kept,
                "scans_without_pose": report.scans_without_pose,
                "robot_states": report.robot_states,
                "log_truncated_tail": stats.truncated_tail,
                "out": args.out,
            })
        );
    } else {
        eprintln!(
            "{}: {} of {} LiDAR scans with a base pose",
            args.out.display(),
            report.scans_kept,
            report.scans_in_log
        );
    }
    Ok(())
}
