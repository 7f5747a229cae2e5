//! The threads beside the cycle in one run: tracker and scanner receivers,
//! telemetry, the MCAP recorder and the iceoryx2 janitor; stopped and
//! summed up when the run ends.

use crate::run::RunArgs;
use anyhow::{Context, Result};
use mobiscan_rt_control::executive::TrackerSource;
use mobiscan_rt_control::recorder::{Recorder, RecorderTx};
use mobiscan_rt_control::sensors::frame_tags::FrameTags;
use mobiscan_rt_control::sensors::gate::ReceiveClock;
use mobiscan_rt_control::sensors::history::{ArmHistory, PoseHistory};
use mobiscan_rt_control::sensors::janitor::Janitor;
use mobiscan_rt_control::sensors::scanner::ScannerReceiver;
use mobiscan_rt_control::sensors::tracker::TrackerReceiver;
use mobiscan_rt_control::sensors::{SensorCounters, SensorSetup};
use mobiscan_rt_control::telemetry::Telemetry;
use mobiscan_shared::config::RobotConfig;
use serde_json::json;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// The receiver, telemetry and recorder threads of one run.
pub(crate) struct Streams {
    pub(crate) publish: bool,
    pub(crate) counters: Option<Arc<SensorCounters>>,
    /// The mission state the cycle tags scanner frames with.
    pub(crate) frame_tags: Arc<FrameTags>,
    /// Messages the recorder's full queue refused.
    pub(crate) record_dropped: Arc<AtomicU64>,
    pub(crate) telemetry: Option<Arc<Telemetry>>,
    /// The tracker's pose history as the cycle's input (base localisation).
    pub(crate) tracker: Option<TrackerSource>,
    /// The arm's per-cycle forward kinematics, written by the cycle and
    /// read by the scanner thread.
    pub(crate) arm_poses: Option<Arc<ArmHistory>>,
    pub(crate) recorder: Option<Recorder>,
    pub(crate) recorder_tx: Option<RecorderTx>,
    pub(crate) stop: Arc<std::sync::atomic::AtomicBool>,
    pub(crate) threads: Vec<std::thread::JoinHandle<()>>,
}

pub(crate) fn start_streams(
    cfg: &RobotConfig,
    args: &RunArgs,
    raise_receivers: bool,
    clock: &ReceiveClock,
) -> Result<Streams> {
    let counters = Arc::new(SensorCounters::new());
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut s = Streams {
        publish: args.sensors && cfg.pipeline.publish,
        counters: None,
        frame_tags: Arc::new(FrameTags::new()),
        record_dropped: Arc::default(),
        telemetry: None,
        tracker: None,
        arm_poses: None,
        recorder: None,
        recorder_tx: None,
        stop: stop.clone(),
        threads: Vec::new(),
    };
    if let Some(path) = &args.record {
        if cfg.recording.compress {
            tracing::warn!(
                "recording.compress: this build writes uncompressed chunks (no zstd); recording uncompressed"
            );
        }
        let opts = mobiscan_shared::record::LogWriterOptions {
            chunk_bytes: cfg.recording.chunk_bytes,
        };
        let pool = cfg.recording.queue.clamp(8, 256);
        let (rec, tx) = Recorder::start(
            path,
            &opts,
            cfg.recording.flush_ms,
            pool,
            cfg.recording.queue,
            s.record_dropped.clone(),
        )?;
        s.recorder = Some(rec);
        s.recorder_tx = Some(tx);
        s.counters = Some(counters.clone());
    }
    if !args.sensors && args.record.is_none() {
        return Ok(s);
    }
    let telemetry = Arc::new(Telemetry::new(cfg.pipeline.state_rate_hz, args.lockstep));
    s.threads.push(
        telemetry
            .clone()
            .spawn(s.publish, s.recorder_tx.clone(), stop.clone())?,
    );
    s.telemetry = Some(telemetry);
    if !args.sensors {
        return Ok(s);
    }
    s.counters = Some(counters.clone());
    let mut setup = SensorSetup::from_config(cfg);
    setup.publish = s.publish;
    if !raise_receivers {
        setup.receiver_priority = 0;
    }
    if let Some(b) = &args.tracker_bind {
        setup.tracker_bind = b.clone();
    }
    if let Some(b) = &args.scanner_bind {
        setup.scanner_bind = b.clone();
    }
    let tsock = std::net::UdpSocket::bind(&setup.tracker_bind)
        .with_context(|| format!("cannot bind tracker socket {}", setup.tracker_bind))?;
    let ssock = std::net::UdpSocket::bind(&setup.scanner_bind)
        .with_context(|| format!("cannot bind scanner socket {}", setup.scanner_bind))?;
    // Profiles are ~40 kB each: a deep receive buffer absorbs scheduling hiccups.
    set_rcvbuf(&ssock, 8 << 20);
    let history = Arc::new(PoseHistory::new(4096));
    s.tracker = Some(TrackerSource::new(
        history.clone(),
        &setup.world_from_tracker,
        &setup.marker_from_scanner,
    ));
    let tracker = TrackerReceiver::new(
        history.clone(),
        counters.clone(),
        setup.clock,
        setup.tracker_latency_ns,
        s.recorder_tx.clone(),
    );
    s.threads
        .push(tracker.spawn(tsock, stop.clone(), clock.clone(), setup.receiver_priority)?);
    let publishing = setup.publish;
    // Half a second of control cycles: a frame is decided within the
    // tracker wait (tens of ms) of its exposure.
    let arm_poses = Arc::new(ArmHistory::new(256));
    s.arm_poses = Some(arm_poses.clone());
    let scanner = ScannerReceiver::new(setup, history, counters.clone(), s.recorder_tx.clone())
        .with_arm_history(arm_poses)
        .with_frame_tags(s.frame_tags.clone());
    s.threads
        .push(scanner.spawn(ssock, stop.clone(), clock.clone())?);
    if publishing {
        // A kill -9ed subscriber's port is removed within a second.
        s.threads
            .push(Janitor::new(std::time::Duration::from_secs(1)).spawn(counters, stop)?);
    }
    Ok(s)
}

pub(crate) fn set_rcvbuf(sock: &std::net::UdpSocket, bytes: i32) {
    use std::os::fd::AsRawFd;
    // SAFETY: a valid socket fd and a pointer to an int of the stated size.
    let r = unsafe {
        libc::setsockopt(
            sock.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            (&bytes as *const i32).cast(),
            size_of::<i32>() as libc::socklen_t,
        )
    };
    if r != 0 {
        tracing::warn!("SO_RCVBUF {bytes}: {}", std::io::Error::last_os_error());
    }
}

impl Streams {
    /// Stops the threads, finishes the log; the sensor and recording reports.
    pub(crate) fn stop(mut self) -> Result<(serde_json::Value, serde_json::Value)> {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        self.recorder_tx = None;
        let mut sensors = self
            .counters
            .as_ref()
            .map_or(serde_json::Value::Null, |c| c.to_json());
        if let Some(m) = sensors.as_object_mut() {
            m.insert(
                "record_dropped".into(),
                self.record_dropped.load(Ordering::Relaxed).into(),
            );
        }
        let record = match self.recorder.take() {
            Some(r) => {
                let path = r.path().to_path_buf();
                let st = r
                    .finish()
                    .with_context(|| format!("recording {}", path.display()))?;
                json!({"path": path, "stats": st})
            }
            None => serde_json::Value::Null,
        };
        Ok((sensors, record))
    }
}
