//! Small geometry helpers shared by the mark code: pose conversions at the edges
//! (millimetres, degrees, roll-pitch-yaw) and pose error measures.
//!
//! Convention: `T_a_b` / `a_from_b` maps b-coordinates into a. Roll-pitch-yaw is
//! `R = Rz(yaw) * Ry(pitch) * Rx(roll)` (nalgebra's `from_euler_angles(roll, pitch, yaw)`).

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `a_from_b`.
pub type Pose = Isometry3<f64>;

/// Build a pose from a translation in millimetres and roll-pitch-yaw in degrees.
pub fn pose_from_mm_rpy_deg(translation_mm: [f64; 3], rpy_deg: [f64; 3]) -> Pose {
    let t = Vector3::from(translation_mm) * 1e-3;
    let r = UnitQuaternion::from_euler_angles(
        rpy_deg[0].to_radians(),
        rpy_deg[1].to_radians(),
        rpy_deg[2].to_radians(),
    );
    Isometry3::from_parts(Translation3::from(t), r)
}

/// A camera at `eye` looking at `target`: camera `z` along the line of sight, image `x`
/// horizontal (perpendicular to robot `z`), image `y` pointing down in the world. Looking
/// straight down, image `x` is robot `x`.
pub fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Pose {
    let z = (target - eye)
        .try_normalize(1e-12)
        .unwrap_or_else(Vector3::z);
    let x = z
        .cross(&Vector3::z())
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::x);
    let y = z.cross(&x);
    let r = Rotation3::from_basis_unchecked(&[x, y, z]);
    Isometry3::from_parts(
        Translation3::from(*eye),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Translation in millimetres.
pub fn translation_mm(pose: &Pose) -> [f64; 3] {
    let t = pose.translation.vector * 1e3;
    [t.x, t.y, t.z]
}

/// Roll-pitch-yaw in degrees.
pub fn rpy_deg(pose: &Pose) -> [f64; 3] {
    let (r, p, y) = pose.rotation.euler_angles();
    [r.to_degrees(), p.to_degrees(), y.to_degrees()]
}

/// Row-major 3x3 rotation matrix.
pub fn rotation_rows(pose: &Pose) -> [[f64; 3]; 3] {
    let m = pose.rotation.to_rotation_matrix();
    let m = m.matrix();
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

/// Translation error (m) and rotation error (rad) between two poses of the same thing.
pub fn pose_error(estimate: &Pose, truth: &Pose) -> (f64, f64) {
    let dt = (estimate.translation.vector - truth.translation.vector).norm();
    let dr = (truth.rotation.inverse() * estimate.rotation).angle();
    (dt, dr)
}

/// Rotation taking unit vector `a` onto unit vector `b` (smallest angle).
pub fn rotation_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Rotation3<f64> {
    Rotation3::rotation_between(a, b).unwrap_or_else(|| {
        // Opposite vectors: rotate by pi about any axis perpendicular to a.
        let axis = if a.x.abs() < 0.9 {
            a.cross(&Vector3::x())
        } else {
            a.cross(&Vector3::y())
        };
        Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), std::f64::consts::PI)
    })
}

/// Angle between the mark normal (+z of the mark) and the direction from the mark to the
/// camera: 0 when the camera looks straight at the printed face.
pub fn view_angle(camera_from_mark: &Pose) -> f64 {
    let n = camera_from_mark.rotation * Vector3::z();
    let to_camera = -camera_from_mark.translation.vector;
    let c = n.dot(&to_camera) / to_camera.norm().max(1e-12);
    c.clamp(-1.0, 1.0).acos()
}
