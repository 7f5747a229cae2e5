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
use mobiscan_shared::canopen::{CanFrame, FrameError, can_err};
use socketcan::{
    CanFrame as ScFrame, EmbeddedFrame, ExtendedId, Id, Socket, SocketOptions, StandardId,
};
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
        for option in socket_options() {
            sock.set_socket_option_bytes(option.level, option.name, &option.value)
                .map_err(io)?;
        }
        Ok(SocketCanBus { sock })
    }
}

/// The error classes the kernel is asked to deliver as error frames. A raw
/// socket reports none by default (`CAN_RAW_ERR_FILTER` is 0), so without
/// this mask a bus-off would only show as the drives' heartbeats timing out.
/// Arbitration loss and transceiver status are left out: the first is
/// normal traffic on a shared bus, the second is not reported by most
/// controllers.
pub const REPORTED_ERRORS: u32 = can_err::TX_TIMEOUT
    | can_err::CRTL
    | can_err::PROT
    | can_err::ACK
    | can_err::BUSOFF
    | can_err::BUSERROR
    | can_err::RESTARTED;

/// `SOL_CAN_RAW` (`SOL_CAN_BASE + CAN_RAW`, `linux/can/raw.h`).
const SOL_CAN_RAW: i32 = 100 + 1;
/// `CAN_RAW_ERR_FILTER` (`linux/can/raw.h`).
const CAN_RAW_ERR_FILTER: i32 = 2;

/// One `setsockopt` the backend applies after opening.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SocketOption {
    /// Option level (`SOL_CAN_RAW`).
    pub level: i32,
    /// Option name.
    pub name: i32,
    /// The option's bytes, as the kernel reads them.
    pub value: Vec<u8>,
}

/// The socket options every [`SocketCanBus`] is opened with: the error
/// mask ([`REPORTED_ERRORS`]). Data frames keep the kernel's default
/// accept-all filter.
pub fn socket_options() -> [SocketOption; 1] {
    [SocketOption {
        level: SOL_CAN_RAW,
        name: CAN_RAW_ERR_FILTER,
        // `can_err_mask_t` is a u32 in host byte order.
        value: REPORTED_ERRORS.to_ne_bytes().to_vec(),
    }]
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

    /// The kernel's view of the option: level 101 (`SOL_CAN_RAW`), name 2
    /// (`CAN_RAW_ERR_FILTER`), a 4-byte mask with the `can/error.h` class
    /// bits for tx timeout, controller, protocol, no-ack, bus-off, bus
    /// error and restarted.
    #[test]
    fn the_error_mask_asks_for_bus_off_and_the_controller_problems() {
        let [option] = socket_options();
        assert_eq!(
            (option.level, option.name),
            (libc::SOL_CAN_BASE + libc::CAN_RAW, libc::CAN_RAW_ERR_FILTER)
        );
        assert_eq!(option.value, 0x0000_01EDu32.to_ne_bytes().to_vec());
        assert_eq!(REPORTED_ERRORS & can_err::LOSTARB, 0);
    }

    /// Byte-exact error frames as the kernel's drivers send them
    /// (`linux/can/error.h`: id word `CAN_ERR_FLAG | class`, dlc
    /// `CAN_ERR_DLC` = 8, details in the data bytes), decoded the way the
    /// simulated bus decodes its datagrams.
    #[test]
    fn kernel_error_frames_decode_like_the_simulated_bus() {
        let kernel_frame = |id_word: u32, data: [u8; 8]| {
            let mut raw = [0u8; 16];
            raw[..4].copy_from_slice(&id_word.to_le_bytes());
            raw[4] = 8;
            raw[8..].copy_from_slice(&data);
            raw
        };
        let cases = [
            // Bus off (can_bus_off() in drivers/net/can/dev).
            (0x2000_0040, [0; 8], can_err::BUSOFF),
            // Controller: tx error passive (CAN_ERR_CRTL_TX_PASSIVE 0x20 in
            // data[1]), error counters in data[6..8].
            (0x2000_0004, [0, 0x20, 0, 0, 0, 0, 128, 0], can_err::CRTL),
            // Protocol violation on the bus: bit-stuffing error (0x04) in
            // data[2], location ID bits 28-21 (0x03) in data[3].
            (
                0x2000_0088,
                [0, 0, 0x04, 0x03, 0, 0, 0, 0],
                can_err::PROT | can_err::BUSERROR,
            ),
            // No acknowledgement.
            (0x2000_0020, [0; 8], can_err::ACK),
            // Restarted after bus-off.
            (0x2000_0100, [0; 8], can_err::RESTARTED),
        ];
        for (id_word, data, class) in cases {
            let raw = kernel_frame(id_word, data);
            let simulated = CanFrame::from_linux_bytes(&raw);
            let mut c = socketcan::frame::can_frame_default();
            c.can_id = id_word;
            c.can_dlc = 8;
            c.data = data;
            let real = from_socketcan(&ScFrame::from(c));
            assert_eq!(
                simulated,
                Err(FrameError::ErrorFrame(class)),
                "{id_word:#x}"
            );
            assert_eq!(real, simulated, "{id_word:#x}");
            assert_eq!(class & !REPORTED_ERRORS, 0, "{id_word:#x} is not asked for");
        }
    }

    #[test]
    fn opening_without_kernel_support_is_an_error_not_a_panic() {
        // On this machine AF_CAN is refused; on a robot "nonexistent0" is absent.
        assert!(SocketCanBus::builder("nonexistent0").create().is_err());
    }
}
