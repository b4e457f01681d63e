//! Where a held object can be dropped into its container: the container's walls and floor
//! as boxes, and the search over places and turns that keeps the hand and the object clear
//! of them and of what was dropped before.

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

use super::clearance;
use super::task::CLEARANCE_M;
use crate::planning::frames::Transform;
use crate::planning::{BoxShape, HandModel};

/// A container as the supervisor knows it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Bin {
    /// Centre of the rim (robot frame).
    pub(super) rim: Vector3<f64>,
    /// Half the inner width (m).
    pub(super) half_m: f64,
    /// Rim to floor (m).
    pub(super) depth_m: f64,
}

/// A place to drop a held object.
#[derive(Debug, Clone, Copy)]
pub(super) struct Drop {
    /// The hand where it opens.
    pub(super) robot_from_hand: Transform,
    /// Where the object will stand (robot frame).
    pub(super) landed: clearance::KnownBox,
}

/// Margin between a dropped object's footprint and the walls (m).
const WALL_GAP_M: f64 = 0.010;
/// Gap kept between objects dropped into a container (m).
const PLACED_GAP_M: f64 = 0.010;
/// Grid of the drop positions (m).
const DROP_GRID_M: f64 = 0.010;
/// Height of the lowest of the held object and the hand over the rim when it opens (m).
const DROP_OVER_RIM_M: f64 = 0.03;

/// The box of the walls and the floor of a container whose rim is centred at `rim`
/// (axis-aligned, square inside).
pub(super) fn container_walls(
    rim: &Vector3<f64>,
    half_m: f64,
    depth_m: f64,
    wall_m: f64,
) -> [clearance::KnownBox; 5] {
    let floor = rim.z - depth_m;
    let b = |x: f64, y: f64, z: f64, h: Vector3<f64>| clearance::KnownBox {
        robot_from_object: Transform::translation(rim.x + x, rim.y + y, z),
        shape: BoxShape {
            center_m: Vector3::zeros(),
            half_extents_m: h,
        },
    };
    let zc = floor + depth_m / 2.0;
    let hz = depth_m / 2.0;
    let o = half_m + wall_m / 2.0;
    let hw = wall_m / 2.0;
    [
        b(
            0.0,
            0.0,
            floor - hw,
            Vector3::new(half_m + wall_m, half_m + wall_m, hw),
        ),
        b(-o, 0.0, zc, Vector3::new(hw, half_m + wall_m, hz)),
        b(o, 0.0, zc, Vector3::new(hw, half_m + wall_m, hz)),
        b(0.0, -o, zc, Vector3::new(half_m, hw, hz)),
        b(0.0, o, zc, Vector3::new(half_m, hw, hz)),
    ]
}

/// Where in `bin` an object held at `hand_from_object` (picked with the hand at `grasp`)
/// can be dropped, best first: turned about the vertical in steps of 45° from square with
/// the walls, and moved on a 10 mm grid or flush with a wall or with what was `placed`
/// there (a gap apart), its footprint inside the walls and clear of the placed, packed
/// from one corner; the hand (at the release opening `release_m`) and the object clear of
/// the walls and of what stands there, opening with their lowest point 30 mm over the rim
/// (or higher when the hand would meet something standing in the container). When nothing
/// fits on the floor, on top of what is there, lowest first.
// The grasp, the object and the bin are all inputs of one pure search; a struct for them
// would only be built to be taken apart here.
#[allow(clippy::too_many_arguments)]
pub(super) fn drop_candidates(
    hand: &HandModel,
    grasp: &Transform,
    hand_from_object: &Transform,
    shape: &BoxShape,
    release_m: f64,
    bin: &Bin,
    placed: &[clearance::KnownBox],
    keep_alive: &mut dyn FnMut(),
) -> Vec<Drop> {
    let robot_from_object = grasp * hand_from_object;
    let floor = bin.rim.z - bin.depth_m;
    let walls = container_walls(&bin.rim, bin.half_m, bin.depth_m, 0.005);
    let mut obstacles: Vec<clearance::KnownBox> = walls.to_vec();
    obstacles.extend(placed.iter().copied());
    let held = clearance::Moving::hand(hand, release_m).carrying(hand_from_object, shape);
    let centre = robot_from_object * Point3::from(shape.center_m);
    let lowest_of = |pose: &Transform| {
        corners_of(shape)
            .iter()
            .map(|c| (pose * Point3::from(*c)).z)
            .fold(f64::INFINITY, f64::min)
    };
    let mut floor_places: Vec<(f64, Drop)> = Vec::new();
    let mut stacked: Vec<(f64, Drop)> = Vec::new();
    let n = (bin.half_m / DROP_GRID_M).floor() as i32;
    let grid: Vec<f64> = (-n..=n).map(|i| f64::from(i) * DROP_GRID_M).collect();
    let square = squaring_yaw(&robot_from_object);
    for turn in 0..8 {
        keep_alive();
        let yaw = UnitQuaternion::from_axis_angle(
            &Vector3::z_axis(),
            square + f64::from(turn) * std::f64::consts::FRAC_PI_4,
        );
        // The object turned about its centre, then moved.
        let turned = Translation3::from(centre.coords)
            * yaw
            * Translation3::from(-centre.coords)
            * robot_from_object;
        let (lo, hi) = bounds_of(&turned, shape);
        let (cx, cy) = ((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0);
        let (hx, hy) = ((hi.x - lo.x) / 2.0, (hi.y - lo.y) / 2.0);
        let room = bin.half_m - WALL_GAP_M;
        // Offsets from the rim's centre: the grid, and flush with the walls and the placed
        // (a grid alone leaves up to a step unused beside each: a third bottle in a row).
        let flush = |h: f64, axis: usize| {
            let mut at = grid.clone();
            at.extend([-room + h, room - h]);
            for p in placed {
                let (plo, phi) = p.bounds();
                at.push(phi[axis] + PLACED_GAP_M + FLUSH_EPS_M + h - bin.rim[axis]);
                at.push(plo[axis] - PLACED_GAP_M - FLUSH_EPS_M - h - bin.rim[axis]);
            }
            at.retain(|o| o.abs() + h <= room);
            at
        };
        let (xs, ys) = (flush(hx, 0), flush(hy, 1));
        for dx in &xs {
            for dy in &ys {
                let (x, y) = (bin.rim.x + dx, bin.rim.y + dy);
                let moved = Translation3::new(x - cx, y - cy, 0.0) * turned;
                // Standing on the floor, or on the highest of what is under its footprint.
                let below = placed
                    .iter()
                    .filter(|p| {
                        let (plo, phi) = p.bounds();
                        plo.x < x + hx + PLACED_GAP_M
                            && phi.x > x - hx - PLACED_GAP_M
                            && plo.y < y + hy + PLACED_GAP_M
                            && phi.y > y - hy - PLACED_GAP_M
                    })
                    .map(|p| p.bounds().1.z)
                    .fold(f64::NEG_INFINITY, f64::max);
                let base = floor.max(below);
                let landed_pose =
                    Translation3::new(0.0, 0.0, base + 0.001 - lowest_of(&moved)) * moved;
                let landed = clearance::KnownBox {
                    robot_from_object: landed_pose,
                    shape: *shape,
                };
                // Packed from the corner at -x, -y (a wall on two sides).
                let score = (x - bin.rim.x + bin.half_m) + (y - bin.rim.y + bin.half_m);
                let top = landed.bounds().1.z;
                let d = Drop {
                    robot_from_hand: landed_pose * hand_from_object.inverse(),
                    landed,
                };
                if below.is_finite() {
                    stacked.push((top * 10.0 + score, d));
                } else {
                    floor_places.push((score, d));
                }
            }
        }
    }
    floor_places.sort_by(|a, b| a.0.total_cmp(&b.0));
    stacked.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out = Vec::new();
    for (_, d) in floor_places.into_iter().chain(stacked) {
        keep_alive();
        // Raised until it opens clear: its lowest point over the rim and over what stands
        // under the hand.
        let at_landing = d.robot_from_hand;
        let lowest = held.lowest_z(&at_landing);
        let mut lift = (bin.rim.z + DROP_OVER_RIM_M - lowest).max(0.0);
        let mut found = None;
        while lift < 0.30 {
            let up = Translation3::new(0.0, 0.0, lift) * at_landing;
            if clearance::pose_clear(&held, &up, &obstacles, CLEARANCE_M) {
                found = Some(up);
                break;
            }
            lift += 0.02;
        }
        if let Some(up) = found {
            out.push(Drop {
                robot_from_hand: up,
                landed: d.landed,
            });
            if out.len() >= MAX_DROP_PLACES {
                break;
            }
        }
    }
    out
}

/// Drop places worth trying (the best few).
pub(super) const MAX_DROP_PLACES: usize = 6;

/// Beyond the gap, so that a place flush with a placed object is not taken for one on it (m).
const FLUSH_EPS_M: f64 = 1e-4;

/// The turn about the vertical that brings the box of an object at `robot_from_object`
/// square with the robot's axes (and so with the containers' walls): its footprint is then
/// its smallest (a 66 mm bottle turned 22° takes an 86 mm square).
fn squaring_yaw(robot_from_object: &Transform) -> f64 {
    let r = robot_from_object.rotation;
    // The object axis that lies most nearly level gives its heading.
    let axis = [Vector3::x(), Vector3::y(), Vector3::z()]
        .into_iter()
        .map(|a| r * a)
        .max_by(|a, b| a.xy().norm().total_cmp(&b.xy().norm()))
        .unwrap_or_else(Vector3::x);
    -axis.y.atan2(axis.x)
}

fn corners_of(shape: &BoxShape) -> [Vector3<f64>; 8] {
    let h = shape.half_extents_m;
    std::array::from_fn(|k| {
        let s = |bit: usize| if k & bit == 0 { -1.0 } else { 1.0 };
        shape.center_m + Vector3::new(s(1) * h.x, s(2) * h.y, s(4) * h.z)
    })
}

fn bounds_of(pose: &Transform, shape: &BoxShape) -> (Vector3<f64>, Vector3<f64>) {
    clearance::KnownBox {
        robot_from_object: *pose,
        shape: *shape,
    }
    .bounds()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drops_pack_the_container_floor_and_keep_clear_of_what_is_there() {
        let hand = HandModel::paper_like();
        let bin = Bin {
            rim: Vector3::new(0.42, 0.38, 0.10),
            half_m: 0.12,
            depth_m: 0.10,
        };
        // A bottle held from the side at 130 mm (hand approach along +x, jaw along y).
        let shape = BoxShape {
            center_m: Vector3::new(0.0, 0.0, 0.1025),
            half_extents_m: Vector3::new(0.033, 0.033, 0.1025),
        };
        // Standing turned 20° from square with the walls: squared again, six go on the
        // floor, three in a row (66 + 10 + 66 + 10 + 66 mm of the 220 inside the wall gaps).
        let object = Transform::from_parts(
            Translation3::new(0.6, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 20f64.to_radians()),
        );
        let grasp = object
            * Transform::from_parts(
                Translation3::new(0.0, 0.0, 0.13),
                UnitQuaternion::from_euler_angles(0.0, -std::f64::consts::FRAC_PI_2, 0.0),
            );
        let hand_from_object = grasp.inverse() * object;
        let mut placed: Vec<clearance::KnownBox> = Vec::new();
        for k in 0..6 {
            let drops = drop_candidates(
                &hand,
                &grasp,
                &hand_from_object,
                &shape,
                0.096,
                &bin,
                &placed,
                &mut || {},
            );
            let d = drops
                .first()
                .copied()
                .unwrap_or_else(|| panic!("room for bottle {k}"));
            let (lo, hi) = d.landed.bounds();
            // Inside the walls, on the floor.
            assert!(lo.x >= bin.rim.x - bin.half_m && hi.x <= bin.rim.x + bin.half_m);
            assert!(lo.y >= bin.rim.y - bin.half_m && hi.y <= bin.rim.y + bin.half_m);
            assert!((lo.z - 0.0).abs() < 0.002, "on the floor: {lo:?}");
            // Apart from the ones before.
            for p in &placed {
                let (plo, phi) = p.bounds();
                let apart = lo.x >= phi.x || hi.x <= plo.x || lo.y >= phi.y || hi.y <= plo.y;
                assert!(apart, "bottle {k} on another");
            }
            // Released above the rim, the hand clear of the walls and the others.
            let walls = container_walls(&bin.rim, bin.half_m, bin.depth_m, 0.005);
            let mut obstacles = walls.to_vec();
            obstacles.extend(placed.iter().copied());
            let held = clearance::Moving::hand(&hand, 0.096).carrying(&hand_from_object, &shape);
            assert!(held.lowest_z(&d.robot_from_hand) >= bin.rim.z);
            assert!(clearance::pose_clear(
                &held,
                &d.robot_from_hand,
                &obstacles,
                0.004
            ));
            placed.push(d.landed);
        }
    }
}
