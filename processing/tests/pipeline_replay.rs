//! `processing replay` on damaged logs: a log cut off mid-chunk (as by
//! `kill -9` of the recorder) replays every complete chunk and says what was
//! lost; garbage and missing files fail with one line; nothing panics.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::Path;
use std::process::Command;

use common::processing;

use mobiscan_shared::frame::{FrameHeader, MissionEvent, ScanPoint, event_kind, flags};
use mobiscan_shared::pose::Pose3;
use mobiscan_shared::record::{LogWriter, LogWriterOptions};

fn write_log(path: &Path, frames: u64) {
    let mut w = LogWriter::create(
        path,
        &LogWriterOptions {
            chunk_bytes: 64 << 10,
        },
    )
    .unwrap();
    for id in 0..frames {
        let points: Vec<ScanPoint> = (0..1000)
            .map(|i| ScanPoint {
                point_in_scanner: [(i as f32 - 500.0) * 2e-4, 0.0, 0.3],
                intensity: 900,
                flags: 0,
            })
            .collect();
        let header = FrameHeader {
            frame_id: id,
            flags: flags::INTERPOLATED,
            host_time_ns: 1_000_000 * (id + 1),
            point_count: points.len() as u32,
            pose_quality: 1.0,
            world_from_scanner: Pose3::from_xyz_rpy([1.0, id as f64 * 1e-3, 0.5, 0.0, 0.0, 0.0]),
            step: 0,
            ..FrameHeader::default()
        };
        w.write_frame(&header, &points).unwrap();
    }
    w.write_event(&MissionEvent {
        host_time_ns: 1,
        kind: event_kind::MISSION_COMPLETE,
        value: 0,
    })
    .unwrap();
    w.finish().unwrap();
}

/// `processing replay LOG --out OUT --json`, to be run.
fn replay(log: &Path, out: &Path) -> Command {
    let mut command = processing();
    command
        .arg("replay")
        .arg(log)
        .arg("--out")
        .arg(out)
        .arg("--json");
    command
}

#[test]
fn truncated_log_replays_the_complete_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("full.mcap");
    write_log(&log, 200);
    let f = common::json(&mut replay(&log, &dir.path().join("full")));
    assert_eq!(f["frames"]["fused"], 200);
    assert_eq!(f["log"]["truncated_tail"], false);
    assert_eq!(f["log"]["mission_complete"], 1);
    // Seam closing is part of the end of every run, and says what it did.
    assert_eq!(f["seams"]["closed"], false);
    assert!(
        f["seams"]["reason"]
            .as_str()
            .unwrap()
            .contains("pipeline.close_seams"),
        "{}",
        f["seams"]
    );

    let bytes = std::fs::read(&log).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let part = common::succeeds(&mut replay(&cut, &dir.path().join("cut")));
    let p: serde_json::Value = serde_json::from_slice(&part.stdout).unwrap();
    assert_eq!(p["log"]["truncated_tail"], true);
    assert!(p["log"]["bytes_lost"].as_u64().unwrap() > 0);
    let fused = p["frames"]["fused"].as_u64().unwrap();
    // 3/5 of the file: roughly 3/5 of the frames, at most one chunk short.
    assert!(fused > 80 && fused < 200, "{fused}");
    let err = String::from_utf8_lossy(&part.stderr);
    assert!(
        err.contains("cut.mcap") && err.contains("truncated"),
        "{err}"
    );
    // The surviving frames are the first ones, fused exactly as in the
    // full replay's first frames would be.
    let ids = std::fs::read_to_string(dir.path().join("cut/fused_frames.txt")).unwrap();
    let ids: Vec<u64> = ids.lines().map(|l| l.parse().unwrap()).collect();
    assert_eq!(ids, (0..fused).collect::<Vec<_>>());
}

#[test]
fn garbage_and_missing_logs_fail_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"this is not an mcap file at all, just some text\n").unwrap();
    for path in [junk, dir.path().join("missing.mcap")] {
        let out = replay(&path, &dir.path().join("o")).output().unwrap();
        assert_eq!(
            out.status.code(),
            Some(1),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(
            err.contains(&*path.file_name().unwrap().to_string_lossy()),
            "{err}"
        );
    }
}
