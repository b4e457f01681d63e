//! Starting and watching the cell's other processes: `cell-controller`, `cell-perception`,
//! the camera source, `cell sim`. Each is a child of the supervisor, killed when its handle
//! drops; the binaries are looked up next to the running `cell` executable. A child's last
//! lines on stderr are kept, so that a process that fails says why in the supervisor's
//! error, not only on a terminal nobody watches.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;

/// A binary of the cell next to the running executable.
pub fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("where is this executable")?;
    let dir = exe.parent().context("executable has no directory")?;
    // Test binaries live in target/<profile>/deps; the cell's binaries one level up.
    for d in [dir.to_path_buf(), dir.join("..")] {
        let p = d.join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    // Started through `cargo run --bin cell`: cargo built only `cell`; build the others
    // (same profile) once, so the README's first command works from a fresh clone.
    if let Some(cargo) = std::env::var_os("CARGO") {
        let release = dir.ends_with("release");
        eprintln!("building the cell's other processes (cargo build --bins) ...");
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "--bins", "--quiet"])
            .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().context("cargo build --bins")?;
        anyhow::ensure!(status.success(), "cargo build --bins failed ({status})");
        let p = dir.join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    anyhow::bail!(
        "cannot find the `{name}` binary next to {} (build the workspace's binaries: `cargo build --release --bins`)",
        exe.display()
    )
}

/// Lines of a child's stderr kept for its error message.
const KEPT_STDERR_LINES: usize = 6;

/// One child process.
#[derive(Debug)]
pub struct Managed {
    pub name: &'static str,
    child: Child,
    /// Its last lines on stderr.
    last_stderr: Arc<Mutex<VecDeque<String>>>,
}

impl Managed {
    /// Starts `binary args…`, stderr passed through when `verbose`, its last lines kept.
    pub fn spawn(
        name: &'static str,
        binary: &std::path::Path,
        args: &[String],
        verbose: bool,
    ) -> anyhow::Result<Self> {
        let mut command = Command::new(binary);
        let supervisor = std::process::id();
        // SAFETY: the closure runs in the child between fork and exec and makes only
        // async-signal-safe calls (prctl, getppid, setpgid), allocating nothing.
        unsafe {
            command.pre_exec(move || {
                // The child gets SIGTERM when the supervisor dies, however it dies (each
                // process stops cleanly on it: the arm stopped, no shared memory left
                // behind); killed with SIGKILL or SIGTERM the supervisor cannot stop them.
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // It died before the prctl took effect.
                if libc::getppid() as u32 != supervisor {
                    return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
                }
                // A process group of its own: a Ctrl-C in the terminal reaches the
                // supervisor alone, which stops the arm first and then its children.
                if libc::setpgid(0, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let mut child = command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {}", binary.display()))?;
        let last_stderr = Arc::new(Mutex::new(VecDeque::new()));
        if let Some(err) = child.stderr.take() {
            let kept = Arc::clone(&last_stderr);
            std::thread::spawn(move || {
                // What follows a backtrace's heading is frames, not what went wrong.
                let mut in_backtrace = false;
                for line in BufReader::new(err).lines().map_while(Result::ok) {
                    if verbose {
                        eprintln!("{line}");
                    }
                    in_backtrace |= line
                        .trim_start()
                        .to_ascii_lowercase()
                        .starts_with("stack backtrace");
                    if in_backtrace {
                        continue;
                    }
                    if let Ok(mut k) = kept.lock() {
                        if k.len() == KEPT_STDERR_LINES {
                            k.pop_front();
                        }
                        k.push_back(line);
                    }
                }
            });
        }
        Ok(Self {
            name,
            child,
            last_stderr,
        })
    }

    /// Why it said it stopped: its last lines on stderr, if any (after a short wait for
    /// the reader thread to take what it wrote before exiting).
    fn said(&self) -> String {
        std::thread::sleep(Duration::from_millis(20));
        let lines: Vec<String> = self
            .last_stderr
            .lock()
            .map(|k| k.iter().cloned().collect())
            .unwrap_or_default();
        if lines.is_empty() {
            String::new()
        } else {
            format!(": {}", lines.join(" / "))
        }
    }

    /// Reads stdout until a line starts with `prefix`; returns the rest of that line.
    pub fn wait_for_line(&mut self, prefix: &str, timeout: Duration) -> anyhow::Result<String> {
        let out = self
            .child
            .stdout
            .take()
            .with_context(|| format!("{}: no stdout", self.name))?;
        let (tx, rx) = std::sync::mpsc::channel();
        let prefix_owned = prefix.to_owned();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if let Some(rest) = line.strip_prefix(&prefix_owned) {
                    let _ = tx.send(rest.to_owned());
                }
            }
        });
        let end = Instant::now() + timeout;
        loop {
            if let Ok(line) = rx.recv_timeout(Duration::from_millis(20)) {
                return Ok(line);
            }
            if let Some(status) = self.child.try_wait()? {
                anyhow::bail!(
                    "{} exited ({status}) before it was ready{}",
                    self.name,
                    self.said()
                );
            }
            if Instant::now() >= end {
                anyhow::bail!("{} did not get ready within {timeout:?}", self.name);
            }
        }
    }

    /// `Some(description)` once the process has exited.
    pub fn exited(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(status)) => Some(format!("{} exited ({status}){}", self.name, self.said())),
            Ok(None) => None,
            Err(e) => Some(format!("{}: {e}", self.name)),
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGTERM, then SIGKILL after `grace`.
    pub fn stop(&mut self, grace: Duration) {
        if self.exited().is_some() {
            return;
        }
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let end = Instant::now() + grace;
        while Instant::now() < end {
            if self.exited().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGKILL now (fault injection).
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Managed {
    fn drop(&mut self) {
        self.stop(Duration::from_millis(500));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The death signal is tied to the thread that forked; one that exits stands in for a
    /// supervisor killed before it could stop its children.
    #[test]
    fn a_child_that_fails_says_why_in_the_error() {
        let mut m = Managed::spawn(
            "sh",
            std::path::Path::new("/bin/sh"),
            &[
                "-c".into(),
                "echo 'camera.source: /dev/video7 is not a camera' >&2; exit 3".into(),
            ],
            false,
        )
        .expect("spawn sh");
        let e = m
            .wait_for_line("ready=", Duration::from_secs(10))
            .expect_err("it exits");
        let e = format!("{e:#}");
        assert!(e.contains("exited"), "{e}");
        assert!(e.contains("/dev/video7 is not a camera"), "{e}");
    }

    #[test]
    fn a_child_gets_sigterm_when_whoever_started_it_dies() {
        let pid = std::thread::spawn(|| {
            let m = Managed::spawn(
                "sleep",
                std::path::Path::new("/bin/sleep"),
                &["30".to_owned()],
                false,
            )
            .expect("spawn sleep");
            let pid = m.child.id() as libc::pid_t;
            // Not stopped by Drop: only the death signal can end it.
            std::mem::forget(m);
            pid
        })
        .join()
        .unwrap();
        let mut status = 0;
        let mut reaped = 0;
        for _ in 0..500 {
            // SAFETY: waitpid on our own child with a valid status pointer.
            reaped = unsafe { libc::waitpid(pid, &mut status, libc::WNOHANG) };
            if reaped != 0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(
            reaped, pid,
            "the child still runs 5 s after its starter died"
        );
        assert!(libc::WIFSIGNALED(status) && libc::WTERMSIG(status) == libc::SIGTERM);
    }
}
