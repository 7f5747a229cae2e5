//! `processing replay LOG.mcap --out DIR`: the serve pipeline, post hoc,
//! from a recorded frame log. Damaged or truncated logs are read up to the
//! damage; what was lost is counted and explained in the summary.

use std::collections::HashSet;
use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use serde_json::json;

use mobiscan_processing::pipeline::output::read_frame_ids;
use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
use mobiscan_shared::config::{PipelineConfig, RobotConfig};
use mobiscan_shared::frame::event_kind;
use mobiscan_shared::record::{LogItem, LogReader};

use crate::serve::finish_and_write;
use mobiscan_processing::pipeline::seams::SeamOptions;

#[derive(Args, Debug)]
pub(crate) struct ReplayArgs {
    /// The frame log (MCAP).
    log: PathBuf,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Robot configuration for the pipeline.* section (default: built-in defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Fuse only the frame ids listed in this file (e.g. a serve run's
    /// fused_frames.txt, to reproduce exactly what it fused). The list is
    /// the live run's decisions: the pose and map checks are off, since
    /// judged without the frames the list leaves out (their time gaps split
    /// sweeps differently, their poses are no evidence) they could decide
    /// otherwise.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// Stop at the first MISSION_COMPLETE event.
    #[arg(long)]
    stop_on_complete: bool,
    /// Skip the global SOR before writing.
    #[arg(long)]
    no_sor: bool,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: &ReplayArgs) -> Result<()> {
    let pipeline_config = match &args.config {
        Some(path) => RobotConfig::load(path)?.pipeline,
        None => PipelineConfig::default(),
    };
    let only: Option<HashSet<u64>> = match &args.frames {
        Some(path) => Some(read_frame_ids(path)?.into_iter().collect()),
        None => None,
    };
    let mut reader = LogReader::open(&args.log)?;
    let mut params = PipelineParams {
        latency: false,
        ..PipelineParams::from_config(&pipeline_config)
    };
    if only.is_some() {
        params.map_check.enabled = false;
        params.pose_check.enabled = false;
    }
    let pipeline = Pipeline::try_start(&params)?;
    let (mut frames_in_log, mut skipped, mut events, mut completes) = (0u64, 0u64, 0u64, 0u64);
    while let Some(item) = reader.next_item() {
        match item {
            LogItem::Frame(f) => {
                frames_in_log += 1;
                if only
                    .as_ref()
                    .is_some_and(|ids| !ids.contains(&f.header.frame_id))
                {
                    skipped += 1;
                    continue;
                }
                pipeline.submit(OwnedFrame {
                    header: f.header,
                    points: f.points,
                })?;
            }
            LogItem::Event(e) => {
                events += 1;
                if e.kind == event_kind::MISSION_COMPLETE {
                    completes += 1;
                    if args.stop_on_complete {
                        break;
                    }
                }
            }
            LogItem::TrackerPose(..) | LogItem::Lidar(_) | LogItem::RobotState(_) => {}
        }
    }
    let st = reader.stats().clone();
    if frames_in_log == 0 && (st.truncated_tail || st.chunks_bad > 0 || !st.problems.is_empty()) {
        let why = st
            .problems
            .first()
            .cloned()
            .unwrap_or_else(|| "no usable data".into());
        bail!("{}: no frame could be read: {why}", args.log.display());
    }
    if st.truncated_tail || st.chunks_bad > 0 || st.frames_incomplete > 0 || st.messages_bad > 0 {
        eprintln!(
            "warning: {}: damaged log: {} bad chunk(s), {} incomplete frame(s), {} bad message(s){}{}",
            args.log.display(),
            st.chunks_bad,
            st.frames_incomplete,
            st.messages_bad,
            if st.truncated_tail {
                format!(", truncated ({} bytes at the end unusable)", st.bytes_lost)
            } else {
                String::new()
            },
            st.problems
                .first()
                .map(|p| format!("; first: {p}"))
                .unwrap_or_default()
        );
    }
    let extra = json!({
        "source": "mcap",
        "log": {
            "path": args.log,
            "frames": frames_in_log,
            "frames_skipped_by_list": skipped,
            "events": events,
            "mission_complete": completes,
            "chunks_ok": st.chunks_ok,
            "chunks_bad": st.chunks_bad,
            "truncated_tail": st.truncated_tail,
            "bytes_lost": st.bytes_lost,
            "has_footer": st.has_footer,
            "frames_incomplete": st.frames_incomplete,
            "messages_bad": st.messages_bad,
            "messages_unknown": st.messages_unknown,
            "problems": st.problems,
        },
    });
    let seams = SeamOptions {
        enabled: pipeline_config.close_seams,
        ..SeamOptions::default()
    };
    finish_and_write(pipeline, &args.out, !args.no_sor, args.json, &seams, &extra)?;
    Ok(())
}
