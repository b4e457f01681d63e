//! The supervisor's heartbeat, sent from a thread of its own while the task makes progress.
//!
//! The controller stops the arm when the supervisor's heartbeat lapses for 100 ms. Sending it
//! from the task's own waits tied the heartbeat to every computation remembering to tick: a
//! route search that ran long in a debug build under load lapsed it and lost the trial. Here
//! a thread beats every 20 ms, but only while the task has shown progress
//! ([`HeartbeatPacer::progress`], called by every wait of the link) within
//! [`PROGRESS_BOUND`]: a supervisor that hangs still stops the arm, a bound later; one that
//! dies takes the thread with it.
//!
//! The heartbeat also names the one trusted writer: the controller takes motion requests
//! only from the process whose heartbeat it follows (`Heartbeat::pid`), so [`HeartbeatPacer::
//! start`] returns once the first beat is out — a request sent after it is never taken for a
//! stranger's. [`HeartbeatPacer::halt`] stops the beats for good: the escalation when a Stop
//! cannot be delivered (the controller stops the arm when the heartbeat lapses).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use shm_schema::time::monotonic_ns;
use shm_schema::{CellBus, Heartbeat, ProcessRole, Stamp, catalogue};

/// Heartbeat period (the controller's timeout is 100 ms).
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(20);
/// How long the task may go without progress before the heartbeat stops.
pub const PROGRESS_BOUND: Duration = Duration::from_secs(1);

/// Whether a beat is allowed at `now_ns`, the task's last progress being at `progress_ns`.
pub fn beat_allowed(now_ns: u64, progress_ns: u64, bound: Duration) -> bool {
    now_ns.saturating_sub(progress_ns) <= bound.as_nanos() as u64
}

#[derive(Debug, Default)]
struct Shared {
    progress_ns: AtomicU64,
    stop: AtomicBool,
    /// No more beats, whatever the progress ([`HeartbeatPacer::halt`]).
    halted: AtomicBool,
    /// Set when the thread ended on a bus error.
    failed: AtomicBool,
}

/// The heartbeat thread; stopped and joined on drop.
#[derive(Debug)]
pub struct HeartbeatPacer {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<Result<(), String>>>,
    error: Option<String>,
}

impl HeartbeatPacer {
    /// Starts beating on `instance`'s supervisor heartbeat service, from a node of its own;
    /// returns once the first beat was sent. Fails when the node or the publisher cannot be
    /// opened (another supervisor holds the heartbeat: the error names its process) or the
    /// first beat cannot be sent.
    pub fn start(instance: &str, bound: Duration) -> anyhow::Result<Self> {
        let shared = Arc::new(Shared::default());
        shared.progress_ns.store(monotonic_ns(), Ordering::Release);
        let (opened_tx, opened_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let instance = instance.to_owned();
        let thread_shared = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("supervisor-heartbeat".into())
            .spawn(move || {
                // The ports are opened in the thread that uses them (iceoryx2's ipc ports are
                // not `Send`).
                let opened = CellBus::open(&instance, "supervisor-heartbeat")
                    .map_err(|e| e.to_string())
                    .and_then(|bus| {
                        let publisher = bus
                            .publisher::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
                            .map_err(|e| e.to_string())?;
                        Ok((bus, publisher))
                    });
                let (_bus, publisher) = match opened {
                    Ok(ports) => ports,
                    Err(e) => {
                        let _ = opened_tx.send(Err(e.clone()));
                        return Err(e);
                    }
                };
                let mut seq = 0u64;
                let mut opened_tx = Some(opened_tx);
                while !thread_shared.stop.load(Ordering::Acquire) {
                    let now = monotonic_ns();
                    let progress = thread_shared.progress_ns.load(Ordering::Acquire);
                    if beat_allowed(now, progress, bound)
                        && !thread_shared.halted.load(Ordering::Acquire)
                    {
                        seq += 1;
                        let beat = Heartbeat {
                            stamp: Stamp { tov_ns: now, seq },
                            role: ProcessRole::Supervisor as u32,
                            pid: std::process::id(),
                            schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
                        };
                        if let Err(e) = publisher.send_copy(beat) {
                            let e = format!("heartbeat: {e:?}");
                            if let Some(tx) = opened_tx.take() {
                                let _ = tx.send(Err(e.clone()));
                            }
                            thread_shared.failed.store(true, Ordering::Release);
                            return Err(e);
                        }
                    }
                    // The first beat is out: `start` may return.
                    if let Some(tx) = opened_tx.take() {
                        let _ = tx.send(Ok(()));
                    }
                    std::thread::sleep(HEARTBEAT_PERIOD);
                }
                Ok(())
            })?;
        match opened_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                shared,
                thread: Some(thread),
                error: None,
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                anyhow::bail!("supervisor heartbeat: {e}")
            }
            Err(_) => {
                let _ = thread.join();
                anyhow::bail!("supervisor heartbeat thread ended before opening its ports")
            }
        }
    }

    /// The task is alive: beats may go on for another bound.
    pub fn progress(&self) {
        self.shared
            .progress_ns
            .store(monotonic_ns(), Ordering::Release);
    }

    /// Stops the beats for good (the thread stays until drop). The controller then stops
    /// any motion when its heartbeat timeout runs out and takes nothing more from this
    /// process until a new heartbeat and a Reset.
    pub fn halt(&self) {
        self.shared.halted.store(true, Ordering::Release);
    }

    /// Whether [`Self::halt`] was called.
    pub fn is_halted(&self) -> bool {
        self.shared.halted.load(Ordering::Acquire)
    }

    /// The thread's error, once it has stopped on one (its beats have stopped then).
    pub fn failure(&mut self) -> Option<String> {
        if self.error.is_none() && self.shared.failed.load(Ordering::Acquire) {
            self.error = Some(match self.thread.take().map(JoinHandle::join) {
                Some(Ok(Err(e))) => e,
                _ => "heartbeat thread failed".into(),
            });
        }
        self.error.clone()
    }
}

impl Drop for HeartbeatPacer {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beats_are_allowed_only_within_the_bound_of_the_last_progress() {
        let bound = Duration::from_millis(1000);
        assert!(beat_allowed(5_000_000_000, 5_000_000_000, bound));
        assert!(beat_allowed(6_000_000_000, 5_000_000_000, bound));
        assert!(!beat_allowed(6_000_000_001, 5_000_000_000, bound));
        // Progress stamped after the thread read the clock is not a lapse.
        assert!(beat_allowed(4_999_000_000, 5_000_000_000, bound));
    }

    fn instance(tag: &str) -> String {
        format!("hbtest{tag}{}", std::process::id())
    }

    #[test]
    fn beats_follow_progress_and_stop_a_bound_after_it() {
        let instance = instance("p");
        let bus = CellBus::open(&instance, "watcher").unwrap();
        let beats = bus
            .subscriber::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
            .unwrap();
        let bound = Duration::from_millis(200);
        let pacer = HeartbeatPacer::start(&instance, bound).unwrap();
        let mut last_progress = monotonic_ns();
        let mut received = Vec::new();
        // Progress for a while, then none for several bounds.
        let start = std::time::Instant::now();
        while start.elapsed() < Duration::from_millis(1200) {
            if start.elapsed() < Duration::from_millis(300) {
                pacer.progress();
                // Read after the pacer's own stamp, so `limit` below is never early.
                last_progress = monotonic_ns();
            }
            while let Some(b) = beats.receive().unwrap() {
                received.push(b.stamp.tov_ns);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(!received.is_empty(), "no beat while the task made progress");
        // Every beat was sent within the bound of the task's last progress: none after.
        let limit = last_progress + bound.as_nanos() as u64;
        assert!(
            received.iter().all(|&t| t <= limit),
            "a beat came {} ms after the bound",
            (received.iter().max().unwrap() - limit) as f64 / 1e6
        );
        drop(pacer);
    }

    #[test]
    fn a_second_pacer_on_one_instance_is_refused_with_a_reason() {
        let instance = instance("d");
        let _first = HeartbeatPacer::start(&instance, PROGRESS_BOUND).unwrap();
        let err = HeartbeatPacer::start(&instance, PROGRESS_BOUND).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("supervisor heartbeat"), "{text}");
        // It says who holds it.
        assert!(
            text.contains(&format!("process {}", std::process::id())),
            "{text}"
        );
    }

    #[test]
    fn the_first_beat_is_out_when_start_returns_and_a_halt_stops_the_beats() {
        let instance = instance("h");
        let bus = CellBus::open(&instance, "watcher").unwrap();
        let beats = bus
            .subscriber::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
            .unwrap();
        let pacer = HeartbeatPacer::start(&instance, PROGRESS_BOUND).unwrap();
        let first = beats
            .receive()
            .unwrap()
            .expect("a beat before start returned");
        assert_eq!(first.pid, std::process::id());
        assert_eq!(first.stamp.seq, 1);
        while beats.receive().unwrap().is_some() {}
        pacer.halt();
        assert!(pacer.is_halted());
        // Progress does not bring the beats back; at most one was under way at the halt.
        let mut after_halt = 0;
        for _ in 0..5 {
            pacer.progress();
            std::thread::sleep(HEARTBEAT_PERIOD);
            while beats.receive().unwrap().is_some() {
                after_halt += 1;
            }
        }
        assert!(after_halt <= 1, "a halted pacer beat {after_halt} times");
    }
}
