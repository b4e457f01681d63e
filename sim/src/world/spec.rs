//! What the virtual cell contains: table, containers, objects on the table, the hand and its
//! camera. Built in code ([`SceneSpec::paper`], [`SceneSpec::random`]), or a scene file's
//! objects ([`super::file`]) stood in a layout: a cell file's, or the defaults
//! ([`SceneSpec::empty`]: the paper cell's).
//!
//! Robot frame: origin at the arm's base (shoulder), `x` away from the robot, `z` up, the
//! table top at `z = 0` (the same frame the planner uses). Object frames are those of their
//! descriptions (all three shipped ones have the origin at the centre of the base, `z` up,
//! so an object standing on the table has `z = 0` and a yaw).

use super::World;
use super::body::Body;
use super::error::{WorldError, invalid};
use super::hand::HandGeometry;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use perception::description::{Kind, MAX_CONTAINER_LEN, ObjectDescription, check_name};
use perception::geometry::Pose;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Most objects in a scene.
pub const MAX_OBJECTS: usize = 64;
/// Most containers in a scene.
pub const MAX_CONTAINERS: usize = 8;
/// Largest coordinate anywhere in a scene, metres.
pub const MAX_COORD_M: f64 = 3.0;
/// Longest scene name.
pub const MAX_SCENE_NAME_LEN: usize = 64;
/// Overlap tolerated between bodies of a scene (f32 geometry, resting contact), metres.
pub const OVERLAP_TOLERANCE_M: f64 = 0.001;
/// The arm's horizontal reach used for random scenes (object origins), metres from the base.
pub const RANDOM_REACH_M: (f64, f64) = (0.35, 0.78);

/// The table: a slab whose top is the `z = 0` plane of the table frame. Table frame: origin
/// at a corner of the top, `x`, `y` along its edges; the top spans `[0, size_x] × [0, size_y]`.
#[derive(Debug, Clone, PartialEq)]
pub struct TableSpec {
    /// Pose of the table frame in the robot frame.
    pub robot_from_table: Pose,
    /// Size of the top along table x and y, metres.
    pub size_m: [f64; 2],
    /// Thickness below the top, metres.
    pub thickness_m: f64,
    /// A table description (kind `table`) whose marks are printed on the top (its frame is
    /// the table frame); `None`: a plain table.
    pub description: Option<ObjectDescription>,
}

/// An open box on the side the objects are dropped into. Container frame: origin at the
/// centre of the floor's top (inner) surface, `z` up; the walls stand on the floor's edge.
#[derive(Debug, Clone, PartialEq)]
pub struct ContainerSpec {
    /// Name, as the descriptions' `container` field spells it.
    pub name: String,
    /// Pose of the container frame in the robot frame.
    pub robot_from_container: Pose,
    /// Inner size along container x and y, metres.
    pub inner_size_m: [f64; 2],
    /// Height of the walls above the floor's top, metres.
    pub height_m: f64,
    /// Thickness of the floor and the walls, metres.
    pub wall_m: f64,
}

/// An object on the table.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectSpec {
    /// Its description. `description.name` is the object's name in the scene and must be
    /// unique there: the marks' payloads carry it (copies of one description are renamed,
    /// e.g. `bottle_500ml_2`).
    pub description: ObjectDescription,
    /// True pose.
    pub robot_from_object: Pose,
    /// Marks (indices into `description.marks`) that are not on the object (not printed,
    /// covered, torn off): never in a camera view.
    pub hidden_marks: Vec<usize>,
}

impl ObjectSpec {
    /// The object's name in the scene.
    pub fn name(&self) -> &str {
        &self.description.name
    }
}

/// A whole virtual cell.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSpec {
    /// Name for reports.
    pub name: String,
    pub table: TableSpec,
    pub containers: Vec<ContainerSpec>,
    pub objects: Vec<ObjectSpec>,
    /// The physical hand (default: the paper-like hand).
    pub hand: HandGeometry,
    /// Pose of the hand camera in the hand frame (camera: `z` the optical axis, `x` right,
    /// `y` down in the image).
    pub hand_from_camera: Pose,
    /// Standard deviation of the proximity sensors' distance noise, metres.
    pub sensor_noise_m: f64,
    /// Where the hand starts, and its jaw opening there.
    pub robot_from_hand_home: Pose,
    pub home_opening_m: f64,
    /// Height of the floor (an object released over nothing lands there), metres.
    pub floor_z_m: f64,
}

/// Pose from a translation in metres and roll-pitch-yaw in degrees (`Rz Ry Rx`).
pub fn pose_m_deg(t: [f64; 3], rpy_deg: [f64; 3]) -> Pose {
    Pose::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_euler_angles(
            rpy_deg[0].to_radians(),
            rpy_deg[1].to_radians(),
            rpy_deg[2].to_radians(),
        ),
    )
}

/// The shipped descriptions by name: `bottle_500ml`, `juice_250ml`, `flashlight`, `table`.
pub fn builtin_description(name: &str) -> Option<ObjectDescription> {
    let text = match name {
        "bottle_500ml" => perception::objects::BOTTLE_500ML,
        "juice_250ml" => perception::objects::JUICE_250ML,
        "flashlight" => perception::objects::FLASHLIGHT,
        "table" => perception::objects::TABLE,
        _ => return None,
    };
    ObjectDescription::from_toml_str(text).ok()
}

fn builtin(name: &str) -> Result<ObjectDescription, WorldError> {
    builtin_description(name)
        .ok_or_else(|| invalid("description", format!("built-in `{name}` does not parse")))
}

/// The default table: the shipped table description (600 x 450 mm, 25 mm thick, four
/// marks), its near edge 300 mm in front of the robot, centred on `y = 0`.
pub fn default_table() -> TableSpec {
    let description = builtin_description("table");
    let (size_m, thickness_m) = match &description {
        Some(d) => (
            [
                d.shape.max[0] - d.shape.min[0],
                d.shape.max[1] - d.shape.min[1],
            ],
            d.shape.max[2] - d.shape.min[2],
        ),
        None => ([0.6, 0.45], 0.025),
    };
    TableSpec {
        robot_from_table: pose_m_deg([0.30, -size_m[1] / 2.0, 0.0], [0.0; 3]),
        size_m,
        thickness_m,
        description,
    }
}

/// The default containers `bin_a` (left, `+y`) and `bin_b` (right): 240 x 240 mm inside
/// (the 180 mm flashlight fits in any orientation it is dropped in), 100 mm walls, beside the
/// table's near half, floor at table height, ≈ 0.57 m from the base.
pub fn default_containers() -> Vec<ContainerSpec> {
    let c = |name: &str, y: f64| ContainerSpec {
        name: name.to_string(),
        robot_from_container: pose_m_deg([0.42, y, 0.0], [0.0; 3]),
        inner_size_m: [0.24, 0.24],
        height_m: 0.10,
        wall_m: 0.005,
    };
    vec![c("bin_a", 0.38), c("bin_b", -0.38)]
}

/// The hand camera's default mount: beside the palm (60 mm along hand x, 120 mm behind the
/// fingertips), looking along the approach, image x along hand x.
pub fn default_hand_from_camera() -> Pose {
    pose_m_deg([0.06, 0.0, -0.12], [0.0; 3])
}

/// The default start of the hand: 450 mm above the table, 350 mm in front of the robot,
/// pointing down, jaw across the robot's y, wide open.
pub fn default_home() -> Pose {
    pose_m_deg([0.35, 0.0, 0.45], [180.0, 0.0, 0.0])
}

impl SceneSpec {
    /// A scene with the default table, containers, hand and camera, and no objects.
    pub fn empty(name: &str) -> SceneSpec {
        let hand = HandGeometry::paper_like();
        SceneSpec {
            name: name.to_string(),
            table: default_table(),
            containers: default_containers(),
            objects: Vec::new(),
            home_opening_m: hand.max_opening_m,
            hand,
            hand_from_camera: default_hand_from_camera(),
            sensor_noise_m: 0.001,
            robot_from_hand_home: default_home(),
            floor_z_m: -0.75,
        }
    }

    /// The paper's Fig. 8: the 500 ml bottle standing at the left, the juice pack in front
    /// of the lying flashlight, close together on the table in front of the robot.
    ///
    /// The flashlight lies across the robot's line of sight (its axis along robot y) with
    /// its mark 1 facing the robot: from the front, the juice pack hides that mark (and the
    /// bottle and juice pack hide it from the front-left and front-right). Like the paper's
    /// flashlight it carries only that one mark (marks 0 and 2 are in `hidden_marks`), so
    /// the cell does not know it is there until the juice pack is gone — or a proximity
    /// sensor finds it.
    pub fn paper() -> SceneSpec {
        let mut s = SceneSpec::empty("paper");
        let mut objects = Vec::new();
        for (name, xy, yaw, hidden) in [
            ("bottle_500ml", [0.50, 0.11], 0.0, vec![]),
            ("juice_250ml", [0.54, 0.0], 90.0, vec![]),
            ("flashlight", [0.65, 0.0], 90.0, vec![0, 2]),
        ] {
            if let Ok(d) = builtin(name) {
                objects.push(ObjectSpec {
                    description: d,
                    robot_from_object: pose_m_deg([xy[0], xy[1], 0.0], [0.0, 0.0, yaw]),
                    hidden_marks: hidden,
                });
            }
        }
        s.objects = objects;
        s
    }

    /// A random scene: 2–8 objects drawn from the three shipped descriptions (copies renamed
    /// `<name>_2`, `<name>_3`, …), standing on the table at random positions and yaws,
    /// 10–25 mm apart (one gap per scene) and never overlapping, their origins within
    /// [`RANDOM_REACH_M`] of the base, each with at least one grasp candidate whose hand
    /// (at an opening 20 mm wider than the object) is free of the table and 5 mm clear of
    /// the other objects at the grasp and along a 100 mm approach. About one object in seven has all
    /// its marks but one hidden, the others each mark with probability 0.2; every object
    /// keeps one mark at least (without one it cannot be known, so never conveyed), and one
    /// that a camera within the arm's reach can see unoccluded and read ([`World::knowable`]:
    /// one hidden mark is uncovered where that is needed, else the layout is drawn again). No
    /// container is sent more than it holds: the objects bound for it cover at most
    /// [`CONTAINER_FILL`] of its floor (a drawn kind that would overfill its container gives
    /// way to the next kind). Deterministic in `seed`.
    pub fn random(seed: u64) -> SceneSpec {
        Self::random_ruled(seed, true)
    }

    /// [`SceneSpec::random`], with or without the rule that every object keeps a mark a
    /// camera within reach can see (without: the scenes before the rule, for comparison).
    pub(super) fn random_ruled(seed: u64, knowable_rule: bool) -> SceneSpec {
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5EED_0FCE_1100);
        let mut s = SceneSpec::empty(&format!("random-{seed}"));
        s.name = format!("random-{seed}");
        let kinds: Vec<ObjectDescription> = ["bottle_500ml", "juice_250ml", "flashlight"]
            .iter()
            .filter_map(|n| builtin_description(n))
            .collect();
        if kinds.is_empty() {
            return s;
        }
        let gap = rng.random_range(0.010..0.025);
        let mut wanted: usize = rng.random_range(2..=8);
        let table = Body::new(
            s.table.robot_from_table
                * Translation3::new(
                    s.table.size_m[0] / 2.0,
                    s.table.size_m[1] / 2.0,
                    -s.table.thickness_m / 2.0,
                ),
            Vector3::new(
                s.table.size_m[0] / 2.0,
                s.table.size_m[1] / 2.0,
                s.table.thickness_m / 2.0,
            ),
        );
        for attempt in 0..400 {
            if attempt > 0 && attempt % 50 == 0 && wanted > 2 {
                wanted -= 1;
            }
            let Some(objects) =
                try_random_layout(&mut rng, &s, &kinds, wanted, gap, &table, knowable_rule)
            else {
                continue;
            };
            s.objects = objects;
            return s;
        }
        s
    }
}

/// Every object keeps a mark some camera within the arm's reach can see and read
/// ([`World::knowable`]): where each of its unhidden marks faces away out of reach or into
/// a neighbour, its first hidden mark that can be seen is uncovered (no draw: the layout is
/// the same); where none can, `None` (the layout is drawn again). Such an object could
/// never be known, as one with every mark hidden — the rule is the one-mark rule, said of
/// what a camera can see rather than of what is printed.
fn make_knowable(s: &SceneSpec, objects: &mut [ObjectSpec]) -> Option<()> {
    let mut spec = s.clone();
    spec.objects = objects.to_vec();
    let mut w = World::new(&spec, 0).ok()?;
    for (i, o) in objects.iter_mut().enumerate() {
        let n = o.description.marks.len();
        if (0..n)
            .filter(|k| !o.hidden_marks.contains(k))
            .any(|k| w.knowable(i, k))
        {
            continue;
        }
        let uncover = o.hidden_marks.iter().position(|&k| w.knowable(i, k))?;
        o.hidden_marks.remove(uncover);
    }
    Some(())
}

fn try_random_layout(
    rng: &mut StdRng,
    s: &SceneSpec,
    kinds: &[ObjectDescription],
    wanted: usize,
    gap: f64,
    table: &Body,
    knowable_rule: bool,
) -> Option<Vec<ObjectSpec>> {
    let mut objects: Vec<ObjectSpec> = Vec::new();
    let mut bodies: Vec<Body> = Vec::new();
    let mut counts = vec![0usize; kinds.len()];
    let t = &s.table;
    let margin = 0.015;
    // Floor area taken so far in each container by the objects bound for it.
    let mut load = vec![0.0f64; s.containers.len()];
    for _ in 0..wanted {
        // A kind whose container still has room for it: the drawn one, else the next.
        let drawn = rng.random_range(0..kinds.len());
        let fits = |k: usize, load: &[f64]| match container_index(s, &kinds[k]) {
            Some(c) => load[c] + footprint_m2(&kinds[k]) <= container_room_m2(&s.containers[c]),
            None => true,
        };
        let Some(k) = (0..kinds.len())
            .map(|j| (drawn + j) % kinds.len())
            .find(|&k| fits(k, &load))
        else {
            break;
        };
        if let Some(c) = container_index(s, &kinds[k]) {
            load[c] += footprint_m2(&kinds[k]);
        }
        let mut placed = None;
        for _ in 0..200 {
            let x = rng.random_range(0.0..t.size_m[0]);
            let y = rng.random_range(0.0..t.size_m[1]);
            let yaw = rng.random_range(-180.0..180.0);
            let p = t.robot_from_table * pose_m_deg([x, y, 0.0], [0.0, 0.0, yaw]);
            let r = p.translation.vector.xy().norm();
            if r < RANDOM_REACH_M.0 || r > RANDOM_REACH_M.1 {
                continue;
            }
            let b = Body::of_object(&p, &kinds[k].shape);
            // Footprint on the top, `margin` from the edges.
            let inside = b.corners().iter().all(|c| {
                let l = t
                    .robot_from_table
                    .inverse_transform_point(&nalgebra::Point3::from(*c));
                l.x >= margin
                    && l.x <= t.size_m[0] - margin
                    && l.y >= margin
                    && l.y <= t.size_m[1] - margin
            });
            if !inside || bodies.iter().any(|o| o.distance(&b) < gap) {
                continue;
            }
            placed = Some((p, b));
            break;
        }
        let (p, b) = placed?;
        counts[k] += 1;
        let mut d = kinds[k].clone();
        if counts[k] > 1 {
            d.name = format!("{}_{}", d.name, counts[k]);
        }
        // Every object keeps one mark at least: an object without a readable mark cannot be
        // known (its name, shape, grasps and container come from the payload), so the task
        // could never be completed. Which one stays is random.
        let n = d.marks.len();
        let keep = rng.random_range(0..n.max(1));
        let mut hidden: Vec<usize> = if rng.random_bool(1.0 / 7.0) {
            (0..n).filter(|&m| m != keep).collect()
        } else {
            (0..n).filter(|_| rng.random_bool(0.2)).collect()
        };
        if hidden.len() == n {
            hidden.retain(|&m| m != keep);
        }
        objects.push(ObjectSpec {
            description: d,
            robot_from_object: p,
            hidden_marks: hidden,
        });
        bodies.push(b);
    }
    for i in 0..objects.len() {
        if !has_free_grasp(&s.hand, &objects, i, &bodies, table) {
            return None;
        }
    }
    if knowable_rule {
        make_knowable(s, &mut objects)?;
    }
    Some(objects)
}

/// Gap the cell keeps between objects it drops into a container (m), counted in their
/// footprints when filling a random scene's containers.
const DROP_GAP_M: f64 = 0.010;

/// Share of a container's floor that the footprints (with [`DROP_GAP_M`]) of the objects a
/// random scene sends to it may cover. Beyond about this, objects dropped one by one cannot
/// all be put in (measured: a 240 mm bin took four bottles and two flashlights, 86 %, and
/// had no room for a fifth bottle), and a scene that overfills a bin tests the bin, not the
/// cell.
pub const CONTAINER_FILL: f64 = 2.0 / 3.0;

fn container_index(s: &SceneSpec, d: &ObjectDescription) -> Option<usize> {
    s.containers.iter().position(|c| c.name == d.container)
}

fn footprint_m2(d: &ObjectDescription) -> f64 {
    let b = &d.shape;
    (b.max[0] - b.min[0] + DROP_GAP_M) * (b.max[1] - b.min[1] + DROP_GAP_M)
}

fn container_room_m2(c: &ContainerSpec) -> f64 {
    CONTAINER_FILL * c.inner_size_m[0] * c.inner_size_m[1]
}

/// Clearance between the hand and the other objects that a random scene's free grasp keeps
/// (m): the planner's (the paper-like hand's `clearance_m`). A grasp whose finger passes a
/// neighbour closer than that is one no cautious planner takes.
const GRASP_CLEARANCE_M: f64 = 0.005;

/// Does object `i` have a grasp candidate whose hand is free of the table and clear of the
/// other bodies by [`GRASP_CLEARANCE_M`] at the grasp and along a 100 mm approach, at an
/// opening 20 mm wider than the object across the jaw?
pub(crate) fn has_free_grasp(
    hand: &HandGeometry,
    objects: &[ObjectSpec],
    i: usize,
    bodies: &[Body],
    table: &Body,
) -> bool {
    let Some(o) = objects.get(i) else {
        return false;
    };
    let target = Body::of_object(&o.robot_from_object, &o.description.shape);
    o.description.grasps.iter().any(|object_from_hand| {
        let grasp = o.robot_from_object * object_from_hand;
        // Width of the target across the jaw.
        let jaw = grasp.rotation * Vector3::y();
        let r = target.robot_from_center.rotation;
        let width: f64 = 2.0
            * (0..3)
                .map(|k| (r * Vector3::ith(k, 1.0)).dot(&jaw).abs() * target.half_extents_m[k])
                .sum::<f64>();
        if width + 0.004 > hand.max_opening_m {
            return false;
        }
        let opening = (width + 0.020).min(hand.max_opening_m);
        (0..=10).all(|step| {
            let back = 0.010 * step as f64;
            let pose = grasp * Translation3::new(0.0, 0.0, -back);
            hand.boxes(opening).iter().all(|hb| {
                let b = Body::new(pose * Translation3::from(hb.center_m), hb.half_extents_m);
                b.penetration(table, 0.0).is_none()
                    && b.penetration(&target, 0.0).is_none()
                    && bodies
                        .iter()
                        .enumerate()
                        .all(|(k, ob)| k == i || b.distance(ob) >= GRASP_CLEARANCE_M)
            })
        })
    })
}

fn check_pose(field: &str, p: &Pose) -> Result<(), WorldError> {
    let t = p.translation.vector;
    if t.iter().any(|v| !v.is_finite() || v.abs() > MAX_COORD_M) {
        return Err(invalid(
            field,
            format!("translation must be finite and within {MAX_COORD_M} m"),
        ));
    }
    let q = p.rotation.coords;
    if q.iter().any(|v| !v.is_finite()) || (q.norm() - 1.0).abs() > 1e-6 {
        return Err(invalid(field, "rotation must be a finite unit quaternion"));
    }
    Ok(())
}

fn check_len(field: &str, v: f64, min: f64, max: f64) -> Result<(), WorldError> {
    if !(v.is_finite() && v >= min && v <= max) {
        return Err(invalid(field, format!("{v} m is outside [{min}, {max}] m")));
    }
    Ok(())
}

pub(crate) fn table_body(t: &TableSpec) -> Body {
    Body::new(
        t.robot_from_table
            * Translation3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, -t.thickness_m / 2.0),
        Vector3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, t.thickness_m / 2.0),
    )
}

/// Floor, then the walls at -x, +x, -y, +y.
pub(crate) fn container_bodies(c: &ContainerSpec) -> [Body; 5] {
    let (hx, hy, w, h) = (
        c.inner_size_m[0] / 2.0,
        c.inner_size_m[1] / 2.0,
        c.wall_m,
        c.height_m,
    );
    let at = |x: f64, y: f64, z: f64, half: Vector3<f64>| {
        Body::new(c.robot_from_container * Translation3::new(x, y, z), half)
    };
    [
        at(0.0, 0.0, -w / 2.0, Vector3::new(hx + w, hy + w, w / 2.0)),
        at(
            -hx - w / 2.0,
            0.0,
            h / 2.0,
            Vector3::new(w / 2.0, hy + w, h / 2.0),
        ),
        at(
            hx + w / 2.0,
            0.0,
            h / 2.0,
            Vector3::new(w / 2.0, hy + w, h / 2.0),
        ),
        at(
            0.0,
            -hy - w / 2.0,
            h / 2.0,
            Vector3::new(hx, w / 2.0, h / 2.0),
        ),
        at(
            0.0,
            hy + w / 2.0,
            h / 2.0,
            Vector3::new(hx, w / 2.0, h / 2.0),
        ),
    ]
}

/// A scene's name: 1..=[`MAX_SCENE_NAME_LEN`] bytes without control characters.
pub(crate) fn check_scene_name(name: &str) -> Result<(), WorldError> {
    if name.is_empty() || name.len() > MAX_SCENE_NAME_LEN || name.chars().any(char::is_control) {
        return Err(invalid(
            "name",
            format!("must be 1..={MAX_SCENE_NAME_LEN} bytes without control characters"),
        ));
    }
    Ok(())
}

/// The checks of a scene's objects that hold whatever they stand on: their count, names
/// (unique), descriptions (of kind `object`), poses and hidden marks, and that no two
/// overlap. Field names as [`SceneSpec::validate`] gives them (`objects[1].name`).
pub(crate) fn check_objects(objects: &[ObjectSpec]) -> Result<(), WorldError> {
    if objects.len() > MAX_OBJECTS {
        return Err(invalid(
            "objects",
            format!("{} objects, at most {MAX_OBJECTS}", objects.len()),
        ));
    }
    for (i, o) in objects.iter().enumerate() {
        let f = |s: &str| format!("objects[{i}].{s}");
        if o.description.kind != Kind::Object {
            return Err(invalid(f("description"), "must be of kind `object`"));
        }
        check_name(
            &f("name"),
            &o.description.name,
            perception::description::MAX_NAME_LEN,
            false,
        )
        .map_err(|e| invalid(f("name"), e.to_string()))?;
        if objects[..i]
            .iter()
            .any(|p| p.description.name == o.description.name)
        {
            return Err(invalid(
                f("name"),
                format!(
                    "`{}` is used twice (names must be unique)",
                    o.description.name
                ),
            ));
        }
        check_pose(&f("robot_from_object"), &o.robot_from_object)?;
        for (k, &m) in o.hidden_marks.iter().enumerate() {
            if m >= o.description.marks.len() {
                return Err(invalid(
                    f(&format!("hidden_marks[{k}]")),
                    format!(
                        "{m}: the description has {} marks",
                        o.description.marks.len()
                    ),
                ));
            }
            if o.hidden_marks[..k].contains(&m) {
                return Err(invalid(
                    f(&format!("hidden_marks[{k}]")),
                    format!("{m} twice"),
                ));
            }
        }
    }
    let bodies: Vec<Body> = objects
        .iter()
        .map(|o| Body::of_object(&o.robot_from_object, &o.description.shape))
        .collect();
    for (i, b) in bodies.iter().enumerate() {
        if let Some(k) = (0..i).find(|&k| b.penetration(&bodies[k], OVERLAP_TOLERANCE_M).is_some())
        {
            return Err(invalid(
                format!("objects[{i}].robot_from_object"),
                format!("the object overlaps objects[{k}] `{}`", objects[k].name()),
            ));
        }
    }
    Ok(())
}

impl SceneSpec {
    /// Checks every field (SI names, e.g. `objects[2].hidden_marks[0]`) and that no two
    /// bodies overlap. [`super::World::new`] calls it; scene files are checked too.
    pub fn validate(&self) -> Result<(), WorldError> {
        check_scene_name(&self.name)?;
        let t = &self.table;
        check_pose("table.robot_from_table", &t.robot_from_table)?;
        check_len("table.size_m[0]", t.size_m[0], 0.05, MAX_COORD_M)?;
        check_len("table.size_m[1]", t.size_m[1], 0.05, MAX_COORD_M)?;
        check_len("table.thickness_m", t.thickness_m, 0.001, 0.5)?;
        if let Some(d) = &t.description
            && d.kind != Kind::Table
        {
            return Err(invalid(
                "table.description",
                "must be a description of kind `table`",
            ));
        }
        if self.containers.len() > MAX_CONTAINERS {
            return Err(invalid(
                "containers",
                format!(
                    "{} containers, at most {MAX_CONTAINERS}",
                    self.containers.len()
                ),
            ));
        }
        for (i, c) in self.containers.iter().enumerate() {
            let f = |s: &str| format!("containers[{i}].{s}");
            check_name(&f("name"), &c.name, MAX_CONTAINER_LEN, false)
                .map_err(|e| invalid(f("name"), e.to_string()))?;
            if self.containers[..i].iter().any(|o| o.name == c.name) {
                return Err(invalid(f("name"), format!("`{}` is used twice", c.name)));
            }
            check_pose(&f("robot_from_container"), &c.robot_from_container)?;
            check_len(&f("inner_size_m[0]"), c.inner_size_m[0], 0.02, 2.0)?;
            check_len(&f("inner_size_m[1]"), c.inner_size_m[1], 0.02, 2.0)?;
            check_len(&f("height_m"), c.height_m, 0.005, 1.0)?;
            check_len(&f("wall_m"), c.wall_m, 0.001, 0.1)?;
        }
        check_objects(&self.objects)?;
        self.hand.validate()?;
        check_pose("hand_from_camera", &self.hand_from_camera)?;
        check_pose("robot_from_hand_home", &self.robot_from_hand_home)?;
        check_len(
            "home_opening_m",
            self.home_opening_m,
            0.0,
            self.hand.max_opening_m,
        )?;
        check_len("sensor_noise_m", self.sensor_noise_m, 0.0, 0.05)?;
        if !(self.floor_z_m.is_finite() && self.floor_z_m > -MAX_COORD_M && self.floor_z_m < 0.0) {
            return Err(invalid("floor_z_m", "must be below 0 and above -3 m"));
        }
        // Nothing overlaps.
        let table = table_body(&self.table);
        let bins: Vec<(usize, Body)> = self
            .containers
            .iter()
            .enumerate()
            .flat_map(|(i, c)| container_bodies(c).into_iter().map(move |b| (i, b)))
            .collect();
        for (i, c) in self.containers.iter().enumerate() {
            if container_bodies(c)
                .iter()
                .any(|b| b.penetration(&table, OVERLAP_TOLERANCE_M).is_some())
            {
                return Err(invalid(
                    format!("containers[{i}].robot_from_container"),
                    "the container overlaps the table",
                ));
            }
        }
        let bodies: Vec<Body> = self
            .objects
            .iter()
            .map(|o| Body::of_object(&o.robot_from_object, &o.description.shape))
            .collect();
        for (i, b) in bodies.iter().enumerate() {
            let f = format!("objects[{i}].robot_from_object");
            if b.penetration(&table, OVERLAP_TOLERANCE_M).is_some() {
                return Err(invalid(f, "the object is inside the table"));
            }
            if let Some((c, _)) = bins
                .iter()
                .find(|(_, cb)| b.penetration(cb, OVERLAP_TOLERANCE_M).is_some())
            {
                return Err(invalid(
                    f,
                    format!(
                        "the object overlaps container `{}`",
                        self.containers[*c].name
                    ),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_scene_is_valid_and_as_described() {
        let s = SceneSpec::paper();
        s.validate().unwrap();
        assert_eq!(s.objects.len(), 3);
        let names: Vec<&str> = s.objects.iter().map(|o| o.name()).collect();
        assert_eq!(names, ["bottle_500ml", "juice_250ml", "flashlight"]);
        // Containers named as the descriptions say.
        for o in &s.objects {
            assert!(
                s.containers
                    .iter()
                    .any(|c| c.name == o.description.container),
                "{}",
                o.description.container
            );
        }
        for o in &s.objects {
            let p = o.robot_from_object.translation.vector;
            assert!((0.45..=0.65).contains(&p.x) && p.y.abs() <= 0.15, "{p:?}");
        }
        // Containers within reach and beside the table.
        let table = table_body(&s.table);
        for c in &s.containers {
            let r = c.robot_from_container.translation.vector.xy().norm();
            assert!((0.4..0.65).contains(&r), "{r}");
            for b in container_bodies(c) {
                assert!(b.distance(&table) > 0.01);
            }
        }
        // No two objects closer than 20 mm.
        let bodies: Vec<Body> = s
            .objects
            .iter()
            .map(|o| Body::of_object(&o.robot_from_object, &o.description.shape))
            .collect();
        for i in 0..3 {
            for k in 0..i {
                assert!(bodies[i].distance(&bodies[k]) > 0.02, "{i} {k}");
            }
        }
    }

    #[test]
    fn random_scenes_are_valid_tight_and_reachable() {
        let mut counts = [0usize; 9];
        let mut hidden_all = 0;
        for seed in 0..60 {
            let s = SceneSpec::random(seed);
            s.validate().unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            assert!((2..=8).contains(&s.objects.len()), "seed {seed}");
            counts[s.objects.len()] += 1;
            assert_eq!(s, SceneSpec::random(seed), "deterministic");
            let bodies: Vec<Body> = s
                .objects
                .iter()
                .map(|o| Body::of_object(&o.robot_from_object, &o.description.shape))
                .collect();
            let table = table_body(&s.table);
            let mut world = World::new(&s, seed).unwrap();
            let mut min_gap = f64::INFINITY;
            for (i, o) in s.objects.iter().enumerate() {
                let r = o.robot_from_object.translation.vector.xy().norm();
                assert!((RANDOM_REACH_M.0..=RANDOM_REACH_M.1).contains(&r));
                assert!(has_free_grasp(&s.hand, &s.objects, i, &bodies, &table));
                assert!(
                    o.hidden_marks.len() < o.description.marks.len(),
                    "seed {seed}: {} has no mark left",
                    o.name()
                );
                assert!(
                    (0..o.description.marks.len())
                        .filter(|k| !o.hidden_marks.contains(k))
                        .any(|k| world.knowable(i, k)),
                    "seed {seed}: no mark of {} can be seen from within reach",
                    o.name()
                );
                if o.hidden_marks.len() + 1 == o.description.marks.len() {
                    hidden_all += 1;
                }
                for k in 0..i {
                    let d = bodies[i].distance(&bodies[k]);
                    assert!(
                        d >= 0.0099,
                        "seed {seed}: {i} {k} {d} {:?} {:?} {:?} {:?}",
                        s.objects[i].robot_from_object,
                        s.objects[i].name(),
                        s.objects[k].robot_from_object,
                        s.objects[k].name()
                    );
                    min_gap = min_gap.min(d);
                }
            }
            // No container is sent more than it holds.
            for c in &s.containers {
                let sent: f64 = s
                    .objects
                    .iter()
                    .filter(|o| o.description.container == c.name)
                    .map(|o| footprint_m2(&o.description))
                    .sum();
                assert!(
                    sent <= container_room_m2(c),
                    "seed {seed}: {} overfilled",
                    c.name
                );
            }
            // Names unique and derived from the description's.
            for o in &s.objects {
                assert!(
                    ["bottle_500ml", "juice_250ml", "flashlight"]
                        .iter()
                        .any(|n| o.name().starts_with(n))
                );
            }
        }
        assert!(
            counts[2..].iter().filter(|&&c| c > 0).count() >= 4,
            "{counts:?}"
        );
        assert!(hidden_all > 0);
    }

    #[test]
    fn validation_names_the_field() {
        let mut s = SceneSpec::paper();
        s.objects[2].hidden_marks = vec![7];
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("objects[2].hidden_marks[0]"), "{e}");
        let mut s = SceneSpec::paper();
        s.objects[1].robot_from_object = s.objects[0].robot_from_object;
        let e = s.validate().unwrap_err().to_string();
        assert!(
            e.contains("objects[1].robot_from_object") && e.contains("overlaps"),
            "{e}"
        );
        let mut s = SceneSpec::paper();
        s.objects[1].description.name = "bottle_500ml".into();
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("objects[1].name")
        );
        let mut s = SceneSpec::paper();
        s.sensor_noise_m = f64::NAN;
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("sensor_noise_m")
        );
        let mut s = SceneSpec::paper();
        s.containers[1].name = "bin_a".into();
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("containers[1].name")
        );
    }
}
