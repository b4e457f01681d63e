//! The obstacle set of one plan, built once: every box posed in the robot frame, inflated
//! by its pose uncertainty, with its bounds for the broad phase and its parry3d shapes
//! for the narrow phase.

use nalgebra::{Matrix3, Point3, Translation3, Vector3};
use parry3d::shape::Cuboid;

use super::frames::{Aabb, Transform, parry_cuboid, to_parry_pose};
use super::scene::{BoxShape, Scene};
use super::types::ObstacleRef;
use super::uncertainty::box_inflation;

/// What an obstacle is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ObstacleKind {
    Table,
    Object(usize),
    Unseen(usize),
}

/// One obstacle box.
#[derive(Debug, Clone)]
pub(crate) struct Obstacle {
    pub kind: ObstacleKind,
    /// `T_robot_box` with the box centred at its origin, in parry form.
    pub pose: parry3d::math::Pose,
    pub inflated: Cuboid,
    pub nominal: Cuboid,
    pub inflation_m: Vector3<f64>,
    /// Bounds of the inflated box.
    pub aabb: Aabb,
    /// Bounds of the nominal box.
    pub nominal_aabb: Aabb,
    /// The box as inflated when it is the object being grasped.
    pub as_target: TargetBox,
    /// Centre, robot frame (m).
    pub center_m: Vector3<f64>,
    /// Box axes in robot axes (columns).
    pub axes: Matrix3<f64>,
    /// Nominal half extents (m).
    pub half_extents_m: Vector3<f64>,
}

/// An object box inflated with the target multiplier.
#[derive(Debug, Clone)]
pub(crate) struct TargetBox {
    pub inflated: Cuboid,
    pub inflation_m: Vector3<f64>,
    pub aabb: Aabb,
}

/// All obstacles: index 0 is the table, 1..=n the objects, then the unseen regions.
#[derive(Debug, Clone)]
pub(crate) struct World {
    pub obstacles: Vec<Obstacle>,
    pub table_from_robot: Transform,
    /// Inflation of the table top (k σ).
    pub table_margin_m: f64,
    pub table_size_m: [f64; 2],
    /// The table's `+z` in robot axes.
    pub table_up_robot: Vector3<f64>,
}

fn posed_box(
    kind: ObstacleKind,
    robot_from_owner: &Transform,
    shape: &BoxShape,
    inflation_m: Vector3<f64>,
    target_inflation_m: Vector3<f64>,
) -> Obstacle {
    let robot_from_box = robot_from_owner * Translation3::from(shape.center_m);
    let rotation: Matrix3<f64> = robot_from_box.rotation.to_rotation_matrix().into_inner();
    let center = robot_from_box.translation.vector;
    let inflated_half = shape.half_extents_m + inflation_m;
    let target_half = shape.half_extents_m + target_inflation_m;
    Obstacle {
        kind,
        pose: to_parry_pose(&robot_from_box),
        inflated: parry_cuboid(&inflated_half),
        nominal: parry_cuboid(&shape.half_extents_m),
        inflation_m,
        aabb: Aabb::of_oriented_box(&center, &rotation, &inflated_half),
        nominal_aabb: Aabb::of_oriented_box(&center, &rotation, &shape.half_extents_m),
        as_target: TargetBox {
            inflated: parry_cuboid(&target_half),
            inflation_m: target_inflation_m,
            aabb: Aabb::of_oriented_box(&center, &rotation, &target_half),
        },
        center_m: center,
        axes: rotation,
        half_extents_m: shape.half_extents_m,
    }
}

impl World {
    pub fn build(scene: &Scene) -> Self {
        let k = scene.config.sigma_multiplier;
        let table_margin_m = k * scene.table.sigma_m;
        let mut obstacles = Vec::with_capacity(1 + scene.objects.len() + scene.unseen.len());
        obstacles.push(posed_box(
            ObstacleKind::Table,
            &scene.table.robot_from_table,
            &scene.table.shape(),
            Vector3::repeat(table_margin_m),
            Vector3::repeat(table_margin_m),
        ));
        for (i, o) in scene.objects.iter().enumerate() {
            // Margins are linear in the multiplier: compute once for k = 1.
            let one_sigma =
                box_inflation(&o.robot_from_object.rotation, &o.shape, &o.covariance, 1.0);
            obstacles.push(posed_box(
                ObstacleKind::Object(i),
                &o.robot_from_object,
                &o.shape,
                one_sigma * k,
                one_sigma * scene.config.target_sigma_multiplier,
            ));
        }
        for (i, u) in scene.unseen.iter().enumerate() {
            obstacles.push(posed_box(
                ObstacleKind::Unseen(i),
                &u.robot_from_region,
                &u.shape,
                Vector3::zeros(),
                Vector3::zeros(),
            ));
        }
        Self {
            obstacles,
            table_from_robot: scene.table.robot_from_table.inverse(),
            table_margin_m,
            table_size_m: scene.table.size_m,
            table_up_robot: scene.table.robot_from_table.rotation * Vector3::z(),
        }
    }

    /// Index in `obstacles` of scene object `i`.
    pub fn object_slot(i: usize) -> usize {
        i + 1
    }

    /// The obstacle as the plan names it, seen from the object being grasped.
    pub fn describe(scene: &Scene, kind: ObstacleKind, target: usize) -> ObstacleRef {
        match kind {
            ObstacleKind::Table => ObstacleRef::Table,
            ObstacleKind::Object(i) if i == target => ObstacleRef::Target,
            ObstacleKind::Object(i) => ObstacleRef::Object {
                index: i,
                name: scene
                    .objects
                    .get(i)
                    .map(|o| o.name.clone())
                    .unwrap_or_default(),
            },
            ObstacleKind::Unseen(i) => ObstacleRef::Unseen {
                index: i,
                name: scene
                    .unseen
                    .get(i)
                    .map(|u| u.name.clone())
                    .unwrap_or_default(),
            },
        }
    }

    /// Height above the table top (table z) of a robot-frame point.
    #[inline]
    pub fn table_height(&self, p: &Vector3<f64>) -> f64 {
        (self.table_from_robot * Point3::from(*p)).z
    }
}
