//! The simulated CAN bus: each frame is one 16-byte Linux `can_frame`
//! datagram on a Unix datagram socket. Each end binds its own path and
//! sends to the peer's path; the simulator hosts every simulated node
//! behind one socket, so the bus is point-to-point between two processes.
//!
//! ```
//! use mobiscan_rt_control::can::{CanBus, sim_bus::SimBus};
//! let dir = tempfile::tempdir().unwrap();
//! let mut bus = SimBus::builder(dir.path().join("rt.sock"), dir.path().join("sim.sock")).create().unwrap();
//! // No simulator yet: sending reports the missing peer, receiving finds nothing.
//! assert!(bus.send(&mobiscan_shared::canopen::sync()).is_err());
//! assert!(bus.recv().unwrap().is_none());
//! ```

use super::{CanBus, OpenError, RecvError, SendError};
use mobiscan_shared::canopen::{CanFrame, LINUX_FRAME_LEN};
use std::io::ErrorKind;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;

/// Builder for [`SimBus`].
#[derive(Debug, Clone)]
pub struct SimBusBuilder {
    local: PathBuf,
    peer: PathBuf,
}

impl SimBusBuilder {
    /// Binds the local socket (replacing a stale one) and creates the bus.
    ///
    /// # Errors
    /// [`OpenError::Io`].
    pub fn create(self) -> Result<SimBus, OpenError> {
        let io = |source| OpenError::Io {
            what: format!("sim bus {}", self.local.display()),
            source,
        };
        if self.local.exists() {
            std::fs::remove_file(&self.local).map_err(io)?;
        }
        let sock = UnixDatagram::bind(&self.local).map_err(io)?;
        sock.set_nonblocking(true).map_err(io)?;
        Ok(SimBus {
            sock,
            peer: self.peer,
            local: self.local,
        })
    }
}

/// One end of the simulated bus.
#[derive(Debug)]
pub struct SimBus {
    sock: UnixDatagram,
    peer: PathBuf,
    local: PathBuf,
}

impl SimBus {
    /// Starts a builder: bind `local`, send to `peer`.
    pub fn builder(local: impl Into<PathBuf>, peer: impl Into<PathBuf>) -> SimBusBuilder {
        SimBusBuilder {
            local: local.into(),
            peer: peer.into(),
        }
    }
}

impl Drop for SimBus {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.local);
    }
}

impl CanBus for SimBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), SendError> {
        let bytes = frame.to_linux_bytes();
        match self.sock.send_to(&bytes, &self.peer) {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == ErrorKind::WouldBlock => Err(SendError::QueueFull),
            Err(e) if matches!(e.kind(), ErrorKind::NotFound | ErrorKind::ConnectionRefused) => {
                Err(SendError::NoPeer)
            }
            Err(e) => Err(SendError::Io(e)),
        }
    }

    fn recv(&mut self) -> Result<Option<CanFrame>, RecvError> {
        // One byte larger than a frame, so oversized datagrams are detected.
        let mut buf = [0u8; LINUX_FRAME_LEN + 1];
        match self.sock.recv(&mut buf) {
            Ok(n) => CanFrame::from_linux_bytes(&buf[..n])
                .map(Some)
                .map_err(RecvError::Malformed),
            Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
            Err(e) => Err(RecvError::Io(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mobiscan_shared::canopen::FrameError;

    #[test]
    fn malformed_datagrams_are_reported_not_fatal() {
        let dir = tempfile::tempdir().unwrap();
        let mut bus = SimBus::builder(dir.path().join("a"), dir.path().join("b"))
            .create()
            .unwrap();
        let raw = UnixDatagram::unbound().unwrap();
        raw.send_to(&[1, 2, 3], dir.path().join("a")).unwrap();
        let mut bad_len = [0u8; 16];
        bad_len[4] = 12;
        raw.send_to(&bad_len, dir.path().join("a")).unwrap();
        raw.send_to(&[0u8; 40], dir.path().join("a")).unwrap();
        assert!(matches!(
            bus.recv(),
            Err(RecvError::Malformed(FrameError::WrongSize(3)))
        ));
        assert!(matches!(
            bus.recv(),
            Err(RecvError::Malformed(FrameError::BadLength(12)))
        ));
        assert!(matches!(
            bus.recv(),
            Err(RecvError::Malformed(FrameError::WrongSize(17)))
        ));
        assert!(bus.recv().unwrap().is_none());
    }
}
