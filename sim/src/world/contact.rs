//! Swept hand motion and collisions; what is between the fingers; grasp and release.

use super::body::{Body, box_center_half, pvec};
use super::error::WorldError;
use super::hand::HandPart;
use super::{ObjectState, Pose, World};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::query::{ShapeCastOptions, cast_shapes};

/// Longest translation of one sub-step of [`World::move_hand`], metres.
pub const MAX_STEP_M: f64 = 0.002;
/// Largest rotation of one sub-step, radians (1°).
pub const MAX_STEP_RAD: f64 = std::f64::consts::PI / 180.0;
/// Most sub-steps of one move (longer moves are sub-stepped more coarsely).
pub const MAX_STEPS: usize = 20_000;
/// Penetration below which two bodies only touch (f32 geometry, resting contact), metres.
pub const CONTACT_TOLERANCE_M: f64 = 0.0005;
/// How far a body may poke past an inner finger face and still count as between the
/// fingers (the jaws just touching it), metres.
pub const BETWEEN_TOLERANCE_M: f64 = 0.001;

/// What moved into something.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mover {
    /// A part of the hand.
    Hand(HandPart),
    /// The object held (index).
    Held(usize),
}

/// What was hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Obstacle {
    /// An object (index), not the one held.
    Object(usize),
    Table,
    /// A container (index into the scene's containers): its floor or a wall.
    Container(usize),
}

/// A new contact: a hand part with an object that is not held, with the table or a
/// container; or the held object with anything.
#[derive(Debug, Clone, PartialEq)]
pub struct Collision {
    pub mover: Mover,
    pub obstacle: Obstacle,
    /// "the left finger hit juice_250ml".
    pub what: String,
    /// A point of the contact, robot frame.
    pub point_m: Vector3<f64>,
    /// How deep the bodies overlapped at the sub-step it was found, metres.
    pub depth_m: f64,
    /// The hand at that sub-step, and its opening.
    pub robot_from_hand: Pose,
    pub opening_m: f64,
    /// Which call of [`World::move_hand`] (1 = the first) and which of its sub-steps.
    pub move_count: u64,
    pub step: usize,
}

/// What a released object landed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Support {
    Table,
    /// A container (index): its floor or a wall's rim.
    Container(usize),
    /// Another object (index).
    Object(usize),
    /// Nothing below: the floor.
    Floor,
}

/// Where a released object ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Release {
    pub object: usize,
    pub name: String,
    pub state: ObjectState,
    pub support: Support,
    /// Its new pose.
    pub robot_from_object: Pose,
    /// How far it fell, metres.
    pub drop_m: f64,
}

/// Rotation part of the way from `a` to `b` at `s ∈ [0, 1]` (shortest arc, no panic at
/// 180°).
fn interpolate(a: &Pose, b: &Pose, s: f64) -> Pose {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let delta = a.rotation.inverse() * b.rotation;
    let r = match delta.axis_angle() {
        Some((axis, angle)) => a.rotation * UnitQuaternion::from_axis_angle(&axis, angle * s),
        None => a.rotation,
    };
    Pose::from_parts(Translation3::from(t), r)
}

fn pose_is_finite(p: &Pose) -> bool {
    p.translation.vector.iter().all(|v| v.is_finite())
        && p.rotation.coords.iter().all(|v| v.is_finite())
        && (p.rotation.coords.norm() - 1.0).abs() < 1e-3
}

/// y range (hand frame) of the part of `body` inside the slab `|x| ≤ hx`, `z0 ≤ z ≤ z1`
/// (hand frame, y unbounded): exact, from the vertices of the intersection polytope.
fn y_range_in_slab(
    hand_from_center: &Pose,
    half: &Vector3<f64>,
    hx: f64,
    z0: f64,
    z1: f64,
) -> Option<(f64, f64)> {
    const E: f64 = 1e-9;
    let in_slab = |p: &Vector3<f64>| p.x.abs() <= hx + E && p.z >= z0 - E && p.z <= z1 + E;
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    let mut take = |p: &Vector3<f64>| {
        lo = lo.min(p.y);
        hi = hi.max(p.y);
    };
    // Box vertices and edges (hand frame).
    let corner = |i: usize| {
        let l = Vector3::new(
            if i & 1 == 0 { -half.x } else { half.x },
            if i & 2 == 0 { -half.y } else { half.y },
            if i & 4 == 0 { -half.z } else { half.z },
        );
        (hand_from_center * Point3::from(l)).coords
    };
    let corners: Vec<Vector3<f64>> = (0..8).map(corner).collect();
    for c in &corners {
        if in_slab(c) {
            take(c);
        }
    }
    // Edges of the box against the slab's planes.
    for i in 0..8 {
        for bit in [1usize, 2, 4] {
            let j = i | bit;
            if j == i {
                continue;
            }
            let (a, b) = (corners[i], corners[j]);
            let d = b - a;
            for (k, v) in [(0usize, hx), (0, -hx), (2, z0), (2, z1)] {
                if d[k].abs() < 1e-15 {
                    continue;
                }
                let t = (v - a[k]) / d[k];
                if (0.0..=1.0).contains(&t) {
                    let p = a + d * t;
                    if in_slab(&p) {
                        take(&p);
                    }
                }
            }
        }
    }
    // The slab's four edges (lines along y) against the box.
    let center_from_hand = hand_from_center.inverse();
    for (x, z) in [(hx, z0), (hx, z1), (-hx, z0), (-hx, z1)] {
        let o = center_from_hand * Point3::new(x, 0.0, z);
        let d = center_from_hand.rotation * Vector3::y();
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        let mut empty = false;
        for k in 0..3 {
            if d[k].abs() < 1e-12 {
                if o[k].abs() > half[k] + E {
                    empty = true;
                }
                continue;
            }
            let (mut a, mut b) = ((-half[k] - o[k]) / d[k], (half[k] - o[k]) / d[k]);
            if a > b {
                std::mem::swap(&mut a, &mut b);
            }
            t0 = t0.max(a);
            t1 = t1.min(b);
        }
        if !empty && t0 <= t1 + E && t0.is_finite() && t1.is_finite() {
            take(&Vector3::new(x, t0, z));
            take(&Vector3::new(x, t1, z));
        }
    }
    (lo <= hi).then_some((lo, hi))
}

impl World {
    fn hand_bodies(&self, pose: &Pose, opening: f64) -> [(HandPart, Body); 3] {
        self.spec.hand.boxes(opening).map(|b| {
            (
                b.part,
                Body::new(pose * Translation3::from(b.center_m), b.half_extents_m),
            )
        })
    }

    /// Every contact between movers and obstacles at the current state.
    pub(super) fn contacts_now(&self) -> Vec<(Mover, Obstacle, f64, Vector3<f64>)> {
        self.contacts_at(&self.hand_pose, self.opening_m)
    }

    fn contacts_at(&self, pose: &Pose, opening: f64) -> Vec<(Mover, Obstacle, f64, Vector3<f64>)> {
        let held = self.grasped();
        let mut out = Vec::new();
        let mut check = |m: Mover, a: &Body| {
            for (i, b) in self.object_bodies.iter().enumerate() {
                if Some(i) == held {
                    continue;
                }
                if let Some((d, p)) = a.penetration(b, CONTACT_TOLERANCE_M) {
                    out.push((m, Obstacle::Object(i), d, p));
                }
            }
            for (o, b) in &self.statics {
                if let Some((d, p)) = a.penetration(b, CONTACT_TOLERANCE_M) {
                    out.push((m, *o, d, p));
                }
            }
        };
        for (part, b) in self.hand_bodies(pose, opening) {
            check(Mover::Hand(part), &b);
        }
        if let Some(i) = held
            && let Some(b) = self.object_bodies.get(i)
        {
            check(Mover::Held(i), b);
        }
        // One entry per pair (a container has five bodies): the deepest.
        out.sort_by(|a, b| b.2.total_cmp(&a.2));
        let mut seen: Vec<(Mover, Obstacle)> = Vec::new();
        out.retain(|c| {
            if seen.contains(&(c.0, c.1)) {
                false
            } else {
                seen.push((c.0, c.1));
                true
            }
        });
        out
    }

    /// Take the current contacts as ongoing (not new).
    fn resync_contacts(&mut self) {
        self.contacts = self.contacts_now().iter().map(|c| (c.0, c.1)).collect();
    }

    fn place_held(&mut self) {
        if let Some((i, hand_from_object)) = self.held
            && let (Some(o), Some(b)) = (self.objects.get_mut(i), self.object_bodies.get_mut(i))
        {
            o.robot_from_object = self.hand_pose * hand_from_object;
            let (c, _) = box_center_half(&o.description.shape);
            b.set_pose(o.robot_from_object * Translation3::from(c));
        }
    }

    /// Move the hand (and a held object with it) from its current pose to
    /// `robot_from_hand` with jaw opening `opening_m` (clamped to the hand's range), swept
    /// in sub-steps of at most 2 mm, 1° and 2 mm of opening so nothing tunnels. The hand
    /// always arrives (the world is kinematic); every new contact on the way is recorded
    /// (see [`World::collisions`]) and the first is returned: a hand part with an object
    /// that is not held, with the table or a container, or the held object with anything.
    /// A contact that already existed before the move is not new. While the jaw closes, the
    /// fingers meeting the object that was between them when the move began
    /// ([`World::object_between_fingers`]) is not a collision (the palm meeting it is).
    /// A non-finite pose is ignored (the hand stays, `None`).
    pub fn move_hand(&mut self, robot_from_hand: &Pose, opening_m: f64) -> Option<Collision> {
        if !pose_is_finite(robot_from_hand) {
            return None;
        }
        self.moves += 1;
        let from = self.hand_pose;
        let to = Pose::from_parts(
            robot_from_hand.translation,
            UnitQuaternion::new_normalize(robot_from_hand.rotation.into_inner()),
        );
        let open0 = self.opening_m;
        let open1 = self.spec.hand.clamp_opening(opening_m);
        let dt = (to.translation.vector - from.translation.vector).norm();
        let dr = from.rotation.angle_to(&to.rotation);
        let n = [
            (dt / MAX_STEP_M).ceil(),
            (dr / MAX_STEP_RAD).ceil(),
            ((open1 - open0).abs() / MAX_STEP_M).ceil(),
            1.0,
        ]
        .into_iter()
        .fold(1.0f64, f64::max)
        .min(MAX_STEPS as f64) as usize;
        let closing_on = if open1 < open0 {
            self.object_between_fingers().map(|(i, _)| i)
        } else {
            None
        };
        let mut first = None;
        for step in 1..=n {
            let s = step as f64 / n as f64;
            self.hand_pose = if step == n {
                to
            } else {
                interpolate(&from, &to, s)
            };
            self.opening_m = open0 + (open1 - open0) * s;
            self.place_held();
            let now = self.contacts_now();
            for &(m, o, depth, point) in &now {
                if self.contacts.contains(&(m, o)) {
                    continue;
                }
                let exempt = matches!(
                    (m, o, closing_on),
                    (Mover::Hand(HandPart::LeftFinger | HandPart::RightFinger), Obstacle::Object(i), Some(k)) if i == k
                );
                if exempt {
                    continue;
                }
                let c = Collision {
                    mover: m,
                    obstacle: o,
                    what: self.describe(m, o),
                    point_m: point,
                    depth_m: depth,
                    robot_from_hand: self.hand_pose,
                    opening_m: self.opening_m,
                    move_count: self.moves,
                    step,
                };
                if first.is_none() {
                    first = Some(c.clone());
                }
                self.collisions.push(c);
            }
            self.contacts = now.iter().map(|c| (c.0, c.1)).collect();
        }
        first
    }

    /// The object between the fingers (the jaws closing would meet it with both inner
    /// faces: its part inside the fingers' slab lies within the opening, ±1 mm) and its
    /// width along the jaw direction there (what the jaw closes to). The widest when
    /// several are; the held object counts. `None` when nothing is between the fingers.
    pub fn object_between_fingers(&self) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for i in 0..self.objects.len() {
            if let Some(w) = self.width_between_fingers(i)
                && best.is_none_or(|b| w > b.1)
            {
                best = Some((i, w));
            }
        }
        best
    }

    fn width_between_fingers(&self, i: usize) -> Option<f64> {
        let b = self.object_bodies.get(i)?;
        let (c, half_channel) = self.spec.hand.channel(self.opening_m);
        let channel_center = self.hand_pose * Point3::from(c);
        if (channel_center.coords - b.center()).norm() > b.radius_m + half_channel.norm() {
            return None;
        }
        let hand_from_center = self.hand_pose.inverse() * b.robot_from_center;
        let fz = self.spec.hand.finger_size_m.z;
        let (lo, hi) = y_range_in_slab(
            &hand_from_center,
            &b.half_extents_m,
            half_channel.x,
            -fz,
            0.0,
        )?;
        let lim = half_channel.y + BETWEEN_TOLERANCE_M;
        (lo >= -lim && hi <= lim && hi - lo > 1e-4).then_some(hi - lo)
    }

    /// Put the hand at `robot_from_hand` with `opening_m` without sweeping the way there
    /// (a start, a reset). Contacts at the new pose that did not exist are recorded and the
    /// first is returned, as by [`World::move_hand`]; the held object comes along.
    pub fn place_hand(&mut self, robot_from_hand: &Pose, opening_m: f64) -> Option<Collision> {
        if !pose_is_finite(robot_from_hand) {
            return None;
        }
        let here = Pose::from_parts(
            robot_from_hand.translation,
            UnitQuaternion::new_normalize(robot_from_hand.rotation.into_inner()),
        );
        // A one-step move.
        self.hand_pose = here;
        self.opening_m = self.spec.hand.clamp_opening(opening_m);
        self.moves += 1;
        self.place_held();
        let now = self.contacts_now();
        let mut first = None;
        for &(m, o, depth, point) in &now {
            if self.contacts.contains(&(m, o)) {
                continue;
            }
            let c = Collision {
                mover: m,
                obstacle: o,
                what: self.describe(m, o),
                point_m: point,
                depth_m: depth,
                robot_from_hand: self.hand_pose,
                opening_m: self.opening_m,
                move_count: self.moves,
                step: 1,
            };
            if first.is_none() {
                first = Some(c.clone());
            }
            self.collisions.push(c);
        }
        self.contacts = now.iter().map(|c| (c.0, c.1)).collect();
        first
    }

    /// Attach object `object` to the hand: from now on it moves rigidly with it. It must be
    /// between the fingers and nothing may be held.
    pub fn grasp(&mut self, object: usize) -> Result<(), WorldError> {
        if object >= self.objects.len() {
            return Err(WorldError::NoSuchObject {
                index: object,
                count: self.objects.len(),
            });
        }
        if let Some((i, _)) = self.held {
            return Err(WorldError::AlreadyGrasping(i));
        }
        if self.width_between_fingers(object).is_none() {
            return Err(WorldError::NotBetweenFingers(object));
        }
        let hand_from_object = self.hand_pose.inverse() * self.objects[object].robot_from_object;
        self.held = Some((object, hand_from_object));
        self.objects[object].state = ObjectState::Grasped;
        self.resync_contacts();
        Ok(())
    }

    /// Let go of the held object: it turns to rest on its box face nearest to downwards
    /// (about its centre), then drops straight down onto whatever is below — a container
    /// (state `InContainer`), the table (`OnTable`), another object (its state), or the
    /// floor (`Elsewhere`; so is a container's rim). `None` when nothing is held.
    pub fn release(&mut self) -> Option<Release> {
        let (i, _) = self.held.take()?;
        let o = self.objects.get(i)?.clone();
        let (c_local, half) = box_center_half(&o.description.shape);
        // Level it.
        let r = o.robot_from_object.rotation;
        let mut down = Vector3::z();
        let mut lowest = f64::INFINITY;
        for k in 0..3 {
            for sign in [1.0, -1.0] {
                let d = r * Vector3::ith(k, sign);
                if d.z < lowest {
                    lowest = d.z;
                    down = d;
                }
            }
        }
        let level = UnitQuaternion::rotation_between(&down, &(-Vector3::z()))
            .unwrap_or_else(UnitQuaternion::identity);
        let centre = o.robot_from_object * Point3::from(c_local);
        let robot_from_object = Translation3::from(centre.coords)
            * level
            * Translation3::from(-centre.coords)
            * o.robot_from_object;
        let mut body = Body::of_object(&robot_from_object, &o.description.shape);
        let bottom = body
            .corners()
            .iter()
            .map(|c| c.z)
            .fold(f64::INFINITY, f64::min);
        let fall_max = (bottom - self.spec.floor_z_m).max(0.0);
        let mut hit: Option<(f64, Support)> = None;
        let opts = ShapeCastOptions {
            max_time_of_impact: fall_max as f32,
            stop_at_penetration: false,
            ..ShapeCastOptions::with_max_time_of_impact(fall_max as f32)
        };
        let mut consider = |other: &Body, s: Support| {
            if let Ok(Some(h)) = cast_shapes(
                &body.parry_pose,
                pvec(&-Vector3::z()),
                &body.cuboid,
                &other.parry_pose,
                pvec(&Vector3::zeros()),
                &other.cuboid,
                opts,
            ) {
                let t = h.time_of_impact as f64;
                if hit.is_none_or(|b| t < b.0) {
                    hit = Some((t, s));
                }
            }
        };
        for (k, b) in self.object_bodies.iter().enumerate() {
            if k != i {
                consider(b, Support::Object(k));
            }
        }
        for (ob, b) in &self.statics {
            let s = match ob {
                Obstacle::Container(c) => Support::Container(*c),
                _ => Support::Table,
            };
            consider(b, s);
        }
        let (drop_m, support) = hit.unwrap_or((fall_max, Support::Floor));
        let landed = Translation3::new(0.0, 0.0, -drop_m) * robot_from_object;
        body.set_pose(landed * Translation3::from(c_local));
        let _ = half;
        // Where is it?
        // In a container: centre over its floor, bottom below its rim (a tall object
        // standing in a low bin sticks out and still counts).
        let centre = body.center();
        let bottom_z = body
            .corners()
            .iter()
            .map(|p| p.z)
            .fold(f64::INFINITY, f64::min);
        let inside = self.spec.containers.iter().position(|c| {
            let l = c
                .robot_from_container
                .inverse_transform_point(&Point3::from(centre));
            let bottom = c
                .robot_from_container
                .inverse_transform_point(&Point3::new(centre.x, centre.y, bottom_z));
            l.x.abs() <= c.inner_size_m[0] / 2.0
                && l.y.abs() <= c.inner_size_m[1] / 2.0
                && bottom.z < c.height_m
        });
        let state = match (support, inside) {
            (Support::Container(c), Some(k)) if c == k => {
                ObjectState::InContainer(self.spec.containers[k].name.clone())
            }
            (Support::Object(k), _) => match self.objects.get(k).map(|o| &o.state) {
                Some(ObjectState::InContainer(n)) => ObjectState::InContainer(n.clone()),
                Some(ObjectState::OnTable) => ObjectState::OnTable,
                _ => ObjectState::Elsewhere,
            },
            (Support::Table, _) => ObjectState::OnTable,
            _ => ObjectState::Elsewhere,
        };
        if let (Some(w), Some(b)) = (self.objects.get_mut(i), self.object_bodies.get_mut(i)) {
            w.robot_from_object = landed;
            w.state = state.clone();
            *b = body;
        }
        self.resync_contacts();
        Some(Release {
            object: i,
            name: o.name,
            state,
            support,
            robot_from_object: landed,
            drop_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slab_y_range_is_exact() {
        let half = Vector3::new(0.02, 0.03, 0.04);
        // Box centred ahead of the fingertips, axis-aligned: fully inside the slab in z.
        let p = Pose::from_parts(
            Translation3::new(0.0, 0.0, -0.045),
            UnitQuaternion::identity(),
        );
        let (lo, hi) = y_range_in_slab(&p, &half, 0.015, -0.09, 0.0).unwrap();
        assert!((lo + 0.03).abs() < 1e-9 && (hi - 0.03).abs() < 1e-9);
        // Turned 45° about z: the y extent of the part within |x| ≤ 15 mm.
        let p = Pose::from_parts(
            Translation3::new(0.0, 0.0, -0.045),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_4),
        );
        let (lo, hi) = y_range_in_slab(&p, &half, 0.015, -0.09, 0.0).unwrap();
        // Face y' = +0.03 at 45°: along x = 0 the box reaches y where ...: the extreme is
        // attained on the slab edge x = -0.015: y = (0.03·√2) - ... just check symmetric and bounded.
        assert!(
            (lo + hi).abs() < 1e-9 && hi > 0.03 && hi < 0.05,
            "{lo} {hi}"
        );
        // Entirely beyond the fingertips.
        let p = Pose::from_parts(
            Translation3::new(0.0, 0.0, 0.05),
            UnitQuaternion::identity(),
        );
        assert!(y_range_in_slab(&p, &half, 0.015, -0.09, 0.0).is_none());
        // Entirely beside the slab.
        let p = Pose::from_parts(
            Translation3::new(0.05, 0.0, -0.04),
            UnitQuaternion::identity(),
        );
        assert!(y_range_in_slab(&p, &half, 0.015, -0.09, 0.0).is_none());
    }

    #[test]
    fn interpolation_handles_half_turns() {
        let a = Pose::identity();
        let b = Pose::from_parts(
            Translation3::new(1.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        let m = interpolate(&a, &b, 0.5);
        assert!((m.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        assert!((m.translation.x - 0.5).abs() < 1e-12);
        let e = interpolate(&a, &b, 1.0);
        assert!(e.rotation.angle_to(&b.rotation) < 1e-9);
    }
}
