//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc;
use std::time::Duration;

/// No test may hang: each body runs on its own thread and the test fails after this long.
pub const WATCHDOG: Duration = Duration::from_secs(60);

/// Runs `body` on a new thread; panics with `name` if it panics or outlives [`WATCHDOG`].
pub fn with_watchdog<F: FnOnce() + Send + 'static>(name: &str, body: F) {
    let (done_tx, done_rx) = mpsc::channel();
    let handle = std::thread::Builder::new()
        .name(name.to_owned())
        .spawn(move || {
            body();
            let _ = done_tx.send(());
        })
        .expect("spawn test thread");
    match done_rx.recv_timeout(WATCHDOG) {
        Ok(()) => handle.join().expect("test thread"),
        Err(mpsc::RecvTimeoutError::Disconnected) => {
            // The body panicked: re-raise its panic here.
            if let Err(panic) = handle.join() {
                std::panic::resume_unwind(panic);
            }
        }
        Err(mpsc::RecvTimeoutError::Timeout) => {
            panic!("watchdog: test {name} did not finish within {WATCHDOG:?}")
        }
    }
}

/// A cell instance name unique to this process and call, so parallel tests never meet.
pub fn unique_instance(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("t{}-{}-{}", std::process::id(), n, tag)
}
