//! One controller per device: a lock per SocketCAN interface and serial port, held for the
//! life of the process. Two controllers on one interface would both command the arm and
//! read each other's sensor frames as their own; the second is refused at start-up with a
//! message that names the process holding the device.
//!
//! The lock is `flock(2)` on `/run/lock/markcell-<kind>-<name>.lock` (the temporary folder
//! where `/run/lock` cannot be written): the kernel drops it when the holder dies however it
//! dies, so a crashed controller never leaves a device locked. The holder writes its pid in
//! the file for the message. Virtual buses need none: they belong to one cell instance,
//! which admits one controller already.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

/// A device held by this process until dropped.
#[derive(Debug)]
pub struct DeviceLock {
    _file: File,
    pub path: PathBuf,
}

/// Why a device could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum DeviceLockError {
    #[error("{kind} {name} is in use by {holder} (lock {path}): one controller per device")]
    Held {
        kind: &'static str,
        name: String,
        holder: String,
        path: PathBuf,
    },
    #[error("lock file {path} for {kind} {name}: {source}")]
    Io {
        kind: &'static str,
        name: String,
        path: PathBuf,
        source: std::io::Error,
    },
}

/// The folder the locks live in: `/run/lock` where this process may write, else the
/// temporary folder.
pub fn lock_dir() -> PathBuf {
    let run_lock = Path::new("/run/lock");
    // SAFETY: access(2) on a NUL-terminated literal path.
    let writable = unsafe { libc::access(c"/run/lock".as_ptr(), libc::W_OK) } == 0;
    if run_lock.is_dir() && writable {
        run_lock.to_path_buf()
    } else {
        std::env::temp_dir()
    }
}

impl DeviceLock {
    /// Locks device `name` of `kind` ("CAN interface", "serial port") in `dir`, or says who
    /// holds it. The name is reduced to its file name's safe characters (`/dev/ttyUSB0` →
    /// `dev_ttyUSB0`).
    pub fn acquire_in(dir: &Path, kind: &'static str, name: &str) -> Result<Self, DeviceLockError> {
        let safe: String = name
            .trim_start_matches('/')
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let tag = kind
            .split_whitespace()
            .next()
            .unwrap_or(kind)
            .to_lowercase();
        let path = dir.join(format!("markcell-{tag}-{safe}.lock"));
        let io = |source| DeviceLockError::Io {
            kind,
            name: name.to_owned(),
            path: path.clone(),
            source,
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .or_else(|_| File::open(&path))
            .map_err(io)?;
        // SAFETY: flock(2) on a descriptor this function owns.
        let locked = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
        if !locked {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() != Some(libc::EWOULDBLOCK) {
                return Err(io(err));
            }
            let mut text = String::new();
            let _ = file.read_to_string(&mut text);
            return Err(DeviceLockError::Held {
                kind,
                name: name.to_owned(),
                holder: holder_of(text.trim()),
                path,
            });
        }
        // Ours: say so for the next one's message (a read-only file keeps the old pid).
        if file.set_len(0).is_ok() && file.rewind().is_ok() {
            let _ = writeln!(file, "{}", std::process::id());
        }
        Ok(Self { _file: file, path })
    }

    /// [`Self::acquire_in`] the folder of [`lock_dir`].
    pub fn acquire(kind: &'static str, name: &str) -> Result<Self, DeviceLockError> {
        Self::acquire_in(&lock_dir(), kind, name)
    }
}

/// "process 1234 (cell-controller)", from the pid the holder wrote.
fn holder_of(pid_text: &str) -> String {
    match pid_text.parse::<u32>() {
        Ok(pid) => match std::fs::read_to_string(format!("/proc/{pid}/comm")) {
            Ok(comm) => format!("process {pid} ({})", comm.trim()),
            Err(_) => format!("process {pid}"),
        },
        Err(_) => "another process".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("markcell-lock-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("test folder");
        d
    }

    #[test]
    fn a_second_lock_on_one_device_is_refused_naming_the_holder() {
        let d = dir("second");
        let first = DeviceLock::acquire_in(&d, "CAN interface", "vcan0").expect("free");
        let err = DeviceLock::acquire_in(&d, "CAN interface", "vcan0").expect_err("held");
        let text = err.to_string();
        assert!(
            text.contains(&format!("process {}", std::process::id())),
            "{text}"
        );
        assert!(text.contains("CAN interface vcan0 is in use"), "{text}");
        // Another interface is free; and the first, once dropped.
        let other = DeviceLock::acquire_in(&d, "CAN interface", "vcan1").expect("vcan1 free");
        drop(first);
        DeviceLock::acquire_in(&d, "CAN interface", "vcan0").expect("free again");
        drop(other);
        let _ = std::fs::remove_dir_all(d);
    }

    #[test]
    fn a_device_path_becomes_a_safe_file_name() {
        let d = dir("path");
        let lock = DeviceLock::acquire_in(&d, "serial port", "/dev/ttyUSB0").expect("free");
        assert_eq!(
            lock.path.file_name().and_then(|n| n.to_str()),
            Some("markcell-serial-dev_ttyUSB0.lock")
        );
        let _ = std::fs::remove_dir_all(d);
    }
}
