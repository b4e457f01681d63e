//! Fail-stop on the exits the loop cannot take itself: a panic (release builds abort) and
//! the fatal signals SIGQUIT, SIGABRT, SIGSEGV, SIGBUS, SIGFPE and SIGILL. Before the
//! process goes, a QUICK_STOP frame built at start-up is written straight to the arm's CAN
//! socket with `write(2)` — async-signal-safe, nothing allocated or locked — a few times,
//! then the signal's default action runs (a core dump where enabled).
//!
//! On a virtual bus (shared memory) no frame can be sent safely from a signal handler; the
//! arm's own watchdog stops it when the setpoints stop (the virtual arm's
//! `ArmConfig::setpoint_timeout_ns`, as an external-control interface does on a real arm).
//! SIGKILL cannot be caught: that watchdog is the only stop then, on any bus.

use std::sync::atomic::{AtomicI32, AtomicU32, Ordering};

/// The fatal signals handled here (SIGINT, SIGTERM and SIGHUP stop the loop cleanly).
pub const FATAL_SIGNALS: [libc::c_int; 6] = [
    libc::SIGQUIT,
    libc::SIGABRT,
    libc::SIGSEGV,
    libc::SIGBUS,
    libc::SIGFPE,
    libc::SIGILL,
];

/// How many times the frame is written (a full socket buffer drops one).
const WRITES: usize = 3;

/// The arm's socket, or -1 (no SocketCAN arm: nothing to write to).
static ARM_FD: AtomicI32 = AtomicI32::new(-1);
/// The frame's 16 bytes as four words (atomics: readable from a handler).
static FRAME: [AtomicU32; 4] = [
    AtomicU32::new(0),
    AtomicU32::new(0),
    AtomicU32::new(0),
    AtomicU32::new(0),
];

/// Arms the fail-stop: `fd` is the arm's raw CAN socket, `frame` the `struct can_frame`
/// bytes of its QUICK_STOP. The socket must outlive the process (the loop holds it).
pub fn arm(fd: libc::c_int, frame: [u8; libc::CAN_MTU]) {
    for (k, word) in FRAME.iter().enumerate() {
        let b = [
            frame[4 * k],
            frame[4 * k + 1],
            frame[4 * k + 2],
            frame[4 * k + 3],
        ];
        word.store(u32::from_ne_bytes(b), Ordering::Relaxed);
    }
    ARM_FD.store(fd, Ordering::Release);
}

/// Writes the QUICK_STOP frame to the arm's socket, if armed. Async-signal-safe. Returns
/// how many writes went out whole.
pub fn quick_stop_now() -> usize {
    let fd = ARM_FD.load(Ordering::Acquire);
    if fd < 0 {
        return 0;
    }
    let mut bytes = [0u8; libc::CAN_MTU];
    for (k, word) in FRAME.iter().enumerate() {
        bytes[4 * k..4 * k + 4].copy_from_slice(&word.load(Ordering::Relaxed).to_ne_bytes());
    }
    let mut sent = 0;
    for _ in 0..WRITES {
        // SAFETY: write(2) of a buffer we own, of its length; async-signal-safe.
        let n = unsafe { libc::write(fd, bytes.as_ptr().cast(), bytes.len()) };
        if n == bytes.len() as isize {
            sent += 1;
        }
    }
    sent
}

extern "C" fn on_fatal_signal(sig: libc::c_int) {
    quick_stop_now();
    // SAFETY: signal(2) and raise(3) are async-signal-safe; the default action now ends
    // the process as the signal would have.
    unsafe {
        libc::signal(sig, libc::SIG_DFL);
        libc::raise(sig);
    }
}

/// Installs the fatal-signal handlers and a panic hook that quick-stops the arm before the
/// panic's own report (a release build then aborts: `panic = "abort"`).
pub fn install() {
    for sig in FATAL_SIGNALS {
        // SAFETY: the handler makes only async-signal-safe calls (write, signal, raise).
        unsafe {
            libc::signal(
                sig,
                on_fatal_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
            );
        }
    }
    let report = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        quick_stop_now();
        report(info);
    }));
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The frame goes out whole, as built, on the socket armed (a socketpair stands in for
    /// the CAN socket: the same write(2)).
    #[test]
    fn the_armed_frame_is_written_whole_to_the_armed_socket() {
        let mut fds = [0; 2];
        // SAFETY: socketpair with a valid array of two fds.
        let rc = unsafe { libc::socketpair(libc::AF_UNIX, libc::SOCK_DGRAM, 0, fds.as_mut_ptr()) };
        assert_eq!(rc, 0);
        assert_eq!(quick_stop_now(), 0, "not armed: nothing written");
        let frame: [u8; 16] = core::array::from_fn(|k| k as u8 * 7 + 1);
        arm(fds[0], frame);
        assert_eq!(quick_stop_now(), WRITES);
        for _ in 0..WRITES {
            let mut got = [0u8; 32];
            // SAFETY: read into a buffer we own.
            let n = unsafe { libc::read(fds[1], got.as_mut_ptr().cast(), got.len()) };
            assert_eq!(n, 16);
            assert_eq!(got[..16], frame);
        }
        ARM_FD.store(-1, Ordering::Release);
        // SAFETY: closing the fds we opened.
        unsafe {
            libc::close(fds[0]);
            libc::close(fds[1]);
        }
    }
}
