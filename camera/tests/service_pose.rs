//! The service with a source whose frames take the arm's pose (as a V4L2 camera's do):
//! this test plays the controller (`ControllerState` with the arm's feedback) and the
//! supervisor; each frame's `robot_from_camera` is the arm's pose interpolated at its
//! exposure × the hand-eye transform, and a frame whose pose is unknown is refused, counted
//! and never sent.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use camera::source::{Frame, FramePose, FrameSource, Poll, SourceError};
use camera::{CameraService, CameraStats, ServiceConfig};
use common::{Supervisor, instance};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use perception::reliability::fuser::{from_shm_pose, to_shm_pose};
use shm_schema::{CellBus, ControllerState, PixelFormat, Stamp, catalogue};

const MS: u64 = 1_000_000;

/// A grey 16x8 camera whose frames are exposed 2 ms after each request arrives.
struct Scripted {
    shade: u8,
}

impl FrameSource for Scripted {
    fn describe(&self) -> String {
        "scripted 16x8".into()
    }

    fn size(&self) -> (u32, u32) {
        (16, 8)
    }

    fn needs_arm_pose(&self) -> bool {
        true
    }

    fn next_frame(
        &mut self,
        not_before_ns: u64,
        _: Duration,
        frame: &mut Frame,
    ) -> Result<Poll, SourceError> {
        self.shade = self.shade.wrapping_add(1);
        frame.width_px = 16;
        frame.height_px = 8;
        frame.format = PixelFormat::Gray8;
        frame.pixels = (0..128).map(|i| self.shade.wrapping_add(i as u8)).collect();
        frame.exposure_mid_ns = not_before_ns + 2 * MS;
        frame.exposure_s = 0.004;
        frame.pose = FramePose::AtExposure;
        frame.origin = format!("scripted frame {}", self.shade);
        Ok(Poll::Frame)
    }

    fn idle(&mut self, timeout: Duration) -> Result<(), SourceError> {
        std::thread::sleep(timeout);
        Ok(())
    }
}

/// The service on its own thread; stopped and its statistics returned by `stop`.
struct Running {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<CameraStats>>,
}

impl Running {
    fn start(config: ServiceConfig) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut service = CameraService::open(Scripted { shade: 0 }, config).unwrap();
            ready_tx.send(()).unwrap();
            while !flag.load(Ordering::Relaxed) {
                service.step().unwrap();
            }
            service.stats()
        });
        ready_rx
            .recv_timeout(common::DEADLINE)
            .expect("the service opened its ports");
        Self {
            stop,
            thread: Some(thread),
        }
    }

    fn stop(mut self) -> CameraStats {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn flange_at_x(x_m: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x_m, 0.1, 0.4),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    )
}

fn state(seq: u64, arm_report_ns: u64, robot_from_flange: &Isometry3<f64>) -> ControllerState {
    ControllerState {
        stamp: Stamp {
            tov_ns: arm_report_ns,
            seq,
        },
        arm_report_ns,
        measured_tcp: to_shm_pose(robot_from_flange),
        ..ControllerState::default()
    }
}

#[test]
fn each_frame_gets_the_arms_pose_at_its_exposure_times_the_hand_eye_transform() {
    let inst = instance("interp");
    let hand_eye = Isometry3::translation(0.0, 0.0, -0.1);
    let mut config = ServiceConfig::new(&inst);
    config.flange_from_camera = Some(hand_eye);
    // Wide enough that the two reports below, a second apart, bracket the exposure.
    config.max_pose_age = Duration::from_secs(10);
    let running = Running::start(config);
    let controller = CellBus::open(&inst, "test-controller").unwrap();
    let states = controller
        .publisher::<ControllerState>(&catalogue::CONTROLLER_STATE)
        .unwrap();
    let mut sup = Supervisor::open(&inst);

    let t1 = shm_schema::time::monotonic_ns();
    states.send_copy(state(1, t1, &flange_at_x(0.30))).unwrap();
    // The same report again (the controller publishes every iteration): kept once.
    states.send_copy(state(2, t1, &flange_at_x(0.30))).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    sup.capture(1, 2, 1.0);
    // The next report comes a second after the first: the frames wait for it.
    let t2 = t1 + 1000 * MS;
    std::thread::sleep(Duration::from_millis(20));
    states.send_copy(state(3, t2, &flange_at_x(0.40))).unwrap();
    let frames = sup.frames(2);
    for (i, f) in frames.iter().enumerate() {
        let h = &f.header;
        assert_eq!(
            (h.capture_id, h.frame_index, h.frames_in_capture),
            (1, i as u32, 2)
        );
        assert_eq!(
            PixelFormat::from_raw(h.pixel_format),
            Some(PixelFormat::Gray8)
        );
        assert_eq!(
            (h.width_px, h.height_px, h.stride_bytes, f.pixels.len()),
            (16, 8, 16, 128)
        );
        assert_eq!(h.exposure_s, 0.004);
        let t = h.stamp.tov_ns;
        assert!(
            t > t1 && t < t2,
            "exposure {t} outside the reports {t1}..{t2}"
        );
        let x = 0.30 + 0.10 * (t - t1) as f64 / (t2 - t1) as f64;
        let want = flange_at_x(x) * hand_eye;
        let got = from_shm_pose(&h.robot_from_camera).unwrap();
        assert!(
            (got.translation.vector - want.translation.vector).norm() < 1e-9
                && got.rotation.angle_to(&want.rotation) < 1e-9,
            "{got} != {want}"
        );
        // The camera 100 mm behind a flange pointing down is 100 mm above it.
        assert!((got.translation.z - 0.5).abs() < 1e-9);
    }
    let stats = running.stop();
    assert_eq!(
        (
            stats.captures,
            stats.frames_sent,
            stats.refused_pose,
            stats.captures_short
        ),
        (1, 2, 0, 0)
    );
}

#[test]
fn a_frame_whose_arm_pose_is_unknown_or_too_old_is_refused_and_the_capture_ends_short() {
    let inst = instance("unknown");
    let mut config = ServiceConfig::new(&inst);
    config.flange_from_camera = Some(Isometry3::identity());
    config.max_pose_age = Duration::from_millis(20);
    config.capture_timeout = Duration::from_millis(400);
    let running = Running::start(config);
    let mut sup = Supervisor::open(&inst);
    // No controller at all.
    sup.capture(1, 1, 1.0);
    assert!(
        sup.next_frame(Duration::from_millis(800)).is_none(),
        "a frame without a pose was sent"
    );
    // A controller whose last report is a second old.
    let controller = CellBus::open(&inst, "test-controller").unwrap();
    let states = controller
        .publisher::<ControllerState>(&catalogue::CONTROLLER_STATE)
        .unwrap();
    let old = shm_schema::time::monotonic_ns() - 1000 * MS;
    states.send_copy(state(1, old, &flange_at_x(0.3))).unwrap();
    sup.capture(2, 1, 1.0);
    assert!(
        sup.next_frame(Duration::from_millis(800)).is_none(),
        "a frame with a stale pose was sent"
    );
    let stats = running.stop();
    assert_eq!(
        (stats.captures, stats.frames_sent, stats.captures_short),
        (2, 0, 2)
    );
    assert!(stats.refused_pose >= 2, "{stats:?}");
}

#[test]
fn a_source_that_takes_the_arms_pose_needs_the_hand_eye_transform() {
    let e = CameraService::open(Scripted { shade: 0 }, ServiceConfig::new(&instance("nohe")))
        .unwrap_err();
    let e = e.to_string();
    assert!(
        e.contains("scripted 16x8") && e.contains("--flange-from-camera-mm"),
        "{e}"
    );
}
