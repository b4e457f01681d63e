//! The fingertip proximity sensor node, device side, on CAN
//! ([`crate::protocol::proximity_can`]).
//!
//! One node is one sensor: it sends one frame per period on `base_id + sensor`, carrying the
//! distance from its [`DistanceSource`], its status and a wrapping sample counter. It does
//! not read the bus (the real node has no commands), so on the virtual bus its receive queue
//! just overwrites itself.

use super::sensor_core::SensorCore;
use super::{DistanceSource, EmulatorError, FixedDistance};
use crate::can::{CanBus, CanFrame};
use crate::protocol::proximity::SensorStatus;
use crate::protocol::proximity_can::ProximityCanLayout;

const DEVICE: &str = "proximity sensor (CAN)";

/// Static configuration of one emulated sensor node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProximityCanConfig {
    /// The sensors' ids on the bus.
    pub layout: ProximityCanLayout,
    /// Which sensor of the layout this node is (`< layout.count`).
    pub sensor: u8,
    /// Time between frames, e.g. 1 ms for 1 kHz.
    pub period_ns: u64,
}

impl Default for ProximityCanConfig {
    /// Sensor 0 of the default layout at 1 kHz.
    fn default() -> Self {
        Self {
            layout: ProximityCanLayout::default(),
            sensor: 0,
            period_ns: 1_000_000,
        }
    }
}

/// An emulated proximity sensor node on a CAN bus.
#[derive(Debug)]
pub struct ProximityCanNode<B: CanBus, D: DistanceSource = FixedDistance> {
    bus: B,
    config: ProximityCanConfig,
    core: SensorCore<D>,
    frames_sent: u64,
}

impl<B: CanBus> ProximityCanNode<B, FixedDistance> {
    /// A node whose distance the caller sets with [`ProximityCanNode::set_distance`]
    /// (initially nothing in range).
    pub fn new(bus: B, config: ProximityCanConfig) -> Result<Self, EmulatorError> {
        Self::with_source(bus, config, FixedDistance::default())
    }

    /// Sets the distance reported from the next frame on; `f32::INFINITY` = nothing in range.
    pub fn set_distance(&mut self, distance_m: f32) {
        self.core.distance.0 = distance_m;
    }
}

impl<B: CanBus, D: DistanceSource> ProximityCanNode<B, D> {
    /// A node that samples `distance` once per frame.
    pub fn with_source(
        bus: B,
        config: ProximityCanConfig,
        distance: D,
    ) -> Result<Self, EmulatorError> {
        let bad = |detail: String| EmulatorError::Config {
            device: DEVICE,
            detail,
        };
        config.layout.validate().map_err(|e| bad(e.to_string()))?;
        if config.sensor >= config.layout.count {
            return Err(bad(format!(
                "sensor index {} is outside the layout's {} sensors",
                config.sensor, config.layout.count
            )));
        }
        if config.period_ns == 0 {
            return Err(bad("period must be greater than zero".to_owned()));
        }
        Ok(Self {
            bus,
            config,
            core: SensorCore::new(config.sensor, config.period_ns, distance),
            frames_sent: 0,
        })
    }

    /// Sends the frame that is due at `now_ns`, if any. Returns whether one was sent.
    pub fn step(&mut self, now_ns: u64) -> Result<bool, EmulatorError> {
        let Some(due) = self.core.due(now_ns) else {
            return Ok(false);
        };
        let mut frame =
            self.config
                .layout
                .encode(&due.reading)
                .map_err(|e| EmulatorError::Encode {
                    device: DEVICE,
                    detail: e.to_string(),
                })?;
        if due.corrupt {
            frame = corrupt(&frame);
        }
        self.bus
            .transmit(&frame)
            .map_err(|source| EmulatorError::Can {
                device: DEVICE,
                source,
            })?;
        self.frames_sent += 1;
        Ok(true)
    }

    /// Fault: stop sending (`true`) or resume (`false`). The sample counter keeps counting
    /// only the frames actually sent.
    pub fn set_silent(&mut self, silent: bool) {
        self.core.silent = silent;
    }

    /// Fault: report this status (e.g. [`SensorStatus::Fault`]) instead of the one the
    /// distance implies; `None` returns to normal.
    pub fn force_status(&mut self, status: Option<SensorStatus>) {
        self.core.forced_status = status;
    }

    /// Fault: the next `frames` frames go out with a flipped distance bit, so their CRC fails.
    pub fn corrupt_next(&mut self, frames: u32) {
        self.core.corrupt_remaining = frames;
    }

    /// Frames sent so far (corrupt ones included).
    pub fn frames_sent(&self) -> u64 {
        self.frames_sent
    }

    /// The configuration.
    pub fn config(&self) -> &ProximityCanConfig {
        &self.config
    }

    /// The distance source, e.g. to change a closure's state.
    pub fn distance_source_mut(&mut self) -> &mut D {
        &mut self.core.distance
    }

    /// The transport, e.g. to read its counters.
    pub fn bus(&self) -> &B {
        &self.bus
    }

    /// Gives the transport back.
    pub fn into_bus(self) -> B {
        self.bus
    }
}

/// The same frame with bit 0 of the distance flipped (the CRC no longer matches).
fn corrupt(frame: &CanFrame) -> CanFrame {
    let mut data = [0u8; 8];
    data[..frame.len()].copy_from_slice(frame.data());
    data[0] ^= 0x01;
    CanFrame::new(frame.id(), &data[..frame.len()]).unwrap_or(*frame)
}
