//! CRC-16/CCITT-FALSE, the checksum of the arm serial protocol.
//!
//! Parameters (Rocksoft model): width 16, poly 0x1021, init 0xFFFF,
//! refin false, refout false, xorout 0x0000, check 0x29B1 (the CRC of the
//! ASCII string `123456789`), residue 0x0000.
//!
//! ```
//! use mobiscan_shared::crc::crc16_ccitt_false;
//! assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
//! ```

/// The polynomial x^16 + x^12 + x^5 + 1 (normal form).
pub const POLY: u16 = 0x1021;
/// Initial register value.
pub const INIT: u16 = 0xFFFF;

const TABLE: [u16; 256] = build_table();

const fn build_table() -> [u16; 256] {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ POLY
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// Continues a CRC-16/CCITT-FALSE computation over `data` from register `crc`.
pub fn crc16_update(mut crc: u16, data: &[u8]) -> u16 {
    for &byte in data {
        let idx = ((crc >> 8) ^ u16::from(byte)) & 0xFF;
        crc = (crc << 8) ^ TABLE[idx as usize];
    }
    crc
}

/// CRC-16/CCITT-FALSE of `data`.
pub fn crc16_ccitt_false(data: &[u8]) -> u16 {
    crc16_update(INIT, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bitwise(data: &[u8]) -> u16 {
        let mut crc = INIT;
        for &b in data {
            crc ^= u16::from(b) << 8;
            for _ in 0..8 {
                crc = if crc & 0x8000 != 0 {
                    (crc << 1) ^ POLY
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn published_check_value() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    }

    #[test]
    fn empty_input_is_init() {
        assert_eq!(crc16_ccitt_false(b""), 0xFFFF);
    }

    #[test]
    fn residue_is_zero_when_crc_appended_big_endian() {
        let mut msg = b"123456789".to_vec();
        msg.extend_from_slice(&0x29B1u16.to_be_bytes());
        assert_eq!(crc16_ccitt_false(&msg), 0x0000);
    }

    #[test]
    fn table_matches_bitwise_and_incremental() {
        let data: Vec<u8> = (0..=255u8).chain(0..=17).collect();
        assert_eq!(crc16_ccitt_false(&data), bitwise(&data));
        let (a, b) = data.split_at(100);
        assert_eq!(crc16_update(crc16_ccitt_false(a), b), bitwise(&data));
    }
}
