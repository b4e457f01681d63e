//! The camera process on the bus: it answers each `CaptureRequest` on `camera/captures` with
//! `frames` frames on `camera/frames` (`[u8]` pixels + `CameraFrameHeader`), exactly as the
//! virtual cell's camera does, from any [`FrameSource`].
//!
//! Each frame's header carries the middle of its exposure (`stamp.tov_ns`, bus clock), the
//! camera's pose then (`robot_from_camera`: the sidecar's, or the arm's pose at the exposure
//! from `ControllerState` × the hand-eye transform), the capture id, its index in the
//! capture and the capture's size, zoom 1.0 (a real camera here has no zoom: a request for
//! another zoom gets frames at 1.0, and the header says so). A frame whose pose is unknown is
//! refused, counted and logged, and the next frame is tried; a capture that cannot be filled
//! within its timeout ends short (perception closes it when the next one starts).
//!
//! Requests are served in order; one that arrives during a capture waits for it.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use nalgebra::Isometry3;
use perception::reliability::fuser::to_shm_pose;
use shm_schema::{
    BusError, CameraFrameHeader, CaptureRequest, CellBus, ControllerState, Stamp, catalogue,
};

use crate::pose::{PoseAt, PoseRing};
use crate::source::{Frame, FramePose, FrameSource, Poll, RefusalKind, SourceError};

/// Requests kept waiting behind the one being served; more are dropped (logged).
const MAX_QUEUED: usize = 64;
/// Longest one wait for a frame inside a capture (the bus is read between waits).
const FRAME_SLICE: Duration = Duration::from_millis(5);
/// Longest wait between captures.
const IDLE_SLICE: Duration = Duration::from_millis(2);

/// How the service runs.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// The cell instance (service-name prefix), as the other processes use.
    pub instance: String,
    /// `T_flange_camera`, the hand-eye transform; needed by sources whose frames take the
    /// arm's pose.
    pub flange_from_camera: Option<Isometry3<f64>>,
    /// The arm's pose is taken only from feedback this close to the exposure.
    pub max_pose_age: Duration,
    /// A capture not filled within this ends short.
    pub capture_timeout: Duration,
}

impl ServiceConfig {
    pub fn new(instance: &str) -> Self {
        Self {
            instance: instance.to_owned(),
            flange_from_camera: None,
            max_pose_age: Duration::from_millis(20),
            capture_timeout: Duration::from_secs(3),
        }
    }
}

/// What went wrong running the service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Source(#[from] SourceError),
    #[error("camera: {0}")]
    Config(String),
    #[error("camera: {what} on {service}: {detail}")]
    Port {
        what: &'static str,
        service: String,
        detail: String,
    },
}

/// What the service has done, for logs and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraStats {
    pub captures: u64,
    pub frames_sent: u64,
    /// Captures that ended with fewer frames than asked (timeout or exhausted source).
    pub captures_short: u64,
    pub refused_buffer: u64,
    pub refused_decode: u64,
    pub refused_pose: u64,
    /// Requests dropped because too many were waiting.
    pub requests_dropped: u64,
}

/// The capture being served.
#[derive(Debug, Clone, Copy)]
struct Active {
    capture_id: u64,
    frames: u32,
    sent: u32,
    /// Frames must be exposed after the request arrived.
    not_before_ns: u64,
    deadline: Instant,
    /// Frames refused in this capture (the first is logged as a warning, the rest at debug).
    refused: u32,
}

/// A request and when it arrived.
#[derive(Debug, Clone, Copy)]
struct Queued {
    request: CaptureRequest,
    received_ns: u64,
}

/// The camera process's state.
pub struct CameraService<S: FrameSource> {
    source: S,
    config: ServiceConfig,
    frames: Publisher<ipc::Service, [u8], CameraFrameHeader>,
    captures: Subscriber<ipc::Service, CaptureRequest, ()>,
    states: Option<Subscriber<ipc::Service, ControllerState, ()>>,
    ring: PoseRing,
    queue: VecDeque<Queued>,
    active: Option<Active>,
    frame: Frame,
    /// `frame` holds a frame waiting for the arm's pose at its exposure.
    awaiting_pose: bool,
    max_bytes: usize,
    seq: u64,
    stats: CameraStats,
    /// Last: the ports above go first.
    bus: CellBus,
}

impl<S: FrameSource> std::fmt::Debug for CameraService<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraService")
            .field("source", &self.source.describe())
            .field("instance", &self.bus.instance())
            .field("stats", &self.stats)
            .finish()
    }
}

impl<S: FrameSource> CameraService<S> {
    /// Opens the bus ports for `source`.
    pub fn open(source: S, config: ServiceConfig) -> Result<Self, ServiceError> {
        if source.needs_arm_pose() && config.flange_from_camera.is_none() {
            return Err(ServiceError::Config(format!(
                "{} takes the arm's pose at each exposure and needs the hand-eye transform: give \
                 --flange-from-camera-mm and --flange-from-camera-rpy-deg",
                source.describe()
            )));
        }
        let bus = CellBus::open(&config.instance, "camera")?;
        let (w, h) = source.size();
        let max_bytes = w as usize * h as usize * 3;
        let frames = bus.frame_publisher(max_bytes)?;
        let captures = bus.subscriber(&catalogue::CAPTURE_REQUESTS)?;
        let states = if source.needs_arm_pose() {
            Some(bus.subscriber(&catalogue::CONTROLLER_STATE)?)
        } else {
            None
        };
        let bound_ns = u64::try_from(config.max_pose_age.as_nanos()).unwrap_or(u64::MAX);
        Ok(Self {
            source,
            ring: PoseRing::new(bound_ns),
            config,
            frames,
            captures,
            states,
            queue: VecDeque::new(),
            active: None,
            frame: Frame::default(),
            awaiting_pose: false,
            max_bytes,
            seq: 0,
            stats: CameraStats::default(),
            bus,
        })
    }

    pub fn stats(&self) -> CameraStats {
        self.stats
    }

    pub fn source(&self) -> &S {
        &self.source
    }

    /// Whether nothing is being served or waiting.
    pub fn is_idle(&self) -> bool {
        self.active.is_none() && self.queue.is_empty()
    }

    fn port_error<E: std::fmt::Debug>(&self, what: &'static str) -> impl FnOnce(E) -> ServiceError {
        let service = self.bus.service_name(catalogue::CAMERA_FRAMES.name, None);
        move |e| ServiceError::Port {
            what,
            service,
            detail: format!("{e:?}"),
        }
    }

    /// Reads the bus, serves the capture under way (waiting at most a few milliseconds for
    /// the source), or keeps the source fresh between captures.
    pub fn step(&mut self) -> Result<(), ServiceError> {
        self.read_bus()?;
        if self.active.is_none() {
            self.start_next();
        }
        let Some(active) = self.active else {
            self.source.idle(IDLE_SLICE)?;
            return Ok(());
        };
        if Instant::now() >= active.deadline {
            self.end_short(&active, "its timeout passed");
            return Ok(());
        }
        if !self.awaiting_pose {
            match self
                .source
                .next_frame(active.not_before_ns, FRAME_SLICE, &mut self.frame)?
            {
                Poll::Frame => self.awaiting_pose = true,
                Poll::NotYet => return Ok(()),
                Poll::Refused(r) => {
                    self.refused(r.kind, &format!("frame refused: {}", r.message));
                    return Ok(());
                }
                Poll::Exhausted => {
                    self.end_short(&active, "the source has no more frames");
                    return Ok(());
                }
            }
        }
        let robot_from_camera = match self.frame.pose {
            FramePose::RobotFromCamera(p) => p,
            FramePose::AtExposure => {
                let t = self.frame.exposure_mid_ns;
                match self.ring.at(t, shm_schema::time::monotonic_ns()) {
                    PoseAt::Pose(robot_from_flange) => {
                        // `open` refused a source that needs it without it.
                        let hand_eye = self.config.flange_from_camera.unwrap_or_default();
                        robot_from_flange * hand_eye
                    }
                    PoseAt::NotYet => {
                        std::thread::sleep(Duration::from_millis(1));
                        return Ok(());
                    }
                    PoseAt::Unknown(why) => {
                        self.awaiting_pose = false;
                        let what = format!(
                            "{} refused: the arm's pose at its exposure is unknown: {why}",
                            self.frame.origin
                        );
                        self.refused(RefusalKind::Pose, &what);
                        return Ok(());
                    }
                }
            }
        };
        self.awaiting_pose = false;
        self.publish(&active, &robot_from_camera)
    }

    /// Runs until `stop` is set.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<(), ServiceError> {
        while !stop.load(Ordering::Relaxed) {
            self.step()?;
        }
        Ok(())
    }

    /// Counts and logs a refused frame of the capture under way.
    fn refused(&mut self, kind: RefusalKind, what: &str) {
        self.count(kind);
        let Some(active) = self.active.as_mut() else {
            return;
        };
        active.refused += 1;
        if active.refused == 1 {
            tracing::warn!("capture {}: {what}", active.capture_id);
        } else {
            tracing::debug!("capture {}: {what}", active.capture_id);
        }
    }

    fn count(&mut self, kind: RefusalKind) {
        match kind {
            RefusalKind::Buffer => self.stats.refused_buffer += 1,
            RefusalKind::Decode => self.stats.refused_decode += 1,
            RefusalKind::Pose => self.stats.refused_pose += 1,
        }
    }

    fn read_bus(&mut self) -> Result<(), ServiceError> {
        if let Some(states) = &self.states {
            loop {
                match states.receive() {
                    Ok(Some(s)) => {
                        self.ring.push_state(&s);
                    }
                    Ok(None) => break,
                    Err(e) => {
                        return Err(ServiceError::Port {
                            what: "receive",
                            service: self
                                .bus
                                .service_name(catalogue::CONTROLLER_STATE.name, None),
                            detail: format!("{e:?}"),
                        });
                    }
                }
            }
        }
        loop {
            let request = match self.captures.receive() {
                Ok(Some(r)) => *r,
                Ok(None) => break,
                Err(e) => {
                    return Err(ServiceError::Port {
                        what: "receive",
                        service: self
                            .bus
                            .service_name(catalogue::CAPTURE_REQUESTS.name, None),
                        detail: format!("{e:?}"),
                    });
                }
            };
            if self.queue.len() >= MAX_QUEUED {
                self.stats.requests_dropped += 1;
                if let Some(old) = self.queue.pop_front() {
                    tracing::warn!(
                        "capture {} dropped unserved: more than {MAX_QUEUED} requests waiting",
                        old.request.capture_id
                    );
                }
            }
            self.queue.push_back(Queued {
                request,
                received_ns: shm_schema::time::monotonic_ns(),
            });
        }
        Ok(())
    }

    fn start_next(&mut self) {
        let Some(q) = self.queue.pop_front() else {
            return;
        };
        let r = q.request;
        self.stats.captures += 1;
        let frames = r.frames.clamp(1, CaptureRequest::MAX_FRAMES);
        if r.zoom != 1.0 {
            tracing::debug!(
                "capture {}: zoom {} asked, this camera has none: frames at zoom 1.0",
                r.capture_id,
                r.zoom
            );
        }
        self.awaiting_pose = false;
        self.active = Some(Active {
            capture_id: r.capture_id,
            frames,
            sent: 0,
            not_before_ns: q.received_ns,
            deadline: Instant::now() + self.config.capture_timeout,
            refused: 0,
        });
    }

    fn end_short(&mut self, active: &Active, why: &str) {
        self.stats.captures_short += 1;
        self.active = None;
        self.awaiting_pose = false;
        tracing::warn!(
            "capture {} ended with {} of {} frames ({} refused): {why}",
            active.capture_id,
            active.sent,
            active.frames,
            active.refused
        );
    }

    fn publish(
        &mut self,
        active: &Active,
        robot_from_camera: &Isometry3<f64>,
    ) -> Result<(), ServiceError> {
        let f = &self.frame;
        let want = f.stride_bytes() as usize * f.height_px as usize;
        if f.pixels.len() != want
            || want > self.max_bytes
            || (f.width_px, f.height_px) != self.source.size()
        {
            // A source's bug, not the camera's: refuse the frame rather than send a lie.
            tracing::error!(
                "capture {}: {} has {} bytes for {}x{} px {:?} (want {want}): refused",
                active.capture_id,
                f.origin,
                f.pixels.len(),
                f.width_px,
                f.height_px,
                f.format
            );
            self.count(RefusalKind::Buffer);
            return Ok(());
        }
        self.seq += 1;
        let header = CameraFrameHeader {
            stamp: Stamp {
                tov_ns: f.exposure_mid_ns,
                seq: self.seq,
            },
            exposure_s: f.exposure_s,
            width_px: f.width_px,
            height_px: f.height_px,
            stride_bytes: f.stride_bytes(),
            pixel_format: f.format as u32,
            intrinsics_id: 0,
            zoom: 1.0,
            robot_from_camera: to_shm_pose(robot_from_camera),
            capture_id: active.capture_id,
            frame_index: active.sent,
            frames_in_capture: active.frames,
        };
        let mut sample = self
            .frames
            .loan_slice_uninit(want)
            .map_err(self.port_error("loan"))?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(&self.frame.pixels);
        sample.send().map_err(self.port_error("send"))?;
        self.stats.frames_sent += 1;
        let mut active = *active;
        active.sent += 1;
        self.active = (active.sent < active.frames).then_some(active);
        tracing::debug!(
            "capture {}: frame {}/{} sent ({})",
            active.capture_id,
            active.sent,
            active.frames,
            self.frame.origin
        );
        Ok(())
    }
}
