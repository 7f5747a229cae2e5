//! Tracker and scanner receivers: their own threads beside the control
//! cycle, real UDP sockets (the simulator sends the same datagrams as the
//! devices), never touching the cycle thread.
//!
//! ```text
//! tracker thread: UDP MST1 -> dedup -> ClockMap (device -> host) -> PoseHistory (lock-free)
//! scanner thread: UDP MSP1 -> dedup, seq gaps -> ClockMap -> loan iceoryx2 slice, write points
//!                 -> wait (bounded) for the bracketing tracker sample -> stamp -> world_from_scanner
//!                 -> user header -> send (never blocks; full queues count as dropped at source)
//! ```
//!
//! - [`history`]: the lock-free fixed-capacity tracker sample ring.
//! - [`stamp`]: interpolation / extrapolation / loss decisions (pure).
//! - [`tracker`], [`scanner`]: the receiver threads.
//! - [`janitor`]: removes dead iceoryx2 peers' ports, off the scanner thread.
//! - [`frame_tags`]: the mission state the cycle hands the scanner thread
//!   (the frames' step or station tag, scanner off, mission over).
//! - [`gate`]: the receivers' time (host monotonic, or the lockstep tick's)
//!   and the lockstep handshake that makes a simulated run deterministic.
//!
//! Counters are atomics in [`SensorCounters`], read for the JSON summary.
//!
//! ```
//! use mobiscan_rt_control::sensors::{SensorCounters, SensorSetup};
//! use mobiscan_shared::config::RobotConfig;
//! let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
//! let setup = SensorSetup::from_config(&cfg);
//! assert_eq!(setup.stamp.max_gap_ns, 5_000_000);
//! let c = SensorCounters::default();
//! assert_eq!(c.to_json()["frames_published"], 0);
//! ```

pub mod frame_tags;
pub mod gate;
pub mod history;
pub mod janitor;
pub mod scanner;
pub mod stamp;
pub mod tracker;

use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::pose::Pose3;
use mobiscan_shared::timesync::ClockMapConfig;
use std::sync::atomic::{AtomicU64, Ordering};

/// Everything the receivers need from the configuration.
#[derive(Debug, Clone)]
pub struct SensorSetup {
    /// Tracker UDP bind address.
    pub tracker_bind: String,
    /// Scanner UDP bind address.
    pub scanner_bind: String,
    /// Tracker fixed latency, ns.
    pub tracker_latency_ns: u64,
    /// Scanner fixed latency, ns.
    pub scanner_latency_ns: u64,
    /// Stamping limits.
    pub stamp: stamp::StampConfig,
    /// Clock map settings (both devices).
    pub clock: ClockMapConfig,
    /// `world_from_tracker`.
    pub world_from_tracker: Pose3,
    /// `marker_from_scanner` (hand-eye).
    pub marker_from_scanner: Pose3,
    /// Publish frames over iceoryx2.
    pub publish: bool,
    /// `SCHED_FIFO` priority of the receiver threads (0: normal
    /// scheduling), from `cycle.receiver_priority`.
    pub receiver_priority: i32,
}

impl SensorSetup {
    /// From `sensors` and `pipeline` of the robot configuration.
    pub fn from_config(cfg: &RobotConfig) -> Self {
        let ms = |v: f64| (v.max(0.0) * 1e6) as u64;
        let se = &cfg.sensors;
        Self {
            tracker_bind: se.tracker.udp_bind.clone(),
            scanner_bind: se.scanner.udp_bind.clone(),
            tracker_latency_ns: ms(se.tracker.latency_ms),
            scanner_latency_ns: ms(se.scanner.latency_ms),
            stamp: stamp::StampConfig {
                max_gap_ns: ms(se.scanner.max_pose_gap_ms),
                max_wait_ns: ms(se.scanner.max_wait_ms),
                max_extrapolation_ns: ms(se.scanner.max_extrapolation_ms),
            },
            clock: ClockMapConfig {
                window_ns: ms(se.clock_window_ms).max(1),
                ..ClockMapConfig::default()
            },
            world_from_tracker: cfg.world_from_tracker(),
            marker_from_scanner: cfg.marker_from_scanner(),
            publish: cfg.pipeline.publish,
            receiver_priority: cfg.cycle.receiver_priority,
        }
    }
}

macro_rules! counters {
    ($($(#[$m:meta])* $name:ident),* $(,)?) => {
        /// Receiver counters (relaxed atomics; read for reports).
        #[derive(Debug, Default)]
        pub struct SensorCounters {
            $($(#[$m])* pub $name: AtomicU64,)*
        }

        impl SensorCounters {
            /// All counters as a JSON object.
            pub fn to_json(&self) -> serde_json::Value {
                let mut m = serde_json::Map::new();
                $(m.insert(stringify!($name).into(), self.$name.load(Ordering::Relaxed).into());)*
                // The receiver threads' allocations after start-up (zero
                // when the counting allocator is installed and all is well).
                m.insert(
                    "receiver_allocations".into(),
                    crate::alloc_count::receiver_allocations().into(),
                );
                serde_json::Value::Object(m)
            }
        }
    };
}

counters! {
    /// Tracker datagrams received (any content).
    tracker_packets,
    /// Tracker datagrams rejected (length, magic, fields, pose).
    tracker_bad_packets,
    /// Tracker datagrams repeated (dropped).
    tracker_duplicates,
    /// Tracker datagrams older than the newest (overtaken; dropped).
    tracker_out_of_order,
    /// Tracker samples with the marker not visible.
    tracker_not_visible,
    /// Tracker sequence gaps (samples missing).
    tracker_seq_gaps,
    /// Tracker clock jumps.
    tracker_clock_jumps,
    /// Scanner datagrams received (any content).
    scanner_packets,
    /// Scanner datagrams rejected (truncated, bad magic or fields).
    scanner_bad_packets,
    /// Scanner datagrams repeated (dropped).
    scanner_duplicates,
    /// Scanner datagrams older than the newest (out of order; stamped normally).
    scanner_out_of_order,
    /// Scanner clock jumps.
    scanner_clock_jumps,
    /// Frames accepted (each gets a frame id).
    frames,
    /// Frames sent over iceoryx2.
    frames_published,
    /// Frame deliveries a subscriber's full queue refused (counted per subscriber).
    frames_dropped_at_source,
    /// Frames that waited for a subscriber's full queue (lockstep only:
    /// on the robot a full queue drops at once).
    frames_waited_for_subscriber,
    /// Frames that could not be loaned (all samples in use).
    frames_loan_failed,
    /// Frames sent while no subscriber was connected.
    frames_without_subscriber,
    /// Wake-ups of waiting subscribers that could not be sent (the frame
    /// itself was delivered; a subscriber then finds it at its next
    /// bounded wait).
    frames_notify_failed,
    /// Frames not fusable (flags).
    frames_unfusable,
    /// Frames flagged INTERPOLATED.
    flag_interpolated,
    /// Frames flagged EXTRAPOLATED.
    flag_extrapolated,
    /// Frames flagged POSE_LOST.
    flag_pose_lost,
    /// Frames flagged CLOCK_UNSYNCED.
    flag_clock_unsynced,
    /// Frames flagged SEQ_GAP.
    flag_seq_gap,
    /// Frames flagged TRUNCATED.
    flag_truncated,
    /// Frames stamped with the arm's forward kinematics too (ARM_POSE).
    flag_arm_pose,
    /// Points in accepted frames.
    points,
    /// Frames that waited for their later tracker sample.
    frames_waited,
    /// Frames decided early because the hold queue was full.
    frames_forced,
    /// Profiles received while a plan had the scanner off (not published).
    frames_scanner_off,
    /// Profiles received after the mission completed (not published).
    frames_after_mission,
    /// Frames accepted before the mission completed but published after it
    /// (they waited for their tracker sample): a subscriber that stopped at
    /// the mission-complete event may not have taken them.
    frames_published_after_mission,
    /// Dead iceoryx2 nodes (e.g. a `kill -9`ed subscriber) whose stale
    /// resources the janitor thread removed.
    stale_nodes_cleaned,
}

impl SensorCounters {
    /// All counters at zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one to a counter.
    pub fn inc(c: &AtomicU64) {
        c.fetch_add(1, Ordering::Relaxed);
    }

    /// A counter's value.
    pub fn get(c: &AtomicU64) -> u64 {
        c.load(Ordering::Relaxed)
    }
}
