//! The CAN conformance suite against SocketCAN `vcan0` (interface from `MARKCELL_VCAN`,
//! default `vcan0`). On a kernel without CAN, or without the interface, the test prints
//! `SKIPPED: ...` and passes, unless `MARKCELL_HIL_REQUIRED=1` (the HIL runner sets it), in
//! which case it fails. All cases run in one test, one after another, because they share
//! the interface. In the QEMU guest: `tests/hil/run.sh`, or point the runner at this target.

mod common;

use common::with_watchdog;
use drivers::can::SocketCanBus;
use drivers::can::conformance::{SocketCanFixture, run_all};

#[test]
fn socketcan_passes_the_can_conformance_suite() {
    let ifname = std::env::var("MARKCELL_VCAN").unwrap_or_else(|_| "vcan0".to_owned());
    if let Err(e) = SocketCanBus::open(&ifname) {
        let required = std::env::var("MARKCELL_HIL_REQUIRED").is_ok_and(|v| v == "1");
        assert!(!required, "MARKCELL_HIL_REQUIRED=1 but {e}");
        println!("SKIPPED: socketcan_passes_the_can_conformance_suite: {e}");
        return;
    }
    with_watchdog("socketcan_conformance", move || {
        if let Err(failure) = run_all(&mut SocketCanFixture::new(&ifname)) {
            panic!("{ifname}: {failure}");
        }
    });
}
