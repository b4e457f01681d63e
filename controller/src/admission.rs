//! Request admission: which motion requests the controller looks at at all, before the core
//! judges what they ask (`ControllerCore::on_request`).
//!
//! One trusted writer. The supervisor's heartbeat (`heartbeat/supervisor`, one publisher)
//! names its process ([`Heartbeat::pid`]); a request is admitted only when
//!
//! * its [`MotionRequest::sender_pid`] is that process (`RefusalCode::UntrustedSender`;
//!   before any heartbeat, `RefusalCode::NoHeartbeat`),
//! * its stamp is at most `safety.max_request_age_ms` old, or as far in the future
//!   (`RefusalCode::Stale`: stamps are `CLOCK_MONOTONIC`, one clock for the host, so an honest
//!   stamp is never ahead of the loop, which reads its clock after the request),
//! * its id is greater than every id taken from that process so far
//!   (`RefusalCode::IdNotIncreasing`; id 0 is left for the core to refuse as invalid).
//!
//! A Stop is always admitted, whoever sent it and however old: stopping is the safe
//! direction, and a Stop must never be lost. When the heartbeat's process changes (a new
//! supervisor), its numbering starts afresh.
//!
//! It also keeps the delivery counters of the controller's inputs: gaps in the `Stamp::seq`
//! numbering of the holder's requests (sent, never read) and of its heartbeats (dropped by
//! the newest-wins buffer while the loop did not read). iceoryx2 0.10 tells a subscriber
//! nothing of what it missed; the numbering is the only trace.
//!
//! Bounded, allocation-free: refusal texts are formatted into fixed buffers.

use shm_schema::{Heartbeat, MotionKind, MotionRequest, Reason, RefusalCode};

/// A request that was not admitted: why, as a code and as text.
#[derive(Debug, Clone, Copy)]
pub struct NotAdmitted {
    pub code: RefusalCode,
    pub reason: Reason,
}

fn not_admitted(code: RefusalCode, text: core::fmt::Arguments<'_>) -> NotAdmitted {
    let mut buf = heapless::String::<{ shm_schema::REASON_CAPACITY }>::new();
    let _ = core::fmt::write(&mut buf, text);
    NotAdmitted {
        code,
        reason: Reason::truncated(&buf),
    }
}

/// What admission counted since start (published in `LoopStats`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AdmissionCounters {
    pub requests_received: u64,
    pub requests_not_admitted: u64,
    /// Gaps in the numbering of the trusted sender's requests.
    pub requests_lost: u64,
    /// Gaps in the numbering of the supervisor's heartbeats.
    pub heartbeats_lost: u64,
}

/// The admission state: who the trusted writer is and what it sent last.
#[derive(Debug, Clone)]
pub struct RequestAdmission {
    max_age_ns: u64,
    /// Process id of the newest accepted supervisor heartbeat.
    holder: Option<u32>,
    last_heartbeat_seq: Option<u64>,
    /// Highest request id taken from the holder.
    last_id: Option<u64>,
    /// `Stamp::seq` of the holder's last request read.
    last_request_seq: Option<u64>,
    counters: AdmissionCounters,
}

/// Adds the gap between `last` and `seq` to `lost`; a number that does not increase is a
/// restarted sender (its count starts again), not a loss.
fn count_gap(last: &mut Option<u64>, seq: u64, lost: &mut u64) {
    if let Some(prev) = *last
        && seq > prev
    {
        *lost += seq - prev - 1;
    }
    *last = Some(seq);
}

impl RequestAdmission {
    /// Requests older than `max_age_ns` are refused.
    pub fn new(max_age_ns: u64) -> Self {
        Self {
            max_age_ns,
            holder: None,
            last_heartbeat_seq: None,
            last_id: None,
            last_request_seq: None,
            counters: AdmissionCounters::default(),
        }
    }

    /// The process whose heartbeat the controller follows, once one was seen.
    pub fn holder(&self) -> Option<u32> {
        self.holder
    }

    pub fn counters(&self) -> AdmissionCounters {
        self.counters
    }

    /// A supervisor heartbeat was accepted (schema and stamp checked by the caller): its
    /// process becomes the trusted writer.
    pub fn on_heartbeat(&mut self, hb: &Heartbeat) {
        if self.holder != Some(hb.pid) {
            self.holder = Some(hb.pid);
            self.last_heartbeat_seq = None;
            self.last_id = None;
            self.last_request_seq = None;
        }
        count_gap(
            &mut self.last_heartbeat_seq,
            hb.stamp.seq,
            &mut self.counters.heartbeats_lost,
        );
    }

    /// Whether `req`, read at `now_ns`, goes on to the core.
    pub fn admit(&mut self, req: &MotionRequest, now_ns: u64) -> Result<(), NotAdmitted> {
        self.counters.requests_received += 1;
        let from_holder = self.holder.is_some_and(|h| h == req.sender_pid);
        if from_holder {
            count_gap(
                &mut self.last_request_seq,
                req.stamp.seq,
                &mut self.counters.requests_lost,
            );
        }
        let verdict = self.check(req, now_ns, from_holder);
        if verdict.is_err() {
            self.counters.requests_not_admitted += 1;
        }
        verdict
    }

    fn check(
        &mut self,
        req: &MotionRequest,
        now_ns: u64,
        from_holder: bool,
    ) -> Result<(), NotAdmitted> {
        if MotionKind::from_raw(req.kind) == Some(MotionKind::Stop) {
            if from_holder {
                self.last_id = self.last_id.max(Some(req.request_id));
            }
            return Ok(());
        }
        let Some(holder) = self.holder else {
            return Err(not_admitted(
                RefusalCode::NoHeartbeat,
                format_args!(
                    "no supervisor heartbeat yet: requests are taken from its process only"
                ),
            ));
        };
        if !from_holder {
            return Err(not_admitted(
                RefusalCode::UntrustedSender,
                format_args!(
                    "request from process {}, but the supervisor heartbeat comes from process {holder}",
                    req.sender_pid
                ),
            ));
        }
        let max_ms = self.max_age_ns as f64 * 1e-6;
        if req.stamp.tov_ns == 0 {
            return Err(not_admitted(
                RefusalCode::Stale,
                format_args!("request not stamped (tov 0)"),
            ));
        }
        if req.stamp.tov_ns > now_ns.saturating_add(self.max_age_ns) {
            let ahead_ms = (req.stamp.tov_ns - now_ns) as f64 * 1e-6;
            return Err(not_admitted(
                RefusalCode::Stale,
                format_args!("request stamped {ahead_ms:.0} ms in the future"),
            ));
        }
        let age_ns = now_ns.saturating_sub(req.stamp.tov_ns);
        if age_ns > self.max_age_ns {
            return Err(not_admitted(
                RefusalCode::Stale,
                format_args!(
                    "request is {:.0} ms old (safety.max_request_age_ms = {max_ms:.0})",
                    age_ns as f64 * 1e-6
                ),
            ));
        }
        if req.request_id != 0 {
            if let Some(last) = self.last_id
                && req.request_id <= last
            {
                return Err(not_admitted(
                    RefusalCode::IdNotIncreasing,
                    format_args!(
                        "request id {} does not increase (last taken: {last})",
                        req.request_id
                    ),
                ));
            }
            self.last_id = Some(req.request_id);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::Stamp;

    const MS: u64 = 1_000_000;
    const NOW: u64 = 100_000 * MS;

    fn heartbeat(pid: u32, seq: u64) -> Heartbeat {
        Heartbeat {
            stamp: Stamp { tov_ns: NOW, seq },
            pid,
            ..Heartbeat::default()
        }
    }

    fn request(id: u64, kind: MotionKind, sender_pid: u32, tov_ns: u64) -> MotionRequest {
        MotionRequest {
            stamp: Stamp { tov_ns, seq: id },
            request_id: id,
            kind: kind as u32,
            sender_pid,
            ..MotionRequest::default()
        }
    }

    fn admission() -> RequestAdmission {
        let mut a = RequestAdmission::new(100 * MS);
        a.on_heartbeat(&heartbeat(42, 1));
        a
    }

    fn code(r: Result<(), NotAdmitted>) -> Option<RefusalCode> {
        r.err().map(|n| n.code)
    }

    #[test]
    fn only_the_heartbeats_process_is_admitted() {
        let mut a = RequestAdmission::new(100 * MS);
        let r = a.admit(&request(1, MotionKind::MoveTo, 42, NOW), NOW);
        assert_eq!(code(r), Some(RefusalCode::NoHeartbeat));
        a.on_heartbeat(&heartbeat(42, 1));
        let r = a
            .admit(&request(2, MotionKind::MoveTo, 7, NOW), NOW)
            .unwrap_err();
        assert_eq!(r.code, RefusalCode::UntrustedSender);
        assert!(r.reason.as_str().contains("process 7"), "{:?}", r.reason);
        assert!(r.reason.as_str().contains("process 42"), "{:?}", r.reason);
        assert!(
            a.admit(&request(3, MotionKind::MoveTo, 42, NOW), NOW)
                .is_ok()
        );
        assert_eq!(a.counters().requests_received, 3);
        assert_eq!(a.counters().requests_not_admitted, 2);
    }

    #[test]
    fn stale_and_future_stamps_are_refused() {
        let mut a = admission();
        let old = a.admit(&request(1, MotionKind::MoveTo, 42, NOW - 101 * MS), NOW);
        assert_eq!(code(old), Some(RefusalCode::Stale));
        let unstamped = a.admit(&request(2, MotionKind::MoveTo, 42, 0), NOW);
        assert_eq!(code(unstamped), Some(RefusalCode::Stale));
        let ahead = a.admit(&request(3, MotionKind::MoveTo, 42, NOW + 101 * MS), NOW);
        assert_eq!(code(ahead), Some(RefusalCode::Stale));
        // A stale request does not use up its id: sent again fresh, it is taken.
        assert!(
            a.admit(&request(1, MotionKind::MoveTo, 42, NOW - 100 * MS), NOW)
                .is_ok()
        );
    }

    #[test]
    fn ids_must_increase_and_start_afresh_with_a_new_supervisor() {
        let mut a = admission();
        assert!(
            a.admit(&request(5, MotionKind::MoveTo, 42, NOW), NOW)
                .is_ok()
        );
        for id in [5, 4] {
            let r = a.admit(&request(id, MotionKind::Reset, 42, NOW), NOW);
            assert_eq!(code(r), Some(RefusalCode::IdNotIncreasing), "id {id}");
        }
        // Id 0 goes on to the core, which refuses it as invalid.
        assert!(
            a.admit(&request(0, MotionKind::MoveTo, 42, NOW), NOW)
                .is_ok()
        );
        assert!(
            a.admit(&request(6, MotionKind::MoveTo, 42, NOW), NOW)
                .is_ok()
        );
        a.on_heartbeat(&heartbeat(43, 1));
        assert!(
            a.admit(&request(1, MotionKind::MoveTo, 43, NOW), NOW)
                .is_ok()
        );
    }

    #[test]
    fn a_stop_is_always_admitted() {
        let mut a = RequestAdmission::new(100 * MS);
        assert!(a.admit(&request(1, MotionKind::Stop, 0, 0), NOW).is_ok());
        a.on_heartbeat(&heartbeat(42, 1));
        assert!(
            a.admit(&request(9, MotionKind::Stop, 7, NOW - 10_000 * MS), NOW)
                .is_ok()
        );
        assert!(a.admit(&request(9, MotionKind::Stop, 42, NOW), NOW).is_ok());
        // The holder's Stop used its id up.
        let r = a.admit(&request(9, MotionKind::MoveTo, 42, NOW), NOW);
        assert_eq!(code(r), Some(RefusalCode::IdNotIncreasing));
        assert_eq!(a.counters().requests_not_admitted, 1);
    }

    #[test]
    fn gaps_in_the_numbering_are_counted_as_lost() {
        let mut a = admission();
        for seq in [2, 3, 7] {
            a.on_heartbeat(&heartbeat(42, seq));
        }
        assert_eq!(a.counters().heartbeats_lost, 3);
        // A restarted pacer counts from 1 again: no loss.
        a.on_heartbeat(&heartbeat(42, 1));
        assert_eq!(a.counters().heartbeats_lost, 3);
        for id in [1, 2, 5] {
            let _ = a.admit(&request(id, MotionKind::MoveTo, 42, NOW), NOW);
        }
        assert_eq!(a.counters().requests_lost, 2);
        // Another sender's numbering is not the holder's.
        let _ = a.admit(&request(100, MotionKind::MoveTo, 7, NOW), NOW);
        assert_eq!(a.counters().requests_lost, 2);
    }
}
