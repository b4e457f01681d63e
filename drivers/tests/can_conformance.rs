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
