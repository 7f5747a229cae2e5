//! UDP datagrams of the optical tracker and the laser line scanner (both
//! ends use these codecs: the simulator encodes, rt-control decodes).
//! All fields little-endian.
//!
//! **Tracker pose** (`MST1`, 80 bytes, one measurement per datagram, ~1 kHz):
//!
//! | offset | type | field |
//! |---|---|---|
//! | 0 | `[u8; 4]` | magic `MST1` |
//! | 4 | `u32` | sequence number |
//! | 8 | `u64` | measurement time, tracker device clock, ns |
//! | 16 | `u8` | status: 0 tracked, 1 marker not visible |
//! | 17 | `[u8; 3]` | reserved, 0 |
//! | 20 | `f32` | quality 0..=1 (1 = all marker points seen, small residual) |
//! | 24 | `[f64; 3]` | `tracker_from_marker` translation, m |
//! | 48 | `[f64; 4]` | `tracker_from_marker` rotation, unit quaternion x, y, z, w |
//!
//! **Scanner profile** (`MSP1`, `24 + 10·count` bytes, one profile per
//! datagram, ~300 Hz):
//!
//! | offset | type | field |
//! |---|---|---|
//! | 0 | `[u8; 4]` | magic `MSP1` |
//! | 4 | `u32` | sequence number |
//! | 8 | `u64` | exposure midpoint, scanner device clock, ns |
//! | 16 | `u32` | exposure duration, ns |
//! | 20 | `u16` | point count |
//! | 22 | `u16` | reserved, 0 |
//! | 24 + 10·i | `i32` | x of point i in the scanner frame, µm |
//! | 28 + 10·i | `i32` | z of point i, µm |
//! | 32 + 10·i | `u8` | intensity |
//! | 33 + 10·i | `u8` | point flags (bit 0 weak, bit 1 saturated) |
//!
//! Points without a return are not sent. A datagram whose length does not
//! match its count is rejected (truncated), never partially used.
//!
//! ```
//! use mobiscan_shared::sensors::{TrackerPacket, TRACKER_LEN};
//! use mobiscan_shared::pose::Pose3;
//! let p = TrackerPacket { seq: 7, device_time_ns: 1_000, visible: true, quality: 0.9, tracker_from_marker: Pose3::IDENTITY };
//! let mut buf = [0u8; TRACKER_LEN];
//! p.encode(&mut buf);
//! assert_eq!(TrackerPacket::decode(&buf).unwrap(), p);
//! assert!(TrackerPacket::decode(&buf[..79]).is_err());
//! ```

use crate::pose::Pose3;

/// Tracker datagram magic.
pub const TRACKER_MAGIC: [u8; 4] = *b"MST1";
/// Tracker datagram length.
pub const TRACKER_LEN: usize = 80;
/// Profile datagram magic.
pub const PROFILE_MAGIC: [u8; 4] = *b"MSP1";
/// Profile header length.
pub const PROFILE_HEADER_LEN: usize = 24;
/// Bytes per profile point.
pub const PROFILE_POINT_LEN: usize = 10;
/// Most points in a profile datagram (fits a 64 KiB UDP datagram).
pub const PROFILE_MAX_POINTS: usize = 6000;
/// Largest profile datagram.
pub const PROFILE_MAX_LEN: usize = PROFILE_HEADER_LEN + PROFILE_POINT_LEN * PROFILE_MAX_POINTS;

/// Why a datagram was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PacketDecodeError {
    /// Wrong length for the header or for the announced point count.
    #[error("datagram length {len} does not match (expected {expected})")]
    BadLength {
        /// Received bytes.
        len: usize,
        /// Expected bytes.
        expected: usize,
    },
    /// Wrong magic.
    #[error("datagram has a bad magic")]
    BadMagic,
    /// Reserved bytes not zero or a status out of range.
    #[error("datagram has bad reserved bytes or status")]
    BadField,
    /// Non-finite or non-unit pose, quality out of range.
    #[error("datagram has an invalid pose or quality")]
    BadPose,
}

fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn i32_at(b: &[u8], o: usize) -> i32 {
    i32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn u64_at(b: &[u8], o: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[o..o + 8]);
    u64::from_le_bytes(a)
}
fn f64_at(b: &[u8], o: usize) -> f64 {
    f64::from_bits(u64_at(b, o))
}

/// One tracker measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerPacket {
    /// Sequence number.
    pub seq: u32,
    /// Measurement time on the tracker's clock, ns.
    pub device_time_ns: u64,
    /// The marker was seen (status 0).
    pub visible: bool,
    /// Quality 0..=1.
    pub quality: f32,
    /// The measured pose (meaningless when not visible).
    pub tracker_from_marker: Pose3,
}

impl TrackerPacket {
    /// Encodes into exactly [`TRACKER_LEN`] bytes.
    pub fn encode(&self, out: &mut [u8; TRACKER_LEN]) {
        out[0..4].copy_from_slice(&TRACKER_MAGIC);
        out[4..8].copy_from_slice(&self.seq.to_le_bytes());
        out[8..16].copy_from_slice(&self.device_time_ns.to_le_bytes());
        out[16] = u8::from(!self.visible);
        out[17..20].copy_from_slice(&[0, 0, 0]);
        out[20..24].copy_from_slice(&self.quality.to_le_bytes());
        for (i, v) in self.tracker_from_marker.translation.iter().enumerate() {
            out[24 + 8 * i..32 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
        for (i, v) in self.tracker_from_marker.rotation.iter().enumerate() {
            out[48 + 8 * i..56 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
    }

    /// Decodes a datagram.
    ///
    /// # Errors
    /// [`PacketDecodeError`].
    pub fn decode(b: &[u8]) -> Result<Self, PacketDecodeError> {
        if b.len() != TRACKER_LEN {
            return Err(PacketDecodeError::BadLength {
                len: b.len(),
                expected: TRACKER_LEN,
            });
        }
        if b[0..4] != TRACKER_MAGIC {
            return Err(PacketDecodeError::BadMagic);
        }
        if b[16] > 1 || b[17..20] != [0, 0, 0] {
            return Err(PacketDecodeError::BadField);
        }
        let visible = b[16] == 0;
        let quality = f32::from_le_bytes([b[20], b[21], b[22], b[23]]);
        let mut pose = Pose3::IDENTITY;
        for i in 0..3 {
            pose.translation[i] = f64_at(b, 24 + 8 * i);
        }
        for i in 0..4 {
            pose.rotation[i] = f64_at(b, 48 + 8 * i);
        }
        if !(0.0..=1.0).contains(&quality) || (visible && !pose.is_valid()) {
            return Err(PacketDecodeError::BadPose);
        }
        Ok(Self {
            seq: u32_at(b, 4),
            device_time_ns: u64_at(b, 8),
            visible,
            quality,
            tracker_from_marker: pose,
        })
    }
}

/// One point of a profile on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ProfilePoint {
    /// x in the scanner frame, µm.
    pub x_um: i32,
    /// z in the scanner frame, µm.
    pub z_um: i32,
    /// Intensity.
    pub intensity: u8,
    /// Flags (bit 0 weak, bit 1 saturated).
    pub flags: u8,
}

/// A profile header (the points follow; see [`ProfileView`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ProfileHeader {
    /// Sequence number.
    pub seq: u32,
    /// Exposure midpoint on the scanner clock, ns.
    pub device_time_ns: u64,
    /// Exposure duration, ns.
    pub exposure_ns: u32,
    /// Points that follow.
    pub count: u16,
}

/// Encodes a profile; returns its length.
///
/// # Errors
/// [`PacketDecodeError::BadLength`] when `out` is too small or there are
/// more than [`PROFILE_MAX_POINTS`] points.
pub fn encode_profile(
    header: &ProfileHeader,
    points: &[ProfilePoint],
    out: &mut [u8],
) -> Result<usize, PacketDecodeError> {
    let len = PROFILE_HEADER_LEN + PROFILE_POINT_LEN * points.len();
    if out.len() < len || points.len() > PROFILE_MAX_POINTS {
        return Err(PacketDecodeError::BadLength {
            len: out.len(),
            expected: len,
        });
    }
    out[0..4].copy_from_slice(&PROFILE_MAGIC);
    out[4..8].copy_from_slice(&header.seq.to_le_bytes());
    out[8..16].copy_from_slice(&header.device_time_ns.to_le_bytes());
    out[16..20].copy_from_slice(&header.exposure_ns.to_le_bytes());
    out[20..22].copy_from_slice(&(points.len() as u16).to_le_bytes());
    out[22..24].copy_from_slice(&[0, 0]);
    for (i, p) in points.iter().enumerate() {
        let o = PROFILE_HEADER_LEN + PROFILE_POINT_LEN * i;
        out[o..o + 4].copy_from_slice(&p.x_um.to_le_bytes());
        out[o + 4..o + 8].copy_from_slice(&p.z_um.to_le_bytes());
        out[o + 8] = p.intensity;
        out[o + 9] = p.flags;
    }
    Ok(len)
}

/// A validated profile datagram, read in place (no copy, no allocation).
#[derive(Debug, Clone, Copy)]
pub struct ProfileView<'a> {
    /// The header.
    pub header: ProfileHeader,
    bytes: &'a [u8],
}

impl<'a> ProfileView<'a> {
    /// Validates a datagram.
    ///
    /// # Errors
    /// [`PacketDecodeError`].
    pub fn parse(b: &'a [u8]) -> Result<Self, PacketDecodeError> {
        if b.len() < PROFILE_HEADER_LEN {
            return Err(PacketDecodeError::BadLength {
                len: b.len(),
                expected: PROFILE_HEADER_LEN,
            });
        }
        if b[0..4] != PROFILE_MAGIC {
            return Err(PacketDecodeError::BadMagic);
        }
        if b[22..24] != [0, 0] {
            return Err(PacketDecodeError::BadField);
        }
        let count = u16::from_le_bytes([b[20], b[21]]);
        let expected = PROFILE_HEADER_LEN + PROFILE_POINT_LEN * usize::from(count);
        if b.len() != expected {
            return Err(PacketDecodeError::BadLength {
                len: b.len(),
                expected,
            });
        }
        Ok(Self {
            header: ProfileHeader {
                seq: u32_at(b, 4),
                device_time_ns: u64_at(b, 8),
                exposure_ns: u32_at(b, 16),
                count,
            },
            bytes: b,
        })
    }

    /// Point `i` (`i < count`).
    pub fn point(&self, i: usize) -> ProfilePoint {
        let o = PROFILE_HEADER_LEN + PROFILE_POINT_LEN * i;
        let b = self.bytes;
        ProfilePoint {
            x_um: i32_at(b, o),
            z_um: i32_at(b, o + 4),
            intensity: b[o + 8],
            flags: b[o + 9],
        }
    }

    /// The points in order.
    pub fn points(&self) -> impl Iterator<Item = ProfilePoint> + '_ {
        (0..usize::from(self.header.count)).map(|i| self.point(i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-written from the layout table above, not produced by `encode`.
    const TRACKER_VECTOR: [u8; TRACKER_LEN] = [
        b'M', b'S', b'T', b'1', // magic
        0x2A, 0, 0, 0, // seq 42
        0x00, 0xCA, 0x9A, 0x3B, 0, 0, 0, 0, // 1_000_000_000 ns
        0, 0, 0, 0, // tracked, reserved
        0x00, 0x00, 0x40, 0x3F, // quality 0.75f32
        0, 0, 0, 0, 0, 0, 0xF0, 0x3F, // x = 1.0
        0, 0, 0, 0, 0, 0, 0x00, 0xC0, // y = -2.0
        0, 0, 0, 0, 0, 0, 0xE0, 0x3F, // z = 0.5
        0, 0, 0, 0, 0, 0, 0, 0, // qx 0
        0, 0, 0, 0, 0, 0, 0, 0, // qy 0
        0, 0, 0, 0, 0, 0, 0, 0, // qz 0
        0, 0, 0, 0, 0, 0, 0xF0, 0x3F, // qw 1
    ];

    #[test]
    fn tracker_matches_the_documented_bytes() {
        let p = TrackerPacket {
            seq: 42,
            device_time_ns: 1_000_000_000,
            visible: true,
            quality: 0.75,
            tracker_from_marker: Pose3 {
                translation: [1.0, -2.0, 0.5],
                rotation: [0.0, 0.0, 0.0, 1.0],
            },
        };
        let mut buf = [0u8; TRACKER_LEN];
        p.encode(&mut buf);
        assert_eq!(buf, TRACKER_VECTOR);
        assert_eq!(TrackerPacket::decode(&TRACKER_VECTOR).unwrap(), p);
    }

    #[test]
    fn tracker_rejects_bad_datagrams() {
        let mut long = [0u8; TRACKER_LEN + 1];
        long[..TRACKER_LEN].copy_from_slice(&TRACKER_VECTOR);
        assert!(matches!(
            TrackerPacket::decode(&long),
            Err(PacketDecodeError::BadLength { .. })
        ));
        assert!(TrackerPacket::decode(&TRACKER_VECTOR[..40]).is_err());
        let mut b = TRACKER_VECTOR;
        b[0] = b'X';
        assert_eq!(TrackerPacket::decode(&b), Err(PacketDecodeError::BadMagic));
        let mut b = TRACKER_VECTOR;
        b[16] = 7;
        assert_eq!(TrackerPacket::decode(&b), Err(PacketDecodeError::BadField));
        let mut b = TRACKER_VECTOR;
        b[78] = 0; // qw = 0: not a unit quaternion
        b[79] = 0;
        assert_eq!(TrackerPacket::decode(&b), Err(PacketDecodeError::BadPose));
        // A lost sample may carry any pose.
        let mut b = TRACKER_VECTOR;
        b[16] = 1;
        b[79] = 0;
        assert!(!TrackerPacket::decode(&b).unwrap().visible);
    }

    #[test]
    fn profile_matches_the_documented_bytes() {
        let vector: [u8; 44] = [
            b'M', b'S', b'P', b'1', // magic
            0x01, 0x02, 0, 0, // seq 0x0201
            0x10, 0, 0, 0, 0, 0, 0, 0, // device time 16 ns
            0xE8, 0x03, 0, 0, // exposure 1000 ns
            2, 0, 0, 0, // count 2, reserved
            0x40, 0x42, 0x0F, 0x00, // x = 1_000_000 µm
            0x18, 0xFC, 0xFF, 0xFF, // z = -1000 µm
            200, 0x01, // intensity 200, weak
            0xFF, 0xFF, 0xFF, 0xFF, // x = -1 µm
            0x00, 0x00, 0x00, 0x00, // z = 0
            0, 0x02, // intensity 0, saturated
        ];
        let header = ProfileHeader {
            seq: 0x0201,
            device_time_ns: 16,
            exposure_ns: 1000,
            count: 2,
        };
        let points = [
            ProfilePoint {
                x_um: 1_000_000,
                z_um: -1000,
                intensity: 200,
                flags: 1,
            },
            ProfilePoint {
                x_um: -1,
                z_um: 0,
                intensity: 0,
                flags: 2,
            },
        ];
        let mut buf = [0u8; 64];
        let n = encode_profile(&header, &points, &mut buf).unwrap();
        assert_eq!(&buf[..n], &vector[..]);
        let v = ProfileView::parse(&vector).unwrap();
        assert_eq!(v.header, header);
        assert_eq!(v.points().collect::<Vec<_>>(), points);
        // Truncated or padded datagrams are rejected whole.
        assert!(ProfileView::parse(&vector[..43]).is_err());
        assert!(ProfileView::parse(&buf[..45]).is_err());
        assert!(ProfileView::parse(&vector[..10]).is_err());
        let mut bad = vector;
        bad[23] = 1;
        assert_eq!(
            ProfileView::parse(&bad).unwrap_err(),
            PacketDecodeError::BadField
        );
    }
}
