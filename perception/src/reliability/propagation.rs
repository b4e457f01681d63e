//! Error propagation to first order through compositions of uncertain poses.
//!
//! Convention, everywhere in the crate: a pose covariance is 6x6 in (x, y, z, rx, ry, rz),
//! metres and radians, as `shm-schema`'s `MarkObservation.covariance`. It is the covariance
//! of a *left* perturbation δ = (δt, δθ) of `a_from_b`, expressed in frame `a`:
//! `t = t̂ + δt`, `R = exp([δθ]×) · R̂`. So the covariance of `robot_from_mark` is in robot
//! axes, the covariance of `camera_from_mark` in camera axes.
//!
//! For `c = a ∘ b` (`a_from_c = a_from_b · b_from_c`) with independent errors,
//! `δc = J_a δa + J_b δb`, where
//! `J_a = [[I, −[R_a t_b]×], [0, I]]` and `J_b = [[R_a, 0], [0, R_a]]`,
//! and `Σ_c = J_a Σ_a J_aᵀ + J_b Σ_b J_bᵀ`.
//!
//! The camera pose at exposure is `robot_from_camera = robot_from_flange (arm pose) ·
//! flange_from_camera (hand-eye calibration)`; a mark seen by the camera is then
//! `robot_from_mark = robot_from_camera · camera_from_mark`, and the object it is stuck on
//! `robot_from_object = robot_from_mark · mark_from_object` (exact, from the description).

use crate::geometry::Pose;
use nalgebra::{Matrix3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

/// A 6x6 pose covariance, (x, y, z, rx, ry, rz), m² and rad².
pub type Cov6 = Matrix6<f64>;

/// A pose with the covariance of its left perturbation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UncertainPose {
    /// The estimate.
    pub pose: Pose,
    /// Its covariance (see the module docs).
    pub covariance: Cov6,
}

impl UncertainPose {
    /// A pose known exactly.
    pub fn exact(pose: Pose) -> Self {
        UncertainPose {
            pose,
            covariance: Cov6::zeros(),
        }
    }

    /// A pose with independent errors: position σ (m) per axis, rotation σ (rad) per axis.
    pub fn with_sigmas(pose: Pose, position_m: [f64; 3], rotation_rad: [f64; 3]) -> Self {
        let d = Vector6::new(
            position_m[0].powi(2),
            position_m[1].powi(2),
            position_m[2].powi(2),
            rotation_rad[0].powi(2),
            rotation_rad[1].powi(2),
            rotation_rad[2].powi(2),
        );
        UncertainPose {
            pose,
            covariance: Cov6::from_diagonal(&d),
        }
    }

    /// `self ∘ other` with first-order propagation (errors independent).
    pub fn compose(&self, other: &UncertainPose) -> UncertainPose {
        compose(self, other)
    }
}

/// Skew-symmetric matrix: `skew(v) * w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Jacobians `(J_a, J_b)` of the left perturbation of `a · b` with respect to the left
/// perturbations of `a` and `b`.
pub fn compose_jacobians(a: &Pose, b: &Pose) -> (Matrix6<f64>, Matrix6<f64>) {
    let ra = a.rotation.to_rotation_matrix().into_inner();
    let lever = ra * b.translation.vector;
    let mut ja = Matrix6::identity();
    ja.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-skew(&lever)));
    let mut jb = Matrix6::zeros();
    jb.fixed_view_mut::<3, 3>(0, 0).copy_from(&ra);
    jb.fixed_view_mut::<3, 3>(3, 3).copy_from(&ra);
    (ja, jb)
}

/// `a ∘ b` with first-order covariance propagation.
pub fn compose(a: &UncertainPose, b: &UncertainPose) -> UncertainPose {
    let (ja, jb) = compose_jacobians(&a.pose, &b.pose);
    let c = ja * a.covariance * ja.transpose() + jb * b.covariance * jb.transpose();
    UncertainPose {
        pose: a.pose * b.pose,
        covariance: symmetrize(&c),
    }
}

/// `robot_from_mark` with covariance from the arm pose at exposure, the hand-eye
/// calibration and the camera-frame measurement.
pub fn mark_in_robot(
    robot_from_flange: &UncertainPose,
    flange_from_camera: &UncertainPose,
    camera_from_mark: &UncertainPose,
) -> UncertainPose {
    compose(
        &compose(robot_from_flange, flange_from_camera),
        camera_from_mark,
    )
}

/// Apply a left perturbation: `t + δt`, `exp(δθ) · R`.
pub fn perturb(pose: &Pose, delta: &Vector6<f64>) -> Pose {
    let dt = Vector3::new(delta[0], delta[1], delta[2]);
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(delta[3], delta[4], delta[5]));
    Pose::from_parts(
        Translation3::from(pose.translation.vector + dt),
        dr * pose.rotation,
    )
}

/// The left perturbation taking `reference` to `pose`: `(t − t_ref, log(R · R_refᵀ))`.
pub fn difference(pose: &Pose, reference: &Pose) -> Vector6<f64> {
    let dt = pose.translation.vector - reference.translation.vector;
    let dr = (pose.rotation * reference.rotation.inverse()).scaled_axis();
    Vector6::new(dt.x, dt.y, dt.z, dr.x, dr.y, dr.z)
}

/// `(c + cᵀ) / 2`.
pub fn symmetrize(c: &Cov6) -> Cov6 {
    (c + c.transpose()) * 0.5
}

/// Rotate a covariance into another frame: both the position and the rotation block are
/// expressed in the axes of `new_from_old`'s target frame (the origin does not move).
pub fn rotate_covariance(new_from_old: &UnitQuaternion<f64>, c: &Cov6) -> Cov6 {
    let r = new_from_old.to_rotation_matrix().into_inner();
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    symmetrize(&(j * c * j.transpose()))
}

/// Roll-pitch-yaw (`R = Rz(yaw) Ry(pitch) Rx(roll)`) of a rotation, radians.
pub fn rpy(r: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (a, b, c) = r.euler_angles();
    Vector3::new(a, b, c)
}

/// `∂rpy / ∂δθ` at `r` for a left perturbation `exp(δθ) R` (3x3). Singular at pitch ±90°
/// (gimbal lock); `None` when the pitch is within 1e-6 rad of it.
pub fn rpy_jacobian(r: &UnitQuaternion<f64>) -> Option<Matrix3<f64>> {
    let (roll, pitch, yaw) = r.euler_angles();
    let _ = roll;
    let cp = pitch.cos();
    if cp.abs() < 1e-6 {
        return None;
    }
    // ω (left, world axes) = E(pitch, yaw) · d(roll, pitch, yaw); invert E analytically.
    // E = [[cy*cp, -sy, 0], [sy*cp, cy, 0], [-sp, 0, 1]].
    let (sy, cy) = yaw.sin_cos();
    let sp = pitch.sin();
    let e = Matrix3::new(cy * cp, -sy, 0.0, sy * cp, cy, 0.0, -sp, 0.0, 1.0);
    e.try_inverse()
}

/// Covariance of (x, y, z, roll, pitch, yaw) from a left-perturbation covariance.
pub fn covariance_to_rpy(pose: &Pose, c: &Cov6) -> Option<Cov6> {
    let j = rpy_jacobian(&pose.rotation)?;
    let mut full = Matrix6::identity();
    full.fixed_view_mut::<3, 3>(3, 3).copy_from(&j);
    Some(symmetrize(&(full * c * full.transpose())))
}

/// Left-perturbation covariance from a (x, y, z, roll, pitch, yaw) covariance.
pub fn covariance_from_rpy(pose: &Pose, c_rpy: &Cov6) -> Option<Cov6> {
    let j = rpy_jacobian(&pose.rotation)?.try_inverse()?;
    let mut full = Matrix6::identity();
    full.fixed_view_mut::<3, 3>(3, 3).copy_from(&j);
    Some(symmetrize(&(full * c_rpy * full.transpose())))
}

/// True when every entry is finite, the matrix is symmetric (to 1e-9 relative) and it has
/// a Cholesky factor (positive definite).
pub fn is_valid_covariance(c: &Cov6) -> bool {
    if c.iter().any(|v| !v.is_finite()) {
        return false;
    }
    let scale = c.diagonal().abs().max().max(1e-300);
    if (c - c.transpose()).abs().max() > 1e-9 * scale {
        return false;
    }
    c.cholesky().is_some()
}

/// Row-major copy, for `shm-schema` messages.
pub fn to_row_major(c: &Cov6) -> [f64; 36] {
    let mut out = [0.0; 36];
    for i in 0..6 {
        for j in 0..6 {
            out[i * 6 + j] = c[(i, j)];
        }
    }
    out
}

/// From a row-major array.
pub fn from_row_major(a: &[f64; 36]) -> Cov6 {
    Cov6::from_row_slice(a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_mm_rpy_deg;

    #[test]
    fn perturb_and_difference_are_inverse() {
        let p = pose_from_mm_rpy_deg([10.0, -20.0, 300.0], [170.0, -30.0, 95.0]);
        let d = Vector6::new(1e-3, -2e-3, 3e-4, 0.01, -0.02, 0.03);
        let q = perturb(&p, &d);
        assert!((difference(&q, &p) - d).norm() < 1e-12);
    }

    #[test]
    fn rpy_jacobian_matches_numeric() {
        let p = pose_from_mm_rpy_deg([0.0; 3], [20.0, -35.0, 150.0]);
        let j = rpy_jacobian(&p.rotation).unwrap();
        let h = 1e-6;
        for k in 0..3 {
            let mut d = Vector6::zeros();
            d[3 + k] = h;
            let a = rpy(&perturb(&p, &d).rotation);
            d[3 + k] = -h;
            let b = rpy(&perturb(&p, &d).rotation);
            let col = (a - b) / (2.0 * h);
            assert!(
                (col - j.column(k)).norm() < 1e-6,
                "column {k}: {col} vs {}",
                j.column(k)
            );
        }
    }
}
