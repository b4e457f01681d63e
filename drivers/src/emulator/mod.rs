//! Device-side emulators of each protocol, used by the virtual cell and the tests.
//!
//! Each emulator is the device end of one protocol in [`crate::protocol`], generic over its
//! transport (`ProximityCanNode<B: CanBus>`, `ProximitySerialNode<L: SerialLink>`,
//! `ArmEmulator<B: CanBus>`), so it runs on the shared-memory virtual bus, on SocketCAN or on
//! a pseudo-terminal alike. Time is passed in: `step(now_ns)` does everything the device would
//! do up to `now_ns` (on the cell's `CLOCK_MONOTONIC` base, or a simulated clock in tests), so
//! a run is deterministic for a given sequence of `now_ns` values and received frames.
//!
//! | emulator | protocol | faults it can inject |
//! | --- | --- | --- |
//! | [`ProximityCanNode`] | [`crate::protocol::proximity_can`] | silent, forced status, corrupt frames |
//! | [`ProximitySerialNode`] | [`crate::protocol::proximity_serial`] | silent, forced status, corrupt frames, garbage bytes |
//! | [`ArmEmulator`] | [`crate::protocol::arm_can`] | (device behaviour: watchdog fault, unreachable and jumping setpoints) |
//!
//! `step` does not allocate on its success path (the transports' own figures apply).

pub mod arm;
pub mod gripper;
mod motion;
pub mod proximity_can;
pub mod proximity_serial;
mod sensor_core;
mod tx_fifo;

pub use arm::{ArmConfig, ArmEmulator, QuickStopRecord};
pub use proximity_can::{ProximityCanConfig, ProximityCanNode};
pub use proximity_serial::{ProximitySerialConfig, ProximitySerialNode};

use crate::can::CanError;
use crate::serial::SerialError;

/// What went wrong in an emulator; each variant names the emulated device.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    /// The CAN transport failed (the error names the bus).
    #[error("emulated {device}: {source}")]
    Can {
        /// The emulated device.
        device: &'static str,
        /// The transport's error.
        #[source]
        source: CanError,
    },
    /// The serial transport failed (the error names the port).
    #[error("emulated {device}: {source}")]
    Serial {
        /// The emulated device.
        device: &'static str,
        /// The transport's error.
        #[source]
        source: SerialError,
    },
    /// The configuration is unusable; nothing was sent.
    #[error("emulated {device}: invalid configuration: {detail}")]
    Config {
        /// The emulated device.
        device: &'static str,
        /// What is wrong.
        detail: String,
    },
    /// The protocol encoder refused a value (not expected with a valid configuration).
    #[error("emulated {device}: cannot encode a frame: {detail}")]
    Encode {
        /// The emulated device.
        device: &'static str,
        /// The encoder's error.
        detail: String,
    },
}

/// Where an emulated proximity sensor gets its distance from, sampled once per frame.
///
/// Implemented for [`FixedDistance`] (a value the caller sets) and for every
/// `FnMut(u64) -> f32` closure, called with the frame's `now_ns`.
pub trait DistanceSource {
    /// The distance in metres at `now_ns`; `f32::INFINITY` for "nothing in range".
    fn distance_m(&mut self, now_ns: u64) -> f32;
}

/// A distance the caller sets between steps (e.g. the virtual cell after its geometry
/// update).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedDistance(pub f32);

impl Default for FixedDistance {
    /// Nothing in range.
    fn default() -> Self {
        Self(f32::INFINITY)
    }
}

impl DistanceSource for FixedDistance {
    fn distance_m(&mut self, _now_ns: u64) -> f32 {
        self.0
    }
}

impl<F: FnMut(u64) -> f32> DistanceSource for F {
    fn distance_m(&mut self, now_ns: u64) -> f32 {
        self(now_ns)
    }
}

/// A fixed-rate schedule: due at the first step, then every `period_ns`; after a stall it
/// restarts from the late step instead of bursting to catch up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Schedule {
    period_ns: u64,
    next_ns: Option<u64>,
}

impl Schedule {
    pub(crate) fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: None,
        }
    }

    /// Whether an event is due at `now_ns`; if so, the next one is scheduled.
    pub(crate) fn due(&mut self, now_ns: u64) -> bool {
        let next = *self.next_ns.get_or_insert(now_ns);
        if now_ns < next {
            return false;
        }
        let following = next.saturating_add(self.period_ns);
        self.next_ns = Some(if following <= now_ns {
            now_ns.saturating_add(self.period_ns)
        } else {
            following
        });
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_is_due_at_start_then_every_period_without_bursts() {
        let mut s = Schedule::new(10);
        assert!(s.due(100));
        assert!(!s.due(105));
        assert!(s.due(110));
        assert!(s.due(121));
        assert!(!s.due(129));
        assert!(s.due(130));
        // A stall of 5 periods gives one event, then the rhythm restarts from there.
        assert!(s.due(185));
        assert!(!s.due(186));
        assert!(s.due(195));
    }

    #[test]
    fn distance_sources() {
        let mut fixed = FixedDistance(0.25);
        assert_eq!(fixed.distance_m(7), 0.25);
        let mut ramp = |now: u64| now as f32 * 1e-3;
        assert_eq!(DistanceSource::distance_m(&mut ramp, 500), 0.5);
        assert_eq!(FixedDistance::default().0, f32::INFINITY);
    }
}
