//! The ways the hand goes: a route checked against what is known ([`clearance::plan_route`]),
//! straight or low where all that moves stays over what may stand unseen, the watched way
//! down to a standoff, the rise to the safe height, home.

use std::time::Instant;

use nalgebra::{Point3, Vector3};
use shm_schema::{AbortCause, MotionKind};

use super::belief::felt_point;
use super::{Failure, ProcWatch, Step, Task};
use crate::clearance;
use crate::link::{Outcome, request};
use crate::planning::frames::{Transform, shm_pose_from_transform, transform_from_shm_pose};
use crate::planning::{HandModel, Table};
use crate::views::FreeSpace;

impl Task<'_> {
    /// How [`Self::route`] plans a way of kind `how`.
    fn route_spec(&self, how: Way) -> clearance::RouteSpec {
        clearance::RouteSpec {
            safe_z_m: self.cfg.safe_z_m,
            min_turn_z_m: MIN_TURN_HAND_Z_M,
            margins: match how {
                Way::ToStandoff => clearance::Margins {
                    way_m: self.cfg.tuning.clearance_m,
                    end_m: 0.0,
                    end_zone_m: STANDOFF_END_ZONE_M,
                    step_m: ROUTE_STEP_M,
                },
                Way::Down => clearance::Margins::uniform(self.cfg.tuning.clearance_m, ROUTE_STEP_M),
            },
            sideways: matches!(how, Way::ToStandoff),
        }
    }

    /// The way [`Self::go`] would take from `from` to `target` for what moves (`moving`),
    /// clear of `obstacles` (a pure computation: nothing moves); `None` when there is none.
    pub(super) fn route(
        &mut self,
        from: &Transform,
        target: &Transform,
        moving: &clearance::Moving,
        obstacles: &[clearance::KnownBox],
        how: Way,
    ) -> Option<Vec<Transform>> {
        let cfg = self.cfg;
        let in_workspace = |p: &Transform| cfg.in_workspace(p);
        if !in_workspace(target) {
            return None;
        }
        let spec = self.route_spec(how);
        let link = &mut self.link;
        // Straight there when all that moves stays over what may stand on the table unseen
        // and clear of what is known (no need to go up to the safe height and down again).
        let (free, margin) = (cfg.free_space(), cfg.tuning.clearance_m);
        if how == Way::Down && straight_over_unknown(moving, from, target, obstacles, &free, margin)
        {
            Some(vec![*target])
        } else if how == Way::Down
            && let Some(r) = low_ways(from, target, &cfg.table, cfg.safe_z_m)
                .into_iter()
                .find(|r| {
                    r.iter().all(in_workspace)
                        && way_over_unknown(moving, from, r, obstacles, &free, margin)
                })
        {
            Some(r)
        } else {
            clearance::plan_route(moving, from, target, obstacles, &spec, &mut || {
                let _ = link.tick();
            })
        }
        .filter(|r| r.iter().all(in_workspace))
    }

    /// Goes to `target` along a way [`clearance::plan_route`] found clear of `obstacles`
    /// for what moves (`moving`). `Ok(false)` when there is none (nothing moved).
    pub(super) fn go(
        &mut self,
        target: &Transform,
        moving: &clearance::Moving,
        obstacles: &[clearance::KnownBox],
        how: Way,
        search: bool,
        what: &str,
    ) -> Step<bool> {
        let Some(now) = self.hand_pose() else {
            return Err(Failure("no controller state".into()));
        };
        if !self.cfg.in_workspace(target) {
            tracing::debug!(
                "{what}: {:?} is outside the controller's workspace",
                target.translation.vector.as_slice()
            );
            return Ok(false);
        }
        let spec = self.route_spec(how);
        let route = self.route(&now, target, moving, obstacles, how);
        let Some(route) = route else {
            // Say what is in the way straight down.
            let mut over = *target;
            over.translation.z = self.cfg.safe_z_m.max(target.translation.z);
            let blocking: Vec<String> = obstacles
                .iter()
                .filter(|o| {
                    !clearance::path_clear_moving(
                        moving,
                        &over,
                        target,
                        std::slice::from_ref(*o),
                        &clearance::Margins::uniform(spec.margins.end_m, ROUTE_STEP_M),
                    )
                })
                .map(|o| {
                    let (lo, hi) = o.bounds();
                    format!("box {:.3?}–{:.3?}", lo.as_slice(), hi.as_slice())
                })
                .collect();
            tracing::debug!(
                "{what}: no clear way to {:?} (from {:?}); straight down meets {blocking:?}",
                target.translation.vector.as_slice(),
                now.translation.vector.as_slice()
            );
            return Ok(false);
        };
        let watch = self
            .standoff_watch
            .filter(|_| matches!(how, Way::ToStandoff));
        let mut from = now;
        for (k, p) in route.iter().enumerate() {
            let last = k + 1 == route.len();
            if let Some((mask, trip)) = watch
                && last
                && watched_leg(&from, p)
            {
                // Down to a standoff below what may stand on the table unseen: the last
                // part watched by the fingertip sensors, which look down along the way.
                // A slide in to a side standoff along its approach: watched all the way.
                if watched_descent(&from, p) {
                    let mut high = *p;
                    high.translation.z = (self.cfg.tuning.unknown_top_m
                        + trip
                        + self.cfg.tuning.watched_descent_extra_m)
                        .min(from.translation.z)
                        .max(p.translation.z);
                    if high.translation.z < from.translation.z - 0.005 {
                        self.move_to(&high, search, what)?;
                    }
                }
                if !self.descend_watched(&from, p, mask, trip, what)? {
                    return Ok(false);
                }
                continue;
            }
            self.move_to(p, search, what)?;
            from = *p;
        }
        Ok(true)
    }

    /// The hand from where it is straight to `target` along its approach axis (down, or in
    /// to a side standoff) watching the sensors of `mask`
    /// (trip at `trip_m`). A sensor that sees a known object is left out and the way goes
    /// on; one that sees something no known object explains stops it: that place is
    /// recorded in [`Self::felt`], the hand goes back up to `back` and `Ok(false)`.
    fn descend_watched(
        &mut self,
        back: &Transform,
        target: &Transform,
        mut mask: u32,
        trip_m: f64,
        what: &str,
    ) -> Step<bool> {
        let hand = HandModel::paper_like();
        let opening = self.opening();
        for _ in 0..8 {
            // What the sensors see before it starts (the controller refuses to start with
            // a watched one under the trip distance).
            let Some(here) = self.hand_pose() else {
                return Err(Failure("no controller state".into()));
            };
            let mut unknown = None;
            if let Some(st) = &self.link.last_state {
                for i in 0..(st.sensor_count as usize).min(st.sensors.len()) {
                    let d = f64::from(st.sensors[i].distance_m);
                    if mask & (1 << i) != 0 && d < trip_m + self.cfg.tuning.standoff_sensor_margin_m
                    {
                        match felt_point(&hand, opening, &here, i, d) {
                            Some(p) if !self.explained(&p) => unknown = Some(p),
                            _ => mask &= !(1 << i),
                        }
                    }
                }
            }
            if unknown.is_none() && mask != 0 {
                let mut req = request(MotionKind::Approach, shm_pose_from_transform(target));
                let speed = self.cfg.tuning.watched_descent_speed_m_s;
                req.speed_m_s = speed;
                req.watched_sensors = mask;
                req.trip_distance_m = trip_m;
                let d = (target.translation.vector - here.translation.vector).norm();
                let t = Instant::now();
                let moved_before = self.link.moved_cell_s;
                let timeout = self.motion_timeout(d, speed);
                let outcome = self.execute_recovering(req, timeout, what);
                self.rec.time.motion_s += self.arm_step_cell_s(t.elapsed(), moved_before);
                match outcome? {
                    Outcome::Done => return Ok(true),
                    Outcome::Aborted {
                        cause: Some(AbortCause::Proximity),
                        sensor,
                        distance_m,
                        tcp,
                    } => {
                        let procs = &mut *self.procs;
                        match self.link.reset(&mut ProcWatch(procs))? {
                            Outcome::Done => {}
                            other => {
                                return Err(Failure(format!("reset after a trip: {other:?}")));
                            }
                        }
                        let at = transform_from_shm_pose(&tcp).unwrap_or(here);
                        match felt_point(&hand, opening, &at, sensor as usize, distance_m) {
                            Some(p) if !self.explained(&p) => unknown = Some(p),
                            _ => {
                                mask &= !(1u32 << sensor.min(31));
                                continue;
                            }
                        }
                    }
                    other => return Err(Failure(format!("{what}: {other:?}"))),
                }
            }
            if let Some(p) = unknown {
                tracing::debug!(
                    "{what}: a sensor sees something not known at {:?}",
                    p.as_slice()
                );
                self.feel(p);
            }
            // Back the way it came.
            self.move_to(back, false, "back up")?;
            return Ok(false);
        }
        self.move_to(back, false, "back up")?;
        Ok(false)
    }

    /// Up to the safe height, across, down, every leg checked against the known boxes with
    /// the jaw at `opening_m`. `Ok(false)` when no way is clear (nothing moved).
    pub(super) fn transit_checked(
        &mut self,
        target: &Transform,
        opening_m: f64,
        search: bool,
        what: &str,
    ) -> Step<bool> {
        let obstacles = self.known_boxes();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), opening_m);
        self.go(target, &moving, &obstacles, Way::Down, search, what)
    }

    /// Straight up to the safe height (a retreat: the way it came in was clear, and what is
    /// known stands on the table). Checked, and said so in the log when not clear.
    pub(super) fn rise(&mut self, moving: &clearance::Moving, what: &str) -> Step<()> {
        let Some(now) = self.hand_pose() else {
            return Err(Failure("no controller state".into()));
        };
        if now.translation.z >= self.cfg.safe_z_m - 0.01 {
            return Ok(());
        }
        let mut up = now;
        up.translation.z = self.cfg.safe_z_m;
        let obstacles = self.known_boxes();
        if clearance::pose_clear(moving, &now, &obstacles, 0.0)
            && !clearance::path_clear_moving(
                moving,
                &now,
                &up,
                &obstacles,
                &clearance::Margins::uniform(0.0, ROUTE_STEP_M),
            )
        {
            tracing::warn!("{what}: the way straight up is not clear of what is known");
        }
        self.move_to(&up, false, what)
    }

    /// Home, at the end: the checked way, else straight up and across over everything
    /// (home is above the safe height).
    pub(super) fn go_home(&mut self) -> Step<()> {
        let home = self.cfg.home;
        let opening = self.opening();
        if self.transit_checked(&home, opening, false, "return home")? {
            return Ok(());
        }
        let moving = clearance::Moving::hand(&HandModel::paper_like(), opening);
        self.rise(&moving, "return home")?;
        if home.translation.z < self.cfg.safe_z_m {
            return Err(Failure("return home: no clear way to the target".into()));
        }
        self.move_to(&home, false, "return home")
    }

    /// Puts the camera at `robot_from_camera` (through the hand-eye calibration) if the way
    /// there is clear of the known objects; `Ok(false)` when it is not.
    pub(super) fn camera_to(&mut self, robot_from_camera: &Transform) -> Step<bool> {
        let hand = robot_from_camera * self.cfg.hand_from_camera.inverse();
        let opening = self
            .link
            .last_state
            .as_ref()
            .map_or(HandModel::paper_like().max_opening_m, |s| {
                s.gripper.opening_m
            });
        if !clearance::hand_clear(
            &HandModel::paper_like(),
            opening,
            &hand,
            &self.known_boxes(),
            self.cfg.tuning.clearance_m,
        ) {
            return Ok(false);
        }
        self.transit_checked(&hand, opening, true, "move the camera")
    }

    /// The camera to `robot_from_camera` past the known boxes, the unread spots near
    /// `spot` left out (the mark looked at).
    pub(super) fn camera_to_except(
        &mut self,
        robot_from_camera: &Transform,
        spot: &Vector3<f64>,
        what: &str,
    ) -> Step<bool> {
        let hand = robot_from_camera * self.cfg.hand_from_camera.inverse();
        let obstacles = self.known_boxes_except(spot);
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        self.go(&hand, &moving, &obstacles, Way::Down, true, what)
    }
}

/// How a way to a target may go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Way {
    /// Straight down from the move across only.
    Down,
    /// Also down beside the target and in (a standoff among close neighbours).
    ToStandoff,
}

/// Lowest hand origin of a point a way to a standoff turns at (m).
const MIN_TURN_HAND_Z_M: f64 = 0.03;

/// The last stretch of a way to a standoff, kept with no margin of its own beyond the hand
/// model's clearance (the planner checked the standoff with its margins) (m).
const STANDOFF_END_ZONE_M: f64 = 0.03;

/// Sampling step of the checked moves (m): the margins are 5 mm, and a box that a step
/// jumps over would have to be thinner than one.
pub(super) const ROUTE_STEP_M: f64 = 0.005;

/// Is the straight move `from` → `to` (over 5 cm, the hand not turning) along the hand's
/// approach axis, so that its fingertip sensors, which look along that axis, watch it? A
/// way down of a hand pointing down, or a slide in along the approach of a side grasp.
fn watched_leg(from: &Transform, to: &Transform) -> bool {
    let d = to.translation.vector - from.translation.vector;
    let approach = to.rotation * Vector3::z();
    d.norm() > 0.05
        && d.normalize().dot(&approach) > WATCHED_LEG_COS
        && from.rotation.angle_to(&to.rotation) < 1e-3
}

/// Is the straight move a way down of a hand pointing down (a [`watched_leg`] that passes
/// the height under which something unseen may stand)?
fn watched_descent(from: &Transform, to: &Transform) -> bool {
    watched_leg(from, to) && (to.rotation * Vector3::z()).z < -0.9
}

/// A leg within 3° of the approach axis is watched by the sensors looking along it.
const WATCHED_LEG_COS: f64 = 0.9986;

/// True when the straight move `from` → `to` keeps all that moves in space known free —
/// over the unknown top where over the table (nothing unseen can stand in its way), and
/// over the table's top beside it ([`FreeSpace::contains`]: objects stand only on the
/// table) — and clear of the known boxes by `clearance_m`.
pub(super) fn straight_over_unknown(
    moving: &clearance::Moving,
    from: &Transform,
    to: &Transform,
    obstacles: &[clearance::KnownBox],
    free: &FreeSpace,
    clearance_m: f64,
) -> bool {
    let length = (to.translation.vector - from.translation.vector).norm()
        + 0.1 * from.rotation.angle_to(&to.rotation);
    let steps = ((length / ROUTE_STEP_M).ceil() as usize).clamp(1, 2000);
    (0..=steps).all(|k| {
        let at = from.lerp_slerp(to, k as f64 / steps as f64);
        moving.lowest_z(&at) >= free.unknown_top_m || free.contains(moving.corners_at(&at))
    }) && clearance::path_clear_moving(
        moving,
        from,
        to,
        obstacles,
        &clearance::Margins::uniform(clearance_m, ROUTE_STEP_M),
    )
}

/// [`straight_over_unknown`] for every leg of `way` (its waypoints, in order) from `from`.
pub(super) fn way_over_unknown(
    moving: &clearance::Moving,
    from: &Transform,
    way: &[Transform],
    obstacles: &[clearance::KnownBox],
    free: &FreeSpace,
    clearance_m: f64,
) -> bool {
    legs(from, way).all(|(a, b)| straight_over_unknown(moving, a, b, obstacles, free, clearance_m))
}

/// The legs of `way` from `from`: (start, end) of each straight move.
fn legs<'a>(
    from: &'a Transform,
    way: &'a [Transform],
) -> impl Iterator<Item = (&'a Transform, &'a Transform)> {
    std::iter::once(from).chain(way.iter()).zip(way.iter())
}

/// Ways for a move that cannot go straight, shortest first, for each leg to be checked
/// with [`straight_over_unknown`] (the last point is `to`): up or down at the start to a
/// crossing height, across, down or up at the end — from the higher end's height up to
/// below the safe height (a crossing at the safe height is [`clearance::plan_route`]'s) —
/// and, at the lower end's height, around a near corner of the table (two low views beside
/// the table on different sides: the way across the table would have to rise over what may
/// stand on it unseen). The start's orientation is kept up to the crossing, the end's from
/// there.
fn low_ways(from: &Transform, to: &Transform, table: &Table, safe_z_m: f64) -> Vec<Vec<Transform>> {
    let (a, b) = (from.translation.vector, to.translation.vector);
    let length = |r: &[Transform]| {
        legs(from, r)
            .map(|(p, q)| (q.translation.vector - p.translation.vector).norm())
            .sum::<f64>()
    };
    let at = |pose: &Transform, p: Vector3<f64>| {
        let mut t = *pose;
        t.translation.vector = p;
        t
    };
    let mut ways: Vec<Vec<Transform>> = Vec::new();
    let mut h = a.z.max(b.z);
    while h < safe_z_m - 0.01 {
        let up = at(from, Vector3::new(a.x, a.y, h));
        let over = at(to, Vector3::new(b.x, b.y, h));
        let mut r: Vec<Transform> = Vec::new();
        if (h - a.z).abs() > 1e-3 {
            r.push(up);
        }
        if (h - b.z).abs() > 1e-3 {
            r.push(over);
        }
        r.push(*to);
        ways.push(r);
        h += LOW_CROSSING_STEP_M;
    }
    let z = a.z.min(b.z);
    let width = table.size_m[1];
    let mid = from.lerp_slerp(to, 0.5);
    for (corner, out) in [([0.0, 0.0], [-1.0, -1.0]), ([0.0, width], [-1.0, 1.0])] {
        for d in CORNER_OFFSETS_M {
            let p = table.robot_from_table
                * Point3::new(corner[0] + out[0] * d, corner[1] + out[1] * d, 0.0);
            let mut r = Vec::new();
            if (z - a.z).abs() > 1e-3 {
                r.push(at(from, Vector3::new(a.x, a.y, z)));
            }
            r.push(at(&mid, Vector3::new(p.x, p.y, z)));
            if (z - b.z).abs() > 1e-3 {
                r.push(at(to, Vector3::new(b.x, b.y, z)));
            }
            r.push(*to);
            ways.push(r);
        }
    }
    ways.sort_by(|p, q| length(p).total_cmp(&length(q)));
    ways
}

/// Steps of the crossing heights [`low_ways`] tries (m).
const LOW_CROSSING_STEP_M: f64 = 0.03;

/// How far out from a near corner of the table, along both edges, the ways around it
/// pass (m): the hand's corners must stay off the table's margin.
const CORNER_OFFSETS_M: [f64; 2] = [0.12, 0.2];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::BoxShape;
    use nalgebra::{Translation3, UnitQuaternion};

    // The paper cell's tuning (cells/paper.toml).
    const UNKNOWN_TOP_M: f64 = 0.215;
    const CLEARANCE_M: f64 = 0.005;

    fn straight_over_unknown(
        moving: &clearance::Moving,
        from: &Transform,
        to: &Transform,
        obstacles: &[clearance::KnownBox],
        table: &Table,
    ) -> bool {
        let free = FreeSpace {
            table: *table,
            unknown_top_m: UNKNOWN_TOP_M,
        };
        super::straight_over_unknown(moving, from, to, obstacles, &free, CLEARANCE_M)
    }

    fn way_over_unknown(
        moving: &clearance::Moving,
        from: &Transform,
        way: &[Transform],
        obstacles: &[clearance::KnownBox],
        table: &Table,
    ) -> bool {
        let free = FreeSpace {
            table: *table,
            unknown_top_m: UNKNOWN_TOP_M,
        };
        super::way_over_unknown(moving, from, way, obstacles, &free, CLEARANCE_M)
    }

    #[test]
    fn only_a_straight_way_down_of_a_hand_pointing_down_is_watched() {
        let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let side = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        let at = |x: f64, z: f64, r: UnitQuaternion<f64>| {
            Transform::from_parts(Translation3::new(x, 0.0, z), r)
        };
        assert!(watched_descent(&at(0.5, 0.38, down), &at(0.5, 0.13, down)));
        // Up, across, too short, or a hand pointing sideways: not.
        assert!(!watched_descent(&at(0.5, 0.13, down), &at(0.5, 0.38, down)));
        assert!(!watched_descent(&at(0.4, 0.38, down), &at(0.5, 0.13, down)));
        assert!(!watched_descent(&at(0.5, 0.16, down), &at(0.5, 0.13, down)));
        assert!(!watched_descent(&at(0.5, 0.38, side), &at(0.5, 0.13, side)));
        // A side grasp's slide in along its approach axis (+x here) is watched; across
        // it, or backwards, not.
        assert!(watched_leg(&at(0.4, 0.13, side), &at(0.5, 0.13, side)));
        assert!(!watched_descent(&at(0.4, 0.13, side), &at(0.5, 0.13, side)));
        assert!(!watched_leg(&at(0.5, 0.13, side), &at(0.4, 0.13, side)));
        assert!(!watched_leg(&at(0.5, 0.38, side), &at(0.5, 0.13, side)));
        assert!(watched_leg(&at(0.5, 0.38, down), &at(0.5, 0.13, down)));
    }

    #[test]
    fn a_straight_move_is_taken_only_over_what_may_be_unseen_and_clear_of_the_known() {
        let moving = clearance::Moving::hand(&HandModel::paper_like(), 0.1);
        let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let hand_at = |x: f64, z: f64| Transform::from_parts(Translation3::new(x, 0.0, z), down);
        // Hand origin heights whose lowest point is 30 mm over, and 30 mm under, the limit.
        let drop = 0.5 - moving.lowest_z(&hand_at(0.0, 0.5));
        let (high, low) = (UNKNOWN_TOP_M + drop + 0.03, UNKNOWN_TOP_M + drop - 0.03);
        // The table under the whole way, from x = 0.2 to 0.8.
        let table = Table {
            robot_from_table: Transform::translation(0.2, -0.3, 0.0),
            size_m: [0.6, 0.6],
            thickness_m: 0.02,
            sigma_m: 0.001,
        };
        let (a, b) = (hand_at(0.3, high), hand_at(0.7, high));
        assert!(straight_over_unknown(&moving, &a, &b, &[], &table));
        assert!(!straight_over_unknown(
            &moving,
            &a,
            &hand_at(0.7, low),
            &[],
            &table
        ));
        // Low beside the table (in front of its near edge): free; low into it: not.
        let (c, d) = (hand_at(-0.05, low), hand_at(0.0, 0.12));
        assert!(straight_over_unknown(&moving, &c, &d, &[], &table));
        assert!(!straight_over_unknown(
            &moving,
            &c,
            &hand_at(0.3, low),
            &[],
            &table
        ));
        // A known box that reaches up into the way (over the fingertips, to the palm).
        let top = high + 0.10;
        let tall = clearance::KnownBox {
            robot_from_object: Transform::translation(0.5, 0.0, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, top / 2.0),
                half_extents_m: Vector3::new(0.06, 0.06, top / 2.0),
            },
        };
        assert!(!straight_over_unknown(&moving, &a, &b, &[tall], &table));
    }

    #[test]
    fn a_move_that_cannot_go_straight_rises_only_as_high_as_it_must_or_goes_round_a_corner() {
        let moving = clearance::Moving::hand(&HandModel::paper_like(), 0.1);
        let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let hand_at =
            |x: f64, y: f64, z: f64| Transform::from_parts(Translation3::new(x, y, z), down);
        let drop = 0.5 - moving.lowest_z(&hand_at(0.0, 0.0, 0.5));
        let high = UNKNOWN_TOP_M + drop + 0.03;
        let table = Table {
            robot_from_table: Transform::translation(0.3, -0.3, 0.0),
            size_m: [0.6, 0.6],
            thickness_m: 0.02,
            sigma_m: 0.001,
        };
        let safe_z = 0.6;
        let first_clear = |from: &Transform, to: &Transform| {
            low_ways(from, to, &table, safe_z)
                .into_iter()
                .find(|r| way_over_unknown(&moving, from, r, &[], &table))
        };
        // Low in front of the near edge to high over the table: straight up to the
        // target's height, then across (not up to the safe height).
        let (low, over) = (hand_at(0.15, 0.0, 0.12), hand_at(0.5, 0.0, high));
        assert!(!straight_over_unknown(&moving, &low, &over, &[], &table));
        let r = first_clear(&low, &over).expect("a way");
        assert_eq!(r.len(), 2, "{r:?}");
        assert!((r[0].translation.z - high).abs() < 1e-9);
        assert_eq!(r[1], over);
        // Low in front of the near edge to low beside the right edge: round the near right
        // corner at that height, outside the table.
        let side = hand_at(0.5, -0.45, 0.12);
        assert!(!straight_over_unknown(&moving, &low, &side, &[], &table));
        let r = first_clear(&low, &side).expect("a way");
        assert_eq!(r.len(), 2, "{r:?}");
        let corner = r[0].translation.vector;
        assert!(corner.x < 0.3 && corner.y < -0.3 && (corner.z - 0.12).abs() < 1e-9);
        // Every way ends at the target, shortest first.
        let ways = low_ways(&low, &side, &table, safe_z);
        assert!(ways.iter().all(|w| w.last() == Some(&side)));
    }
}
