//! Grasp-candidate checks (paper §4.3): jaw opening, the arm's workspace, and the hand's
//! three boxes against every obstacle box along the whole approach.
//!
//! Broad phase: the bounds of each hand box swept from the standoff to the grasp pose
//! against each obstacle's bounds (and, for the table, the lowest point of the hand box
//! against the table top). Narrow phase (parry3d, single precision): an intersection test
//! at the grasp pose, then a shape cast from the standoff along the approach. No
//! allocation happens here.

use nalgebra::{Matrix3, Point3, Translation3, Vector3};
use parry3d::query::{ShapeCastOptions, cast_shapes, intersection_test};
use parry3d::shape::Cuboid;

use super::frames::{Aabb, Transform, parry_cuboid, to_parry_pose, to_parry_vector};
use super::hand::HandPart;
use super::scene::{GraspCandidate, Scene};
use super::types::{PathPoint, RefusalReason, WorkspaceLimit};
use super::world::{Obstacle, ObstacleKind, World};

/// Poses of a candidate that passed every check.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CandidateGeometry {
    pub robot_from_hand_grasp: Transform,
    pub robot_from_hand_standoff: Transform,
    /// Standoff → grasp, robot frame (m).
    pub motion_m: Vector3<f64>,
}

impl CandidateGeometry {
    pub fn new(scene: &Scene, object: usize, candidate: &GraspCandidate) -> Option<Self> {
        let robot_from_object = scene.objects.get(object)?.robot_from_object;
        let robot_from_hand_grasp = robot_from_object * candidate.object_from_hand;
        let approach_dir = robot_from_hand_grasp.rotation * Vector3::z();
        let motion_m = approach_dir * scene.config.standoff_m;
        let robot_from_hand_standoff = Translation3::from(-motion_m) * robot_from_hand_grasp;
        Some(Self {
            robot_from_hand_grasp,
            robot_from_hand_standoff,
            motion_m,
        })
    }

    /// Hand origin (TCP) at `fraction` of the approach, robot frame.
    pub fn hand_origin_at(&self, fraction: f64) -> Vector3<f64> {
        self.robot_from_hand_standoff.translation.vector + self.motion_m * fraction
    }
}

struct HandBoxPose {
    part: HandPart,
    cuboid: Cuboid,
    at_grasp: parry3d::math::Pose,
    at_standoff: parry3d::math::Pose,
    swept: Aabb,
    /// Lowest point above the table top over the approach (m).
    lowest_above_table_m: f64,
}

fn check_workspace(scene: &Scene, geom: &CandidateGeometry) -> Result<(), RefusalReason> {
    let ws = &scene.workspace;
    let down_angle = {
        let dir = geom.motion_m.normalize();
        (-dir.z).clamp(-1.0, 1.0).acos()
    };
    if down_angle > ws.max_tilt_rad {
        return Err(RefusalReason::Workspace {
            limit: WorkspaceLimit::Tilt,
            at: PathPoint::Grasp,
            value: down_angle,
            bound: ws.max_tilt_rad,
        });
    }
    let ends = [
        (
            PathPoint::Standoff,
            geom.robot_from_hand_standoff.translation.vector,
        ),
        (
            PathPoint::Grasp,
            geom.robot_from_hand_grasp.translation.vector,
        ),
    ];
    for (at, p) in ends {
        let reach = p.norm();
        if reach > ws.reach_max_m {
            return Err(RefusalReason::Workspace {
                limit: WorkspaceLimit::ReachMax,
                at,
                value: reach,
                bound: ws.reach_max_m,
            });
        }
        if p.z < ws.z_min_m {
            return Err(RefusalReason::Workspace {
                limit: WorkspaceLimit::ZMin,
                at,
                value: p.z,
                bound: ws.z_min_m,
            });
        }
        if p.z > ws.z_max_m {
            return Err(RefusalReason::Workspace {
                limit: WorkspaceLimit::ZMax,
                at,
                value: p.z,
                bound: ws.z_max_m,
            });
        }
    }
    // Closest point of the straight approach to the robot origin.
    let start = geom.robot_from_hand_standoff.translation.vector;
    let m = geom.motion_m;
    let t = (-start.dot(&m) / m.norm_squared()).clamp(0.0, 1.0);
    let closest = (start + m * t).norm();
    if closest < ws.reach_min_m {
        return Err(RefusalReason::Workspace {
            limit: WorkspaceLimit::ReachMin,
            at: PathPoint::from_fraction(t),
            value: closest,
            bound: ws.reach_min_m,
        });
    }
    Ok(())
}

/// Outcome of the narrow phase for one hand box against one obstacle shape.
fn narrow_phase(
    hand: &HandBoxPose,
    motion: parry3d::math::Vector,
    obstacle_pose: &parry3d::math::Pose,
    obstacle: &Cuboid,
) -> Option<f64> {
    let at_grasp = intersection_test(&hand.at_grasp, &hand.cuboid, obstacle_pose, obstacle)
        .map(|r| r.intersecting)
        .unwrap_or(true);
    if at_grasp {
        return Some(1.0);
    }
    let options = ShapeCastOptions {
        max_time_of_impact: 1.0,
        target_distance: 0.0,
        stop_at_penetration: true,
        compute_impact_geometry_on_penetration: false,
    };
    match cast_shapes(
        &hand.at_standoff,
        motion,
        &hand.cuboid,
        obstacle_pose,
        parry3d::math::Vector::ZERO,
        obstacle,
        options,
    ) {
        Ok(Some(hit)) => Some(f64::from(hit.time_of_impact).clamp(0.0, 1.0)),
        Ok(None) => None,
        // Cuboid pairs are always supported; refuse rather than guess if one is not.
        Err(_) => Some(0.0),
    }
}

/// `Ok(geometry)` when the candidate is free; the first reason found otherwise.
pub(crate) fn check_candidate(
    scene: &Scene,
    world: &World,
    object: usize,
    candidate: &GraspCandidate,
) -> Result<CandidateGeometry, RefusalReason> {
    if candidate.jaw_opening_m > scene.hand.max_opening_m {
        return Err(RefusalReason::JawOpening {
            opening_m: candidate.jaw_opening_m,
            max_m: scene.hand.max_opening_m,
        });
    }
    let Some(geom) = CandidateGeometry::new(scene, object, candidate) else {
        return Err(RefusalReason::JawOpening {
            opening_m: candidate.jaw_opening_m,
            max_m: scene.hand.max_opening_m,
        });
    };
    check_workspace(scene, &geom)?;

    let rotation: Matrix3<f64> = geom
        .robot_from_hand_grasp
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let up = world.table_up_robot;
    let boxes = scene.hand.boxes(candidate.jaw_opening_m).map(|b| {
        let grasp_center = (geom.robot_from_hand_grasp * Point3::from(b.center_m)).coords;
        let standoff_center = grasp_center - geom.motion_m;
        let at_grasp_aabb = Aabb::of_oriented_box(&grasp_center, &rotation, &b.half_extents_m);
        let at_standoff_aabb =
            Aabb::of_oriented_box(&standoff_center, &rotation, &b.half_extents_m);
        let half_height: f64 = (0..3)
            .map(|j| rotation.column(j).dot(&up).abs() * b.half_extents_m[j])
            .sum();
        let lowest = world
            .table_height(&grasp_center)
            .min(world.table_height(&standoff_center))
            - half_height;
        let grasp_pose = Transform::from_parts(
            Translation3::from(grasp_center),
            geom.robot_from_hand_grasp.rotation,
        );
        let standoff_pose = Transform::from_parts(
            Translation3::from(standoff_center),
            geom.robot_from_hand_grasp.rotation,
        );
        HandBoxPose {
            part: b.part,
            cuboid: parry_cuboid(&b.half_extents_m),
            at_grasp: to_parry_pose(&grasp_pose),
            at_standoff: to_parry_pose(&standoff_pose),
            swept: at_grasp_aabb.union(&at_standoff_aabb),
            lowest_above_table_m: lowest,
        }
    });
    let motion = to_parry_vector(&geom.motion_m);

    // The target first, then the table, then every other obstacle in scene order.
    let target_slot = World::object_slot(object);
    let order = std::iter::once(target_slot)
        .chain((0..world.obstacles.len()).filter(|&i| i != target_slot));
    for slot in order {
        let Some(obstacle) = world.obstacles.get(slot) else {
            continue;
        };
        for hand in &boxes {
            if let Some(reason) = check_pair(scene, world, object, &geom, hand, motion, obstacle) {
                return Err(reason);
            }
        }
    }
    Ok(geom)
}

fn check_pair(
    scene: &Scene,
    world: &World,
    object: usize,
    geom: &CandidateGeometry,
    hand: &HandBoxPose,
    motion: parry3d::math::Vector,
    obstacle: &Obstacle,
) -> Option<RefusalReason> {
    let is_target = obstacle.kind == ObstacleKind::Object(object);
    let (aabb, cuboid, inflation_m) = if is_target {
        let t = &obstacle.as_target;
        (&t.aabb, &t.inflated, &t.inflation_m)
    } else {
        (&obstacle.aabb, &obstacle.inflated, &obstacle.inflation_m)
    };
    if !hand.swept.intersects(aabb) {
        return None;
    }
    if obstacle.kind == ObstacleKind::Table && hand.lowest_above_table_m >= world.table_margin_m {
        return None;
    }
    let fraction = narrow_phase(hand, motion, &obstacle.pose, cuboid)?;
    let inflated = inflation_m.iter().any(|&m| m > 0.0);
    let only_with_uncertainty = inflated
        && (!hand.swept.intersects(&obstacle.nominal_aabb)
            || narrow_phase(hand, motion, &obstacle.pose, &obstacle.nominal).is_none());
    let at = PathPoint::from_fraction(fraction);
    let origin = geom.hand_origin_at(at.fraction());
    Some(RefusalReason::Collision {
        hand_part: hand.part,
        obstacle: World::describe(scene, obstacle.kind, object),
        at,
        hand_origin_m: [origin.x, origin.y, origin.z],
        only_with_uncertainty,
        inflation_m: [inflation_m.x, inflation_m.y, inflation_m.z],
    })
}
