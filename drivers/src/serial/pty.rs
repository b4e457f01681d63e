//! Pseudo-terminal pairs: a serial line inside one host, for emulators and tests.
//!
//! [`PtyPair::open`] creates a pair with `openpty`, puts both ends in raw mode (`cfmakeraw`:
//! no echo, no line editing, no CR/LF translation, 8-bit bytes) and makes them non-blocking.
//! Use it in one of two ways:
//!
//! * [`PtyPair::into_master`]: the master end as a [`SerialLink`] for an emulator, and the
//!   slave device path ([`PtyPair::slave_path`], e.g. `/dev/pts/7`) for another process,
//!   which opens it like any serial port with [`super::TtySerial::open`]. The master end keeps
//!   a slave descriptor open, so the line stays up (and bytes written before the other process
//!   opened the slave wait for it) whether or not that process is connected yet.
//! * [`PtyPair::into_links`]: both ends as [`SerialLink`]s in this process, for tests.
//!
//! A pty ignores the baud rate and buffers a few kB per direction: `write` returns how many
//! bytes fit (possibly 0) and the reader must drain, as on a real line with flow control.
//! `read` and `write` do not allocate.

use super::tty::{describe, read_nonblocking, set_nonblocking, write_nonblocking};
use super::{SerialError, SerialLink};
use std::ffi::CStr;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};

/// Label of the master end in error messages.
const MASTER_LABEL: &str = "pty master";

/// A freshly created pseudo-terminal pair, both ends raw and non-blocking.
#[derive(Debug)]
pub struct PtyPair {
    master: OwnedFd,
    slave: OwnedFd,
    slave_path: String,
}

/// One end of a pseudo-terminal as a non-blocking [`SerialLink`].
#[derive(Debug)]
pub struct PtyLink {
    fd: OwnedFd,
    /// The master end holds a slave descriptor so the line does not hang up while no other
    /// process has the slave open.
    _keep_slave_open: Option<OwnedFd>,
    label: String,
}

fn open_err(detail: String) -> SerialError {
    SerialError::Open {
        port: "new pseudo-terminal".to_owned(),
        detail,
    }
}

/// Raw mode on a terminal descriptor.
fn make_raw(fd: RawFd) -> io::Result<()> {
    // SAFETY: termios is plain old data; zeroed is a valid value that tcgetattr overwrites.
    let mut termios: libc::termios = unsafe { core::mem::zeroed() };
    // SAFETY: tcgetattr writes one termios into memory we own.
    if unsafe { libc::tcgetattr(fd, &mut termios) } != 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: cfmakeraw edits the termios we own.
    unsafe { libc::cfmakeraw(&mut termios) };
    // SAFETY: tcsetattr reads the termios we own.
    if unsafe { libc::tcsetattr(fd, libc::TCSANOW, &termios) } != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

fn set_cloexec(fd: RawFd) -> io::Result<()> {
    // SAFETY: fcntl with F_SETFD takes plain integers on a descriptor we own.
    if unsafe { libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC) } < 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

impl PtyPair {
    /// Creates a pseudo-terminal pair, raw and non-blocking on both ends.
    pub fn open() -> Result<Self, SerialError> {
        let mut master: libc::c_int = -1;
        let mut slave: libc::c_int = -1;
        // SAFETY: openpty writes two descriptors into the integers we own; a null name,
        // termios and winsize mean "do not report the name" and "defaults".
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                core::ptr::null_mut(),
                core::ptr::null(),
                core::ptr::null(),
            )
        };
        if rc != 0 {
            return Err(open_err(format!(
                "openpty failed: {}",
                io::Error::last_os_error()
            )));
        }
        // SAFETY: openpty succeeded, so both are open descriptors that nothing else owns.
        let (master, slave) =
            unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: ptsname_r writes a NUL-terminated name of at most `name.len()` bytes.
        let rc = unsafe { libc::ptsname_r(master.as_raw_fd(), name.as_mut_ptr(), name.len()) };
        if rc != 0 {
            return Err(open_err(format!(
                "ptsname_r failed: {}",
                io::Error::from_raw_os_error(rc)
            )));
        }
        // SAFETY: ptsname_r succeeded, so `name` holds a NUL-terminated string.
        let slave_path = unsafe { CStr::from_ptr(name.as_ptr()) }
            .to_str()
            .map_err(|_| open_err("the slave path is not UTF-8".to_owned()))?
            .to_owned();
        for (end, fd) in [("master", &master), ("slave", &slave)] {
            let fd = fd.as_raw_fd();
            set_cloexec(fd)
                .and_then(|()| make_raw(fd))
                .and_then(|()| set_nonblocking(fd))
                .map_err(|e| open_err(format!("cannot configure the {end} end: {e}")))?;
        }
        Ok(Self {
            master,
            slave,
            slave_path,
        })
    }

    /// The slave device path, e.g. `/dev/pts/7`: another process opens it with
    /// [`super::TtySerial::open`].
    pub fn slave_path(&self) -> &str {
        &self.slave_path
    }

    /// The master end, for the device side; the slave stays available at
    /// [`PtyPair::slave_path`].
    pub fn into_master(self) -> PtyLink {
        PtyLink {
            fd: self.master,
            _keep_slave_open: Some(self.slave),
            label: format!("{MASTER_LABEL} of {}", self.slave_path),
        }
    }

    /// Both ends, `(master, slave)`, as links in this process.
    pub fn into_links(self) -> (PtyLink, PtyLink) {
        let master = PtyLink {
            fd: self.master,
            _keep_slave_open: None,
            label: format!("{MASTER_LABEL} of {}", self.slave_path),
        };
        let slave = PtyLink {
            fd: self.slave,
            _keep_slave_open: None,
            label: self.slave_path,
        };
        (master, slave)
    }
}

impl PtyLink {
    /// What error messages call this end (`pty master of /dev/pts/N` or `/dev/pts/N`).
    pub fn label(&self) -> &str {
        &self.label
    }
}

impl SerialLink for PtyLink {
    fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError> {
        write_nonblocking(self.fd.as_raw_fd(), bytes).map_err(|e| SerialError::Write {
            port: self.label.clone(),
            detail: describe(&e),
        })
    }

    fn read(&mut self, buf: &mut [u8]) -> Result<usize, SerialError> {
        read_nonblocking(self.fd.as_raw_fd(), buf).map_err(|e| SerialError::Read {
            port: self.label.clone(),
            detail: describe(&e),
        })
    }
}
