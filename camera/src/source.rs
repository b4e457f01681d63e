//! What a camera source is to the service: something that hands out frames, each with the
//! middle of its exposure on the bus clock and, for offline sources, the camera's pose.

use std::path::PathBuf;
use std::str::FromStr;
use std::time::Duration;

use nalgebra::Isometry3;
use shm_schema::PixelFormat;

use crate::folder::FolderError;
use crate::v4l2::V4l2Error;

/// Where a frame's camera pose comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FramePose {
    /// `T_robot_camera`, known with the frame (a folder's sidecar).
    RobotFromCamera(Isometry3<f64>),
    /// The arm's pose at the exposure (from the controller's state) × the hand-eye transform.
    AtExposure,
}

/// One frame, converted to a layout the bus carries; packed rows (stride = width × bpp).
#[derive(Debug, Clone)]
pub struct Frame {
    pub width_px: u32,
    pub height_px: u32,
    pub format: PixelFormat,
    pub pixels: Vec<u8>,
    /// Middle of the exposure, bus clock (`CLOCK_MONOTONIC`), ns.
    pub exposure_mid_ns: u64,
    pub exposure_s: f64,
    pub pose: FramePose,
    /// Where it came from, for logs: a file name, a device and buffer sequence number.
    pub origin: String,
}

impl Default for Frame {
    fn default() -> Self {
        Self {
            width_px: 0,
            height_px: 0,
            format: PixelFormat::Rgb8,
            pixels: Vec::new(),
            exposure_mid_ns: 0,
            exposure_s: 0.0,
            pose: FramePose::AtExposure,
            origin: String::new(),
        }
    }
}

impl Frame {
    /// Bytes per row.
    pub fn stride_bytes(&self) -> u32 {
        self.width_px * self.format.bytes_per_pixel()
    }
}

/// Why one frame was dropped (the source goes on); counted per kind by the service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RefusalKind {
    /// The device's buffer: flagged as an error, shorter than the frame, bad index.
    Buffer,
    /// The image did not decode (or decoded to another size).
    Decode,
    /// The arm's pose at the exposure is not known.
    Pose,
}

/// One dropped frame and why, in words that name the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub kind: RefusalKind,
    pub message: String,
}

/// The answer of [`FrameSource::next_frame`].
#[derive(Debug, Clone, PartialEq)]
pub enum Poll {
    /// The frame was written.
    Frame,
    /// Nothing within the time given.
    NotYet,
    /// A frame came but was dropped.
    Refused(Refusal),
    /// The source has no more frames (a folder served to its end).
    Exhausted,
}

/// A failure of the source itself (the service stops).
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error(transparent)]
    Folder(#[from] FolderError),
    #[error(transparent)]
    V4l2(#[from] V4l2Error),
}

/// A camera.
pub trait FrameSource {
    /// What it is, for logs and the ready line (`v4l2:/dev/video0 640x480 YUYV`).
    fn describe(&self) -> String;

    /// The size of every frame, px (the camera file's).
    fn size(&self) -> (u32, u32);

    /// Whether its frames are [`FramePose::AtExposure`] (and need the hand-eye transform).
    fn needs_arm_pose(&self) -> bool;

    /// Writes the next frame whose exposure began at or after `not_before_ns` into `frame`,
    /// waiting at most `timeout`; frames exposed before are dropped unseen (they may show
    /// the arm still moving to the view).
    fn next_frame(
        &mut self,
        not_before_ns: u64,
        timeout: Duration,
        frame: &mut Frame,
    ) -> Result<Poll, SourceError>;

    /// Between captures: keep the source ready (a streaming device's queue drained, so the
    /// next capture gets new frames), waiting at most `timeout`.
    fn idle(&mut self, timeout: Duration) -> Result<(), SourceError>;
}

/// A source as written on the command line or in the cell file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SourceSpec {
    /// `v4l2:/dev/video0`
    V4l2(PathBuf),
    /// `folder:DIR`
    Folder(PathBuf),
}

impl FromStr for SourceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.split_once(':') {
            Some(("v4l2", dev)) if !dev.is_empty() => Ok(Self::V4l2(dev.into())),
            Some(("folder", dir)) if !dir.is_empty() => Ok(Self::Folder(dir.into())),
            _ => Err(format!(
                "camera source {s:?}: expected v4l2:/dev/videoN or folder:DIR"
            )),
        }
    }
}

impl std::fmt::Display for SourceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::V4l2(p) => write!(f, "v4l2:{}", p.display()),
            Self::Folder(p) => write!(f, "folder:{}", p.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse_from_their_text_and_back() {
        for text in ["v4l2:/dev/video0", "folder:runs/a b", "folder:/abs"] {
            let spec: SourceSpec = text.parse().unwrap();
            assert_eq!(spec.to_string(), text);
        }
        assert_eq!(
            "v4l2:/dev/video2".parse::<SourceSpec>(),
            Ok(SourceSpec::V4l2("/dev/video2".into()))
        );
        for bad in [
            "",
            "v4l2:",
            "folder:",
            "virtual",
            "usb:/dev/video0",
            "/dev/video0",
        ] {
            let e = bad.parse::<SourceSpec>().unwrap_err();
            assert!(e.contains("v4l2:/dev/videoN"), "{e}");
        }
    }
}
