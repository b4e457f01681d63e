//! Is a hand pose (or the straight move to it) clear of the objects the cell knows? The
//! planner checks approaches; the supervisor checks its own moves with this: measuring
//! views, the ways to a standoff, conveying and dropping, against the fused boxes so far,
//! the containers' walls and what was dropped into them.
//!
//! [`plan_route`] finds a way from the hand's pose to a target: up to a crossing height, over,
//! down, and (when the way straight down is blocked) down beside the target and in sideways
//! or along its approach axis; every segment is checked.

use nalgebra::{Point3, Vector3};
use parry3d::query::intersection_test;

use crate::planning::frames::{Transform, parry_cuboid, to_parry_pose};
use crate::planning::{BoxShape, HandModel};

/// A known box: `T_robot_object` and its box in the object frame.
#[derive(Debug, Clone, Copy)]
pub struct KnownBox {
    pub robot_from_object: Transform,
    pub shape: BoxShape,
}

impl KnownBox {
    /// Axis-aligned bounds in the robot frame (min, max).
    pub fn bounds(&self) -> (Vector3<f64>, Vector3<f64>) {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for c in corners(&self.shape) {
            let p = (self.robot_from_object * Point3::from(c)).coords;
            lo = lo.inf(&p);
            hi = hi.sup(&p);
        }
        (lo, hi)
    }
}

fn corners(shape: &BoxShape) -> [Vector3<f64>; 8] {
    let h = shape.half_extents_m;
    std::array::from_fn(|k| {
        let s = |bit: usize| if k & bit == 0 { -1.0 } else { 1.0 };
        shape.center_m + Vector3::new(s(1) * h.x, s(2) * h.y, s(4) * h.z)
    })
}

/// What moves with the arm: the hand's boxes at a jaw opening and, when it holds one, the
/// object's box (all in the hand frame).
#[derive(Debug, Clone)]
pub struct Moving {
    boxes: Vec<(Vector3<f64>, Transform, Vector3<f64>)>,
    /// Radius around the hand origin that holds every box (m).
    radius_m: f64,
}

impl Moving {
    /// The hand alone.
    pub fn hand(hand: &HandModel, opening_m: f64) -> Self {
        let mut m = Self {
            boxes: Vec::new(),
            radius_m: 0.0,
        };
        for b in hand.boxes(opening_m) {
            m.push(
                Transform::translation(b.center_m.x, b.center_m.y, b.center_m.z),
                b.half_extents_m,
            );
        }
        m
    }

    /// With a held object: `hand_from_object` and its box.
    pub fn carrying(mut self, hand_from_object: &Transform, shape: &BoxShape) -> Self {
        let c = shape.center_m;
        self.push(
            hand_from_object * Transform::translation(c.x, c.y, c.z),
            shape.half_extents_m,
        );
        self
    }

    fn push(&mut self, hand_from_box: Transform, half: Vector3<f64>) {
        self.radius_m = self
            .radius_m
            .max(hand_from_box.translation.vector.norm() + half.norm());
        self.boxes
            .push((hand_from_box.translation.vector, hand_from_box, half));
    }

    /// The corners of every box at `robot_from_hand` (robot frame, m).
    pub fn corners_at(&self, robot_from_hand: &Transform) -> impl Iterator<Item = Point3<f64>> {
        self.boxes.iter().flat_map(move |(_, p, h)| {
            let shape = BoxShape {
                center_m: Vector3::zeros(),
                half_extents_m: *h,
            };
            corners(&shape).map(move |c| robot_from_hand * p * Point3::from(c))
        })
    }

    /// Lowest point of every box at `robot_from_hand` (robot z, m).
    pub fn lowest_z(&self, robot_from_hand: &Transform) -> f64 {
        self.corners_at(robot_from_hand)
            .map(|c| c.z)
            .fold(f64::INFINITY, f64::min)
    }
}

/// An obstacle prepared for the checks: parry pose, grown cuboid, bounds.
struct Prepared {
    pose: parry3d::math::Pose,
    half: Vector3<f64>,
    lo: Vector3<f64>,
    hi: Vector3<f64>,
}

fn prepare(obstacles: &[KnownBox]) -> Vec<Prepared> {
    obstacles
        .iter()
        .map(|o| {
            let c = o.shape.center_m;
            let (lo, hi) = o.bounds();
            Prepared {
                pose: to_parry_pose(&(o.robot_from_object * Transform::translation(c.x, c.y, c.z))),
                half: o.shape.half_extents_m,
                lo,
                hi,
            }
        })
        .collect()
}

fn clear_among(m: &Moving, robot_from_hand: &Transform, near: &[&Prepared], margin_m: f64) -> bool {
    near.iter().all(|o| {
        let grown = parry_cuboid(&(o.half + Vector3::repeat(margin_m.max(0.0))));
        m.boxes.iter().all(|(_, p, h)| {
            let pose = to_parry_pose(&(robot_from_hand * p));
            !intersection_test(&pose, &parry_cuboid(h), &o.pose, &grown)
                .map(|r| r.intersecting)
                .unwrap_or(true)
        })
    })
}

/// Obstacles whose bounds come within `reach` of the segment `a`–`b`'s bounds.
fn near_segment<'p>(
    prepared: &'p [Prepared],
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    reach: f64,
) -> Vec<&'p Prepared> {
    let lo = a.inf(b) - Vector3::repeat(reach);
    let hi = a.sup(b) + Vector3::repeat(reach);
    prepared
        .iter()
        .filter(|o| (0..3).all(|k| o.lo[k] <= hi[k] && o.hi[k] >= lo[k]))
        .collect()
}

/// True when nothing that moves at `robot_from_hand` comes within `margin_m` of a known box.
pub fn pose_clear(
    m: &Moving,
    robot_from_hand: &Transform,
    obstacles: &[KnownBox],
    margin_m: f64,
) -> bool {
    let prepared = prepare(obstacles);
    let p = robot_from_hand.translation.vector;
    let near = near_segment(&prepared, &p, &p, m.radius_m + margin_m);
    clear_among(m, robot_from_hand, &near, margin_m)
}

/// True when the hand box set at `robot_from_hand` (jaw `opening_m`) is clear.
pub fn hand_clear(
    hand: &HandModel,
    opening_m: f64,
    robot_from_hand: &Transform,
    obstacles: &[KnownBox],
    margin_m: f64,
) -> bool {
    pose_clear(
        &Moving::hand(hand, opening_m),
        robot_from_hand,
        obstacles,
        margin_m,
    )
}

/// Margins of a checked move.
#[derive(Debug, Clone, Copy)]
pub struct Margins {
    /// Kept along the way (m).
    pub way_m: f64,
    /// Kept within `end_zone_m` of the move's end (the planner checked a standoff with its
    /// own margins; the last centimetres need not keep more) (m).
    pub end_m: f64,
    pub end_zone_m: f64,
    /// Sampling step (m).
    pub step_m: f64,
}

impl Margins {
    pub fn uniform(margin_m: f64, step_m: f64) -> Self {
        Self {
            way_m: margin_m,
            end_m: margin_m,
            end_zone_m: 0.0,
            step_m,
        }
    }
}

fn path_clear_prepared(
    m: &Moving,
    from: &Transform,
    to: &Transform,
    prepared: &[Prepared],
    mg: &Margins,
) -> bool {
    let (a, b) = (from.translation.vector, to.translation.vector);
    let near = near_segment(prepared, &a, &b, m.radius_m + mg.way_m.max(mg.end_m));
    if near.is_empty() {
        return true;
    }
    let dist = (b - a).norm();
    let length = dist + 0.1 * from.rotation.angle_to(&to.rotation);
    let steps = ((length / mg.step_m.max(1e-3)).ceil() as usize).clamp(1, 2000);
    // The end first (most often the blocked part), then the way.
    (0..=steps).rev().all(|k| {
        let s = k as f64 / steps as f64;
        let p = from.lerp_slerp(to, s);
        let margin = if (1.0 - s) * dist <= mg.end_zone_m {
            mg.end_m
        } else {
            mg.way_m
        };
        clear_among(m, &p, &near, margin)
    })
}

/// True when the straight move `from` → `to` (translation and rotation interpolated, as the
/// controller does) keeps what moves clear, sampled every `step_m`.
pub fn path_clear_moving(
    m: &Moving,
    from: &Transform,
    to: &Transform,
    obstacles: &[KnownBox],
    mg: &Margins,
) -> bool {
    path_clear_prepared(m, from, to, &prepare(obstacles), mg)
}

/// [`path_clear_moving`] for the hand alone with one margin.
pub fn path_clear(
    hand: &HandModel,
    opening_m: f64,
    from: &Transform,
    to: &Transform,
    obstacles: &[KnownBox],
    margin_m: f64,
    step_m: f64,
) -> bool {
    path_clear_moving(
        &Moving::hand(hand, opening_m),
        from,
        to,
        obstacles,
        &Margins::uniform(margin_m, step_m),
    )
}

/// How [`plan_route`] may go.
#[derive(Debug, Clone, Copy)]
pub struct RouteSpec {
    /// Height of the moves across (m); higher ones are tried when it is blocked.
    pub safe_z_m: f64,
    /// Lowest hand origin of a point the way turns at beside the target (m).
    pub min_turn_z_m: f64,
    pub margins: Margins,
    /// Try ways in beside the target (false: straight down or not at all).
    pub sideways: bool,
}

// The search pattern of `plan_route`: not a cell's tuning but the resolution of the search.
// A way that finds none tries every turning point at every crossing height (3 × (5 + 3 × 5 ×
// 16) points, each a few checked legs), which is what takes its time; the distances grow so
// that close neighbours are passed near and far ones are gone round.
/// Extra heights over `safe_z_m` tried for the move across (m).
const CROSS_EXTRA_M: [f64; 3] = [0.0, 0.08, 0.16];
/// Distances of the turning points from the target (m).
const TURN_DISTANCES_M: [f64; 5] = [0.05, 0.10, 0.16, 0.24, 0.32];
/// Heights of the turning points over the target (m).
const TURN_RISE_M: [f64; 3] = [0.0, 0.05, 0.10];
/// Directions of the turning points around the target.
const TURN_AZIMUTHS: usize = 16;

/// A way from `now` to `target`: the waypoints after `now` (the last is `target`), every
/// straight move between them clear. Up from `now` to a crossing height (kept in `now`'s
/// orientation), across to over a turning point (turning into the target's orientation on
/// the way), down to it and in to the target. Turning points: the target itself (straight
/// down), then points behind it along its approach axis and beside it at several distances,
/// directions and heights, shortest way first. `None` when no way is clear.
///
/// A search that finds no way tries every turning point, which takes a while (most in a
/// debug build): `keep_alive` is called before each, so the caller can keep its heartbeat
/// going (the controller stops the arm when it lapses).
pub fn plan_route(
    m: &Moving,
    now: &Transform,
    target: &Transform,
    obstacles: &[KnownBox],
    spec: &RouteSpec,
    keep_alive: &mut dyn FnMut(),
) -> Option<Vec<Transform>> {
    let prepared = prepare(obstacles);
    let mg = spec.margins;
    let way = Margins {
        end_zone_m: 0.0,
        end_m: mg.way_m,
        ..mg
    };
    let t = target.translation.vector;
    let approach = target.rotation * Vector3::z();
    // Turning points, shortest detour first.
    let mut turns: Vec<(f64, Vector3<f64>)> = vec![(0.0, t)];
    if spec.sideways {
        for back in TURN_DISTANCES_M {
            turns.push((back, t - approach * back));
        }
        for rise in TURN_RISE_M {
            for d in TURN_DISTANCES_M {
                for k in 0..TURN_AZIMUTHS {
                    let a = std::f64::consts::TAU * k as f64 / TURN_AZIMUTHS as f64;
                    let p = t + Vector3::new(d * a.cos(), d * a.sin(), rise);
                    turns.push((d + rise, p));
                }
            }
        }
    }
    turns.retain(|(d, p)| *d == 0.0 || p.z >= spec.min_turn_z_m);
    turns.sort_by(|a, b| a.0.total_cmp(&b.0));
    for extra in CROSS_EXTRA_M {
        let cross = (spec.safe_z_m + extra).max(t.z).max(now.translation.z);
        let mut start = *now;
        let mut route = Vec::new();
        if now.translation.z < cross - 0.01 {
            let mut up = *now;
            up.translation.z = cross;
            // Straight up from where the hand is: a hand already closer to something than
            // the margin (at a standoff, after a drop) keeps the distance it has; one that
            // already touches a known box can only leave the way it came.
            let p = now.translation.vector;
            let near = near_segment(&prepared, &p, &p, m.radius_m + way.way_m);
            let up_margins = if clear_among(m, now, &near, way.way_m) {
                Some(way)
            } else if clear_among(m, now, &near, 0.0) {
                Some(Margins::uniform(0.0, way.step_m))
            } else {
                None
            };
            if up_margins.is_some_and(|u| !path_clear_prepared(m, now, &up, &prepared, &u)) {
                continue;
            }
            route.push(up);
            start = up;
        }
        for (_, p) in &turns {
            keep_alive();
            let mut turn = *target;
            turn.translation.vector = *p;
            let mut over = turn;
            over.translation.z = cross;
            let direct = (p - t).norm() < 1e-9;
            // In to the target (with the end margins), down to the turning point, across.
            if !direct && !path_clear_prepared(m, &turn, target, &prepared, &mg) {
                continue;
            }
            // Straight down onto the target: what is known stands on the table, so the way
            // down is as clear as the target itself; it keeps the target's margin.
            let down_margins = if direct {
                Margins {
                    way_m: mg.end_m,
                    ..mg
                }
            } else {
                way
            };
            if !path_clear_prepared(m, &over, &turn, &prepared, &down_margins) {
                continue;
            }
            if !path_clear_prepared(m, &start, &over, &prepared, &way) {
                continue;
            }
            let mut r = route.clone();
            if (over.translation.vector - start.translation.vector).norm() > 0.005
                || start.rotation.angle_to(&over.rotation) > 1e-3
            {
                r.push(over);
            }
            r.push(turn);
            if !direct {
                r.push(*target);
            }
            return Some(r);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn cube_at(x: f64) -> KnownBox {
        KnownBox {
            robot_from_object: Transform::translation(x, 0.0, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, 0.05),
                half_extents_m: Vector3::repeat(0.05),
            },
        }
    }

    fn column(x: f64, y: f64, half: f64, height: f64) -> KnownBox {
        KnownBox {
            robot_from_object: Transform::translation(x, y, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, height / 2.0),
                half_extents_m: Vector3::new(half, half, height / 2.0),
            },
        }
    }

    /// A side grasp's hand: approach along robot +x, fingertips first, jaw along y.
    fn side(x: f64, y: f64, z: f64) -> Transform {
        Transform::from_parts(
            nalgebra::Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0),
        )
    }

    fn spec(sideways: bool) -> RouteSpec {
        RouteSpec {
            safe_z_m: 0.38,
            min_turn_z_m: 0.05,
            margins: Margins::uniform(0.005, 0.005),
            sideways,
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

    #[test]
    fn a_carried_object_counts_as_part_of_what_moves() {
        let hand = HandModel::paper_like();
        // Hand pointing down 200 mm over a 100 mm cube: clear alone; with a 150 mm tall
        // object hanging from the fingertips it is not.
        let down = Transform::from_parts(
            nalgebra::Translation3::new(0.5, 0.0, 0.20),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        let alone = Moving::hand(&hand, 0.05);
        assert!(pose_clear(&alone, &down, &[cube_at(0.5)], 0.005));
        let held = BoxShape {
            center_m: Vector3::new(0.0, 0.0, 0.0),
            half_extents_m: Vector3::new(0.02, 0.02, 0.075),
        };
        // Hanging ahead of the fingertips (hand +z is down here).
        let with = alone.carrying(&Transform::translation(0.0, 0.0, 0.075), &held);
        assert!(!pose_clear(&with, &down, &[cube_at(0.5)], 0.005));
        assert!(with.lowest_z(&down) < 0.2 - 0.07);
    }

    #[test]
    fn a_blocked_way_down_is_replaced_by_one_beside_the_target() {
        let hand = HandModel::paper_like();
        let m = Moving::hand(&hand, 0.09);
        // A standoff at 130 mm with a box over where the palm is (the palm is behind the
        // fingertips, along -x), 170–250 mm high: not straight down.
        let target = side(0.50, 0.0, 0.13);
        let mut shelf = column(0.38, 0.0, 0.03, 0.08);
        shelf.robot_from_object = Transform::translation(0.38, 0.0, 0.17);
        let obstacles = [shelf];
        let now = Transform::from_parts(
            nalgebra::Translation3::new(0.35, 0.0, 0.45),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        assert!(pose_clear(&m, &target, &obstacles, 0.005));
        assert!(plan_route(&m, &now, &target, &obstacles, &spec(false), &mut || {}).is_none());
        let route =
            plan_route(&m, &now, &target, &obstacles, &spec(true), &mut || {}).expect("a way");
        assert_eq!(
            route.last().map(|p| p.translation),
            Some(target.translation)
        );
        // Every leg is clear.
        let mut from = now;
        for p in &route {
            assert!(path_clear_moving(
                &m,
                &from,
                p,
                &obstacles,
                &Margins::uniform(0.004, 0.005)
            ));
            from = *p;
        }
        // It turned somewhere other than over the target.
        assert!(route.len() >= 3, "{route:?}");
    }

    #[test]
    fn a_target_inside_an_obstacle_has_no_way() {
        let hand = HandModel::paper_like();
        let m = Moving::hand(&hand, 0.09);
        let target = side(0.50, 0.0, 0.05);
        let now = Transform::translation(0.35, 0.0, 0.45);
        assert!(plan_route(&m, &now, &target, &[cube_at(0.5)], &spec(true), &mut || {}).is_none());
    }
}
