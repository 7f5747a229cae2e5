//! The tracker receiver: MST1 datagrams → duplicate / order check → device
//! clock mapped to host time → [`PoseHistory`]. [`TrackerReceiver::handle`]
//! is the whole per-datagram logic (no socket, injected receive time);
//! [`TrackerReceiver::spawn`] runs it on a thread over a real UDP socket.
//!
//! ```
//! use mobiscan_rt_control::sensors::tracker::TrackerReceiver;
//! use mobiscan_rt_control::sensors::history::PoseHistory;
//! use mobiscan_rt_control::sensors::SensorCounters;
//! use mobiscan_shared::sensors::{TrackerPacket, TRACKER_LEN};
//! use mobiscan_shared::timesync::ClockMapConfig;
//! use mobiscan_shared::pose::Pose3;
//! use std::sync::Arc;
//! let h = Arc::new(PoseHistory::new(64));
//! let c = Arc::new(SensorCounters::new());
//! let mut rx = TrackerReceiver::new(h.clone(), c.clone(), ClockMapConfig::default(), 2_000_000, None);
//! let mut b = [0u8; TRACKER_LEN];
//! TrackerPacket { seq: 1, device_time_ns: 5_000, visible: true, quality: 1.0, tracker_from_marker: Pose3::IDENTITY }.encode(&mut b);
//! rx.handle(&b, 1_002_005_000);
//! rx.handle(&b, 1_002_006_000); // duplicate
//! rx.handle(&b[..40], 1_002_007_000); // truncated
//! assert_eq!(h.len_pushed(), 1);
//! assert_eq!(c.to_json()["tracker_duplicates"], 1);
//! assert_eq!(c.to_json()["tracker_bad_packets"], 1);
//! ```

use super::SensorCounters;
use super::gate::ReceiveClock;
use super::history::{PoseHistory, TrackerSample};
use crate::alloc_count::ReceiverScope;
use crate::recorder::{RecMsg, RecorderTx};
use mobiscan_shared::sensors::{TRACKER_LEN, TrackerPacket};
use mobiscan_shared::timesync::{ClockMap, ClockMapConfig, Observation};
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The tracker receiver state.
#[derive(Debug)]
pub struct TrackerReceiver {
    history: Arc<PoseHistory>,
    counters: Arc<SensorCounters>,
    clock: ClockMap,
    latency_ns: u64,
    last_seq: Option<u32>,
    epoch: u32,
    recorder: Option<RecorderTx>,
}

impl TrackerReceiver {
    /// A receiver feeding `history`.
    pub fn new(
        history: Arc<PoseHistory>,
        counters: Arc<SensorCounters>,
        clock: ClockMapConfig,
        latency_ns: u64,
        recorder: Option<RecorderTx>,
    ) -> Self {
        Self {
            history,
            counters,
            clock: ClockMap::new(clock),
            latency_ns,
            last_seq: None,
            epoch: 0,
            recorder,
        }
    }

    /// Handles one datagram received at host time `recv_ns`.
    pub fn handle(&mut self, b: &[u8], recv_ns: u64) {
        let c = &self.counters;
        SensorCounters::inc(&c.tracker_packets);
        let Ok(p) = TrackerPacket::decode(b) else {
            SensorCounters::inc(&c.tracker_bad_packets);
            return;
        };
        if let Some(last) = self.last_seq {
            // Sequence numbers wrap: compare by signed difference.
            let d = p.seq.wrapping_sub(last) as i32;
            if d == 0 {
                SensorCounters::inc(&c.tracker_duplicates);
                return;
            }
            if d < 0 {
                // Overtaken in transit: the history is kept in time order,
                // and a neighbour 1 ms away serves as well.
                SensorCounters::inc(&c.tracker_out_of_order);
                return;
            }
            if d > 1 {
                SensorCounters::inc(&c.tracker_seq_gaps);
            }
        }
        self.last_seq = Some(p.seq);
        if self.clock.observe(p.device_time_ns, recv_ns) == Observation::ClockJump {
            SensorCounters::inc(&c.tracker_clock_jumps);
            self.epoch = self.epoch.wrapping_add(1);
        }
        let Some(host_ns) = self.clock.to_host(p.device_time_ns, self.latency_ns) else {
            return;
        };
        if !p.visible {
            SensorCounters::inc(&c.tracker_not_visible);
        }
        self.history.push(&TrackerSample {
            host_ns,
            tracker_from_marker: p.tracker_from_marker,
            quality: p.quality,
            visible: p.visible,
            settled: self.clock.settled(),
            epoch: self.epoch,
        });
        if p.visible
            && let Some(r) = &mut self.recorder
        {
            r.send(RecMsg::Tracker(host_ns, p.tracker_from_marker));
        }
    }

    /// Runs the receiver on its own thread over `sock` until `stop`, taking
    /// receive times from `clock`, at
    /// `SCHED_FIFO` `priority` when it is above 0 and permitted (a warning
    /// otherwise; see [`crate::rt::raise_receiver`]).
    ///
    /// # Errors
    /// The thread could not be spawned or the socket configured.
    pub fn spawn(
        mut self,
        sock: UdpSocket,
        stop: Arc<AtomicBool>,
        clock: ReceiveClock,
        priority: i32,
    ) -> std::io::Result<std::thread::JoinHandle<()>> {
        sock.set_read_timeout(Some(Duration::from_millis(50)))?;
        std::thread::Builder::new()
            .name("rt-tracker".into())
            .spawn(move || {
                if let Some(w) = crate::rt::raise_receiver(priority) {
                    tracing::warn!("tracker: {w}");
                }
                // One byte more than a valid datagram, so an oversized one
                // is seen as such rather than cut to a valid length.
                let mut buf = [0u8; TRACKER_LEN + 1];
                // Counted from the first datagram on (start-up: the first
                // one initialises lazily what the later ones reuse).
                let mut scope = None;
                while !stop.load(Ordering::Relaxed) {
                    if let Ok(n) = sock.recv(&mut buf) {
                        self.handle(&buf[..n], clock.received_ns());
                        if let Some(g) = clock.gate() {
                            g.tracker_taken();
                        }
                        if scope.is_none() {
                            scope = Some(ReceiverScope::enter());
                        }
                    }
                }
                drop(scope);
            })
    }
}
