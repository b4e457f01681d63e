//! Serial transports: a non-blocking byte stream.

#[doc(hidden)]
pub mod conformance;
pub mod pty;
mod tty;

pub use pty::{PtyLink, PtyPair};
pub use tty::TtySerial;

/// Errors of a serial transport; each names the port.
#[derive(Debug, thiserror::Error)]
pub enum SerialError {
    #[error("cannot open serial port {port:?}: {detail}")]
    Open { port: String, detail: String },
    #[error("serial port {port:?}: write failed: {detail}")]
    Write { port: String, detail: String },
    #[error("serial port {port:?}: read failed: {detail}")]
    Read { port: String, detail: String },
}

/// A byte stream to one device. Both calls are non-blocking and allocation-free.
pub trait SerialLink {
    /// Writes as many bytes as the line accepts now; returns how many.
    fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError>;
    /// Reads what has arrived into `buf`; returns how many (0 = nothing pending).
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, SerialError>;
}
