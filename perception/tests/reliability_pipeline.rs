//! The pipeline glue: a mark measurement → robot-frame observation → accumulated fusion →
//! the bus message; the covariance shaped by a fit keeps the maps' magnitudes.

use perception::geometry::{Pose, pose_error, pose_from_mm_rpy_deg};
use perception::reliability::propagation::{Cov6, UncertainPose, is_valid_covariance};
use perception::reliability::stddev_map::{camera_from_mark_on_axis, from_reader_order};
use perception::reliability::{
    CameraAtExposure, FusionConfig, MarkMeasurement, ObjectFuser, StdDevMaps, propagate_mark,
    to_object_estimate,
};

fn measurement(view: u32, camera_from_mark: Pose, object_from_mark: Pose) -> MarkMeasurement {
    MarkMeasurement {
        mark_index: view,
        view_index: view,
        camera_from_mark,
        frames: 1,
        mark_size_m: 0.06,
        object_from_mark,
        scatter_of_mean: None,
        fit_covariance: None,
    }
}

#[test]
fn exact_measurements_fuse_to_the_true_object_pose() {
    let maps = StdDevMaps::shipped().unwrap();
    let robot_from_object = pose_from_mm_rpy_deg([520.0, -40.0, 0.0], [0.0, 0.0, 150.0]);
    let object_from_mark = pose_from_mm_rpy_deg([0.0, 22.5, 55.0], [90.0, 0.0, 180.0]);
    let robot_from_mark = robot_from_object * object_from_mark;
    let mut fuser = ObjectFuser::new(FusionConfig::default()).unwrap();
    let mut last = None;
    for (view, (d, rx, ry)) in [(0.25, 0.3, 0.0), (0.3, -0.2, 0.4), (0.2, 0.0, -0.5)]
        .into_iter()
        .enumerate()
    {
        let camera_from_mark = camera_from_mark_on_axis(d, rx, ry, 0.1);
        let robot_from_camera = robot_from_mark * camera_from_mark.inverse();
        let m = measurement(view as u32, camera_from_mark, object_from_mark);
        let p = propagate_mark(&maps, &CameraAtExposure::exact(robot_from_camera), &m);
        let (dt, dr) = pose_error(&p.robot_from_mark.pose, &robot_from_mark);
        assert!(dt < 1e-12 && dr < 1e-9);
        assert!(is_valid_covariance(&p.observation.covariance));
        last = Some(fuser.add("juice_250ml", p.observation).unwrap().unwrap());
    }
    let fused = last.unwrap();
    let (dt, dr) = pose_error(&fused.robot_from_object, &robot_from_object);
    assert!(dt < 1e-9 && dr < 1e-9, "{dt} {dr}");
    assert_eq!(fused.used.len(), 3);
    let msg = to_object_estimate(
        "juice_250ml",
        shm_schema::Stamp { tov_ns: 1, seq: 1 },
        &fused,
        fuser.observations("juice_250ml"),
    );
    assert_eq!(msg.object_name.as_str(), "juice_250ml");
    assert_eq!(msg.marks_used_len, 3);
    assert!(msg.robot_from_object.is_valid());
    assert!((msg.covariance[0] - fused.covariance[(0, 0)]).abs() < 1e-18);
}

#[test]
fn fuser_bounds_its_inputs() {
    let mut fuser = ObjectFuser::new(FusionConfig::default()).unwrap();
    let o = perception::reliability::ObjectObservation {
        mark_index: 0,
        view_index: 0,
        robot_from_object: Pose::identity(),
        covariance: UncertainPose::with_sigmas(Pose::identity(), [1e-3; 3], [0.01; 3]).covariance,
    };
    assert!(fuser.add("", o).is_err());
    assert!(fuser.add(&"x".repeat(100), o).is_err());
    for _ in 0..64 {
        assert!(fuser.add("a", o).is_ok());
    }
    assert!(fuser.add("a", o).is_err());
    fuser.remove("a");
    assert!(fuser.estimate("a").is_none());
}

#[test]
fn shaped_covariance_keeps_map_magnitudes_and_fit_correlations() {
    let maps = StdDevMaps::shipped().unwrap();
    let p = camera_from_mark_on_axis(0.25, 0.2, 0.1, 0.0);
    let base = maps.camera_covariance(&p, 0.06, 1);
    // A fit covariance in the reader's (ω, t) order: depth 10x the lateral variance, a
    // correlation between ω_y and t_x.
    let mut fit_reader = Cov6::from_diagonal(&nalgebra::Vector6::new(
        1e-6, 1e-6, 1e-7, 1e-10, 1e-10, 1e-9,
    ));
    fit_reader[(1, 3)] = 0.8 * (1e-6f64 * 1e-10).sqrt();
    fit_reader[(3, 1)] = fit_reader[(1, 3)];
    let fit = from_reader_order(&fit_reader);
    let shaped = maps.camera_covariance_shaped(&p, 0.06, 1, &fit);
    let c = shaped.camera_covariance;
    assert!(is_valid_covariance(&c));
    // Same total position variance as the map.
    let tr = |m: &Cov6| m[(0, 0)] + m[(1, 1)] + m[(2, 2)];
    assert!(
        (tr(&c) - tr(&base.camera_covariance)).abs()
            < 1e-12 * tr(&base.camera_covariance).max(1e-30) + 1e-20
    );
    // Depth (camera z) now carries most of it.
    assert!(c[(2, 2)] > 5.0 * c[(0, 0)]);
    // A correlation between t_x and the rotation about y survives (shrunk).
    let rho = c[(0, 4)] / (c[(0, 0)] * c[(4, 4)]).sqrt();
    assert!(rho.abs() > 0.3, "rho {rho}");
    // A useless fit falls back to the map.
    let nan = Cov6::from_element(f64::NAN);
    assert_eq!(
        maps.camera_covariance_shaped(&p, 0.06, 1, &nan)
            .camera_covariance,
        base.camera_covariance
    );
}

#[test]
fn reliability_config_defaults_loads_and_refuses_typos() {
    use perception::reliability::ReliabilityConfig;
    let c: ReliabilityConfig =
        toml::from_str("frames_per_view = 5\n[fusion]\nmethod = \"wls\"\n").unwrap();
    assert_eq!(c.frames_per_view, 5);
    assert!(c.load_maps().is_ok());
    assert!(toml::from_str::<ReliabilityConfig>("frames_per_veiw = 5").is_err());
    let bad = ReliabilityConfig {
        frames_per_view: 0,
        ..ReliabilityConfig::default()
    };
    assert!(bad.load_maps().is_err());
    let missing = ReliabilityConfig {
        stddev_maps: Some("/nonexistent/maps.toml".into()),
        ..ReliabilityConfig::default()
    };
    assert!(matches!(
        missing.load_maps(),
        Err(perception::reliability::MapError::Io { .. })
    ));
}

#[test]
fn shm_pose_round_trip_and_garbage() {
    use perception::reliability::fuser::{from_shm_pose, to_shm_pose};
    let p = pose_from_mm_rpy_deg([1.0, -2.0, 3.0], [10.0, 20.0, -170.0]);
    let back = from_shm_pose(&to_shm_pose(&p)).unwrap();
    let (dt, dr) = pose_error(&back, &p);
    assert!(dt < 1e-15 && dr < 1e-12);
    let mut bad = to_shm_pose(&p);
    bad.rotation_xyzw = [0.0, 0.0, 0.0, 2.0];
    assert!(from_shm_pose(&bad).is_none());
    bad.rotation_xyzw = [f64::NAN, 0.0, 0.0, 1.0];
    assert!(from_shm_pose(&bad).is_none());
}
