//! Operator commands from processing's operator page to rt-control, over an
//! iceoryx2 request-response service (see `docs/operator.md`).
//!
//! The operator may ask for the mission's status and pause, resume or abort
//! it; starting motion is deliberately not a command. Every request is
//! answered with [`OperatorResponse`]: accepted or refused (with a reason),
//! and rt-control's phase and progress at the time of the answer.
//!
//! Both messages are `repr(C)`, pointer-free and fixed-size (the reason is a
//! NUL-padded byte array), so they live in shared memory as they are; with
//! the `ipc` feature they implement iceoryx2's `ZeroCopySend` and
//! `command_service` opens the service with the QoS both ends must agree on.
//!
//! ```
//! use mobiscan_shared::command::{CommandKind, OperatorRequest, OperatorResponse, phase};
//! let request = OperatorRequest::new(CommandKind::Pause, 7);
//! assert_eq!(request.kind(), Some(CommandKind::Pause));
//! assert_eq!(CommandKind::parse("resume"), Some(CommandKind::Resume));
//! assert_eq!(CommandKind::parse("start"), None);
//! let mut answer = OperatorResponse::refused(7, "no mission is running");
//! answer.phase = phase::DONE;
//! assert!(!answer.is_accepted());
//! assert_eq!(answer.reason(), "no mission is running");
//! assert_eq!(phase::name(answer.phase), "done");
//! ```

#[cfg(feature = "ipc")]
use iceoryx2::prelude::ZeroCopySend;

/// Name of the command service (prefixed by [`PREFIX_ENV`] when set).
pub const SERVICE: &str = "mobiscan/operator/command";

/// Environment variable that prefixes the service name (`PREFIX/name`), the
/// same variable the frame services use, so that several independent
/// rt-control/processing pairs can share one machine.
pub const PREFIX_ENV: &str = "MOBISCAN_IPC_PREFIX";

/// The command service name under the prefix from [`PREFIX_ENV`].
pub fn service_name() -> String {
    match std::env::var(PREFIX_ENV) {
        Ok(p) if !p.is_empty() => format!("{p}/{SERVICE}"),
        _ => SERVICE.to_string(),
    }
}

/// Longest reason text, bytes (UTF-8, NUL-padded).
pub const REASON_LEN: usize = 96;

/// What the operator asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CommandKind {
    /// Report phase and progress; changes nothing.
    Status,
    /// Controlled stop of base and arm along the path, then hold.
    Pause,
    /// Continue a paused mission where it stopped.
    Resume,
    /// Controlled stop; the mission ends.
    Abort,
}

impl CommandKind {
    /// Every kind, in code order.
    pub const ALL: [Self; 4] = [Self::Status, Self::Pause, Self::Resume, Self::Abort];

    /// Wire code.
    pub fn code(self) -> u32 {
        match self {
            Self::Status => 1,
            Self::Pause => 2,
            Self::Resume => 3,
            Self::Abort => 4,
        }
    }

    /// From a wire code; `None` for an unknown one.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.code() == code)
    }

    /// Lower-case name (`pause`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::Status => "status",
            Self::Pause => "pause",
            Self::Resume => "resume",
            Self::Abort => "abort",
        }
    }

    /// From a lower-case name; `None` for anything else (there is no `start`).
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// rt-control's phase codes (the same as `RobotState::phase`).
pub mod phase {
    /// CANopen bring-up.
    pub const BUS_BRINGUP: u32 = 0;
    /// Enabling drives and arm.
    pub const ENABLING: u32 = 1;
    /// Executing the mission.
    pub const RUNNING: u32 = 2;
    /// Mission complete.
    pub const DONE: u32 = 3;
    /// Controlled stop in progress.
    pub const STOPPING: u32 = 4;
    /// Stopped (after a fault or an abort).
    pub const STOPPED: u32 = 5;

    /// Kebab-case name of a phase code (`unknown` for others).
    pub fn name(code: u32) -> &'static str {
        match code {
            BUS_BRINGUP => "bus-bringup",
            ENABLING => "enabling",
            RUNNING => "running",
            DONE => "done",
            STOPPING => "stopping",
            STOPPED => "stopped",
            _ => "unknown",
        }
    }
}

/// Pause state codes ([`OperatorResponse::pause`]). Only a running mission
/// is paused: in any other phase (a fault while held stops the robot, an
/// abort ends the mission) the code is [`pause::NONE`], and a latched fault
/// shows in [`OperatorResponse::faults`].
pub mod pause {
    /// Not paused.
    pub const NONE: u32 = 0;
    /// Pause requested; base and arm are slowing down.
    pub const STOPPING: u32 = 1;
    /// Paused and at rest.
    pub const HELD: u32 = 2;
}

/// A request to rt-control.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct OperatorRequest {
    /// Caller's sequence number, echoed in the response.
    pub seq: u64,
    /// [`CommandKind::code`]; an unknown code is refused.
    pub kind: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

impl OperatorRequest {
    /// A request of `kind` numbered `seq`.
    pub fn new(kind: CommandKind, seq: u64) -> Self {
        Self {
            seq,
            kind: kind.code(),
            reserved: 0,
        }
    }

    /// The kind, `None` when the code is unknown.
    pub fn kind(&self) -> Option<CommandKind> {
        CommandKind::from_code(self.kind)
    }
}

/// rt-control's answer.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct OperatorResponse {
    /// The request's sequence number.
    pub seq: u64,
    /// Control cycles run so far.
    pub cycles: u64,
    /// Cycles that started a period or more late.
    pub overruns: u64,
    /// Time since the mission started running, s (0 before); the clock
    /// stops when the mission leaves `running` (done, stopped).
    pub mission_s: f64,
    /// Of `mission_s`, the time spent paused (stopping or held), s: time
    /// remaining is estimated from `mission_s - paused_s`.
    pub paused_s: f64,
    /// `world_from_base` from odometry: x, y (m), theta (rad).
    pub world_from_base: [f64; 3],
    /// 1 accepted, 0 refused.
    pub accepted: u32,
    /// [`phase`] code.
    pub phase: u32,
    /// [`pause`] code.
    pub pause: u32,
    /// Mission steps completed.
    pub steps_done: u32,
    /// Mission steps in total.
    pub steps_total: u32,
    /// Faults currently latched.
    pub faults: u32,
    /// Why it was refused (or what was done), UTF-8, NUL-padded.
    pub reason: [u8; REASON_LEN],
}

impl Default for OperatorResponse {
    fn default() -> Self {
        Self {
            seq: 0,
            cycles: 0,
            overruns: 0,
            mission_s: 0.0,
            paused_s: 0.0,
            world_from_base: [0.0; 3],
            accepted: 0,
            phase: phase::BUS_BRINGUP,
            pause: pause::NONE,
            steps_done: 0,
            steps_total: 0,
            faults: 0,
            reason: [0; REASON_LEN],
        }
    }
}

impl OperatorResponse {
    /// An accepted answer to `seq` with `note`.
    pub fn accepted(seq: u64, note: &str) -> Self {
        let mut r = Self {
            seq,
            accepted: 1,
            ..Self::default()
        };
        r.set_reason(note);
        r
    }

    /// A refused answer to `seq` with `reason`.
    pub fn refused(seq: u64, reason: &str) -> Self {
        let mut r = Self {
            seq,
            ..Self::default()
        };
        r.set_reason(reason);
        r
    }

    /// Whether the command was accepted.
    pub fn is_accepted(&self) -> bool {
        self.accepted != 0
    }

    /// Whether rt-control has faults latched (it then stops, or has
    /// stopped, whatever the pause state was).
    pub fn is_faulted(&self) -> bool {
        self.faults > 0
    }

    /// Time the mission has been moving (not paused), s.
    pub fn active_s(&self) -> f64 {
        (self.mission_s - self.paused_s).max(0.0)
    }

    /// Stores `text`, cut at a character boundary to [`REASON_LEN`] bytes.
    pub fn set_reason(&mut self, text: &str) {
        let mut n = text.len().min(REASON_LEN);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        self.reason = [0; REASON_LEN];
        self.reason[..n].copy_from_slice(&text.as_bytes()[..n]);
    }

    /// The reason text (up to the first NUL; invalid UTF-8 is cut off).
    pub fn reason(&self) -> &str {
        let end = self
            .reason
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(REASON_LEN);
        match core::str::from_utf8(&self.reason[..end]) {
            Ok(s) => s,
            Err(e) => core::str::from_utf8(&self.reason[..e.valid_up_to()]).unwrap_or_default(),
        }
    }
}

/// The command service's port factory.
#[cfg(feature = "ipc")]
pub type CommandService = iceoryx2::service::port_factory::request_response::PortFactory<
    crate::ipc::Ipc,
    OperatorRequest,
    (),
    OperatorResponse,
    (),
>;

/// Opens or creates the command service `name` (normally [`service_name`])
/// with the QoS both ends agree on: one server (rt-control), a few clients,
/// a few requests in flight per client.
///
/// # Errors
/// [`crate::ipc::IpcOpenError::Service`].
#[cfg(feature = "ipc")]
pub fn command_service(
    node: &iceoryx2::node::Node<crate::ipc::Ipc>,
    name: &str,
) -> Result<CommandService, crate::ipc::IpcOpenError> {
    let err = |msg: String| crate::ipc::IpcOpenError::Service {
        name: name.to_string(),
        msg,
    };
    let service_name =
        iceoryx2::prelude::ServiceName::new(name).map_err(|e| err(format!("{e:?}")))?;
    node.service_builder(&service_name)
        .request_response::<OperatorRequest, OperatorResponse>()
        .max_servers(1)
        .max_clients(8)
        .max_nodes(16)
        .max_active_requests_per_client(4)
        .max_response_buffer_size(4)
        .open_or_create()
        .map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_unknown_is_none() {
        for k in CommandKind::ALL {
            assert_eq!(CommandKind::from_code(k.code()), Some(k));
            assert_eq!(CommandKind::parse(k.name()), Some(k));
        }
        assert_eq!(CommandKind::from_code(0), None);
        assert_eq!(CommandKind::from_code(99), None);
        assert_eq!(CommandKind::parse("start"), None);
        assert_eq!(OperatorRequest::default().kind(), None);
    }

    #[test]
    fn reason_is_cut_at_a_character_boundary() {
        let long = "é".repeat(REASON_LEN);
        let r = OperatorResponse::refused(1, &long);
        assert_eq!(r.reason().len(), REASON_LEN);
        assert!(r.reason().chars().all(|c| c == 'é'));
        let mut bad = OperatorResponse::default();
        bad.reason[0] = b'o';
        bad.reason[1] = b'k';
        bad.reason[2] = 0xFF;
        assert_eq!(bad.reason(), "ok");
    }

    #[test]
    fn phase_names() {
        assert_eq!(phase::name(phase::RUNNING), "running");
        assert_eq!(phase::name(42), "unknown");
    }
}
