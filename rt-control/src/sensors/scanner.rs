//! The scanner receiver: MSP1 profiles → frames stamped with the tracker
//! pose at their exposure midpoint → iceoryx2 (zero-copy) and the recorder.
//!
//! Per datagram ([`ScannerReceiver::accept`], no socket, injected time):
//! parse (a truncated or malformed datagram is counted and dropped, never
//! partly used), drop duplicates (the last 64 sequence numbers), flag a
//! sequence gap, map the device exposure time to host time (a clock jump
//! or an unsettled map flags `CLOCK_UNSYNCED`), give it the next frame id
//! and the current mission step. The points go straight from the datagram
//! into the loaned shared-memory slice (scanner frame, metres, `f32`).
//!
//! The frame is then held (at most [`service::FRAMES_MAX_LOANED`] frames,
//! never blocking) until [`ScannerReceiver::decide`] can stamp it: it
//! interpolates `tracker_from_marker`, computes
//! `world_from_scanner = world_from_tracker · tracker_from_marker ·
//! marker_from_scanner` and the flags. Then the user header is written and
//! the sample sent. With `SAFE_OVERFLOW = false` and the `DiscardData`
//! backpressure strategy a full subscriber queue refuses the sample for
//! that subscriber only; the backpressure handler counts each refusal in
//! `frames_dropped_at_source`.
//!
//! **The one allocation per frame.** After start-up this thread allocates
//! exactly one 48-byte block per frame, and it is iceoryx2 0.10's: every
//! loan (`loan_slice_uninit`, and equally `loan_uninit` for a fixed-size
//! payload and the flatbuffer loan, in iceoryx2 0.10's `port::publisher`)
//! builds the sample through `SampleMutUninit::new`, which creates a
//! `ChunkMutSharedState` with `Service::ArcThreadSafetyPolicy::new`; for
//! the `ipc` flavour that is `SingleThreaded`, an `Rc::new` (a 48-byte
//! `RcBox`, in iceoryx2-cal's `arc_sync_policy::single_threaded`; the
//! thread-safe flavour allocates an `Arc` and a mutex handle instead,
//! `arc_sync_policy::mutex_protected`). No builder option reaches it: the allocation
//! strategy, `initial_max_slice_len` and `max_loaned_samples` size the
//! shared-memory segment, not this bookkeeping, and a sample cannot be
//! loaned ahead and reused (`send` consumes it). The block is freed when
//! the sample is sent, so the heap's size does not grow. The one way
//! around it would be a service flavour of our own whose
//! `ArcThreadSafetyPolicy` draws from a fixed pool: `iceoryx2::service::
//! Service` can be implemented outside the crate, but only through its
//! `#[doc(hidden)]` `internal` module, which 0.10 does not promise to keep.
//!
//! ```
//! use mobiscan_rt_control::sensors::scanner::ScannerReceiver;
//! use mobiscan_rt_control::sensors::history::{PoseHistory, TrackerSample};
//! use mobiscan_rt_control::sensors::{SensorCounters, SensorSetup};
//! use mobiscan_shared::config::RobotConfig;
//! use mobiscan_shared::frame::flags;
//! use mobiscan_shared::sensors::{encode_profile, ProfileHeader, ProfilePoint, PROFILE_MAX_LEN};
//! use std::sync::Arc;
//! let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
//! let h = Arc::new(PoseHistory::new(64));
//! let c = Arc::new(SensorCounters::new());
//! let mut rx = ScannerReceiver::new(SensorSetup::from_config(&cfg), h.clone(), c.clone(), None);
//! let mut buf = vec![0u8; PROFILE_MAX_LEN];
//! let pts = [ProfilePoint { x_um: 1000, z_um: 250_000, intensity: 200, flags: 0 }];
//! let n = encode_profile(&ProfileHeader { seq: 0, device_time_ns: 10, exposure_ns: 1, count: 1 }, &pts, &mut buf).unwrap();
//! let (mut header, view) = rx.accept(&buf[..n], 1_000_000_000).unwrap();
//! assert_eq!(view.header.count, 1);
//! // No tracker samples at all: lost at once, flagged, not fusable.
//! assert!(rx.decide(&mut header, 1_000_000_000));
//! assert!(header.flags & flags::POSE_LOST != 0 && !header.fusable());
//! ```

use super::frame_tags::{FrameTag, FrameTags};
use super::gate::{ReceiveClock, SensorGate};
use super::history::{ArmHistory, PoseHistory};
use super::stamp::{Stamp, arm_pose, stamp};
use super::{SensorCounters, SensorSetup};
use crate::alloc_count::ReceiverScope;
use crate::recorder::{FrameBuf, RecMsg, RecorderTx};
use iceoryx2::port::BackpressureAction;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::BackpressureStrategy;
use iceoryx2::sample_mut::SampleMut;
use mobiscan_shared::frame::{FrameHeader, MAX_POINTS, ScanPoint, flags, service};
use mobiscan_shared::ipc::{self, Ipc};
use mobiscan_shared::pose::Pose3;
use mobiscan_shared::sensors::{PROFILE_MAX_LEN, ProfilePoint, ProfileView};
use mobiscan_shared::timesync::{ClockMap, Observation};
use nalgebra::Isometry3;
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

const RECENT: usize = 64;

/// The arm's states around an exposure may be at most this far apart
/// (a few control cycles: a longer gap is a link problem, and the arm's
/// motion in it is not known well enough to check the tracker against).
const ARM_MAX_GAP_NS: u64 = 10_000_000;

/// The scanner receiver state.
#[derive(Debug)]
pub struct ScannerReceiver {
    setup: SensorSetup,
    world_from_tracker: Isometry3<f64>,
    marker_from_scanner: Isometry3<f64>,
    history: Arc<PoseHistory>,
    arm: Option<Arc<ArmHistory>>,
    tags: Arc<FrameTags>,
    counters: Arc<SensorCounters>,
    clock: ClockMap,
    recent: [u32; RECENT],
    recent_n: usize,
    last_seq: Option<u32>,
    next_frame_id: u64,
    recorder: Option<RecorderTx>,
}

/// One scanner point from a profile point (µm → m, intensity 0..255 → 0..65535).
pub fn scan_point(p: ProfilePoint) -> ScanPoint {
    ScanPoint {
        point_in_scanner: [
            (f64::from(p.x_um) * 1e-6) as f32,
            0.0,
            (f64::from(p.z_um) * 1e-6) as f32,
        ],
        intensity: u16::from(p.intensity) * 257,
        flags: u16::from(p.flags & 0b11),
    }
}

type FrameSample = SampleMut<Ipc, [ScanPoint], FrameHeader>;
type FramePublisher = Publisher<Ipc, [ScanPoint], FrameHeader>;
type Publishing<'a> = Option<&'a FramesOut>;

/// How long, in lockstep, a frame waits for a subscriber's full queue
/// before it is dropped at the source after all (the simulated world waits
/// with it: a slow `processing serve` slows the simulation instead of
/// losing frames).
pub const LOCKSTEP_BACKPRESSURE_WAIT: Duration = Duration::from_secs(30);

/// The shared-memory side of the scanner thread: the frames publisher and
/// the notifier that wakes subscribers waiting on the frames event
/// service (a subscriber then sleeps in the kernel instead of polling).
struct FramesOut {
    publisher: FramePublisher,
    notifier: Notifier<Ipc>,
    // Held, never read, and last: the ports must drop before their node.
    _node: iceoryx2::node::Node<Ipc>,
}

struct Held {
    header: FrameHeader,
    waited: bool,
    sample: Option<FrameSample>,
    rec: Option<Box<FrameBuf>>,
}

/// Frames waiting for their later tracker sample (fixed capacity).
type HeldFrames = heapless::Deque<Held, { service::FRAMES_MAX_LOANED }>;

impl ScannerReceiver {
    /// A receiver stamping from `history`.
    pub fn new(
        setup: SensorSetup,
        history: Arc<PoseHistory>,
        counters: Arc<SensorCounters>,
        recorder: Option<RecorderTx>,
    ) -> Self {
        Self {
            world_from_tracker: setup.world_from_tracker.to_isometry(),
            marker_from_scanner: setup.marker_from_scanner.to_isometry(),
            clock: ClockMap::new(setup.clock),
            setup,
            history,
            arm: None,
            tags: Arc::new(FrameTags::new()),
            counters,
            recent: [0; RECENT],
            recent_n: 0,
            last_seq: None,
            next_frame_id: 0,
            recorder,
        }
    }

    /// Also stamps each frame with the arm's forward kinematics from
    /// `arm` (the cycle's per-cycle [`ArmHistory`]), the second pose source
    /// processing checks the tracker's against.
    pub fn with_arm_history(mut self, arm: Arc<ArmHistory>) -> Self {
        self.arm = Some(arm);
        self
    }

    /// Tags frames with the mission state the cycle keeps in `tags` (its
    /// step or station; none published while the scanner is off or after
    /// the mission). Without it every frame is untagged ([`NO_STEP`]).
    pub fn with_frame_tags(mut self, tags: Arc<FrameTags>) -> Self {
        self.tags = tags;
        self
    }

    /// Checks one datagram received at `recv_ns`: the partly filled header
    /// (ids, times, sequence and clock flags, point count) and the profile,
    /// or `None` when it was rejected (counted).
    pub fn accept<'a>(
        &mut self,
        b: &'a [u8],
        recv_ns: u64,
    ) -> Option<(FrameHeader, ProfileView<'a>)> {
        let c = &self.counters;
        SensorCounters::inc(&c.scanner_packets);
        let Ok(view) = ProfileView::parse(b) else {
            SensorCounters::inc(&c.scanner_bad_packets);
            return None;
        };
        let seq = view.header.seq;
        if self.recent[..self.recent_n.min(RECENT)].contains(&seq) {
            SensorCounters::inc(&c.scanner_duplicates);
            return None;
        }
        self.recent[self.recent_n % RECENT] = seq;
        self.recent_n += 1;
        let mut fl = 0u32;
        match self.last_seq {
            Some(last) => {
                let d = seq.wrapping_sub(last) as i32;
                if d < 0 {
                    SensorCounters::inc(&c.scanner_out_of_order);
                } else {
                    if d > 1 {
                        fl |= flags::SEQ_GAP;
                    }
                    self.last_seq = Some(seq);
                }
            }
            None => self.last_seq = Some(seq),
        }
        if self.clock.observe(view.header.device_time_ns, recv_ns) == Observation::ClockJump {
            SensorCounters::inc(&c.scanner_clock_jumps);
        }
        if !self.clock.settled() {
            fl |= flags::CLOCK_UNSYNCED;
        }
        let host = self
            .clock
            .to_host(view.header.device_time_ns, self.setup.scanner_latency_ns)
            .unwrap_or(recv_ns);
        // The clock map keeps learning while the scanner is "off" between
        // a plan's sweeps; the frames themselves are not published.
        let step = match self.tags.for_new_frame() {
            FrameTag::Tagged(step) => step,
            FrameTag::ScannerOff => {
                SensorCounters::inc(&c.frames_scanner_off);
                return None;
            }
            FrameTag::MissionOver => {
                SensorCounters::inc(&c.frames_after_mission);
                return None;
            }
        };
        let count = usize::from(view.header.count);
        if count > MAX_POINTS {
            fl |= flags::TRUNCATED;
        }
        let header = FrameHeader {
            frame_id: self.next_frame_id,
            scanner_seq: seq,
            flags: fl,
            device_time_ns: view.header.device_time_ns,
            host_time_ns: host,
            received_ns: recv_ns,
            exposure_ns: view.header.exposure_ns,
            point_count: count.min(MAX_POINTS) as u32,
            step,
            ..FrameHeader::default()
        };
        self.next_frame_id += 1;
        SensorCounters::inc(&c.frames);
        c.points
            .fetch_add(u64::from(header.point_count), Ordering::Relaxed);
        Some((header, view))
    }

    /// Stamps a held frame at host time `now`: `false` while it should
    /// still wait for its later tracker sample; `true` once the header is
    /// complete (poses, quality, flags) and counted.
    pub fn decide(&self, header: &mut FrameHeader, now: u64) -> bool {
        let Stamp::Ready(s) = stamp(&self.history, header.host_time_ns, now, &self.setup.stamp)
        else {
            return false;
        };
        header.tracker_from_marker = s.tracker_from_marker;
        header.world_from_scanner = Pose3::from_isometry(
            &(self.world_from_tracker
                * s.tracker_from_marker.to_isometry()
                * self.marker_from_scanner),
        );
        header.flags |= s.flags;
        if let Some(base_from_scanner) = self
            .arm
            .as_deref()
            .and_then(|a| arm_pose(a, header.host_time_ns, ARM_MAX_GAP_NS))
        {
            header.base_from_scanner = base_from_scanner;
            header.flags |= flags::ARM_POSE;
            SensorCounters::inc(&self.counters.flag_arm_pose);
        }
        header.pose_quality = s.quality;
        header.pose_gap_us = s.gap_us;
        let c = &self.counters;
        for (bit, counter) in [
            (flags::INTERPOLATED, &c.flag_interpolated),
            (flags::EXTRAPOLATED, &c.flag_extrapolated),
            (flags::POSE_LOST, &c.flag_pose_lost),
            (flags::CLOCK_UNSYNCED, &c.flag_clock_unsynced),
            (flags::SEQ_GAP, &c.flag_seq_gap),
            (flags::TRUNCATED, &c.flag_truncated),
        ] {
            if header.flags & bit != 0 {
                SensorCounters::inc(counter);
            }
        }
        if !header.fusable() {
            SensorCounters::inc(&c.frames_unfusable);
        }
        true
    }

    /// Runs the receiver on its own thread over `sock` until `stop`,
    /// publishing frames over iceoryx2 when the setup says so. Returns once
    /// the publisher is up (or failed).
    ///
    /// # Errors
    /// The node, service or publisher could not be created, or the thread
    /// not spawned.
    pub fn spawn(
        self,
        sock: UdpSocket,
        stop: Arc<AtomicBool>,
        clock: ReceiveClock,
    ) -> anyhow::Result<std::thread::JoinHandle<()>> {
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
        let h = std::thread::Builder::new()
            .name("rt-scanner".into())
            .spawn(move || {
                if let Some(w) = crate::rt::raise_receiver(self.setup.receiver_priority) {
                    tracing::warn!("scanner: {w}");
                }
                let mut me = self;
                let publishing = match me.publisher_parts(clock.gate().is_some()) {
                    Ok(p) => {
                        let _ = ready_tx.send(Ok(()));
                        p
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(format!("{e:#}")));
                        return;
                    }
                };
                match clock.gate() {
                    Some(gate) => {
                        gate.register_scanner();
                        me.run_lockstep(&sock, &stop, &clock, gate, publishing.as_ref());
                    }
                    None => me.run(&sock, &stop, &clock, publishing.as_ref()),
                }
            })?;
        match ready_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(())) => Ok(h),
            Ok(Err(e)) => anyhow::bail!("scanner publisher: {e}"),
            Err(_) => anyhow::bail!("scanner publisher did not start"),
        }
    }

    /// The frames publisher: a full subscriber queue drops the frame for
    /// that subscriber at once on the robot (the scanner thread never
    /// blocks on processing), and waits up to
    /// [`LOCKSTEP_BACKPRESSURE_WAIT`] in lockstep.
    fn publisher_parts(&self, lockstep: bool) -> anyhow::Result<Option<FramesOut>> {
        if !self.setup.publish {
            return Ok(None);
        }
        let node = ipc::node("rt-control-scanner")?;
        let name = ipc::scoped(service::FRAMES);
        let svc = ipc::frames_service(&node, &name)?;
        let notifier = ipc::frames_event_service(&node, &name)?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("frames notifier: {e}"))?;
        let counters = self.counters.clone();
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(MAX_POINTS)
            .max_loaned_samples(service::FRAMES_MAX_LOANED + 1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                if lockstep && info.elapsed_time < LOCKSTEP_BACKPRESSURE_WAIT {
                    if info.retries == 0 {
                        SensorCounters::inc(&counters.frames_waited_for_subscriber);
                    }
                    std::thread::sleep(Duration::from_micros(200));
                    return BackpressureAction::Retry;
                }
                SensorCounters::inc(&counters.frames_dropped_at_source);
                BackpressureAction::DiscardData
            })
            .create()
            .map_err(|e| anyhow::anyhow!("frames publisher: {e}"))?;
        Ok(Some(FramesOut {
            publisher,
            notifier,
            _node: node,
        }))
    }

    fn run(
        &mut self,
        sock: &UdpSocket,
        stop: &AtomicBool,
        clock: &ReceiveClock,
        publishing: Publishing<'_>,
    ) {
        let mut buf = vec![0u8; PROFILE_MAX_LEN + 1];
        let mut held: HeldFrames = heapless::Deque::new();
        let mut timeout_short = false;
        let _ = sock.set_read_timeout(Some(Duration::from_millis(50)));
        // Allocations are counted once the first frame is out: the first
        // loan and send connect the publisher to its subscribers.
        let mut scope = None;
        while !stop.load(Ordering::Relaxed) {
            if scope.is_none() && SensorCounters::get(&self.counters.frames) > 0 {
                scope = Some(ReceiverScope::enter());
            }
            let want_short = !held.is_empty();
            if want_short != timeout_short {
                let t = if want_short { 1 } else { 50 };
                let _ = sock.set_read_timeout(Some(Duration::from_millis(t)));
                timeout_short = want_short;
            }
            if let Ok(n) = sock.recv(&mut buf) {
                self.receive(&buf[..n], clock, &mut held, publishing);
            }
            self.decide_ready(&mut held, clock.decision_ns(), clock, publishing);
        }
        drop(scope);
        while let Some(h) = held.pop_front() {
            self.force(h, clock, publishing);
        }
    }

    /// The lockstep loop: takes in the tick's profiles as they come, and
    /// decides held frames only in the one pass per tick the gate releases
    /// (at the tick's time, after the tick's tracker samples are in), so
    /// every run decides the same frames at the same instants.
    fn run_lockstep(
        &mut self,
        sock: &UdpSocket,
        stop: &AtomicBool,
        clock: &ReceiveClock,
        gate: &SensorGate,
        publishing: Publishing<'_>,
    ) {
        let mut buf = vec![0u8; PROFILE_MAX_LEN + 1];
        let mut held: HeldFrames = heapless::Deque::new();
        let _ = sock.set_nonblocking(true);
        let mut scope = None;
        while !stop.load(Ordering::Relaxed) {
            if scope.is_none() && SensorCounters::get(&self.counters.frames) > 0 {
                scope = Some(ReceiverScope::enter());
            }
            let mut idle = true;
            while let Ok(n) = sock.recv(&mut buf) {
                idle = false;
                self.receive(&buf[..n], clock, &mut held, publishing);
                gate.scanner_taken();
            }
            if let Some(t) = gate.scanner_pass_due() {
                self.decide_ready(&mut held, t, clock, publishing);
                gate.scanner_pass_done(t);
            } else if idle {
                // The clock unparks us when it releases the next pass.
                std::thread::park_timeout(Duration::from_millis(2));
            }
        }
        drop(scope);
        while let Some(h) = held.pop_front() {
            self.force(h, clock, publishing);
        }
    }

    /// Takes one datagram in: a held frame (the oldest decided at once if
    /// the hold queue is full: never block and never grow).
    fn receive(
        &mut self,
        b: &[u8],
        clock: &ReceiveClock,
        held: &mut HeldFrames,
        publishing: Publishing<'_>,
    ) {
        let t = clock.received_ns();
        if held.is_full()
            && let Some(h) = held.pop_front()
        {
            SensorCounters::inc(&self.counters.frames_forced);
            self.force(h, clock, publishing);
        }
        if let Some(h) = self.take(b, t, publishing.map(|p| &p.publisher)) {
            let _ = held.push_back(h);
        }
    }

    /// Decides, in order, the held frames that can be decided at `t`, and
    /// sends them.
    fn decide_ready(
        &mut self,
        held: &mut HeldFrames,
        t: u64,
        clock: &ReceiveClock,
        publishing: Publishing<'_>,
    ) {
        while let Some(front) = held.front_mut() {
            if !self.decide(&mut front.header, t) {
                front.waited = true;
                break;
            }
            if let Some(h) = held.pop_front() {
                if h.waited {
                    SensorCounters::inc(&self.counters.frames_waited);
                }
                self.send(h, clock, publishing);
            }
        }
    }

    fn take(
        &mut self,
        b: &[u8],
        t: u64,
        publisher: Option<&Publisher<Ipc, [ScanPoint], FrameHeader>>,
    ) -> Option<Held> {
        let (header, view) = self.accept(b, t)?;
        let n = header.point_count as usize;
        let sample = match publisher {
            Some(p) => match p.loan_slice_uninit(n) {
                // Points go from the datagram straight into shared memory.
                Ok(s) => Some(s.write_from_fn(|i| scan_point(view.point(i)))),
                Err(_) => {
                    SensorCounters::inc(&self.counters.frames_loan_failed);
                    None
                }
            },
            None => None,
        };
        let rec = match &mut self.recorder {
            Some(r) => r.frame_buf().map(|mut b| {
                b.points.extend((0..n).map(|i| scan_point(view.point(i))));
                b
            }),
            None => None,
        };
        Some(Held {
            header,
            waited: false,
            sample,
            rec,
        })
    }

    /// Decides a held frame without waiting any longer (deciding "at the
    /// end of time" yields extrapolated or lost) and sends it.
    fn force(&mut self, mut h: Held, clock: &ReceiveClock, publishing: Publishing<'_>) {
        let _ = self.decide(&mut h.header, u64::MAX);
        self.send(h, clock, publishing);
    }

    fn send(&mut self, mut h: Held, clock: &ReceiveClock, publishing: Publishing<'_>) {
        h.header.published_ns = clock.decision_ns();
        if let Some(mut s) = h.sample.take() {
            *s.user_header_mut() = h.header;
            match s.send() {
                Ok(0) => {
                    SensorCounters::inc(&self.counters.frames_published);
                    SensorCounters::inc(&self.counters.frames_without_subscriber);
                }
                Ok(_) => {
                    SensorCounters::inc(&self.counters.frames_published);
                    if self.tags.mission_over() {
                        SensorCounters::inc(&self.counters.frames_published_after_mission);
                    }
                    // Wake waiting subscribers. Non-blocking (a datagram
                    // per listener, `try_send`): a listener whose socket
                    // is full already has a wake-up pending.
                    if let Some(out) = publishing
                        && out.notifier.notify().is_err()
                    {
                        SensorCounters::inc(&self.counters.frames_notify_failed);
                    }
                }
                Err(_) => SensorCounters::inc(&self.counters.frames_loan_failed),
            }
        }
        if let (Some(mut b), Some(r)) = (h.rec.take(), &mut self.recorder) {
            b.header = h.header;
            r.send(RecMsg::Frame(b));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensors::history::TrackerSample;
    use mobiscan_shared::config::RobotConfig;
    use mobiscan_shared::sensors::{ProfileHeader, encode_profile};

    fn setup() -> SensorSetup {
        let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
        SensorSetup::from_config(&cfg)
    }

    fn profile(seq: u32, device: u64, n: usize) -> Vec<u8> {
        let pts: Vec<ProfilePoint> = (0..n)
            .map(|i| ProfilePoint {
                x_um: i as i32 * 10,
                z_um: 250_000,
                intensity: 100,
                flags: 0,
            })
            .collect();
        let mut buf = vec![0u8; PROFILE_MAX_LEN];
        let len = encode_profile(
            &ProfileHeader {
                seq,
                device_time_ns: device,
                exposure_ns: 200_000,
                count: n as u16,
            },
            &pts,
            &mut buf,
        )
        .unwrap();
        buf.truncate(len);
        buf
    }

    /// Scanner clock 100 s ahead of the host, the configured latency; tracker
    /// samples every ms on the host clock with a known motion.
    #[test]
    fn stamps_world_from_scanner_against_truth() {
        let s = setup();
        let h = Arc::new(PoseHistory::new(4096));
        let c = Arc::new(SensorCounters::new());
        let mut rx = ScannerReceiver::new(s.clone(), h.clone(), c, None);
        let truth = |t: u64| {
            let x = t as f64 * 1e-9;
            Pose3::from_xyz_rpy([1.0 + 0.2 * x, 0.5, 2.0, 0.0, 0.3 * x, 0.1])
        };
        let host0 = 5_000_000_000u64;
        for i in 0..3000u64 {
            let t = host0 + i * 1_000_000;
            h.push(&TrackerSample {
                host_ns: t,
                tracker_from_marker: truth(t),
                ..TrackerSample::default()
            });
        }
        let mut decided = 0;
        for k in 0..900u64 {
            let exposure = host0 + 100_000 + k * 3_333_333;
            let device = exposure + 100_000_000_000;
            let b = profile(k as u32, device, 50);
            let (mut hd, _) = rx.accept(&b, exposure + s.scanner_latency_ns).unwrap();
            if k < 600 {
                continue; // let the clock map settle (four 250 ms windows)
            }
            assert!(rx.decide(&mut hd, exposure + s.scanner_latency_ns));
            assert_eq!(hd.flags, flags::INTERPOLATED, "{k}");
            assert!((hd.host_time_ns as i64 - exposure as i64).abs() < 1000);
            let want = s.world_from_tracker.to_isometry()
                * truth(exposure).to_isometry()
                * s.marker_from_scanner.to_isometry();
            let got = hd.world_from_scanner.to_isometry();
            assert!((got.translation.vector - want.translation.vector).norm() < 1e-6);
            assert!(got.rotation.angle_to(&want.rotation) < 1e-6);
            assert!(hd.fusable());
            decided += 1;
        }
        assert_eq!(decided, 300);
    }

    /// The arm's poses every 2 ms (a cycle) with a known motion: a frame is
    /// stamped with the arm's pose interpolated at its exposure beside the
    /// tracker's, and without it where the arm's states are missing.
    #[test]
    fn stamps_the_arm_pose_beside_the_tracker_pose() {
        let h = Arc::new(PoseHistory::new(4096));
        let arm = Arc::new(ArmHistory::new(256));
        let c = Arc::new(SensorCounters::new());
        let rx =
            ScannerReceiver::new(setup(), h.clone(), c.clone(), None).with_arm_history(arm.clone());
        let arm_truth = |t: u64| {
            let x = t as f64 * 1e-9;
            Pose3::from_xyz_rpy([0.4 + 0.1 * x, -0.2, 1.1, 0.2 * x, 1.5, 0.0])
        };
        let host0 = 5_000_000_000u64;
        for i in 0..200u64 {
            let t = host0 + i * 1_000_000;
            h.push(&TrackerSample {
                host_ns: t,
                ..TrackerSample::default()
            });
            // A 30 ms gap in the arm's states (a link hiccup) at 100-130 ms;
            // none after 178 ms.
            if i % 2 == 0 && !(101..130).contains(&i) && i < 180 {
                arm.push(&crate::sensors::history::ArmSample {
                    host_ns: t,
                    base_from_scanner: arm_truth(t),
                });
            }
        }
        let decide_at = |t: u64| {
            let mut hd = FrameHeader {
                host_time_ns: t,
                ..FrameHeader::default()
            };
            assert!(rx.decide(&mut hd, host0 + 300_000_000));
            hd
        };
        for t in [host0 + 20_500_000, host0 + 77_777_777, host0 + 150_000_001] {
            let hd = decide_at(t);
            assert_eq!(hd.flags & flags::ARM_POSE, flags::ARM_POSE, "{t}");
            let (got, want) = (
                hd.base_from_scanner.to_isometry(),
                arm_truth(t).to_isometry(),
            );
            assert!((got.translation.vector - want.translation.vector).norm() < 1e-9);
            assert!(got.rotation.angle_to(&want.rotation) < 1e-9);
        }
        // In the gap, and after the newest arm state: no arm pose.
        for t in [host0 + 115_000_000, host0 + 185_000_000] {
            let hd = decide_at(t);
            assert_eq!(hd.flags & flags::ARM_POSE, 0, "{t}");
            assert_eq!(hd.flags & flags::INTERPOLATED, flags::INTERPOLATED, "{t}");
        }
        assert_eq!(c.to_json()["flag_arm_pose"], 3);
    }

    #[test]
    fn bad_datagrams_duplicates_gaps_and_truncation() {
        let h = Arc::new(PoseHistory::new(64));
        let c = Arc::new(SensorCounters::new());
        let mut rx = ScannerReceiver::new(setup(), h, c.clone(), None);
        let b = profile(1, 1_000, 10);
        assert!(rx.accept(&b[..b.len() - 3], 10).is_none());
        assert!(rx.accept(&b[..10], 10).is_none());
        let (h1, _) = rx.accept(&b, 10).unwrap();
        assert!(rx.accept(&b, 11).is_none());
        let (h2, _) = rx.accept(&profile(5, 2_000, 10), 12).unwrap();
        assert_eq!(h2.flags & flags::SEQ_GAP, flags::SEQ_GAP);
        assert_eq!(h1.flags & flags::SEQ_GAP, 0);
        assert_eq!(h2.frame_id, h1.frame_id + 1);
        let (h3, _) = rx.accept(&profile(3, 1_500, 10), 13).unwrap();
        assert_eq!(h3.flags & flags::SEQ_GAP, 0);
        let (h4, _) = rx.accept(&profile(6, 3_000, 5000), 14).unwrap();
        assert_eq!(h4.point_count as usize, MAX_POINTS);
        assert_ne!(h4.flags & flags::TRUNCATED, 0);
        let j = c.to_json();
        assert_eq!(j["scanner_bad_packets"], 2);
        assert_eq!(j["scanner_duplicates"], 1);
        assert_eq!(j["scanner_out_of_order"], 1);
        assert_eq!(j["frames"], 4);
        // Unsettled clocks flag every early frame.
        assert_ne!(h1.flags & flags::CLOCK_UNSYNCED, 0);
    }
}
