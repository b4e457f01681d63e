//! The CAN conformance suite (`drivers::can::conformance`) run against the shared-memory
//! virtual bus, one test per case, each in its own cell instance. The same cases run against
//! SocketCAN `vcan0` in the HIL guest with `SocketCanFixture`.

mod common;

use common::{unique_instance, with_watchdog};
use drivers::can::conformance::{self, Failure, VirtualFixture};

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
