//! The shared-memory contract of markcell.
//!
//! Every process of the cell links this crate, so they all agree on three things:
//!
//! * [`messages`]: the `#[repr(C)]`, fixed-capacity, pointer-free message types that travel
//!   through iceoryx2 zero-copy memory. Each carries a [`Stamp`] (time of validity and a
//!   sequence number).
//! * [`cell_messages`]: the task-level messages (camera captures, frame reports, perception
//!   commands, the virtual cell's ground truth), same rules.
//! * [`catalogue`]: every service the cell uses, with its name, history, buffer sizes and
//!   port limits, in one table.
//! * [`fingerprint`]: the schema fingerprint. Services are created with it as an attribute
//!   and opened only by processes that carry the same one, so a process built from other
//!   sources refuses to connect with an error that says so ([`bus::BusError::SchemaMismatch`]).
//!
//! [`bus::CellBus`] opens the node under the user's private iceoryx2 root ([`root`]), cleans
//! stale shared memory of crashed processes and hands out typed ports for catalogue entries.

pub mod bus;
pub mod catalogue;
pub mod cell_messages;
pub mod fingerprint;
pub mod messages;
pub mod process;
pub mod root;
pub mod time;

pub use bus::{BusError, CellBus};
pub use catalogue::ServiceSpec;
pub use cell_messages::*;
pub use fingerprint::{SCHEMA_FINGERPRINT, SCHEMA_VERSION};
pub use messages::*;
