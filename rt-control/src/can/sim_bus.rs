//! The simulated CAN bus: frames travel as 16-byte Linux `can_frame`s on a
//! Unix datagram socket, several per datagram (a datagram is a whole
//! number of `can_frame`s, at most [`MAX_BATCH`]), because Linux queues
//! only `net.unix.max_dgram_qlen` (often 10) datagrams per socket. Frames
//! sent in one write phase go out as one datagram at [`CanBus::flush`].
//! Each end binds its own path and sends to the peer's path; the simulator
//! hosts every simulated node behind one socket, so the bus is
//! point-to-point between two processes.
//!
//! ```
//! use mobiscan_rt_control::can::{CanBus, sim_bus::SimBus};
//! let dir = tempfile::tempdir().unwrap();
//! let mut bus = SimBus::builder(dir.path().join("rt.sock"), dir.path().join("sim.sock")).create().unwrap();
//! // No simulator yet: sending reports the missing peer, receiving finds nothing.
//! bus.send(&mobiscan_shared::canopen::sync()).unwrap();
//! assert_eq!(bus.flush(), 1);
//! assert!(bus.recv().unwrap().is_none());
//! ```

use super::{CanBus, OpenError, RecvError, SendError};
use mobiscan_shared::canopen::{CanFrame, LINUX_FRAME_LEN};
use std::io::ErrorKind;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;

/// Most frames per datagram.
pub const MAX_BATCH: usize = 64;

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
        let io = |cause| OpenError::Io {
            what: format!("sim bus {}", self.local.display()),
            cause,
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
            tx: [0; MAX_BATCH * LINUX_FRAME_LEN],
            tx_frames: 0,
            rx: [0; MAX_BATCH * LINUX_FRAME_LEN + 1],
            rx_len: 0,
            rx_pos: 0,
        })
    }
}

/// One end of the simulated bus.
#[derive(Debug)]
pub struct SimBus {
    sock: UnixDatagram,
    peer: PathBuf,
    local: PathBuf,
    tx: [u8; MAX_BATCH * LINUX_FRAME_LEN],
    tx_frames: usize,
    rx: [u8; MAX_BATCH * LINUX_FRAME_LEN + 1],
    rx_len: usize,
    rx_pos: usize,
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
        if self.tx_frames == MAX_BATCH && self.flush() > 0 {
            return Err(SendError::QueueFull);
        }
        let o = self.tx_frames * LINUX_FRAME_LEN;
        self.tx[o..o + LINUX_FRAME_LEN].copy_from_slice(&frame.to_linux_bytes());
        self.tx_frames += 1;
        Ok(())
    }

    fn flush(&mut self) -> usize {
        let n = core::mem::take(&mut self.tx_frames);
        if n == 0 {
            return 0;
        }
        match self
            .sock
            .send_to(&self.tx[..n * LINUX_FRAME_LEN], &self.peer)
        {
            Ok(_) => 0,
            Err(_) => n,
        }
    }

    fn recv(&mut self) -> Result<Option<CanFrame>, RecvError> {
        if self.rx_pos >= self.rx_len {
            self.rx_pos = 0;
            self.rx_len = 0;
            match self.sock.recv(&mut self.rx) {
                Ok(0) => {
                    return Err(RecvError::Malformed(
                        mobiscan_shared::canopen::FrameError::WrongSize(0),
                    ));
                }
                Ok(n) if n % LINUX_FRAME_LEN != 0 || n > MAX_BATCH * LINUX_FRAME_LEN => {
                    return Err(RecvError::Malformed(
                        mobiscan_shared::canopen::FrameError::WrongSize(n),
                    ));
                }
                Ok(n) => self.rx_len = n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(None),
                Err(e) => return Err(RecvError::Io(e)),
            }
        }
        let o = self.rx_pos;
        self.rx_pos += LINUX_FRAME_LEN;
        CanFrame::from_linux_bytes(&self.rx[o..o + LINUX_FRAME_LEN])
            .map(Some)
            .map_err(RecvError::Malformed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mobiscan_shared::canopen::FrameError;

    #[test]
    fn malformed_datagrams_are_reported_not_fatal() {
        use mobiscan_shared::canopen::{NmtState, heartbeat, sync};
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a");
        let mut bus = SimBus::builder(&a, dir.path().join("b")).create().unwrap();
        let raw = UnixDatagram::unbound().unwrap();
        raw.send_to(&[1, 2, 3], &a).unwrap();
        let mut bad_len = [0u8; 16];
        bad_len[4] = 12;
        raw.send_to(&bad_len, &a).unwrap();
        raw.send_to(&[0u8; 40], &a).unwrap();
        // Two good frames in one datagram.
        let mut two = sync().to_linux_bytes().to_vec();
        two.extend_from_slice(&heartbeat(3, NmtState::Operational).to_linux_bytes());
        raw.send_to(&two, &a).unwrap();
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
            Err(RecvError::Malformed(FrameError::WrongSize(40)))
        ));
        assert_eq!(bus.recv().unwrap().map(|f| f.id), Some(0x080));
        assert_eq!(bus.recv().unwrap().map(|f| f.id), Some(0x703));
        assert!(bus.recv().unwrap().is_none());
    }

    #[test]
    fn a_burst_larger_than_the_socket_queue_arrives_whole() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = SimBus::builder(dir.path().join("a"), dir.path().join("b"))
            .create()
            .unwrap();
        let mut b = SimBus::builder(dir.path().join("b"), dir.path().join("a"))
            .create()
            .unwrap();
        for i in 0..150u16 {
            a.send(&CanFrame::new(0x100 + i, [i as u8; 8], 8)).unwrap();
        }
        assert_eq!(a.flush(), 0);
        let mut got = 0;
        while let Some(f) = b.recv().unwrap() {
            assert_eq!(f.id, 0x100 + got);
            got += 1;
        }
        assert_eq!(got, 150);
    }
}
