//! `rt-control log-stats LOG.mcap`: what a (possibly crash-cut) frame log
//! holds and what of it is damaged.

use anyhow::Result;
use serde_json::json;
use std::path::Path;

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
