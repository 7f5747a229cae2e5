//! CAN transport: the [`CanBus`] trait and its backends — real SocketCAN
//! ([`socketcan_bus`]), the simulated bus carrying 16-byte Linux
//! `can_frame`s over Unix datagram sockets ([`sim_bus`]), and `candump -L`
//! log replay ([`replay`]). All calls are non-blocking.
//!
//! ```
//! use mobiscan_rt_control::can::{CanBus, sim_bus::SimBus};
//! use mobiscan_shared::canopen::{nmt, NmtCommand};
//! let dir = tempfile::tempdir().unwrap();
//! let mut a = SimBus::builder(dir.path().join("a.sock"), dir.path().join("b.sock")).create().unwrap();
//! let mut b = SimBus::builder(dir.path().join("b.sock"), dir.path().join("a.sock")).create().unwrap();
//! a.send(&nmt(NmtCommand::Start, 0)).unwrap();
//! assert_eq!(a.flush(), 0);
//! assert_eq!(b.recv().unwrap(), Some(nmt(NmtCommand::Start, 0)));
//! assert_eq!(b.recv().unwrap(), None);
//! ```

pub mod replay;
pub mod sim_bus;
pub mod socketcan_bus;

use mobiscan_shared::canopen::{CanFrame, FrameError};

/// Why a send failed.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// The transmit queue is full (would block); the frame was not sent.
    #[error("CAN transmit queue full")]
    QueueFull,
    /// The peer is not there (simulated bus).
    #[error("CAN peer not reachable")]
    NoPeer,
    /// Any other OS error.
    #[error("CAN send failed: {0}")]
    Io(std::io::Error),
}

/// Why a receive failed (the bus stays usable).
#[derive(Debug, thiserror::Error)]
pub enum RecvError {
    /// A datagram or frame that is not a valid classic CAN data frame.
    #[error("malformed CAN frame: {0}")]
    Malformed(FrameError),
    /// An OS error.
    #[error("CAN receive failed: {0}")]
    Io(std::io::Error),
}

/// Why a backend could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// Socket creation/bind failed.
    #[error("cannot open CAN backend {what}: {cause}")]
    Io {
        /// What was being opened.
        what: String,
        /// The OS error (shown in the message, not chained).
        cause: std::io::Error,
    },
    /// A replay log line that does not parse.
    #[error("{file}:{line}: {cause}")]
    Log {
        /// Log file.
        file: String,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        cause: FrameError,
    },
}

/// A non-blocking CAN transport.
pub trait CanBus {
    /// Queues one frame for transmission.
    ///
    /// # Errors
    /// [`SendError`]; the caller counts it and carries on.
    fn send(&mut self, frame: &CanFrame) -> Result<(), SendError>;

    /// Returns the next received frame, `Ok(None)` when none is waiting.
    ///
    /// # Errors
    /// [`RecvError`]; the caller counts it and carries on.
    fn recv(&mut self) -> Result<Option<CanFrame>, RecvError>;

    /// Called at the start of every read phase with the cycle time
    /// (used by log replay to release frames in time order).
    fn begin_cycle(&mut self, _now_ns: u64) {}

    /// Hands queued frames to the transport (end of the write phase).
    /// Returns how many frames could not be sent.
    fn flush(&mut self) -> usize {
        0
    }
}

impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), SendError> {
        (**self).send(frame)
    }
    fn recv(&mut self) -> Result<Option<CanFrame>, RecvError> {
        (**self).recv()
    }
    fn begin_cycle(&mut self, now_ns: u64) {
        (**self).begin_cycle(now_ns);
    }
    fn flush(&mut self) -> usize {
        (**self).flush()
    }
}
