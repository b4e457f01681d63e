//! Where a held object can be dropped into its container: the container's walls and floor
//! as boxes, and the search over places and turns that keeps the hand and the object clear
//! of them and of what was dropped before.

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

use super::clearance;
use crate::planning::frames::Transform;
use crate::planning::{BoxShape, HandModel};

/// A container as the supervisor knows it: square with the robot's axes (the cell file
/// refuses one that is not).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bin {
    /// Centre of the rim (robot frame).
    pub rim: Vector3<f64>,
    /// Half the inner size along robot x and y (m).
    pub half_m: [f64; 2],
    /// Rim to floor (m).
    pub depth_m: f64,
    /// Thickness of the walls and the floor (m).
    pub wall_m: f64,
}

impl Bin {
    /// A container of the cell file, its inner size along the robot's axes (its yaw a
    /// multiple of 90°).
    pub fn of(c: &crate::cell_file::Container) -> Bin {
        let yaw = c.robot_from_container.rotation.euler_angles().2;
        let quarter_turns = (yaw / std::f64::consts::FRAC_PI_2).round() as i64;
        let [a, b] = c.inner_size_m.map(|v| v / 2.0);
        Bin {
            rim: c.rim_centre(),
            half_m: if quarter_turns % 2 == 0 {
                [a, b]
            } else {
                [b, a]
            },
            depth_m: c.height_m,
            wall_m: c.wall_m,
        }
    }
}

/// A place to drop a held object.
#[derive(Debug, Clone, Copy)]
pub(super) struct Drop {
    /// The hand where it opens.
    pub(super) robot_from_hand: Transform,
    /// Where the object will stand (robot frame).
    pub(super) landed: clearance::KnownBox,
}

/// How objects are packed into a container.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Packing {
    /// Margin between a dropped object's footprint and the walls (m).
    pub wall_gap_m: f64,
    /// Gap kept between objects dropped into a container (m).
    pub placed_gap_m: f64,
    /// Height of the lowest of the held object and the hand over the rim when it opens (m).
    pub over_rim_m: f64,
    /// Margin the hand and the held object keep from the walls and from what stands in the
    /// container where the jaws open (m).
    pub clearance_m: f64,
}

/// Grid of the drop positions (m): besides the places flush with the walls and with what
/// was dropped before, which the packing needs; finer only multiplies the places tried.
const DROP_GRID_M: f64 = 0.010;

/// The box of the walls and the floor of `bin`.
pub(super) fn container_walls(bin: &Bin) -> [clearance::KnownBox; 5] {
    let (rim, [hx, hy], depth_m, wall_m) = (bin.rim, bin.half_m, bin.depth_m, bin.wall_m);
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
    let hw = wall_m / 2.0;
    let (ox, oy) = (hx + hw, hy + hw);
    [
        b(
            0.0,
            0.0,
            floor - hw,
            Vector3::new(hx + wall_m, hy + wall_m, hw),
        ),
        b(-ox, 0.0, zc, Vector3::new(hw, hy + wall_m, hz)),
        b(ox, 0.0, zc, Vector3::new(hw, hy + wall_m, hz)),
        b(0.0, -oy, zc, Vector3::new(hx, hw, hz)),
        b(0.0, oy, zc, Vector3::new(hx, hw, hz)),
    ]
}

/// Where in `bin` an object held at `hand_from_object` (picked with the hand at `grasp`)
/// can be dropped, best first: turned about the vertical in steps of 45° from square with
/// the walls, and moved on a 10 mm grid or flush with a wall or with what was `placed`
/// there (a gap apart: `packing`), its footprint inside the walls and clear of the placed,
/// packed from one corner; the hand (at the release opening `release_m`) and the object
/// clear of the walls and of what stands there, opening with their lowest point the
/// packing's height over the rim (or higher, in 20 mm steps, when the hand would meet
/// something standing in the container). When nothing fits on the floor, on top of what
/// is there, lowest first.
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
    packing: &Packing,
    placed: &[clearance::KnownBox],
    keep_alive: &mut dyn FnMut(),
) -> Vec<Drop> {
    let robot_from_object = grasp * hand_from_object;
    let floor = bin.rim.z - bin.depth_m;
    let walls = container_walls(bin);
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
    let grid = bin.half_m.map(|half| {
        let n = (half / DROP_GRID_M).floor() as i32;
        (-n..=n)
            .map(|i| f64::from(i) * DROP_GRID_M)
            .collect::<Vec<f64>>()
    });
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
        let room = bin.half_m.map(|half| half - packing.wall_gap_m);
        // Offsets from the rim's centre: the grid, and flush with the walls and the placed
        // (a grid alone leaves up to a step unused beside each: a third bottle in a row).
        let flush = |h: f64, axis: usize| {
            let room = room[axis];
            let mut at = grid[axis].clone();
            at.extend([-room + h, room - h]);
            for p in placed {
                let (plo, phi) = p.bounds();
                at.push(phi[axis] + packing.placed_gap_m + FLUSH_EPS_M + h - bin.rim[axis]);
                at.push(plo[axis] - packing.placed_gap_m - FLUSH_EPS_M - h - bin.rim[axis]);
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
                        let gap = packing.placed_gap_m;
                        plo.x < x + hx + gap
                            && phi.x > x - hx - gap
                            && plo.y < y + hy + gap
                            && phi.y > y - hy - gap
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
                let score = (x - bin.rim.x + bin.half_m[0]) + (y - bin.rim.y + bin.half_m[1]);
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
        let mut lift = (bin.rim.z + packing.over_rim_m - lowest).max(0.0);
        let mut found = None;
        while lift < 0.30 {
            let up = Translation3::new(0.0, 0.0, lift) * at_landing;
            if clearance::pose_clear(&held, &up, &obstacles, packing.clearance_m) {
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

/// Drop places worth trying (the best few): each is checked for a way into it before the
/// pick, and the first with one is taken.
const MAX_DROP_PLACES: usize = 6;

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
            half_m: [0.12, 0.12],
            depth_m: 0.10,
            wall_m: 0.005,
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
                &Packing {
                    wall_gap_m: 0.010,
                    placed_gap_m: 0.010,
                    over_rim_m: 0.03,
                    clearance_m: 0.005,
                },
                &placed,
                &mut || {},
            );
            let d = drops
                .first()
                .copied()
                .unwrap_or_else(|| panic!("room for bottle {k}"));
            let (lo, hi) = d.landed.bounds();
            // Inside the walls, on the floor.
            assert!(lo.x >= bin.rim.x - bin.half_m[0] && hi.x <= bin.rim.x + bin.half_m[0]);
            assert!(lo.y >= bin.rim.y - bin.half_m[1] && hi.y <= bin.rim.y + bin.half_m[1]);
            assert!((lo.z - 0.0).abs() < 0.002, "on the floor: {lo:?}");
            // Apart from the ones before.
            for p in &placed {
                let (plo, phi) = p.bounds();
                let apart = lo.x >= phi.x || hi.x <= plo.x || lo.y >= phi.y || hi.y <= plo.y;
                assert!(apart, "bottle {k} on another");
            }
            // Released above the rim, the hand clear of the walls and the others.
            let walls = container_walls(&bin);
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

    /// A bin narrower along one axis (the example-files cell's 200 x 160 mm bins were taken
    /// for 200 x 200: bottles were dropped onto the near wall and fell out).
    #[test]
    fn drops_in_an_oblong_bin_stay_inside_its_narrow_side() {
        let hand = HandModel::paper_like();
        let bin = Bin {
            rim: Vector3::new(0.40, 0.42, 0.08),
            half_m: [0.10, 0.08],
            depth_m: 0.08,
            wall_m: 0.004,
        };
        let walls = container_walls(&bin);
        let (lo, hi) = walls[4].bounds();
        assert!((lo.y - (bin.rim.y + 0.08)).abs() < 1e-9, "{lo:?}");
        assert!((hi.y - (bin.rim.y + 0.084)).abs() < 1e-9, "{hi:?}");
        let shape = BoxShape {
            center_m: Vector3::new(0.0, 0.0, 0.1025),
            half_extents_m: Vector3::new(0.033, 0.033, 0.1025),
        };
        let object = Transform::translation(0.6, 0.0, 0.0);
        let grasp = object
            * Transform::from_parts(
                Translation3::new(0.0, 0.0, 0.13),
                UnitQuaternion::from_euler_angles(0.0, -std::f64::consts::FRAC_PI_2, 0.0),
            );
        let drops = drop_candidates(
            &hand,
            &grasp,
            &(grasp.inverse() * object),
            &shape,
            0.096,
            &bin,
            &Packing {
                wall_gap_m: 0.010,
                placed_gap_m: 0.010,
                over_rim_m: 0.03,
                clearance_m: 0.005,
            },
            &[],
            &mut || {},
        );
        assert!(!drops.is_empty(), "a bottle fits a 200 x 160 mm bin");
        for d in &drops {
            let (lo, hi) = d.landed.bounds();
            assert!(
                lo.y >= bin.rim.y - 0.08 && hi.y <= bin.rim.y + 0.08,
                "{lo:?} {hi:?}"
            );
            assert!(
                lo.x >= bin.rim.x - 0.10 && hi.x <= bin.rim.x + 0.10,
                "{lo:?} {hi:?}"
            );
        }
    }
}
