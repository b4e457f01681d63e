//! The supervisor's flight recorder: its debug events of the current trial, kept in memory
//! (bounded) whatever the log level, so that a failed trial's report can show why each step
//! went as it did without running the whole demo again at debug level. Writing them to the
//! terminal instead slows the task enough to change what the cell does.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::time::Instant;

use tracing::field::{Field, Visit};
use tracing::{Event, Subscriber};
use tracing_subscriber::layer::{Context, Layer};

/// Most lines kept: the oldest go first (a long trial keeps its end, where it failed).
const MAX_LINES: usize = 20_000;
/// Longest line kept (bytes); longer ones are cut.
const MAX_LINE: usize = 1_000;

struct Ring {
    lines: VecDeque<String>,
    since: Option<Instant>,
    dropped: u64,
}

static RING: Mutex<Ring> = Mutex::new(Ring {
    lines: VecDeque::new(),
    since: None,
    dropped: 0,
});

/// The layer that records; give it a per-layer filter (which targets, which level).
#[derive(Debug, Default, Clone, Copy)]
pub struct FlightRecorder;

/// Forgets what was recorded and starts the clock of a new trial.
pub fn start() {
    if let Ok(mut r) = RING.lock() {
        r.lines.clear();
        r.dropped = 0;
        r.since = Some(Instant::now());
    }
}

/// The lines recorded since [`start`], oldest first, after a note of any dropped.
pub fn take() -> Vec<String> {
    let Ok(mut r) = RING.lock() else {
        return Vec::new();
    };
    let mut out = Vec::with_capacity(r.lines.len() + 1);
    if r.dropped > 0 {
        out.push(format!("({} earlier lines dropped)", r.dropped));
        r.dropped = 0;
    }
    out.extend(r.lines.drain(..));
    out
}

struct LineVisitor<'a>(&'a mut String);

impl Visit for LineVisitor<'_> {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.0, " {value:?}");
        } else {
            let _ = write!(self.0, " {}={value:?}", field.name());
        }
    }

    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            let _ = write!(self.0, " {value}");
        } else {
            let _ = write!(self.0, " {}={value}", field.name());
        }
    }
}

impl<S: Subscriber> Layer<S> for FlightRecorder {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let Ok(mut r) = RING.lock() else {
            return;
        };
        let t = r.since.map_or(0.0, |s| s.elapsed().as_secs_f64());
        let meta = event.metadata();
        let mut line = format!("{t:9.4} {:5} {}:", meta.level(), meta.target());
        event.record(&mut LineVisitor(&mut line));
        if line.len() > MAX_LINE {
            let mut cut = MAX_LINE;
            while !line.is_char_boundary(cut) {
                cut -= 1;
            }
            line.truncate(cut);
            line.push('…');
        }
        if r.lines.len() >= MAX_LINES {
            r.lines.pop_front();
            r.dropped += 1;
        }
        r.lines.push_back(line);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::layer::SubscriberExt;

    #[test]
    fn the_recorder_keeps_a_trials_events_with_their_fields_and_forgets_them_when_taken() {
        let subscriber = tracing_subscriber::registry().with(FlightRecorder);
        tracing::subscriber::with_default(subscriber, || {
            start();
            tracing::debug!(views = 7, "search at {}°", 35);
            tracing::warn!("{}", "x".repeat(3 * MAX_LINE));
            let lines = take();
            assert_eq!(lines.len(), 2, "{lines:?}");
            assert!(lines[0].contains("DEBUG"), "{}", lines[0]);
            assert!(lines[0].contains("search at 35°"), "{}", lines[0]);
            assert!(lines[0].contains("views=7"), "{}", lines[0]);
            assert!(lines[1].len() <= MAX_LINE + '…'.len_utf8(), "cut");
            assert!(take().is_empty());
            for k in 0..MAX_LINES + 5 {
                tracing::debug!("line {k}");
            }
            let lines = take();
            assert_eq!(lines.len(), MAX_LINES + 1);
            assert!(lines[0].contains("5 earlier lines dropped"), "{}", lines[0]);
            assert!(lines[1].ends_with("line 5"), "{}", lines[1]);
        });
    }
}
