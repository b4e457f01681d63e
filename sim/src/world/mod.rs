//! The physical world of the virtual cell: table, containers, objects with marks, the hand
//! with its fingertip proximity sensors and its camera. A pure library (no IPC, no clock):
//! `cell-sim` moves the hand where its arm emulator is, asks the sensors and the camera,
//! and closes, grasps and releases as its gripper emulator does.
//!
//! | module | what |
//! | --- | --- |
//! | [`spec`] | [`SceneSpec`]: what the cell contains; the paper's scene, random scenes |
//! | [`file`] | the scene file (TOML, mm/deg, validated) |
//! | [`hand`] | [`HandGeometry`]: palm, fingers, sensor cones |
//! | `body` | boxes as parry3d cuboids; the nalgebra ↔ parry3d boundary |
//! | `contact` | swept hand motion, collisions, what is between the fingers, grasp, release |
//! | `sensing` | proximity readings by ray bundles |
//! | `view` | what the hand camera sees, as a [`crate::camera::Scene`] |
//!
//! Frames: robot (origin at the arm's base, z up, table top at z = 0), table, container,
//! object (its description's), hand (see [`hand`]), camera (z optical axis, x right, y
//! down). `a_from_b` maps b-coordinates into a. SI units everywhere.
//!
//! The world is kinematic: the hand goes where it is told (the arm is stiff), objects do
//! not get pushed; contacts are recorded as [`Collision`]s. Deterministic given the seed.

pub mod error;
pub mod file;
pub mod hand;
pub mod spec;

mod body;
mod contact;
mod knowable;
mod sensing;
mod view;

#[cfg(test)]
mod tests;

pub use contact::{Collision, Mover, Obstacle, Release, Support};
pub use error::WorldError;
pub use hand::{HandBox, HandGeometry, HandPart, SensorCone, SensorMount, SensorSpec};
pub use perception::geometry::look_at;
pub use spec::{ContainerSpec, ObjectSpec, SceneSpec, TableSpec};
pub use view::{MarkOwner, VisibleMark};

use crate::camera::{MarkTexture, random_plain_colour};
use body::Body;
use perception::description::ObjectDescription;
use perception::mark::MarkDesign;
use perception::payload::MarkPayload;
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::collections::HashMap;
use std::sync::Arc;

/// Poses: `nalgebra::Isometry3<f64>`, `a_from_b`.
pub type Pose = perception::geometry::Pose;

/// Where an object is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ObjectState {
    /// Standing on the table (or on something standing on it).
    OnTable,
    /// Held by the hand.
    Grasped,
    /// In the named container.
    InContainer(String),
    /// Anywhere else: on the floor, on a container's rim.
    Elsewhere,
}

/// An object of the world: its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldObject {
    /// Unique name (the one its marks carry).
    pub name: String,
    pub description: ObjectDescription,
    /// True pose.
    pub robot_from_object: Pose,
    pub state: ObjectState,
    /// Marks that are not on the object.
    pub hidden_marks: Vec<usize>,
}

/// The world.
pub struct World {
    spec: SceneSpec,
    objects: Vec<WorldObject>,
    object_bodies: Vec<Body>,
    statics: Vec<(Obstacle, Body)>,
    hand_pose: Pose,
    opening_m: f64,
    /// Held object and `hand_from_object`.
    held: Option<(usize, Pose)>,
    contacts: Vec<(Mover, Obstacle)>,
    collisions: Vec<Collision>,
    moves: u64,
    rng: StdRng,
    designs: HashMap<(MarkOwner, usize), MarkDesign>,
    textures: HashMap<(MarkOwner, usize), Arc<MarkTexture>>,
    colours: Vec<[u8; 3]>,
    /// Each sensor's ray bundle, hand axes.
    sensor_rays: Vec<Vec<nalgebra::Vector3<f64>>>,
    sense_cache: sensing::SenseCache,
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World")
            .field("scene", &self.spec.name)
            .field("objects", &self.objects)
            .field("hand_pose", &self.hand_pose)
            .field("opening_m", &self.opening_m)
            .field("held", &self.held)
            .field("collisions", &self.collisions)
            .finish_non_exhaustive()
    }
}

impl World {
    /// Build the world of a scene (checked with [`SceneSpec::validate`]; every mark's
    /// payload must encode). The hand starts at the scene's home pose and opening, which
    /// must be free. `seed` drives the sensor noise, image effects and body colours.
    pub fn new(spec: &SceneSpec, seed: u64) -> Result<World, WorldError> {
        spec.validate()?;
        let mut rng = StdRng::seed_from_u64(seed);
        let mut designs = HashMap::new();
        let mut design = |owner: MarkOwner, d: &ObjectDescription, field: &str| {
            for k in 0..d.marks.len() {
                let r = MarkPayload::from_description(d, k)
                    .map_err(|e| e.to_string())
                    .and_then(|p| MarkDesign::new(&p).map_err(|e| e.to_string()));
                match r {
                    Ok(m) => {
                        designs.insert((owner, k), m);
                    }
                    Err(why) => {
                        return Err(error::invalid(format!("{field}.marks[{k}]"), why));
                    }
                }
            }
            Ok(())
        };
        for (i, o) in spec.objects.iter().enumerate() {
            design(
                MarkOwner::Object(i),
                &o.description,
                &format!("objects[{i}].description"),
            )?;
        }
        if let Some(d) = &spec.table.description {
            design(MarkOwner::Table, d, "table.description")?;
        }
        let objects: Vec<WorldObject> = spec
            .objects
            .iter()
            .map(|o| WorldObject {
                name: o.description.name.clone(),
                description: o.description.clone(),
                robot_from_object: o.robot_from_object,
                state: ObjectState::OnTable,
                hidden_marks: o.hidden_marks.clone(),
            })
            .collect();
        let object_bodies = objects
            .iter()
            .map(|o| Body::of_object(&o.robot_from_object, &o.description.shape))
            .collect();
        let mut statics = vec![(Obstacle::Table, spec::table_body(&spec.table))];
        for (i, c) in spec.containers.iter().enumerate() {
            for b in spec::container_bodies(c) {
                statics.push((Obstacle::Container(i), b));
            }
        }
        let colours = objects
            .iter()
            .map(|_| random_plain_colour(&mut rng))
            .collect();
        let w = World {
            spec: spec.clone(),
            objects,
            object_bodies,
            statics,
            hand_pose: spec.robot_from_hand_home,
            opening_m: spec.hand.clamp_opening(spec.home_opening_m),
            held: None,
            contacts: Vec::new(),
            collisions: Vec::new(),
            moves: 0,
            rng,
            designs,
            textures: HashMap::new(),
            colours,
            sensor_rays: spec
                .hand
                .sensors
                .iter()
                .map(|s| sensing::ray_directions(&s.direction, s.half_angle_rad))
                .collect(),
            sense_cache: sensing::SenseCache::default(),
        };
        if let Some((m, o, _, _)) = w.contacts_now().first() {
            return Err(error::invalid(
                "robot_from_hand_home",
                format!("the hand starts in contact: {}", w.describe(*m, *o)),
            ));
        }
        Ok(w)
    }

    /// The scene the world was built from.
    pub fn spec(&self) -> &SceneSpec {
        &self.spec
    }

    /// The hand's geometry (boxes and sensor cones at any opening).
    pub fn hand(&self) -> &HandGeometry {
        &self.spec.hand
    }

    /// Where the hand is (`robot_from_hand`).
    pub fn hand_pose(&self) -> Pose {
        self.hand_pose
    }

    /// The current jaw opening, metres.
    pub fn opening_m(&self) -> f64 {
        self.opening_m
    }

    /// Where the hand camera is now (`robot_from_hand * hand_from_camera`).
    pub fn robot_from_camera(&self) -> Pose {
        self.hand_pose * self.spec.hand_from_camera
    }

    /// Every object, with its true pose and state.
    pub fn objects(&self) -> &[WorldObject] {
        &self.objects
    }

    /// The object held, if any.
    pub fn grasped(&self) -> Option<usize> {
        self.held.map(|(i, _)| i)
    }

    /// Every collision so far, in order.
    pub fn collisions(&self) -> &[Collision] {
        &self.collisions
    }

    /// Index of the object called `name`.
    pub fn object_index(&self, name: &str) -> Option<usize> {
        self.objects.iter().position(|o| o.name == name)
    }

    fn obstacle_name(&self, o: Obstacle) -> String {
        match o {
            Obstacle::Table => "the table".into(),
            Obstacle::Object(i) => self
                .objects
                .get(i)
                .map(|o| o.name.clone())
                .unwrap_or_default(),
            Obstacle::Container(i) => self
                .spec
                .containers
                .get(i)
                .map(|c| format!("container {}", c.name))
                .unwrap_or_default(),
        }
    }

    fn describe(&self, m: Mover, o: Obstacle) -> String {
        let who = match m {
            Mover::Hand(p) => format!("the {}", p.label()),
            Mover::Held(i) => format!("the held {}", self.obstacle_name(Obstacle::Object(i))),
        };
        format!("{who} hit {}", self.obstacle_name(o))
    }
}
