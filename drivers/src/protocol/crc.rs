//! Checksums used by the device protocols.

/// CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF), as AUTOSAR E2E profile 1 uses.
pub fn crc8_j1850(bytes: &[u8]) -> u8 {
    let mut crc: u8 = 0xFF;
    for &b in bytes {
        crc ^= b;
        for _ in 0..8 {
            crc = if crc & 0x80 != 0 {
                (crc << 1) ^ 0x1D
            } else {
                crc << 1
            };
        }
    }
    crc ^ 0xFF
}

/// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF), the usual serial-frame checksum.
pub fn crc16_ccitt(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in bytes {
        crc ^= (b as u16) << 8;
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

#[cfg(test)]
mod tests {
    use super::*;

    // Check values of the catalogue of parametrised CRC algorithms ("123456789").
    #[test]
    fn known_check_values() {
        assert_eq!(crc8_j1850(b"123456789"), 0x4B);
        assert_eq!(crc16_ccitt(b"123456789"), 0x29B1);
    }
}
