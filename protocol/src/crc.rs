//! CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, not reflected, no final
//! XOR. Check value over ASCII "123456789" = 0x29B1 (Greg Cook's CRC catalogue,
//! "CRC-16/IBM-3740", alias CCITT-FALSE).
//!
//! Table-less byte-wise form (the 0x1021 polynomial has only three set bits, so the eight
//! shift/XOR steps of one byte fold into three shifts): no 512-byte table, which on the
//! ATmega328P would be copied into its 2 KB SRAM.

/// Initial register value of CRC-16/CCITT-FALSE.
pub const CRC_INIT: u16 = 0xFFFF;

/// Feeds one byte into the CRC register.
#[inline]
pub const fn crc16_update(crc: u16, byte: u8) -> u16 {
    let mut x = ((crc >> 8) as u8) ^ byte;
    x ^= x >> 4;
    let x = x as u16;
    (crc << 8) ^ (x << 12) ^ (x << 5) ^ x
}

/// CRC-16/CCITT-FALSE of `data`.
pub const fn crc16(data: &[u8]) -> u16 {
    let mut crc = CRC_INIT;
    let mut i = 0;
    while i < data.len() {
        crc = crc16_update(crc, data[i]);
        i += 1;
    }
    crc
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Straight bit-by-bit definition (MSB first), the reference the byte-wise form folds.
    fn crc16_bitwise(data: &[u8]) -> u16 {
        let mut crc: u16 = 0xFFFF;
        for &b in data {
            crc ^= u16::from(b) << 8;
            for _ in 0..8 {
                crc = if crc & 0x8000 != 0 {
                    (crc << 1) ^ 0x1021
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn standard_check_value() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    #[test]
    fn empty_input_is_init() {
        assert_eq!(crc16(&[]), 0xFFFF);
    }

    #[test]
    fn bytewise_matches_bitwise_for_every_single_byte_and_register() {
        // Every (register high byte, input byte) pair: the fold must agree for all.
        for hi in 0..=255u16 {
            for b in 0..=255u8 {
                let reg = (hi << 8) | 0x5A;
                let mut bitwise = reg ^ (u16::from(b) << 8);
                for _ in 0..8 {
                    bitwise = if bitwise & 0x8000 != 0 {
                        (bitwise << 1) ^ 0x1021
                    } else {
                        bitwise << 1
                    };
                }
                assert_eq!(crc16_update(reg, b), bitwise);
            }
        }
        assert_eq!(crc16_bitwise(b"123456789"), 0x29B1);
    }
}
