//! The looks at one mark: centred on along its line of sight, zoomed, from straight above, and
//! from around an unread one; the repeated measurement there, and whether it read the mark
//! looked at.

use nalgebra::{UnitQuaternion, Vector3};

use perception::geometry::look_at;

use super::routing::{ROUTE_STEP_M, straight_over_unknown, way_over_unknown};
use super::sightings::{TABLE_NAME, Target};
use super::{Step, Task, vec3};
use crate::clearance;
use crate::planning::HandModel;
use crate::planning::frames::Transform;
use crate::views::{fingers_up, turned_view, views_around};

impl Task<'_> {
    /// Looks at the mark of `target` until it reads, or every look was taken: centred on
    /// along the line of sight it was seen on (or the camera turned to it where it was seen
    /// from, or back at that view), zoomed, from straight above, from around it. What the
    /// last look got.
    pub(super) fn look_at_target(&mut self, target: &Target) -> Step<Measured> {
        let Target {
            point,
            towards_camera,
            seen_from,
            object,
        } = target;
        let point = *point;
        // First along the very line of sight it was seen on (free of anything, or the
        // mark would not have been seen), moving the camera straight in from that view.
        // When that would take the hand low over what may not be known yet, or there
        // is no clear way in, it is looked at again from the search view, zoomed.
        // Else the camera is turned, where it saw the mark, to put the mark in the middle
        // of the image (seen at the image's edge it may be cut off, and zooming would lose
        // it): its line of sight is free, and its direction is known whatever its depth.
        let (on_ray, high) = self.centring_view(&point, towards_camera);
        let mut outcome = Measured::Unread;
        let mut looking = false;
        // A mark read from the search view reads here too, most likely: no probe.
        let probe = object.is_none();
        let aim = Aim {
            eye: seen_from.translation.vector,
            point,
            object: object.clone(),
        };
        if high && self.zoom_in(seen_from, &on_ray, &point)? {
            looking = true;
            outcome = self.measure_here(1.0, probe, &aim)?;
        } else if let Some(turned) = self.turned_view(seen_from, &point)
            && self.camera_to_except(&turned, &point, "turn to a mark")?
        {
            looking = true;
            outcome = self.measure_here(1.0, probe, &aim)?;
        } else if self.camera_to_except(seen_from, &point, "back to the search view")? {
            looking = true;
        }
        if outcome == Measured::Read {
            return Ok(outcome);
        }
        // Seen but not read there: zoom in (the mark twice as large in the image).
        if looking && outcome == Measured::Unread {
            outcome = self.measure_here(self.cfg.tuning.unread_zoom, true, &aim)?;
        }
        // Still not read: from straight above it (a mark facing up, or one seen too
        // obliquely from the side).
        if outcome == Measured::Unread && self.look_from_above(&point)? {
            outcome = self.measure_here(1.0, true, &aim)?;
            if outcome == Measured::Unread {
                outcome = self.measure_here(self.cfg.tuning.unread_zoom, true, &aim)?;
            }
            if outcome == Measured::Nothing {
                outcome = Measured::Unread;
            }
        }
        // Still not read: from other sides (a mark on a curved surface is read only
        // nearly head-on).
        // Not for a mark whose line of sight meets a known object: a mark of that
        // object, most likely, that did not read (what is known is opaque).
        if outcome == Measured::Unread && !self.spot_explained(&point) {
            outcome = self.look_around(&aim)?;
        }
        tracing::debug!(
            "target at {:?} ({:?}): {outcome:?}",
            point.as_slice(),
            aim.object
        );
        Ok(outcome)
    }

    /// From the search view `from` (reached before: free), straight to the centring view
    /// `to` on its line of sight, if that move is clear of what is known.
    pub(super) fn zoom_in(
        &mut self,
        from: &Transform,
        to: &Transform,
        mark: &Vector3<f64>,
    ) -> Step<bool> {
        let inv = self.cfg.hand_from_camera.inverse();
        let (hand_from, hand_to) = (from * inv, to * inv);
        if hand_to.translation.z < self.cfg.min_view_hand_z_m || !self.cfg.in_workspace(&hand_to) {
            return Ok(false);
        }
        let opening = self
            .link
            .last_state
            .as_ref()
            .map_or(HandModel::paper_like().max_opening_m, |s| {
                s.gripper.opening_m
            });
        // The mark looked at is no obstacle to looking at it.
        let obstacles = self.known_boxes_except(mark);
        if !clearance::path_clear(
            &HandModel::paper_like(),
            opening,
            &hand_from,
            &hand_to,
            &obstacles,
            self.cfg.tuning.clearance_m,
            ROUTE_STEP_M,
        ) {
            return Ok(false);
        }
        // From where the hand is straight to the centring view when the whole way is over
        // what may be unseen; else back to the search view and in along the line of sight.
        let moving = clearance::Moving::hand(&HandModel::paper_like(), opening);
        let (free, margin) = (self.cfg.free_space(), self.cfg.tuning.clearance_m);
        if let Some(now) = self.hand_pose()
            && straight_over_unknown(&moving, &now, &hand_to, &obstacles, &free, margin)
        {
            self.move_to(&hand_to, true, "to the centring view")?;
            return Ok(true);
        }
        // In from the search view with all that moves kept over what may stand unseen (or
        // beside the table): the line of sight is free, but not the space the hand sweeps
        // beside it — a turn on the way swings the fingers down (`scene_10057_…` in
        // tests/tests/scenes.rs). Else turned at the search view first, then in; else not
        // this way.
        let mut turned = hand_from;
        turned.rotation = hand_to.rotation;
        let Some(legs) = [vec![hand_to], vec![turned, hand_to]]
            .into_iter()
            .find(|way| way_over_unknown(&moving, &hand_from, way, &obstacles, &free, margin))
        else {
            return Ok(false);
        };
        if !self.transit_checked(&hand_from, opening, true, "back to the search view")? {
            return Ok(false);
        }
        for leg in &legs {
            self.move_to(leg, true, "zoom in on a mark")?;
        }
        Ok(true)
    }

    /// The height of the lowest point of the hand, at the current jaw opening, for a camera
    /// pose.
    pub(super) fn hand_lowest_z(&self) -> impl Fn(&Transform) -> f64 + use<> {
        let inv = self.cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        move |camera| moving.lowest_z(&(camera * inv))
    }

    /// The camera where it was at `seen_from`, turned to look at `point` (a mark on its line
    /// of sight: in the middle of the image, however far along it is), raised in steps of
    /// 20 mm (at most 100 mm) until the whole hand is over the unknown top; `None` when
    /// it does not get there.
    pub(super) fn turned_view(
        &self,
        seen_from: &Transform,
        point: &Vector3<f64>,
    ) -> Option<Transform> {
        let hand_lowest_z = self.hand_lowest_z();
        turned_view(
            seen_from,
            point,
            &hand_lowest_z,
            self.cfg.tuning.unknown_top_m,
        )
    }

    /// The view to centre on a mark seen from `towards_camera`: on that line of sight at the
    /// centring distance, or farther out, or looking more steeply down, whichever first
    /// keeps the whole hand over the unknown top (something not yet known may stand
    /// under it); the highest of them when none does.
    pub(super) fn centring_view(
        &self,
        point: &Vector3<f64>,
        towards_camera: &Vector3<f64>,
    ) -> (Transform, bool) {
        let hand_lowest_z = self.hand_lowest_z();
        let mut best: Option<(f64, Transform)> = None;
        let axis = towards_camera.cross(&Vector3::z()).try_normalize(1e-9);
        for boost_deg in [0.0f64, 10.0, 20.0] {
            let dir = match axis {
                Some(a) if boost_deg > 0.0 => {
                    let d = UnitQuaternion::from_axis_angle(
                        &nalgebra::Unit::new_unchecked(a),
                        boost_deg.to_radians(),
                    ) * towards_camera;
                    if d.z > 0.97 {
                        continue;
                    }
                    d
                }
                _ => *towards_camera,
            };
            for extra in [0.0, 0.05, 0.10] {
                let view = fingers_up(&look_at(
                    &(point + dir * (self.cfg.tuning.centre_distance_m + extra)),
                    point,
                ));
                let lowest = hand_lowest_z(&view);
                if lowest >= self.cfg.tuning.unknown_top_m {
                    return (view, true);
                }
                if best.is_none_or(|(l, _)| lowest > l) {
                    best = Some((lowest, view));
                }
            }
        }
        best.map_or_else(
            || {
                (
                    fingers_up(&look_at(
                        &(point + towards_camera * self.cfg.tuning.centre_distance_m),
                        point,
                    )),
                    false,
                )
            },
            |(_, v)| (v, false),
        )
    }

    /// Looks at an unread mark at `point` (seen from `seen_from`) from up to
    /// the cell's `around_views` other sides ([`views_around`]) where the hand is in space
    /// known free or over the unknown top, and measures there (zoomed when still unread)
    /// until a mark is read.
    pub(super) fn look_around(&mut self, aim: &Aim) -> Step<Measured> {
        let point = &aim.point;
        let inv = self.cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        let cfg = self.cfg;
        let free = cfg.free_space();
        let views = views_around(
            point,
            &aim.eye,
            cfg.tuning.centre_distance_m,
            cfg.tuning.around_elevation_deg,
            &|c| {
                let hand = c * inv;
                moving.lowest_z(&hand) >= free.unknown_top_m
                    || free.contains(moving.corners_at(&hand))
            },
        );
        let mut outcome = Measured::Unread;
        for v in views.iter().take(cfg.tuning.around_views) {
            if !self.camera_to_except(v, point, "look around an unread mark")? {
                continue;
            }
            outcome = self.measure_here(1.0, true, aim)?;
            if outcome == Measured::Unread {
                outcome = self.measure_here(self.cfg.tuning.unread_zoom, true, aim)?;
            }
            if outcome == Measured::Read {
                return Ok(outcome);
            }
        }
        Ok(match outcome {
            Measured::Nothing => Measured::Unread,
            o => o,
        })
    }

    /// The camera straight over `point`, looking down from the centring distance (higher
    /// when the hand would come under the unknown top), if the way there is clear.
    pub(super) fn look_from_above(&mut self, point: &Vector3<f64>) -> Step<bool> {
        let hand_lowest_z = self.hand_lowest_z();
        let mut eye = point + Vector3::new(-0.02, 0.0, self.cfg.tuning.centre_distance_m);
        let view = loop {
            let v = fingers_up(&look_at(&eye, point));
            if hand_lowest_z(&v) >= self.cfg.tuning.unknown_top_m || eye.z > 0.6 {
                break v;
            }
            eye.z += 0.02;
        };
        self.camera_to_except(&view, point, "look from above")
    }

    /// Repeated measurement at the current view, at `zoom`, of the mark `aim` looks at. With
    /// `probe`, one frame first, and the repeated measurement only when that frame read it:
    /// most looks at a mark not read yet fail (it faces away, or is too oblique or cut
    /// off), and the frames after the first would be taken for nothing (a read does not
    /// depend on the frames before).
    pub(super) fn measure_here(&mut self, zoom: f64, probe: bool, aim: &Aim) -> Step<Measured> {
        let frames = self.cfg.frames_per_view;
        if probe && frames > 1 {
            let (first, _) = self.look(1, zoom, aim)?;
            if first != Measured::Read {
                return Ok(first);
            }
        }
        let (outcome, read) = self.look(frames, zoom, aim)?;
        self.rec.marks_measured += read as u64;
        Ok(outcome)
    }

    /// A capture of `frames` at `zoom` here: what its last frame saw of the mark `aim` looks
    /// at (read only when that mark read: another mark read in the same image — a table
    /// mark, a neighbour's — leaves it as unread as it was), and how many marks it read.
    fn look(&mut self, frames: u32, zoom: f64, aim: &Aim) -> Step<(Measured, usize)> {
        let reports = self.capture(frames, zoom)?;
        self.absorb_perception();
        let Some(r) = reports.last() else {
            return Ok((Measured::Nothing, 0));
        };
        let seen = &r.sightings[..(r.sightings_len as usize).min(r.sightings.len())];
        let read = seen.iter().filter(|s| s.read == 1).count();
        let aimed = seen.iter().any(|s| {
            s.read == 1
                && s.object_name.as_str() != TABLE_NAME
                && aim.meets(s.object_name.as_str(), &vec3(&s.robot_from_mark))
        });
        Ok((
            if aimed {
                Measured::Read
            } else if seen.is_empty() {
                Measured::Nothing
            } else {
                Measured::Unread
            },
            read,
        ))
    }
}

/// What a measurement at one view got.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(super) enum Measured {
    Nothing,
    Unread,
    Read,
}

/// A mark looked at: seen from `eye`, at about `point` on that line of sight (an unread
/// mark's depth is known only roughly), of `object` when it read there.
pub(super) struct Aim {
    pub(super) eye: Vector3<f64>,
    pub(super) point: Vector3<f64>,
    pub(super) object: Option<String>,
}

/// A mark read this close to the line of sight an aimed-at mark was seen on is that mark
/// (m): half a mark's size and the error of a depth from an unread mark's size across it.
const AIM_RADIUS_M: f64 = 0.05;

impl Aim {
    /// Is a mark of `object` read at `p` the mark aimed at: of the same object, or on its
    /// line of sight?
    fn meets(&self, object: &str, p: &Vector3<f64>) -> bool {
        if self.object.as_deref() == Some(object) {
            return true;
        }
        let Some(dir) = (self.point - self.eye).try_normalize(1e-9) else {
            return (p - self.point).norm() < AIM_RADIUS_M;
        };
        let off = p - self.eye;
        off.dot(&dir) > 0.0 && off.cross(&dir).norm() < AIM_RADIUS_M
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mark_read_is_the_one_aimed_at_when_on_its_line_of_sight_or_of_its_object() {
        let aim = Aim {
            eye: Vector3::new(0.3, 0.0, 0.4),
            point: Vector3::new(0.6, 0.0, 0.1),
            object: None,
        };
        // On the line of sight, nearer or farther than the rough depth: that mark.
        assert!(aim.meets("bottle", &Vector3::new(0.5, 0.0, 0.2)));
        assert!(aim.meets("bottle", &Vector3::new(0.68, 0.03, 0.02)));
        // Beside it (a neighbour's mark, a table mark), or behind the camera: not.
        assert!(!aim.meets("juice", &Vector3::new(0.6, 0.08, 0.1)));
        assert!(!aim.meets("juice", &Vector3::new(0.1, 0.0, 0.6)));
        // A mark read before: any mark of its object.
        let read = Aim {
            object: Some("juice".into()),
            ..aim
        };
        assert!(read.meets("juice", &Vector3::new(0.6, 0.08, 0.1)));
        assert!(!read.meets("bottle", &Vector3::new(0.6, 0.08, 0.1)));
    }
}
