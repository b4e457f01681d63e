//! Which of the cell's processes has gone silent though it lives: a process stopped
//! (SIGSTOP), deadlocked or starved publishes nothing, and waiting on it until a step's
//! deadline says only "timed out". Perception and the virtual cell publish a heartbeat every
//! 20 ms and every iteration; the newest of each, past its bound, names the process hung.

use std::time::Duration;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ipc;
use shm_schema::{CellBus, Heartbeat, catalogue};

/// Perception's heartbeat may be this old before it counts as hung: it beats between
/// frames, and one frame of a debug build on a loaded machine takes up to about a second.
pub const PERCEPTION_SILENT: Duration = Duration::from_secs(3);

/// The virtual cell's heartbeat may be this old before it counts as hung (it beats every
/// iteration of its loop; its renderer runs on a thread of its own).
pub const SIM_SILENT: Duration = Duration::from_secs(2);

/// The newest heartbeat of a process, as this supervisor saw it.
#[derive(Debug, Clone, Copy, Default)]
pub struct Newest {
    /// Its `tov_ns` (`CLOCK_MONOTONIC`, this host).
    pub tov_ns: Option<u64>,
}

impl Newest {
    /// Takes a beat stamped `tov_ns`, unless it is older than `since_ns` (a beat left in the
    /// service's history by a process before this supervisor or this restart).
    pub fn beat(&mut self, tov_ns: u64, since_ns: u64) {
        if tov_ns >= since_ns && self.tov_ns.is_none_or(|t| tov_ns > t) {
            self.tov_ns = Some(tov_ns);
        }
    }

    /// Why `process` counts as hung at `now_ns`, if its newest beat is over `bound` old. A
    /// process never heard from is not judged (it may not be part of this cell, or not up).
    pub fn hung(&self, process: &str, now_ns: u64, bound: Duration) -> Option<String> {
        let age_ns = now_ns.saturating_sub(self.tov_ns?);
        (age_ns > bound.as_nanos() as u64).then(|| {
            format!(
                "{process} hung: its newest heartbeat is {} ms old (stopped, or starved of CPU)",
                age_ns / 1_000_000
            )
        })
    }
}

/// The heartbeats of perception and the virtual cell.
pub struct Beats {
    perception_port: Subscriber<ipc::Service, Heartbeat, ()>,
    sim_port: Subscriber<ipc::Service, Heartbeat, ()>,
    /// Beats older than this are not this run's perception (one restarted since).
    perception_since_ns: u64,
    since_ns: u64,
    pub perception: Newest,
    pub sim: Newest,
}

impl Beats {
    pub fn open(bus: &CellBus, since_ns: u64) -> anyhow::Result<Self> {
        Ok(Self {
            perception_port: bus.subscriber(&catalogue::PERCEPTION_HEARTBEAT)?,
            sim_port: bus.subscriber(&catalogue::SIM_HEARTBEAT)?,
            perception_since_ns: since_ns,
            since_ns,
            perception: Newest::default(),
            sim: Newest::default(),
        })
    }

    /// Takes every beat waiting.
    pub fn drain(&mut self) -> Result<(), String> {
        while let Some(b) = self
            .perception_port
            .receive()
            .map_err(|e| format!("{e:?}"))?
        {
            self.perception
                .beat(b.stamp.tov_ns, self.perception_since_ns);
        }
        while let Some(b) = self.sim_port.receive().map_err(|e| format!("{e:?}"))? {
            self.sim.beat(b.stamp.tov_ns, self.since_ns);
        }
        Ok(())
    }

    /// Perception is being restarted at `now_ns`: what the old one said no longer counts.
    pub fn perception_restarted(&mut self, now_ns: u64) {
        self.perception = Newest::default();
        self.perception_since_ns = now_ns;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_process_is_hung_once_its_newest_beat_is_past_the_bound() {
        let mut n = Newest::default();
        assert_eq!(
            n.hung("cell-sim", 10_000 * MS, SIM_SILENT),
            None,
            "never heard"
        );
        n.beat(1_000 * MS, 0);
        assert_eq!(n.hung("cell-sim", 2_500 * MS, SIM_SILENT), None);
        let why = n.hung("cell-sim", 3_500 * MS, SIM_SILENT).unwrap();
        assert!(
            why.starts_with("cell-sim hung") && why.contains("2500 ms"),
            "{why}"
        );
        // An older beat arriving late does not make it younger or older.
        n.beat(900 * MS, 0);
        assert_eq!(n.tov_ns, Some(1_000 * MS));
    }

    #[test]
    fn beats_from_before_a_restart_do_not_count() {
        let mut n = Newest::default();
        n.beat(1_000 * MS, 2_000 * MS);
        assert_eq!(n.tov_ns, None);
        n.beat(2_100 * MS, 2_000 * MS);
        assert_eq!(n.tov_ns, Some(2_100 * MS));
    }
}
