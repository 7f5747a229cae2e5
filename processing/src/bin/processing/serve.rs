//! `processing serve --config robot.yaml`: frames from iceoryx2 shared
//! memory through the pipeline; on MISSION_COMPLETE or SIGINT/SIGTERM, the
//! global SOR and the fused cloud in `--out DIR`. With `--operator ADDR`
//! the operator page and with `--foxglove ADDR` the Foxglove stream show
//! the mission live ([`crate::operator::LiveView`]).
//!
//! Under systemd (`Type=notify`): `READY=1` once subscribed and listening,
//! a `STATUS=` line with the counters with every progress log, `STOPPING=1`
//! on the way out, and `WATCHDOG=1` only while the receive loop turns (a
//! loop stuck in a full pipeline stops the pings and systemd restarts us).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use serde_json::{Value, json};

use mobiscan_processing::pipeline::ipc::{FrameReceiver, ServiceNames};
use mobiscan_processing::pipeline::output::{OutputOptions, write_outputs_with};
use mobiscan_processing::pipeline::seams::{SeamOptions, close_seams};
use mobiscan_processing::pipeline::{FrameData, Fusion, Pipeline, PipelineParams};
use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::frame::event_kind;
use mobiscan_shared::systemd::{Notifier, Watchdog};

use crate::operator::{LiveArgs, LiveView};

#[derive(Args, Debug)]
pub(crate) struct ServeArgs {
    /// Robot configuration (pipeline.* section).
    #[arg(long)]
    config: PathBuf,
    /// Output directory (default: pipeline.out_dir).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Exit after the first MISSION_COMPLETE (scripted use).
    #[arg(long)]
    exit_on_complete: bool,
    /// Skip the global SOR before writing.
    #[arg(long)]
    no_sor: bool,
    /// Prefix for the iceoryx2 service names (default: $MOBISCAN_IPC_PREFIX, as rt-control).
    #[arg(long, default_value = "")]
    service_prefix: String,
    /// Seconds between progress logs (tracing, target `pipeline`).
    #[arg(long, default_value_t = 1.0)]
    log_interval: f64,
    /// Stop after this many seconds (as if SIGTERM arrived).
    #[arg(long)]
    max_seconds: Option<f64>,
    #[command(flatten)]
    live: LiveArgs,
}

/// Finishes a pipeline, writes the outputs and reports (shared with replay).
pub(crate) fn finish_and_write<F: FrameData>(
    pipeline: Pipeline<F>,
    out: &Path,
    sor: bool,
    json_out: bool,
    seams: &SeamOptions,
    extra: &Value,
) -> Result<Fusion> {
    let mut fusion = pipeline.finish().context("pipeline")?;
    // Registration closes the seams between stations before anything is
    // written (`pipeline::seams`).
    let seams = close_seams(&mut fusion, seams);
    let mut extra = extra.clone();
    if let Some(o) = extra.as_object_mut() {
        o.insert("seams".into(), seams);
    }
    let extra = &extra;
    let written = write_outputs_with(
        out,
        &fusion,
        &OutputOptions {
            sor,
            stations: true,
        },
        extra,
    )?;
    let mut summary = fusion.summary();
    if let Some(o) = summary.as_object_mut() {
        o.insert("output".into(), written.json());
        o.insert(
            "peak_rss_mib".into(),
            json!(mobiscan_processing::memory::peak_rss_mib()),
        );
        if let Some(extra) = extra.as_object() {
            for (k, v) in extra {
                o.insert(k.clone(), v.clone());
            }
        }
    }
    if json_out {
        println!("{summary}");
    } else {
        let s = &summary;
        eprintln!(
            "{}: fused {} of {} frames ({} rejected), {} points into {} voxels, {} after SOR; latency p50 {} ms, p99 {} ms",
            out.join("fused.ply").display(),
            s["frames"]["fused"],
            s["frames"]["received"],
            s["frames"]["rejected"],
            s["points"]["fused"],
            written.voxels,
            written.fused_points,
            s["latency_ms"]["p50"],
            s["latency_ms"]["p99"],
        );
    }
    Ok(fusion)
}

/// The systemd status line: frames received, fused, dropped, queued.
fn status_line<F: FrameData>(
    pipeline: &Pipeline<F>,
    missions: u64,
    preview_skipped: u64,
) -> String {
    let s = pipeline.stats();
    let ld = |a: &AtomicU64| a.load(Ordering::Relaxed);
    format!(
        "frames {} received, {} fused, {} rejected, {} missing; {} queued; {} missions written; {} not previewed",
        ld(&s.frames_in),
        ld(&s.frames_fused),
        s.rejected_total(),
        ld(&s.missing_ids),
        pipeline.frames_queued(),
        missions,
        preview_skipped,
    )
}

/// Makes glibc's allocator return what a finished mission freed.
///
/// serve lives for many missions and starts a pipeline (threads, point
/// buffers of 128 KiB, voxel maps) for each. glibc raises its mmap
/// threshold each time such a block is freed, after which blocks of that
/// size come from the per-thread arenas, where a fresh set of threads per
/// mission leaves them fragmented: RSS grew by 0.9–1.7 MB per mission
/// (`tests/soak.rs`). A fixed threshold keeps large blocks in their own
/// mappings, returned on free, and two arenas per core bound the rest.
fn settle_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let cores = std::thread::available_parallelism().map_or(2, std::num::NonZeroUsize::get);
        let arenas = i32::try_from(2 * cores).unwrap_or(i32::MAX);
        // SAFETY: mallopt only sets allocator parameters; called before
        // the pipeline threads start.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 128 * 1024);
            libc::mallopt(libc::M_ARENA_MAX, arenas);
        }
    }
}

pub(crate) fn run(args: &ServeArgs) -> Result<()> {
    settle_allocator();
    let config = RobotConfig::load(&args.config)?;
    let params = PipelineParams::from_config(&config.pipeline);
    let seams = SeamOptions {
        enabled: config.pipeline.close_seams,
        ..SeamOptions::default()
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(&config.pipeline.out_dir));
    mobiscan_shared::signals::install_termination_handlers();
    let names = ServiceNames::with_prefix(&args.service_prefix);
    let receiver = FrameReceiver::try_open(&names)?;
    let (cleaned, cleanup_failed) = receiver.cleanup();
    if cleaned > 0 || cleanup_failed > 0 {
        tracing::info!(
            target: "pipeline",
            "removed stale iceoryx2 resources of {cleaned} dead node(s) ({cleanup_failed} failed)"
        );
    }
    let live = LiveView::start(&args.live, &out, config.lidar.base_from_lidar)?;
    let notifier = Notifier::from_env();
    // One turn of the receive loop is progress: the loop waits for nothing
    // but a full pipeline, so a stuck stage stops the count.
    let progress = Arc::new(AtomicU64::new(0));
    let _watchdog =
        Watchdog::spawn(notifier, Arc::clone(&progress)).context("systemd watchdog thread")?;
    let started = Instant::now();
    // The live view shows what the pipeline hands its tap: the transform
    // stage's world points (see `operator::live`).
    let start_pipeline = || Pipeline::try_start_tapped(&params, Some(live.feed().tap()));
    let mut pipeline = start_pipeline()?;
    live.feed()
        .set_pipeline(Arc::clone(pipeline.stats()), pipeline.capacities());
    let ready = format!(
        "subscribed to {}{}{}",
        names.frames,
        if live.describe().is_empty() { "" } else { "; " },
        live.describe()
    );
    if let Err(e) = notifier.ready(&ready) {
        tracing::warn!(target: "pipeline", "systemd READY: {e}");
    }
    let mut last_log = Instant::now();
    let mut missions = 0u64;
    let mut events_seen = 0u64;
    let log_every = Duration::from_secs_f64(args.log_interval.max(0.05));
    let deadline = args.max_seconds.map(Duration::from_secs_f64);
    loop {
        progress.fetch_add(1, Ordering::Relaxed);
        let mut busy = false;
        let mut complete = false;
        while let Some(event) = receiver.receive_event()? {
            events_seen += 1;
            busy = true;
            tracing::debug!(target: "pipeline", "event kind {} value {}", event.kind, event.value);
            if event.kind == event_kind::MISSION_COMPLETE {
                complete = true;
            }
        }
        // Frames of the mission that completed may still sit in the queue:
        // take everything waiting before closing the mission.
        while let Some(frame) = receiver.receive_frame()? {
            busy = true;
            pipeline.submit(frame)?;
        }
        let stop = mobiscan_shared::signals::termination_requested()
            || deadline.is_some_and(|d| started.elapsed() >= d);
        if complete || stop {
            missions += u64::from(complete);
            let extra = json!({
                "source": "iceoryx2",
                "services": {"frames": names.frames, "events": names.events},
                "stale_nodes_cleaned": cleaned,
                "mission_complete": complete,
                "events": events_seen,
                "seconds": started.elapsed().as_secs_f64(),
            });
            let done = std::mem::replace(&mut pipeline, start_pipeline()?);
            if stop || args.exit_on_complete {
                let _ = notifier.stopping();
            }
            finish_and_write(done, &out, !args.no_sor, args.json, &seams, &extra)?;
            if stop || args.exit_on_complete {
                return Ok(());
            }
            live.feed()
                .set_pipeline(Arc::clone(pipeline.stats()), pipeline.capacities());
            tracing::info!(target: "pipeline", "mission {missions} written to {}; serving the next", out.display());
            continue;
        }
        if last_log.elapsed() >= log_every {
            last_log = Instant::now();
            tracing::info!(target: "pipeline", "{}", pipeline.stats().json(pipeline.capacities()));
            let _ = notifier.status(&status_line(&pipeline, missions, live.feed().skipped()));
        }
        if !busy {
            // Nothing waiting: sleep until rt-control signals a frame; the
            // bound keeps events and the stop flag checked every 10 ms.
            receiver.wait_for_frames(Duration::from_millis(10))?;
        }
    }
}
