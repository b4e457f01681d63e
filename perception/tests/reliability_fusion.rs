//! Fusion: WLS equals the closed form, angle wrap-around, SE(3) fusion of consistent marks,
//! the chi-square gate rejects a 30 mm outlier and says which, averaging.

use nalgebra::{Translation3, UnitQuaternion, Vector3, Vector6};
use perception::geometry::{Pose, pose_error, pose_from_mm_rpy_deg};
use perception::reliability::averaging::{AverageError, average_poses};
use perception::reliability::fusion::{
    FusionConfig, FusionError, FusionMethod, ObjectObservation, RejectReason, fuse, fuse_se3,
    fuse_wls, unweighted_mean, wrap_angle,
};
use perception::reliability::propagation::{Cov6, UncertainPose, perturb};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

fn obs(mark: u32, pose: Pose, pos_sigma_m: f64, rot_sigma_rad: f64) -> ObjectObservation {
    ObjectObservation {
        mark_index: mark,
        view_index: 0,
        robot_from_object: pose,
        covariance: UncertainPose::with_sigmas(pose, [pos_sigma_m; 3], [rot_sigma_rad; 3])
            .covariance,
    }
}

#[test]
fn wls_equals_the_closed_form() {
    // Translations only differ; σ 1, 2, 4 mm → weights 1, 1/4, 1/16.
    let xs = [0.010, 0.013, 0.020];
    let sig = [1e-3, 2e-3, 4e-3];
    let o: Vec<_> = xs
        .iter()
        .zip(sig)
        .enumerate()
        .map(|(k, (x, s))| {
            obs(
                k as u32,
                Pose::from_parts(Translation3::new(*x, 0.5, 0.1), UnitQuaternion::identity()),
                s,
                0.01,
            )
        })
        .collect();
    let f = fuse_wls(&o).unwrap();
    let w: Vec<f64> = sig.iter().map(|s| 1.0 / (s * s)).collect();
    let expected = xs.iter().zip(&w).map(|(x, w)| x * w).sum::<f64>() / w.iter().sum::<f64>();
    assert!((f.robot_from_object.translation.x - expected).abs() < 1e-12);
    assert!((f.covariance[(0, 0)] - 1.0 / w.iter().sum::<f64>()).abs() < 1e-15);
    assert_eq!(f.used, vec![0, 1, 2]);
}

#[test]
fn wls_wraps_angles_around_180_degrees() {
    let a = pose_from_mm_rpy_deg([0.0; 3], [0.0, 0.0, 179.0]);
    let b = pose_from_mm_rpy_deg([0.0; 3], [0.0, 0.0, -177.0]);
    let f = fuse_wls(&[obs(0, a, 1e-3, 0.01), obs(1, b, 1e-3, 0.01)]).unwrap();
    let yaw = f.robot_from_object.rotation.euler_angles().2.to_degrees();
    // Mean of 179 and 183 is 181 = −179.
    assert!(
        (wrap_angle((yaw + 179.0).to_radians())).abs() < 1e-9,
        "yaw {yaw}"
    );
    // The naive mean would be +1°: far off.
    assert!(pose_error(&f.robot_from_object, &a).1.to_degrees() < 2.1);
}

#[test]
fn wrap_angle_range() {
    assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    assert!((wrap_angle(-std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    assert!((wrap_angle(0.5) - 0.5).abs() < 1e-15);
}

fn noisy(rng: &mut StdRng, truth: &Pose, c: &Cov6) -> Pose {
    let l = c.cholesky().unwrap().l();
    let z = Vector6::from_fn(|_, _| StandardNormal.sample(rng));
    perturb(truth, &(l * z))
}

#[test]
fn se3_fuses_consistent_marks_with_the_information_weighted_mean() {
    let truth = pose_from_mm_rpy_deg([450.0, -80.0, 52.0], [0.0, 0.0, 175.0]);
    let mut rng = StdRng::seed_from_u64(11);
    let mut o = Vec::new();
    for k in 0..5 {
        let s = 0.3e-3 * (1.0 + k as f64);
        let mut c =
            UncertainPose::with_sigmas(truth, [s; 3], [0.003 * (1.0 + k as f64); 3]).covariance;
        // A correlation between x and rz, as a lever arm gives.
        c[(0, 5)] = 0.5 * (c[(0, 0)] * c[(5, 5)]).sqrt();
        c[(5, 0)] = c[(0, 5)];
        o.push(ObjectObservation {
            mark_index: k,
            view_index: k,
            robot_from_object: noisy(&mut rng, &truth, &c),
            covariance: c,
        });
    }
    let f = fuse_se3(&o, 22.458, 20).unwrap();
    assert_eq!(f.used.len(), 5);
    assert!(f.rejected.is_empty());
    let (dt, dr) = pose_error(&f.robot_from_object, &truth);
    assert!(dt < 1e-3 && dr < 0.01, "{dt} {dr}");
    // Fused covariance smaller than the best single one.
    assert!(f.covariance[(0, 0)] < o[0].covariance[(0, 0)]);
    // Stationarity: the information-weighted residuals sum to zero.
    let mut g = Vector6::zeros();
    for ob in &o {
        let w = ob.covariance.try_inverse().unwrap();
        g += w * perception::reliability::propagation::difference(
            &ob.robot_from_object,
            &f.robot_from_object,
        );
    }
    assert!((f.covariance * g).norm() < 1e-9);
}

#[test]
fn se3_of_identical_observations_is_that_pose() {
    let p = pose_from_mm_rpy_deg([1.0, 2.0, 3.0], [10.0, -20.0, 179.9]);
    let f = fuse_se3(&[obs(0, p, 1e-3, 0.01), obs(1, p, 2e-3, 0.02)], 22.458, 20).unwrap();
    let (dt, dr) = pose_error(&f.robot_from_object, &p);
    assert!(dt < 1e-12 && dr < 1e-9);
}

#[test]
fn gate_rejects_a_30mm_outlier_and_says_which() {
    let truth = pose_from_mm_rpy_deg([450.0, -80.0, 52.0], [0.0, 0.0, -179.0]);
    let mut rng = StdRng::seed_from_u64(3);
    let mut rejected_right = 0;
    let mut false_rejections = 0;
    let trials = 200;
    for _ in 0..trials {
        let mut o = Vec::new();
        for k in 0..4 {
            let c = UncertainPose::with_sigmas(truth, [0.5e-3; 3], [0.005; 3]).covariance;
            o.push(ObjectObservation {
                mark_index: k,
                view_index: 0,
                robot_from_object: noisy(&mut rng, &truth, &c),
                covariance: c,
            });
        }
        let bad = rng.random_range(0..4usize);
        let dir = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        )
        .normalize();
        let p = o[bad].robot_from_object;
        o[bad].robot_from_object = Pose::from_parts(
            Translation3::from(p.translation.vector + dir * 0.030),
            p.rotation,
        );
        let f = fuse(&o, &FusionConfig::default()).unwrap();
        if let Some(r) = f.rejected.iter().find(|r| r.observation == bad) {
            rejected_right += 1;
            assert_eq!(r.mark_index, bad as u32);
            assert!(matches!(r.reason, RejectReason::Inconsistent { .. }));
            assert!(!f.used.contains(&bad));
        }
        false_rejections += f.rejected.iter().filter(|r| r.observation != bad).count();
        assert!(pose_error(&f.robot_from_object, &truth).0 < 3e-3);
    }
    assert!(
        rejected_right >= trials * 99 / 100,
        "{rejected_right}/{trials}"
    );
    // Good marks are rejected rarely (the gate is at p = 0.999 per test).
    assert!(
        false_rejections <= trials * 3 / 100,
        "{false_rejections} good marks rejected"
    );
}

#[test]
fn two_disagreeing_marks_are_both_rejected() {
    let a = pose_from_mm_rpy_deg([0.0; 3], [0.0; 3]);
    let b = pose_from_mm_rpy_deg([30.0, 0.0, 0.0], [0.0; 3]);
    match fuse_se3(
        &[obs(0, a, 0.5e-3, 0.005), obs(1, b, 0.5e-3, 0.005)],
        22.458,
        20,
    ) {
        Err(FusionError::NoneUsable(r)) => {
            assert_eq!(r.len(), 2);
            assert!(matches!(
                r[0].reason,
                RejectReason::InconsistentPair { other: 1, .. }
            ));
        }
        other => panic!("expected both rejected, got {other:?}"),
    }
}

#[test]
fn invalid_inputs_are_rejected_not_panicking() {
    let p = pose_from_mm_rpy_deg([0.0; 3], [0.0; 3]);
    let good = obs(0, p, 1e-3, 0.01);
    let mut nan = good;
    nan.robot_from_object.translation.x = f64::NAN;
    let mut singular = good;
    singular.covariance = Cov6::zeros();
    let f = fuse(&[good, nan, singular], &FusionConfig::default()).unwrap();
    assert_eq!(f.used, vec![0]);
    assert_eq!(f.rejected.len(), 2);
    assert!(matches!(f.rejected[0].reason, RejectReason::InvalidPose));
    assert!(matches!(
        f.rejected[1].reason,
        RejectReason::InvalidCovariance
    ));
    assert!(matches!(
        fuse(&[], &FusionConfig::default()),
        Err(FusionError::NoObservations)
    ));
    assert!(matches!(
        fuse(&vec![good; 65], &FusionConfig::default()),
        Err(FusionError::TooMany(65))
    ));
    let cfg = FusionConfig {
        gate_chi2: f64::NAN,
        ..FusionConfig::default()
    };
    assert!(matches!(fuse(&[good], &cfg), Err(FusionError::Config(_))));
    let wls = FusionConfig {
        method: FusionMethod::Wls,
        ..FusionConfig::default()
    };
    assert!(fuse(&[good, nan], &wls).is_ok());
}

#[test]
fn fusion_config_parses_with_defaults_and_refuses_typos() {
    let c: FusionConfig = toml::from_str("method = \"wls\"").unwrap();
    assert_eq!(c.method, FusionMethod::Wls);
    assert_eq!(c.gate_chi2, FusionConfig::default().gate_chi2);
    assert!(toml::from_str::<FusionConfig>("methd = \"wls\"").is_err());
}

#[test]
fn unweighted_mean_of_two() {
    let a = pose_from_mm_rpy_deg([0.0; 3], [0.0, 0.0, 170.0]);
    let b = pose_from_mm_rpy_deg([10.0, 0.0, 0.0], [0.0, 0.0, -170.0]);
    let m = unweighted_mean(&[obs(0, a, 1e-3, 0.01), obs(1, b, 1e-3, 0.01)]).unwrap();
    assert!((m.translation.x - 0.005).abs() < 1e-12);
    let yaw = m.rotation.euler_angles().2.to_degrees();
    assert!((yaw.abs() - 180.0).abs() < 1e-6, "{yaw}");
}

#[test]
fn averaging_gives_mean_and_sigma_of_the_mean() {
    let truth = pose_from_mm_rpy_deg([5.0, -3.0, 250.0], [175.0, 10.0, 30.0]);
    let mut rng = StdRng::seed_from_u64(5);
    let c = UncertainPose::with_sigmas(truth, [0.2e-3; 3], [0.004; 3]).covariance;
    let readings: Vec<Pose> = (0..400).map(|_| noisy(&mut rng, &truth, &c)).collect();
    let a = average_poses(&readings).unwrap();
    assert_eq!(a.samples, 400);
    let (dt, dr) = pose_error(&a.pose, &truth);
    assert!(dt < 0.05e-3 && dr < 0.001, "{dt} {dr}");
    for k in 0..6 {
        let rel = a.scatter[(k, k)] / c[(k, k)];
        assert!((0.8..1.2).contains(&rel), "scatter {k}: {rel}");
        assert!((a.covariance_of_mean[(k, k)] * 400.0 - a.scatter[(k, k)]).abs() < 1e-18);
    }
    let one = average_poses(&readings[..1]).unwrap();
    assert_eq!(one.pose, readings[0]);
    assert_eq!(one.scatter, Cov6::zeros());
    assert_eq!(average_poses(&[]), Err(AverageError::Empty));
    let far = pose_from_mm_rpy_deg([0.0; 3], [0.0, 0.0, 0.0]);
    let flipped = pose_from_mm_rpy_deg([0.0; 3], [0.0, 0.0, 179.0]);
    assert_eq!(average_poses(&[far, flipped]), Err(AverageError::Spread));
}
