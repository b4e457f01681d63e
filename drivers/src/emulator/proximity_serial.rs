//! The fingertip proximity sensor, device side, on a serial line
//! ([`crate::protocol::proximity_serial`]).
//!
//! One frame per period, written through a 256-byte transmit FIFO like a UART's: `step`
//! queues the frame that is due and writes as much of the FIFO as the line accepts. A frame
//! that does not fit in the FIFO (the line is stalled) is dropped whole and counted, never
//! sent in part. Garbage bytes can be queued between frames to exercise the host's
//! resynchronisation.

use super::sensor_core::SensorCore;
use super::tx_fifo::TxFifo;
use super::{DistanceSource, EmulatorError, FixedDistance};
use crate::protocol::proximity::SensorStatus;
use crate::protocol::proximity_serial::{FRAME_LEN, encode};
use crate::serial::SerialLink;

const DEVICE: &str = "proximity sensor (serial)";
/// Size of the emulated transmit FIFO.
pub const TX_FIFO_LEN: usize = 256;

/// Static configuration of one emulated serial sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProximitySerialConfig {
    /// The sensor index carried in each frame.
    pub sensor: u8,
    /// Time between frames, e.g. 1 ms for 1 kHz.
    pub period_ns: u64,
}

impl Default for ProximitySerialConfig {
    /// Sensor 0 at 1 kHz.
    fn default() -> Self {
        Self {
            sensor: 0,
            period_ns: 1_000_000,
        }
    }
}

/// An emulated proximity sensor on a serial line.
#[derive(Debug)]
pub struct ProximitySerialNode<L: SerialLink, D: DistanceSource = FixedDistance> {
    link: L,
    config: ProximitySerialConfig,
    core: SensorCore<D>,
    fifo: TxFifo<TX_FIFO_LEN>,
    frames_queued: u64,
    frames_dropped: u64,
}

impl<L: SerialLink> ProximitySerialNode<L, FixedDistance> {
    /// A sensor whose distance the caller sets with [`ProximitySerialNode::set_distance`]
    /// (initially nothing in range).
    pub fn new(link: L, config: ProximitySerialConfig) -> Result<Self, EmulatorError> {
        Self::with_source(link, config, FixedDistance::default())
    }

    /// Sets the distance reported from the next frame on; `f32::INFINITY` = nothing in range.
    pub fn set_distance(&mut self, distance_m: f32) {
        self.core.distance.0 = distance_m;
    }
}

impl<L: SerialLink, D: DistanceSource> ProximitySerialNode<L, D> {
    /// A sensor that samples `distance` once per frame.
    pub fn with_source(
        link: L,
        config: ProximitySerialConfig,
        distance: D,
    ) -> Result<Self, EmulatorError> {
        if config.period_ns == 0 {
            return Err(EmulatorError::Config {
                device: DEVICE,
                detail: "period must be greater than zero".to_owned(),
            });
        }
        Ok(Self {
            link,
            config,
            core: SensorCore::new(config.sensor, config.period_ns, distance),
            fifo: TxFifo::new(),
            frames_queued: 0,
            frames_dropped: 0,
        })
    }

    /// Queues the frame due at `now_ns` (if any) and writes what the line accepts.
    /// Returns whether a frame was queued.
    pub fn step(&mut self, now_ns: u64) -> Result<bool, EmulatorError> {
        let mut queued = false;
        if let Some(due) = self.core.due(now_ns) {
            let mut frame = encode(&due.reading);
            if due.corrupt {
                frame[FRAME_LEN - 1] ^= 0xFF;
            }
            if self.fifo.push_whole(&frame) {
                self.frames_queued += 1;
                queued = true;
            } else {
                self.frames_dropped += 1;
            }
        }
        self.flush()?;
        Ok(queued)
    }

    /// Fault: queues `bytes` of garbage to go out before the next frame. Returns how many
    /// fitted in the FIFO.
    pub fn inject_garbage(&mut self, bytes: &[u8]) -> usize {
        self.fifo.push_some(bytes)
    }

    /// Fault: stop sending (`true`) or resume (`false`).
    pub fn set_silent(&mut self, silent: bool) {
        self.core.silent = silent;
    }

    /// Fault: report this status instead of the one the distance implies; `None` = normal.
    pub fn force_status(&mut self, status: Option<SensorStatus>) {
        self.core.forced_status = status;
    }

    /// Fault: the next `frames` frames go out with a wrong CRC.
    pub fn corrupt_next(&mut self, frames: u32) {
        self.core.corrupt_remaining = frames;
    }

    /// Frames queued for sending so far (corrupt ones included).
    pub fn frames_queued(&self) -> u64 {
        self.frames_queued
    }

    /// Frames dropped because the FIFO was full (the line did not take the bytes).
    pub fn frames_dropped(&self) -> u64 {
        self.frames_dropped
    }

    /// Bytes waiting in the FIFO.
    pub fn pending_bytes(&self) -> usize {
        self.fifo.len()
    }

    /// The configuration.
    pub fn config(&self) -> &ProximitySerialConfig {
        &self.config
    }

    /// The distance source, e.g. to change a closure's state.
    pub fn distance_source_mut(&mut self) -> &mut D {
        &mut self.core.distance
    }

    /// The transport.
    pub fn link(&self) -> &L {
        &self.link
    }

    /// Gives the transport back.
    pub fn into_link(self) -> L {
        self.link
    }

    fn flush(&mut self) -> Result<(), EmulatorError> {
        self.fifo.flush(&mut self.link, DEVICE)
    }
}
