//! Consistent Overhead Byte Stuffing (Cheshire & Baker, 1999).
//!
//! COBS removes every zero byte from a packet so that a single `0x00` can
//! delimit frames on a byte stream: a receiver that lost sync (garbage,
//! a partial frame) simply waits for the next zero. Encoding a packet of
//! `n` bytes costs at most `1 + n / 254` bytes. The encoder here does not
//! emit the trailing delimiter; callers append `0x00`.
//!
//! ```
//! use mobiscan_shared::cobs::{decode, encode, max_encoded_len};
//! let packet = [0x11, 0x22, 0x00, 0x33];
//! let mut enc = [0u8; 16];
//! let n = encode(&packet, &mut enc).unwrap();
//! assert_eq!(&enc[..n], &[0x03, 0x11, 0x22, 0x02, 0x33]);
//! assert!(n <= max_encoded_len(packet.len()));
//! let mut dec = [0u8; 16];
//! let m = decode(&enc[..n], &mut dec).unwrap();
//! assert_eq!(&dec[..m], &packet);
//! ```

/// Why an encode or decode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CobsError {
    /// The output buffer is too small.
    #[error("COBS output buffer too small")]
    BufferTooSmall,
    /// A zero byte inside an encoded frame.
    #[error("zero byte inside a COBS frame")]
    ZeroInFrame,
    /// A code byte points past the end of the frame.
    #[error("truncated COBS frame")]
    Truncated,
}

/// Worst-case encoded length (without the delimiter) of an `n`-byte packet.
pub const fn max_encoded_len(n: usize) -> usize {
    n + n / 254 + 1
}

/// Encodes `input` into `out`, returning the encoded length (no delimiter).
///
/// # Errors
/// [`CobsError::BufferTooSmall`] when `out` is shorter than needed.
pub fn encode(input: &[u8], out: &mut [u8]) -> Result<usize, CobsError> {
    let mut code_idx = 0usize;
    let mut write = 1usize;
    let mut code: u8 = 1;
    if out.is_empty() {
        return Err(CobsError::BufferTooSmall);
    }
    for &byte in input {
        if code == 0xFF {
            // A full block of 254 non-zero bytes ends without an implied zero;
            // it is closed lazily so that a packet ending on the boundary gets
            // no empty trailing block.
            *out.get_mut(code_idx).ok_or(CobsError::BufferTooSmall)? = code;
            code_idx = write;
            write += 1;
            code = 1;
        }
        if byte == 0 {
            *out.get_mut(code_idx).ok_or(CobsError::BufferTooSmall)? = code;
            code_idx = write;
            write += 1;
            code = 1;
        } else {
            *out.get_mut(write).ok_or(CobsError::BufferTooSmall)? = byte;
            write += 1;
            code += 1;
        }
    }
    *out.get_mut(code_idx).ok_or(CobsError::BufferTooSmall)? = code;
    Ok(write)
}

/// Decodes one COBS frame (without its delimiter) into `out`.
///
/// # Errors
/// [`CobsError::ZeroInFrame`], [`CobsError::Truncated`] for malformed input;
/// [`CobsError::BufferTooSmall`] when `out` is too short.
pub fn decode(input: &[u8], out: &mut [u8]) -> Result<usize, CobsError> {
    let mut read = 0usize;
    let mut write = 0usize;
    while read < input.len() {
        let code = input[read];
        if code == 0 {
            return Err(CobsError::ZeroInFrame);
        }
        read += 1;
        let run = usize::from(code) - 1;
        if read + run > input.len() {
            return Err(CobsError::Truncated);
        }
        for &byte in &input[read..read + run] {
            if byte == 0 {
                return Err(CobsError::ZeroInFrame);
            }
            *out.get_mut(write).ok_or(CobsError::BufferTooSmall)? = byte;
            write += 1;
        }
        read += run;
        if code != 0xFF && read < input.len() {
            *out.get_mut(write).ok_or(CobsError::BufferTooSmall)? = 0;
            write += 1;
        }
    }
    Ok(write)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn enc(input: &[u8]) -> Vec<u8> {
        let mut out = vec![0u8; max_encoded_len(input.len())];
        let n = encode(input, &mut out).unwrap();
        out.truncate(n);
        out
    }

    /// The examples from the Wikipedia article on COBS (delimiter omitted).
    #[test]
    fn wikipedia_examples() {
        assert_eq!(enc(&[0x00]), vec![0x01, 0x01]);
        assert_eq!(enc(&[0x00, 0x00]), vec![0x01, 0x01, 0x01]);
        assert_eq!(enc(&[0x00, 0x11, 0x00]), vec![0x01, 0x02, 0x11, 0x01]);
        assert_eq!(
            enc(&[0x11, 0x22, 0x00, 0x33]),
            vec![0x03, 0x11, 0x22, 0x02, 0x33]
        );
        assert_eq!(
            enc(&[0x11, 0x22, 0x33, 0x44]),
            vec![0x05, 0x11, 0x22, 0x33, 0x44]
        );
        assert_eq!(
            enc(&[0x11, 0x00, 0x00, 0x00]),
            vec![0x02, 0x11, 0x01, 0x01, 0x01]
        );
        // 01 02 .. FE (254 non-zero bytes)
        let run: Vec<u8> = (0x01..=0xFE).collect();
        let mut expect = vec![0xFF];
        expect.extend_from_slice(&run);
        assert_eq!(enc(&run), expect);
        // 00 01 .. FE
        let mut input = vec![0x00];
        input.extend(0x01..=0xFEu8);
        let mut expect = vec![0x01, 0xFF];
        expect.extend(0x01..=0xFEu8);
        assert_eq!(enc(&input), expect);
        // 01 .. FF (255 bytes)
        let input: Vec<u8> = (0x01..=0xFF).collect();
        let mut expect = vec![0xFF];
        expect.extend(0x01..=0xFEu8);
        expect.extend([0x02, 0xFF]);
        assert_eq!(enc(&input), expect);
        // 02 .. FF 00
        let mut input: Vec<u8> = (0x02..=0xFF).collect();
        input.push(0x00);
        let mut expect = vec![0xFF];
        expect.extend(0x02..=0xFFu8);
        expect.extend([0x01, 0x01]);
        assert_eq!(enc(&input), expect);
        // 03 .. FF 00 01
        let mut input: Vec<u8> = (0x03..=0xFF).collect();
        input.extend([0x00, 0x01]);
        let mut expect = vec![0xFE];
        expect.extend(0x03..=0xFFu8);
        expect.extend([0x02, 0x01]);
        assert_eq!(enc(&input), expect);
    }

    #[test]
    fn empty_packet() {
        assert_eq!(enc(&[]), vec![0x01]);
        let mut out = [0u8; 4];
        assert_eq!(decode(&[0x01], &mut out), Ok(0));
    }

    #[test]
    fn malformed_frames_are_errors() {
        let mut out = [0u8; 16];
        assert_eq!(decode(&[0x05, 0x11], &mut out), Err(CobsError::Truncated));
        assert_eq!(
            decode(&[0x03, 0x00, 0x11], &mut out),
            Err(CobsError::ZeroInFrame)
        );
        let mut tiny = [0u8; 1];
        assert_eq!(
            decode(&[0x03, 0x11, 0x22], &mut tiny),
            Err(CobsError::BufferTooSmall)
        );
        assert_eq!(
            encode(&[1, 2, 3], &mut tiny),
            Err(CobsError::BufferTooSmall)
        );
    }

    proptest! {
        #[test]
        fn round_trip(data in proptest::collection::vec(any::<u8>(), 0..800)) {
            let e = enc(&data);
            prop_assert!(!e.contains(&0));
            prop_assert!(e.len() <= max_encoded_len(data.len()));
            let mut out = vec![0u8; data.len() + 1];
            let n = decode(&e, &mut out).unwrap();
            prop_assert_eq!(&out[..n], &data[..]);
        }

        #[test]
        fn decode_never_panics(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            let mut out = [0u8; 300];
            let _ = decode(&data, &mut out);
        }
    }
}
