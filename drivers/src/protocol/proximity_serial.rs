//! The fingertip proximity sensor on a serial line (e.g. RS-485 at 921600 baud).
//!
//! Frame (10 bytes, little-endian):
//!
//! | byte | field |
//! | --- | --- |
//! | 0, 1 | sync `0xA5 0x5A` |
//! | 2 | payload length, always 5 |
//! | 3 | sensor index |
//! | 4 | sample counter |
//! | 5 | status (as on CAN) |
//! | 6..8 | distance, u16 in 0.1 mm; `0xFFFF` = no target |
//! | 8..10 | CRC-16/CCITT-FALSE over bytes 2..8 |
//!
//! The decoder resynchronises after garbage: it drops one byte and searches for the next sync
//! whenever the length or the CRC is wrong, and counts what it skipped.

use super::crc::crc16_ccitt;
use super::proximity::{ProximityReading, SensorStatus, distance_from_raw, distance_to_raw};

pub const SYNC: [u8; 2] = [0xA5, 0x5A];
pub const FRAME_LEN: usize = 10;
const PAYLOAD_LEN: u8 = 5;

/// Encodes one reading into a 10-byte frame.
pub fn encode(reading: &ProximityReading) -> [u8; FRAME_LEN] {
    let mut f = [0u8; FRAME_LEN];
    f[0..2].copy_from_slice(&SYNC);
    f[2] = PAYLOAD_LEN;
    f[3] = reading.sensor;
    f[4] = reading.seq;
    f[5] = reading.status as u8;
    f[6..8].copy_from_slice(&distance_to_raw(reading.distance_m, reading.status).to_le_bytes());
    let crc = crc16_ccitt(&f[2..8]);
    f[8..10].copy_from_slice(&crc.to_le_bytes());
    f
}

/// What the decoder found wrong, for the loop's counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ProximitySerialError {
    #[error("serial proximity frame: CRC mismatch")]
    Checksum,
    #[error("serial proximity frame: unknown status byte {0}")]
    Status(u8),
}

/// Incremental, allocation-free frame decoder with resynchronisation.
#[derive(Debug, Clone)]
pub struct SerialFrameDecoder {
    buf: [u8; 64],
    len: usize,
    garbage_bytes: u64,
    bad_frames: u64,
}

impl Default for SerialFrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl SerialFrameDecoder {
    pub fn new() -> Self {
        Self {
            buf: [0; 64],
            len: 0,
            garbage_bytes: 0,
            bad_frames: 0,
        }
    }

    /// Bytes skipped while hunting for a frame.
    pub fn garbage_bytes(&self) -> u64 {
        self.garbage_bytes
    }

    /// Frames that were complete but failed the CRC or carried an unknown status.
    pub fn bad_frames(&self) -> u64 {
        self.bad_frames
    }

    /// Room left for [`Self::push`]; feed at most this many bytes before calling `next`.
    pub fn space(&self) -> usize {
        self.buf.len() - self.len
    }

    /// Appends received bytes; returns how many were taken (the rest must be pushed later).
    pub fn push(&mut self, bytes: &[u8]) -> usize {
        let n = bytes.len().min(self.space());
        self.buf[self.len..self.len + n].copy_from_slice(&bytes[..n]);
        self.len += n;
        n
    }

    fn drop_front(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    /// The next frame in the buffer: `None` when more bytes are needed, `Some(Err)` for a
    /// bad frame (already skipped, call again), `Some(Ok)` for a reading.
    pub fn next_frame(&mut self) -> Option<Result<ProximityReading, ProximitySerialError>> {
        loop {
            // Hunt for the sync word.
            let mut start = 0;
            while start < self.len {
                if self.buf[start] == SYNC[0]
                    && (start + 1 == self.len || self.buf[start + 1] == SYNC[1])
                {
                    break;
                }
                start += 1;
            }
            if start > 0 {
                self.garbage_bytes += start as u64;
                self.drop_front(start);
            }
            if self.len < 3 {
                return None;
            }
            if self.buf[2] != PAYLOAD_LEN {
                // A sync pattern inside garbage: skip it and hunt again.
                self.garbage_bytes += 1;
                self.drop_front(1);
                continue;
            }
            if self.len < FRAME_LEN {
                return None;
            }
            let mut f = [0u8; FRAME_LEN];
            f.copy_from_slice(&self.buf[..FRAME_LEN]);
            if crc16_ccitt(&f[2..8]) != u16::from_le_bytes([f[8], f[9]]) {
                self.bad_frames += 1;
                self.garbage_bytes += 1;
                self.drop_front(1);
                return Some(Err(ProximitySerialError::Checksum));
            }
            self.drop_front(FRAME_LEN);
            let Some(status) = SensorStatus::from_raw(f[5]) else {
                self.bad_frames += 1;
                return Some(Err(ProximitySerialError::Status(f[5])));
            };
            return Some(Ok(ProximityReading {
                sensor: f[3],
                seq: f[4],
                status,
                distance_m: distance_from_raw(u16::from_le_bytes([f[6], f[7]]), status),
            }));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn reading(seq: u8) -> ProximityReading {
        ProximityReading {
            sensor: 1,
            distance_m: 0.0421,
            status: SensorStatus::Ok,
            seq,
        }
    }

    fn drain(d: &mut SerialFrameDecoder, bytes: &[u8]) -> (Vec<ProximityReading>, usize) {
        let mut out = Vec::new();
        let mut errors = 0;
        let mut rest = bytes;
        while !rest.is_empty() {
            let n = d.push(rest);
            rest = &rest[n..];
            while let Some(r) = d.next_frame() {
                match r {
                    Ok(r) => out.push(r),
                    Err(_) => errors += 1,
                }
            }
        }
        (out, errors)
    }

    #[test]
    fn frames_split_anywhere_decode() {
        let mut bytes = Vec::new();
        for s in 0..20 {
            bytes.extend_from_slice(&encode(&reading(s)));
        }
        let mut d = SerialFrameDecoder::new();
        let mut got = Vec::new();
        for chunk in bytes.chunks(3) {
            let (r, e) = drain(&mut d, chunk);
            assert_eq!(e, 0);
            got.extend(r);
        }
        assert_eq!(got.len(), 20);
        assert!(got.iter().enumerate().all(|(i, r)| r.seq == i as u8));
        assert_eq!(d.garbage_bytes(), 0);
    }

    #[test]
    fn resynchronises_after_garbage_and_counts_it() {
        let mut bytes = vec![0x00, 0xA5, 0x13, 0xA5, 0x5A, 0x09, 0xFF];
        let garbage = bytes.len();
        bytes.extend_from_slice(&encode(&reading(1)));
        let mut corrupt = encode(&reading(2));
        corrupt[6] ^= 0x40;
        bytes.extend_from_slice(&corrupt);
        bytes.extend_from_slice(&encode(&reading(3)));
        let mut d = SerialFrameDecoder::new();
        let (got, errors) = drain(&mut d, &bytes);
        assert_eq!(got.iter().map(|r| r.seq).collect::<Vec<_>>(), vec![1, 3]);
        assert_eq!(errors, 1);
        assert_eq!(d.bad_frames(), 1);
        assert!(d.garbage_bytes() >= garbage as u64);
    }

    proptest! {
        #[test]
        fn garbage_never_panics_and_frames_after_it_decode(noise in proptest::collection::vec(any::<u8>(), 0..300)) {
            let mut d = SerialFrameDecoder::new();
            let mut bytes = noise.clone();
            // Two good frames after noise: at least the second must decode (the first may be
            // swallowed by a false sync that straddles the boundary).
            bytes.extend_from_slice(&encode(&reading(200)));
            bytes.extend_from_slice(&encode(&reading(201)));
            let (got, _) = drain(&mut d, &bytes);
            prop_assert!(got.iter().any(|r| r.seq == 201));
        }
    }
}
