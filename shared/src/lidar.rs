//! The 2D LiDAR scan datagram (UDP, one scan per datagram) and a fixed
//! capacity scan type.
//!
//! Layout, little-endian: `magic "MSL1"`, `seq u32`, `stamp_ns u64` (sender
//! clock), `angle_min f32` (rad, in the LiDAR frame, counter-clockwise from
//! +x), `angle_increment f32`, `range_max f32` (m), `count u16`,
//! `reserved u16 = 0`, then `count` ranges as `u16` millimetres (0 = no
//! return). Header 32 bytes; at most [`MAX_BEAMS`] beams (1472 bytes fit one
//! Ethernet frame).
//!
//! ```
//! use mobiscan_shared::lidar::{LidarScan, MAX_DATAGRAM};
//! let mut scan = LidarScan::empty();
//! scan.count = 4;
//! scan.angle_increment = core::f32::consts::FRAC_PI_2;
//! scan.ranges_mm[1] = 1500;
//! let mut buf = [0u8; MAX_DATAGRAM];
//! let n = scan.encode(&mut buf).unwrap();
//! assert_eq!(LidarScan::decode(&buf[..n]).unwrap(), scan);
//! ```

/// Datagram magic.
pub const MAGIC: [u8; 4] = *b"MSL1";
/// Header bytes.
pub const HEADER_LEN: usize = 32;
/// Maximum beams per scan.
pub const MAX_BEAMS: usize = 720;
/// Maximum datagram size.
pub const MAX_DATAGRAM: usize = HEADER_LEN + 2 * MAX_BEAMS;

/// One scan.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarScan {
    /// Sender sequence number.
    pub seq: u32,
    /// Sender timestamp, ns.
    pub stamp_ns: u64,
    /// First beam angle, rad.
    pub angle_min: f32,
    /// Angle between beams, rad.
    pub angle_increment: f32,
    /// Maximum range, m.
    pub range_max: f32,
    /// Beams in use.
    pub count: u16,
    /// Ranges, mm (0 = no return).
    pub ranges_mm: [u16; MAX_BEAMS],
}

/// Why a datagram is not a scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LidarDecodeError {
    /// Shorter than the header.
    #[error("LiDAR datagram too short")]
    TooShort,
    /// Wrong magic.
    #[error("LiDAR datagram has a bad magic")]
    BadMagic,
    /// Count above [`MAX_BEAMS`] or not matching the length.
    #[error("LiDAR datagram beam count does not match its length")]
    BadCount,
    /// Non-finite or non-positive angles/ranges.
    #[error("LiDAR datagram has invalid geometry")]
    BadGeometry,
}

/// Output buffer too small.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("LiDAR datagram buffer too small")]
pub struct LidarEncodeError;

impl LidarScan {
    /// A scan with no beams.
    pub fn empty() -> Self {
        Self {
            seq: 0,
            stamp_ns: 0,
            angle_min: 0.0,
            angle_increment: 0.0,
            range_max: 30.0,
            count: 0,
            ranges_mm: [0; MAX_BEAMS],
        }
    }

    /// Angle of beam `i`.
    pub fn angle(&self, i: usize) -> f32 {
        self.angle_min + self.angle_increment * i as f32
    }

    /// Encodes the datagram; returns its length.
    ///
    /// # Errors
    /// [`LidarEncodeError`] when `out` is too small.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, LidarEncodeError> {
        let count = usize::from(self.count).min(MAX_BEAMS);
        let len = HEADER_LEN + 2 * count;
        if out.len() < len {
            return Err(LidarEncodeError);
        }
        out[..4].copy_from_slice(&MAGIC);
        out[4..8].copy_from_slice(&self.seq.to_le_bytes());
        out[8..16].copy_from_slice(&self.stamp_ns.to_le_bytes());
        out[16..20].copy_from_slice(&self.angle_min.to_le_bytes());
        out[20..24].copy_from_slice(&self.angle_increment.to_le_bytes());
        out[24..28].copy_from_slice(&self.range_max.to_le_bytes());
        out[28..30].copy_from_slice(&(count as u16).to_le_bytes());
        out[30..32].copy_from_slice(&[0, 0]);
        for (i, r) in self.ranges_mm[..count].iter().enumerate() {
            out[HEADER_LEN + 2 * i..HEADER_LEN + 2 * i + 2].copy_from_slice(&r.to_le_bytes());
        }
        Ok(len)
    }

    /// Decodes into `self` without allocating (for the control cycle).
    ///
    /// # Errors
    /// [`LidarDecodeError`].
    pub fn decode_into(&mut self, b: &[u8]) -> Result<(), LidarDecodeError> {
        if b.len() < HEADER_LEN {
            return Err(LidarDecodeError::TooShort);
        }
        if b[..4] != MAGIC {
            return Err(LidarDecodeError::BadMagic);
        }
        let f32_at = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        let count = usize::from(u16::from_le_bytes([b[28], b[29]]));
        if count > MAX_BEAMS || b.len() != HEADER_LEN + 2 * count {
            return Err(LidarDecodeError::BadCount);
        }
        let (amin, ainc, rmax) = (f32_at(16), f32_at(20), f32_at(24));
        if !(amin.is_finite() && ainc.is_finite() && rmax.is_finite() && rmax > 0.0) {
            return Err(LidarDecodeError::BadGeometry);
        }
        self.seq = u32::from_le_bytes([b[4], b[5], b[6], b[7]]);
        self.stamp_ns = u64::from_le_bytes([b[8], b[9], b[10], b[11], b[12], b[13], b[14], b[15]]);
        self.angle_min = amin;
        self.angle_increment = ainc;
        self.range_max = rmax;
        self.count = count as u16;
        for i in 0..MAX_BEAMS {
            self.ranges_mm[i] = if i < count {
                u16::from_le_bytes([b[HEADER_LEN + 2 * i], b[HEADER_LEN + 2 * i + 1]])
            } else {
                0
            };
        }
        Ok(())
    }

    /// Decodes a datagram.
    ///
    /// # Errors
    /// [`LidarDecodeError`].
    pub fn decode(b: &[u8]) -> Result<Self, LidarDecodeError> {
        let mut s = Self::empty();
        s.decode_into(b)?;
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn byte_layout() {
        let mut s = LidarScan::empty();
        s.seq = 0x0102_0304;
        s.stamp_ns = 5;
        s.count = 1;
        s.ranges_mm[0] = 0xABCD;
        let mut buf = [0u8; MAX_DATAGRAM];
        let n = s.encode(&mut buf).unwrap();
        assert_eq!(n, 34);
        assert_eq!(&buf[..8], &[b'M', b'S', b'L', b'1', 4, 3, 2, 1]);
        assert_eq!(&buf[28..34], &[1, 0, 0, 0, 0xCD, 0xAB]);
        assert_eq!(MAX_DATAGRAM, 1472);
    }

    #[test]
    fn rejects_bad_datagrams() {
        let mut buf = [0u8; MAX_DATAGRAM];
        let n = LidarScan::empty().encode(&mut buf).unwrap();
        assert_eq!(
            LidarScan::decode(&buf[..n - 1]),
            Err(LidarDecodeError::TooShort)
        );
        let mut bad = buf;
        bad[0] = b'X';
        assert_eq!(
            LidarScan::decode(&bad[..n]),
            Err(LidarDecodeError::BadMagic)
        );
        let mut bad = buf;
        bad[28] = 5;
        assert_eq!(
            LidarScan::decode(&bad[..n]),
            Err(LidarDecodeError::BadCount)
        );
        let mut bad = buf;
        bad[24..28].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            LidarScan::decode(&bad[..n]),
            Err(LidarDecodeError::BadGeometry)
        );
    }

    proptest! {
        #[test]
        fn decode_never_panics(data in proptest::collection::vec(any::<u8>(), 0..1600)) {
            let _ = LidarScan::decode(&data);
        }
    }
}
