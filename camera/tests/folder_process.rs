//! `cell-camera --source folder:DIR` as a process on a private cell instance: capture
//! requests are answered with the folder's frames and their headers, as the virtual cell's
//! camera answers them.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use common::{DEADLINE, Supervisor, TempDir, instance};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use perception::reliability::fuser::from_shm_pose;
use shm_schema::PixelFormat;

const CAMERA_TOML: &str =
    "width_px = 48\nheight_px = 32\nfx_px = 60.0\nfy_px = 60.0\ncx_px = 23.5\ncy_px = 15.5\n";

/// Three RGB frames (the first pixel's red says which) and a grey one, with their poses.
fn write_folder(dir: &TempDir) {
    for (i, red) in [10u8, 20, 30].iter().enumerate() {
        let img =
            image::RgbImage::from_fn(48, 32, |x, y| image::Rgb([*red, x as u8 * 5, y as u8 * 7]));
        img.save(dir.0.join(format!("f{i}.png"))).unwrap();
    }
    let grey = image::GrayImage::from_fn(48, 32, |x, _| image::Luma([x as u8]));
    grey.save(dir.0.join("g.png")).unwrap();
    std::fs::write(dir.0.join("camera.toml"), CAMERA_TOML).unwrap();
    std::fs::write(
        dir.0.join("poses.toml"),
        r#"
[[frame]]
image = "f0.png"
robot_from_camera = { translation_mm = [350, 0, 450], rpy_deg = [180, 0, 0] }
[[frame]]
image = "f1.png"
robot_from_camera = { translation_mm = [360, 10, 440], rpy_deg = [180, 0, 90] }
[[frame]]
image = "f2.png"
robot_from_flange = { translation_mm = [300, 0, 400], rpy_deg = [180, 0, 0] }
[[frame]]
image = "g.png"
robot_from_camera = { translation_mm = [0, 0, 500] }
"#,
    )
    .unwrap();
}

/// The camera process, killed when dropped.
struct CameraProcess {
    child: Child,
}

impl CameraProcess {
    /// Starts `cell-camera` and waits for its ready line.
    fn start(args: &[&str]) -> (Self, String) {
        let mut child = Command::new(env!("CARGO_BIN_EXE_cell-camera"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let line = rx.recv_timeout(DEADLINE).unwrap_or_else(|e| {
            let status = child.try_wait();
            panic!("no ready line from cell-camera ({e}; status {status:?})")
        });
        (Self { child }, line)
    }

    /// SIGTERM and the exit status.
    fn stop(mut self) -> std::process::ExitStatus {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let end = std::time::Instant::now() + DEADLINE;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(
                std::time::Instant::now() < end,
                "cell-camera did not stop on SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for CameraProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn pose_mm_deg(t: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    let [r, p, y] = rpy.map(f64::to_radians);
    Isometry3::from_parts(
        Translation3::from(Vector3::from(t) * 1e-3),
        UnitQuaternion::from_euler_angles(r, p, y),
    )
}

fn assert_pose(header: &shm_schema::CameraFrameHeader, want: &Isometry3<f64>) {
    let got = from_shm_pose(&header.robot_from_camera).expect("a valid pose");
    assert!(
        (got.translation.vector - want.translation.vector).norm() < 1e-9
            && got.rotation.angle_to(&want.rotation) < 1e-9,
        "robot_from_camera {got} != {want}"
    );
}

#[test]
fn the_folder_source_answers_capture_requests_with_its_frames_and_their_poses() {
    let dir = TempDir::new("serve");
    write_folder(&dir);
    let inst = instance("serve");
    let folder = format!("folder:{}", dir.0.display());
    let camera = dir.0.join("camera.toml").display().to_string();
    let (process, ready) = CameraProcess::start(&[
        "--instance",
        &inst,
        "--source",
        &folder,
        "--camera",
        &camera,
        "--flange-from-camera-mm",
        "0,0,-100",
        "--flange-from-camera-rpy-deg",
        "0,0,0",
    ]);
    assert!(
        ready.starts_with("camera_ready=folder:")
            && ready.contains("48x32")
            && ready.contains("4 frames"),
        "{ready}"
    );
    let mut sup = Supervisor::open(&inst);

    // Two frames at once, zoom asked but not available: the header says 1.0.
    let asked = sup.capture(7, 2, 2.0);
    let frames = sup.frames(2);
    let now = shm_schema::time::monotonic_ns();
    for (i, f) in frames.iter().enumerate() {
        let h = &f.header;
        assert_eq!(
            (h.capture_id, h.frame_index, h.frames_in_capture),
            (7, i as u32, 2)
        );
        assert_eq!((h.width_px, h.height_px, h.stride_bytes), (48, 32, 48 * 3));
        assert_eq!(
            PixelFormat::from_raw(h.pixel_format),
            Some(PixelFormat::Rgb8)
        );
        assert_eq!(h.zoom, 1.0);
        assert!(
            h.stamp.tov_ns >= asked && h.stamp.tov_ns <= now,
            "stamp {} not in [{asked}, {now}]",
            h.stamp.tov_ns
        );
        assert_eq!(f.pixels.len(), 48 * 32 * 3);
        assert_eq!(f.pixels[0], [10, 20][i]);
        assert_eq!(f.pixels[3 * 47 + 1], 47 * 5, "pixels in order");
    }
    assert!(frames[1].header.stamp.seq > frames[0].header.stamp.seq);
    assert_pose(
        &frames[0].header,
        &pose_mm_deg([350.0, 0.0, 450.0], [180.0, 0.0, 0.0]),
    );
    assert_pose(
        &frames[1].header,
        &pose_mm_deg([360.0, 10.0, 440.0], [180.0, 0.0, 90.0]),
    );

    // One frame given as the arm's pose: × the hand-eye transform. Then the grey one.
    sup.capture(8, 1, 1.0);
    let f = sup.frames(1).remove(0);
    assert_eq!(
        (
            f.header.capture_id,
            f.header.frame_index,
            f.header.frames_in_capture
        ),
        (8, 0, 1)
    );
    assert_eq!(f.pixels[0], 30);
    let robot_from_flange = pose_mm_deg([300.0, 0.0, 400.0], [180.0, 0.0, 0.0]);
    assert_pose(
        &f.header,
        &(robot_from_flange * pose_mm_deg([0.0, 0.0, -100.0], [0.0; 3])),
    );
    // The camera 100 mm behind a flange that points down is 100 mm above it.
    assert!(
        (from_shm_pose(&f.header.robot_from_camera)
            .unwrap()
            .translation
            .z
            - 0.5)
            .abs()
            < 1e-9
    );

    // Three asked, one left: the capture ends short with the grey frame.
    sup.capture(9, 3, 1.0);
    let g = sup.frames(1).remove(0);
    assert_eq!(
        (
            g.header.capture_id,
            g.header.frame_index,
            g.header.frames_in_capture
        ),
        (9, 0, 3)
    );
    assert_eq!(
        PixelFormat::from_raw(g.header.pixel_format),
        Some(PixelFormat::Gray8)
    );
    assert_eq!(
        (g.header.stride_bytes, g.pixels.len(), g.pixels[5]),
        (48, 48 * 32, 5)
    );
    assert!(
        sup.next_frame(Duration::from_millis(300)).is_none(),
        "no frame after the folder's last"
    );

    let status = process.stop();
    assert!(status.success(), "cell-camera exited with {status}");
}

/// Runs `cell-camera` on the folder, which must refuse to start; returns its stderr.
fn refusal(dir: &TempDir, tag: &str, extra: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_cell-camera"))
        .args(["--instance", &instance(tag), "--source"])
        .arg(format!("folder:{}", dir.0.display()))
        .args(extra)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "cell-camera started: {err}");
    assert!(out.stdout.is_empty(), "a ready line from a refused camera");
    err
}

#[test]
fn a_folder_that_does_not_fit_the_camera_file_or_lacks_the_hand_eye_is_refused_naming_why() {
    let dir = TempDir::new("refuse");
    write_folder(&dir);
    let camera = dir.0.join("camera.toml").display().to_string();
    let hand_eye = [
        "--flange-from-camera-mm",
        "0,0,-100",
        "--flange-from-camera-rpy-deg",
        "0,0,0",
    ];
    // Frame 2 is given as the arm's pose: it needs the hand-eye transform.
    let err = refusal(&dir, "nohandeye", &["--camera", &camera]);
    assert!(
        err.contains("frame 2 (f2.png)") && err.contains("--flange-from-camera-mm"),
        "{err}"
    );
    let missing = dir.0.join("missing.yaml").display().to_string();
    let err = refusal(
        &dir,
        "nocamera",
        &[&["--camera", missing.as_str()][..], &hand_eye].concat(),
    );
    assert!(err.contains("missing.yaml"), "{err}");
    let wide = CAMERA_TOML
        .replace("width_px = 48", "width_px = 64")
        .replace("cx_px = 23.5", "cx_px = 31.5");
    std::fs::write(dir.0.join("camera.toml"), wide).unwrap();
    let err = refusal(
        &dir,
        "size",
        &[&["--camera", camera.as_str()][..], &hand_eye].concat(),
    );
    assert!(
        err.contains("f0.png is 48x32 px, the camera file says 64x32 px"),
        "{err}"
    );
    let err = refusal(
        &dir,
        "flags",
        &["--camera", &camera, "--flange-from-camera-mm", "1,2"],
    );
    assert!(
        err.contains("--flange-from-camera-mm") && err.contains("three"),
        "{err}"
    );
}
