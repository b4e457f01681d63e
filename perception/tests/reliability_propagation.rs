//! Error propagation: the analytic Jacobians against numeric ones, Monte Carlo agreement,
//! frame identities.

use nalgebra::{Matrix6, Vector6};
use perception::geometry::{Pose, pose_from_mm_rpy_deg};
use perception::reliability::propagation::{
    Cov6, UncertainPose, compose, compose_jacobians, covariance_from_rpy, covariance_to_rpy,
    difference, mark_in_robot, perturb,
};
use proptest::prelude::*;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

fn numeric_jacobians(a: &Pose, b: &Pose) -> (Matrix6<f64>, Matrix6<f64>) {
    let h = 1e-6;
    let c = a * b;
    let mut ja = Matrix6::zeros();
    let mut jb = Matrix6::zeros();
    for k in 0..6 {
        let mut d = Vector6::zeros();
        d[k] = h;
        let plus_a = difference(&(perturb(a, &d) * b), &c);
        let plus_b = difference(&(a * perturb(b, &d)), &c);
        d[k] = -h;
        let minus_a = difference(&(perturb(a, &d) * b), &c);
        let minus_b = difference(&(a * perturb(b, &d)), &c);
        ja.set_column(k, &((plus_a - minus_a) / (2.0 * h)));
        jb.set_column(k, &((plus_b - minus_b) / (2.0 * h)));
    }
    (ja, jb)
}

#[test]
fn compose_jacobians_match_numeric_ones() {
    let robot_from_camera = pose_from_mm_rpy_deg([412.0, -130.0, 520.0], [178.0, 12.0, -95.0]);
    let camera_from_mark = pose_from_mm_rpy_deg([8.0, -5.0, 260.0], [160.0, 25.0, 40.0]);
    let (ja, jb) = compose_jacobians(&robot_from_camera, &camera_from_mark);
    let (na, nb) = numeric_jacobians(&robot_from_camera, &camera_from_mark);
    assert!((ja - na).abs().max() < 1e-6, "J_a\n{ja}\nnumeric\n{na}");
    assert!((jb - nb).abs().max() < 1e-6, "J_b\n{jb}\nnumeric\n{nb}");
}

proptest! {
    #[test]
    fn compose_jacobians_match_numeric_ones_everywhere(
        ta in prop::array::uniform3(-500.0f64..500.0),
        ra in prop::array::uniform3(-179.0f64..179.0),
        tb in prop::array::uniform3(-500.0f64..500.0),
        rb in prop::array::uniform3(-179.0f64..179.0),
    ) {
        let a = pose_from_mm_rpy_deg(ta, ra);
        let b = pose_from_mm_rpy_deg(tb, rb);
        let (ja, jb) = compose_jacobians(&a, &b);
        let (na, nb) = numeric_jacobians(&a, &b);
        prop_assert!((ja - na).abs().max() < 1e-5);
        prop_assert!((jb - nb).abs().max() < 1e-5);
    }

    #[test]
    fn a_from_b_times_b_from_a_is_identity(
        t in prop::array::uniform3(-500.0f64..500.0),
        r in prop::array::uniform3(-179.0f64..179.0),
    ) {
        let a_from_b = pose_from_mm_rpy_deg(t, r);
        let id = a_from_b * a_from_b.inverse();
        prop_assert!(difference(&id, &Pose::identity()).norm() < 1e-9);
    }
}

fn sample(rng: &mut StdRng, c: &Cov6) -> Vector6<f64> {
    let l = c.cholesky().unwrap().l();
    let z = Vector6::from_fn(|_, _| StandardNormal.sample(rng));
    l * z
}

#[test]
fn propagated_covariance_matches_monte_carlo() {
    let robot_from_flange = UncertainPose::with_sigmas(
        pose_from_mm_rpy_deg([400.0, 100.0, 450.0], [180.0, 0.0, 30.0]),
        [0.05e-3; 3],
        [0.01f64.to_radians(); 3],
    );
    let flange_from_camera = UncertainPose::with_sigmas(
        pose_from_mm_rpy_deg([0.0, 60.0, 40.0], [0.0, 0.0, 90.0]),
        [0.2e-3; 3],
        [0.05f64.to_radians(); 3],
    );
    let camera_from_mark = UncertainPose::with_sigmas(
        pose_from_mm_rpy_deg([5.0, 3.0, 280.0], [170.0, 20.0, 10.0]),
        [0.1e-3, 0.1e-3, 0.4e-3],
        [
            0.3f64.to_radians(),
            0.3f64.to_radians(),
            0.05f64.to_radians(),
        ],
    );
    let first_order = mark_in_robot(&robot_from_flange, &flange_from_camera, &camera_from_mark);
    let mut rng = StdRng::seed_from_u64(7);
    let n = 20000;
    let mut mc = Cov6::zeros();
    for _ in 0..n {
        let a = perturb(
            &robot_from_flange.pose,
            &sample(&mut rng, &robot_from_flange.covariance),
        );
        let b = perturb(
            &flange_from_camera.pose,
            &sample(&mut rng, &flange_from_camera.covariance),
        );
        let c = perturb(
            &camera_from_mark.pose,
            &sample(&mut rng, &camera_from_mark.covariance),
        );
        let r = difference(&(a * b * c), &first_order.pose);
        mc += r * r.transpose();
    }
    mc /= n as f64;
    for k in 0..6 {
        let (f, m) = (first_order.covariance[(k, k)], mc[(k, k)]);
        assert!(
            (f - m).abs() / f < 0.05,
            "component {k}: first order {f:e}, Monte Carlo {m:e}"
        );
    }
}

#[test]
fn exact_composition_only_rotates_the_covariance() {
    let robot_from_camera = UncertainPose::exact(pose_from_mm_rpy_deg([0.0; 3], [0.0, 0.0, 90.0]));
    let camera_from_mark = UncertainPose::with_sigmas(
        pose_from_mm_rpy_deg([0.0, 0.0, 300.0], [180.0, 0.0, 0.0]),
        [1e-3, 2e-3, 3e-3],
        [0.01, 0.02, 0.03],
    );
    let r = compose(&robot_from_camera, &camera_from_mark);
    // Rz(90°): camera x → robot y, camera y → robot −x.
    assert!((r.covariance[(0, 0)] - 4e-6).abs() < 1e-15);
    assert!((r.covariance[(1, 1)] - 1e-6).abs() < 1e-15);
    assert!((r.covariance[(2, 2)] - 9e-6).abs() < 1e-15);
    assert!((r.covariance[(3, 3)] - 4e-4).abs() < 1e-15);
    assert!((r.covariance[(4, 4)] - 1e-4).abs() < 1e-15);
}

#[test]
fn rpy_covariance_round_trips() {
    let p = pose_from_mm_rpy_deg([0.0; 3], [10.0, 20.0, 170.0]);
    let c = UncertainPose::with_sigmas(p, [1e-3; 3], [0.01, 0.02, 0.03]).covariance;
    let rpy = covariance_to_rpy(&p, &c).unwrap();
    let back = covariance_from_rpy(&p, &rpy).unwrap();
    assert!((back - c).abs().max() < 1e-15);
    // Gimbal lock is reported, not divided by zero.
    let locked = pose_from_mm_rpy_deg([0.0; 3], [0.0, 90.0, 0.0]);
    assert!(covariance_to_rpy(&locked, &c).is_none());
}
