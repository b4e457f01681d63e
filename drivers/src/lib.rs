//! Transports and device protocols of the cell.
//!
//! Layering (embedded-hal style): a **transport** moves raw frames or bytes and knows no
//! device ([`can::CanBus`], [`serial::SerialLink`]); a **protocol** is a documented byte layout
//! with an encoder and a validating decoder ([`protocol`]); a **device** is generic over its
//! transport (`Device<BUS>`), and each device has a host side (used by the controller) and an
//! emulator (used by the virtual cell and the tests), tested against each other.
//!
//! Every transport call is non-blocking and allocation-free after open, so the hard loop can
//! call it. Every decoder treats its input as hostile: it validates, never panics, and
//! reports what was wrong.

#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)
)]

pub mod can;
pub mod emulator;
pub mod protocol;
pub mod serial;
