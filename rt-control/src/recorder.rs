//! The MCAP recorder thread (`rt-control run --record LOG.mcap`): fed by
//! a bounded queue from the receiver, logger and telemetry threads, never
//! by the control cycle directly, and never waited for. A full queue drops
//! the message and counts it (`record_dropped`).
//!
//! Frame points travel in buffers from a fixed pool ([`FrameBuf`], one
//! `MAX_POINTS` vector each, allocated at start-up and returned by the
//! recorder after writing), so the scanner thread does not allocate per
//! frame. The writer is `mobiscan_shared::record::LogWriter`: chunks of
//! `recording.chunk_bytes` with CRCs, the chunk in progress closed every
//! `recording.flush_ms`, so a `kill -9` loses at most that chunk.
//!
//! A write error (a full disk: `ENOSPC`, or `EFBIG` past a file-size
//! limit) ends the recording, never the mission: it is logged once, later
//! messages are discarded, and [`Recorder::finish`] still returns the
//! statistics, with `failed` set and `frames_durable` saying how many
//! frames reached the file in complete chunks before the failure (all of
//! them are in the log, which opens like one cut off by a crash).
//!
//! ```
//! use mobiscan_rt_control::recorder::{Recorder, RecMsg};
//! use mobiscan_shared::frame::MissionEvent;
//! use mobiscan_shared::record::{read_log, LogItem, LogWriterOptions};
//! use std::sync::Arc;
//! let dir = std::env::temp_dir().join(format!("mobiscan-recorder-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("r.mcap");
//! let dropped = Arc::default();
//! let (rec, tx) = Recorder::start(&path, &LogWriterOptions::default(), 100, 8, 64, dropped).unwrap();
//! let mut tx2 = tx.clone();
//! let mut buf = tx2.frame_buf().unwrap();
//! buf.header.frame_id = 4;
//! buf.header.point_count = 1;
//! buf.points.push(Default::default());
//! tx2.send(RecMsg::Frame(buf));
//! tx2.send(RecMsg::Event(MissionEvent { host_time_ns: 1, kind: 2, value: 0 }));
//! drop((tx, tx2));
//! let stats = rec.finish().unwrap();
//! assert_eq!(stats.frames, 1);
//! assert_eq!(stats.frames_durable, 1);
//! assert!(!stats.failed);
//! let (items, _) = read_log(&path).unwrap();
//! assert!(matches!(&items[0], LogItem::Frame(f) if f.header.frame_id == 4));
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use mobiscan_shared::frame::{
    FrameHeader, LidarScanMsg, MAX_POINTS, MissionEvent, RobotState, ScanPoint,
};
use mobiscan_shared::pose::Pose3;
use mobiscan_shared::record::{LogWriter, LogWriterOptions, WriteLogError};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::time::{Duration, Instant};

/// A pooled frame buffer.
#[derive(Debug)]
pub struct FrameBuf {
    /// The header as published.
    pub header: FrameHeader,
    /// The points (capacity [`MAX_POINTS`], never grown).
    pub points: Vec<ScanPoint>,
}

/// A message to the recorder.
#[derive(Debug)]
pub enum RecMsg {
    /// A scanner frame (buffer from the pool).
    Frame(Box<FrameBuf>),
    /// A tracker sample: host time, `tracker_from_marker`.
    Tracker(u64, Pose3),
    /// A mission event.
    Event(MissionEvent),
    /// A robot state.
    State(RobotState),
    /// A LiDAR scan.
    Lidar(Box<LidarScanMsg>),
}

/// The sending side (cloned per producer thread).
#[derive(Debug, Clone)]
pub struct RecorderTx {
    tx: SyncSender<RecMsg>,
    free_tx: SyncSender<Box<FrameBuf>>,
    free_rx: Arc<std::sync::Mutex<Receiver<Box<FrameBuf>>>>,
    dropped: Arc<AtomicU64>,
}

impl RecorderTx {
    /// A cleared frame buffer from the pool, `None` when all are queued
    /// (counted as a recording drop).
    pub fn frame_buf(&mut self) -> Option<Box<FrameBuf>> {
        // Only the scanner thread takes frame buffers: the lock is never contended.
        let b = self.free_rx.try_lock().ok().and_then(|r| r.try_recv().ok());
        match b {
            Some(mut b) => {
                b.points.clear();
                b.header = FrameHeader::default();
                Some(b)
            }
            None => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// Queues a message without waiting; a full queue drops and counts it.
    pub fn send(&mut self, m: RecMsg) {
        match self.tx.try_send(m) {
            Ok(()) => {}
            Err(TrySendError::Full(m) | TrySendError::Disconnected(m)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                if let RecMsg::Frame(b) = m {
                    let _ = self.free_tx.try_send(b);
                }
            }
        }
    }
}

/// What the recorder wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecordStats {
    /// Frames written.
    pub frames: u64,
    /// Messages written (all kinds).
    pub messages: u64,
    /// Chunk flushes.
    pub flushes: u64,
    /// Write errors (the first ends writing; later messages are discarded).
    pub write_errors: u64,
    /// Frames in chunks that reached the file (flushed or finished): the
    /// log holds at least these even when writing failed later.
    pub frames_durable: u64,
    /// Writing failed (disk full, I/O error): the log has no summary and
    /// ends at the last complete chunk.
    pub failed: bool,
}

/// The recorder thread.
#[derive(Debug)]
pub struct Recorder {
    handle: std::thread::JoinHandle<Result<RecordStats, WriteLogError>>,
    path: PathBuf,
}

/// Why the recorder could not start.
#[derive(Debug, thiserror::Error)]
pub enum RecorderStartError {
    /// The log could not be created.
    #[error(transparent)]
    Create(#[from] WriteLogError),
    /// The thread could not be spawned.
    #[error("cannot start the recorder thread: {0}")]
    Thread(std::io::Error),
}

impl Recorder {
    /// Creates the log and starts the thread: `queue` messages deep,
    /// `pool` frame buffers, the chunk in progress closed every `flush_ms`.
    ///
    /// # Errors
    /// [`RecorderStartError`].
    pub fn start(
        path: &Path,
        opts: &LogWriterOptions,
        flush_ms: u64,
        pool: usize,
        queue: usize,
        dropped: Arc<AtomicU64>,
    ) -> Result<(Self, RecorderTx), RecorderStartError> {
        let mut w = LogWriter::create(path, opts)?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<RecMsg>(queue.max(1));
        let (free_tx, free_rx) = std::sync::mpsc::sync_channel::<Box<FrameBuf>>(pool.max(1));
        for _ in 0..pool.max(1) {
            let _ = free_tx.try_send(Box::new(FrameBuf {
                header: FrameHeader::default(),
                points: Vec::with_capacity(MAX_POINTS),
            }));
        }
        let back = free_tx.clone();
        let flush = Duration::from_millis(flush_ms.max(1));
        let handle = std::thread::Builder::new()
            .name("rt-record".into())
            .spawn(move || {
                let mut st = RecordStats::default();
                let mut failed: Option<WriteLogError> = None;
                let mut last_flush = Instant::now();
                loop {
                    let m = match rx.recv_timeout(flush) {
                        Ok(m) => Some(m),
                        Err(RecvTimeoutError::Timeout) => None,
                        Err(RecvTimeoutError::Disconnected) => break,
                    };
                    if let Some(m) = m {
                        let r = if failed.is_some() {
                            Ok(())
                        } else {
                            match &m {
                                RecMsg::Frame(b) => {
                                    st.frames += 1;
                                    w.write_frame(&b.header, &b.points)
                                }
                                RecMsg::Tracker(t, p) => w.write_tracker_pose(*t, p),
                                RecMsg::Event(e) => w.write_event(e),
                                RecMsg::State(s) => w.write_robot_state(s),
                                RecMsg::Lidar(l) => w.write_lidar(l),
                            }
                        };
                        st.messages += 1;
                        if let Err(e) = r {
                            st.write_errors += 1;
                            tracing::error!("recording stopped: {e}");
                            failed = Some(e);
                        }
                        if let RecMsg::Frame(b) = m {
                            let _ = back.try_send(b);
                        }
                    }
                    if failed.is_none() && last_flush.elapsed() >= flush {
                        last_flush = Instant::now();
                        st.flushes += 1;
                        match w.flush() {
                            Ok(()) => st.frames_durable = st.frames,
                            Err(e) => {
                                st.write_errors += 1;
                                tracing::error!("recording stopped: {e}");
                                failed = Some(e);
                            }
                        }
                    }
                }
                // A failed recording was reported when it failed; the
                // mission's summary still needs what was written.
                if failed.is_some() {
                    st.failed = true;
                    return Ok(st);
                }
                w.finish().map(|()| {
                    st.frames_durable = st.frames;
                    st
                })
            })
            .map_err(RecorderStartError::Thread)?;
        Ok((
            Self {
                handle,
                path: path.to_path_buf(),
            },
            RecorderTx {
                tx,
                free_tx,
                free_rx: Arc::new(std::sync::Mutex::new(free_rx)),
                dropped,
            },
        ))
    }

    /// The log path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Waits for the thread (after every [`RecorderTx`] was dropped) and
    /// returns what it wrote. A write error during the run does not make
    /// this fail: it was logged then, and the statistics say `failed`.
    ///
    /// # Errors
    /// Writing the last chunk, the summary or the footer failed.
    pub fn finish(self) -> Result<RecordStats, WriteLogError> {
        match self.handle.join() {
            Ok(r) => r,
            Err(_) => Ok(RecordStats::default()),
        }
    }
}
