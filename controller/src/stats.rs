//! Loop statistics, updated every iteration without allocation.

use crate::admission::AdmissionCounters;
use shm_schema::LoopStats;

/// Running statistics of the hard loop.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopStatistics {
    stats: LoopStats,
    jitter_sum_ns: u128,
}

impl LoopStatistics {
    pub fn new(period_ns: u64, realtime_flags: u32) -> Self {
        Self {
            stats: LoopStats {
                period_ns,
                realtime_flags,
                ..LoopStats::default()
            },
            jitter_sum_ns: 0,
        }
    }

    /// One iteration: it started at `start_ns` for `deadline_ns` and its work took `work_ns`.
    /// `missed` is true when it ended after the next deadline (an overrun).
    pub fn record(&mut self, deadline_ns: u64, start_ns: u64, work_ns: u64, missed: bool) {
        let s = &mut self.stats;
        s.iterations += 1;
        let jitter = start_ns.abs_diff(deadline_ns);
        s.max_jitter_ns = s.max_jitter_ns.max(jitter);
        self.jitter_sum_ns += jitter as u128;
        s.mean_jitter_ns = (self.jitter_sum_ns / s.iterations as u128) as u64;
        s.worst_iteration_ns = s.worst_iteration_ns.max(work_ns);
        if missed {
            s.overruns += 1;
        }
    }

    pub fn set_frame_counters(&mut self, malformed: u64, garbage_bytes: u64) {
        self.stats.malformed_frames = malformed;
        self.stats.serial_garbage_bytes = garbage_bytes;
    }

    /// What the loop's inputs lost or refused ([`AdmissionCounters`]) and how many of its
    /// own sends failed.
    pub fn set_delivery_counters(&mut self, admission: AdmissionCounters, publish_errors: u64) {
        let s = &mut self.stats;
        s.requests_received = admission.requests_received;
        s.requests_not_admitted = admission.requests_not_admitted;
        s.requests_lost = admission.requests_lost;
        s.heartbeats_lost = admission.heartbeats_lost;
        s.publish_errors = publish_errors;
    }

    pub fn snapshot(&self) -> LoopStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_overruns_and_worst_iteration() {
        let mut s = LoopStatistics::new(1_000_000, 0);
        s.record(1_000_000, 1_000_010, 2_000, false);
        s.record(2_000_000, 2_000_030, 9_000, false);
        s.record(3_000_000, 3_000_000, 1_500_000, true);
        let snap = s.snapshot();
        assert_eq!(snap.iterations, 3);
        assert_eq!(snap.max_jitter_ns, 30);
        assert_eq!(snap.mean_jitter_ns, 13);
        assert_eq!(snap.worst_iteration_ns, 1_500_000);
        assert_eq!(snap.overruns, 1);
    }

    #[test]
    fn delivery_counters_reach_the_snapshot() {
        let mut s = LoopStatistics::new(1_000_000, 0);
        s.set_delivery_counters(
            AdmissionCounters {
                requests_received: 5,
                requests_not_admitted: 2,
                requests_lost: 1,
                heartbeats_lost: 3,
            },
            4,
        );
        let snap = s.snapshot();
        assert_eq!(
            (
                snap.requests_received,
                snap.requests_not_admitted,
                snap.requests_lost,
                snap.heartbeats_lost,
                snap.publish_errors
            ),
            (5, 2, 1, 3, 4)
        );
    }
}
