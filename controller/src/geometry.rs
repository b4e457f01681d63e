//! Conversions between the wire [`Pose`] and nalgebra, and small pose arithmetic.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use shm_schema::Pose;

/// `T_a_b` as an nalgebra isometry (the quaternion is renormalised).
pub fn to_isometry(pose: &Pose) -> Isometry3<f64> {
    let [x, y, z, w] = pose.rotation_xyzw;
    let [tx, ty, tz] = pose.translation_m;
    Isometry3::from_parts(
        Translation3::new(tx, ty, tz),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

/// The wire form of an isometry.
pub fn from_isometry(iso: &Isometry3<f64>) -> Pose {
    let q = iso.rotation.quaternion();
    let t = iso.translation.vector;
    Pose {
        translation_m: [t.x, t.y, t.z],
        rotation_xyzw: [q.i, q.j, q.k, q.w],
    }
}

pub fn translation(pose: &Pose) -> Vector3<f64> {
    Vector3::from(pose.translation_m)
}

/// Interpolates `from → to` at fraction `s ∈ [0, 1]`: linear in translation, slerp in
/// rotation (the shorter way).
pub fn interpolate(from: &Isometry3<f64>, to: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let s = s.clamp(0.0, 1.0);
    let t = from.translation.vector.lerp(&to.translation.vector, s);
    let r = from
        .rotation
        .try_slerp(&to.rotation, s, 1e-9)
        .unwrap_or(to.rotation);
    Isometry3::from_parts(Translation3::from(t), r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn wire_round_trip_and_inverse(
            x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0,
            r in -3.0f64..3.0, p in -1.5f64..1.5, yaw in -3.0f64..3.0,
        ) {
            let robot_from_hand = Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_euler_angles(r, p, yaw),
            );
            let back = to_isometry(&from_isometry(&robot_from_hand));
            prop_assert!((back.translation.vector - robot_from_hand.translation.vector).norm() < 1e-12);
            prop_assert!(back.rotation.angle_to(&robot_from_hand.rotation) < 1e-9);
            let hand_from_robot = robot_from_hand.inverse();
            let identity = robot_from_hand * hand_from_robot;
            prop_assert!(identity.translation.vector.norm() < 1e-9);
            prop_assert!(identity.rotation.angle() < 1e-9);
        }
    }

    #[test]
    fn interpolation_hits_the_ends_and_the_middle() {
        let a = Isometry3::translation(0.0, 0.0, 0.0);
        let b = Isometry3::from_parts(
            Translation3::new(0.2, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 1.0),
        );
        assert!((interpolate(&a, &b, 0.0).translation.vector).norm() < 1e-12);
        let mid = interpolate(&a, &b, 0.5);
        assert!((mid.translation.x - 0.1).abs() < 1e-12);
        assert!((mid.rotation.angle() - 0.5).abs() < 1e-9);
        assert!(interpolate(&a, &b, 2.0).rotation.angle_to(&b.rotation) < 1e-12);
    }
}
