//! Is a hand pose (or the straight move to it) clear of the objects the cell knows? The
//! planner checks approaches; the supervisor checks its own moves with this: measuring
//! views and the descents from the safe height, against the fused boxes so far.

use nalgebra::Vector3;
use parry3d::query::intersection_test;

use crate::planning::frames::{Transform, parry_cuboid, to_parry_pose};
use crate::planning::{BoxShape, HandModel};

/// A known box: `T_robot_object` and its box in the object frame.
#[derive(Debug, Clone, Copy)]
pub struct KnownBox {
    pub robot_from_object: Transform,
    pub shape: BoxShape,
}

/// True when no hand box at `robot_from_hand` (jaw `opening_m`) comes within `margin_m` of
/// a known box.
pub fn hand_clear(
    hand: &HandModel,
    opening_m: f64,
    robot_from_hand: &Transform,
    obstacles: &[KnownBox],
    margin_m: f64,
) -> bool {
    let boxes = hand.boxes(opening_m);
    obstacles.iter().all(|o| {
        let grown = parry_cuboid(&(o.shape.half_extents_m + Vector3::repeat(margin_m)));
        let pose = to_parry_pose(
            &(o.robot_from_object
                * Transform::translation(
                    o.shape.center_m.x,
                    o.shape.center_m.y,
                    o.shape.center_m.z,
                )),
        );
        boxes.iter().all(|b| {
            let hand_pose = to_parry_pose(
                &(robot_from_hand
                    * Transform::translation(b.center_m.x, b.center_m.y, b.center_m.z)),
            );
            !intersection_test(&hand_pose, &parry_cuboid(&b.half_extents_m), &pose, &grown)
                .map(|r| r.intersecting)
                .unwrap_or(true)
        })
    })
}

/// True when the straight move `from` → `to` (translation and rotation interpolated, as the
/// controller does) keeps the hand clear, sampled every `step_m`.
pub fn path_clear(
    hand: &HandModel,
    opening_m: f64,
    from: &Transform,
    to: &Transform,
    obstacles: &[KnownBox],
    margin_m: f64,
    step_m: f64,
) -> bool {
    let length = (to.translation.vector - from.translation.vector).norm()
        + 0.1 * from.rotation.angle_to(&to.rotation);
    let steps = ((length / step_m.max(1e-3)).ceil() as usize).clamp(1, 1000);
    (0..=steps).all(|k| {
        let s = k as f64 / steps as f64;
        let p = from.lerp_slerp(to, s);
        hand_clear(hand, opening_m, &p, obstacles, margin_m)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_at(x: f64) -> KnownBox {
        KnownBox {
            robot_from_object: Transform::translation(x, 0.0, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, 0.05),
                half_extents_m: Vector3::repeat(0.05),
            },
        }
    }

    #[test]
    fn a_hand_inside_a_box_is_not_clear_and_far_away_it_is() {
        let hand = HandModel::paper_like();
        let obstacles = [cube_at(0.5)];
        let inside = Transform::translation(0.5, 0.0, 0.05);
        let far = Transform::translation(0.5, 0.0, 0.6);
        assert!(!hand_clear(&hand, 0.05, &inside, &obstacles, 0.01));
        assert!(hand_clear(&hand, 0.05, &far, &obstacles, 0.01));
    }

    #[test]
    fn a_path_through_a_box_is_caught_between_clear_ends() {
        let hand = HandModel::paper_like();
        let obstacles = [cube_at(0.5)];
        let a = Transform::translation(0.2, 0.0, 0.05);
        let b = Transform::translation(0.8, 0.0, 0.05);
        assert!(hand_clear(&hand, 0.05, &a, &obstacles, 0.01));
        assert!(hand_clear(&hand, 0.05, &b, &obstacles, 0.01));
        assert!(!path_clear(&hand, 0.05, &a, &b, &obstacles, 0.01, 0.01));
    }
}
