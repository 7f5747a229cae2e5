//! `rt-control log-stats LOG.mcap`: what a (possibly crash-cut) frame log
//! holds and what of it is damaged.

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

pub(crate) fn log_stats(path: &Path, json_out: bool) -> Result<()> {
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
