//! The host-side gripper driver against the gripper emulator through a pseudo-terminal.
//!
//! Time is simulated in 1 ms ticks. Within a tick both ends are stepped at the same `now_ns`
//! until the line is empty (a byte meter on both ends says so; bounded by a wall-clock
//! deadline), so a transaction never depends on how fast the kernel moves pty bytes and
//! every run is deterministic. No assertion is about wall time.

mod common;

use common::with_watchdog;
use drivers::emulator::gripper::{GripperEmulator, GripperEmulatorConfig};
use drivers::protocol::gripper::{
    Activation, Gripper, GripperConfig, GripperError, GripperFault, GripperStatus, ObjectStatus,
    Operation, Quantity,
};
use drivers::protocol::modbus_rtu::ExceptionCode;
use drivers::serial::{PtyLink, PtyPair, SerialError, SerialLink, TtySerial};
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::{Duration, Instant};

const MS: u64 = 1_000_000;
/// Most simulated ticks any wait may take.
const MAX_TICKS: u64 = 20_000;

/// A pty end that keeps count of the bytes on the line (written by either end and not yet
/// read by the other) and of the bytes this end wrote.
#[derive(Debug)]
struct Metered<L> {
    inner: L,
    in_transit: Arc<AtomicI64>,
    written: Arc<AtomicU64>,
}

impl<L: SerialLink> SerialLink for Metered<L> {
    fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError> {
        let n = self.inner.write(bytes)?;
        self.in_transit.fetch_add(n as i64, Ordering::SeqCst);
        self.written.fetch_add(n as u64, Ordering::SeqCst);
        Ok(n)
    }

    fn read(&mut self, buf: &mut [u8]) -> Result<usize, SerialError> {
        let n = self.inner.read(buf)?;
        self.in_transit.fetch_sub(n as i64, Ordering::SeqCst);
        Ok(n)
    }
}

struct Rig<H: SerialLink = PtyLink> {
    host: Gripper<Metered<H>>,
    device: GripperEmulator<Metered<PtyLink>>,
    in_transit: Arc<AtomicI64>,
    host_written: Arc<AtomicU64>,
    /// Simulated times at which the host put bytes on the line.
    host_write_times: Vec<u64>,
    now: u64,
}

type PollResult = Result<GripperStatus, GripperError>;

impl Rig<PtyLink> {
    fn new(host: GripperConfig, device: GripperEmulatorConfig) -> Self {
        let (device_end, host_end) = PtyPair::open().unwrap().into_links();
        Rig::with_links(device_end, host_end, host, device)
    }

    fn default_pair() -> Self {
        Self::new(GripperConfig::default(), GripperEmulatorConfig::default())
    }
}

impl Rig<TtySerial> {
    /// The emulator on a pty master, the host on the slave opened as a serial port, as the
    /// virtual cell and the controller would run in two processes.
    fn over_tty() -> Self {
        let pair = PtyPair::open().unwrap();
        let port = TtySerial::open(pair.slave_path(), 115_200).unwrap();
        Rig::with_links(
            pair.into_master(),
            port,
            GripperConfig::default(),
            GripperEmulatorConfig::default(),
        )
    }
}

impl<H: SerialLink> Rig<H> {
    fn with_links(
        device_end: PtyLink,
        host_end: H,
        host: GripperConfig,
        device: GripperEmulatorConfig,
    ) -> Self {
        let in_transit = Arc::new(AtomicI64::new(0));
        let host_written = Arc::new(AtomicU64::new(0));
        let device_end = Metered {
            inner: device_end,
            in_transit: in_transit.clone(),
            written: Arc::new(AtomicU64::new(0)),
        };
        let host_end = Metered {
            inner: host_end,
            in_transit: in_transit.clone(),
            written: host_written.clone(),
        };
        Self {
            host: Gripper::new(host_end, host).unwrap(),
            device: GripperEmulator::new(device_end, device).unwrap(),
            in_transit,
            host_written,
            host_write_times: Vec::new(),
            now: 0,
        }
    }

    /// One simulated millisecond: both ends at `now` until the line is empty, then time
    /// moves on. Returns what the host's polls reported.
    fn tick(&mut self) -> Vec<PollResult> {
        let mut out = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            self.device.step(self.now).unwrap();
            let before = self.host_written.load(Ordering::SeqCst);
            let polled = self.host.poll(self.now);
            if self.host_written.load(Ordering::SeqCst) != before {
                self.host_write_times.push(self.now);
            }
            match polled {
                Ok(Some(s)) => out.push(Ok(s)),
                Ok(None) => {}
                Err(e) => out.push(Err(e)),
            }
            if self.in_transit.load(Ordering::SeqCst) == 0 {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "the pty never delivered {} bytes",
                self.in_transit.load(Ordering::SeqCst)
            );
            std::thread::yield_now();
        }
        self.now += MS;
        out
    }

    /// Ticks until a status satisfies `pred`; any error fails the test.
    fn wait_status(&mut self, what: &str, pred: impl Fn(&GripperStatus) -> bool) -> GripperStatus {
        for _ in 0..MAX_TICKS {
            for r in self.tick() {
                match r {
                    Ok(s) if pred(&s) => return s,
                    Ok(_) => {}
                    Err(e) => panic!("while waiting for {what}: {e}"),
                }
            }
        }
        panic!("no status with {what} within {MAX_TICKS} ticks");
    }

    /// Ticks until the host reports an error; statuses are ignored.
    fn wait_error(&mut self, what: &str) -> GripperError {
        for _ in 0..MAX_TICKS {
            if let Some(Err(e)) = self.tick().into_iter().find(Result::is_err) {
                return e;
            }
        }
        panic!("no error ({what}) within {MAX_TICKS} ticks");
    }

    fn activate(&mut self) -> GripperStatus {
        self.host.activate().unwrap();
        for _ in 0..MAX_TICKS {
            let s = self.wait_status("activation complete", |s| s.is_ready());
            if self.host.is_ready() {
                return s;
            }
        }
        panic!("the driver never took the gripper as ready");
    }
}

fn close(a: f32, b: f32) -> bool {
    // One position count is 0.33 mm.
    (a - b).abs() < 0.5e-3
}

#[test]
fn activate_move_grasp_release_and_stop() {
    with_watchdog("gripper_cycle", || {
        let mut rig = Rig::default_pair();
        let s = rig.wait_status("a first status", |_| true);
        assert_eq!(s.activation, Activation::Reset);

        let s = rig.activate();
        assert!(close(s.opening_m, 0.085), "{s:?}");
        assert_eq!(s.fault, GripperFault::None);

        rig.host.move_to(0.06, 0.1, 50.0).unwrap();
        let s = rig.wait_status("at 60 mm", |s| {
            s.object == ObjectStatus::AtPosition && s.go_to
        });
        assert!(close(s.opening_m, 0.06), "{s:?}");
        assert!(close(s.requested_opening_m, 0.06));
        assert!(!s.object_detected());

        // Grasp: a 50 mm object between the jaws, close fully.
        rig.device.set_object_width(Some(0.05));
        rig.host.move_to(0.0, 0.05, 100.0).unwrap();
        let s = rig.wait_status("contact", |s| s.object != ObjectStatus::Moving);
        assert_eq!(s.object, ObjectStatus::ContactClosing, "{s:?}");
        assert!(s.object_detected());
        assert!(close(s.opening_m, 0.05), "{s:?}");
        assert!(close(rig.device.opening_m(), 0.05));
        assert!(s.current_a > 0.0);

        // Release: open fully, the object stays behind.
        rig.host.move_to(0.085, 0.15, 20.0).unwrap();
        let s = rig.wait_status("open", |s| s.object == ObjectStatus::AtPosition);
        assert!(close(s.opening_m, 0.085), "{s:?}");
        rig.device.set_object_width(None);

        // Stop mid-move: the jaws stay where they stopped.
        rig.host.move_to(0.0, 0.02, 20.0).unwrap();
        let s = rig.wait_status("moving", |s| {
            s.object == ObjectStatus::Moving && s.opening_m < 0.08
        });
        assert!(s.go_to);
        rig.host.stop().unwrap();
        let s = rig.wait_status("stopped", |s| !s.go_to);
        let held = s.opening_m;
        assert!(held > 0.01 && held < 0.08, "{s:?}");
        for _ in 0..100 {
            rig.tick();
        }
        let s = rig.wait_status("still stopped", |_| true);
        assert_eq!(s.opening_m, held);
        assert!(!rig.device.is_moving());

        let stats = rig.host.stats();
        assert_eq!(stats.timeouts, 0);
        assert_eq!(stats.retries, 0);
        assert_eq!(stats.decoder.bad_crc, 0);
        assert_eq!(stats.decoder.garbage_bytes, 0);
        assert_eq!(rig.device.stats().requests, stats.requests);
    });
}

#[test]
fn commands_before_activation_are_refused_and_put_nothing_on_the_line() {
    with_watchdog("gripper_inactive", || {
        let mut rig = Rig::default_pair();
        rig.wait_status("a first status", |_| true);
        let err = rig.host.move_to(0.04, 0.05, 50.0).unwrap_err();
        assert!(
            matches!(err, GripperError::NotActivated { unit: 9, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("gripper (Modbus unit 9)"), "{err}");
        // Stop while inactive is a no-op, not an activation.
        rig.host.stop().unwrap();
        assert!(rig.host.is_idle());
        for _ in 0..50 {
            rig.tick();
        }
        // Only status reads went out: 8 bytes each.
        let requests = rig.host.stats().requests;
        assert_eq!(rig.host_written.load(Ordering::SeqCst), requests * 8);
        assert_eq!(rig.device.command(), Default::default());
        assert_eq!(rig.device.activation(), Activation::Reset);
    });
}

#[test]
fn out_of_range_commands_are_refused_with_a_reason() {
    with_watchdog("gripper_range", || {
        let mut rig = Rig::default_pair();
        rig.activate();
        let cases = [
            (0.09, 0.1, 50.0, Quantity::Opening, "opening 0.09 m"),
            (-0.001, 0.1, 50.0, Quantity::Opening, "opening -0.001 m"),
            (0.04, 0.2, 50.0, Quantity::Speed, "speed 0.2 m/s"),
            (0.04, 0.01, 50.0, Quantity::Speed, "speed 0.01 m/s"),
            (0.04, 0.1, 300.0, Quantity::Force, "force 300 N"),
            (f32::NAN, 0.1, 50.0, Quantity::Opening, "opening NaN m"),
        ];
        for (o, v, f, quantity, text) in cases {
            let err = rig.host.move_to(o, v, f).unwrap_err();
            match &err {
                GripperError::OutOfRange {
                    unit: 9,
                    operation: Operation::MoveTo,
                    reason,
                } => assert_eq!(reason.quantity, quantity),
                other => panic!("{other}"),
            }
            let msg = err.to_string();
            assert!(
                msg.contains("gripper (Modbus unit 9)") && msg.contains(text),
                "{msg}"
            );
        }
        assert!(rig.host.is_idle(), "nothing queued");
        let before = rig.device.command();
        for _ in 0..30 {
            rig.tick();
        }
        assert_eq!(rig.device.command(), before);
    });
}

#[test]
fn an_exception_becomes_an_error_naming_the_gripper() {
    with_watchdog("gripper_exception", || {
        let mut rig = Rig::default_pair();
        rig.activate();
        rig.device
            .answer_with_exception(ExceptionCode::ServerDeviceBusy, 1);
        rig.host.move_to(0.03, 0.1, 50.0).unwrap();
        let err = rig.wait_error("exception");
        match &err {
            GripperError::Exception {
                unit: 9,
                operation: Operation::MoveTo,
                code: ExceptionCode::ServerDeviceBusy,
            } => {}
            other => panic!("{other}"),
        }
        let msg = err.to_string();
        assert!(
            msg.contains("gripper (Modbus unit 9)") && msg.contains("server device busy"),
            "{msg}"
        );
        assert!(
            !rig.device.is_moving(),
            "the refused move was not carried out"
        );
        // The next command goes through.
        rig.host.move_to(0.03, 0.1, 50.0).unwrap();
        let s = rig.wait_status("at 30 mm", |s| {
            s.object == ObjectStatus::AtPosition && s.go_to
        });
        assert!(close(s.opening_m, 0.03));
        assert_eq!(rig.host.stats().exceptions, 1);
    });
}

#[test]
fn garbage_and_bad_crcs_are_survived_and_counted() {
    with_watchdog("gripper_garbage", || {
        let mut rig = Rig::default_pair();
        rig.activate();
        // Garbage, including a plausible header, in front of the next response.
        let garbage = [0x00, 0xFF, 0x09, 0x04, 0x06, 0x13, 0x37, 0xFE];
        assert_eq!(rig.device.inject_garbage(&garbage), garbage.len());
        let s = rig.wait_status("a status after garbage", |_| true);
        assert!(s.is_ready());
        let stats = rig.host.stats();
        assert!(
            stats.decoder.garbage_bytes >= garbage.len() as u64,
            "{stats:?}"
        );
        assert_eq!(
            stats.retries, 0,
            "garbage in front of a frame costs no retry"
        );

        // Two corrupt responses: both attempts fail the CRC, the third gets through.
        rig.device.corrupt_responses(2);
        rig.host.move_to(0.07, 0.1, 50.0).unwrap();
        let s = rig.wait_status("at 70 mm", |s| {
            s.object == ObjectStatus::AtPosition && s.go_to
        });
        assert!(close(s.opening_m, 0.07));
        let stats = rig.host.stats();
        assert_eq!(stats.decoder.bad_crc, 2, "{stats:?}");
        assert_eq!(stats.retries, 2);
        assert_eq!(stats.timeouts, 0);
    });
}

#[test]
fn unanswered_requests_time_out_with_an_error_naming_the_gripper() {
    with_watchdog("gripper_timeout", || {
        let mut rig = Rig::default_pair();
        rig.activate();
        rig.device.drop_responses(3);
        let err = rig.wait_error("timeout");
        match &err {
            GripperError::Timeout {
                unit: 9,
                operation: Operation::ReadStatus,
                timeout_ms: 50,
                attempts: 3,
            } => {}
            other => panic!("{other}"),
        }
        let msg = err.to_string();
        assert!(
            msg.contains("gripper (Modbus unit 9)") && msg.contains("status read"),
            "{msg}"
        );
        // The device answers again: statuses resume.
        let s = rig.wait_status("a status after the timeout", |_| true);
        assert!(s.is_ready());
        let stats = rig.host.stats();
        assert_eq!((stats.timeouts, stats.retries), (1, 2));
    });
}

#[test]
fn a_gripper_at_another_address_never_answers() {
    with_watchdog("gripper_wrong_unit", || {
        let host = GripperConfig {
            unit: 10,
            retries: 0,
            ..GripperConfig::default()
        };
        let mut rig = Rig::new(host, GripperEmulatorConfig::default());
        let err = rig.wait_error("timeout");
        assert!(
            matches!(
                err,
                GripperError::Timeout {
                    unit: 10,
                    attempts: 1,
                    ..
                }
            ),
            "{err}"
        );
        assert_eq!(rig.device.stats().requests, 0);
        assert!(rig.device.stats().decoder.frames >= 1);
    });
}

#[test]
fn an_injected_major_fault_is_reported_and_needs_reactivation() {
    with_watchdog("gripper_fault", || {
        let mut rig = Rig::default_pair();
        rig.activate();
        rig.host.move_to(0.0, 0.02, 50.0).unwrap();
        rig.wait_status("moving", |s| s.object == ObjectStatus::Moving);
        rig.device.inject_fault(GripperFault::Overcurrent);
        let s = rig.wait_status("the fault", |s| s.fault != GripperFault::None);
        assert_eq!(s.fault, GripperFault::Overcurrent);
        assert!(!s.is_ready());
        let err = rig.host.move_to(0.04, 0.1, 50.0).unwrap_err();
        assert!(matches!(err, GripperError::NotActivated { .. }), "{err}");
        let s = rig.activate();
        assert_eq!(s.fault, GripperFault::None);
    });
}

#[test]
fn two_runs_of_the_same_script_report_the_same_statuses() {
    fn run() -> Vec<(u64, u8, u32, u32)> {
        let mut rig = Rig::default_pair();
        rig.activate();
        rig.device.set_object_width(Some(0.03));
        rig.host.move_to(0.0, 0.1, 80.0).unwrap();
        let mut out = Vec::new();
        for _ in 0..600 {
            for s in rig.tick().into_iter().flatten() {
                out.push((
                    s.received_ns,
                    s.object as u8,
                    s.opening_m.to_bits(),
                    s.current_a.to_bits(),
                ));
            }
        }
        out
    }
    with_watchdog("gripper_determinism", || {
        let a = run();
        assert!(a.len() > 50);
        assert_eq!(a, run());
    });
}

#[test]
fn a_caller_commanding_every_cycle_still_gets_status() {
    with_watchdog("gripper_spam", || {
        let mut rig = Rig::default_pair();
        rig.activate();
        let mut statuses = 0;
        let mut last = None;
        for i in 0..500u32 {
            // A new target every millisecond, as a hard loop might send.
            let target = 0.02 + 0.0001 * (i % 100) as f32;
            rig.host.move_to(target, 0.1, 50.0).unwrap();
            for r in rig.tick() {
                last = Some(r.unwrap());
                statuses += 1;
            }
        }
        // At least one status read per command-acknowledge cycle while busy.
        assert!(statuses >= 50, "{statuses}");
        // Every request waited out t3.5 (1.75 ms at 115200 baud) after the previous frame.
        let gaps = rig.host_write_times.windows(2).map(|w| w[1] - w[0]);
        assert!(
            gaps.clone().all(|g| g >= 1_750_000),
            "{:?}",
            gaps.collect::<Vec<_>>()
        );
        assert!(last.is_some_and(|s| s.opening_m < 0.085));
        assert_eq!(rig.host.stats().timeouts, 0);
    });
}

#[test]
fn reactivating_refuses_motion_until_the_new_activation_completes() {
    with_watchdog("gripper_reactivate", || {
        let mut rig = Rig::default_pair();
        rig.activate();
        assert!(rig.host.is_ready());
        rig.host.activate().unwrap();
        assert!(!rig.host.is_ready());
        let err = rig.host.move_to(0.04, 0.1, 50.0).unwrap_err();
        assert!(matches!(err, GripperError::NotActivated { .. }), "{err}");
        let s = rig.wait_status("activation in progress", |s| {
            s.activation == Activation::InProgress
        });
        assert!(!s.is_ready());
        rig.activate();
        rig.host.move_to(0.04, 0.1, 50.0).unwrap();
        let s = rig.wait_status("at 40 mm", |s| {
            s.object == ObjectStatus::AtPosition && s.go_to
        });
        assert!(close(s.opening_m, 0.04));
    });
}

/// A line that takes no bytes and delivers none (a stalled UART or unplugged adapter).
#[derive(Debug)]
struct Stalled;

impl SerialLink for Stalled {
    fn write(&mut self, _bytes: &[u8]) -> Result<usize, SerialError> {
        Ok(0)
    }
    fn read(&mut self, _buf: &mut [u8]) -> Result<usize, SerialError> {
        Ok(0)
    }
}

#[test]
fn a_line_that_takes_nothing_times_out_too() {
    let mut host = Gripper::new(Stalled, GripperConfig::default()).unwrap();
    let mut errors = Vec::new();
    for t in 0..1_000u64 {
        if let Err(e) = host.poll(t * MS) {
            errors.push(e);
        }
    }
    assert!(!errors.is_empty());
    assert!(
        matches!(
            errors[0],
            GripperError::Timeout {
                unit: 9,
                operation: Operation::ReadStatus,
                attempts: 3,
                ..
            }
        ),
        "{}",
        errors[0]
    );
    assert_eq!(host.stats().requests, 0, "nothing was ever sent");
}

#[test]
fn the_host_on_a_serial_port_grasps_through_the_emulator_on_the_pty_master() {
    with_watchdog("gripper_tty", || {
        let mut rig = Rig::over_tty();
        rig.activate();
        rig.device.set_object_width(Some(0.062));
        rig.host.move_to(0.0, 0.15, 120.0).unwrap();
        let s = rig.wait_status("contact", |s| s.object != ObjectStatus::Moving);
        assert_eq!(s.object, ObjectStatus::ContactClosing);
        assert!(close(s.opening_m, 0.062), "{s:?}");
        assert_eq!(rig.host.stats().decoder.garbage_bytes, 0);
    });
}
