//! Rigid transforms, the conversions at the library boundaries, and axis-aligned bounds.
//!
//! Inside planning every pose is an `Isometry3<f64>` named `a_from_b` (it maps b-coordinates
//! into a). parry3d 0.31 is glam-based and single precision; `to_parry_pose` converts at
//! that boundary through glamx's nalgebra conversions, and [`shm_pose_from_transform`] /
//! [`transform_from_shm_pose`] convert to and from the shared-memory [`shm_schema::Pose`].

use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

/// A rigid transform `T_a_b` in metres.
pub type Transform = Isometry3<f64>;

/// Builds `T_a_b` from a translation (m) and roll-pitch-yaw (rad, `R = Rz(yaw) Ry(pitch) Rx(roll)`).
pub fn transform_from_translation_rpy(translation_m: [f64; 3], rpy_rad: [f64; 3]) -> Transform {
    Isometry3::from_parts(
        Translation3::new(translation_m[0], translation_m[1], translation_m[2]),
        UnitQuaternion::from_euler_angles(rpy_rad[0], rpy_rad[1], rpy_rad[2]),
    )
}

/// Roll-pitch-yaw (rad) of a transform's rotation, the inverse of the convention of
/// [`transform_from_translation_rpy`].
pub fn rpy_from_transform(transform: &Transform) -> [f64; 3] {
    let (roll, pitch, yaw) = transform.rotation.euler_angles();
    [roll, pitch, yaw]
}

/// Reads a shared-memory pose; `None` when it is not finite or its quaternion is not unit.
pub fn transform_from_shm_pose(pose: &shm_schema::Pose) -> Option<Transform> {
    if !pose.is_valid() {
        return None;
    }
    let [x, y, z, w] = pose.rotation_xyzw;
    let [tx, ty, tz] = pose.translation_m;
    Some(Isometry3::from_parts(
        Translation3::new(tx, ty, tz),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    ))
}

/// Writes a transform as a shared-memory pose (translation in m, quaternion `[x, y, z, w]`).
pub fn shm_pose_from_transform(transform: &Transform) -> shm_schema::Pose {
    let q = transform.rotation.quaternion();
    let t = transform.translation.vector;
    shm_schema::Pose {
        translation_m: [t.x, t.y, t.z],
        rotation_xyzw: [q.i, q.j, q.k, q.w],
    }
}

/// A pose as it appears in the plan output: the same numbers as [`shm_schema::Pose`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseRecord {
    /// Translation in metres.
    pub translation_m: [f64; 3],
    /// Unit quaternion `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
}

impl PoseRecord {
    /// The record of a transform.
    pub fn from_transform(transform: &Transform) -> Self {
        let pose = shm_pose_from_transform(transform);
        Self {
            translation_m: pose.translation_m,
            rotation_xyzw: pose.rotation_xyzw,
        }
    }

    /// The shared-memory pose with the same numbers.
    pub fn to_shm(&self) -> shm_schema::Pose {
        shm_schema::Pose {
            translation_m: self.translation_m,
            rotation_xyzw: self.rotation_xyzw,
        }
    }

    /// Back to a transform (`None` if the record was edited into an invalid pose).
    pub fn to_transform(&self) -> Option<Transform> {
        transform_from_shm_pose(&self.to_shm())
    }
}

/// Converts to parry3d's single-precision glam pose (through glamx's nalgebra conversion).
pub(crate) fn to_parry_pose(transform: &Transform) -> parry3d::math::Pose {
    let single: Isometry3<f32> = transform.cast::<f32>();
    let mut pose: parry3d::math::Pose = single.into();
    pose.rotation = pose.rotation.normalize();
    pose
}

/// Converts a vector to parry3d's single-precision glam vector.
pub(crate) fn to_parry_vector(v: &Vector3<f64>) -> parry3d::math::Vector {
    parry3d::math::Vector::new(v.x as f32, v.y as f32, v.z as f32)
}

/// Converts parry3d's single-precision half extents to a parry cuboid.
pub(crate) fn parry_cuboid(half_extents_m: &Vector3<f64>) -> parry3d::shape::Cuboid {
    parry3d::shape::Cuboid::new(to_parry_vector(half_extents_m))
}

/// An axis-aligned box in some frame (the robot frame unless stated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Smallest corner.
    pub min: Vector3<f64>,
    /// Largest corner.
    pub max: Vector3<f64>,
}

impl Aabb {
    /// Bounds of an oriented box with centre `center`, axes the columns of `rotation` and
    /// half extents `half_extents` (all in the bounding frame).
    pub fn of_oriented_box(
        center: &Vector3<f64>,
        rotation: &Matrix3<f64>,
        half_extents: &Vector3<f64>,
    ) -> Self {
        let extent = rotation.abs() * half_extents;
        Self {
            min: center - extent,
            max: center + extent,
        }
    }

    /// The smallest box holding both.
    pub fn union(&self, other: &Aabb) -> Self {
        Self {
            min: self.min.inf(&other.min),
            max: self.max.sup(&other.max),
        }
    }

    /// True when the two boxes overlap (touching counts).
    #[inline]
    pub fn intersects(&self, other: &Aabb) -> bool {
        self.min.x <= other.max.x
            && other.min.x <= self.max.x
            && self.min.y <= other.max.y
            && other.min.y <= self.max.y
            && self.min.z <= other.max.z
            && other.min.z <= self.max.z
    }

    /// Grown by `margin` on every side.
    pub fn expanded(&self, margin: f64) -> Self {
        let m = Vector3::repeat(margin);
        Self {
            min: self.min - m,
            max: self.max + m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpy_round_trip() {
        let t = transform_from_translation_rpy([0.1, -0.2, 0.3], [0.3, -0.4, 1.2]);
        let rpy = rpy_from_transform(&t);
        let back = transform_from_translation_rpy([0.1, -0.2, 0.3], rpy);
        assert!((t.to_homogeneous() - back.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn parry_pose_keeps_the_numbers() {
        let t = transform_from_translation_rpy([0.5, -0.25, 0.125], [0.0, 0.0, 0.5]);
        let p = to_parry_pose(&t);
        let probe = p * parry3d::math::Vector::new(0.1, 0.0, 0.0);
        let expected = t * nalgebra::Point3::new(0.1, 0.0, 0.0);
        assert!((probe.x as f64 - expected.x).abs() < 1e-6);
        assert!((probe.y as f64 - expected.y).abs() < 1e-6);
        assert!((probe.z as f64 - expected.z).abs() < 1e-6);
    }

    #[test]
    fn invalid_shm_pose_is_refused() {
        let mut p = shm_schema::Pose::IDENTITY;
        p.rotation_xyzw = [0.0, 0.0, 0.0, 3.0];
        assert!(transform_from_shm_pose(&p).is_none());
    }

    #[test]
    fn aabb_of_rotated_box() {
        let r = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_4)
            .to_rotation_matrix()
            .into_inner();
        let b = Aabb::of_oriented_box(&Vector3::zeros(), &r, &Vector3::new(1.0, 1.0, 1.0));
        assert!((b.max.x - std::f64::consts::SQRT_2).abs() < 1e-12);
        assert!((b.max.z - 1.0).abs() < 1e-12);
    }
}
