//! Plausibility of what the devices say, for [`super::ControllerCore`]: a sensor's sample
//! counter must advance, and the arm must acknowledge the setpoints (`applied_seq`) and
//! follow them. Fixed-size state, bounded loops, no allocation: it runs inside the hard loop.
//!
//! # The arm's acknowledgement and its following error
//!
//! The host numbers its setpoints; the wire carries the number modulo 64
//! ([`SEQ_MODULO`]) and the arm's STATUS echoes the last one it applied. [`SetpointLog`]
//! keeps the last 64 setpoints sent (position and send time) and, for every wire number, the
//! newest setpoint sent with it. A STATUS is read as the *newest* setpoint with its number:
//! the most advanced reading, so an arm is never judged later than it may be.
//!
//! A lag is measured from the setpoints' send times in this process and counts only when it
//! exceeds a [`Window`] both in time and in setpoints: a stall of the loop (it sends nothing,
//! then its generator jumps up to four periods at once) is not the arm's lag, nor is a loop
//! that sends faster than its period. A stall of the arm is not either: it reports nothing
//! meanwhile and applies the whole backlog when it runs again.
//!
//! * **Acknowledgement** ([`MotionWatch::on_status`]): the setpoint the arm applied must be
//!   within the acknowledgement window (`arm.feedback_timeout_ms`) of the newest one. Before
//!   the arm applied any setpoint of the motion, the motion's first setpoint stands in for
//!   it. An arm whose `applied_seq` froze lags by up to 64 setpoints before its number comes
//!   round again, so the window is capped below that (`config::MAX_ACK_WINDOW_PERIODS`).
//! * **Following error** ([`MotionWatch::on_feedback`]): FEEDBACK follows the STATUS of the
//!   same report. The measured TCP must lie within `arm.max_following_error_mm` of the path
//!   of the setpoints within the following window (`arm.following_window_ms`) up to the
//!   applied one (from the motion's start when the window reaches back to it). That path, not
//!   the newest setpoint, is the reference: under a time scale K the newest setpoint leads
//!   the feedback by the report latency × speed × K (0.5 m at 500 mm/s, K = 200 and 5 ms).
//!   The window lets an arm catch up with a setpoint that jumped; a stuck arm is noticed once
//!   the window has moved on past it by the bound. Translation only; rotation is not judged.

use drivers::protocol::pack::SEQ_MODULO;

/// Setpoints remembered: one per wire sequence number.
const SLOTS: usize = SEQ_MODULO as usize;

/// Why a sensor frame was not used, per sensor (the last one is kept in [`SensorHealth`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorFrameFault {
    /// The sample counter repeated the previous frame's value or went back: a frozen or
    /// replayed frame.
    CounterNotAdvancing { counter: u8 },
    /// The frame names another sensor than the slot it arrived for (CAN: its index byte
    /// differs from its identifier's).
    IndexMismatch { claimed: u8 },
}

/// What the controller judged of one sensor's frames so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SensorHealth {
    /// Its counter has not advanced for `sensors.max_repeated_counter` frames in a row.
    pub frozen: bool,
    /// Frames in a row whose counter did not advance (0 after a frame that advanced).
    pub not_advancing_run: u32,
    /// Frames refused because their counter did not advance.
    pub not_advancing_frames: u64,
    /// Frames refused because they named another sensor.
    pub index_mismatches: u64,
    /// The last fault seen, if any.
    pub last_fault: Option<SensorFrameFault>,
}

/// The sample counter of one sensor.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct CounterWatch {
    /// The previous frame's counter, advancing or not (so a sensor that restarted its count
    /// is followed again after one frame).
    previous: Option<u8>,
    run: u32,
    refused: u64,
}

impl CounterWatch {
    /// Judges a frame's counter: `true` when it advanced (by 1 to 127, lost frames in
    /// between are fine), `false` when it repeated the previous value or went back.
    pub(super) fn advance(&mut self, counter: u8) -> bool {
        let advanced = self
            .previous
            .is_none_or(|p| (1..=127).contains(&counter.wrapping_sub(p)));
        self.previous = Some(counter);
        if advanced {
            self.run = 0;
        } else {
            self.run = self.run.saturating_add(1);
            self.refused = self.refused.saturating_add(1);
        }
        advanced
    }

    pub(super) fn is_frozen(&self, max_repeated: u8) -> bool {
        self.run >= u32::from(max_repeated)
    }

    pub(super) fn run(&self) -> u32 {
        self.run
    }

    pub(super) fn refused(&self) -> u64 {
        self.refused
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Sent {
    /// Host number of the setpoint (1, 2, …; 0 = slot unused).
    counter: u64,
    sent_ns: u64,
    position_m: [f64; 3],
}

/// The last [`SLOTS`] setpoints sent to the arm.
#[derive(Debug, Clone)]
pub(super) struct SetpointLog {
    /// Indexed by host number modulo [`SLOTS`].
    sent: [Sent; SLOTS],
    /// The host number of the newest setpoint sent with each wire number (0: none).
    counter_of_seq: [u64; SLOTS],
    /// Host number of the newest setpoint (0: none sent yet).
    newest: u64,
    newest_ns: u64,
}

impl SetpointLog {
    pub(super) fn new() -> Self {
        Self {
            sent: [Sent::default(); SLOTS],
            counter_of_seq: [0; SLOTS],
            newest: 0,
            newest_ns: 0,
        }
    }

    /// Records a setpoint that went onto the bus with wire number `seq`; returns its host
    /// number.
    pub(super) fn record(&mut self, seq: u8, position_m: [f64; 3], now_ns: u64) -> u64 {
        self.newest += 1;
        self.newest_ns = now_ns;
        self.sent[(self.newest % SLOTS as u64) as usize] = Sent {
            counter: self.newest,
            sent_ns: now_ns,
            position_m,
        };
        self.counter_of_seq[usize::from(seq) % SLOTS] = self.newest;
        self.newest
    }

    /// The newest setpoint sent with wire number `seq` (0: none).
    fn counter_of(&self, seq: u8) -> u64 {
        self.counter_of_seq[usize::from(seq) % SLOTS]
    }

    fn get(&self, counter: u64) -> Option<&Sent> {
        let s = &self.sent[(counter % SLOTS as u64) as usize];
        (counter != 0 && s.counter == counter).then_some(s)
    }

    /// Distance from `p` to the path `origin` (if any) → setpoint `from` → … → setpoint
    /// `to`, over the setpoints still held. At most [`SLOTS`] segments.
    fn distance_to_path(&self, origin: Option<[f64; 3]>, from: u64, to: u64, p: [f64; 3]) -> f64 {
        let mut best = f64::INFINITY;
        let mut previous = origin;
        let from = from.max(to.saturating_sub(SLOTS as u64 - 1)).min(to);
        for counter in from..=to {
            let Some(s) = self.get(counter) else {
                continue;
            };
            best = best.min(match previous {
                Some(a) => distance_to_segment(p, a, s.position_m),
                None => norm(sub(p, s.position_m)),
            });
            previous = Some(s.position_m);
        }
        best
    }
}

/// What a motion knows of the arm's acknowledgements and feedback.
#[derive(Debug, Clone, Copy)]
pub(super) struct MotionWatch {
    /// Where the motion started (the arm was there, or still streaming towards it).
    start_m: [f64; 3],
    /// Host number and send time of the motion's first setpoint (0: none sent yet).
    first: u64,
    first_ns: u64,
    /// The setpoint of the STATUS waiting for its FEEDBACK (0: none, or not of this motion).
    pending: u64,
}

/// How far behind the newest setpoint (acknowledgement) or the applied one (following) the
/// arm may be: a lag counts only when it exceeds both the time and the number of setpoints.
/// Time alone would count a stall of the loop (a gap in sending, and the next setpoint jumps)
/// against the arm; setpoints alone would count a loop that sends faster than its period
/// (as the allocation test's does) against it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Window {
    pub ns: u64,
    pub setpoints: u64,
}

impl Window {
    /// `ns` of send time, or as many loop periods of `period_ns`.
    pub(super) fn new(ns: u64, period_ns: u64) -> Self {
        Self {
            ns,
            setpoints: (ns / period_ns.max(1)).max(1),
        }
    }

    fn exceeded(&self, lag_ns: u64, lag_setpoints: u64) -> bool {
        lag_ns > self.ns && lag_setpoints > self.setpoints
    }
}

/// The arm's acknowledgement lagged: the setpoint it applied was sent this long before the
/// newest one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct AckLag(pub u64);

/// The arm's measured TCP was this far from the path of the setpoints it applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct FollowingError(pub f64);

impl MotionWatch {
    pub(super) fn new(start_m: [f64; 3]) -> Self {
        Self {
            start_m,
            first: 0,
            first_ns: 0,
            pending: 0,
        }
    }

    /// A setpoint of this motion went out (host number `counter`).
    pub(super) fn on_setpoint_sent(&mut self, counter: u64, now_ns: u64) {
        if self.first == 0 {
            self.first = counter;
            self.first_ns = now_ns;
        }
    }

    /// A STATUS arrived saying the arm applied wire number `applied_seq`. `Ok` with the lag
    /// (send time of the newest setpoint minus that of the applied one); `Err` when it
    /// exceeds `window`.
    pub(super) fn on_status(
        &mut self,
        log: &SetpointLog,
        applied_seq: u8,
        window: Window,
    ) -> Result<u64, AckLag> {
        self.pending = 0;
        if self.first == 0 {
            return Ok(0);
        }
        let counter = log.counter_of(applied_seq);
        let ours = counter >= self.first;
        let (applied_ns, behind) = match log.get(counter) {
            Some(s) if ours => (s.sent_ns, log.newest - counter),
            // Nothing of this motion applied yet: it lags at least since the first.
            _ => (self.first_ns, log.newest + 1 - self.first),
        };
        let lag = log.newest_ns.saturating_sub(applied_ns);
        if window.exceeded(lag, behind) {
            return Err(AckLag(lag));
        }
        if ours {
            self.pending = counter;
        }
        Ok(lag)
    }

    /// A FEEDBACK arrived with the measured position. Judged only right after a STATUS that
    /// named a setpoint of this motion, against the path of the setpoints within `window`
    /// of the applied one (from the motion's start if the window reaches back to it): `Ok`
    /// with the following error (`None`: not judged), `Err` when it exceeds `bound_m`.
    pub(super) fn on_feedback(
        &mut self,
        log: &SetpointLog,
        measured_m: [f64; 3],
        bound_m: f64,
        window: Window,
    ) -> Result<Option<f64>, FollowingError> {
        let applied = core::mem::take(&mut self.pending);
        let Some(applied_ns) = log.get(applied).map(|s| s.sent_ns) else {
            return Ok(None);
        };
        // Walk back over the setpoints within the window (at most the ones held).
        let mut from = applied;
        while from > self.first
            && log.get(from - 1).is_some_and(|s| {
                !window.exceeded(applied_ns.saturating_sub(s.sent_ns), applied + 1 - from)
            })
        {
            from -= 1;
        }
        // Back to the motion's first setpoint: the arm may still be on its way from the start.
        let origin = (from == self.first).then_some(self.start_m);
        let error = log.distance_to_path(origin, from, applied, measured_m);
        if error > bound_m {
            return Err(FollowingError(error));
        }
        Ok(Some(error))
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// Distance from `p` to the segment `a`–`b`.
fn distance_to_segment(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = if len2 > 0.0 {
        (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    norm(sub(
        p,
        [a[0] + ab[0] * t, a[1] + ab[1] * t, a[2] + ab[2] * t],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_counter_must_advance_and_a_restarted_count_is_followed_after_one_frame() {
        let mut c = CounterWatch::default();
        assert!(c.advance(250), "the first frame");
        assert!(c.advance(251));
        assert!(c.advance(3), "wraps, frames lost in between");
        assert!(!c.advance(3), "repeated");
        assert!(!c.advance(2), "went back");
        assert_eq!(c.run(), 2);
        assert!(c.is_frozen(2) && !c.is_frozen(3));
        assert!(
            c.advance(3),
            "advances from the previous frame, whatever it was"
        );
        assert_eq!((c.run(), c.refused()), (0, 2));
        // Half the counter space ahead is too far to be progress.
        assert!(!c.advance(3 + 128));
    }

    #[test]
    fn the_path_distance_covers_the_segments_between_the_points() {
        let mut log = SetpointLog::new();
        for i in 0..10u8 {
            log.record(i + 1, [f64::from(i) * 0.01, 0.0, 0.0], u64::from(i));
        }
        // Beside the path halfway between setpoints 3 and 4 (x = 0.02 and 0.03).
        let d = log.distance_to_path(None, 3, 4, [0.025, 0.004, 0.0]);
        assert!((d - 0.004).abs() < 1e-12, "{d}");
        // Behind the first point of the path: the distance to it.
        let d = log.distance_to_path(None, 3, 4, [0.0, 0.0, 0.0]);
        assert!((d - 0.02).abs() < 1e-12, "{d}");
        // With an origin the path starts there.
        let d = log.distance_to_path(Some([0.0; 3]), 3, 4, [0.0, 0.0, 0.0]);
        assert!(d < 1e-12, "{d}");
        // Setpoints no longer held are skipped: 70 more push the first ones out.
        for i in 0..70u64 {
            log.record((i % 64) as u8, [1.0, 0.0, 0.0], 100 + i);
        }
        assert!(log.get(3).is_none());
        assert!(log.get(80).is_some());
    }

    #[test]
    fn the_applied_setpoint_is_read_as_the_newest_with_its_wire_number() {
        let mut log = SetpointLog::new();
        let mut watch = MotionWatch::new([0.0; 3]);
        // 100 setpoints at 1 ms; wire numbers wrap at 64.
        for n in 1..=100u64 {
            let c = log.record((n % 64) as u8, [0.0; 3], n * 1_000_000);
            watch.on_setpoint_sent(c, n * 1_000_000);
        }
        let window = Window::new(10_000_000, 1_000_000);
        // Wire 30 is setpoint 94 (not 30): 6 ms behind the newest.
        assert_eq!(watch.on_status(&log, 30, window), Ok(6_000_000));
        // Wire 37 is setpoint 37 (101 was not sent): 63 ms behind.
        assert_eq!(watch.on_status(&log, 37, window), Err(AckLag(63_000_000)));
        // 63 setpoints behind but sent within 10 ms (a loop faster than its period): fine.
        let mut fast = SetpointLog::new();
        let mut watch = MotionWatch::new([0.0; 3]);
        for n in 1..=100u64 {
            let c = fast.record((n % 64) as u8, [0.0; 3], n * 100_000);
            watch.on_setpoint_sent(c, n * 100_000);
        }
        assert_eq!(watch.on_status(&fast, 37, window), Ok(6_300_000));
        // One setpoint behind, sent 63 ms before the newest (a stalled loop): fine.
        let mut stalled = SetpointLog::new();
        let mut watch = MotionWatch::new([0.0; 3]);
        for (n, t) in [(1u64, 0u64), (2, 63_000_000)] {
            let c = stalled.record(n as u8, [0.0; 3], t);
            watch.on_setpoint_sent(c, t);
        }
        assert_eq!(watch.on_status(&stalled, 1, window), Ok(63_000_000));
    }
}
