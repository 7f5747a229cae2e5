//! The iceoryx2 hand-off into the pipeline: a publisher in the test, the
//! receive stage in process; then `processing serve` as a real process fed
//! by the test's publisher while the same frames are recorded to MCAP, and
//! `processing replay` of that log reproducing serve's fused cloud bit for bit.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use common::processing;

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use mobiscan_processing::pipeline::ipc::{
    FrameReceiver, ServiceNames, open_events_service, open_frames_service,
};
use mobiscan_processing::pipeline::output::read_frame_ids;
use mobiscan_processing::pipeline::{OwnedFrame, Pipeline, PipelineParams};
use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::frame::{
    FrameHeader, MAX_POINTS, MissionEvent, ScanPoint, event_kind, flags, point_flags,
};
use mobiscan_shared::pose::Pose3;
use mobiscan_shared::record::{LogWriter, LogWriterOptions};

/// A profile of a plane 0.3 m in front of the scanner, with one dust
/// point and a few weak returns; the scanner moves along world y.
fn frame(id: u64, frame_flags: u32) -> OwnedFrame {
    let n = 2000;
    let points: Vec<ScanPoint> = (0..n)
        .map(|i| {
            let x = (i as f32 - n as f32 / 2.0) * 1e-4;
            let dust = i == (id as usize * 37) % n;
            ScanPoint {
                point_in_scanner: [x, 0.0, if dust { 0.27 } else { 0.3 + 0.01 * x * x }],
                intensity: 1000 + (i % 50) as u16,
                flags: if i % 401 == 0 { point_flags::WEAK } else { 0 },
            }
        })
        .collect();
    OwnedFrame {
        header: FrameHeader {
            frame_id: id,
            scanner_seq: id as u32,
            flags: frame_flags,
            host_time_ns: 1_000_000 + id * 3_333_333,
            point_count: n as u32,
            pose_quality: 0.9,
            world_from_scanner: Pose3::from_xyz_rpy([
                2.0,
                -1.0 + id as f64 * 7e-4,
                0.8,
                0.05,
                0.0,
                0.3,
            ]),
            step: (id / 40) as u32,
            ..FrameHeader::default()
        },
        points,
    }
}

/// The test's frame sequence: flagged poses, a duplicate, a swapped pair.
fn sequence() -> Vec<OwnedFrame> {
    let mut ids: Vec<u64> = (0..120).collect();
    ids.swap(50, 51);
    ids.insert(70, 69); // duplicate
    ids.iter()
        .map(|&id| {
            let f = match id % 17 {
                5 => flags::POSE_LOST,
                9 => flags::EXTRAPOLATED,
                _ => flags::INTERPOLATED,
            };
            frame(id, f)
        })
        .collect()
}

fn flagged(id: u64) -> bool {
    matches!(id % 17, 5 | 9)
}

fn publish(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, [ScanPoint], FrameHeader>,
    f: &OwnedFrame,
) {
    let mut sample = publisher.loan_slice_uninit(f.points.len()).unwrap();
    *sample.user_header_mut() = f.header;
    let sample = sample.write_from_slice(&f.points);
    sample.send().unwrap();
}

#[test]
fn receive_stage_reads_shared_memory_and_fuses_like_owned_frames() {
    let names = ServiceNames::with_prefix(&format!("test-{}-inproc", std::process::id()));
    // The publisher uses the plain `ipc` flavour, as rt-control may.
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let service = open_frames_service(&node, &names.frames).unwrap();
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(MAX_POINTS)
        .create()
        .unwrap();
    let receiver = FrameReceiver::try_open(&names).unwrap();
    let frames = sequence();
    let live = Pipeline::try_start(&PipelineParams::default()).unwrap();
    let mut received = 0;
    for chunk in frames.chunks(16) {
        // 16 at a time: well inside the subscriber's queue of 64.
        for f in chunk {
            publish(&publisher, f);
        }
        let deadline = Instant::now() + Duration::from_secs(30);
        let mut got = 0;
        while got < chunk.len() {
            match receiver.receive_frame().unwrap() {
                Some(sample) => {
                    // In place: the slice in shared memory is the one sent.
                    let sent = &chunk[got];
                    assert_eq!(*sample.user_header(), sent.header);
                    assert_eq!(&*sample, sent.points.as_slice());
                    live.submit(sample).unwrap();
                    got += 1;
                }
                None => {
                    assert!(Instant::now() < deadline, "frames did not arrive");
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
        received += got;
    }
    assert_eq!(received, frames.len());
    let live = live.finish().unwrap();
    let owned = Pipeline::try_start(&PipelineParams::default()).unwrap();
    for f in frames {
        owned.submit(f).unwrap();
    }
    let owned = owned.finish().unwrap();
    assert_eq!(live.fused_ids, owned.fused_ids);
    assert!(live.fused_ids.iter().all(|&id| !flagged(id)));
    assert_eq!(
        live.fused_ids.len(),
        (0..120).filter(|&id| !flagged(id)).count()
    );
    assert_eq!(live.map.centroids(), owned.map.centroids());
    let s = live.summary();
    assert_eq!(s["frames"]["rejected_by_reason"]["duplicate"], 1);
    assert_eq!(s["frames"]["out_of_order"], 1);
    assert!(s["points"]["dropped_weak"].as_u64().unwrap() > 0);
    assert!(s["points"]["dropped_isolated"].as_u64().unwrap() > 0);
}

fn wait_exit(child: &mut std::process::Child, limit: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("process did not exit in {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn write_config(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("robot.yaml");
    std::fs::write(&path, RobotConfig::EXAMPLE_YAML).unwrap();
    path
}

#[test]
fn serve_live_and_replay_of_the_recording_fuse_the_same_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path());
    let prefix = format!("test-{}-serve", std::process::id());
    let names = ServiceNames::with_prefix(&prefix);
    let live_dir = dir.path().join("live");
    let mut serve = processing()
        .args(["serve", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&live_dir)
        .args(["--service-prefix", &prefix, "--exit-on-complete", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let frames_service = open_frames_service(&node, &names.frames).unwrap();
    let events_service = open_events_service(&node, &names.events).unwrap();
    let publisher = frames_service
        .publisher_builder()
        .initial_max_slice_len(MAX_POINTS)
        .create()
        .unwrap();
    let events = events_service.publisher_builder().create().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while frames_service.dynamic_config().number_of_subscribers() == 0
        || events_service.dynamic_config().number_of_subscribers() == 0
    {
        assert!(Instant::now() < deadline, "serve never subscribed");
        assert!(serve.try_wait().unwrap().is_none(), "serve exited early");
        std::thread::sleep(Duration::from_millis(20));
    }
    let log = dir.path().join("run.mcap");
    let mut writer = LogWriter::create(
        &log,
        &LogWriterOptions {
            chunk_bytes: 256 << 10,
        },
    )
    .unwrap();
    for f in sequence() {
        publish(&publisher, &f);
        writer.write_frame(&f.header, &f.points).unwrap();
        // ~300 Hz, like the scanner.
        std::thread::sleep(Duration::from_micros(3300));
    }
    let complete = MissionEvent {
        host_time_ns: 1,
        kind: event_kind::MISSION_COMPLETE,
        value: 0,
    };
    events.send_copy(complete).unwrap();
    writer.write_event(&complete).unwrap();
    writer.finish().unwrap();
    let status = wait_exit(&mut serve, Duration::from_secs(120));
    let out = serve.wait_with_output().unwrap();
    assert!(status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("serve --json prints one object");
    let fused = read_frame_ids(&live_dir.join("fused_frames.txt")).unwrap();
    assert!(!fused.is_empty());
    assert!(
        fused.iter().all(|&id| !flagged(id)),
        "a flagged frame was fused"
    );
    assert_eq!(
        summary["frames"]["fused"].as_u64().unwrap(),
        fused.len() as u64
    );
    assert_eq!(summary["mission_complete"], true);

    let replay_dir = dir.path().join("replay");
    let rs: serde_json::Value = common::json(
        processing()
            .arg("replay")
            .arg(&log)
            .arg("--out")
            .arg(&replay_dir)
            .arg("--frames")
            .arg(live_dir.join("fused_frames.txt"))
            .arg("--json"),
    );
    assert_eq!(rs["frames"]["fused"].as_u64().unwrap(), fused.len() as u64);
    let a = std::fs::read(live_dir.join("fused.ply")).unwrap();
    let b = std::fs::read(replay_dir.join("fused.ply")).unwrap();
    assert!(a.len() > 1000);
    assert!(a == b, "live and replayed fused clouds differ");
    for step in 0..3 {
        let name = format!("station_{step:03}.ply");
        assert_eq!(
            std::fs::read(live_dir.join(&name)).unwrap(),
            std::fs::read(replay_dir.join(&name)).unwrap(),
            "{name}"
        );
    }
}

#[test]
fn serve_killed_with_sigkill_restarts_cleans_up_and_reconnects() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path());
    let prefix = format!("test-{}-kill", std::process::id());
    let names = ServiceNames::with_prefix(&prefix);
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let frames_service = open_frames_service(&node, &names.frames).unwrap();
    let events_service = open_events_service(&node, &names.events).unwrap();
    let publisher = frames_service
        .publisher_builder()
        .initial_max_slice_len(MAX_POINTS)
        .create()
        .unwrap();
    let events = events_service.publisher_builder().create().unwrap();
    let start_serve = |out: &Path| {
        processing()
            .args(["serve", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(out)
            .args(["--service-prefix", &prefix, "--exit-on-complete", "--json"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let wait_subscribed = |want: usize| {
        let deadline = Instant::now() + Duration::from_secs(60);
        while frames_service.dynamic_config().number_of_subscribers() != want {
            assert!(
                Instant::now() < deadline,
                "subscriber count never became {want}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    let mut first = start_serve(&dir.path().join("first"));
    wait_subscribed(1);
    let frames = sequence();
    for f in &frames[..40] {
        publish(&publisher, f);
        std::thread::sleep(Duration::from_millis(3));
    }
    first.kill().unwrap(); // SIGKILL: no chance to unregister
    first.wait().unwrap();
    // The publisher keeps sending into the dead subscriber's queue: it must
    // neither block nor fail.
    for f in &frames[40..60] {
        publish(&publisher, f);
    }
    let mut second = start_serve(&dir.path().join("second"));
    // Wait for the restarted serve to subscribe (the dead one's port may
    // still be counted until a cleanup removes it).
    wait_subscribed(1);
    std::thread::sleep(Duration::from_millis(500));
    for f in &frames[60..] {
        publish(&publisher, f);
        std::thread::sleep(Duration::from_millis(3));
    }
    events
        .send_copy(MissionEvent {
            host_time_ns: 1,
            kind: event_kind::MISSION_COMPLETE,
            value: 0,
        })
        .unwrap();
    let status = wait_exit(&mut second, Duration::from_secs(120));
    let out = second.wait_with_output().unwrap();
    assert!(status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["mission_complete"], true, "{summary}");
    let fused = read_frame_ids(&dir.path().join("second/fused_frames.txt")).unwrap();
    // Frames sent after the restart arrive (the first few may go out
    // before the new subscriber is connected: history is 0 by contract);
    // nothing from before the kill is fused by the new process.
    let expected: Vec<u64> = frames[60..]
        .iter()
        .map(|f| f.header.frame_id)
        .filter(|&id| !flagged(id))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    assert!(fused.iter().all(|id| expected.contains(id)), "{fused:?}");
    assert!(
        fused.len() + 10 >= expected.len(),
        "{} of {}",
        fused.len(),
        expected.len()
    );
    assert_eq!(fused.last(), expected.last());
}
