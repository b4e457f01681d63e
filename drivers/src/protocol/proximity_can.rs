//! The fingertip proximity sensor node on CAN.
//!
//! Each sensor sends one frame per sample (rate configured on the node, typically 1 kHz) on
//! standard id `base_id + sensor_index`. Layout (DLC must be 8, little-endian):
//!
//! | byte | field |
//! | --- | --- |
//! | 0..2 | distance, u16 in 0.1 mm; `0xFFFF` = no target |
//! | 2 | status: 0 ok, 1 no target, 2 fault, 3 contaminated |
//! | 3 | sample counter, wraps at 255 |
//! | 4 | sensor index (must match the id) |
//! | 5..7 | reserved, 0 |
//! | 7 | CRC-8/J1850 over the 11-bit id (2 bytes LE) and bytes 0..7 |
//!
//! Including the id in the CRC (as AUTOSAR E2E does with its data id) catches a frame that
//! a misconfigured node sends under another sensor's id.

use super::crc::crc8_j1850;
use super::proximity::{ProximityReading, SensorStatus, distance_from_raw, distance_to_raw};
use crate::can::{CanFrame, CanId};

/// Where the sensors sit on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProximityCanLayout {
    /// Id of sensor 0 (standard 11-bit).
    pub base_id: u16,
    /// Number of sensors, ids `base_id .. base_id + count`.
    pub count: u8,
}

impl Default for ProximityCanLayout {
    fn default() -> Self {
        Self {
            base_id: 0x180,
            count: 4,
        }
    }
}

/// Why a frame in the sensors' id range was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ProximityCanError {
    #[error("proximity sensor {sensor}: DLC {len}, expected 8")]
    Length { sensor: u8, len: usize },
    #[error("proximity sensor {sensor}: CRC mismatch")]
    Checksum { sensor: u8 },
    #[error("proximity sensor {sensor}: unknown status byte {status}")]
    Status { sensor: u8, status: u8 },
    #[error("proximity sensor {sensor}: frame claims sensor index {claimed}")]
    IndexMismatch { sensor: u8, claimed: u8 },
    #[error("proximity layout: base id {base:#x} + {count} sensors exceeds the 11-bit id range")]
    Layout { base: u16, count: u8 },
}

impl ProximityCanLayout {
    /// Checks that every sensor id fits in 11 bits.
    pub fn validate(&self) -> Result<(), ProximityCanError> {
        if self.count == 0
            || self.base_id as u32 + self.count as u32 - 1 > CanId::STANDARD_MAX as u32
        {
            return Err(ProximityCanError::Layout {
                base: self.base_id,
                count: self.count,
            });
        }
        Ok(())
    }

    /// The sensor index a frame id belongs to, if any.
    pub fn sensor_of(&self, id: CanId) -> Option<u8> {
        match id {
            CanId::Standard(raw)
                if raw >= self.base_id && raw < self.base_id + self.count as u16 =>
            {
                Some((raw - self.base_id) as u8)
            }
            _ => None,
        }
    }

    /// Encodes one reading (the sensor side). `reading.sensor` must be `< count`.
    pub fn encode(&self, reading: &ProximityReading) -> Result<CanFrame, ProximityCanError> {
        self.validate()?;
        if reading.sensor >= self.count {
            return Err(ProximityCanError::IndexMismatch {
                sensor: reading.sensor,
                claimed: reading.sensor,
            });
        }
        let id = self.base_id + reading.sensor as u16;
        let mut data = [0u8; 8];
        data[0..2]
            .copy_from_slice(&distance_to_raw(reading.distance_m, reading.status).to_le_bytes());
        data[2] = reading.status as u8;
        data[3] = reading.seq;
        data[4] = reading.sensor;
        data[7] = frame_crc(id, &data);
        CanFrame::new(CanId::Standard(id), &data).map_err(|_| ProximityCanError::Layout {
            base: self.base_id,
            count: self.count,
        })
    }

    /// Decodes a frame: `Ok(None)` when it is not a sensor frame of this layout.
    pub fn decode(&self, frame: &CanFrame) -> Result<Option<ProximityReading>, ProximityCanError> {
        let Some(sensor) = self.sensor_of(frame.id()) else {
            return Ok(None);
        };
        let data = frame.data();
        if data.len() != 8 {
            return Err(ProximityCanError::Length {
                sensor,
                len: data.len(),
            });
        }
        let mut bytes = [0u8; 8];
        bytes.copy_from_slice(data);
        if frame_crc(frame.id().raw() as u16, &bytes) != bytes[7] {
            return Err(ProximityCanError::Checksum { sensor });
        }
        if bytes[4] != sensor {
            return Err(ProximityCanError::IndexMismatch {
                sensor,
                claimed: bytes[4],
            });
        }
        let status = SensorStatus::from_raw(bytes[2]).ok_or(ProximityCanError::Status {
            sensor,
            status: bytes[2],
        })?;
        Ok(Some(ProximityReading {
            sensor,
            distance_m: distance_from_raw(u16::from_le_bytes([bytes[0], bytes[1]]), status),
            status,
            seq: bytes[3],
        }))
    }
}

fn frame_crc(id: u16, data: &[u8; 8]) -> u8 {
    let mut buf = [0u8; 9];
    buf[..2].copy_from_slice(&id.to_le_bytes());
    buf[2..].copy_from_slice(&data[..7]);
    crc8_j1850(&buf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn reading(sensor: u8, d: f32, status: SensorStatus) -> ProximityReading {
        ProximityReading {
            sensor,
            distance_m: d,
            status,
            seq: 7,
        }
    }

    #[test]
    fn round_trip() {
        let layout = ProximityCanLayout::default();
        let r = reading(2, 0.0123, SensorStatus::Ok);
        let frame = layout.encode(&r).unwrap();
        assert_eq!(frame.id(), CanId::Standard(0x182));
        let back = layout.decode(&frame).unwrap().unwrap();
        assert_eq!(back.sensor, 2);
        assert_eq!(back.seq, 7);
        assert!((back.distance_m - 0.0123).abs() < 1e-4);
        let far = layout.decode(
            &layout
                .encode(&reading(0, 1.0, SensorStatus::NoTarget))
                .unwrap(),
        );
        assert_eq!(far.unwrap().unwrap().distance_m, f32::INFINITY);
    }

    #[test]
    fn foreign_ids_are_not_ours() {
        let layout = ProximityCanLayout::default();
        let f = CanFrame::new(CanId::Standard(0x17F), &[0; 8]).unwrap();
        assert_eq!(layout.decode(&f), Ok(None));
        let f = CanFrame::new(CanId::Extended(0x180), &[0; 8]).unwrap();
        assert_eq!(layout.decode(&f), Ok(None));
    }

    #[test]
    fn malformed_frames_say_what_is_wrong() {
        let layout = ProximityCanLayout::default();
        let good = layout.encode(&reading(1, 0.05, SensorStatus::Ok)).unwrap();
        let short = CanFrame::new(good.id(), &good.data()[..6]).unwrap();
        assert_eq!(
            layout.decode(&short),
            Err(ProximityCanError::Length { sensor: 1, len: 6 })
        );
        let mut bytes = [0u8; 8];
        bytes.copy_from_slice(good.data());
        bytes[0] ^= 1;
        let corrupt = CanFrame::new(good.id(), &bytes).unwrap();
        assert_eq!(
            layout.decode(&corrupt),
            Err(ProximityCanError::Checksum { sensor: 1 })
        );
        // Same payload sent under sensor 3's id: CRC covers the id.
        let moved = CanFrame::new(CanId::Standard(0x183), good.data()).unwrap();
        assert!(layout.decode(&moved).is_err());
    }

    #[test]
    fn layouts_beyond_eleven_bits_are_refused() {
        let layout = ProximityCanLayout {
            base_id: 0x7FE,
            count: 4,
        };
        assert!(layout.validate().is_err());
    }

    proptest! {
        #[test]
        fn arbitrary_frames_never_panic(id in 0u16..0x800, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let layout = ProximityCanLayout::default();
            let frame = CanFrame::new(CanId::Standard(id), &data).unwrap();
            let _ = layout.decode(&frame);
        }
    }
}
