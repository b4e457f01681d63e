//! Choosing a CAN transport at run time from a string (config file, command line), with
//! static dispatch.
//!
//! # The spec rule
//!
//! | spec | transport |
//! | --- | --- |
//! | `virtual:<name>` | the shared-memory [`VirtualCanBus`] `<name>` |
//! | `socketcan:<ifname>` | the SocketCAN interface `<ifname>` ([`SocketCanBus`]) |
//! | `can<N>`, `vcan<N>`, `vxcan<N>`, `slcan<N>` (bare, `N` = decimal digits) | SocketCAN, like the prefix |
//! | any other bare name, e.g. `cell` or `arm_bus` | the virtual bus of that name |
//!
//! So the default is the virtual bus (the cell runs on a laptop), and the usual Linux CAN
//! interface names mean what they mean on Linux. To use a virtual bus called `can0`, write
//! `virtual:can0`; for a SocketCAN interface with another name, `socketcan:<ifname>`.
//! [`CanBusSpec`]'s `Display` always prints the explicit, prefixed form.

use super::socketcan_bus::{MAX_IFNAME_LEN, valid_ifname};
use super::virtual_bus::{MAX_BUS_NAME_LEN, valid_bus_name};
use super::{CanBus, CanError, CanFrame, SocketCanBus, VirtualCanBus};
use core::fmt;
use core::str::FromStr;
use shm_schema::CellBus;

/// Which CAN transport to open, parsed from a string (see the [module docs](self)).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum CanBusSpec {
    /// A shared-memory virtual bus of the cell.
    Virtual(String),
    /// A Linux SocketCAN interface.
    SocketCan(String),
}

/// Why a string is not a [`CanBusSpec`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CanBusSpecError {
    #[error(
        "CAN bus spec {spec:?}: virtual bus name {name:?} is invalid: use 1-{MAX_BUS_NAME_LEN} \
         characters from [A-Za-z0-9_-]"
    )]
    /// The virtual bus name is not 1-15 characters from `[A-Za-z0-9_-]`.
    InvalidVirtualName {
        /// The whole spec as given.
        spec: String,
        /// The name part.
        name: String,
    },
    #[error(
        "CAN bus spec {spec:?}: interface name {name:?} is invalid: use 1-{MAX_IFNAME_LEN} \
         characters from [A-Za-z0-9_.-]"
    )]
    /// The interface name is not 1-15 characters from `[A-Za-z0-9_.-]`.
    InvalidInterfaceName {
        /// The whole spec as given.
        spec: String,
        /// The name part.
        name: String,
    },
    #[error(
        "CAN bus spec {spec:?}: unknown transport {prefix:?}: use virtual:<name> or \
         socketcan:<ifname>"
    )]
    /// The part before `:` is neither `virtual` nor `socketcan`.
    UnknownTransport {
        /// The whole spec as given.
        spec: String,
        /// The part before `:`.
        prefix: String,
    },
}

/// Whether a bare name looks like a Linux CAN interface (`can0`, `vcan12`, `vxcan1`,
/// `slcan0`).
fn looks_like_linux_can(name: &str) -> bool {
    ["vxcan", "slcan", "vcan", "can"].iter().any(|prefix| {
        name.strip_prefix(prefix)
            .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
    })
}

impl CanBusSpec {
    /// Parses a spec by the rule in the [module docs](self).
    pub fn parse(spec: &str) -> Result<Self, CanBusSpecError> {
        let virtual_bus = |name: &str| {
            if valid_bus_name(name) {
                Ok(Self::Virtual(name.to_owned()))
            } else {
                Err(CanBusSpecError::InvalidVirtualName {
                    spec: spec.to_owned(),
                    name: name.to_owned(),
                })
            }
        };
        let socketcan = |name: &str| {
            if valid_ifname(name) {
                Ok(Self::SocketCan(name.to_owned()))
            } else {
                Err(CanBusSpecError::InvalidInterfaceName {
                    spec: spec.to_owned(),
                    name: name.to_owned(),
                })
            }
        };
        match spec.split_once(':') {
            Some(("virtual", name)) => virtual_bus(name),
            Some(("socketcan", name)) => socketcan(name),
            Some((prefix, _)) => Err(CanBusSpecError::UnknownTransport {
                spec: spec.to_owned(),
                prefix: prefix.to_owned(),
            }),
            None if looks_like_linux_can(spec) => socketcan(spec),
            None => virtual_bus(spec),
        }
    }

    /// The bus or interface name without the transport prefix.
    pub fn name(&self) -> &str {
        match self {
            Self::Virtual(name) | Self::SocketCan(name) => name,
        }
    }

    /// Opens an endpoint on the bus this spec names. `cell` is used by virtual buses only
    /// (a SocketCAN interface does not need it).
    pub fn open(&self, cell: &CellBus) -> Result<AnyCanBus, CanError> {
        match self {
            Self::Virtual(name) => VirtualCanBus::open(cell, name).map(AnyCanBus::Virtual),
            Self::SocketCan(name) => SocketCanBus::open(name).map(AnyCanBus::SocketCan),
        }
    }
}

impl FromStr for CanBusSpec {
    type Err = CanBusSpecError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::parse(s)
    }
}

impl fmt::Display for CanBusSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Virtual(name) => write!(f, "virtual:{name}"),
            Self::SocketCan(name) => write!(f, "socketcan:{name}"),
        }
    }
}

/// Any of the cell's CAN transports, dispatched statically (no `Box<dyn CanBus>`).
#[derive(Debug)]
pub enum AnyCanBus {
    /// A shared-memory virtual bus endpoint.
    Virtual(VirtualCanBus),
    /// A SocketCAN socket.
    SocketCan(SocketCanBus),
}

impl AnyCanBus {
    /// Opens the bus `spec` names; see [`CanBusSpec::open`].
    pub fn open(spec: &CanBusSpec, cell: &CellBus) -> Result<Self, CanError> {
        spec.open(cell)
    }
}

impl From<VirtualCanBus> for AnyCanBus {
    fn from(bus: VirtualCanBus) -> Self {
        Self::Virtual(bus)
    }
}

impl From<SocketCanBus> for AnyCanBus {
    fn from(bus: SocketCanBus) -> Self {
        Self::SocketCan(bus)
    }
}

impl CanBus for AnyCanBus {
    fn transmit(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        match self {
            Self::Virtual(bus) => bus.transmit(frame),
            Self::SocketCan(bus) => bus.transmit(frame),
        }
    }

    fn receive(&mut self) -> Result<Option<CanFrame>, CanError> {
        match self {
            Self::Virtual(bus) => bus.receive(),
            Self::SocketCan(bus) => bus.receive(),
        }
    }

    fn malformed_frames(&self) -> u64 {
        match self {
            Self::Virtual(bus) => bus.malformed_frames(),
            Self::SocketCan(bus) => bus.malformed_frames(),
        }
    }

    fn last_frame_bus_time_ns(&self) -> Option<u64> {
        match self {
            Self::Virtual(bus) => bus.last_frame_bus_time_ns(),
            Self::SocketCan(bus) => bus.last_frame_bus_time_ns(),
        }
    }

    fn take_bus_fault(&mut self) -> Option<super::BusFault> {
        match self {
            Self::Virtual(bus) => bus.take_bus_fault(),
            Self::SocketCan(bus) => bus.take_bus_fault(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(name: &str) -> CanBusSpec {
        CanBusSpec::Virtual(name.to_owned())
    }
    fn s(name: &str) -> CanBusSpec {
        CanBusSpec::SocketCan(name.to_owned())
    }

    #[test]
    fn explicit_prefixes_win() {
        assert_eq!(CanBusSpec::parse("virtual:cell"), Ok(v("cell")));
        assert_eq!(CanBusSpec::parse("virtual:can0"), Ok(v("can0")));
        assert_eq!(CanBusSpec::parse("socketcan:vcan0"), Ok(s("vcan0")));
        assert_eq!(CanBusSpec::parse("socketcan:my.bus"), Ok(s("my.bus")));
    }

    #[test]
    fn linux_can_names_mean_socketcan_and_other_bare_names_the_virtual_bus() {
        for name in ["can0", "vcan0", "vcan12", "vxcan1", "slcan0"] {
            assert_eq!(CanBusSpec::parse(name), Ok(s(name)), "{name}");
        }
        for name in ["cell", "arm_bus", "can", "vcan", "cana", "can0x", "mycan0"] {
            assert_eq!(CanBusSpec::parse(name), Ok(v(name)), "{name}");
        }
    }

    #[test]
    fn bad_specs_are_refused_with_the_reason() {
        assert!(matches!(
            CanBusSpec::parse("serial:x"),
            Err(CanBusSpecError::UnknownTransport { .. })
        ));
        assert!(matches!(
            CanBusSpec::parse("virtual:"),
            Err(CanBusSpecError::InvalidVirtualName { .. })
        ));
        assert!(matches!(
            CanBusSpec::parse("virtual:a.b"),
            Err(CanBusSpecError::InvalidVirtualName { .. })
        ));
        assert!(matches!(
            CanBusSpec::parse("socketcan:a/b"),
            Err(CanBusSpecError::InvalidInterfaceName { .. })
        ));
        assert!(matches!(
            CanBusSpec::parse("much_too_long_bus_name"),
            Err(CanBusSpecError::InvalidVirtualName { .. })
        ));
        let msg = CanBusSpec::parse("").unwrap_err().to_string();
        assert!(msg.contains("[A-Za-z0-9_-]"), "{msg}");
    }

    #[test]
    fn display_is_explicit_and_parses_back() {
        for spec in ["cell", "can0", "virtual:can0", "socketcan:x.y"] {
            let parsed = CanBusSpec::parse(spec).unwrap();
            assert_eq!(CanBusSpec::parse(&parsed.to_string()), Ok(parsed.clone()));
            assert!(parsed.to_string().contains(':'));
        }
    }
}
