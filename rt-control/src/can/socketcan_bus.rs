//! Real SocketCAN backend (the robot). This kernel build has no AF_CAN, so
//! opening fails here with a clear error; the code path is the same
//! CANopen master as on the simulated bus.
//!
//! ```no_run
//! use mobiscan_rt_control::can::{CanBus, socketcan_bus::SocketCanBus};
//! let mut bus = SocketCanBus::builder("can0").create().unwrap();
//! bus.send(&mobiscan_shared::canopen::sync()).unwrap();
//! ```

use super::{CanBus, OpenError, RecvError, SendError};
use mobiscan_shared::canopen::{CanFrame, FrameError};
use socketcan::{CanFrame as ScFrame, EmbeddedFrame, ExtendedId, Id, Socket, StandardId};
use std::io::ErrorKind;

/// Builder for [`SocketCanBus`].
#[derive(Debug, Clone)]
pub struct SocketCanBusBuilder {
    iface: String,
}

impl SocketCanBusBuilder {
    /// Opens the interface in non-blocking mode.
    ///
    /// # Errors
    /// [`OpenError::Io`] (e.g. no such interface, AF_CAN unsupported).
    pub fn create(self) -> Result<SocketCanBus, OpenError> {
        let io = |cause| OpenError::Io {
            what: format!("socketcan {}", self.iface),
            cause,
        };
        let sock = socketcan::CanSocket::open(&self.iface).map_err(io)?;
        sock.set_nonblocking(true).map_err(io)?;
        Ok(SocketCanBus { sock })
    }
}

/// A SocketCAN raw socket.
#[derive(Debug)]
pub struct SocketCanBus {
    sock: socketcan::CanSocket,
}

impl SocketCanBus {
    /// Starts a builder for interface `iface` (e.g. `can0`).
    pub fn builder(iface: &str) -> SocketCanBusBuilder {
        SocketCanBusBuilder {
            iface: iface.to_string(),
        }
    }
}

fn to_socketcan(f: &CanFrame) -> Option<ScFrame> {
    let id: Id = if f.extended {
        Id::Extended(ExtendedId::new(f.id)?)
    } else {
        Id::Standard(StandardId::new(u16::try_from(f.id).ok()?)?)
    };
    if f.rtr {
        ScFrame::new_remote(id, usize::from(f.len))
    } else {
        ScFrame::new(id, f.data())
    }
}

fn from_socketcan(f: &ScFrame) -> Result<CanFrame, FrameError> {
    if let ScFrame::Error(e) = f {
        return Err(FrameError::ErrorFrame(e.error_bits()));
    }
    let (id, extended) = match f.id() {
        Id::Standard(s) => (u32::from(s.as_raw()), false),
        Id::Extended(e) => (e.as_raw(), true),
    };
    let data = f.data();
    if data.len() > 8 {
        return Err(FrameError::BadLength(data.len().min(255) as u8));
    }
    let mut bytes = [0u8; 8];
    bytes[..data.len()].copy_from_slice(data);
    Ok(CanFrame {
        id,
        extended,
        rtr: f.is_remote_frame(),
        len: if f.is_remote_frame() {
            f.dlc().min(8) as u8
        } else {
            data.len() as u8
        },
        bytes,
    })
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), SendError> {
        let Some(f) = to_socketcan(frame) else {
            return Err(SendError::Io(std::io::Error::from(ErrorKind::InvalidInput)));
        };
        match self.sock.write_frame(&f) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == ErrorKind::WouldBlock => Err(SendError::QueueFull),
            Err(e) => Err(SendError::Io(e)),
        }
    }

    fn recv(&mut self) -> Result<Option<CanFrame>, RecvError> {
        match self.sock.read_frame() {
            Ok(f) => from_socketcan(&f).map(Some).map_err(RecvError::Malformed),
            Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
            Err(e) => Err(RecvError::Io(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_conversion_round_trips() {
        let f = CanFrame::try_new(0x601, &[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]).unwrap();
        let sc = to_socketcan(&f).unwrap();
        assert_eq!(from_socketcan(&sc).unwrap(), f);
        let ext = CanFrame {
            id: 0x1234_5678,
            extended: true,
            rtr: false,
            len: 1,
            bytes: [9, 0, 0, 0, 0, 0, 0, 0],
        };
        assert_eq!(from_socketcan(&to_socketcan(&ext).unwrap()).unwrap(), ext);
    }

    #[test]
    fn opening_without_kernel_support_is_an_error_not_a_panic() {
        // On this machine AF_CAN is refused; on a robot "nonexistent0" is absent.
        assert!(SocketCanBus::builder("nonexistent0").create().is_err());
    }
}
