//! Rigid bodies as parry3d cuboids, and the nalgebra ↔ parry3d (glam, f32) boundary.
//!
//! Every body in the world is a box: an object's box from its description, the table top,
//! a container's floor and four walls, the hand's palm and fingers. Poses are kept in f64
//! (nalgebra) and converted once per pose change; f32 costs ~0.1 µm at 1 m.

use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use parry3d::query::{Ray, RayCast, contact, intersection_test};
use parry3d::shape::Cuboid;
use perception::description::BoxShape;
use perception::geometry::Pose;

/// parry3d's pose from ours (through glamx's nalgebra conversion).
pub(crate) fn to_parry(p: &Pose) -> parry3d::math::Pose {
    let single: Isometry3<f32> = p.cast::<f32>();
    let mut pose: parry3d::math::Pose = single.into();
    pose.rotation = pose.rotation.normalize();
    pose
}

/// parry3d's vector from ours.
pub(crate) fn pvec(v: &Vector3<f64>) -> parry3d::math::Vector {
    parry3d::math::Vector::new(v.x as f32, v.y as f32, v.z as f32)
}

/// Our vector from parry3d's.
pub(crate) fn from_pvec(v: parry3d::math::Vector) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

/// A box body posed in the robot frame (the pose of its centre; axes = the box's axes).
#[derive(Debug, Clone)]
pub(crate) struct Body {
    pub cuboid: Cuboid,
    pub half_extents_m: Vector3<f64>,
    pub robot_from_center: Pose,
    pub parry_pose: parry3d::math::Pose,
    /// Radius of the bounding sphere about the centre.
    pub radius_m: f64,
}

impl Body {
    pub fn new(robot_from_center: Pose, half_extents_m: Vector3<f64>) -> Body {
        let h = half_extents_m.map(|v| v.max(1e-5));
        Body {
            cuboid: Cuboid::new(pvec(&h)),
            half_extents_m: h,
            robot_from_center,
            parry_pose: to_parry(&robot_from_center),
            radius_m: h.norm(),
        }
    }

    /// The box of a description (`shape` in the object frame) at `robot_from_object`.
    pub fn of_object(robot_from_object: &Pose, shape: &BoxShape) -> Body {
        let (c, h) = box_center_half(shape);
        Body::new(robot_from_object * Translation3::from(c), h)
    }

    pub fn set_pose(&mut self, robot_from_center: Pose) {
        self.robot_from_center = robot_from_center;
        self.parry_pose = to_parry(&robot_from_center);
    }

    pub fn center(&self) -> Vector3<f64> {
        self.robot_from_center.translation.vector
    }

    /// Could the two bodies touch (bounding spheres, with `margin`)?
    pub fn near(&self, other: &Body, margin: f64) -> bool {
        (self.center() - other.center()).norm() <= self.radius_m + other.radius_m + margin
    }

    /// Penetration depth and a contact point (robot frame) when the boxes overlap by more
    /// than `tolerance_m`.
    pub fn penetration(&self, other: &Body, tolerance_m: f64) -> Option<(f64, Vector3<f64>)> {
        if !self.near(other, 0.0) {
            return None;
        }
        let hit = intersection_test(
            &self.parry_pose,
            &self.cuboid,
            &other.parry_pose,
            &other.cuboid,
        )
        .map(|r| r.intersecting)
        .unwrap_or(false);
        if !hit {
            return None;
        }
        let c = contact(
            &self.parry_pose,
            &self.cuboid,
            &other.parry_pose,
            &other.cuboid,
            0.0,
        )
        .ok()
        .flatten()?;
        let depth = -(c.dist as f64);
        if depth <= tolerance_m {
            return None;
        }
        Some((depth, (from_pvec(c.point1) + from_pvec(c.point2)) / 2.0))
    }

    /// Separation distance (0 when touching or overlapping). By GJK: parry3d 0.31.1's
    /// dedicated cuboid–cuboid `distance` is wrong for some poses (47 mm instead of 6.3 mm
    /// in `distance_is_symmetric`, depending on the argument order).
    pub fn distance(&self, other: &Body) -> f64 {
        let pos12 = self.parry_pose.inv_mul(&other.parry_pose);
        parry3d::query::details::distance_support_map_support_map(
            &pos12,
            &self.cuboid,
            &other.cuboid,
        ) as f64
    }

    /// Distance along a unit ray from `origin` to the box surface, within `max_m`; 0 when
    /// the origin is inside.
    pub fn ray(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, max_m: f64) -> Option<f64> {
        // Broad phase: the ray's closest approach to the bounding sphere.
        let oc = self.center() - origin;
        let along = oc.dot(dir);
        if along < -self.radius_m || along > max_m + self.radius_m {
            return None;
        }
        let closest = (oc - dir * along.clamp(0.0, max_m)).norm();
        if closest > self.radius_m + 1e-6 {
            return None;
        }
        let ray = Ray::new(pvec(origin), pvec(dir));
        self.cuboid
            .cast_ray(&self.parry_pose, &ray, max_m as f32, true)
            .map(|t| t as f64)
    }

    /// The eight corners in the robot frame.
    pub fn corners(&self) -> [Vector3<f64>; 8] {
        let h = self.half_extents_m;
        let mut out = [Vector3::zeros(); 8];
        for (i, o) in out.iter_mut().enumerate() {
            let l = Vector3::new(
                if i & 1 == 0 { -h.x } else { h.x },
                if i & 2 == 0 { -h.y } else { h.y },
                if i & 4 == 0 { -h.z } else { h.z },
            );
            *o = (self.robot_from_center * Point3::from(l)).coords;
        }
        out
    }
}

/// Centre and half extents of a description box.
pub(crate) fn box_center_half(shape: &BoxShape) -> (Vector3<f64>, Vector3<f64>) {
    let min = Vector3::from(shape.min);
    let max = Vector3::from(shape.max);
    ((min + max) / 2.0, (max - min) / 2.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn penetration_distance_ray() {
        let a = Body::new(Pose::identity(), Vector3::new(0.05, 0.05, 0.05));
        let b = Body::new(
            Pose::from_parts(
                Translation3::new(0.095, 0.0, 0.0),
                UnitQuaternion::identity(),
            ),
            Vector3::new(0.05, 0.05, 0.05),
        );
        let (d, p) = a.penetration(&b, 0.0).unwrap();
        assert!((d - 0.005).abs() < 1e-4, "{d}");
        assert!((p.x - 0.0475).abs() < 3e-3, "{p:?}");
        assert!(a.penetration(&b, 0.01).is_none());
        let c = Body::new(
            Pose::from_parts(
                Translation3::new(0.13, 0.0, 0.0),
                UnitQuaternion::identity(),
            ),
            Vector3::new(0.05, 0.05, 0.05),
        );
        assert!((a.distance(&c) - 0.03).abs() < 1e-5);
        let t = a
            .ray(&Vector3::new(-0.2, 0.0, 0.0), &Vector3::x(), 1.0)
            .unwrap();
        assert!((t - 0.15).abs() < 1e-5);
        assert!(
            a.ray(&Vector3::new(-0.2, 0.0, 0.0), &Vector3::x(), 0.1)
                .is_none()
        );
        assert!(
            a.ray(&Vector3::new(-0.2, 0.2, 0.0), &Vector3::x(), 1.0)
                .is_none()
        );
        assert_eq!(a.ray(&Vector3::zeros(), &Vector3::x(), 1.0), Some(0.0));
        assert_eq!(a.distance(&b), 0.0);
    }

    #[test]
    fn distance_is_symmetric() {
        // Two boxes of a random scene where parry3d's cuboid–cuboid distance said 47 mm
        // one way round; the truth (2-D, by hand) is 6.307 mm.
        use nalgebra::Quaternion;
        let q = |w: f64, z: f64| UnitQuaternion::from_quaternion(Quaternion::new(w, 0.0, 0.0, z));
        let a = Body::new(
            Pose::from_parts(
                Translation3::new(0.7042731753617528, -0.08929921559379969, 0.03),
                q(0.9948682350809891, 0.1011790236503485),
            ),
            Vector3::new(0.09, 0.03, 0.03),
        );
        let b = Body::new(
            Pose::from_parts(
                Translation3::new(0.6656582630233763, -0.02071309819178671, 0.0525),
                q(0.9165788967506169, 0.39985388085077017),
            ),
            Vector3::new(0.035, 0.0225, 0.0525),
        );
        for d in [a.distance(&b), b.distance(&a)] {
            assert!((d - 0.0063071).abs() < 2e-5, "{d}");
        }
    }
}
