//! The planner's view of a described object: its box, and its grasp candidates each at a
//! roomy and at a narrow jaw opening.

use nalgebra::Vector3;

use crate::planning::frames::Transform;
use crate::planning::{BoxShape, GraspCandidate};

/// Jaw opening beyond the object's width for a grasp (m): 15 mm each side, room for the
/// fingers to pass the object's edges however it was estimated. Not in the cell file: `cell
/// plan` builds its candidates with these too, and a plan must be the one a run makes.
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

    /// A grasp the object's own box forbids (too wide for the jaw, or a finger in the box at
    /// the grasp pose) is refused in every scene: a description shipped with one offers
    /// fewer candidates than it seems to (the bottle's diagonal side grasps did).
    #[test]
    fn every_shipped_grasp_fits_its_own_object_standing_alone_on_the_table() {
        use crate::planning::{
            HandModel, KnownObject, ObstacleRef, RefusalReason, Scene, Workspace, plan,
        };
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../cells/paper.toml");
        let cfg = crate::task_config::TaskConfig::from_cell(
            &crate::cell_file::Cell::load(&path).expect("cells/paper.toml"),
        );
        let t = cfg.table;
        let centre =
            t.robot_from_table * nalgebra::Point3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, 0.0);
        let hand = HandModel::paper_like();
        let mut checked = 0;
        for (file, text) in perception::objects::ALL {
            let d = perception::ObjectDescription::from_toml_str(text).unwrap();
            if d.kind != perception::description::Kind::Object {
                continue;
            }
            for yaw_deg in [0.0_f64, 35.0, 90.0] {
                let shape = super::super::candidates::box_of(&d.shape);
                let object = KnownObject {
                    name: d.name.clone(),
                    storage: d.container.clone(),
                    shape,
                    robot_from_object: nalgebra::Isometry3::from_parts(
                        nalgebra::Translation3::from(centre.coords),
                        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_deg.to_radians()),
                    ),
                    covariance: nalgebra::Matrix6::from_diagonal(&nalgebra::Vector6::new(
                        1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5,
                    )),
                    candidates: super::super::candidates::grasp_candidates(
                        &shape,
                        &d.grasps,
                        hand.max_opening_m,
                    ),
                };
                let scene = Scene {
                    name: file.into(),
                    table: t,
                    objects: vec![object],
                    unseen: Vec::new(),
                    hand: hand.clone(),
                    workspace: Workspace::default(),
                    config: cfg.planner,
                };
                let p = plan(&scene).unwrap();
                for r in &p.objects[0].refused {
                    let own = match &r.reason {
                        RefusalReason::JawOpening { .. } => true,
                        RefusalReason::Collision { obstacle, .. } => {
                            *obstacle == ObstacleRef::Target
                        }
                        _ => false,
                    };
                    assert!(
                        !own,
                        "{file} at yaw {yaw_deg}°: {} refused: {:?}",
                        r.candidate_name, r.reason
                    );
                }
                checked += d.grasps.len();
            }
        }
        assert!(checked >= 3 * 3 * 4, "{checked} grasps checked");
    }
}
