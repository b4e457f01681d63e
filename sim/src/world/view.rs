//! What the hand camera sees: the marks that face it, lie in front of it and are not hidden,
//! as a [`crate::camera::Scene`] for [`crate::camera::VirtualCamera::render`].

use super::World;
use crate::calibrate_stddev::operating_effects;
use crate::camera::{MarkTexture, Scene, SceneMark, Shape, texture_cache};
use nalgebra::{Translation3, Vector3};
use perception::description::{MarkSpec, Surface};
use perception::geometry::Pose;
use rand::Rng;
use std::sync::Arc;

/// Largest angle between a mark's normal and the direction to the camera that still counts
/// as facing it.
pub const MAX_VIEW_ANGLE_DEG: f64 = 80.0;
/// A mark's centre must be at least this far in front of the camera, metres.
pub const MIN_DEPTH_M: f64 = 0.02;
/// Texture resolution of the printed marks.
pub const TEXTURE_DPI: f64 = 300.0;
/// The line of sight starts this far off the mark (clear of its own surface), metres.
const SIGHT_OFFSET_M: f64 = 0.004;

/// Whose mark.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MarkOwner {
    /// An object (index).
    Object(usize),
    /// The table.
    Table,
}

/// A mark the camera sees, with its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct VisibleMark {
    pub owner: MarkOwner,
    /// Index into the owner description's marks.
    pub mark: usize,
    pub robot_from_mark: Pose,
    pub camera_from_mark: Pose,
}

const TABLE_COLOUR: [u8; 3] = [168, 150, 122];

impl World {
    fn marks_of(&self, owner: MarkOwner) -> Option<(&[MarkSpec], Pose)> {
        match owner {
            MarkOwner::Object(i) => {
                let o = self.objects.get(i)?;
                Some((&o.description.marks, o.robot_from_object))
            }
            MarkOwner::Table => {
                let d = self.spec.table.description.as_ref()?;
                Some((&d.marks, self.spec.table.robot_from_table))
            }
        }
    }

    /// Is the line of sight from `from` to `eye` blocked by a body other than `owner`'s?
    fn sight_blocked(&self, owner: MarkOwner, from: &Vector3<f64>, eye: &Vector3<f64>) -> bool {
        let d = eye - from;
        let len = d.norm();
        if len < 1e-9 {
            return false;
        }
        let dir = d / len;
        let objects = self
            .object_bodies
            .iter()
            .enumerate()
            .filter(|(i, _)| owner != MarkOwner::Object(*i))
            .map(|(_, b)| b);
        let statics = self
            .statics
            .iter()
            .filter(|(o, _)| !(owner == MarkOwner::Table && *o == super::Obstacle::Table))
            .map(|(_, b)| b);
        let hand = self.spec.hand.boxes(self.opening_m).map(|hb| {
            super::body::Body::new(
                self.hand_pose * Translation3::from(hb.center_m),
                hb.half_extents_m,
            )
        });
        objects
            .chain(statics)
            .chain(hand.iter())
            .any(|b| b.ray(from, &dir, len).is_some())
    }

    /// Every mark the camera at `robot_from_camera` sees: not in its object's hidden marks,
    /// centre at least 20 mm in front of the camera, normal within 80° of the line of sight,
    /// and its centre not occluded by another body (object, held object, table, container,
    /// hand) on the line of sight. Objects first (in order, marks in order), then the table.
    /// Whether it falls inside the image is the renderer's business.
    pub fn visible_marks(&self, robot_from_camera: &Pose) -> Vec<VisibleMark> {
        let eye = robot_from_camera.translation.vector;
        let camera_from_robot = robot_from_camera.inverse();
        let owners = (0..self.objects.len())
            .map(MarkOwner::Object)
            .chain(std::iter::once(MarkOwner::Table));
        let mut out = Vec::new();
        for owner in owners {
            let Some((marks, robot_from_owner)) = self.marks_of(owner) else {
                continue;
            };
            for (k, m) in marks.iter().enumerate() {
                if let MarkOwner::Object(i) = owner
                    && self.objects[i].hidden_marks.contains(&k)
                {
                    continue;
                }
                let robot_from_mark = robot_from_owner * m.object_from_mark;
                let camera_from_mark = camera_from_robot * robot_from_mark;
                if camera_from_mark.translation.z < MIN_DEPTH_M {
                    continue;
                }
                let centre = robot_from_mark.translation.vector;
                let normal = robot_from_mark.rotation * Vector3::z();
                let Some(to_eye) = (eye - centre).try_normalize(1e-9) else {
                    continue;
                };
                if normal.dot(&to_eye) < MAX_VIEW_ANGLE_DEG.to_radians().cos() {
                    continue;
                }
                if self.sight_blocked(owner, &(centre + to_eye * SIGHT_OFFSET_M), &eye) {
                    continue;
                }
                out.push(VisibleMark {
                    owner,
                    mark: k,
                    robot_from_mark,
                    camera_from_mark,
                });
            }
        }
        out
    }

    /// Draws every mark's texture now (otherwise each is drawn the first time it is seen,
    /// which takes long enough to stall a device loop).
    pub fn prepare_textures(&mut self) {
        let keys: Vec<(MarkOwner, usize)> = self.designs.keys().copied().collect();
        for (owner, mark) in keys {
            let _ = self.texture(owner, mark);
        }
    }

    fn texture(&mut self, owner: MarkOwner, mark: usize) -> Option<Arc<MarkTexture>> {
        if let Some(t) = self.textures.get(&(owner, mark)) {
            return Some(t.clone());
        }
        let design = self.designs.get(&(owner, mark))?;
        let t = Arc::new(texture_cache::texture(
            design,
            TEXTURE_DPI,
            texture_cache::cache_dir().as_deref(),
        ));
        self.textures.insert((owner, mark), t.clone());
        Some(t)
    }

    /// What the hand camera at `robot_from_camera` sees, ready to render: every mark of
    /// [`World::visible_marks`] (textures cached per mark), on its object's body colour,
    /// with image effects (blur, noise, light, white balance as the cell operates:
    /// [`crate::calibrate_stddev::operating_effects`]) and a frame seed from the world's
    /// seeded rng.
    pub fn camera_scene(&mut self, robot_from_camera: &Pose) -> Scene {
        let visible = self.visible_marks(robot_from_camera);
        let mut marks = Vec::with_capacity(visible.len());
        for v in visible {
            let Some(texture) = self.texture(v.owner, v.mark) else {
                continue;
            };
            let Some(spec) = self
                .marks_of(v.owner)
                .and_then(|(ms, _)| ms.get(v.mark).cloned())
            else {
                continue;
            };
            let body_colour = match v.owner {
                MarkOwner::Object(i) => self.colours.get(i).copied().unwrap_or(TABLE_COLOUR),
                MarkOwner::Table => TABLE_COLOUR,
            };
            marks.push(SceneMark {
                texture,
                camera_from_mark: v.camera_from_mark,
                shape: match spec.surface {
                    Surface::Plane => Shape::Plane,
                    Surface::Cylinder { radius_m } => Shape::Cylinder { radius_m },
                },
                body_colour,
                body_half_m: spec.size_m * 0.75,
            });
        }
        let effects = operating_effects(&mut self.rng);
        Scene {
            marks,
            occluders: Vec::new(),
            effects,
            seed: self.rng.random(),
        }
    }
}
