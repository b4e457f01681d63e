//! Time for the loop: a trait so tests can drive it, and the monotonic clock.

/// The loop's time source.
pub trait Clock {
    /// Nanoseconds on the cell's time base (`CLOCK_MONOTONIC` in production).
    fn now_ns(&self) -> u64;
    /// Blocks until `deadline_ns` (absolute); may return early on a signal.
    fn sleep_until(&self, deadline_ns: u64);
}

/// `CLOCK_MONOTONIC` with absolute-deadline sleeps (`clock_nanosleep(TIMER_ABSTIME)`), so
/// sleeping never accumulates drift.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        shm_schema::time::monotonic_ns()
    }

    fn sleep_until(&self, deadline_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: a valid timespec we own; the remaining-time pointer may be null with
        // TIMER_ABSTIME. An EINTR return just ends the sleep early, which the loop tolerates.
        unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            );
        }
    }
}
