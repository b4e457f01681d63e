//! Allocations of the virtual bus's hot-loop calls once the endpoints are open and connected.
//!
//! `receive` (frames, own frames, malformed frames, nothing pending) allocates nothing.
//! `transmit` allocates exactly once per frame, inside iceoryx2 0.10: every
//! `Publisher::loan_uninit` creates an `Rc` for the sample's shared state
//! (`ChunkMutSharedState::new`, upstream issue eclipse-iceoryx/iceoryx2#101), freed again when
//! the sample is sent, so it is served from the thread's malloc cache. Every iceoryx2 send
//! does this, not only the virtual bus. The test pins the figure: if it changes, update the
//! docs of `drivers::can::virtual_bus` and this test.

#[path = "common/alloc_counter.rs"]
mod alloc_counter;
mod common;

use alloc_counter::{CountingAllocator, allocations_during};
use common::{unique_instance, with_watchdog};
use drivers::can::{CanBus, CanFrame, CanId, VirtualCanBus};
use shm_schema::catalogue::VIRTUAL_CAN_BUS;
use shm_schema::{CanWireFrame, CellBus};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

/// Fewer than the 1024 frames an endpoint buffers, so nothing is overwritten.
const ROUNDS: u64 = 1000;

#[test]
fn virtual_bus_receive_allocates_nothing_and_transmit_exactly_one_iceoryx2_sample_handle() {
    with_watchdog("no_alloc", || {
        let cell = CellBus::open(&unique_instance("noalloc"), "noalloc").unwrap();
        let mut a = VirtualCanBus::open(&cell, "loop").unwrap();
        let mut b = VirtualCanBus::open(&cell, "loop").unwrap();
        // A raw foreign writer puts malformed frames in, to cover the skip-and-count path.
        let raw = cell
            .publisher_at::<CanWireFrame>(&VIRTUAL_CAN_BUS, Some("loop"))
            .unwrap();
        let frame = CanFrame::new(CanId::Extended(0x1234), &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        // Start-up: the first calls connect the ports (this allocates inside iceoryx2).
        a.transmit(&frame).unwrap();
        b.transmit(&frame).unwrap();
        raw.send_copy(CanWireFrame::default()).unwrap();
        while a.receive().unwrap().is_some() {}
        while b.receive().unwrap().is_some() {}
        let bad = CanWireFrame {
            can_id: 0x4000_0001,
            len: 12,
            ..Default::default()
        };
        for _ in 0..ROUNDS / 100 {
            raw.send_copy(bad).unwrap();
        }

        let (tx_allocations, ()) = allocations_during(|| {
            for _ in 0..ROUNDS {
                a.transmit(&frame).unwrap();
            }
        });
        let (rx_allocations, received) = allocations_during(|| {
            let mut received = 0u64;
            while let Some(f) = b.receive().unwrap() {
                assert_eq!(f, frame);
                received += 1;
            }
            // Own frames only, then nothing pending.
            while a.receive().unwrap().is_some() {}
            for _ in 0..ROUNDS {
                assert!(a.receive().unwrap().is_none());
                assert!(b.receive().unwrap().is_none());
            }
            received
        });
        assert_eq!(received, ROUNDS);
        assert_eq!(b.malformed_frames(), ROUNDS / 100);
        assert_eq!(rx_allocations, 0, "VirtualCanBus::receive allocated");
        assert_eq!(
            tx_allocations, ROUNDS,
            "VirtualCanBus::transmit: expected exactly one allocation per frame (iceoryx2's \
             sample handle); if iceoryx2 stopped allocating, update this test and the docs"
        );
    });
}
