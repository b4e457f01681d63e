//! The hand camera's renderer, on its own thread so a frame that takes milliseconds to draw
//! never starves the arm, sensor and gripper emulators of the cell's main loop.
//!
//! The main loop builds the scene of each frame from the world (cheap) and hands it over;
//! this thread renders it and publishes it on the `camera/frames` slice service. It has its
//! own iceoryx2 node (ports stay on the thread that made them).

use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::thread::JoinHandle;

use shm_schema::{CameraFrameHeader, CellBus, PixelFormat};

use crate::camera::{Scene, VirtualCamera};

/// One frame to draw and send.
#[derive(Debug)]
pub struct FrameJob {
    pub scene: Scene,
    /// Everything but the size fields, which the worker fills in.
    pub header: CameraFrameHeader,
}

/// Most frames waiting to be drawn (a capture is at most 16).
const QUEUE: usize = 32;
/// Most zoom settings whose camera (ray table) is kept.
const MAX_CAMERAS: usize = 4;
/// The zoom whose camera is built ahead, when the thread is first idle (the supervisor's
/// look at a mark seen but not read).
const PREPARED_ZOOM: f64 = 2.0;
/// No job for this long counts as idle.
const IDLE: std::time::Duration = std::time::Duration::from_millis(30);

/// Handle of the renderer thread; dropping it stops the thread.
#[derive(Debug)]
pub struct CameraWorker {
    jobs: Option<SyncSender<FrameJob>>,
    thread: Option<JoinHandle<anyhow::Result<u64>>>,
}

impl CameraWorker {
    /// Starts the thread; it opens its node on `instance` before this returns.
    pub fn start(instance: &str, camera: perception::Camera) -> anyhow::Result<Self> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<FrameJob>(QUEUE);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<anyhow::Result<()>>();
        let instance = instance.to_owned();
        let thread = std::thread::Builder::new()
            .name("camera".into())
            .spawn(move || run(&instance, camera, rx, ready_tx))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                jobs: Some(tx),
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(e),
            Err(_) => match thread.join() {
                Ok(Err(e)) => Err(e),
                _ => anyhow::bail!("the camera thread ended before it was ready"),
            },
        }
    }

    /// Queues a frame; refuses (returns false) when the queue is full.
    pub fn submit(&self, job: FrameJob) -> bool {
        let Some(jobs) = self.jobs.as_ref() else {
            return false;
        };
        // The job comes back in the error; a full queue drops it.
        jobs.try_send(job).is_ok()
    }
}

impl Drop for CameraWorker {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            match t.join() {
                Ok(Ok(frames)) => tracing::debug!("camera thread sent {frames} frames"),
                Ok(Err(e)) => tracing::warn!("camera thread failed: {e:#}"),
                Err(_) => tracing::warn!("camera thread panicked"),
            }
        }
    }
}

fn run(
    instance: &str,
    camera: perception::Camera,
    jobs: Receiver<FrameJob>,
    ready: std::sync::mpsc::Sender<anyhow::Result<()>>,
) -> anyhow::Result<u64> {
    let (w, h) = (camera.width_px, camera.height_px);
    let bytes = w as usize * h as usize * 3;
    let opened = CellBus::open(instance, "sim-camera").and_then(|bus| {
        let publisher = bus.frame_publisher(bytes)?;
        Ok((bus, publisher))
    });
    let (_bus, publisher) = match opened {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return Ok(0);
        }
    };
    let base = VirtualCamera::new(camera);
    let mut cameras: Vec<(u64, VirtualCamera)> = vec![(1f64.to_bits(), base.clone())];
    let mut sent = 0u64;
    let mut times: Vec<std::time::Duration> = Vec::new();
    loop {
        let job = match jobs.recv_timeout(IDLE) {
            Ok(job) => job,
            Err(RecvTimeoutError::Timeout) => {
                // Idle (the arm is moving): build the ray table of the zoom the supervisor
                // asks for on unread marks now, not in the middle of that capture.
                let key = PREPARED_ZOOM.to_bits();
                if cameras.len() < MAX_CAMERAS && !cameras.iter().any(|(k, _)| *k == key) {
                    cameras.push((key, base.zoomed(PREPARED_ZOOM)));
                }
                continue;
            }
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let zoom = job.header.zoom;
        let key = zoom.to_bits();
        let index = match cameras.iter().position(|(k, _)| *k == key) {
            Some(i) => i,
            None => {
                if cameras.len() >= MAX_CAMERAS {
                    cameras.remove(1);
                }
                cameras.push((key, base.zoomed(zoom)));
                cameras.len() - 1
            }
        };
        let t = std::time::Instant::now();
        let frame = cameras[index].1.render(&job.scene);
        let took = t.elapsed();
        times.push(took);
        tracing::debug!("frame rendered in {took:?} (zoom {zoom})");
        let sample = publisher.loan_slice_uninit(bytes)?;
        let mut sample = sample;
        *sample.user_header_mut() = CameraFrameHeader {
            width_px: w,
            height_px: h,
            stride_bytes: w * 3,
            pixel_format: PixelFormat::Rgb8 as u32,
            ..job.header
        };
        let raw = frame.image.as_raw();
        let sample = if raw.len() == bytes {
            sample.write_from_slice(raw)
        } else {
            sample.write_from_fn(|i| raw.get(i).copied().unwrap_or(0))
        };
        sample.send()?;
        sent += 1;
    }
    if !times.is_empty() {
        times.sort();
        let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
        tracing::info!(
            "camera: {} frames rendered, median {:?}, p90 {:?}, total {:?}",
            times.len(),
            at(0.5),
            at(0.9),
            times.iter().sum::<std::time::Duration>()
        );
    }
    Ok(sent)
}
