//! CAN transports: a trait shaped like embedded-can, and its implementations.

pub mod any;
#[doc(hidden)]
pub mod conformance;
mod frame;
pub mod socketcan_bus;
pub mod virtual_bus;

pub use any::{AnyCanBus, CanBusSpec, CanBusSpecError};
pub use frame::{CanFrame, CanId, FrameError};
pub use socketcan_bus::SocketCanBus;
pub use socketcan_bus::bus_fault_of;
pub use virtual_bus::VirtualCanBus;

/// Errors of a CAN transport; each names the interface.
#[derive(Debug, thiserror::Error)]
pub enum CanError {
    #[error("cannot open CAN interface {interface:?}: {detail}")]
    Open { interface: String, detail: String },
    #[error("CAN interface {interface:?}: transmit failed: {detail}")]
    Transmit { interface: String, detail: String },
    #[error("CAN interface {interface:?}: receive failed: {detail}")]
    Receive { interface: String, detail: String },
}

/// A CAN bus endpoint, like a socket bound to one interface.
///
/// Both calls are non-blocking and must not allocate: the hard loop calls them every
/// iteration. An endpoint does not receive the frames it transmitted itself; it does receive
/// every other endpoint's frames on the same bus.
pub trait CanBus {
    /// Queues one frame for transmission.
    fn transmit(&mut self, frame: &CanFrame) -> Result<(), CanError>;
    /// The next received frame, or `None` when nothing is pending.
    fn receive(&mut self) -> Result<Option<CanFrame>, CanError>;
    /// Frames that arrived malformed at this endpoint and were dropped (counted, not returned).
    fn malformed_frames(&self) -> u64 {
        0
    }
    /// When the frame last returned by [`receive`](Self::receive) went onto the bus
    /// (`CLOCK_MONOTONIC` ns), where the transport records it: the virtual bus carries the
    /// sender's stamp. `None` where it does not (SocketCAN here): take the time it was read.
    /// Benchmarks use it to time when a frame *appeared* on the bus, not when a reader that
    /// may itself be late got to it.
    fn last_frame_bus_time_ns(&self) -> Option<u64> {
        None
    }
    /// The worst fault the interface itself reported (an error frame: bus-off, or its
    /// controller error-passive) since the last call; `None` where it reports none or the
    /// transport has no such reports (the virtual bus).
    fn take_bus_fault(&mut self) -> Option<BusFault> {
        None
    }
}

/// A fault of the bus itself, as the interface's CAN controller reports it in an error
/// frame: not of a device on it, and no frame of theirs says so.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum BusFault {
    /// The controller is error-passive (its error counters passed 127): frames are being
    /// lost or corrupted on the wire.
    ErrorPassive,
    /// The controller went bus-off: it neither sends nor receives until restarted.
    BusOff,
}
