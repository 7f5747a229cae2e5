//! `rt-control listen`: a test subscriber on the frames service, reporting
//! what arrived (and, with `--never-read`, a subscriber that holds its queue
//! full, for the back-pressure tests).

use anyhow::{Context, Result, bail};
use mobiscan_rt_control::clock::{Clock, MonotonicClock};
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub(crate) struct ListenArgs {
    /// Stop after this many seconds.
    #[arg(long, default_value_t = 10.0)]
    pub(crate) seconds: f64,
    /// Stop after this many frames.
    #[arg(long)]
    pub(crate) frames: Option<u64>,
    /// Subscribe but never read (a stalled consumer).
    #[arg(long)]
    pub(crate) never_read: bool,
    /// Stop once frames came and then none for this many seconds.
    #[arg(long)]
    pub(crate) idle_exit: Option<f64>,
    /// Write one JSON line per frame here.
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Create this file once subscribed.
    #[arg(long)]
    pub(crate) ready: Option<PathBuf>,
    /// Print one JSON summary object on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn listen(args: &ListenArgs) -> Result<()> {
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
