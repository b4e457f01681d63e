//! Checksums used by the device protocols.

use crc::{CRC_8_SAE_J1850, CRC_16_IBM_3740, CRC_16_MODBUS, Crc};

const J1850: Crc<u8> = Crc::<u8>::new(&CRC_8_SAE_J1850);
const CCITT_FALSE: Crc<u16> = Crc::<u16>::new(&CRC_16_IBM_3740);
const MODBUS: Crc<u16> = Crc::<u16>::new(&CRC_16_MODBUS);

/// CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF), as AUTOSAR E2E profile 1 uses.
pub fn crc8_j1850(bytes: &[u8]) -> u8 {
    J1850.checksum(bytes)
}

/// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; the catalogue's CRC-16/IBM-3740), the usual
/// serial-frame checksum.
pub fn crc16_ccitt(bytes: &[u8]) -> u16 {
    CCITT_FALSE.checksum(bytes)
}

/// CRC-16/MODBUS (reflected poly 0xA001, init 0xFFFF, no xorout). Sent low byte first.
pub fn crc16_modbus(bytes: &[u8]) -> u16 {
    MODBUS.checksum(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    // Check values of the catalogue of parametrised CRC algorithms ("123456789").
    #[test]
    fn known_check_values() {
        assert_eq!(crc8_j1850(b"123456789"), 0x4B);
        assert_eq!(crc16_ccitt(b"123456789"), 0x29B1);
        assert_eq!(crc16_modbus(b"123456789"), 0x4B37);
    }
}
