//! Faults, events and bad-input counters: what the cycle reports, in fixed
//! capacity, for a non-real-time thread to log.
//!
//! A fault is latched with the cycle that detected it and stays until an
//! explicit reset whose conditions hold. Bad input is counted per kind and
//! reported as an event only the first time ("logged once").
//!
//! ```
//! use mobiscan_rt_control::report::{BadInput, Fault, Report};
//! let mut r = Report::new();
//! r.bad_input(BadInput::UnexpectedNode, 0x7);
//! r.bad_input(BadInput::UnexpectedNode, 0x8);
//! assert_eq!(r.counters.get(BadInput::UnexpectedNode), 2);
//! assert_eq!(r.take_events().len(), 1);
//! assert!(r.latch(Fault::EStop, 10, 0));
//! assert!(!r.latch(Fault::EStop, 11, 0)); // already latched
//! assert!(r.any_fault());
//! ```

use heapless::Vec as HVec;

/// Latched fault kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fault {
    /// E-stop circuit open (or its module silent).
    EStop,
    /// Something inside the LiDAR protective field.
    ProtectiveField,
    /// No scan within the LiDAR timeout.
    LidarTimeout,
    /// A node's heartbeat stopped.
    HeartbeatLost,
    /// A node rebooted (boot-up message) during operation.
    NodeRebooted,
    /// A node left NMT Operational.
    NodeNotOperational,
    /// A drive reported a fault (statusword or EMCY).
    DriveFault,
    /// Drive feedback missing beyond the extrapolation budget.
    StaleFeedback,
    /// No valid arm state within the serial timeout.
    SerialTimeout,
    /// The arm reported a fault.
    ArmFault,
    /// The arm refused a command (NAK).
    ArmRejected,
    /// A reliable arm command was never acknowledged.
    ArmCommandFailed,
    /// Arm joints too far from the command.
    TrackingError,
    /// No IK solution / joint jump on a Cartesian path.
    IkFailure,
    /// A cycle ran later than the configured limit.
    LateCycle,
    /// Bring-up did not finish in time.
    BringupTimeout,
    /// An SDO transfer failed during configuration.
    SdoFailure,
    /// A node is not the expected device type.
    BadDevice,
    /// A computed command was not finite.
    BadCommand,
    /// The stop did not complete within its cycle bound.
    StopOverrun,
    /// The CAN controller went bus off (error frame).
    CanBusOff,
}

/// Number of fault kinds.
pub const FAULT_KINDS: usize = 21;

impl Fault {
    /// All kinds, in index order.
    pub const ALL: [Fault; FAULT_KINDS] = [
        Fault::EStop,
        Fault::ProtectiveField,
        Fault::LidarTimeout,
        Fault::HeartbeatLost,
        Fault::NodeRebooted,
        Fault::NodeNotOperational,
        Fault::DriveFault,
        Fault::StaleFeedback,
        Fault::SerialTimeout,
        Fault::ArmFault,
        Fault::ArmRejected,
        Fault::ArmCommandFailed,
        Fault::TrackingError,
        Fault::IkFailure,
        Fault::LateCycle,
        Fault::BringupTimeout,
        Fault::SdoFailure,
        Fault::BadDevice,
        Fault::BadCommand,
        Fault::StopOverrun,
        Fault::CanBusOff,
    ];

    /// Index into [`Fault::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// Kinds of bad input, counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BadInput {
    /// A datagram/frame that is not a valid CAN data frame.
    MalformedCanFrame,
    /// A CANopen message from a node id not in the configuration.
    UnexpectedNode,
    /// A known COB-ID with a wrong length or value.
    BadCanPayload,
    /// An SDO response that belongs to no transfer.
    StraySdo,
    /// An SDO abort received.
    SdoAbort,
    /// A frame type the master does not use (extended id, RTR, unknown COB).
    IgnoredCan,
    /// A serial frame with a bad CRC.
    SerialCrc,
    /// A serial frame with bad framing/length/type.
    SerialFraming,
    /// A valid serial frame that makes no sense here (e.g. a host message).
    SerialUnexpected,
    /// A serial read error.
    SerialIo,
    /// A LiDAR datagram that does not decode.
    BadLidar,
    /// A CAN send failure.
    CanSendError,
    /// A CAN receive error.
    CanRecvError,
    /// Frames dropped because a per-cycle input buffer was full.
    InputOverflow,
    /// A control-socket command that does not parse.
    BadCommand,
    /// An error frame from the CAN controller (detail: class bits).
    CanErrorFrame,
}

/// Number of bad-input kinds.
pub const BAD_KINDS: usize = 16;

impl BadInput {
    /// All kinds, in index order.
    pub const ALL: [BadInput; BAD_KINDS] = [
        BadInput::MalformedCanFrame,
        BadInput::UnexpectedNode,
        BadInput::BadCanPayload,
        BadInput::StraySdo,
        BadInput::SdoAbort,
        BadInput::IgnoredCan,
        BadInput::SerialCrc,
        BadInput::SerialFraming,
        BadInput::SerialUnexpected,
        BadInput::SerialIo,
        BadInput::BadLidar,
        BadInput::CanSendError,
        BadInput::CanRecvError,
        BadInput::InputOverflow,
        BadInput::BadCommand,
        BadInput::CanErrorFrame,
    ];
}

/// Per-kind counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    counts: [u64; BAD_KINDS],
}

impl Counters {
    /// The count for a kind.
    pub fn get(&self, k: BadInput) -> u64 {
        self.counts[k as usize]
    }

    /// (kind, count) for every non-zero kind.
    pub fn nonzero(&self) -> impl Iterator<Item = (BadInput, u64)> + '_ {
        BadInput::ALL
            .iter()
            .map(|k| (*k, self.counts[*k as usize]))
            .filter(|(_, c)| *c > 0)
    }
}

/// A latched fault's record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct FaultRecord {
    /// Kind.
    pub fault: Fault,
    /// Cycle that detected it.
    pub cycle: u64,
    /// Detail (node id, error code, ...).
    pub detail: u32,
}

/// Something worth logging.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// A fault was latched.
    FaultLatched(FaultRecord),
    /// First occurrence of a bad-input kind (detail: id/code).
    BadInputFirst(BadInput, u32),
    /// Lifecycle milestone (static text) with a detail value.
    Milestone(&'static str, u32),
    /// A device name read over SDO.
    DeviceName {
        /// Node.
        node: u8,
        /// Name bytes.
        name: [u8; 32],
        /// Valid length.
        len: u8,
    },
    /// An EMCY message.
    Emcy {
        /// Node.
        node: u8,
        /// Error code.
        code: u16,
    },
    /// The controlled stop reached standstill after this many cycles.
    StopComplete(u64),
    /// Faults cleared by a reset.
    FaultsCleared,
    /// A reset was refused because this fault's cause persists.
    ResetRefused(Fault),
    /// A mission step started.
    StepStarted(u32),
    /// A mission step finished.
    StepDone(u32),
    /// At a station the tracker put the base this far from odometry
    /// (mm, mm, mrad) and odometry took the tracker's pose.
    BaseLocalised {
        /// Step.
        step: u32,
        /// Correction along world x, mm.
        dx_mm: i32,
        /// Correction along world y, mm.
        dy_mm: i32,
        /// Heading correction, mrad.
        dtheta_mrad: i32,
    },
    /// The tracker's base pose was further from odometry than
    /// `sensors.tracker.localise_max_correction_m`: not taken (a wrong
    /// hand-eye or tracker placement must not teleport the base).
    BaseLocalisationRejected {
        /// Step.
        step: u32,
        /// The distance, mm.
        distance_mm: i32,
    },
}

impl core::fmt::Display for Event {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::FaultLatched(r) => write!(
                f,
                "FAULT latched: {:?} (detail 0x{:x}) at cycle {}",
                r.fault, r.detail, r.cycle
            ),
            Self::BadInputFirst(k, d) => write!(
                f,
                "bad input {k:?} (0x{d:x}); further ones are only counted"
            ),
            Self::Milestone(m, d) => write!(f, "{m} ({d})"),
            Self::BaseLocalised {
                step,
                dx_mm,
                dy_mm,
                dtheta_mrad,
            } => write!(
                f,
                "step {step}: base localised from the tracker, odometry corrected by ({dx_mm} mm, {dy_mm} mm, {dtheta_mrad} mrad)"
            ),
            Self::BaseLocalisationRejected { step, distance_mm } => write!(
                f,
                "step {step}: the tracker puts the base {distance_mm} mm from odometry, beyond the limit: not taken"
            ),
            Self::DeviceName { node, name, len } => {
                write!(
                    f,
                    "node {node}: device name {:?}",
                    String::from_utf8_lossy(&name[..usize::from(*len).min(32)])
                )
            }
            Self::Emcy { node, code } => {
                write!(f, "EMCY from node {node}: error code 0x{code:04x}")
            }
            Self::StopComplete(c) => write!(f, "controlled stop complete after {c} cycles"),
            Self::FaultsCleared => write!(f, "faults cleared by reset"),
            Self::ResetRefused(k) => write!(f, "reset refused: cause of {k:?} persists"),
            Self::StepStarted(i) => write!(f, "mission step {i} started"),
            Self::StepDone(i) => write!(f, "mission step {i} done"),
        }
    }
}

/// Faults, counters and this cycle's events.
#[derive(Debug, Clone)]
pub struct Report {
    latched: [Option<FaultRecord>; FAULT_KINDS],
    history: HVec<FaultRecord, 32>,
    /// Bad-input counters.
    pub counters: Counters,
    events: HVec<Event, 32>,
    dropped_events: u64,
}

impl Default for Report {
    fn default() -> Self {
        Self::new()
    }
}

impl Report {
    /// Empty.
    pub fn new() -> Self {
        Self {
            latched: [None; FAULT_KINDS],
            history: HVec::new(),
            counters: Counters::default(),
            events: HVec::new(),
            dropped_events: 0,
        }
    }

    /// Queues an event (dropped and counted if this cycle's queue is full).
    pub fn event(&mut self, e: Event) {
        if self.events.push(e).is_err() {
            self.dropped_events += 1;
        }
    }

    /// Counts bad input; the first of each kind becomes an event.
    pub fn bad_input(&mut self, kind: BadInput, detail: u32) {
        let c = &mut self.counters.counts[kind as usize];
        *c += 1;
        if *c == 1 {
            self.event(Event::BadInputFirst(kind, detail));
        }
    }

    /// Latches a fault; `true` if it was not latched before.
    pub fn latch(&mut self, fault: Fault, cycle: u64, detail: u32) -> bool {
        let slot = &mut self.latched[fault.index()];
        if slot.is_some() {
            return false;
        }
        let rec = FaultRecord {
            fault,
            cycle,
            detail,
        };
        *slot = Some(rec);
        let _ = self.history.push(rec);
        self.event(Event::FaultLatched(rec));
        true
    }

    /// Whether any fault is latched.
    pub fn any_fault(&self) -> bool {
        self.latched.iter().any(Option::is_some)
    }

    /// Whether this fault is latched.
    pub fn is_latched(&self, f: Fault) -> bool {
        self.latched[f.index()].is_some()
    }

    /// Latched faults.
    pub fn latched(&self) -> impl Iterator<Item = &FaultRecord> {
        self.latched.iter().flatten()
    }

    /// Every fault latched so far (first 32).
    pub fn history(&self) -> &[FaultRecord] {
        &self.history
    }

    /// Clears all latches.
    pub fn clear_faults(&mut self) {
        self.latched = [None; FAULT_KINDS];
        self.event(Event::FaultsCleared);
    }

    /// Takes this cycle's events.
    pub fn take_events(&mut self) -> HVec<Event, 32> {
        core::mem::take(&mut self.events)
    }

    /// Events lost to a full queue.
    pub fn dropped_events(&self) -> u64 {
        self.dropped_events
    }
}
