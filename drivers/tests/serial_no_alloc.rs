//! The serial links' `read` and `write` allocate nothing, including reads that find nothing
//! (where `serialport`'s own zero-timeout `Read` would allocate an error message).

#[path = "common/alloc_counter.rs"]
mod alloc_counter;
mod common;

use alloc_counter::{CountingAllocator, allocations_during};
use common::with_watchdog;
use drivers::serial::{PtyPair, SerialLink, TtySerial};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

#[test]
fn pty_and_tty_read_and_write_do_not_allocate() {
    with_watchdog("serial_no_alloc", || {
        let pair = PtyPair::open().unwrap();
        let path = pair.slave_path().to_owned();
        let mut master = pair.into_master();
        let mut tty = TtySerial::open(&path, 115_200).unwrap();
        let (mut a, mut b) = PtyPair::open().unwrap().into_links();
        let mut buf = [0u8; 64];
        let (allocations, moved) = allocations_during(|| {
            let mut moved = 0usize;
            for _ in 0..500 {
                moved += master.write(b"0123456789").unwrap();
                moved += a.write(b"abcdef").unwrap();
                // Reads that may or may not find bytes, then reads that find nothing.
                moved += tty.read(&mut buf).unwrap();
                moved += b.read(&mut buf).unwrap();
                while tty.read(&mut buf).unwrap() > 0 {}
                while b.read(&mut buf).unwrap() > 0 {}
                assert_eq!(tty.read(&mut buf).unwrap(), 0);
                assert_eq!(master.read(&mut buf).unwrap(), 0);
                assert_eq!(a.read(&mut buf).unwrap(), 0);
            }
            moved
        });
        assert!(moved > 0);
        assert_eq!(allocations, 0, "a serial link allocated in read or write");
    });
}
