//! The arm controller's framed binary serial protocol (see
//! `docs/arm-protocol.md` for the normative description).
//!
//! A packet is `type | seq | ack | body | crc16`, where the CRC is
//! CRC-16/CCITT-FALSE over `type..body` appended big-endian, and all body
//! fields are little-endian. The packet is COBS-encoded and terminated by a
//! single `0x00` byte on the wire, so a receiver resynchronises after
//! garbage or a partial frame at the next zero byte.
//!
//! ```
//! use mobiscan_shared::arm_protocol::{encode_frame, Frame, FrameDecoder, Message, MAX_WIRE_LEN};
//! let frame = Frame { seq: 7, ack: 3, msg: Message::Enable };
//! let mut wire = [0u8; MAX_WIRE_LEN];
//! let n = encode_frame(&frame, &mut wire).unwrap();
//! let mut decoder = FrameDecoder::new();
//! let mut got = None;
//! decoder.push_bytes(&wire[..n], |r| got = Some(r));
//! assert_eq!(got, Some(Ok(frame)));
//! ```

use crate::cobs;
use crate::crc::crc16_ccitt_false;

/// Number of joints carried by the protocol.
pub const JOINTS: usize = 6;
/// Bytes of the packet header (`type`, `seq`, `ack`).
pub const HEADER_LEN: usize = 3;
/// Bytes of the CRC trailer.
pub const CRC_LEN: usize = 2;
/// Largest body (the `State` message).
pub const MAX_BODY_LEN: usize = 8 + 8 * JOINTS;
/// Largest packet before COBS encoding.
pub const MAX_PACKET_LEN: usize = HEADER_LEN + MAX_BODY_LEN + CRC_LEN;
/// Largest COBS-encoded frame including the `0x00` delimiter.
pub const MAX_WIRE_LEN: usize = cobs::max_encoded_len(MAX_PACKET_LEN) + 1;

/// Message type codes (first packet byte).
pub mod code {
    /// Host → arm: request a state reply, no action.
    pub const HELLO: u8 = 0x01;
    /// Host → arm: enable joint tracking (reliable command).
    pub const ENABLE: u8 = 0x02;
    /// Host → arm: controlled stop, then hold position (reliable command).
    pub const STOP: u8 = 0x03;
    /// Host → arm: clear a latched arm fault (reliable command).
    pub const RESET_FAULT: u8 = 0x04;
    /// Host → arm: streamed joint position and velocity set-point.
    pub const JOINT_TARGET: u8 = 0x10;
    /// Arm → host: joint state, sent in reply to every valid host frame.
    pub const STATE: u8 = 0x80;
    /// Arm → host: a valid frame that was refused.
    pub const NAK: u8 = 0x81;
}

/// Arm controller mode reported in [`ArmState::mode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ArmMode {
    /// Brakes on, targets ignored.
    Disabled = 0,
    /// Tracking joint targets.
    Enabled = 1,
    /// Decelerating to a hold after `Stop` or a watchdog trip.
    Stopping = 2,
    /// Latched fault; needs `ResetFault`.
    Fault = 3,
}

impl ArmMode {
    /// Decodes a mode byte.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Self::Disabled),
            1 => Some(Self::Enabled),
            2 => Some(Self::Stopping),
            3 => Some(Self::Fault),
            _ => None,
        }
    }
}

/// Reasons carried by a `Nak`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NakReason {
    /// Unknown message type.
    UnknownType = 1,
    /// Body length wrong for the type.
    BadLength = 2,
    /// A target outside the joint limits or too far from the current position.
    TargetRejected = 3,
    /// Targets sent while not enabled.
    NotEnabled = 4,
}

impl NakReason {
    /// Decodes a reason byte.
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            1 => Some(Self::UnknownType),
            2 => Some(Self::BadLength),
            3 => Some(Self::TargetRejected),
            4 => Some(Self::NotEnabled),
            _ => None,
        }
    }
}

/// Streamed set-point: positions in µrad, feed-forward velocities in µrad/s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JointTarget {
    /// Joint positions, µrad.
    pub position_urad: [i32; JOINTS],
    /// Joint velocities, µrad/s.
    pub velocity_urad_s: [i32; JOINTS],
}

/// Arm state report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArmState {
    /// Controller mode.
    pub mode: ArmMode,
    /// Arm fault code (0 = none).
    pub fault_code: u8,
    /// Flags: bit 0 watchdog tripped since last enable, bit 1 target clamped.
    pub flags: u16,
    /// The arm controller's own clock, µs (wraps).
    pub time_us: u32,
    /// Measured joint positions, µrad.
    pub position_urad: [i32; JOINTS],
    /// Measured joint velocities, µrad/s.
    pub velocity_urad_s: [i32; JOINTS],
}

/// One protocol message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Message {
    /// See [`code::HELLO`].
    Hello,
    /// See [`code::ENABLE`].
    Enable,
    /// See [`code::STOP`].
    Stop,
    /// See [`code::RESET_FAULT`].
    ResetFault,
    /// See [`code::JOINT_TARGET`].
    JointTarget(JointTarget),
    /// See [`code::STATE`].
    State(ArmState),
    /// See [`code::NAK`].
    Nak(NakReason),
}

impl Message {
    /// The type code.
    pub fn code(&self) -> u8 {
        match self {
            Self::Hello => code::HELLO,
            Self::Enable => code::ENABLE,
            Self::Stop => code::STOP,
            Self::ResetFault => code::RESET_FAULT,
            Self::JointTarget(_) => code::JOINT_TARGET,
            Self::State(_) => code::STATE,
            Self::Nak(_) => code::NAK,
        }
    }
}

/// A message with its sequence number and the acknowledged peer sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    /// Sender's sequence number (wraps at 256; a retransmission reuses it).
    pub seq: u8,
    /// Sequence number of the last valid frame received from the peer.
    pub ack: u8,
    /// The message.
    pub msg: Message,
}

/// Why a frame could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The output buffer is too small.
    #[error("arm frame output buffer too small")]
    BufferTooSmall,
}

/// Why received bytes did not form a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// More bytes than the largest frame before a delimiter.
    #[error("frame longer than {MAX_WIRE_LEN} bytes")]
    Overlong,
    /// The COBS encoding is invalid.
    #[error("invalid COBS encoding")]
    Cobs,
    /// Shorter than header + CRC.
    #[error("frame too short")]
    TooShort,
    /// CRC mismatch.
    #[error("CRC mismatch")]
    Crc,
    /// Unknown message type.
    #[error("unknown message type 0x{0:02x}")]
    UnknownType(u8),
    /// Body length wrong for the type.
    #[error("bad body length {len} for type 0x{code:02x}")]
    BadLength {
        /// The type code.
        code: u8,
        /// The body length received.
        len: usize,
    },
    /// A field holds a value outside its range.
    #[error("bad field value in type 0x{0:02x}")]
    BadValue(u8),
}

fn body_len(code: u8) -> Option<usize> {
    match code {
        code::HELLO | code::ENABLE | code::STOP | code::RESET_FAULT => Some(0),
        code::JOINT_TARGET => Some(8 * JOINTS),
        code::STATE => Some(MAX_BODY_LEN),
        code::NAK => Some(1),
        _ => None,
    }
}

fn put_i32s(out: &mut [u8], vals: &[i32; JOINTS]) {
    for (chunk, v) in out.chunks_exact_mut(4).zip(vals) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
}

fn get_i32s(inp: &[u8]) -> [i32; JOINTS] {
    let mut vals = [0i32; JOINTS];
    for (v, chunk) in vals.iter_mut().zip(inp.chunks_exact(4)) {
        *v = i32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
    }
    vals
}

/// Builds the unencoded packet (header, body, CRC) into `out`.
///
/// # Errors
/// [`EncodeError::BufferTooSmall`].
pub fn encode_packet(frame: &Frame, out: &mut [u8]) -> Result<usize, EncodeError> {
    let code = frame.msg.code();
    let blen = body_len(code).unwrap_or(0);
    let total = HEADER_LEN + blen + CRC_LEN;
    if out.len() < total {
        return Err(EncodeError::BufferTooSmall);
    }
    out[0] = code;
    out[1] = frame.seq;
    out[2] = frame.ack;
    let body = &mut out[HEADER_LEN..HEADER_LEN + blen];
    match &frame.msg {
        Message::Hello | Message::Enable | Message::Stop | Message::ResetFault => {}
        Message::JointTarget(t) => {
            put_i32s(&mut body[..24], &t.position_urad);
            put_i32s(&mut body[24..48], &t.velocity_urad_s);
        }
        Message::State(s) => {
            body[0] = s.mode as u8;
            body[1] = s.fault_code;
            body[2..4].copy_from_slice(&s.flags.to_le_bytes());
            body[4..8].copy_from_slice(&s.time_us.to_le_bytes());
            put_i32s(&mut body[8..32], &s.position_urad);
            put_i32s(&mut body[32..56], &s.velocity_urad_s);
        }
        Message::Nak(r) => body[0] = *r as u8,
    }
    let crc = crc16_ccitt_false(&out[..HEADER_LEN + blen]);
    out[HEADER_LEN + blen..total].copy_from_slice(&crc.to_be_bytes());
    Ok(total)
}

/// Encodes a frame for the wire: COBS of the packet plus the `0x00` delimiter.
///
/// # Errors
/// [`EncodeError::BufferTooSmall`] when `out` is shorter than needed
/// ([`MAX_WIRE_LEN`] always suffices).
pub fn encode_frame(frame: &Frame, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut packet = [0u8; MAX_PACKET_LEN];
    let plen = encode_packet(frame, &mut packet)?;
    let n = cobs::encode(&packet[..plen], out).map_err(|_| EncodeError::BufferTooSmall)?;
    *out.get_mut(n).ok_or(EncodeError::BufferTooSmall)? = 0;
    Ok(n + 1)
}

/// Parses an unencoded packet (header, body, CRC).
///
/// # Errors
/// Any [`DecodeError`] except `Overlong`/`Cobs`.
pub fn decode_packet(packet: &[u8]) -> Result<Frame, DecodeError> {
    if packet.len() < HEADER_LEN + CRC_LEN {
        return Err(DecodeError::TooShort);
    }
    let (data, crc_bytes) = packet.split_at(packet.len() - CRC_LEN);
    let crc = u16::from_be_bytes([crc_bytes[0], crc_bytes[1]]);
    if crc16_ccitt_false(data) != crc {
        return Err(DecodeError::Crc);
    }
    let code = data[0];
    let body = &data[HEADER_LEN..];
    let expected = body_len(code).ok_or(DecodeError::UnknownType(code))?;
    if body.len() != expected {
        return Err(DecodeError::BadLength {
            code,
            len: body.len(),
        });
    }
    let msg = match code {
        code::HELLO => Message::Hello,
        code::ENABLE => Message::Enable,
        code::STOP => Message::Stop,
        code::RESET_FAULT => Message::ResetFault,
        code::JOINT_TARGET => Message::JointTarget(JointTarget {
            position_urad: get_i32s(&body[..24]),
            velocity_urad_s: get_i32s(&body[24..48]),
        }),
        code::STATE => Message::State(ArmState {
            mode: ArmMode::from_u8(body[0]).ok_or(DecodeError::BadValue(code))?,
            fault_code: body[1],
            flags: u16::from_le_bytes([body[2], body[3]]),
            time_us: u32::from_le_bytes([body[4], body[5], body[6], body[7]]),
            position_urad: get_i32s(&body[8..32]),
            velocity_urad_s: get_i32s(&body[32..56]),
        }),
        code::NAK => Message::Nak(NakReason::from_u8(body[0]).ok_or(DecodeError::BadValue(code))?),
        other => return Err(DecodeError::UnknownType(other)),
    };
    Ok(Frame {
        seq: data[1],
        ack: data[2],
        msg,
    })
}

/// Counters kept by a [`FrameDecoder`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames decoded successfully.
    pub frames: u64,
    /// Frames dropped for a CRC mismatch.
    pub crc_errors: u64,
    /// Frames dropped for bad COBS, length, type or field values.
    pub framing_errors: u64,
    /// Bytes discarded while resynchronising after an overlong frame.
    pub discarded_bytes: u64,
}

/// Incremental stream decoder: feed it bytes as they arrive, in any split.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    buf: [u8; MAX_WIRE_LEN],
    len: usize,
    overflow: bool,
    stats: DecoderStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// A decoder waiting for the first frame.
    pub const fn new() -> Self {
        Self {
            buf: [0u8; MAX_WIRE_LEN],
            len: 0,
            overflow: false,
            stats: DecoderStats {
                frames: 0,
                crc_errors: 0,
                framing_errors: 0,
                discarded_bytes: 0,
            },
        }
    }

    /// The decoder's counters.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Discards a partial frame (e.g. after the link reopened).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflow = false;
    }

    /// Feeds one byte; returns a result when a delimiter closed a frame.
    /// Empty frames (two delimiters in a row) are ignored.
    pub fn push(&mut self, byte: u8) -> Option<Result<Frame, DecodeError>> {
        if byte != 0 {
            if self.len < self.buf.len() {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflow = true;
                self.stats.discarded_bytes += 1;
            }
            return None;
        }
        let len = core::mem::take(&mut self.len);
        if core::mem::take(&mut self.overflow) {
            self.stats.discarded_bytes += len as u64;
            self.stats.framing_errors += 1;
            return Some(Err(DecodeError::Overlong));
        }
        if len == 0 {
            return None;
        }
        let mut packet = [0u8; MAX_WIRE_LEN];
        let result = match cobs::decode(&self.buf[..len], &mut packet) {
            Ok(n) => decode_packet(&packet[..n]),
            Err(_) => Err(DecodeError::Cobs),
        };
        match result {
            Ok(_) => self.stats.frames += 1,
            Err(DecodeError::Crc) => self.stats.crc_errors += 1,
            Err(_) => self.stats.framing_errors += 1,
        }
        Some(result)
    }

    /// Feeds a slice, calling `on_frame` for every closed frame.
    pub fn push_bytes(
        &mut self,
        bytes: &[u8],
        mut on_frame: impl FnMut(Result<Frame, DecodeError>),
    ) {
        for &b in bytes {
            if let Some(r) = self.push(b) {
                on_frame(r);
            }
        }
    }
}

/// Converts radians to the protocol's µrad, saturating; `None` for NaN/inf.
pub fn rad_to_urad(rad: f64) -> Option<i32> {
    if !rad.is_finite() {
        return None;
    }
    let v = (rad * 1e6).round();
    Some(v.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32)
}

/// Converts the protocol's µrad to radians.
pub fn urad_to_rad(urad: i32) -> f64 {
    f64::from(urad) * 1e-6
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn wire(frame: &Frame) -> Vec<u8> {
        let mut out = [0u8; MAX_WIRE_LEN];
        let n = encode_frame(frame, &mut out).unwrap();
        out[..n].to_vec()
    }

    /// A byte-exact vector worked by hand from the specification:
    /// packet 02 07 03 | CRC-16/CCITT-FALSE(02 07 03) big-endian,
    /// COBS-encoded (no zeros: one block), then 00.
    #[test]
    fn enable_frame_byte_exact() {
        let crc = crc16_ccitt_false(&[0x02, 0x07, 0x03]);
        // Independently computed with the bitwise definition.
        let mut reg: u16 = 0xFFFF;
        for b in [0x02u8, 0x07, 0x03] {
            reg ^= u16::from(b) << 8;
            for _ in 0..8 {
                reg = if reg & 0x8000 != 0 {
                    (reg << 1) ^ 0x1021
                } else {
                    reg << 1
                };
            }
        }
        assert_eq!(crc, reg);
        let [hi, lo] = crc.to_be_bytes();
        let w = wire(&Frame {
            seq: 7,
            ack: 3,
            msg: Message::Enable,
        });
        if hi != 0 && lo != 0 {
            assert_eq!(w, vec![0x06, 0x02, 0x07, 0x03, hi, lo, 0x00]);
        }
        assert_eq!(*w.last().unwrap(), 0);
        assert!(!w[..w.len() - 1].contains(&0));
    }

    /// A frame with zero bytes in it: Hello with seq 0 and ack 0.
    /// packet = 01 00 00 crc_hi crc_lo; COBS: 02 01 01 03 hi lo 00.
    #[test]
    fn hello_with_zeros_byte_exact() {
        let crc = crc16_ccitt_false(&[0x01, 0x00, 0x00]);
        let [hi, lo] = crc.to_be_bytes();
        assert!(hi != 0 && lo != 0);
        let w = wire(&Frame {
            seq: 0,
            ack: 0,
            msg: Message::Hello,
        });
        assert_eq!(w, vec![0x02, 0x01, 0x01, 0x03, hi, lo, 0x00]);
    }

    /// The example frames of `docs/arm-protocol.md` §7, computed
    /// independently of this code (bitwise CRC, reference COBS).
    #[test]
    fn documented_vectors() {
        assert_eq!(
            wire(&Frame {
                seq: 7,
                ack: 3,
                msg: Message::Enable
            }),
            vec![0x06, 0x02, 0x07, 0x03, 0x0B, 0x08, 0x00]
        );
        assert_eq!(
            wire(&Frame {
                seq: 0,
                ack: 0,
                msg: Message::Hello
            }),
            vec![0x02, 0x01, 0x01, 0x03, 0xFB, 0xAC, 0x00]
        );
        let t = JointTarget {
            position_urad: [1_000_000, -500_000, 250_000, 0, 0, 0],
            velocity_urad_s: [0; 6],
        };
        let w = wire(&Frame {
            seq: 0x2A,
            ack: 0x11,
            msg: Message::JointTarget(t),
        });
        let mut expect = vec![
            0x07, 0x10, 0x2A, 0x11, 0x40, 0x42, 0x0F, 0x08, 0xE0, 0x5E, 0xF8, 0xFF, 0x90, 0xD0,
            0x03,
        ];
        expect.extend(std::iter::repeat_n(0x01, 36));
        expect.extend([0x03, 0x93, 0xD9, 0x00]);
        assert_eq!(w, expect);
    }

    #[test]
    fn resync_after_garbage_and_partial_frames() {
        let good = Frame {
            seq: 1,
            ack: 2,
            msg: Message::JointTarget(JointTarget {
                position_urad: [1, -2, 3, -4, 5, i32::MIN],
                velocity_urad_s: [0, 0, 7, 0, i32::MAX, 0],
            }),
        };
        let mut stream = vec![0x55, 0xAA, 0x13]; // garbage, no delimiter
        let w = wire(&good);
        stream.extend_from_slice(&w[..10]); // partial frame, cut short
        stream.push(0x00); // closes the broken frame
        stream.extend_from_slice(&w);
        stream.extend(std::iter::repeat_n(0x7Fu8, 200)); // overlong garbage
        stream.push(0x00);
        stream.extend_from_slice(&w);
        let mut dec = FrameDecoder::new();
        let mut ok = 0;
        let mut errs = 0;
        dec.push_bytes(&stream, |r| match r {
            Ok(f) => {
                assert_eq!(f, good);
                ok += 1;
            }
            Err(_) => errs += 1,
        });
        assert_eq!(ok, 2);
        assert_eq!(errs, 2);
        let s = dec.stats();
        assert_eq!(s.frames, 2);
        assert!(s.discarded_bytes >= 200 - MAX_WIRE_LEN as u64);
    }

    #[test]
    fn corrupted_byte_is_a_crc_error() {
        let f = Frame {
            seq: 9,
            ack: 9,
            msg: Message::State(ArmState {
                mode: ArmMode::Enabled,
                fault_code: 0,
                flags: 1,
                time_us: 123_456,
                position_urad: [10; 6],
                velocity_urad_s: [-10; 6],
            }),
        };
        let mut w = wire(&f);
        w[20] ^= 0x01;
        if w[20] == 0 {
            w[20] = 0x80;
        }
        let mut dec = FrameDecoder::new();
        let mut res = None;
        dec.push_bytes(&w, |r| res = Some(r));
        assert!(matches!(
            res,
            Some(Err(DecodeError::Crc | DecodeError::Cobs))
        ));
    }

    #[test]
    fn unit_conversion() {
        assert_eq!(rad_to_urad(1.0), Some(1_000_000));
        assert_eq!(rad_to_urad(f64::NAN), None);
        assert_eq!(rad_to_urad(1e9), Some(i32::MAX));
        assert!((urad_to_rad(-1_500_000) + 1.5).abs() < 1e-12);
    }

    proptest! {
        #[test]
        fn decoder_never_panics(data in proptest::collection::vec(any::<u8>(), 0..600)) {
            let mut dec = FrameDecoder::new();
            dec.push_bytes(&data, |_| {});
        }

        #[test]
        fn round_trip_targets(seq in any::<u8>(), ack in any::<u8>(),
                              p in proptest::array::uniform6(any::<i32>()),
                              v in proptest::array::uniform6(any::<i32>())) {
            let f = Frame { seq, ack, msg: Message::JointTarget(JointTarget { position_urad: p, velocity_urad_s: v }) };
            let w = wire(&f);
            let mut dec = FrameDecoder::new();
            let mut got = None;
            dec.push_bytes(&w, |r| got = Some(r));
            prop_assert_eq!(got, Some(Ok(f)));
        }
    }
}
