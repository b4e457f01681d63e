//! What the task believes is on the table: the objects described by their marks and estimated
//! by perception, the marks seen but not read (spots), the places a sensor felt something no
//! known object explains, and what was dropped into the containers; the boxes all of that
//! takes, and the planner's scene.

use std::collections::BTreeMap;

use nalgebra::{Matrix6, Point3, Vector3};
use shm_schema::ObjectEstimate;

use super::sightings::Spot;
use super::{Step, Task};
use crate::drops::container_walls;
use crate::planning::frames::{Transform, transform_from_shm_pose};
use crate::planning::{BoxShape, HandModel, KnownObject, Scene, Workspace};
use crate::{candidates, clearance};

impl Task<'_> {
    /// Records a place a sensor saw something not known at.
    pub(super) fn feel(&mut self, p: Vector3<f64>) {
        if !self.felt.iter().any(|q| (q - p).norm() < FELT_MERGE_M) {
            self.felt.push(p);
        }
    }

    /// Is `p` on or near a known object, a container or what stands in one?
    pub(super) fn explained(&self, p: &Vector3<f64>) -> bool {
        self.explained_but(p, "")
    }

    /// [`Self::explained`] by anything but the object `except`.
    pub(super) fn explained_but(&self, p: &Vector3<f64>, except: &str) -> bool {
        let others: BTreeMap<String, ObjectEstimate> = self
            .estimates
            .iter()
            .filter(|(n, _)| n.as_str() != except)
            .map(|(n, e)| (n.clone(), *e))
            .collect();
        self.boxes_of(&others)
            .iter()
            .chain(self.container_boxes().iter())
            .any(|b| {
                let q =
                    (b.robot_from_object.inverse() * Point3::from(*p)).coords - b.shape.center_m;
                (0..3).all(|k| q[k].abs() <= b.shape.half_extents_m[k] + FELT_EXPLAIN_MARGIN_M)
            })
            || p.z < FELT_EXPLAIN_MARGIN_M
    }

    /// The boxes of every object perception has an estimate of, the containers' walls and
    /// floors and what was dropped into them.
    pub(super) fn known_boxes(&self) -> Vec<clearance::KnownBox> {
        self.known_boxes_except(&Vector3::repeat(f64::INFINITY))
    }

    /// The containers: floor and walls, and what stands in them.
    pub(super) fn container_boxes(&self) -> Vec<clearance::KnownBox> {
        let mut boxes = Vec::new();
        for (name, bin) in &self.cfg.containers {
            boxes.extend(container_walls(bin));
            if let Some(placed) = self.placed.get(name) {
                boxes.extend(placed.iter().copied());
            }
        }
        boxes
    }

    /// Is the unread mark seen along `spot`'s line of sight a mark of an object known
    /// already to within [`PRECISE_SIGMA_M`] and [`PRECISE_SIGMA_RAD`], one read before
    /// (its centre, where the estimate puts it, within [`KNOWN_MARK_RAY_M`](super::sightings::KNOWN_MARK_RAY_M) of the line)?
    pub(super) fn known_mark_seen(&self, spot: &Spot) -> bool {
        self.estimates
            .iter()
            .filter(|(_, e)| precise(&e.covariance))
            .any(|(name, e)| {
                let (Some(d), Some(pose)) = (
                    self.described.get(name),
                    transform_from_shm_pose(&e.robot_from_object),
                ) else {
                    return false;
                };
                d.marks
                    .iter()
                    .any(|(_, c)| spot.passes_near(&(pose * Point3::from(*c)).coords))
            })
    }

    /// Does the line of sight of the unread spot at `point` meet a known object where its
    /// mark can be?
    pub(super) fn spot_explained(&self, point: &Vector3<f64>) -> bool {
        let objects = self.object_boxes();
        self.spots
            .iter()
            .filter(|s| (s.point - point).norm() < 1e-9)
            .any(|s| objects.iter().any(|o| s.explained_by(o)))
    }

    /// [`Self::known_boxes`] without the unread spots near `spot` (the object looked at:
    /// its other marks are seen there too).
    pub(super) fn known_boxes_except(&self, spot: &Vector3<f64>) -> Vec<clearance::KnownBox> {
        let mut boxes = self.container_boxes();
        let objects = self.object_boxes();
        // The column kept free round an unread mark (it rises as much again above the
        // mark), and the height anything not known may reach.
        let (half, top_m) = (
            self.cfg.tuning.unread_column_half_m,
            self.cfg.tuning.unknown_top_m,
        );
        // An unread mark: an unknown object around it, standing on the table — unless its
        // line of sight meets an object that is known where the mark can be (a mark of it
        // that did not read: what is known is opaque, the mark is on it).
        boxes.extend(
            self.spots
                .iter()
                .filter(|s| {
                    (s.point - spot).norm() > LOOKED_AT_RADIUS_M
                        && !objects.iter().any(|o| s.explained_by(o))
                })
                .map(|s| s.point)
                .map(|p| {
                    let top = (p.z + half * 2.0).max(0.01);
                    clearance::KnownBox {
                        robot_from_object: Transform::translation(p.x, p.y, 0.0),
                        shape: BoxShape {
                            center_m: Vector3::new(0.0, 0.0, top / 2.0),
                            half_extents_m: Vector3::new(half, half, top / 2.0),
                        },
                    }
                }),
        );
        // Where a sensor saw something not known: an unknown object, as tall as any may be.
        boxes.extend(self.felt.iter().filter(|p| !self.explained(p)).map(|p| {
            clearance::KnownBox {
                robot_from_object: Transform::translation(p.x, p.y, 0.0),
                shape: BoxShape {
                    center_m: Vector3::new(0.0, 0.0, top_m / 2.0),
                    half_extents_m: Vector3::new(half, half, top_m / 2.0),
                },
            }
        }));
        boxes.extend(objects);
        boxes
    }

    /// The boxes of every object perception has an estimate of.
    pub(super) fn object_boxes(&self) -> Vec<clearance::KnownBox> {
        self.boxes_of(&self.estimates)
    }

    /// The boxes of `estimates`.
    fn boxes_of(&self, estimates: &BTreeMap<String, ObjectEstimate>) -> Vec<clearance::KnownBox> {
        (estimates.iter())
            .filter_map(|(name, e)| self.box_of(name, e))
            .collect()
    }

    /// The box of object `name` where `e` puts it (its description's shape).
    pub(super) fn box_of(&self, name: &str, e: &ObjectEstimate) -> Option<clearance::KnownBox> {
        let d = self.described.get(name)?;
        let pose = transform_from_shm_pose(&e.robot_from_object)?;
        Some(clearance::KnownBox {
            robot_from_object: pose,
            shape: candidates::box_of(&d.shape),
        })
    }

    pub(super) fn in_container(&self, p: &Vector3<f64>) -> bool {
        self.cfg.in_container(p)
    }

    pub(super) fn absorb_perception(&mut self) {
        let _ = self.link.tick();
        for m in self.link.mark_inbox.drain(..) {
            let name = m.object_name.as_str().to_owned();
            let len = (m.payload_len as usize).min(m.payload.len());
            if let Ok(p) = perception::MarkPayload::decode(&m.payload[..len])
                && p.kind == perception::description::Kind::Object
            {
                let d = self.described.entry(name).or_insert_with(|| Described {
                    storage: p.container.clone(),
                    shape: p.shape,
                    grasps: p.grasps.clone(),
                    marks: Vec::new(),
                });
                if !d.marks.iter().any(|(k, _)| *k == p.mark_index) {
                    let c = p.object_from_mark.translation.vector;
                    d.marks.push((p.mark_index, c));
                }
            }
        }
        let inbox = std::mem::take(&mut self.link.object_inbox);
        for e in inbox {
            let name = e.object_name.as_str().to_owned();
            let conveyed = self.rec.picked.contains(&name)
                || self.in_container(&Vector3::from(e.robot_from_object.translation_m));
            if self.described.contains_key(&name) && !conveyed {
                self.estimates.insert(name, e);
            }
        }
    }

    pub(super) fn scene(&self) -> Step<Scene> {
        let hand = HandModel::paper_like();
        let mut objects = Vec::new();
        for (name, e) in &self.estimates {
            let Some(d) = self.described.get(name) else {
                continue;
            };
            let Some((pose, cov)) = crate::planning::scene::pose_from_estimate(e) else {
                continue;
            };
            let shape = candidates::box_of(&d.shape);
            let candidates = candidates::grasp_candidates(&shape, &d.grasps, hand.max_opening_m);
            objects.push(KnownObject {
                name: name.clone(),
                storage: d.storage.clone(),
                shape,
                robot_from_object: pose,
                covariance: symmetric(&cov),
                candidates,
            });
        }
        Ok(Scene {
            name: "cell".into(),
            table: self.cfg.table,
            objects,
            unseen: self.container_regions(),
            hand,
            workspace: Workspace::default(),
            config: self.cfg.planner,
        })
    }

    /// The containers' walls and what stands in them, for the planner (the hand may not
    /// enter them).
    fn container_regions(&self) -> Vec<crate::planning::UnseenRegion> {
        self.container_boxes()
            .iter()
            .enumerate()
            .map(|(k, b)| crate::planning::UnseenRegion {
                name: format!("container box {k}"),
                robot_from_region: b.robot_from_object,
                shape: b.shape,
            })
            .collect()
    }
}

/// A description of an object, from its payload.
#[derive(Debug, Clone)]
pub(super) struct Described {
    pub(super) storage: String,
    pub(super) shape: perception::description::BoxShape,
    pub(super) grasps: Vec<perception::Pose>,
    /// The marks read so far: index, centre in the object frame.
    pub(super) marks: Vec<(u8, Vector3<f64>)>,
}

/// Unread spots this close to the mark looked at are taken for the same object (m).
const LOOKED_AT_RADIUS_M: f64 = 0.05;

/// Places felt this close are one (m).
const FELT_MERGE_M: f64 = 0.03;

/// A felt place this close to a known box is that box (m): a sensor sees the nearest
/// point in its 30° cone, up to d·sin 30° from its axis (20 mm at the 40 mm trip distance).
const FELT_EXPLAIN_MARGIN_M: f64 = 0.02;

/// Where sensor `sensor` of `hand` (jaw at `opening_m`, the hand at `robot_from_hand`) sees
/// something at `distance_m`: on its axis (robot frame).
pub(super) fn felt_point(
    hand: &HandModel,
    opening_m: f64,
    robot_from_hand: &Transform,
    sensor: usize,
    distance_m: f64,
) -> Option<Vector3<f64>> {
    let s = hand.sensors.get(sensor)?;
    if !distance_m.is_finite() {
        return None;
    }
    let p = hand.sensor_apex(s, opening_m) + s.direction.into_inner() * distance_m;
    Some((robot_from_hand * Point3::from(p)).coords)
}

/// An estimate this precise (largest standard deviation of its position, of its rotation)
/// gains nothing from looking at unread marks of its object again.
const PRECISE_SIGMA_M: f64 = 0.0001;

const PRECISE_SIGMA_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

/// Is an estimate of covariance `c` (6x6 row-major, x y z rx ry rz) within
/// [`PRECISE_SIGMA_M`] and [`PRECISE_SIGMA_RAD`]?
fn precise(c: &[f64; 36]) -> bool {
    let var = |k: usize| c[k * 6 + k];
    (0..3).all(|k| var(k) <= PRECISE_SIGMA_M * PRECISE_SIGMA_M)
        && (3..6).all(|k| var(k) <= PRECISE_SIGMA_RAD * PRECISE_SIGMA_RAD)
}

fn symmetric(c: &Matrix6<f64>) -> Matrix6<f64> {
    (c + c.transpose()) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn a_felt_point_lies_ahead_of_the_sensor_along_its_axis() {
        let hand = HandModel::paper_like();
        // Hand pointing down, fingertips at 200 mm: a sensor reading 40 mm sees a point
        // about 40 mm lower, near the fingertip.
        let at = Transform::from_parts(
            Translation3::new(0.5, 0.0, 0.20),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        for i in 0..hand.sensors.len() {
            let p = felt_point(&hand, 0.09, &at, i, 0.04).expect("a sensor");
            assert!(p.z < 0.20 - 0.025 && p.z > 0.20 - 0.045, "{i}: {p:?}");
            assert!(
                (p.xy() - Vector3::new(0.5, 0.0, 0.0).xy()).norm() < 0.09,
                "{i}: {p:?}"
            );
        }
        assert!(felt_point(&hand, 0.09, &at, 99, 0.04).is_none());
        assert!(felt_point(&hand, 0.09, &at, 0, f64::NAN).is_none());
    }

    #[test]
    fn an_estimate_is_precise_when_every_standard_deviation_is_small() {
        let deg = std::f64::consts::PI / 180.0;
        let cov = |sigma: [f64; 6]| {
            let mut c = [0.0; 36];
            for (k, s) in sigma.iter().enumerate() {
                c[k * 7] = s * s;
            }
            c
        };
        assert!(precise(&cov([
            5e-5,
            5e-5,
            9e-5,
            0.05 * deg,
            0.05 * deg,
            0.09 * deg
        ])));
        assert!(
            !precise(&cov([5e-5, 2e-4, 5e-5, 0.05 * deg, 0.05 * deg, 0.05 * deg])),
            "0.2 mm in y"
        );
        assert!(
            !precise(&cov([5e-5, 5e-5, 5e-5, 0.05 * deg, 0.2 * deg, 0.05 * deg])),
            "0.2° about y"
        );
    }
}
