//! Removing what dead iceoryx2 peers left behind, on a thread of its own.
//!
//! A subscriber killed with `-9` keeps its port and queue in the frames
//! service until some process removes them, and until then the publisher
//! counts it as connected. Finding dead nodes means listing the iceoryx2
//! node directory, which allocates for every entry (thousands of
//! allocations a second on a machine with many stale entries): that work
//! does not belong on the scanner thread, whose hot path allocates only
//! what iceoryx2's loan itself needs. The janitor owns a node of its own,
//! looks once a `period`, and counts what it removed in
//! [`SensorCounters::stale_nodes_cleaned`].
//!
//! ```no_run
//! use mobiscan_rt_control::sensors::SensorCounters;
//! use mobiscan_rt_control::sensors::janitor::Janitor;
//! use std::sync::Arc;
//! use std::sync::atomic::AtomicBool;
//! use std::time::Duration;
//! let counters = Arc::new(SensorCounters::new());
//! let stop = Arc::new(AtomicBool::new(false));
//! let thread = Janitor::new(Duration::from_secs(1)).spawn(counters, stop)?;
//! # drop(thread);
//! # Ok::<(), mobiscan_rt_control::sensors::janitor::JanitorStartError>(())
//! ```

use super::SensorCounters;
use mobiscan_shared::ipc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Why the janitor could not start.
#[derive(Debug, thiserror::Error)]
pub enum JanitorStartError {
    /// Its iceoryx2 node could not be created.
    #[error("janitor node: {0}")]
    Node(#[from] ipc::IpcOpenError),
    /// The thread could not be spawned.
    #[error("cannot start the janitor thread: {0}")]
    Thread(std::io::Error),
}

/// The dead-node cleaner; see the module documentation.
#[derive(Debug, Clone, Copy)]
pub struct Janitor {
    period: Duration,
}

impl Janitor {
    /// A janitor that looks once every `period` (at least 10 ms).
    pub fn new(period: Duration) -> Self {
        Self {
            period: period.max(Duration::from_millis(10)),
        }
    }

    /// Starts the thread; it runs until `stop` is set (within 50 ms).
    ///
    /// # Errors
    /// [`JanitorStartError`].
    pub fn spawn(
        self,
        counters: Arc<SensorCounters>,
        stop: Arc<AtomicBool>,
    ) -> Result<JoinHandle<()>, JanitorStartError> {
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let thread = std::thread::Builder::new()
            .name("rt-ipc-janitor".into())
            .spawn(move || {
                // The node cleans once on creation; that count is kept too.
                let node =
                    match ipc::open_node::<iceoryx2::service::ipc::Service>("rt-control-janitor") {
                        Ok((node, first)) => {
                            counters
                                .stale_nodes_cleaned
                                .fetch_add(first.cleanups, Ordering::Relaxed);
                            let _ = ready_tx.send(Ok(()));
                            node
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                            return;
                        }
                    };
                let mut last = Instant::now();
                while !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(self.period.min(Duration::from_millis(50)));
                    if last.elapsed() < self.period {
                        continue;
                    }
                    last = Instant::now();
                    let cleaned = node.try_cleanup_dead_nodes().cleanups;
                    counters
                        .stale_nodes_cleaned
                        .fetch_add(cleaned, Ordering::Relaxed);
                }
            })
            .map_err(JanitorStartError::Thread)?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(thread),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(JanitorStartError::Node(e))
            }
            Err(_) => {
                let _ = thread.join();
                Err(JanitorStartError::Thread(std::io::Error::other(
                    "the janitor thread ended before its node was up",
                )))
            }
        }
    }
}
