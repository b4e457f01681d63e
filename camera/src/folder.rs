//! A folder of images with their poses, served as a camera: offline runs and tests.
//!
//! The folder holds PNG or JPEG images and one sidecar, `poses.toml`, listing the frames in
//! the order they are served, each with where the camera was:
//!
//! ```toml
//! # poses.toml
//! [[frame]]
//! image = "view-000.png"          # a path relative to the folder (no `..`)
//! robot_from_camera = { translation_mm = [350, 0, 450], rpy_deg = [180, 0, 0] }
//!
//! [[frame]]
//! image = "view-001.jpg"
//! # or the arm's pose: combined with the hand-eye transform given to the source
//! robot_from_flange = { translation_mm = [350, 0, 450], rpy_deg = [180, 0, 0] }
//! ```
//!
//! Units mm and degrees, `R = Rz(yaw) Ry(pitch) Rx(roll)` (the cell file's convention);
//! `rpy_deg` defaults to zero. Each capture request takes the next frames; at the end the
//! source is exhausted (or starts over with `repeat`).
//!
//! Checked at open: the sidecar (size, fields, poses), every image's existence, size on
//! disk and pixel size against the camera file (read from its header). An image that still
//! fails to decode when served is refused naming the file, and the next one is served.

use std::io::{Cursor, Read};
use std::path::{Component, Path, PathBuf};
use std::time::Duration;

use image::{DynamicImage, ImageReader};
use nalgebra::Isometry3;
use serde::Deserialize;
use shm_schema::PixelFormat;

use crate::pose::pose_from_mm_deg;
use crate::source::{Frame, FramePose, FrameSource, Poll, Refusal, RefusalKind, SourceError};

/// The sidecar's name in the folder.
pub const SIDECAR: &str = "poses.toml";
/// Largest sidecar read, bytes.
pub const MAX_SIDECAR_BYTES: u64 = 4 << 20;
/// Most frames one folder lists.
pub const MAX_FRAMES: usize = 100_000;
/// Largest image file read, bytes.
pub const MAX_IMAGE_BYTES: u64 = 64 << 20;

/// Why a folder was refused.
#[derive(Debug, thiserror::Error)]
pub enum FolderError {
    #[error("folder source {path}: cannot read: {reason}")]
    Read { path: String, reason: String },
    #[error("folder source {path}: {message}")]
    Sidecar { path: String, message: String },
    #[error("folder source {sidecar}: frame {index} ({image}): {reason}")]
    Frame {
        sidecar: String,
        index: usize,
        image: String,
        reason: String,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseText {
    translation_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameText {
    image: String,
    robot_from_camera: Option<PoseText>,
    robot_from_flange: Option<PoseText>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SidecarText {
    #[serde(default)]
    frame: Vec<FrameText>,
}

/// One listed frame, resolved.
#[derive(Debug, Clone)]
pub struct FolderFrame {
    pub path: PathBuf,
    pub robot_from_camera: Isometry3<f64>,
}

/// The folder source.
#[derive(Debug)]
pub struct FolderSource {
    dir: PathBuf,
    frames: Vec<FolderFrame>,
    next: usize,
    repeat: bool,
    width_px: u32,
    height_px: u32,
}

/// Reads at most `limit` bytes of a file; more is an error naming it.
fn read_bounded(path: &Path, limit: u64) -> Result<Vec<u8>, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut bytes = Vec::new();
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| e.to_string())?;
    if bytes.len() as u64 > limit {
        return Err(format!("larger than {limit} bytes"));
    }
    Ok(bytes)
}

/// A sidecar image path: relative, inside the folder.
fn inside(dir: &Path, image: &str) -> Result<PathBuf, String> {
    let rel = Path::new(image);
    if image.is_empty()
        || !rel
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err("`image` must be a path relative to the folder, without `..`".into());
    }
    Ok(dir.join(rel))
}

impl FolderSource {
    /// Opens `dir`: reads and checks its `poses.toml` and every image's header against the
    /// camera's size. `flange_from_camera` is needed by frames given as `robot_from_flange`.
    pub fn open(
        dir: &Path,
        camera: &perception::Camera,
        flange_from_camera: Option<&Isometry3<f64>>,
        repeat: bool,
    ) -> Result<Self, FolderError> {
        let sidecar = dir.join(SIDECAR);
        let sc = sidecar.display().to_string();
        let bytes =
            read_bounded(&sidecar, MAX_SIDECAR_BYTES).map_err(|reason| FolderError::Read {
                path: sc.clone(),
                reason,
            })?;
        let text = String::from_utf8(bytes).map_err(|_| FolderError::Sidecar {
            path: sc.clone(),
            message: "not UTF-8 text".into(),
        })?;
        let file: SidecarText = toml::from_str(&text).map_err(|e| FolderError::Sidecar {
            path: sc.clone(),
            message: e.to_string(),
        })?;
        if file.frame.is_empty() || file.frame.len() > MAX_FRAMES {
            return Err(FolderError::Sidecar {
                path: sc,
                message: format!(
                    "lists {} frames: expected 1..={MAX_FRAMES} [[frame]] entries",
                    file.frame.len()
                ),
            });
        }
        let mut frames = Vec::with_capacity(file.frame.len());
        for (index, f) in file.frame.iter().enumerate() {
            let refuse = |reason: String| FolderError::Frame {
                sidecar: sc.clone(),
                index,
                image: f.image.clone(),
                reason,
            };
            let path = inside(dir, &f.image).map_err(refuse)?;
            let robot_from_camera = match (&f.robot_from_camera, &f.robot_from_flange) {
                (Some(p), None) => pose_from_mm_deg(p.translation_mm, p.rpy_deg)
                    .map_err(|e| refuse(format!("robot_from_camera: {e}")))?,
                (None, Some(p)) => {
                    let robot_from_flange = pose_from_mm_deg(p.translation_mm, p.rpy_deg)
                        .map_err(|e| refuse(format!("robot_from_flange: {e}")))?;
                    let Some(flange_from_camera) = flange_from_camera else {
                        return Err(refuse(
                            "robot_from_flange needs the hand-eye transform: give \
                             --flange-from-camera-mm and --flange-from-camera-rpy-deg"
                                .into(),
                        ));
                    };
                    robot_from_flange * flange_from_camera
                }
                _ => {
                    return Err(refuse(
                        "give exactly one of robot_from_camera and robot_from_flange".into(),
                    ));
                }
            };
            let (w, h) = image_size(&path).map_err(&refuse)?;
            if (w, h) != (camera.width_px, camera.height_px) {
                return Err(refuse(format!(
                    "{} is {w}x{h} px, the camera file says {}x{} px",
                    path.display(),
                    camera.width_px,
                    camera.height_px
                )));
            }
            frames.push(FolderFrame {
                path,
                robot_from_camera,
            });
        }
        Ok(Self {
            dir: dir.to_owned(),
            frames,
            next: 0,
            repeat,
            width_px: camera.width_px,
            height_px: camera.height_px,
        })
    }

    /// The frames, in the order they are served.
    pub fn frames(&self) -> &[FolderFrame] {
        &self.frames
    }

    /// Decodes one listed image into `frame`.
    fn load(&self, index: usize, frame: &mut Frame) -> Result<(), String> {
        let entry = self.frames.get(index).ok_or("no such frame")?;
        let img = decode(&entry.path)?;
        if (img.width(), img.height()) != (self.width_px, self.height_px) {
            return Err(format!(
                "decodes to {}x{} px, the camera file says {}x{} px",
                img.width(),
                img.height(),
                self.width_px,
                self.height_px
            ));
        }
        let grey = matches!(
            img.color(),
            image::ColorType::L8
                | image::ColorType::L16
                | image::ColorType::La8
                | image::ColorType::La16
        );
        (frame.format, frame.pixels) = if grey {
            (PixelFormat::Gray8, img.into_luma8().into_raw())
        } else {
            (PixelFormat::Rgb8, img.into_rgb8().into_raw())
        };
        frame.width_px = self.width_px;
        frame.height_px = self.height_px;
        // An image on disk has no exposure: it is "taken" when it is served.
        frame.exposure_mid_ns = shm_schema::time::monotonic_ns();
        frame.exposure_s = 0.0;
        frame.pose = FramePose::RobotFromCamera(entry.robot_from_camera);
        frame.origin = entry.path.display().to_string();
        Ok(())
    }
}

/// An image file, bounded in bytes and pixels.
fn reader(path: &Path) -> Result<ImageReader<Cursor<Vec<u8>>>, String> {
    let bytes =
        read_bounded(path, MAX_IMAGE_BYTES).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut r = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(crate::convert::MAX_SIDE_PX);
    limits.max_image_height = Some(crate::convert::MAX_SIDE_PX);
    limits.max_alloc = Some(crate::convert::MAX_PIXELS * 8);
    r.limits(limits);
    Ok(r)
}

/// The pixel size from an image's header.
fn image_size(path: &Path) -> Result<(u32, u32), String> {
    reader(path)?.into_dimensions().map_err(|e| {
        format!(
            "{} is not a PNG or JPEG image that can be read: {e}",
            path.display()
        )
    })
}

fn decode(path: &Path) -> Result<DynamicImage, String> {
    reader(path)?
        .decode()
        .map_err(|e| format!("{} does not decode: {e}", path.display()))
}

impl FrameSource for FolderSource {
    fn describe(&self) -> String {
        format!(
            "folder:{} {}x{} ({} frames)",
            self.dir.display(),
            self.width_px,
            self.height_px,
            self.frames.len()
        )
    }

    fn size(&self) -> (u32, u32) {
        (self.width_px, self.height_px)
    }

    fn needs_arm_pose(&self) -> bool {
        false
    }

    fn next_frame(
        &mut self,
        _not_before_ns: u64,
        _timeout: Duration,
        frame: &mut Frame,
    ) -> Result<Poll, SourceError> {
        if self.next >= self.frames.len() {
            if !self.repeat {
                return Ok(Poll::Exhausted);
            }
            self.next = 0;
        }
        let index = self.next;
        self.next += 1;
        match self.load(index, frame) {
            Ok(()) => Ok(Poll::Frame),
            Err(message) => Ok(Poll::Refused(Refusal {
                kind: RefusalKind::Decode,
                message: format!("frame {index}: {message}"),
            })),
        }
    }

    fn idle(&mut self, timeout: Duration) -> Result<(), SourceError> {
        std::thread::sleep(timeout);
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A folder of its own under the temp dir, removed at the end.
    pub(crate) struct TempDir(pub PathBuf);

    impl TempDir {
        pub(crate) fn new(tag: &str) -> Self {
            let dir =
                std::env::temp_dir().join(format!("camera-folder-{}-{tag}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }

        pub(crate) fn write(&self, name: &str, bytes: &[u8]) {
            std::fs::write(self.0.join(name), bytes).unwrap();
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    pub(crate) fn png(width: u32, height: u32, shade: u8) -> Vec<u8> {
        let img =
            image::RgbImage::from_fn(width, height, |x, y| image::Rgb([shade, x as u8, y as u8]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    fn camera(w: u32, h: u32) -> perception::Camera {
        perception::Camera::pinhole(w, h, 100.0)
    }

    const TWO_FRAMES: &str = r#"
[[frame]]
image = "a.png"
robot_from_camera = { translation_mm = [100, 0, 500], rpy_deg = [180, 0, 0] }
[[frame]]
image = "sub/b.png"
robot_from_flange = { translation_mm = [200, 0, 500] }
"#;

    fn folder_with_two_frames(tag: &str) -> TempDir {
        let dir = TempDir::new(tag);
        std::fs::create_dir_all(dir.0.join("sub")).unwrap();
        dir.write("a.png", &png(32, 24, 10));
        dir.write("sub/b.png", &png(32, 24, 200));
        dir.write(SIDECAR, TWO_FRAMES.as_bytes());
        dir
    }

    fn error_of(
        dir: &TempDir,
        cam: &perception::Camera,
        hand_eye: Option<&Isometry3<f64>>,
    ) -> String {
        match FolderSource::open(&dir.0, cam, hand_eye, false) {
            Ok(s) => panic!("accepted {s:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn the_sidecar_gives_each_frame_its_camera_pose_in_order() {
        let dir = folder_with_two_frames("order");
        let hand_eye = pose_from_mm_deg([0.0, 0.0, 10.0], [0.0; 3]).unwrap();
        let mut src = FolderSource::open(&dir.0, &camera(32, 24), Some(&hand_eye), false).unwrap();
        let f = src.frames();
        assert!(
            (f[0].robot_from_camera.translation.vector - nalgebra::Vector3::new(0.1, 0.0, 0.5))
                .norm()
                < 1e-12
        );
        // robot_from_flange × flange_from_camera.
        assert!((f[1].robot_from_camera.translation.z - 0.51).abs() < 1e-12);
        let mut frame = Frame::default();
        for shade in [10, 200] {
            assert_eq!(
                src.next_frame(0, Duration::ZERO, &mut frame).unwrap(),
                Poll::Frame
            );
            assert_eq!(
                (frame.width_px, frame.height_px, frame.format),
                (32, 24, PixelFormat::Rgb8)
            );
            assert_eq!(frame.pixels.len(), 32 * 24 * 3);
            assert_eq!(frame.pixels[0], shade);
            assert!(matches!(frame.pose, FramePose::RobotFromCamera(_)));
        }
        assert_eq!(
            src.next_frame(0, Duration::ZERO, &mut frame).unwrap(),
            Poll::Exhausted
        );
        let mut again = FolderSource::open(&dir.0, &camera(32, 24), Some(&hand_eye), true).unwrap();
        for shade in [10, 200, 10] {
            assert_eq!(
                again.next_frame(0, Duration::ZERO, &mut frame).unwrap(),
                Poll::Frame
            );
            assert_eq!(frame.pixels[0], shade);
        }
    }

    #[test]
    fn grey_images_are_served_as_gray8() {
        let dir = TempDir::new("grey");
        let grey = image::GrayImage::from_fn(16, 16, |x, _| image::Luma([x as u8 * 10]));
        grey.save(dir.0.join("g.png")).unwrap();
        dir.write(
            SIDECAR,
            b"[[frame]]\nimage = \"g.png\"\nrobot_from_camera = { translation_mm = [0, 0, 0] }\n",
        );
        let mut src = FolderSource::open(&dir.0, &camera(16, 16), None, false).unwrap();
        let mut frame = Frame::default();
        assert_eq!(
            src.next_frame(0, Duration::ZERO, &mut frame).unwrap(),
            Poll::Frame
        );
        assert_eq!(
            (frame.format, frame.pixels.len(), frame.pixels[3]),
            (PixelFormat::Gray8, 256, 30)
        );
    }

    #[test]
    fn a_wrong_sidecar_or_image_is_refused_naming_it() {
        let dir = folder_with_two_frames("refused");
        let cam = camera(32, 24);
        // The hand-eye transform is needed for robot_from_flange.
        let e = error_of(&dir, &cam, None);
        assert!(
            e.contains("frame 1 (sub/b.png)") && e.contains("--flange-from-camera-mm"),
            "{e}"
        );
        let hand_eye = Isometry3::identity();
        let he = Some(&hand_eye);
        // The camera file's size.
        let e = error_of(&dir, &camera(64, 48), he);
        assert!(
            e.contains("a.png is 32x24 px, the camera file says 64x48 px"),
            "{e}"
        );
        let cases: [(&str, &str); 8] = [
            ("[[frame]]\nimage = \"a.png\"\n", "exactly one of"),
            (
                "[[frame]]\nimage = \"a.png\"\nrobot_from_camera = { translation_mm = [0, 0, 0] }\nrobot_from_flange = { translation_mm = [0, 0, 0] }\n",
                "exactly one of",
            ),
            (
                "[[frame]]\nimage = \"../a.png\"\nrobot_from_camera = { translation_mm = [0, 0, 0] }\n",
                "without `..`",
            ),
            (
                "[[frame]]\nimage = \"/etc/passwd\"\nrobot_from_camera = { translation_mm = [0, 0, 0] }\n",
                "relative",
            ),
            (
                "[[frame]]\nimage = \"a.png\"\nrobot_from_camera = { translation_mm = [0, 0, 1e9] }\n",
                "robot_from_camera: translation",
            ),
            (
                "[[frame]]\nimage = \"a.png\"\nrobot_from_camera = { translation_mm = [0, 0, 0], rpy_deg = [0, nan, 0] }\n",
                "angle",
            ),
            (
                "[[frame]]\nimage = \"a.png\"\nrobot_from_camera = { translation_mm = [0, 0, 0] }\nexposure = 3\n",
                "exposure",
            ),
            ("", "lists 0 frames"),
        ];
        for (sidecar, needle) in cases {
            dir.write(SIDECAR, sidecar.as_bytes());
            let e = error_of(&dir, &cam, he);
            assert!(e.contains(needle) && e.contains(SIDECAR), "{sidecar}: {e}");
        }
        // An image that is missing or not an image, named.
        for (bytes, needle) in [
            (None, "missing.png"),
            (Some(&b"GIF89a not really"[..]), "missing.png"),
        ] {
            if let Some(b) = bytes {
                dir.write("missing.png", b);
            }
            dir.write(SIDECAR, b"[[frame]]\nimage = \"missing.png\"\nrobot_from_camera = { translation_mm = [0, 0, 0] }\n");
            let e = error_of(&dir, &cam, he);
            assert!(e.contains(needle), "{e}");
        }
        // No sidecar at all.
        std::fs::remove_file(dir.0.join(SIDECAR)).unwrap();
        let e = error_of(&dir, &cam, he);
        assert!(e.contains("poses.toml") && e.contains("cannot read"), "{e}");
    }

    #[test]
    fn an_image_that_does_not_decode_when_served_is_refused_with_its_name_and_skipped() {
        let dir = folder_with_two_frames("truncated");
        let hand_eye = Isometry3::identity();
        let mut src = FolderSource::open(&dir.0, &camera(32, 24), Some(&hand_eye), false).unwrap();
        // Its header was fine at open; its data is cut short now.
        let whole = png(32, 24, 10);
        dir.write("a.png", &whole[..whole.len() / 2]);
        let mut frame = Frame::default();
        match src.next_frame(0, Duration::ZERO, &mut frame).unwrap() {
            Poll::Refused(r) => {
                assert_eq!(r.kind, RefusalKind::Decode);
                assert!(
                    r.message.contains("a.png") && r.message.contains("does not decode"),
                    "{}",
                    r.message
                );
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            src.next_frame(0, Duration::ZERO, &mut frame).unwrap(),
            Poll::Frame
        );
        assert_eq!(frame.pixels[0], 200);
    }
}
