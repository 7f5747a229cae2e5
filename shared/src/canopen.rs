//! CAN frames and CANopen (CiA 301) / CiA 402 codecs shared by the master
//! (rt-control) and the simulated drives (sim).
//!
//! Byte layouts follow CiA 301: COB-IDs from the pre-defined connection set
//! (function code << 7 | node id), little-endian multi-byte values,
//! SDO command specifiers in bits 7..5 of byte 0. A [`CanFrame`] converts
//! to and from the 16-byte Linux `struct can_frame` (`can_id` u32 in host
//! byte order — little-endian on every target we run — `len`, 3 pad/reserved
//! bytes, 8 data bytes), the layout carried by the simulated bus.
//!
//! ```
//! use mobiscan_shared::canopen::{nmt, CanFrame, NmtCommand};
//! let f = nmt(NmtCommand::Start, 0);
//! assert_eq!((f.id, f.data()), (0x000, &[0x01, 0x00][..]));
//! let bytes = f.to_linux_bytes();
//! assert_eq!(CanFrame::from_linux_bytes(&bytes), Ok(f));
//! ```

/// Extended-frame flag in a Linux `can_id`.
pub const CAN_EFF_FLAG: u32 = 0x8000_0000;
/// Remote-transmission-request flag in a Linux `can_id`.
pub const CAN_RTR_FLAG: u32 = 0x4000_0000;
/// Error-frame flag in a Linux `can_id`.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// Size of a Linux `struct can_frame`.
pub const LINUX_FRAME_LEN: usize = 16;

/// Error classes of a Linux CAN error frame (`linux/can/error.h`): the bits
/// beside [`CAN_ERR_FLAG`] in its `can_id`, as carried by
/// [`FrameError::ErrorFrame`].
pub mod can_err {
    /// Mask of the class bits in the `can_id` (`CAN_ERR_MASK`).
    pub const MASK: u32 = 0x1FFF_FFFF;
    /// Transmission timed out (`CAN_ERR_TX_TIMEOUT`).
    pub const TX_TIMEOUT: u32 = 0x0001;
    /// Arbitration lost (`CAN_ERR_LOSTARB`).
    pub const LOSTARB: u32 = 0x0002;
    /// Controller problems, e.g. error passive (`CAN_ERR_CRTL`).
    pub const CRTL: u32 = 0x0004;
    /// Protocol violations (`CAN_ERR_PROT`).
    pub const PROT: u32 = 0x0008;
    /// Transceiver status (`CAN_ERR_TRX`).
    pub const TRX: u32 = 0x0010;
    /// No acknowledgement on transmission (`CAN_ERR_ACK`).
    pub const ACK: u32 = 0x0020;
    /// Bus off: the controller has left the bus (`CAN_ERR_BUSOFF`).
    pub const BUSOFF: u32 = 0x0040;
    /// Bus error (`CAN_ERR_BUSERROR`).
    pub const BUSERROR: u32 = 0x0080;
    /// The controller restarted after bus-off (`CAN_ERR_RESTARTED`).
    pub const RESTARTED: u32 = 0x0100;
}

/// A classic CAN frame (up to 8 data bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CanFrame {
    /// Identifier (11 bits, or 29 with `extended`).
    pub id: u32,
    /// 29-bit identifier.
    pub extended: bool,
    /// Remote transmission request.
    pub rtr: bool,
    /// Data length, 0..=8.
    pub len: u8,
    /// Payload; bytes past `len` are zero.
    pub bytes: [u8; 8],
}

/// Why bytes do not form a CAN frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// Not 16 bytes.
    #[error("can_frame must be {LINUX_FRAME_LEN} bytes, got {0}")]
    WrongSize(usize),
    /// Length field above 8.
    #[error("can_frame length {0} > 8")]
    BadLength(u8),
    /// An identifier that does not fit its format.
    #[error("CAN identifier 0x{0:x} out of range")]
    BadId(u32),
    /// An error frame (not data), with its error class bits ([`can_err`]).
    #[error("CAN error frame (class 0x{0:x})")]
    ErrorFrame(u32),
    /// A candump line that does not parse.
    #[error("malformed candump line")]
    BadCandump,
}

impl CanFrame {
    /// A standard-id data frame. Data longer than 8 bytes is an error.
    ///
    /// # Errors
    /// [`FrameError::BadLength`], [`FrameError::BadId`].
    pub fn try_new(id: u32, data: &[u8]) -> Result<Self, FrameError> {
        if data.len() > 8 {
            return Err(FrameError::BadLength(data.len().min(255) as u8));
        }
        if id > 0x7FF {
            return Err(FrameError::BadId(id));
        }
        let mut bytes = [0u8; 8];
        bytes[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            extended: false,
            rtr: false,
            len: data.len() as u8,
            bytes,
        })
    }

    /// Builds a standard frame from an 8-byte array and a length (clamped to 8)
    /// and an 11-bit id (masked). Never fails; for codecs with known sizes.
    pub fn new(id: u16, bytes: [u8; 8], len: u8) -> Self {
        let len = len.min(8);
        let mut b = [0u8; 8];
        b[..len as usize].copy_from_slice(&bytes[..len as usize]);
        Self {
            id: u32::from(id & 0x7FF),
            extended: false,
            rtr: false,
            len,
            bytes: b,
        }
    }

    /// The payload.
    pub fn data(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len.min(8))]
    }

    /// The 16-byte Linux `can_frame`.
    pub fn to_linux_bytes(&self) -> [u8; LINUX_FRAME_LEN] {
        let mut id = self.id;
        if self.extended {
            id |= CAN_EFF_FLAG;
        }
        if self.rtr {
            id |= CAN_RTR_FLAG;
        }
        let mut out = [0u8; LINUX_FRAME_LEN];
        out[..4].copy_from_slice(&id.to_le_bytes());
        out[4] = self.len;
        out[8..16].copy_from_slice(&self.bytes);
        out
    }

    /// Parses a 16-byte Linux `can_frame`.
    ///
    /// # Errors
    /// Wrong size, length > 8, error frames, ids out of range.
    pub fn from_linux_bytes(b: &[u8]) -> Result<Self, FrameError> {
        if b.len() != LINUX_FRAME_LEN {
            return Err(FrameError::WrongSize(b.len()));
        }
        let raw = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        if raw & CAN_ERR_FLAG != 0 {
            return Err(FrameError::ErrorFrame(raw & can_err::MASK));
        }
        let extended = raw & CAN_EFF_FLAG != 0;
        let rtr = raw & CAN_RTR_FLAG != 0;
        let id = raw & 0x1FFF_FFFF;
        if !extended && id > 0x7FF {
            return Err(FrameError::BadId(id));
        }
        let len = b[4];
        if len > 8 {
            return Err(FrameError::BadLength(len));
        }
        let mut bytes = [0u8; 8];
        bytes[..usize::from(len)].copy_from_slice(&b[8..8 + usize::from(len)]);
        Ok(Self {
            id,
            extended,
            rtr,
            len,
            bytes,
        })
    }

    /// Formats the `id#data` part of a `candump -L` line into `out`
    /// (returns the length). `out` must hold 30 bytes.
    pub fn write_candump(&self, out: &mut [u8]) -> Option<usize> {
        const HEX: &[u8; 16] = b"0123456789ABCDEF";
        let mut n = 0usize;
        let digits = if self.extended { 8 } else { 3 };
        if out.len() < digits + 2 + 16 {
            return None;
        }
        for i in (0..digits).rev() {
            out[n] = HEX[((self.id >> (4 * i)) & 0xF) as usize];
            n += 1;
        }
        out[n] = b'#';
        n += 1;
        if self.rtr {
            out[n] = b'R';
            return Some(n + 1);
        }
        for &byte in self.data() {
            out[n] = HEX[usize::from(byte >> 4)];
            out[n + 1] = HEX[usize::from(byte & 0xF)];
            n += 2;
        }
        Some(n)
    }

    /// Parses a `candump -L` line: `(SECONDS.MICROS) IFACE ID#DATA`.
    /// Returns the timestamp in microseconds and the frame.
    ///
    /// # Errors
    /// [`FrameError::BadCandump`] and id/length errors.
    pub fn parse_candump_line(line: &str) -> Result<(u64, Self), FrameError> {
        let mut parts = line.split_whitespace();
        let stamp = parts.next().ok_or(FrameError::BadCandump)?;
        let _iface = parts.next().ok_or(FrameError::BadCandump)?;
        let frame = parts.next().ok_or(FrameError::BadCandump)?;
        let stamp = stamp
            .strip_prefix('(')
            .and_then(|s| s.strip_suffix(')'))
            .ok_or(FrameError::BadCandump)?;
        let (secs, micros) = stamp.split_once('.').ok_or(FrameError::BadCandump)?;
        let secs: u64 = secs.parse().map_err(|_| FrameError::BadCandump)?;
        if micros.len() != 6 {
            return Err(FrameError::BadCandump);
        }
        let micros: u64 = micros.parse().map_err(|_| FrameError::BadCandump)?;
        let t_us = secs
            .checked_mul(1_000_000)
            .and_then(|s| s.checked_add(micros))
            .ok_or(FrameError::BadCandump)?;
        let (id_s, data_s) = frame.split_once('#').ok_or(FrameError::BadCandump)?;
        if data_s.starts_with('#') {
            // CAN FD (`##`) is not classic CAN.
            return Err(FrameError::BadCandump);
        }
        let id = u32::from_str_radix(id_s, 16).map_err(|_| FrameError::BadCandump)?;
        let extended = id_s.len() == 8;
        if !extended && id_s.len() != 3 {
            return Err(FrameError::BadCandump);
        }
        if (!extended && id > 0x7FF) || id > 0x1FFF_FFFF {
            return Err(FrameError::BadId(id));
        }
        let mut f = Self {
            id,
            extended,
            ..Self::default()
        };
        if data_s.starts_with('R') {
            f.rtr = true;
            return Ok((t_us, f));
        }
        if data_s.len() % 2 != 0 || data_s.len() > 16 {
            return Err(FrameError::BadCandump);
        }
        for (i, pair) in data_s.as_bytes().chunks_exact(2).enumerate() {
            let s = core::str::from_utf8(pair).map_err(|_| FrameError::BadCandump)?;
            f.bytes[i] = u8::from_str_radix(s, 16).map_err(|_| FrameError::BadCandump)?;
        }
        f.len = (data_s.len() / 2) as u8;
        Ok((t_us, f))
    }
}

/// Highest CANopen node id.
pub const MAX_NODE_ID: u8 = 127;

/// COB-ID base values of the pre-defined connection set.
pub mod cob {
    /// NMT module control.
    pub const NMT: u16 = 0x000;
    /// SYNC.
    pub const SYNC: u16 = 0x080;
    /// EMCY base (+ node id).
    pub const EMCY: u16 = 0x080;
    /// TPDO1..4 bases (+ node id).
    pub const TPDO: [u16; 4] = [0x180, 0x280, 0x380, 0x480];
    /// RPDO1..4 bases (+ node id).
    pub const RPDO: [u16; 4] = [0x200, 0x300, 0x400, 0x500];
    /// SDO server → client (+ node id).
    pub const SDO_TX: u16 = 0x580;
    /// SDO client → server (+ node id).
    pub const SDO_RX: u16 = 0x600;
    /// NMT error control / heartbeat (+ node id).
    pub const HEARTBEAT: u16 = 0x700;
}

/// What a standard COB-ID means in the pre-defined connection set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CobKind {
    /// NMT command.
    Nmt,
    /// SYNC.
    Sync,
    /// Emergency from a node.
    Emcy(u8),
    /// Transmit PDO `n` (0-based) from a node.
    Tpdo(u8, u8),
    /// Receive PDO `n` (0-based) to a node.
    Rpdo(u8, u8),
    /// SDO response from a node (server → client).
    SdoTx(u8),
    /// SDO request to a node (client → server).
    SdoRx(u8),
    /// Heartbeat / boot-up from a node.
    Heartbeat(u8),
    /// Anything else.
    Other,
}

/// Classifies a standard 11-bit COB-ID.
pub fn classify(id: u32) -> CobKind {
    if id > 0x7FF {
        return CobKind::Other;
    }
    let func = (id >> 7) as u16;
    let node = (id & 0x7F) as u8;
    match (func, node) {
        (0, 0) => CobKind::Nmt,
        (1, 0) => CobKind::Sync,
        (1, n) => CobKind::Emcy(n),
        (3, n) if n != 0 => CobKind::Tpdo(0, n),
        (4, n) if n != 0 => CobKind::Rpdo(0, n),
        (5, n) if n != 0 => CobKind::Tpdo(1, n),
        (6, n) if n != 0 => CobKind::Rpdo(1, n),
        (7, n) if n != 0 => CobKind::Tpdo(2, n),
        (8, n) if n != 0 => CobKind::Rpdo(2, n),
        (9, n) if n != 0 => CobKind::Tpdo(3, n),
        (10, n) if n != 0 => CobKind::Rpdo(3, n),
        (11, n) if n != 0 => CobKind::SdoTx(n),
        (12, n) if n != 0 => CobKind::SdoRx(n),
        (14, n) if n != 0 => CobKind::Heartbeat(n),
        _ => CobKind::Other,
    }
}

/// NMT command specifiers (CiA 301 §7.2.8.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtCommand {
    /// Start remote node → Operational.
    Start = 0x01,
    /// Stop remote node → Stopped.
    Stop = 0x02,
    /// Enter Pre-operational.
    EnterPreOperational = 0x80,
    /// Reset node (application).
    ResetNode = 0x81,
    /// Reset communication.
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// Decodes a command specifier.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0x01 => Some(Self::Start),
            0x02 => Some(Self::Stop),
            0x80 => Some(Self::EnterPreOperational),
            0x81 => Some(Self::ResetNode),
            0x82 => Some(Self::ResetCommunication),
            _ => None,
        }
    }
}

/// An NMT frame addressed to `node` (0 = all nodes).
pub fn nmt(cmd: NmtCommand, node: u8) -> CanFrame {
    CanFrame::new(cob::NMT, [cmd as u8, node, 0, 0, 0, 0, 0, 0], 2)
}

/// Parses an NMT frame into (command, node).
pub fn parse_nmt(f: &CanFrame) -> Option<(NmtCommand, u8)> {
    if f.id != u32::from(cob::NMT) || f.len != 2 || f.rtr {
        return None;
    }
    Some((NmtCommand::from_u8(f.bytes[0])?, f.bytes[1]))
}

/// A SYNC frame without counter.
pub fn sync() -> CanFrame {
    CanFrame::new(cob::SYNC, [0; 8], 0)
}

/// NMT states as reported in heartbeat messages (CiA 301 §7.2.8.3.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtState {
    /// Boot-up message.
    BootUp = 0x00,
    /// Stopped.
    Stopped = 0x04,
    /// Operational.
    Operational = 0x05,
    /// Pre-operational.
    PreOperational = 0x7F,
}

impl NmtState {
    /// Decodes a heartbeat state byte (the toggle bit 7 is ignored).
    pub fn from_u8(v: u8) -> Option<Self> {
        match v & 0x7F {
            0x00 => Some(Self::BootUp),
            0x04 => Some(Self::Stopped),
            0x05 => Some(Self::Operational),
            0x7F => Some(Self::PreOperational),
            _ => None,
        }
    }
}

/// A heartbeat (or boot-up, with [`NmtState::BootUp`]) frame from `node`.
pub fn heartbeat(node: u8, state: NmtState) -> CanFrame {
    CanFrame::new(
        cob::HEARTBEAT + u16::from(node & 0x7F),
        [state as u8, 0, 0, 0, 0, 0, 0, 0],
        1,
    )
}

/// An emergency message (CiA 301 §7.2.7.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Emcy {
    /// Emergency error code (0x0000 = error reset / no error).
    pub error_code: u16,
    /// Error register (object 0x1001).
    pub error_register: u8,
    /// Manufacturer-specific bytes.
    pub vendor: [u8; 5],
}

impl Emcy {
    /// Encodes an EMCY frame from `node`.
    pub fn to_frame(&self, node: u8) -> CanFrame {
        let mut b = [0u8; 8];
        b[..2].copy_from_slice(&self.error_code.to_le_bytes());
        b[2] = self.error_register;
        b[3..8].copy_from_slice(&self.vendor);
        CanFrame::new(cob::EMCY + u16::from(node & 0x7F), b, 8)
    }

    /// Decodes an EMCY payload (must be 8 bytes).
    pub fn parse(f: &CanFrame) -> Option<Self> {
        if f.len != 8 || f.rtr {
            return None;
        }
        let b = &f.bytes;
        Some(Self {
            error_code: u16::from_le_bytes([b[0], b[1]]),
            error_register: b[2],
            vendor: [b[3], b[4], b[5], b[6], b[7]],
        })
    }
}

/// SDO abort codes used here (CiA 301 §7.2.4.3.17).
pub mod abort {
    /// Toggle bit not alternated.
    pub const TOGGLE: u32 = 0x0503_0000;
    /// SDO protocol timed out.
    pub const TIMEOUT: u32 = 0x0504_0000;
    /// Client/server command specifier not valid or unknown.
    pub const BAD_COMMAND: u32 = 0x0504_0001;
    /// Attempt to write a read-only object.
    pub const READ_ONLY: u32 = 0x0601_0002;
    /// Object does not exist in the object dictionary.
    pub const NO_OBJECT: u32 = 0x0602_0000;
    /// Object cannot be mapped to the PDO.
    pub const NOT_MAPPABLE: u32 = 0x0604_0041;
    /// Data type does not match, length of service parameter does not match.
    pub const LENGTH_MISMATCH: u32 = 0x0607_0010;
    /// Sub-index does not exist.
    pub const NO_SUBINDEX: u32 = 0x0609_0011;
    /// Invalid value for parameter.
    pub const BAD_VALUE: u32 = 0x0609_0030;
    /// General error.
    pub const GENERAL: u32 = 0x0800_0000;
    /// Data cannot be transferred because of the present device state.
    pub const DEVICE_STATE: u32 = 0x0800_0022;
}

/// A client → server SDO message (sent on 0x600 + node).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoRequest {
    /// Initiate download, expedited: 1..=4 data bytes.
    DownloadExpedited {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Data (first `len` bytes).
        data: [u8; 4],
        /// 1..=4.
        len: u8,
    },
    /// Initiate download, segmented, with size indicated.
    DownloadInitiate {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Total bytes to follow.
        size: u32,
    },
    /// Download segment.
    DownloadSegment {
        /// Toggle bit.
        toggle: bool,
        /// Segment data (first `len` bytes).
        data: [u8; 7],
        /// 0..=7.
        len: u8,
        /// No more segments.
        last: bool,
    },
    /// Initiate upload.
    UploadInitiate {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Upload segment request.
    UploadSegment {
        /// Toggle bit.
        toggle: bool,
    },
    /// Abort transfer.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code.
        code: u32,
    },
}

/// A server → client SDO message (sent on 0x580 + node).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoResponse {
    /// Initiate download response.
    DownloadAck {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Download segment response.
    DownloadSegmentAck {
        /// Toggle bit.
        toggle: bool,
    },
    /// Initiate upload response, expedited (data inside).
    UploadExpedited {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Data (first `len` bytes).
        data: [u8; 4],
        /// 1..=4 (4 when the size is not indicated).
        len: u8,
    },
    /// Initiate upload response, segmented (size indicated).
    UploadInitiate {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Total size in bytes.
        size: u32,
    },
    /// Upload segment response.
    UploadSegment {
        /// Toggle bit.
        toggle: bool,
        /// Segment data (first `len` bytes).
        data: [u8; 7],
        /// 0..=7.
        len: u8,
        /// Last segment.
        last: bool,
    },
    /// Abort transfer.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code.
        code: u32,
    },
}

fn mux(b: &mut [u8; 8], index: u16, sub: u8) {
    b[1..3].copy_from_slice(&index.to_le_bytes());
    b[3] = sub;
}

fn get_mux(b: &[u8; 8]) -> (u16, u8) {
    (u16::from_le_bytes([b[1], b[2]]), b[3])
}

impl SdoRequest {
    /// Encodes the request for `node` (COB-ID 0x600 + node, always 8 bytes).
    pub fn to_frame(&self, node: u8) -> CanFrame {
        let mut b = [0u8; 8];
        match *self {
            Self::DownloadExpedited {
                index,
                sub,
                data,
                len,
            } => {
                let len = len.clamp(1, 4);
                b[0] = 0x20 | ((4 - len) << 2) | 0x03;
                mux(&mut b, index, sub);
                b[4..4 + usize::from(len)].copy_from_slice(&data[..usize::from(len)]);
            }
            Self::DownloadInitiate { index, sub, size } => {
                b[0] = 0x21;
                mux(&mut b, index, sub);
                b[4..8].copy_from_slice(&size.to_le_bytes());
            }
            Self::DownloadSegment {
                toggle,
                data,
                len,
                last,
            } => {
                let len = len.min(7);
                b[0] = (u8::from(toggle) << 4) | ((7 - len) << 1) | u8::from(last);
                b[1..1 + usize::from(len)].copy_from_slice(&data[..usize::from(len)]);
            }
            Self::UploadInitiate { index, sub } => {
                b[0] = 0x40;
                mux(&mut b, index, sub);
            }
            Self::UploadSegment { toggle } => b[0] = 0x60 | (u8::from(toggle) << 4),
            Self::Abort { index, sub, code } => {
                b[0] = 0x80;
                mux(&mut b, index, sub);
                b[4..8].copy_from_slice(&code.to_le_bytes());
            }
        }
        CanFrame::new(cob::SDO_RX + u16::from(node & 0x7F), b, 8)
    }

    /// Decodes a request payload (8 bytes required).
    pub fn parse(f: &CanFrame) -> Option<Self> {
        if f.len != 8 || f.rtr {
            return None;
        }
        let b = &f.bytes;
        let (index, sub) = get_mux(b);
        match b[0] >> 5 {
            0 => {
                let len = 7 - ((b[0] >> 1) & 0x7);
                let mut data = [0u8; 7];
                data[..usize::from(len)].copy_from_slice(&b[1..1 + usize::from(len)]);
                Some(Self::DownloadSegment {
                    toggle: b[0] & 0x10 != 0,
                    data,
                    len,
                    last: b[0] & 0x01 != 0,
                })
            }
            1 => {
                let expedited = b[0] & 0x02 != 0;
                let size_ind = b[0] & 0x01 != 0;
                if expedited {
                    let len = if size_ind { 4 - ((b[0] >> 2) & 0x3) } else { 4 };
                    let mut data = [0u8; 4];
                    data[..usize::from(len)].copy_from_slice(&b[4..4 + usize::from(len)]);
                    Some(Self::DownloadExpedited {
                        index,
                        sub,
                        data,
                        len,
                    })
                } else if size_ind {
                    Some(Self::DownloadInitiate {
                        index,
                        sub,
                        size: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
                    })
                } else {
                    None
                }
            }
            2 => Some(Self::UploadInitiate { index, sub }),
            3 => Some(Self::UploadSegment {
                toggle: b[0] & 0x10 != 0,
            }),
            4 => Some(Self::Abort {
                index,
                sub,
                code: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            }),
            _ => None,
        }
    }
}

impl SdoResponse {
    /// Encodes the response from `node` (COB-ID 0x580 + node, 8 bytes).
    pub fn to_frame(&self, node: u8) -> CanFrame {
        let mut b = [0u8; 8];
        match *self {
            Self::DownloadAck { index, sub } => {
                b[0] = 0x60;
                mux(&mut b, index, sub);
            }
            Self::DownloadSegmentAck { toggle } => b[0] = 0x20 | (u8::from(toggle) << 4),
            Self::UploadExpedited {
                index,
                sub,
                data,
                len,
            } => {
                let len = len.clamp(1, 4);
                b[0] = 0x40 | ((4 - len) << 2) | 0x03;
                mux(&mut b, index, sub);
                b[4..4 + usize::from(len)].copy_from_slice(&data[..usize::from(len)]);
            }
            Self::UploadInitiate { index, sub, size } => {
                b[0] = 0x41;
                mux(&mut b, index, sub);
                b[4..8].copy_from_slice(&size.to_le_bytes());
            }
            Self::UploadSegment {
                toggle,
                data,
                len,
                last,
            } => {
                let len = len.min(7);
                b[0] = (u8::from(toggle) << 4) | ((7 - len) << 1) | u8::from(last);
                b[1..1 + usize::from(len)].copy_from_slice(&data[..usize::from(len)]);
            }
            Self::Abort { index, sub, code } => {
                b[0] = 0x80;
                mux(&mut b, index, sub);
                b[4..8].copy_from_slice(&code.to_le_bytes());
            }
        }
        CanFrame::new(cob::SDO_TX + u16::from(node & 0x7F), b, 8)
    }

    /// Decodes a response payload (8 bytes required).
    pub fn parse(f: &CanFrame) -> Option<Self> {
        if f.len != 8 || f.rtr {
            return None;
        }
        let b = &f.bytes;
        let (index, sub) = get_mux(b);
        match b[0] >> 5 {
            0 => {
                let len = 7 - ((b[0] >> 1) & 0x7);
                let mut data = [0u8; 7];
                data[..usize::from(len)].copy_from_slice(&b[1..1 + usize::from(len)]);
                Some(Self::UploadSegment {
                    toggle: b[0] & 0x10 != 0,
                    data,
                    len,
                    last: b[0] & 0x01 != 0,
                })
            }
            1 => Some(Self::DownloadSegmentAck {
                toggle: b[0] & 0x10 != 0,
            }),
            2 => {
                let expedited = b[0] & 0x02 != 0;
                let size_ind = b[0] & 0x01 != 0;
                if expedited {
                    let len = if size_ind { 4 - ((b[0] >> 2) & 0x3) } else { 4 };
                    let mut data = [0u8; 4];
                    data[..usize::from(len)].copy_from_slice(&b[4..4 + usize::from(len)]);
                    Some(Self::UploadExpedited {
                        index,
                        sub,
                        data,
                        len,
                    })
                } else {
                    Some(Self::UploadInitiate {
                        index,
                        sub,
                        size: if size_ind {
                            u32::from_le_bytes([b[4], b[5], b[6], b[7]])
                        } else {
                            0
                        },
                    })
                }
            }
            3 => Some(Self::DownloadAck { index, sub }),
            4 => Some(Self::Abort {
                index,
                sub,
                code: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            }),
            _ => None,
        }
    }
}

/// CiA 402 object indices.
pub mod od402 {
    /// Error code (u16).
    pub const ERROR_CODE: u16 = 0x603F;
    /// Controlword (u16).
    pub const CONTROLWORD: u16 = 0x6040;
    /// Statusword (u16).
    pub const STATUSWORD: u16 = 0x6041;
    /// Quick stop option code (i16).
    pub const QUICK_STOP_OPTION: u16 = 0x605A;
    /// Modes of operation (i8).
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    /// Modes of operation display (i8).
    pub const MODES_DISPLAY: u16 = 0x6061;
    /// Position actual value (i32, increments).
    pub const POSITION_ACTUAL: u16 = 0x6064;
    /// Velocity actual value (i32, increments/s).
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    /// Profile acceleration (u32, increments/s²).
    pub const PROFILE_ACCELERATION: u16 = 0x6083;
    /// Target velocity (i32, increments/s).
    pub const TARGET_VELOCITY: u16 = 0x60FF;
    /// Mode value: profile velocity.
    pub const MODE_PROFILE_VELOCITY: i8 = 3;
    /// Mode value: cyclic synchronous velocity.
    pub const MODE_CSV: i8 = 9;
}

/// CiA 301 communication object indices.
pub mod od301 {
    /// Device type (u32).
    pub const DEVICE_TYPE: u16 = 0x1000;
    /// Error register (u8).
    pub const ERROR_REGISTER: u16 = 0x1001;
    /// Manufacturer device name (visible string, read by segmented upload).
    pub const DEVICE_NAME: u16 = 0x1008;
    /// Producer heartbeat time (u16, ms).
    pub const HEARTBEAT_TIME: u16 = 0x1017;
    /// RPDO communication parameter base (+ n).
    pub const RPDO_COMM: u16 = 0x1400;
    /// RPDO mapping parameter base (+ n).
    pub const RPDO_MAP: u16 = 0x1600;
    /// TPDO communication parameter base (+ n).
    pub const TPDO_COMM: u16 = 0x1800;
    /// TPDO mapping parameter base (+ n).
    pub const TPDO_MAP: u16 = 0x1A00;
    /// COB-ID "PDO not valid" bit.
    pub const PDO_INVALID: u32 = 0x8000_0000;
}

/// A PDO mapping entry: `index << 16 | sub << 8 | bit length`.
pub const fn pdo_map_entry(index: u16, sub: u8, bits: u8) -> u32 {
    ((index as u32) << 16) | ((sub as u32) << 8) | bits as u32
}

/// CiA 402 drive states (CiA 402-2 §8.1.3, decoded from the statusword).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveState {
    /// Not ready to switch on.
    NotReadyToSwitchOn,
    /// Switch on disabled.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on.
    SwitchedOn,
    /// Operation enabled.
    OperationEnabled,
    /// Quick stop active.
    QuickStopActive,
    /// Fault reaction active.
    FaultReactionActive,
    /// Fault.
    Fault,
}

impl DriveState {
    /// Decodes the state bits of a statusword (bits 0–3, 5, 6).
    pub fn from_statusword(sw: u16) -> Self {
        match (sw & 0x4F, sw & 0x6F) {
            (0x00, _) => Self::NotReadyToSwitchOn,
            (0x40, _) => Self::SwitchOnDisabled,
            (_, 0x21) => Self::ReadyToSwitchOn,
            (_, 0x23) => Self::SwitchedOn,
            (_, 0x27) => Self::OperationEnabled,
            (_, 0x07) => Self::QuickStopActive,
            (0x0F, _) => Self::FaultReactionActive,
            (0x08, _) => Self::Fault,
            _ => Self::NotReadyToSwitchOn,
        }
    }

    /// The statusword state bits of this state (other bits zero; bit 4
    /// "voltage enabled" set where the power stage is on).
    pub fn statusword_bits(self) -> u16 {
        match self {
            Self::NotReadyToSwitchOn => 0x0000,
            Self::SwitchOnDisabled => 0x0040,
            Self::ReadyToSwitchOn => 0x0021,
            Self::SwitchedOn => 0x0033,
            Self::OperationEnabled => 0x0037,
            Self::QuickStopActive => 0x0017,
            Self::FaultReactionActive => 0x001F,
            Self::Fault => 0x0008,
        }
    }
}

/// CiA 402 controlword commands (CiA 402-2 §8.1.4, table 32).
pub mod controlword {
    /// Shutdown (→ Ready to switch on): bits 2,1 set.
    pub const SHUTDOWN: u16 = 0x0006;
    /// Switch on (→ Switched on): bits 2,1,0.
    pub const SWITCH_ON: u16 = 0x0007;
    /// Enable operation (→ Operation enabled): bits 3,2,1,0.
    pub const ENABLE_OPERATION: u16 = 0x000F;
    /// Disable operation (Operation enabled → Switched on).
    pub const DISABLE_OPERATION: u16 = 0x0007;
    /// Disable voltage (→ Switch on disabled).
    pub const DISABLE_VOLTAGE: u16 = 0x0000;
    /// Quick stop (bit 2 clear, bit 1 set).
    pub const QUICK_STOP: u16 = 0x0002;
    /// Fault reset (rising edge of bit 7).
    pub const FAULT_RESET: u16 = 0x0080;
}

/// The command a CiA 402 drive decodes from a controlword.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveCommand {
    /// Shutdown.
    Shutdown,
    /// Switch on.
    SwitchOn,
    /// Enable operation (also "switch on + enable operation").
    EnableOperation,
    /// Disable voltage.
    DisableVoltage,
    /// Quick stop.
    QuickStop,
    /// Fault reset (bit 7).
    FaultReset,
}

/// Decodes the command bits of a controlword (CiA 402-2 table 32).
pub fn decode_controlword(cw: u16) -> DriveCommand {
    if cw & 0x0080 != 0 {
        return DriveCommand::FaultReset;
    }
    match cw & 0x000F {
        x if x & 0x2 == 0 => DriveCommand::DisableVoltage,
        x if x & 0x6 == 0x2 => DriveCommand::QuickStop,
        0x6 | 0xE => DriveCommand::Shutdown,
        0x7 => DriveCommand::SwitchOn,
        0xF => DriveCommand::EnableOperation,
        _ => DriveCommand::DisableVoltage,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// CiA 301: NMT "start all nodes" is COB-ID 0, data 01 00.
    #[test]
    fn nmt_vectors() {
        let f = nmt(NmtCommand::Start, 0);
        assert_eq!(f.id, 0);
        assert_eq!(f.data(), &[0x01, 0x00]);
        let f = nmt(NmtCommand::ResetCommunication, 0x05);
        assert_eq!(f.data(), &[0x82, 0x05]);
        assert_eq!(parse_nmt(&f), Some((NmtCommand::ResetCommunication, 5)));
        let f = nmt(NmtCommand::EnterPreOperational, 0x7F);
        assert_eq!(f.data(), &[0x80, 0x7F]);
    }

    /// Heartbeat of node 5 in Pre-operational: COB-ID 0x705, data 7F.
    #[test]
    fn heartbeat_vectors() {
        let f = heartbeat(5, NmtState::PreOperational);
        assert_eq!((f.id, f.data()), (0x705, &[0x7F][..]));
        assert_eq!(classify(0x705), CobKind::Heartbeat(5));
        assert_eq!(NmtState::from_u8(0x85), Some(NmtState::Operational));
        assert_eq!(heartbeat(1, NmtState::BootUp).data(), &[0x00]);
    }

    #[test]
    fn classify_predefined_set() {
        assert_eq!(classify(0x000), CobKind::Nmt);
        assert_eq!(classify(0x080), CobKind::Sync);
        assert_eq!(classify(0x081), CobKind::Emcy(1));
        assert_eq!(classify(0x181), CobKind::Tpdo(0, 1));
        assert_eq!(classify(0x281), CobKind::Tpdo(1, 1));
        assert_eq!(classify(0x201), CobKind::Rpdo(0, 1));
        assert_eq!(classify(0x581), CobKind::SdoTx(1));
        assert_eq!(classify(0x601), CobKind::SdoRx(1));
        assert_eq!(classify(0x77F), CobKind::Heartbeat(127));
        assert_eq!(classify(0x7E5), CobKind::Other);
    }

    /// Expedited download of the u16 0x000F to 0x6040:00 on node 2:
    /// `602: 2B 40 60 00 0F 00 00 00` and the answer `582: 60 40 60 00 ...`.
    #[test]
    fn sdo_expedited_download_vector() {
        let req = SdoRequest::DownloadExpedited {
            index: 0x6040,
            sub: 0,
            data: [0x0F, 0x00, 0, 0],
            len: 2,
        };
        let f = req.to_frame(2);
        assert_eq!(f.id, 0x602);
        assert_eq!(f.data(), &[0x2B, 0x40, 0x60, 0x00, 0x0F, 0x00, 0x00, 0x00]);
        assert_eq!(SdoRequest::parse(&f), Some(req));
        // 4-byte write: command 0x23; 1-byte: 0x2F; 3-byte: 0x27.
        let f4 = SdoRequest::DownloadExpedited {
            index: 0x1017,
            sub: 0,
            data: [1, 2, 3, 4],
            len: 4,
        }
        .to_frame(1);
        assert_eq!(f4.bytes[0], 0x23);
        let f1 = SdoRequest::DownloadExpedited {
            index: 0x6060,
            sub: 0,
            data: [9, 0, 0, 0],
            len: 1,
        }
        .to_frame(1);
        assert_eq!(f1.data(), &[0x2F, 0x60, 0x60, 0x00, 0x09, 0, 0, 0]);
        let f3 = SdoRequest::DownloadExpedited {
            index: 0x2000,
            sub: 1,
            data: [1, 2, 3, 0],
            len: 3,
        }
        .to_frame(1);
        assert_eq!(f3.bytes[0], 0x27);
        let ack = SdoResponse::DownloadAck {
            index: 0x6040,
            sub: 0,
        }
        .to_frame(2);
        assert_eq!(ack.id, 0x582);
        assert_eq!(ack.data(), &[0x60, 0x40, 0x60, 0x00, 0, 0, 0, 0]);
    }

    /// Upload of 0x1000 (device type 0x00020192, CiA 402 drive):
    /// request `40 00 10 00 ..`, answer `43 00 10 00 92 01 02 00`.
    #[test]
    fn sdo_expedited_upload_vector() {
        let req = SdoRequest::UploadInitiate {
            index: 0x1000,
            sub: 0,
        }
        .to_frame(3);
        assert_eq!(req.data(), &[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]);
        let resp = SdoResponse::UploadExpedited {
            index: 0x1000,
            sub: 0,
            data: 0x0002_0192u32.to_le_bytes(),
            len: 4,
        }
        .to_frame(3);
        assert_eq!(
            resp.data(),
            &[0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00]
        );
        // A 2-byte answer is 0x4B, a 1-byte one 0x4F.
        let f = CanFrame::new(0x583, [0x4B, 0x41, 0x60, 0x00, 0x37, 0x02, 0, 0], 8);
        assert_eq!(
            SdoResponse::parse(&f),
            Some(SdoResponse::UploadExpedited {
                index: 0x6041,
                sub: 0,
                data: [0x37, 0x02, 0, 0],
                len: 2
            })
        );
    }

    /// Segmented upload of a 10-byte string: initiate response 41 + size,
    /// segment 1 `00 + 7 bytes` (toggle 0, n=0, c=0), segment 2 with 3 bytes
    /// and c=1: 0x10 | (4 << 1) | 1 = 0x19.
    #[test]
    fn sdo_segmented_upload_vectors() {
        let init = SdoResponse::UploadInitiate {
            index: 0x1008,
            sub: 0,
            size: 10,
        }
        .to_frame(1);
        assert_eq!(init.data(), &[0x41, 0x08, 0x10, 0x00, 0x0A, 0, 0, 0]);
        let seg_req = SdoRequest::UploadSegment { toggle: false }.to_frame(1);
        assert_eq!(seg_req.data(), &[0x60, 0, 0, 0, 0, 0, 0, 0]);
        let seg_req2 = SdoRequest::UploadSegment { toggle: true }.to_frame(1);
        assert_eq!(seg_req2.bytes[0], 0x70);
        let s1 = SdoResponse::UploadSegment {
            toggle: false,
            data: *b"mobisca",
            len: 7,
            last: false,
        }
        .to_frame(1);
        assert_eq!(s1.bytes[0], 0x00);
        let mut d = [0u8; 7];
        d[..3].copy_from_slice(b"n-1");
        let s2 = SdoResponse::UploadSegment {
            toggle: true,
            data: d,
            len: 3,
            last: true,
        }
        .to_frame(1);
        assert_eq!(s2.data(), &[0x19, b'n', b'-', b'1', 0, 0, 0, 0]);
        assert_eq!(
            SdoResponse::parse(&s2),
            Some(SdoResponse::UploadSegment {
                toggle: true,
                data: d,
                len: 3,
                last: true
            })
        );
    }

    /// Segmented download: initiate `21 idx sub size`, segments with ccs 0,
    /// server acks `20` / `30` (toggle).
    #[test]
    fn sdo_segmented_download_vectors() {
        let f = SdoRequest::DownloadInitiate {
            index: 0x2000,
            sub: 0,
            size: 9,
        }
        .to_frame(1);
        assert_eq!(f.data(), &[0x21, 0x00, 0x20, 0x00, 0x09, 0, 0, 0]);
        let mut d = [0u8; 7];
        d[..2].copy_from_slice(&[0xAA, 0xBB]);
        let seg = SdoRequest::DownloadSegment {
            toggle: true,
            data: d,
            len: 2,
            last: true,
        }
        .to_frame(1);
        assert_eq!(seg.bytes[0], 0x10 | (5 << 1) | 1);
        assert_eq!(
            SdoRequest::parse(&seg),
            Some(SdoRequest::DownloadSegment {
                toggle: true,
                data: d,
                len: 2,
                last: true
            })
        );
        assert_eq!(
            SdoResponse::DownloadSegmentAck { toggle: false }
                .to_frame(1)
                .bytes[0],
            0x20
        );
        assert_eq!(
            SdoResponse::DownloadSegmentAck { toggle: true }
                .to_frame(1)
                .bytes[0],
            0x30
        );
    }

    /// Abort "object does not exist": `80 idx sub 00 00 02 06`.
    #[test]
    fn sdo_abort_vector() {
        let f = SdoResponse::Abort {
            index: 0x2345,
            sub: 1,
            code: abort::NO_OBJECT,
        }
        .to_frame(4);
        assert_eq!(f.data(), &[0x80, 0x45, 0x23, 0x01, 0x00, 0x00, 0x02, 0x06]);
        assert_eq!(
            SdoResponse::parse(&f),
            Some(SdoResponse::Abort {
                index: 0x2345,
                sub: 1,
                code: 0x0602_0000
            })
        );
    }

    /// EMCY from node 1, overcurrent 0x2310, error register 0x03 (generic+current).
    #[test]
    fn emcy_vector() {
        let e = Emcy {
            error_code: 0x2310,
            error_register: 0x03,
            vendor: [0; 5],
        };
        let f = e.to_frame(1);
        assert_eq!(f.id, 0x081);
        assert_eq!(f.data(), &[0x10, 0x23, 0x03, 0, 0, 0, 0, 0]);
        assert_eq!(Emcy::parse(&f), Some(e));
        assert_eq!(Emcy::parse(&CanFrame::new(0x81, [0; 8], 3)), None);
    }

    /// CiA 402 statusword examples: 0x0250 switch on disabled (with remote
    /// bit 9), 0x0231 ready, 0x0233 switched on, 0x0237 operation enabled,
    /// 0x0217 quick stop active, 0x0218 / 0x0008 fault.
    #[test]
    fn statusword_decoding() {
        use DriveState::*;
        assert_eq!(DriveState::from_statusword(0x0250), SwitchOnDisabled);
        assert_eq!(DriveState::from_statusword(0x0231), ReadyToSwitchOn);
        assert_eq!(DriveState::from_statusword(0x0233), SwitchedOn);
        assert_eq!(DriveState::from_statusword(0x0237), OperationEnabled);
        assert_eq!(DriveState::from_statusword(0x0217), QuickStopActive);
        assert_eq!(DriveState::from_statusword(0x0218), Fault);
        assert_eq!(DriveState::from_statusword(0x021F), FaultReactionActive);
        assert_eq!(DriveState::from_statusword(0x0000), NotReadyToSwitchOn);
        for s in [
            NotReadyToSwitchOn,
            SwitchOnDisabled,
            ReadyToSwitchOn,
            SwitchedOn,
            OperationEnabled,
            QuickStopActive,
            FaultReactionActive,
            Fault,
        ] {
            assert_eq!(DriveState::from_statusword(s.statusword_bits()), s);
        }
    }

    #[test]
    fn controlword_decoding() {
        assert_eq!(decode_controlword(0x0006), DriveCommand::Shutdown);
        assert_eq!(decode_controlword(0x0007), DriveCommand::SwitchOn);
        assert_eq!(decode_controlword(0x000F), DriveCommand::EnableOperation);
        assert_eq!(decode_controlword(0x0002), DriveCommand::QuickStop);
        assert_eq!(decode_controlword(0x0000), DriveCommand::DisableVoltage);
        assert_eq!(decode_controlword(0x0080), DriveCommand::FaultReset);
    }

    #[test]
    fn pdo_map_entry_layout() {
        // Statusword, 16 bits: 0x60410010.
        assert_eq!(pdo_map_entry(0x6041, 0, 16), 0x6041_0010);
        assert_eq!(pdo_map_entry(0x60FF, 0, 32), 0x60FF_0020);
    }

    #[test]
    fn candump_lines() {
        let (t, f) =
            CanFrame::parse_candump_line("(1436509052.249713) vcan0 181#3702E8030000").unwrap();
        assert_eq!(t, 1_436_509_052_249_713);
        assert_eq!(f.id, 0x181);
        assert_eq!(f.data(), &[0x37, 0x02, 0xE8, 0x03, 0x00, 0x00]);
        let mut buf = [0u8; 32];
        let n = f.write_candump(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"181#3702E8030000");
        let (_, e) = CanFrame::parse_candump_line("(0.000001) can0 12345678#").unwrap();
        assert!(e.extended && e.len == 0 && e.id == 0x1234_5678);
        let (_, r) = CanFrame::parse_candump_line("(1.000000) can0 123#R").unwrap();
        assert!(r.rtr);
        for bad in [
            "",
            "(1.0) can0 123#00",
            "(1.000000) can0 1234#00",
            "(x.000000) can0 123#00",
            "(1.000000) can0 123#0",
            "(1.000000) can0 800#00",
            "(1.000000) can0 123#001122334455667788",
            "(1.000000) can0 123##100",
        ] {
            assert!(CanFrame::parse_candump_line(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn linux_frame_layout() {
        let f = CanFrame::try_new(0x123, &[0xDE, 0xAD]).unwrap();
        let b = f.to_linux_bytes();
        assert_eq!(
            b,
            [0x23, 0x01, 0, 0, 2, 0, 0, 0, 0xDE, 0xAD, 0, 0, 0, 0, 0, 0]
        );
        assert_eq!(
            CanFrame::from_linux_bytes(&b[..15]),
            Err(FrameError::WrongSize(15))
        );
        let mut bad = b;
        bad[4] = 9;
        assert_eq!(
            CanFrame::from_linux_bytes(&bad),
            Err(FrameError::BadLength(9))
        );
        let mut err = b;
        err[3] = 0x20;
        assert_eq!(
            CanFrame::from_linux_bytes(&err),
            Err(FrameError::ErrorFrame(0x123))
        );
        err[0] = 0x40;
        err[1] = 0;
        assert_eq!(
            CanFrame::from_linux_bytes(&err),
            Err(FrameError::ErrorFrame(can_err::BUSOFF))
        );
        assert!(CanFrame::try_new(0x800, &[]).is_err());
        assert!(CanFrame::try_new(0x1, &[0; 9]).is_err());
    }

    proptest! {
        #[test]
        fn parsers_never_panic(bytes in proptest::array::uniform16(any::<u8>())) {
            if let Ok(f) = CanFrame::from_linux_bytes(&bytes) {
                let _ = SdoRequest::parse(&f);
                let _ = SdoResponse::parse(&f);
                let _ = Emcy::parse(&f);
                let _ = parse_nmt(&f);
                let _ = classify(f.id);
                prop_assert_eq!(CanFrame::from_linux_bytes(&f.to_linux_bytes()), Ok(f));
            }
        }

        #[test]
        fn sdo_round_trip(index in any::<u16>(), sub in any::<u8>(), data in proptest::array::uniform4(any::<u8>()), len in 1u8..=4) {
            let mut d = [0u8; 4];
            d[..len as usize].copy_from_slice(&data[..len as usize]);
            let r = SdoRequest::DownloadExpedited { index, sub, data: d, len };
            prop_assert_eq!(SdoRequest::parse(&r.to_frame(1)), Some(r));
            let s = SdoResponse::UploadExpedited { index, sub, data: d, len };
            prop_assert_eq!(SdoResponse::parse(&s.to_frame(1)), Some(s));
        }

        #[test]
        fn candump_never_panics(s in "\\PC{0,60}") {
            let _ = CanFrame::parse_candump_line(&s);
        }
    }
}
