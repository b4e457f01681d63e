//! The planner's view of a described object: its box, and its grasp candidates each at a
//! roomy and at a narrow jaw opening.

use nalgebra::Vector3;

use crate::planning::frames::Transform;
use crate::planning::{BoxShape, GraspCandidate};

/// Jaw opening beyond the object's width for a grasp (m): 15 mm each side, room for the
/// fingers to pass the object's edges however it was estimated.
pub(crate) const JAW_ROOM_M: f64 = 0.030;
/// The narrow opening beyond the object's width (m), for a grasp between close neighbours:
/// 10 mm each side, still many times the worst position error of the demo runs (≈ 1 mm).
pub(crate) const JAW_ROOM_NARROW_M: f64 = 0.020;

/// The box of a description's shape (object frame).
pub fn box_of(shape: &perception::description::BoxShape) -> BoxShape {
    let min = Vector3::from(shape.min);
    let max = Vector3::from(shape.max);
    BoxShape {
        center_m: (min + max) / 2.0,
        half_extents_m: (max - min) / 2.0,
    }
}

/// Every grasp of a description at the roomy opening first; then, for the tight spots where
/// a finger would meet a neighbour, each again at the narrow one (the planner keeps the
/// user's order within a coverage class, so a narrow one is taken only where it is better
/// covered or the roomy ones are refused).
pub fn grasp_candidates(
    shape: &BoxShape,
    grasps: &[Transform],
    max_opening_m: f64,
) -> Vec<GraspCandidate> {
    [(JAW_ROOM_M, ""), (JAW_ROOM_NARROW_M, " narrow")]
        .iter()
        .flat_map(|&(room, tag)| {
            grasps.iter().enumerate().map(move |(k, g)| GraspCandidate {
                name: format!("grasp {k}{tag}"),
                object_from_hand: *g,
                jaw_opening_m: jaw_opening(shape, g, room, max_opening_m),
            })
        })
        .collect()
}

/// The width of `shape` across the jaw of a hand at `object_from_hand`: the opening of
/// jaws closed on it.
pub(crate) fn width_across_jaw(shape: &BoxShape, object_from_hand: &Transform) -> f64 {
    let jaw = object_from_hand.rotation * Vector3::y();
    2.0 * (0..3)
        .map(|k| jaw[k].abs() * shape.half_extents_m[k])
        .sum::<f64>()
}

/// The jaw opening for grasping `shape` at `object_from_hand`: its width across the jaw and
/// `room_m`, at most `max_m` — unless even the narrow room does not fit: then the width the
/// grasp needs, which the planner refuses for what it is (too wide for the jaw) rather than
/// as a finger meeting the object at a capped opening.
fn jaw_opening(shape: &BoxShape, object_from_hand: &Transform, room_m: f64, max_m: f64) -> f64 {
    let width = width_across_jaw(shape, object_from_hand);
    if width + JAW_ROOM_NARROW_M.min(room_m) > max_m {
        width + room_m
    } else {
        (width + room_m).min(max_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn jaw_opening_is_the_width_across_the_jaw_plus_margin_within_the_hands() {
        let shape = BoxShape {
            center_m: Vector3::zeros(),
            half_extents_m: Vector3::new(0.03, 0.02, 0.1),
        };
        let straight = Transform::identity();
        assert!((jaw_opening(&shape, &straight, JAW_ROOM_M, 0.1) - 0.07).abs() < 1e-9);
        let turned = Transform::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        assert!((jaw_opening(&shape, &turned, JAW_ROOM_M, 0.1) - 0.09).abs() < 1e-9);
        // Less room than asked, but at least the narrow room: the hand's widest.
        assert!((jaw_opening(&shape, &turned, JAW_ROOM_M, 0.085) - 0.085).abs() < 1e-9);
        // Not even the narrow room: what the grasp needs, for the planner to refuse.
        assert!((jaw_opening(&shape, &turned, JAW_ROOM_M, 0.075) - 0.09).abs() < 1e-9);
        assert!((jaw_opening(&shape, &turned, JAW_ROOM_NARROW_M, 0.075) - 0.08).abs() < 1e-9);
    }

    #[test]
    fn candidates_are_every_grasp_roomy_then_narrow() {
        let shape = BoxShape {
            center_m: Vector3::zeros(),
            half_extents_m: Vector3::new(0.03, 0.02, 0.1),
        };
        let grasps = [Transform::identity(), Transform::identity()];
        let c = grasp_candidates(&shape, &grasps, 0.1);
        let names: Vec<&str> = c.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            ["grasp 0", "grasp 1", "grasp 0 narrow", "grasp 1 narrow"]
        );
        assert!((c[0].jaw_opening_m - 0.07).abs() < 1e-9);
        assert!((c[2].jaw_opening_m - 0.06).abs() < 1e-9);
    }
}
