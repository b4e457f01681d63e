//! One conformance suite for every [`CanBus`] implementation, written once.
//!
//! Each case takes a [`Fixture`], which opens endpoints on a fresh bus (or on an existing
//! interface such as `vcan0`, drained first) and can put raw, possibly invalid, frames on it.
//! A case returns `Err(Failure)` naming itself and what was wrong; it never panics and never
//! waits longer than [`DELIVERY_TIMEOUT`] for a frame, so a broken transport fails instead of
//! hanging. Nothing here asserts how fast anything is.
//!
//! Run it for the virtual bus with [`VirtualFixture`] (see `drivers/tests/can_conformance.rs`)
//! and, in a guest with SocketCAN, for `vcan0` with [`SocketCanFixture`]:
//!
//! ```no_run
//! # fn main() -> Result<(), drivers::can::conformance::Failure> {
//! use drivers::can::conformance::{SocketCanFixture, run_all};
//! run_all(&mut SocketCanFixture::new("vcan0"))
//! # }
//! ```
//!
//! On a real interface, run the cases one at a time (`--test-threads=1`): endpoints of two
//! cases running at once on one interface would see each other's frames.

use super::{CanBus, CanFrame, CanId, SocketCanBus, VirtualCanBus};
use shm_schema::catalogue::VIRTUAL_CAN_BUS;
use shm_schema::{CanWireFrame, CellBus};
use std::time::{Duration, Instant};

/// The longest a case waits for one expected frame before it fails.
pub const DELIVERY_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a case polls to be sure that no (further) frame arrives.
pub const QUIET_WINDOW: Duration = Duration::from_millis(20);

/// A failed conformance case.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("CAN conformance case `{case}` failed: {detail}")]
pub struct Failure {
    /// The case's function name.
    pub case: &'static str,
    /// What was expected and what happened.
    pub detail: String,
}

/// What a transport under test must provide besides [`CanBus`].
pub trait Fixture {
    /// The transport under test.
    type Bus: CanBus;

    /// Opens `n` endpoints on a fresh bus; later [`Fixture::join`] and
    /// [`Fixture::inject_raw`] calls act on this bus. On a shared interface, the endpoints
    /// are drained of anything pending before they are returned.
    fn open(&mut self, n: usize) -> Result<Vec<Self::Bus>, String>;

    /// Opens one more endpoint on the bus of the last [`Fixture::open`].
    fn join(&mut self) -> Result<Self::Bus, String>;

    /// Puts a raw frame on the bus of the last [`Fixture::open`] without validating it
    /// (`can_id` in SocketCAN encoding). Returns whether the frame is expected to reach the
    /// other endpoints: `Ok(false)` when this transport refuses or filters such a frame
    /// before any endpoint sees it (the kernel refuses `len > 8` and filters error frames).
    fn inject_raw(&mut self, can_id: u32, len: u8, data: [u8; 8]) -> Result<bool, String>;
}

/// Every case, in order; stops at the first failure.
pub fn run_all<F: Fixture>(fixture: &mut F) -> Result<(), Failure> {
    frames_arrive_in_order_with_exact_content(fixture)?;
    standard_and_extended_ids_stay_distinct(fixture)?;
    an_endpoint_does_not_receive_its_own_frames(fixture)?;
    every_other_endpoint_receives_each_frame(fixture)?;
    empty_receive_returns_none(fixture)?;
    a_burst_of_500_frames_is_delivered_without_loss(fixture)?;
    malformed_frames_are_counted_and_skipped(fixture)?;
    a_late_joiner_receives_frames_sent_after_it_opened(fixture)?;
    a_dropped_endpoint_does_not_disturb_the_others(fixture)?;
    Ok(())
}

fn fail(case: &'static str, detail: impl Into<String>) -> Failure {
    Failure {
        case,
        detail: detail.into(),
    }
}

fn open<F: Fixture>(fixture: &mut F, n: usize, case: &'static str) -> Result<Vec<F::Bus>, Failure> {
    let buses = fixture
        .open(n)
        .map_err(|e| fail(case, format!("cannot open {n} endpoints: {e}")))?;
    if buses.len() != n {
        return Err(fail(
            case,
            format!("fixture opened {} endpoints, asked for {n}", buses.len()),
        ));
    }
    Ok(buses)
}

fn frame(case: &'static str, id: CanId, data: &[u8]) -> Result<CanFrame, Failure> {
    CanFrame::new(id, data).map_err(|e| fail(case, format!("test frame invalid: {e}")))
}

/// A frame whose first two data bytes carry `seq`, to check order and loss.
fn seq_frame(case: &'static str, id: CanId, seq: u16) -> Result<CanFrame, Failure> {
    let [hi, lo] = seq.to_be_bytes();
    frame(case, id, &[hi, lo, 0xA5, !hi, !lo])
}

fn send<B: CanBus>(
    bus: &mut B,
    f: &CanFrame,
    case: &'static str,
    who: &str,
) -> Result<(), Failure> {
    bus.transmit(f)
        .map_err(|e| fail(case, format!("{who}: transmit of {f:?} failed: {e}")))
}

/// The next frame within [`DELIVERY_TIMEOUT`].
fn recv<B: CanBus>(bus: &mut B, case: &'static str, who: &str) -> Result<CanFrame, Failure> {
    let deadline = Instant::now() + DELIVERY_TIMEOUT;
    loop {
        match bus.receive() {
            Ok(Some(f)) => return Ok(f),
            Ok(None) if Instant::now() < deadline => std::thread::yield_now(),
            Ok(None) => {
                return Err(fail(
                    case,
                    format!("{who}: no frame arrived within {DELIVERY_TIMEOUT:?}"),
                ));
            }
            Err(e) => return Err(fail(case, format!("{who}: receive failed: {e}"))),
        }
    }
}

fn expect<B: CanBus>(
    bus: &mut B,
    expected: &CanFrame,
    case: &'static str,
    who: &str,
) -> Result<(), Failure> {
    let got = recv(bus, case, who)?;
    if got != *expected {
        return Err(fail(
            case,
            format!("{who}: expected {expected:?}, received {got:?}"),
        ));
    }
    Ok(())
}

/// Polls for [`QUIET_WINDOW`] and fails if any frame arrives.
fn expect_quiet<B: CanBus>(bus: &mut B, case: &'static str, who: &str) -> Result<(), Failure> {
    let deadline = Instant::now() + QUIET_WINDOW;
    loop {
        match bus.receive() {
            Ok(Some(f)) => {
                return Err(fail(case, format!("{who}: unexpected frame {f:?}")));
            }
            Ok(None) if Instant::now() < deadline => std::thread::yield_now(),
            Ok(None) => return Ok(()),
            Err(e) => return Err(fail(case, format!("{who}: receive failed: {e}"))),
        }
    }
}

/// Standard and extended ids at their limits, every length 0..=8, distinct data.
fn varied_frames(case: &'static str) -> Result<Vec<CanFrame>, Failure> {
    let ids = [
        CanId::Standard(0),
        CanId::Standard(0x123),
        CanId::Standard(CanId::STANDARD_MAX),
        CanId::Extended(0),
        CanId::Extended(0x123),
        CanId::Extended(CanId::EXTENDED_MAX),
    ];
    let mut frames = Vec::new();
    for (i, id) in ids.into_iter().enumerate() {
        for len in 0..=8usize {
            let data: Vec<u8> = (0..len).map(|k| (i * 31 + len * 7 + k) as u8).collect();
            frames.push(frame(case, id, &data)?);
        }
    }
    Ok(frames)
}

/// Frames sent by one endpoint arrive at another in send order, with exact id, length and
/// data, for standard and extended ids of every length.
pub fn frames_arrive_in_order_with_exact_content<F: Fixture>(
    fixture: &mut F,
) -> Result<(), Failure> {
    const CASE: &str = "frames_arrive_in_order_with_exact_content";
    let mut buses = open(fixture, 2, CASE)?;
    let frames = varied_frames(CASE)?;
    for f in &frames {
        send(&mut buses[0], f, CASE, "endpoint 0")?;
    }
    for f in &frames {
        expect(&mut buses[1], f, CASE, "endpoint 1")?;
    }
    expect_quiet(&mut buses[1], CASE, "endpoint 1")
}

/// A standard and an extended frame with the same numeric id are different frames.
pub fn standard_and_extended_ids_stay_distinct<F: Fixture>(fixture: &mut F) -> Result<(), Failure> {
    const CASE: &str = "standard_and_extended_ids_stay_distinct";
    let mut buses = open(fixture, 2, CASE)?;
    let std_frame = frame(CASE, CanId::Standard(0x555), &[1])?;
    let ext_frame = frame(CASE, CanId::Extended(0x555), &[2])?;
    send(&mut buses[0], &std_frame, CASE, "endpoint 0")?;
    send(&mut buses[0], &ext_frame, CASE, "endpoint 0")?;
    let a = recv(&mut buses[1], CASE, "endpoint 1")?;
    let b = recv(&mut buses[1], CASE, "endpoint 1")?;
    if a.id() != CanId::Standard(0x555) || b.id() != CanId::Extended(0x555) {
        return Err(fail(
            CASE,
            format!("expected Standard(0x555) then Extended(0x555), got {a:?} then {b:?}"),
        ));
    }
    Ok(())
}

/// An endpoint does not receive the frames it transmitted.
pub fn an_endpoint_does_not_receive_its_own_frames<F: Fixture>(
    fixture: &mut F,
) -> Result<(), Failure> {
    const CASE: &str = "an_endpoint_does_not_receive_its_own_frames";
    let mut buses = open(fixture, 2, CASE)?;
    let f = frame(CASE, CanId::Standard(0x10), &[0xEE; 8])?;
    send(&mut buses[0], &f, CASE, "endpoint 0")?;
    // Once the other endpoint has it, the frame has been delivered everywhere it goes.
    expect(&mut buses[1], &f, CASE, "endpoint 1")?;
    expect_quiet(&mut buses[0], CASE, "endpoint 0 (the sender)")
}

/// With four endpoints each sending three frames, each endpoint receives the nine frames of
/// the other three, each sender's in its send order.
pub fn every_other_endpoint_receives_each_frame<F: Fixture>(
    fixture: &mut F,
) -> Result<(), Failure> {
    const CASE: &str = "every_other_endpoint_receives_each_frame";
    const N: usize = 4;
    const PER_SENDER: u16 = 3;
    let mut buses = open(fixture, N, CASE)?;
    for (i, bus) in buses.iter_mut().enumerate() {
        for seq in 0..PER_SENDER {
            let f = seq_frame(CASE, CanId::Standard(0x100 + i as u16), seq)?;
            send(bus, &f, CASE, &format!("endpoint {i}"))?;
        }
    }
    for (i, bus) in buses.iter_mut().enumerate() {
        let who = format!("endpoint {i}");
        let mut next_seq = [0u16; N];
        for _ in 0..(N - 1) * PER_SENDER as usize {
            let f = recv(bus, CASE, &who)?;
            let sender = (f.id().raw() as usize).wrapping_sub(0x100);
            if sender >= N || sender == i {
                return Err(fail(CASE, format!("{who}: unexpected frame {f:?}")));
            }
            let expected = seq_frame(CASE, f.id(), next_seq[sender])?;
            if f != expected {
                return Err(fail(
                    CASE,
                    format!("{who}: from endpoint {sender} expected {expected:?}, got {f:?}"),
                ));
            }
            next_seq[sender] += 1;
        }
        expect_quiet(bus, CASE, &who)?;
    }
    Ok(())
}

/// `receive` on an endpoint with nothing pending returns `Ok(None)`, repeatedly.
pub fn empty_receive_returns_none<F: Fixture>(fixture: &mut F) -> Result<(), Failure> {
    const CASE: &str = "empty_receive_returns_none";
    let mut buses = open(fixture, 2, CASE)?;
    for (i, bus) in buses.iter_mut().enumerate() {
        for _ in 0..100 {
            match bus.receive() {
                Ok(None) => {}
                Ok(Some(f)) => return Err(fail(CASE, format!("endpoint {i}: got {f:?}"))),
                Err(e) => return Err(fail(CASE, format!("endpoint {i}: receive failed: {e}"))),
            }
        }
    }
    Ok(())
}

/// 500 frames sent back to back (the receiver draining every 32 frames, as a 1 kHz loop
/// would) all arrive, in order.
pub fn a_burst_of_500_frames_is_delivered_without_loss<F: Fixture>(
    fixture: &mut F,
) -> Result<(), Failure> {
    const CASE: &str = "a_burst_of_500_frames_is_delivered_without_loss";
    const BURST: u16 = 500;
    const DRAIN_EVERY: u16 = 32;
    let mut buses = open(fixture, 2, CASE)?;
    let (tx, rx) = buses.split_at_mut(1);
    let (tx, rx) = (&mut tx[0], &mut rx[0]);
    let id = CanId::Extended(0x0ABC_DE00);
    let mut received = 0u16;
    for seq in 0..BURST {
        send(tx, &seq_frame(CASE, id, seq)?, CASE, "sender")?;
        if seq % DRAIN_EVERY == DRAIN_EVERY - 1 || seq == BURST - 1 {
            while received <= seq {
                let expected = seq_frame(CASE, id, received)?;
                expect(rx, &expected, CASE, &format!("receiver, frame {received}"))?;
                received += 1;
            }
        }
    }
    expect_quiet(rx, CASE, "receiver")
}

/// Raw frames with `len > 8`, a remote (RTR) id, an error-frame id or an out-of-range
/// standard id are not returned by `receive`; each that reaches an endpoint is counted in
/// `malformed_frames`, and a valid frame after them still arrives intact.
pub fn malformed_frames_are_counted_and_skipped<F: Fixture>(
    fixture: &mut F,
) -> Result<(), Failure> {
    const CASE: &str = "malformed_frames_are_counted_and_skipped";
    let mut buses = open(fixture, 2, CASE)?;
    let before = buses[1].malformed_frames();
    let bad: [(u32, u8, &str); 5] = [
        (0x123, 12, "len 12"),
        (0x123, 255, "len 255"),
        (0x4000_0123, 0, "RTR"),
        (0x2000_0004, 8, "error frame"),
        (0x0000_0800, 1, "standard id 0x800"),
    ];
    let mut expected_count = 0u64;
    for (can_id, len, what) in bad {
        let reaches = fixture
            .inject_raw(can_id, len, [0xBA; 8])
            .map_err(|e| fail(CASE, format!("cannot inject a {what} frame: {e}")))?;
        expected_count += u64::from(reaches);
    }
    let good = frame(CASE, CanId::Standard(0x321), &[1, 2, 3])?;
    send(&mut buses[0], &good, CASE, "endpoint 0")?;
    expect(&mut buses[1], &good, CASE, "endpoint 1")?;
    expect_quiet(&mut buses[1], CASE, "endpoint 1")?;
    let counted = buses[1].malformed_frames() - before;
    if counted != expected_count {
        return Err(fail(
            CASE,
            format!("endpoint 1 counted {counted} malformed frames, expected {expected_count}"),
        ));
    }
    Ok(())
}

/// An endpoint opened after frames went by does not see them (no history), but receives
/// every frame sent after it opened, and the others receive its frames.
pub fn a_late_joiner_receives_frames_sent_after_it_opened<F: Fixture>(
    fixture: &mut F,
) -> Result<(), Failure> {
    const CASE: &str = "a_late_joiner_receives_frames_sent_after_it_opened";
    let mut buses = open(fixture, 2, CASE)?;
    let before = frame(CASE, CanId::Standard(0x1), &[1])?;
    let after = frame(CASE, CanId::Standard(0x2), &[2])?;
    let from_joiner = frame(CASE, CanId::Standard(0x3), &[3])?;
    send(&mut buses[0], &before, CASE, "endpoint 0")?;
    expect(&mut buses[1], &before, CASE, "endpoint 1")?;
    let mut joiner = fixture
        .join()
        .map_err(|e| fail(CASE, format!("cannot open the late endpoint: {e}")))?;
    send(&mut buses[0], &after, CASE, "endpoint 0")?;
    expect(&mut joiner, &after, CASE, "late endpoint")?;
    expect(&mut buses[1], &after, CASE, "endpoint 1")?;
    send(&mut joiner, &from_joiner, CASE, "late endpoint")?;
    expect(&mut buses[0], &from_joiner, CASE, "endpoint 0")?;
    expect(&mut buses[1], &from_joiner, CASE, "endpoint 1")?;
    expect_quiet(&mut joiner, CASE, "late endpoint")
}

/// Closing one endpoint leaves the others exchanging frames as before, and a frame it sent
/// just before closing is still delivered to endpoints that were polling (each endpoint
/// polls once after opening, as a running loop does: the virtual bus connects a receiver to
/// a new sender on the receiver's next `receive`).
pub fn a_dropped_endpoint_does_not_disturb_the_others<F: Fixture>(
    fixture: &mut F,
) -> Result<(), Failure> {
    const CASE: &str = "a_dropped_endpoint_does_not_disturb_the_others";
    let mut buses = open(fixture, 3, CASE)?;
    for (i, bus) in buses.iter_mut().enumerate() {
        if let Some(f) = bus
            .receive()
            .map_err(|e| fail(CASE, format!("endpoint {i}: receive failed: {e}")))?
        {
            return Err(fail(CASE, format!("endpoint {i}: unexpected frame {f:?}")));
        }
    }
    let first = frame(CASE, CanId::Standard(0x40), &[4])?;
    send(&mut buses[2], &first, CASE, "endpoint 2")?;
    drop(buses.pop());
    expect(&mut buses[0], &first, CASE, "endpoint 0")?;
    expect(&mut buses[1], &first, CASE, "endpoint 1")?;
    let f = frame(CASE, CanId::Standard(0x41), &[5])?;
    send(&mut buses[0], &f, CASE, "endpoint 0")?;
    expect(&mut buses[1], &f, CASE, "endpoint 1")?;
    let g = frame(CASE, CanId::Standard(0x42), &[6])?;
    send(&mut buses[1], &g, CASE, "endpoint 1")?;
    expect(&mut buses[0], &g, CASE, "endpoint 0")
}

fn drain<B: CanBus>(bus: &mut B) -> Result<(), String> {
    let deadline = Instant::now() + QUIET_WINDOW;
    while Instant::now() < deadline {
        if bus.receive().map_err(|e| e.to_string())?.is_some() {
            continue;
        }
        std::thread::yield_now();
    }
    Ok(())
}

/// Runs the suite against the shared-memory virtual bus: every [`Fixture::open`] uses a new
/// bus name in the cell the fixture owns. Give each test its own cell instance.
#[derive(Debug)]
pub struct VirtualFixture {
    cell: CellBus,
    bus_count: u32,
    injector: Option<
        iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, CanWireFrame, ()>,
    >,
}

impl VirtualFixture {
    /// Opens a node in cell `instance` (1-48 characters from `[A-Za-z0-9_-]`).
    pub fn new(instance: &str) -> Result<Self, String> {
        let cell = CellBus::open(instance, "can-conformance").map_err(|e| e.to_string())?;
        Ok(Self {
            cell,
            bus_count: 0,
            injector: None,
        })
    }

    fn bus_name(&self) -> String {
        format!("conf{}", self.bus_count)
    }
}

impl Fixture for VirtualFixture {
    type Bus = VirtualCanBus;

    fn open(&mut self, n: usize) -> Result<Vec<VirtualCanBus>, String> {
        self.bus_count += 1;
        let name = self.bus_name();
        self.injector = Some(
            self.cell
                .publisher_at::<CanWireFrame>(&VIRTUAL_CAN_BUS, Some(&name))
                .map_err(|e| e.to_string())?,
        );
        (0..n)
            .map(|_| VirtualCanBus::open(&self.cell, &name).map_err(|e| e.to_string()))
            .collect()
    }

    fn join(&mut self) -> Result<VirtualCanBus, String> {
        VirtualCanBus::open(&self.cell, &self.bus_name()).map_err(|e| e.to_string())
    }

    fn inject_raw(&mut self, can_id: u32, len: u8, data: [u8; 8]) -> Result<bool, String> {
        let publisher = self
            .injector
            .as_ref()
            .ok_or_else(|| "inject_raw before open".to_owned())?;
        let wire = CanWireFrame {
            tx_ns: shm_schema::time::monotonic_ns(),
            sender: 0x00BA_DBAD_0000_0001,
            can_id,
            len,
            reserved: [0; 3],
            data,
        };
        publisher
            .send_copy(wire)
            .map_err(|e| format!("raw publisher: {e:?}"))?;
        Ok(true)
    }
}

/// Runs the suite against a SocketCAN interface (e.g. `vcan0` in the HIL guest). All cases
/// share the interface: endpoints are drained when opened, and the cases must not run in
/// parallel with anything else on it.
#[derive(Debug)]
pub struct SocketCanFixture {
    ifname: String,
}

impl SocketCanFixture {
    /// A fixture for interface `ifname`, which must exist and be up.
    pub fn new(ifname: &str) -> Self {
        Self {
            ifname: ifname.to_owned(),
        }
    }
}

impl Fixture for SocketCanFixture {
    type Bus = SocketCanBus;

    fn open(&mut self, n: usize) -> Result<Vec<SocketCanBus>, String> {
        let mut buses = Vec::with_capacity(n);
        for _ in 0..n {
            buses.push(SocketCanBus::open(&self.ifname).map_err(|e| e.to_string())?);
        }
        for bus in &mut buses {
            drain(bus)?;
        }
        Ok(buses)
    }

    fn join(&mut self) -> Result<SocketCanBus, String> {
        SocketCanBus::open(&self.ifname).map_err(|e| e.to_string())
    }

    fn inject_raw(&mut self, can_id: u32, len: u8, data: [u8; 8]) -> Result<bool, String> {
        // Error frames (CAN_ERR_FLAG, whatever the format bit) never reach a socket whose
        // error mask is 0 (ours is).
        let filtered = can_id & 0x2000_0000 != 0;
        let mut raw = SocketCanBus::open(&self.ifname).map_err(|e| e.to_string())?;
        match raw.transmit_raw(can_id, len, data) {
            Ok(()) => Ok(!filtered),
            // The kernel refuses a classic frame with len > 8 (EINVAL): nothing reaches the bus.
            Err(_) if len > 8 => Ok(false),
            Err(e) => Err(e.to_string()),
        }
    }
}
