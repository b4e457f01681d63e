//! A serial port (`/dev/ttyUSB0`, `/dev/ttyS1`, a pty slave, ...) as a non-blocking
//! [`SerialLink`].
//!
//! The port is opened and configured (raw mode, baud rate, 8N1, no flow control, exclusive
//! access) with the `serialport` crate, then driven with plain `read`/`write` calls on its
//! descriptor switched to `O_NONBLOCK`. `serialport`'s own `Read`/`Write` with a zero timeout
//! would do the same job but build an `io::Error` with a message string, which allocates, on
//! every read that finds nothing: the hard loop calls `read` every period.

use super::{SerialError, SerialLink};
use std::io;
use std::os::fd::{AsRawFd, RawFd};
use std::time::Duration;

/// Sets `O_NONBLOCK` on `fd`.
pub(crate) fn set_nonblocking(fd: RawFd) -> io::Result<()> {
    // SAFETY: fcntl with F_GETFL/F_SETFL takes plain integers on a descriptor we own.
    let flags = unsafe { libc::fcntl(fd, libc::F_GETFL) };
    if flags < 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: as above.
    if unsafe { libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) } < 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

/// Reads what is pending on a non-blocking descriptor: `Ok(0)` when nothing is.
/// `EINTR` is retried; other errors are returned. Never allocates.
pub(crate) fn read_nonblocking(fd: RawFd, buf: &mut [u8]) -> io::Result<usize> {
    if buf.is_empty() {
        return Ok(0);
    }
    loop {
        // SAFETY: read writes at most `buf.len()` bytes into `buf`, which we borrow mutably.
        let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
        if n >= 0 {
            return Ok(n as usize);
        }
        let err = io::Error::last_os_error();
        match err.kind() {
            io::ErrorKind::WouldBlock => return Ok(0),
            io::ErrorKind::Interrupted => continue,
            _ => return Err(err),
        }
    }
}

/// Writes what the descriptor accepts now: `Ok(0)` when its buffer is full.
/// `EINTR` is retried; other errors are returned. Never allocates.
pub(crate) fn write_nonblocking(fd: RawFd, bytes: &[u8]) -> io::Result<usize> {
    if bytes.is_empty() {
        return Ok(0);
    }
    loop {
        // SAFETY: write reads at most `bytes.len()` bytes from `bytes`, which we borrow.
        let n = unsafe { libc::write(fd, bytes.as_ptr().cast(), bytes.len()) };
        if n >= 0 {
            return Ok(n as usize);
        }
        let err = io::Error::last_os_error();
        match err.kind() {
            io::ErrorKind::WouldBlock => return Ok(0),
            io::ErrorKind::Interrupted => continue,
            _ => return Err(err),
        }
    }
}

/// Describes an I/O error of a serial line, with a hint for the common ones.
pub(crate) fn describe(err: &io::Error) -> String {
    match err.raw_os_error() {
        Some(libc::EIO) => format!("{err} (the other end closed, or the device went away)"),
        _ => err.to_string(),
    }
}

/// A serial port opened for non-blocking raw byte I/O.
#[derive(Debug)]
pub struct TtySerial {
    port: serialport::TTYPort,
    path: String,
}

impl TtySerial {
    /// Opens `path` at `baud` baud, 8N1, raw, no flow control, exclusively, non-blocking.
    ///
    /// Fails with [`SerialError::Open`] naming the port: it does not exist, is not a tty,
    /// is in use (ports open exclusively), or refuses the settings.
    pub fn open(path: &str, baud: u32) -> Result<Self, SerialError> {
        let open_err = |detail: String| SerialError::Open {
            port: path.to_owned(),
            detail,
        };
        if baud == 0 {
            return Err(open_err("baud rate 0 is not a rate".to_owned()));
        }
        let port = serialport::new(path, baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::ZERO)
            .open_native()
            .map_err(|e| open_err(format!("{e} ({:?})", e.kind)))?;
        set_nonblocking(port.as_raw_fd())
            .map_err(|e| open_err(format!("cannot make the port non-blocking: {e}")))?;
        Ok(Self {
            port,
            path: path.to_owned(),
        })
    }

    /// The device path this port was opened with.
    pub fn path(&self) -> &str {
        &self.path
    }
}

impl SerialLink for TtySerial {
    fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError> {
        write_nonblocking(self.port.as_raw_fd(), bytes).map_err(|e| SerialError::Write {
            port: self.path.clone(),
            detail: describe(&e),
        })
    }

    fn read(&mut self, buf: &mut [u8]) -> Result<usize, SerialError> {
        read_nonblocking(self.port.as_raw_fd(), buf).map_err(|e| SerialError::Read {
            port: self.path.clone(),
            detail: describe(&e),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opening_a_missing_port_names_it() {
        let err = TtySerial::open("/dev/markcell-no-such-port", 115_200)
            .unwrap_err()
            .to_string();
        assert!(err.contains("/dev/markcell-no-such-port"), "{err}");
    }

    #[test]
    fn a_file_that_is_not_a_tty_is_refused() {
        let err = TtySerial::open("/dev/null", 115_200)
            .unwrap_err()
            .to_string();
        assert!(err.contains("/dev/null"), "{err}");
    }

    #[test]
    fn baud_zero_is_refused() {
        assert!(TtySerial::open("/dev/null", 0).is_err());
    }
}
