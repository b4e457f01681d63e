//! The CAN conformance suite (`drivers::can::conformance`) run against the shared-memory
//! virtual bus, one test per case, each in its own cell instance. The same cases run against
//! SocketCAN `vcan0` in the HIL guest with `SocketCanFixture`.

mod common;

use common::{unique_instance, with_watchdog};
use drivers::can::conformance::{self, Failure, Fixture, VirtualFixture};

fn run(tag: &'static str, case: fn(&mut VirtualFixture) -> Result<(), Failure>) {
    with_watchdog(tag, move || {
        let mut fixture = VirtualFixture::new(&unique_instance(tag)).expect("open the cell");
        if let Err(failure) = case(&mut fixture) {
            panic!("{failure}");
        }
    });
}

#[test]
fn virtual_frames_arrive_in_order_with_exact_content() {
    run(
        "order",
        conformance::frames_arrive_in_order_with_exact_content,
    );
}

#[test]
fn virtual_standard_and_extended_ids_stay_distinct() {
    run("ids", conformance::standard_and_extended_ids_stay_distinct);
}

#[test]
fn virtual_an_endpoint_does_not_receive_its_own_frames() {
    run(
        "own",
        conformance::an_endpoint_does_not_receive_its_own_frames,
    );
}

#[test]
fn virtual_every_other_endpoint_receives_each_frame() {
    run(
        "fanout",
        conformance::every_other_endpoint_receives_each_frame,
    );
}

#[test]
fn virtual_empty_receive_returns_none() {
    run("empty", conformance::empty_receive_returns_none);
}

#[test]
fn virtual_a_burst_of_500_frames_is_delivered_without_loss() {
    run(
        "burst",
        conformance::a_burst_of_500_frames_is_delivered_without_loss,
    );
}

#[test]
fn virtual_malformed_frames_are_counted_and_skipped() {
    run(
        "malformed",
        conformance::malformed_frames_are_counted_and_skipped,
    );
}

#[test]
fn virtual_a_late_joiner_receives_frames_sent_after_it_opened() {
    run(
        "late",
        conformance::a_late_joiner_receives_frames_sent_after_it_opened,
    );
}

#[test]
fn virtual_a_dropped_endpoint_does_not_disturb_the_others() {
    run(
        "dropped",
        conformance::a_dropped_endpoint_does_not_disturb_the_others,
    );
}

#[test]
fn virtual_whole_suite_in_one_cell() {
    run("all", conformance::run_all);
}

/// The same suite through `AnyCanBus` (static dispatch over the virtual bus).
struct AnyFixture(VirtualFixture);

impl Fixture for AnyFixture {
    type Bus = drivers::can::AnyCanBus;

    fn open(&mut self, n: usize) -> Result<Vec<Self::Bus>, String> {
        Ok(self.0.open(n)?.into_iter().map(Into::into).collect())
    }
    fn join(&mut self) -> Result<Self::Bus, String> {
        self.0.join().map(Into::into)
    }
    fn inject_raw(&mut self, can_id: u32, len: u8, data: [u8; 8]) -> Result<bool, String> {
        self.0.inject_raw(can_id, len, data)
    }
}

#[test]
fn any_can_bus_over_the_virtual_bus_passes_the_suite() {
    with_watchdog("any", || {
        let mut fixture = AnyFixture(VirtualFixture::new(&unique_instance("any")).unwrap());
        if let Err(failure) = conformance::run_all(&mut fixture) {
            panic!("{failure}");
        }
    });
}

#[test]
fn a_spec_opens_the_transport_it_names() {
    with_watchdog("spec", || {
        let cell = shm_schema::CellBus::open(&unique_instance("spec"), "spec").unwrap();
        let spec: drivers::can::CanBusSpec = "cellbus".parse().unwrap();
        assert!(matches!(
            spec.open(&cell).unwrap(),
            drivers::can::AnyCanBus::Virtual(_)
        ));
        // SocketCAN: opens in a guest with vcan0; here the error names the interface.
        let spec: drivers::can::CanBusSpec = "vcan0".parse().unwrap();
        match spec.open(&cell) {
            Ok(bus) => assert!(matches!(bus, drivers::can::AnyCanBus::SocketCan(_))),
            Err(e) => assert!(e.to_string().contains("\"vcan0\""), "{e}"),
        }
    });
}

#[test]
fn the_virtual_bus_reports_when_a_frame_went_onto_the_bus() {
    use drivers::can::{CanBus, CanFrame, CanId, VirtualCanBus};
    use shm_schema::time::monotonic_ns;
    with_watchdog("bus-time", || {
        let cell = shm_schema::CellBus::open(&unique_instance("bus-time"), "bus-time").unwrap();
        let mut tx = VirtualCanBus::open(&cell, "stamps").unwrap();
        let mut rx = VirtualCanBus::open(&cell, "stamps").unwrap();
        assert_eq!(rx.last_frame_bus_time_ns(), None, "nothing received yet");
        let before = monotonic_ns();
        tx.transmit(&CanFrame::new(CanId::Standard(0x10), &[1]).unwrap())
            .unwrap();
        let after = monotonic_ns();
        std::thread::sleep(std::time::Duration::from_millis(5));
        assert!(rx.receive().unwrap().is_some());
        let stamp = rx.last_frame_bus_time_ns().expect("the sender's stamp");
        assert!(
            (before..=after).contains(&stamp),
            "stamp {stamp} not within the transmit call [{before}, {after}]"
        );

        // A foreign writer's stamp from the future is no stamp.
        let raw = cell
            .publisher_at::<shm_schema::CanWireFrame>(
                &shm_schema::catalogue::VIRTUAL_CAN_BUS,
                Some("stamps"),
            )
            .unwrap();
        raw.send_copy(shm_schema::CanWireFrame {
            tx_ns: monotonic_ns() + 3_600_000_000_000,
            sender: 0xF00D,
            can_id: 0x11,
            len: 0,
            ..Default::default()
        })
        .unwrap();
        let mut got = None;
        for _ in 0..100 {
            got = rx.receive().unwrap();
            if got.is_some() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(got.map(|f| f.id()), Some(CanId::Standard(0x11)));
        assert_eq!(rx.last_frame_bus_time_ns(), None);
    });
}
