//! After start, the gripper driver's `poll` and the emulator's `step` allocate nothing: not
//! while moving, polling status, or surviving garbage, bad CRCs, retries and exceptions.

#[path = "common/alloc_counter.rs"]
mod alloc_counter;
mod common;

use alloc_counter::{CountingAllocator, allocations_during};
use common::with_watchdog;
use drivers::emulator::gripper::{GripperEmulator, GripperEmulatorConfig};
use drivers::protocol::gripper::{Gripper, GripperConfig, GripperError, GripperStatus};
use drivers::protocol::modbus_rtu::ExceptionCode;
use drivers::serial::{PtyLink, PtyPair, SerialError, SerialLink};
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, Instant};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

const MS: u64 = 1_000_000;

/// A pty end that counts the bytes on the line (written and not yet read by the other end).
#[derive(Debug)]
struct Metered {
    inner: PtyLink,
    in_transit: Arc<AtomicI64>,
}

impl SerialLink for Metered {
    fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError> {
        let n = self.inner.write(bytes)?;
        self.in_transit.fetch_add(n as i64, Ordering::SeqCst);
        Ok(n)
    }

    fn read(&mut self, buf: &mut [u8]) -> Result<usize, SerialError> {
        let n = self.inner.read(buf)?;
        self.in_transit.fetch_sub(n as i64, Ordering::SeqCst);
        Ok(n)
    }
}

/// One simulated millisecond, both ends stepped until the line is empty (bounded).
/// Returns the last status and whether an error came out.
fn tick(
    host: &mut Gripper<Metered>,
    device: &mut GripperEmulator<Metered>,
    in_transit: &AtomicI64,
    now: u64,
) -> (Option<GripperStatus>, bool) {
    let deadline = Instant::now() + Duration::from_secs(10);
    let (mut status, mut failed) = (None, false);
    loop {
        device.step(now).unwrap();
        match host.poll(now) {
            Ok(Some(s)) => status = Some(s),
            Ok(None) => {}
            Err(GripperError::Exception { .. } | GripperError::Timeout { .. }) => failed = true,
            Err(e) => panic!("{e}"),
        }
        if in_transit.load(Ordering::SeqCst) == 0 || Instant::now() > deadline {
            return (status, failed);
        }
        std::thread::yield_now();
    }
}

#[test]
fn gripper_poll_and_emulator_step_do_not_allocate() {
    with_watchdog("gripper_no_alloc", || {
        let (a, b) = PtyPair::open().unwrap().into_links();
        let in_transit = Arc::new(AtomicI64::new(0));
        let device_end = Metered {
            inner: a,
            in_transit: in_transit.clone(),
        };
        let host_end = Metered {
            inner: b,
            in_transit: in_transit.clone(),
        };
        let mut host = Gripper::new(host_end, GripperConfig::default()).unwrap();
        let mut device =
            GripperEmulator::new(device_end, GripperEmulatorConfig::default()).unwrap();
        let mut now = 0;
        host.activate().unwrap();
        while !host.status().is_some_and(|s| s.is_ready()) {
            assert!(now < 5_000 * MS, "activation never completed");
            tick(&mut host, &mut device, &in_transit, now);
            now += MS;
        }
        device.set_object_width(Some(0.04));
        let (allocations, (statuses, failures)) = allocations_during(|| {
            let (mut statuses, mut failures) = (0u32, 0u32);
            for i in 0..3_000u64 {
                match i {
                    10 => host.move_to(0.0, 0.1, 60.0).unwrap(),
                    900 => host.move_to(0.085, 0.15, 20.0).unwrap(),
                    1_200 => {
                        device.inject_garbage(&[0x00, 0x09, 0x04, 0x02, 0xFF]);
                    }
                    1_500 => device.corrupt_responses(1),
                    2_000 => device.answer_with_exception(ExceptionCode::ServerDeviceBusy, 1),
                    2_500 => host.move_to(0.02, 0.05, 100.0).unwrap(),
                    _ => {}
                }
                let (s, failed) = tick(&mut host, &mut device, &in_transit, now);
                statuses += u32::from(s.is_some());
                failures += u32::from(failed);
                now += MS;
            }
            (statuses, failures)
        });
        assert!(statuses > 100, "{statuses}");
        assert_eq!(failures, 1, "the injected exception");
        let stats = host.stats();
        assert!(
            stats.decoder.bad_crc == 1 && stats.retries == 1,
            "{stats:?}"
        );
        assert_eq!(allocations, 0, "the gripper's poll or step allocated");
    });
}
