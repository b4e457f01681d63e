//! Helpers of the camera's bus tests: a private cell instance, the supervisor's and the
//! controller's side of the bus, bounded waits.

#![allow(dead_code)] // each test binary uses its own part

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shm_schema::{CameraFrameHeader, CaptureRequest, CellBus, Stamp, catalogue};

/// The longest any wait of a test may take (the machine may be loaded).
pub const DEADLINE: Duration = Duration::from_secs(30);

/// A cell instance unique to this process and `tag`.
pub fn instance(tag: &str) -> String {
    format!("camtest{}{tag}", std::process::id())
}

/// A folder of its own under the temp dir, removed at the end.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("camera-test-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// One received frame.
#[derive(Debug, Clone)]
pub struct Received {
    pub header: CameraFrameHeader,
    pub pixels: Vec<u8>,
}

/// The supervisor's and perception's side: capture requests out, frames in.
pub struct Supervisor {
    pub requests: Publisher<ipc::Service, CaptureRequest, ()>,
    pub frames: Subscriber<ipc::Service, [u8], CameraFrameHeader>,
    seq: u64,
    pub bus: CellBus,
}

impl Supervisor {
    pub fn open(instance: &str) -> Self {
        let bus = CellBus::open(instance, "test-supervisor").unwrap();
        Self {
            requests: bus.publisher(&catalogue::CAPTURE_REQUESTS).unwrap(),
            frames: bus.frame_subscriber().unwrap(),
            seq: 0,
            bus,
        }
    }

    /// Asks for `frames` frames; returns when the request was sent (bus clock).
    pub fn capture(&mut self, capture_id: u64, frames: u32, zoom: f64) -> u64 {
        self.seq += 1;
        let now = shm_schema::time::monotonic_ns();
        self.requests
            .send_copy(CaptureRequest {
                stamp: Stamp {
                    tov_ns: now,
                    seq: self.seq,
                },
                capture_id,
                frames,
                reserved: 0,
                zoom,
            })
            .unwrap();
        now
    }

    /// The next frame, or `None` once `wait` has passed.
    pub fn next_frame(&self, wait: Duration) -> Option<Received> {
        let end = Instant::now() + wait;
        loop {
            if let Some(s) = self.frames.receive().unwrap() {
                return Some(Received {
                    header: *s.user_header(),
                    pixels: s.payload().to_vec(),
                });
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// `n` frames, failing the test with what came when they do not.
    pub fn frames(&self, n: usize) -> Vec<Received> {
        let mut got = Vec::new();
        while got.len() < n {
            match self.next_frame(DEADLINE) {
                Some(f) => got.push(f),
                None => panic!(
                    "{} of {n} frames arrived within {DEADLINE:?}: {got:?}",
                    got.len()
                ),
            }
        }
        got
    }
}
