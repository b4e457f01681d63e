//! One conformance suite for every [`SerialLink`] implementation, written once.
//!
//! Each case takes two connected ends (`a`, `b`), possibly of different types (a pty master
//! and a [`super::TtySerial`] on its slave). A case returns `Err(Failure)` naming itself and
//! what went wrong; it never panics and gives up after [`PROGRESS_TIMEOUT`] without
//! progress, so a broken link fails instead of hanging. Nothing here asserts how fast
//! anything is.

use super::SerialLink;
use std::time::{Duration, Instant};

/// The longest a case waits without any byte moving before it fails.
pub const PROGRESS_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a case polls to be sure that no (further) byte arrives.
pub const QUIET_WINDOW: Duration = Duration::from_millis(20);

/// A failed conformance case.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("serial conformance case `{case}` failed: {detail}")]
pub struct Failure {
    /// The case's function name.
    pub case: &'static str,
    /// What was expected and what happened.
    pub detail: String,
}

fn fail(case: &'static str, detail: impl Into<String>) -> Failure {
    Failure {
        case,
        detail: detail.into(),
    }
}

/// Every case, in order, both directions; stops at the first failure.
pub fn run_all<A: SerialLink, B: SerialLink>(a: &mut A, b: &mut B) -> Result<(), Failure> {
    read_on_an_idle_line_returns_zero(a, b)?;
    empty_buffers_move_nothing(a, b)?;
    bytes_arrive_in_order(a, b)?;
    bytes_arrive_in_order(b, a)?;
    a_10_kb_burst_arrives_without_loss_when_drained(a, b)?;
    a_10_kb_burst_arrives_without_loss_when_drained(b, a)?;
    Ok(())
}

/// Streams `data` from `tx` to `rx`, reading while writing, and returns what arrived.
fn transfer<A: SerialLink, B: SerialLink>(
    tx: &mut A,
    rx: &mut B,
    data: &[u8],
    case: &'static str,
) -> Result<Vec<u8>, Failure> {
    let mut sent = 0;
    let mut received = Vec::with_capacity(data.len());
    let mut buf = [0u8; 512];
    let mut last_progress = Instant::now();
    while received.len() < data.len() {
        let mut progressed = false;
        if sent < data.len() {
            let n = tx
                .write(&data[sent..])
                .map_err(|e| fail(case, format!("write failed after {sent} bytes: {e}")))?;
            sent += n;
            progressed |= n > 0;
        }
        let n = rx.read(&mut buf).map_err(|e| {
            fail(
                case,
                format!("read failed after {} bytes: {e}", received.len()),
            )
        })?;
        received.extend_from_slice(&buf[..n]);
        progressed |= n > 0;
        if progressed {
            last_progress = Instant::now();
        } else if last_progress.elapsed() > PROGRESS_TIMEOUT {
            return Err(fail(
                case,
                format!(
                    "stalled: {sent} of {} bytes written, {} received, nothing moved for \
                     {PROGRESS_TIMEOUT:?}",
                    data.len(),
                    received.len()
                ),
            ));
        } else {
            std::thread::yield_now();
        }
    }
    Ok(received)
}

fn expect_quiet<B: SerialLink>(rx: &mut B, case: &'static str) -> Result<(), Failure> {
    let deadline = Instant::now() + QUIET_WINDOW;
    let mut buf = [0u8; 64];
    while Instant::now() < deadline {
        let n = rx
            .read(&mut buf)
            .map_err(|e| fail(case, format!("read failed: {e}")))?;
        if n > 0 {
            return Err(fail(
                case,
                format!("{n} unexpected bytes: {:02x?}", &buf[..n]),
            ));
        }
        std::thread::yield_now();
    }
    Ok(())
}

fn compare(case: &'static str, sent: &[u8], received: &[u8]) -> Result<(), Failure> {
    if let Some(i) = sent.iter().zip(received).position(|(s, r)| s != r) {
        return Err(fail(
            case,
            format!(
                "byte {i} differs: sent {:#04x}, received {:#04x}",
                sent[i], received[i]
            ),
        ));
    }
    if sent.len() != received.len() {
        return Err(fail(
            case,
            format!("sent {} bytes, received {}", sent.len(), received.len()),
        ));
    }
    Ok(())
}

/// `read` on a line with nothing pending returns `Ok(0)`, repeatedly, on both ends.
pub fn read_on_an_idle_line_returns_zero<A: SerialLink, B: SerialLink>(
    a: &mut A,
    b: &mut B,
) -> Result<(), Failure> {
    const CASE: &str = "read_on_an_idle_line_returns_zero";
    let mut buf = [0u8; 64];
    for _ in 0..100 {
        for (end, n) in [("a", a.read(&mut buf)), ("b", b.read(&mut buf))] {
            match n {
                Ok(0) => {}
                Ok(n) => return Err(fail(CASE, format!("end {end} read {n} bytes"))),
                Err(e) => return Err(fail(CASE, format!("end {end}: {e}"))),
            }
        }
    }
    Ok(())
}

/// Writing or reading an empty buffer moves nothing and is not an error.
pub fn empty_buffers_move_nothing<A: SerialLink, B: SerialLink>(
    a: &mut A,
    b: &mut B,
) -> Result<(), Failure> {
    const CASE: &str = "empty_buffers_move_nothing";
    match a.write(&[]) {
        Ok(0) => {}
        other => return Err(fail(CASE, format!("write(&[]) returned {other:?}"))),
    }
    match b.read(&mut []) {
        Ok(0) => {}
        other => return Err(fail(CASE, format!("read(&mut []) returned {other:?}"))),
    }
    expect_quiet(b, CASE)
}

/// Every byte value 0..=255 (control characters included: the line is raw) arrives
/// unchanged and in order, then nothing more.
pub fn bytes_arrive_in_order<A: SerialLink, B: SerialLink>(
    tx: &mut A,
    rx: &mut B,
) -> Result<(), Failure> {
    const CASE: &str = "bytes_arrive_in_order";
    let data: Vec<u8> = (0..=255u8).chain((0..=255u8).rev()).collect();
    let received = transfer(tx, rx, &data, CASE)?;
    compare(CASE, &data, &received)?;
    expect_quiet(rx, CASE)
}

/// 10 kB written as fast as the line accepts, while the other end drains, all arrive.
pub fn a_10_kb_burst_arrives_without_loss_when_drained<A: SerialLink, B: SerialLink>(
    tx: &mut A,
    rx: &mut B,
) -> Result<(), Failure> {
    const CASE: &str = "a_10_kb_burst_arrives_without_loss_when_drained";
    let data: Vec<u8> = (0..10_240u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
        .collect();
    let received = transfer(tx, rx, &data, CASE)?;
    compare(CASE, &data, &received)?;
    expect_quiet(rx, CASE)
}
