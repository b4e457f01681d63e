//! The serial conformance suite (`drivers::serial::conformance`) over pseudo-terminals:
//! master and slave in-process, and master with a `TtySerial` opened on the slave path (as
//! another process would).

mod common;

use common::with_watchdog;
use drivers::serial::conformance::{self, Failure};
use drivers::serial::{PtyLink, PtyPair, SerialLink, TtySerial};

fn links() -> (PtyLink, PtyLink) {
    PtyPair::open().expect("openpty").into_links()
}

fn master_and_tty() -> (PtyLink, TtySerial) {
    let pair = PtyPair::open().expect("openpty");
    let path = pair.slave_path().to_owned();
    let master = pair.into_master();
    let tty = TtySerial::open(&path, 115_200).expect("open the pty slave as a serial port");
    (master, tty)
}

fn check(result: Result<(), Failure>) {
    if let Err(failure) = result {
        panic!("{failure}");
    }
}

#[test]
fn pty_read_on_an_idle_line_returns_zero() {
    with_watchdog("idle", || {
        let (mut a, mut b) = links();
        check(conformance::read_on_an_idle_line_returns_zero(
            &mut a, &mut b,
        ));
    });
}

#[test]
fn pty_empty_buffers_move_nothing() {
    with_watchdog("empty", || {
        let (mut a, mut b) = links();
        check(conformance::empty_buffers_move_nothing(&mut a, &mut b));
        check(conformance::empty_buffers_move_nothing(&mut b, &mut a));
    });
}

#[test]
fn pty_bytes_arrive_in_order_both_ways() {
    with_watchdog("order", || {
        let (mut a, mut b) = links();
        check(conformance::bytes_arrive_in_order(&mut a, &mut b));
        check(conformance::bytes_arrive_in_order(&mut b, &mut a));
    });
}

#[test]
fn pty_a_10_kb_burst_arrives_without_loss_when_drained_both_ways() {
    with_watchdog("burst", || {
        let (mut a, mut b) = links();
        check(conformance::a_10_kb_burst_arrives_without_loss_when_drained(&mut a, &mut b));
        check(conformance::a_10_kb_burst_arrives_without_loss_when_drained(&mut b, &mut a));
    });
}

#[test]
fn tty_serial_on_a_pty_slave_passes_the_whole_suite() {
    with_watchdog("tty", || {
        let (mut master, mut tty) = master_and_tty();
        check(conformance::run_all(&mut master, &mut tty));
    });
}

#[test]
fn bytes_written_before_the_slave_is_opened_wait_for_it() {
    with_watchdog("early", || {
        let pair = PtyPair::open().unwrap();
        let path = pair.slave_path().to_owned();
        let mut master = pair.into_master();
        assert_eq!(master.write(b"hello").unwrap(), 5);
        let mut tty = TtySerial::open(&path, 9600).unwrap();
        let mut buf = [0u8; 16];
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        let mut got = Vec::new();
        while got.len() < 5 && std::time::Instant::now() < deadline {
            let n = tty.read(&mut buf).unwrap();
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, b"hello");
    });
}

#[test]
fn a_serial_port_opens_exclusively_and_says_so() {
    with_watchdog("exclusive", || {
        let pair = PtyPair::open().unwrap();
        let path = pair.slave_path().to_owned();
        let _master = pair.into_master();
        let _first = TtySerial::open(&path, 115_200).unwrap();
        let err = TtySerial::open(&path, 115_200).unwrap_err().to_string();
        assert!(err.contains(&path), "{err}");
    });
}
