//! camera: the cell's camera as a process of its own (`cell-camera`), for a real cell or an
//! offline run.
//!
//! It answers the supervisor's `CaptureRequest`s on `camera/captures` with frames on the
//! `camera/frames` slice service, exactly as the virtual cell's camera does
//! (`sim::cell::camera_worker`), so perception and the supervisor cannot tell them apart.
//!
//! * [`source`]: what a camera is to the service ([`source::FrameSource`]), and the source
//!   spec `v4l2:/dev/videoN` | `folder:DIR`.
//! * [`v4l2`]: a V4L2 device (YUYV, MJPEG, GREY), its size checked against the camera file,
//!   its buffers' `CLOCK_MONOTONIC` stamps mapped onto the middle of the exposure.
//! * [`folder`]: a folder of images with a `poses.toml` sidecar, for offline runs and tests.
//! * [`convert`], [`mjpeg`]: pixels to the bus's layouts, every buffer checked.
//! * [`pose`]: the arm's pose at an exposure, from the controller's state.
//! * [`service`]: the bus side: requests in, frames with their headers out.
//!
//! Dependencies: shm-schema (the bus), perception (the camera model), image (JPEG and PNG),
//! nalgebra, v4l (its generated V4L2 bindings); never sim, supervisor or controller.

#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)
)]

pub mod convert;
pub mod folder;
pub mod mjpeg;
pub mod pose;
pub mod service;
pub mod source;
pub mod v4l2;

pub use folder::FolderSource;
pub use service::{CameraService, CameraStats, ServiceConfig, ServiceError};
pub use source::{Frame, FramePose, FrameSource, Poll, SourceSpec};
pub use v4l2::{V4l2Options, V4l2Source};
