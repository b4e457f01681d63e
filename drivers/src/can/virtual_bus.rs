//! A virtual CAN bus over iceoryx2 shared memory, for hosts whose kernel has no CAN.
//!
//! Every endpoint of bus `<name>` in cell `<instance>` owns one publisher and one subscriber
//! on the service `markcell/<instance>/vcan/<name>` (QoS:
//! [`shm_schema::catalogue::VIRTUAL_CAN_BUS`]) and carries raw [`CanWireFrame`]s, the same
//! `can_id` encoding and data bytes as a Linux `struct can_frame`. It behaves like a set of
//! raw SocketCAN sockets on one interface:
//!
//! * every endpoint receives every frame sent by every *other* endpoint, in send order per
//!   sender; an endpoint never receives its own frames (each endpoint stamps a random
//!   non-zero 64-bit `sender` id and skips frames that carry its own);
//! * there is no history: an endpoint sees only the frames sent after it was opened (like a
//!   socket bound after the frame went by);
//! * each endpoint buffers up to 1024 frames (its own included, because iceoryx2 delivers
//!   them too before they are skipped); when it is not drained, the oldest are overwritten,
//!   like a socket receive queue overflowing;
//! * a frame written by a foreign process with `len > 8` or a `can_id` that is a remote,
//!   error or out-of-range id is dropped and counted in [`CanBus::malformed_frames`].
//!
//! # Connections and late joiners
//!
//! iceoryx2 connects a publisher to a subscriber lazily: `send` and `receive` first check a
//! change counter of the service's port list (one atomic load) and, only when ports came or
//! went, (re)establish the connections. So an endpoint opened after the others receives
//! every frame sent after it was opened without any extra call (tested in
//! `drivers/tests/can_conformance.rs`). [`VirtualCanBus::update_connections`] does the same
//! check explicitly, for a process that wants connection set-up out of its hard loop.
//!
//! One difference from a real bus follows: a receiver connects to a new sender on its own
//! next `receive` (or `update_connections`). Frames of a sender that opened, sent and closed
//! again entirely between two `receive` calls of a receiver are lost for that receiver. Frames
//! of a sender that closes after the receiver has polled once are still delivered (iceoryx2
//! keeps a closed sender's undelivered frames). A loop that polls every period is not
//! affected unless a peer lives for less than one period.
//!
//! # Real-time behaviour
//!
//! After [`VirtualCanBus::open`], neither call blocks or takes a lock shared with other
//! processes, and [`CanBus::receive`] does not allocate. [`CanBus::transmit`] allocates once
//! per frame *inside iceoryx2 0.10*: every `Publisher::loan_uninit` creates an `Rc` for the
//! sample's shared state (upstream issue eclipse-iceoryx/iceoryx2#101) and frees it when the
//! sample is sent, so it is served from the thread's malloc cache; every iceoryx2 publisher
//! does the same, not only this bus. Both figures are pinned by a counting-allocator test
//! (`drivers/tests/can_no_alloc.rs`). When an endpoint joins or leaves, the next call of every
//! other endpoint also sets up or tears down the connection inside iceoryx2, which allocates:
//! open every endpoint before the hard loop starts. Error paths allocate (the error names the
//! bus).

use super::{CanBus, CanError, CanFrame, CanId};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::ipc;
use shm_schema::catalogue::VIRTUAL_CAN_BUS;
use shm_schema::{CanWireFrame, CellBus};

/// Longest virtual bus name, like a Linux interface name (`IFNAMSIZ - 1`).
pub const MAX_BUS_NAME_LEN: usize = 15;

/// Whether `name` is a valid virtual bus name: 1..=15 characters from `[A-Za-z0-9_-]`.
pub fn valid_bus_name(name: &str) -> bool {
    (1..=MAX_BUS_NAME_LEN).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// The interface label used in error messages: `virtual:<name>`.
fn label(name: &str) -> String {
    format!("virtual:{name}")
}

/// One endpoint on a virtual CAN bus (see the [module docs](self)).
#[derive(Debug)]
pub struct VirtualCanBus {
    publisher: Publisher<ipc::Service, CanWireFrame, ()>,
    subscriber: Subscriber<ipc::Service, CanWireFrame, ()>,
    sender: u64,
    malformed: u64,
    /// The sender's stamp of the frame `receive` returned last (0: none yet).
    last_tx_ns: u64,
    name: heapless::String<MAX_BUS_NAME_LEN>,
}

impl VirtualCanBus {
    /// Opens an endpoint on virtual bus `bus_name` of the cell `bus` belongs to, creating the
    /// bus if this is its first endpoint.
    ///
    /// Fails with [`CanError::Open`] when the name is not 1..=15 characters from
    /// `[A-Za-z0-9_-]`, when the service exists with another schema or layout, or when the
    /// bus already has its maximum of 16 endpoints.
    pub fn open(bus: &CellBus, bus_name: &str) -> Result<Self, CanError> {
        let open_err = |detail: String| CanError::Open {
            interface: label(bus_name),
            detail,
        };
        if !valid_bus_name(bus_name) {
            return Err(open_err(format!(
                "invalid virtual bus name: use 1-{MAX_BUS_NAME_LEN} characters from [A-Za-z0-9_-]"
            )));
        }
        let mut name = heapless::String::new();
        name.push_str(bus_name)
            .map_err(|_| open_err("bus name too long".to_owned()))?;
        let subscriber = bus
            .subscriber_at::<CanWireFrame>(&VIRTUAL_CAN_BUS, Some(bus_name))
            .map_err(|e| open_err(e.to_string()))?;
        let publisher = bus
            .publisher_at::<CanWireFrame>(&VIRTUAL_CAN_BUS, Some(bus_name))
            .map_err(|e| open_err(e.to_string()))?;
        let sender = random_sender_id().map_err(open_err)?;
        Ok(Self {
            publisher,
            subscriber,
            sender,
            malformed: 0,
            last_tx_ns: 0,
            name,
        })
    }

    /// The bus name (without the `virtual:` prefix).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// This endpoint's random, non-zero sender id (the `sender` field of its frames).
    pub fn sender_id(&self) -> u64 {
        self.sender
    }

    /// Connects to endpoints that joined (and forgets those that left) since the last call,
    /// now rather than on the next transmit or receive. Cheap when nothing changed; allocates
    /// inside iceoryx2 when something did.
    pub fn update_connections(&self) -> Result<(), CanError> {
        self.publisher
            .update_connections()
            .map_err(|e| CanError::Transmit {
                interface: label(&self.name),
                detail: format!("cannot connect to the other endpoints: {e:?}"),
            })?;
        self.subscriber
            .update_connections()
            .map_err(|e| CanError::Receive {
                interface: label(&self.name),
                detail: format!("cannot connect to the other endpoints: {e:?}"),
            })
    }
}

impl CanBus for VirtualCanBus {
    fn transmit(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        let mut data = [0u8; 8];
        data[..frame.len()].copy_from_slice(frame.data());
        let wire = CanWireFrame {
            tx_ns: shm_schema::time::monotonic_ns(),
            sender: self.sender,
            can_id: frame.id().to_socketcan(),
            len: frame.len() as u8,
            reserved: [0; 3],
            data,
        };
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| CanError::Transmit {
                interface: label(&self.name),
                detail: format!("no shared memory for the frame: {e:?}"),
            })?;
        sample
            .write_payload(wire)
            .send()
            .map(|_receivers| ())
            .map_err(|e| CanError::Transmit {
                interface: label(&self.name),
                detail: format!("{e:?}"),
            })
    }

    fn receive(&mut self) -> Result<Option<CanFrame>, CanError> {
        loop {
            let sample = self.subscriber.receive().map_err(|e| CanError::Receive {
                interface: label(&self.name),
                detail: format!("{e:?}"),
            })?;
            let Some(sample) = sample else {
                return Ok(None);
            };
            let wire = *sample.payload();
            drop(sample);
            if wire.sender == self.sender {
                continue;
            }
            match decode_wire(&wire) {
                Some(frame) => {
                    self.last_tx_ns = wire.tx_ns;
                    return Ok(Some(frame));
                }
                None => self.malformed = self.malformed.saturating_add(1),
            }
        }
    }

    fn malformed_frames(&self) -> u64 {
        self.malformed
    }

    /// The sender's `tx_ns`, taken just before it handed the frame to shared memory. A
    /// foreign writer may put anything there: a zero stamp, or one later than now, is no
    /// stamp (`None`).
    fn last_frame_bus_time_ns(&self) -> Option<u64> {
        let t = self.last_tx_ns;
        (t != 0 && t <= shm_schema::time::monotonic_ns()).then_some(t)
    }
}

/// The frame a wire record carries, or `None` when its length or id is invalid.
fn decode_wire(wire: &CanWireFrame) -> Option<CanFrame> {
    let len = usize::from(wire.len);
    if len > wire.data.len() {
        return None;
    }
    let id = CanId::from_socketcan(wire.can_id).ok()?;
    CanFrame::new(id, &wire.data[..len]).ok()
}

/// A random non-zero 64-bit id from the kernel's entropy pool.
fn random_sender_id() -> Result<u64, String> {
    for _ in 0..8 {
        let mut bytes = [0u8; 8];
        // SAFETY: getrandom writes at most `bytes.len()` bytes into the buffer we own.
        let n = unsafe { libc::getrandom(bytes.as_mut_ptr().cast(), bytes.len(), 0) };
        if n == bytes.len() as isize {
            let id = u64::from_ne_bytes(bytes);
            if id != 0 {
                return Ok(id);
            }
        }
    }
    Err(format!(
        "cannot draw a random sender id: getrandom failed ({})",
        std::io::Error::last_os_error()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wire(can_id: u32, len: u8) -> CanWireFrame {
        CanWireFrame {
            can_id,
            len,
            data: [1, 2, 3, 4, 5, 6, 7, 8],
            ..CanWireFrame::default()
        }
    }

    #[test]
    fn bus_names_are_like_interface_names() {
        assert!(valid_bus_name("arm"));
        assert!(valid_bus_name("cell_bus-0"));
        assert!(valid_bus_name("abcdefghijklmno"));
        assert!(!valid_bus_name("abcdefghijklmnop"));
        assert!(!valid_bus_name(""));
        assert!(!valid_bus_name("a/b"));
        assert!(!valid_bus_name("a b"));
        assert!(!valid_bus_name("a:b"));
    }

    #[test]
    fn wire_decoding_refuses_long_rtr_error_and_out_of_range_frames() {
        assert_eq!(
            decode_wire(&wire(0x123, 3)).map(|f| (f.id(), f.len())),
            Some((CanId::Standard(0x123), 3))
        );
        assert!(decode_wire(&wire(0x8000_0000 | 0x1ABC_DEF0, 8)).is_some());
        assert!(decode_wire(&wire(0x123, 9)).is_none());
        assert!(decode_wire(&wire(0x123, 255)).is_none());
        assert!(decode_wire(&wire(0x4000_0123, 0)).is_none());
        assert!(decode_wire(&wire(0x2000_0004, 8)).is_none());
        assert!(decode_wire(&wire(0x800, 1)).is_none());
    }

    #[test]
    fn sender_ids_are_random_and_non_zero() {
        let a = random_sender_id().unwrap();
        let b = random_sender_id().unwrap();
        assert_ne!(a, 0);
        assert_ne!(a, b);
    }
}
