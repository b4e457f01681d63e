//! The scene file: what stands on the table, and nothing else — the table, the containers,
//! the home pose and the hand-eye transform are the cell's and come from its cell file
//! (`cells/*.toml`) or, for `cell-sim`, from the defaults (the paper cell's layout). One
//! format for `cell plan`, `cell sim --scene`, `cell demo --scene` and `cell-sim --scene`
//! (`scenes/*.toml`).
//!
//! TOML, millimetres and degrees; the file is untrusted input: at most
//! [`MAX_SCENE_FILE_BYTES`], unknown fields are errors, NaN/inf refused, every error names
//! the field.
//!
//! ```toml
//! name = "paper"                  # 1..=64 bytes
//! sensor_noise_mm = 1.0           # optional (the virtual cell): σ of the fingertip
//!                                 # sensors' distance noise, 0..=50 (default 1)
//!
//! [[objects]]                     # up to 64
//! description = "bottle_500ml"    # shipped (bottle_500ml, juice_250ml, flashlight) or a
//!                                 # description file, relative to this file
//! name = "bottle"                 # optional (default: the description's); unique
//! robot_from_object = { translation_mm = [500, 110, 0], rpy_deg = [0, 0, 0] }
//! hidden_marks = []               # optional: marks (indices) not on the object
//! # Only `cell plan` reads these: how well the planner is taken to know the object.
//! sigma_mm = [1, 1, 1]            # optional: 1 σ of its position (default: exactly)
//! sigma_deg = [0.5, 0.5, 0.5]     # optional: 1 σ of its rotation about x, y, z
//! known = true                    # optional: false = its marks were not read; its box
//!                                 # is unseen space to the planner
//! ```
//!
//! `robot_from_object`: the object's frame (its description's) in the robot frame, `rpy_deg`
//! optional (`R = Rz(yaw) Ry(pitch) Rx(roll)`), spelled as the cell file spells its poses.
//! [`SceneFile::load`] reads and checks a file (the objects among themselves: names, marks,
//! poses, no two overlapping); [`SceneFile::on`] stands its objects in a layout and checks
//! them there (none in the table or a container); [`SceneSpec::from_file`] does both on the
//! default layout.

use super::error::{WorldError, invalid};
use super::spec::{
    MAX_OBJECTS, ObjectSpec, SceneSpec, builtin_description, check_objects, check_scene_name,
};
use perception::description::{MAX_NAME_LEN, ObjectDescription, check_name};
use perception::geometry::Pose;
use serde::Deserialize;
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Largest scene file read.
pub const MAX_SCENE_FILE_BYTES: u64 = 1 << 20;
/// Largest description file a scene may name.
pub const MAX_DESCRIPTION_FILE_BYTES: u64 = 64 << 10;
/// Largest |coordinate| in a scene file, millimetres.
const MAX_MM: f64 = 3000.0;
/// Largest position σ of an object, millimetres.
const MAX_SIGMA_MM: f64 = 1000.0;
/// Largest rotation σ of an object, degrees.
const MAX_SIGMA_DEG: f64 = 180.0;
/// Fields of the old scene files (and of the cell file) that a scene does not hold.
const LAYOUT_FIELDS: [&str; 9] = [
    "table",
    "containers",
    "home",
    "hand_from_camera",
    "robot",
    "unseen",
    "hand",
    "workspace",
    "planner",
];

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseText {
    translation_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObjectText {
    description: String,
    #[serde(default)]
    name: Option<String>,
    robot_from_object: PoseText,
    #[serde(default)]
    hidden_marks: Vec<i64>,
    #[serde(default)]
    sigma_mm: Option<[f64; 3]>,
    #[serde(default)]
    sigma_deg: Option<[f64; 3]>,
    #[serde(default)]
    known: Option<bool>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneText {
    name: String,
    #[serde(default)]
    sensor_noise_mm: Option<f64>,
    #[serde(default)]
    objects: Vec<ObjectText>,
}

/// How `cell plan` takes the planner to know an object of a scene file (the virtual cell
/// ignores it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Knowledge {
    /// Its marks were read: the planner knows its description and pose (to `sigma`). Not
    /// known: its box is space no camera saw.
    pub known: bool,
    /// 1 σ of the position along robot x, y, z (m).
    pub sigma_m: [f64; 3],
    /// 1 σ of the rotation about robot x, y, z (rad).
    pub sigma_rad: [f64; 3],
}

impl Default for Knowledge {
    /// Known exactly.
    fn default() -> Self {
        Knowledge {
            known: true,
            sigma_m: [0.0; 3],
            sigma_rad: [0.0; 3],
        }
    }
}

/// An object of a scene file: what stands there, and how the planner is taken to know it.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneObject {
    pub object: ObjectSpec,
    pub knowledge: Knowledge,
}

/// A scene file, read and checked: what stands on the table. Its objects are checked among
/// themselves; [`SceneFile::on`] checks them against a layout.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneFile {
    /// Name for reports.
    pub name: String,
    /// The file's `sensor_noise_mm` (m), if it states one.
    pub sensor_noise_m: Option<f64>,
    pub objects: Vec<SceneObject>,
}

fn finite(field: &str, v: &[f64], limit: f64) -> Result<(), WorldError> {
    for x in v {
        if !x.is_finite() {
            return Err(invalid(field, "must be a finite number"));
        }
        if x.abs() > limit {
            return Err(invalid(field, format!("|{x}| exceeds {limit}")));
        }
    }
    Ok(())
}

fn pose(field: &str, p: &PoseText) -> Result<Pose, WorldError> {
    finite(
        &format!("{field}.translation_mm"),
        &p.translation_mm,
        MAX_MM,
    )?;
    finite(&format!("{field}.rpy_deg"), &p.rpy_deg, 360.0)?;
    Ok(super::spec::pose_m_deg(
        p.translation_mm.map(|v| v * 1e-3),
        p.rpy_deg,
    ))
}

fn within(field: &str, v: f64, min: f64, max: f64, unit: &str) -> Result<f64, WorldError> {
    if !(v.is_finite() && v >= min && v <= max) {
        return Err(invalid(
            field,
            format!("{v} {unit} is outside [{min}, {max}] {unit}"),
        ));
    }
    Ok(v)
}

fn sigmas(field: &str, v: Option<[f64; 3]>, max: f64, unit: &str) -> Result<[f64; 3], WorldError> {
    let v = v.unwrap_or([0.0; 3]);
    for (k, x) in v.iter().enumerate() {
        within(&format!("{field}[{k}]"), *x, 0.0, max, unit)?;
    }
    Ok(v)
}

/// Read at most `limit` bytes of a file as UTF-8 (checked while reading: a FIFO or
/// `/dev/zero` is refused, not read until memory runs out).
fn read_limited(path: &Path, limit: u64) -> Result<String, WorldError> {
    let p = path.display().to_string();
    let f = std::fs::File::open(path).map_err(|e| WorldError::Io {
        path: p.clone(),
        why: e.to_string(),
    })?;
    let mut buf = Vec::new();
    f.take(limit + 1)
        .read_to_end(&mut buf)
        .map_err(|e| WorldError::Io {
            path: p.clone(),
            why: e.to_string(),
        })?;
    if buf.len() as u64 > limit {
        return Err(WorldError::TooLarge {
            path: p,
            bytes: buf.len() as u64,
            limit,
        });
    }
    String::from_utf8(buf).map_err(|_| WorldError::Io {
        path: p,
        why: "not UTF-8 text".into(),
    })
}

struct Descriptions<'a> {
    base_dir: &'a Path,
    cache: HashMap<PathBuf, ObjectDescription>,
}

impl Descriptions<'_> {
    fn get(&mut self, field: &str, what: &str) -> Result<ObjectDescription, WorldError> {
        if let Some(d) = builtin_description(what) {
            return Ok(d);
        }
        if what.is_empty() || what.len() > 4096 || what.chars().any(char::is_control) {
            return Err(invalid(field, "must be a shipped name or a file path"));
        }
        let path = self.base_dir.join(what);
        if let Some(d) = self.cache.get(&path) {
            return Ok(d.clone());
        }
        let text = read_limited(&path, MAX_DESCRIPTION_FILE_BYTES).map_err(|e| {
            invalid(
                field,
                format!("`{what}` is neither a shipped description nor a readable file: {e}"),
            )
        })?;
        let d = ObjectDescription::from_toml_str(&text)
            .map_err(|e| invalid(field, format!("{}: {e}", path.display())))?;
        self.cache.insert(path, d.clone());
        Ok(d)
    }
}

/// The file as TOML, with a pointer to the cell file when it holds a layout (an old scene
/// file, or a cell file given as a scene).
fn toml_error(text: &str, e: toml::de::Error) -> WorldError {
    let mut why = e.to_string();
    if let Ok(t) = toml::from_str::<toml::Table>(text)
        && let Some(f) = LAYOUT_FIELDS.iter().find(|f| t.contains_key(**f))
    {
        why = format!(
            "`{f}` is not a scene's: a scene holds only `name`, `sensor_noise_mm` and \
             `[[objects]]`; the layout (table, containers, home, hand-eye) and the tuning are \
             the cell file's (--config)\n{why}"
        );
    }
    WorldError::Toml {
        path: "<text>".into(),
        why,
    }
}

impl SceneFile {
    /// Read and check a scene file; description paths are relative to its folder.
    pub fn load(path: &Path) -> Result<SceneFile, WorldError> {
        let text = read_limited(path, MAX_SCENE_FILE_BYTES)?;
        let base = path.parent().unwrap_or(Path::new("."));
        SceneFile::parse(&text, base).map_err(|e| match e {
            WorldError::Toml { why, .. } => WorldError::Toml {
                path: path.display().to_string(),
                why,
            },
            other => other,
        })
    }

    /// Parse and check scene TOML text; description paths are relative to `base_dir`.
    pub fn parse(text: &str, base_dir: &Path) -> Result<SceneFile, WorldError> {
        if text.len() as u64 > MAX_SCENE_FILE_BYTES {
            return Err(WorldError::TooLarge {
                path: "<text>".into(),
                bytes: text.len() as u64,
                limit: MAX_SCENE_FILE_BYTES,
            });
        }
        let f: SceneText = toml::from_str(text).map_err(|e| toml_error(text, e))?;
        let mut sensor_noise_m = None;
        if let Some(v) = f.sensor_noise_mm {
            sensor_noise_m = Some(within("sensor_noise_mm", v, 0.0, 50.0, "mm")? * 1e-3);
        }
        if f.objects.len() > MAX_OBJECTS {
            return Err(invalid(
                "objects",
                format!("{} objects, at most {MAX_OBJECTS}", f.objects.len()),
            ));
        }
        let mut descriptions = Descriptions {
            base_dir,
            cache: HashMap::new(),
        };
        let mut objects = Vec::with_capacity(f.objects.len());
        for (i, o) in f.objects.into_iter().enumerate() {
            let fld = |s: &str| format!("objects[{i}].{s}");
            let mut d = descriptions.get(&fld("description"), &o.description)?;
            if let Some(n) = o.name {
                check_name(&fld("name"), &n, MAX_NAME_LEN, false)
                    .map_err(|e| invalid(fld("name"), e.to_string()))?;
                d.name = n;
            }
            let mut hidden = Vec::with_capacity(o.hidden_marks.len());
            for (k, &m) in o.hidden_marks.iter().enumerate() {
                let m = usize::try_from(m).map_err(|_| {
                    invalid(
                        fld(&format!("hidden_marks[{k}]")),
                        format!("{m}: a mark's index is 0 or more"),
                    )
                })?;
                hidden.push(m);
            }
            let known = o.known.unwrap_or(true);
            if !known && (o.sigma_mm.is_some() || o.sigma_deg.is_some()) {
                return Err(invalid(
                    fld(if o.sigma_mm.is_some() {
                        "sigma_mm"
                    } else {
                        "sigma_deg"
                    }),
                    "an object the planner does not know (known = false) has no pose \
                     estimate to be uncertain",
                ));
            }
            let sigma_mm = sigmas(&fld("sigma_mm"), o.sigma_mm, MAX_SIGMA_MM, "mm")?;
            let sigma_deg = sigmas(&fld("sigma_deg"), o.sigma_deg, MAX_SIGMA_DEG, "deg")?;
            objects.push(SceneObject {
                object: ObjectSpec {
                    robot_from_object: pose(&fld("robot_from_object"), &o.robot_from_object)?,
                    description: d,
                    hidden_marks: hidden,
                },
                knowledge: Knowledge {
                    known,
                    sigma_m: sigma_mm.map(|v| v * 1e-3),
                    sigma_rad: sigma_deg.map(f64::to_radians),
                },
            });
        }
        let file = SceneFile {
            name: f.name,
            sensor_noise_m,
            objects,
        };
        // The checks that hold on any layout; the rest are [`SceneFile::on`]'s.
        check_scene_name(&file.name)?;
        check_objects(&file.specs())?;
        Ok(file)
    }

    /// The objects as the virtual cell holds them.
    pub fn specs(&self) -> Vec<ObjectSpec> {
        self.objects.iter().map(|o| o.object.clone()).collect()
    }

    /// This scene in `layout` (its table, containers, hand, camera and home; its objects are
    /// replaced by this file's, and its sensor noise by the file's when it states one),
    /// checked: no object in the table or a container (nor in another).
    pub fn on(&self, layout: &SceneSpec) -> Result<SceneSpec, WorldError> {
        let mut s = layout.clone();
        s.name.clone_from(&self.name);
        s.objects = self.specs();
        if let Some(n) = self.sensor_noise_m {
            s.sensor_noise_m = n;
        }
        s.validate()?;
        Ok(s)
    }
}

impl SceneSpec {
    /// Read and check a scene file on the default layout (the paper cell's table,
    /// containers, home and camera; [`SceneSpec::empty`]). For a cell's own layout:
    /// [`SceneFile::load`] and [`SceneFile::on`].
    pub fn from_file(path: &Path) -> Result<SceneSpec, WorldError> {
        SceneFile::load(path)?.on(&SceneSpec::empty("scene"))
    }

    /// Parse and check scene TOML text on the default layout; description paths are
    /// relative to `base_dir`.
    pub fn from_toml_str(text: &str, base_dir: &Path) -> Result<SceneSpec, WorldError> {
        SceneFile::parse(text, base_dir)?.on(&SceneSpec::empty("scene"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::World;
    use proptest::prelude::*;

    fn parse(text: &str) -> Result<SceneFile, WorldError> {
        SceneFile::parse(text, Path::new("."))
    }

    fn err(text: &str) -> String {
        match parse(text).and_then(|f| f.on(&SceneSpec::empty("x"))) {
            Ok(_) => panic!("accepted:\n{text}"),
            Err(e) => e.to_string(),
        }
    }

    /// A scene of one juice pack at (500, 0) mm, with `extra` lines in its object.
    fn obj(extra: &str) -> String {
        format!(
            "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\nrobot_from_object = {{ translation_mm = [500, 0, 0] }}\n{extra}"
        )
    }

    fn shipped() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes")
    }

    #[test]
    fn the_shipped_paper_scene_file_is_the_paper_scene() {
        let s = SceneSpec::from_file(&shipped().join("paper.toml")).unwrap();
        let p = SceneSpec::paper();
        assert_eq!(s.objects.len(), p.objects.len());
        for (a, b) in s.objects.iter().zip(&p.objects) {
            assert_eq!(a.description, b.description);
            assert_eq!(a.hidden_marks, b.hidden_marks);
            let (dt, dr) =
                perception::geometry::pose_error(&a.robot_from_object, &b.robot_from_object);
            assert!(dt < 1e-9 && dr < 1e-9);
        }
        // The layout is the default one, the paper scene's.
        assert_eq!(s.table, p.table);
        assert_eq!(s.containers, p.containers);
        assert_eq!(s.robot_from_hand_home, p.robot_from_hand_home);
        assert_eq!(s.hand_from_camera, p.hand_from_camera);
        assert_eq!(s.sensor_noise_m, p.sensor_noise_m);
        // For `cell plan`: the bottle and juice pack known to a σ, the flashlight not known.
        let f = SceneFile::load(&shipped().join("paper.toml")).unwrap();
        let known: Vec<bool> = f.objects.iter().map(|o| o.knowledge.known).collect();
        assert_eq!(known, [true, true, false]);
        assert!((f.objects[0].knowledge.sigma_m[0] - 0.001).abs() < 1e-12);
        assert!((f.objects[0].knowledge.sigma_rad[2] - 1f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn every_shipped_scene_loads_and_the_virtual_cell_holds_it() {
        let mut count = 0;
        for entry in std::fs::read_dir(shipped()).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let s = SceneSpec::from_file(&path)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                World::new(&s, 1).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                count += 1;
            }
        }
        assert!(count >= 5, "{count} scenes");
        let e = SceneFile::load(&shipped().join("example-files.toml")).unwrap();
        assert_eq!(e.objects[0].object.name(), "my_juice");
        assert_eq!(e.objects[0].object.description.container, "bin_b");
        assert_eq!(e.objects[1].object.hidden_marks, [3]);
        let b = SceneFile::load(&shipped().join("blind-spot.toml")).unwrap();
        assert_eq!(b.objects[0].object.name(), "coaster");
        assert_eq!(b.objects[1].object.description.grasps.len(), 2);
    }

    #[test]
    fn a_minimal_file_gets_the_defaults() {
        let f = parse(&obj("")).unwrap();
        assert_eq!(f.sensor_noise_m, None);
        assert_eq!(f.objects[0].knowledge, Knowledge::default());
        assert_eq!(f.objects[0].object.name(), "juice_250ml");
        assert!(f.objects[0].object.hidden_marks.is_empty());
        let s = f.on(&SceneSpec::empty("layout")).unwrap();
        assert_eq!(s.name, "x");
        assert_eq!(s.containers.len(), 2);
        assert!(s.table.description.is_some());
        assert!((s.sensor_noise_m - 0.001).abs() < 1e-12);
        let s = parse("name = \"x\"\n").unwrap();
        assert!(s.objects.is_empty());
    }

    #[test]
    fn unknown_fields_are_refused_by_name() {
        assert!(err(&obj("colour = 3\n")).contains("colour"));
        // The old planner's `storage` and the old virtual cell's top-level pose.
        assert!(err(&obj("storage = \"bin_b\"\n")).contains("storage"));
        assert!(err(&obj("translation_mm = [1, 2, 3]\n")).contains("translation_mm"));
        assert!(err("name = \"x\"\nfloor_z_mm = -750\n").contains("floor_z_mm"));
        // A layout is the cell file's: the error says so.
        for layout in [
            "[table]\ntranslation_mm = [300, -225, 0]\nsize_mm = [600, 450]\nthickness_mm = 25\n",
            "[[containers]]\nname = \"b\"\n",
            "[home]\ntranslation_mm = [0, 0, 0]\n",
            "[[unseen]]\nname = \"u\"\n",
        ] {
            let e = err(&format!("name = \"x\"\n{layout}"));
            assert!(e.contains("cell file") && e.contains("--config"), "{e}");
        }
    }

    #[test]
    fn a_bad_description_is_refused_by_field() {
        let bad = |d: &str| {
            err(&format!(
                "name = \"x\"\n[[objects]]\ndescription = \"{d}\"\nrobot_from_object = {{ translation_mm = [500, 0, 0] }}\n"
            ))
        };
        let e = bad("nope.toml");
        assert!(
            e.contains("objects[0].description") && e.contains("nope.toml"),
            "{e}"
        );
        let e = bad("");
        assert!(e.contains("objects[0].description"), "{e}");
        // A table is not an object.
        let e = bad("table");
        assert!(
            e.contains("objects[0].description") && e.contains("kind"),
            "{e}"
        );
        // A file that is not a description.
        let dir = std::env::temp_dir().join(format!("scene-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("junk.toml"), "name = 3\n").unwrap();
        let e = SceneFile::parse(
            "name = \"x\"\n[[objects]]\ndescription = \"junk.toml\"\nrobot_from_object = { translation_mm = [500, 0, 0] }\n",
            &dir,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("objects[0].description") && e.contains("junk.toml"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
        // Missing.
        let e = err(
            "name = \"x\"\n[[objects]]\nrobot_from_object = { translation_mm = [500, 0, 0] }\n",
        );
        assert!(e.contains("description"), "{e}");
    }

    #[test]
    fn a_bad_pose_is_refused_by_field() {
        let pose = |p: &str| {
            err(&format!(
                "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\nrobot_from_object = {p}\n"
            ))
        };
        let e = pose("{ translation_mm = [5000, 0, 0] }");
        assert!(
            e.contains("objects[0].robot_from_object.translation_mm"),
            "{e}"
        );
        let e = pose("{ translation_mm = [500, 0, 0], rpy_deg = [nan, 0, 0] }");
        assert!(e.contains("objects[0].robot_from_object.rpy_deg"), "{e}");
        let e = pose("{ translation_mm = [500, 0, 0], rpy_deg = [0, 0, 1000] }");
        assert!(e.contains("objects[0].robot_from_object.rpy_deg"), "{e}");
        let e = pose("{ translation_mm = [500, 0] }");
        assert!(e.contains("robot_from_object"), "{e}");
        let e = pose("{ rpy_deg = [0, 0, 0] }");
        assert!(e.contains("translation_mm"), "{e}");
        let e = pose("{ translation_mm = [500, 0, 0], yaw_deg = 3 }");
        assert!(e.contains("yaw_deg"), "{e}");
        let e = err("name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\n");
        assert!(e.contains("robot_from_object"), "{e}");
        // Inside the table, in a container, in another object: the field is the pose.
        let e = pose("{ translation_mm = [500, 0, -50] }");
        assert!(
            e.contains("objects[0].robot_from_object") && e.contains("table"),
            "{e}"
        );
        let e = pose("{ translation_mm = [420, 260, 0] }");
        assert!(
            e.contains("objects[0].robot_from_object") && e.contains("bin_a"),
            "{e}"
        );
        let two = "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\nrobot_from_object = { translation_mm = [500, 0, 0] }\n[[objects]]\ndescription = \"bottle_500ml\"\nrobot_from_object = { translation_mm = [510, 0, 0] }\n";
        let e = parse(two).unwrap_err().to_string();
        assert!(
            e.contains("objects[1].robot_from_object") && e.contains("overlaps"),
            "{e}"
        );
    }

    #[test]
    fn other_fields_are_checked_by_name() {
        assert!(err(&obj("hidden_marks = [2]\n")).contains("objects[0].hidden_marks[0]"));
        assert!(err(&obj("hidden_marks = [-1]\n")).contains("objects[0].hidden_marks[0]"));
        assert!(err(&obj("hidden_marks = [1, 1]\n")).contains("objects[0].hidden_marks[1]"));
        assert!(err(&obj("name = \"a b\"\n")).contains("objects[0].name"));
        assert!(err(&obj("sigma_mm = [1, -1, 1]\n")).contains("objects[0].sigma_mm[1]"));
        assert!(err(&obj("sigma_mm = [1, nan, 1]\n")).contains("objects[0].sigma_mm[1]"));
        assert!(err(&obj("sigma_deg = [1, 1, 500]\n")).contains("objects[0].sigma_deg[2]"));
        assert!(err(&obj("sigma_mm = [1, 1]\n")).contains("sigma_mm"));
        assert!(err(&obj("known = \"no\"\n")).contains("known"));
        let e = err(&obj("known = false\nsigma_mm = [1, 1, 1]\n"));
        assert!(
            e.contains("objects[0].sigma_mm") && e.contains("known"),
            "{e}"
        );
        let f = parse(&obj("known = false\n")).unwrap();
        assert!(!f.objects[0].knowledge.known);
        assert!(err("name = \"x\"\nsensor_noise_mm = inf\n").contains("sensor_noise_mm"));
        assert!(err("name = \"x\"\nsensor_noise_mm = 80\n").contains("sensor_noise_mm"));
        let e = err("name = \"\"\n");
        assert!(e.contains("`name`"), "{e}");
        let e = err(
            "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\nrobot_from_object = { translation_mm = [500, 0, 0] }\n[[objects]]\ndescription = \"juice_250ml\"\nrobot_from_object = { translation_mm = [600, 0, 0] }\n",
        );
        assert!(e.contains("objects[1].name"), "{e}");
        assert!(err("name = 3").contains("name"));
        assert!(err("").contains("name"));
    }

    #[test]
    fn a_scene_is_checked_on_the_layout_it_stands_in() {
        let f = parse(&obj("")).unwrap();
        // A layout with a container where the juice pack stands.
        let mut layout = SceneSpec::empty("layout");
        layout.containers[0].robot_from_container =
            super::super::spec::pose_m_deg([0.5, 0.0, 0.05], [0.0; 3]);
        let e = f.on(&layout).unwrap_err().to_string();
        assert!(
            e.contains("objects[0].robot_from_object") && e.contains("bin_a"),
            "{e}"
        );
        let mut layout = SceneSpec::empty("layout");
        layout.containers.clear();
        layout.sensor_noise_m = 0.002;
        let s = f.on(&layout).unwrap();
        assert!(s.containers.is_empty() && (s.sensor_noise_m - 0.002).abs() < 1e-12);
        let s = parse(&format!("sensor_noise_mm = 0.5\n{}", obj("")))
            .unwrap()
            .on(&layout)
            .unwrap();
        assert!((s.sensor_noise_m - 0.0005).abs() < 1e-12);
    }

    #[test]
    fn a_file_names_itself_in_its_errors() {
        let dir = std::env::temp_dir().join(format!("scene-file-name-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("typo.toml");
        std::fs::write(&path, obj("colour = 3\n")).unwrap();
        let e = SceneFile::load(&path).unwrap_err().to_string();
        assert!(e.contains("typo.toml") && e.contains("colour"), "{e}");
        let e = SceneFile::load(&dir.join("missing.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.toml"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn oversized_and_garbage_input_is_refused_without_panic() {
        let big = format!(
            "name = \"x\"\n# {}\n",
            "a".repeat(MAX_SCENE_FILE_BYTES as usize)
        );
        assert!(matches!(parse(&big), Err(WorldError::TooLarge { .. })));
        for text in [
            "\u{0}",
            "[[objects]]\n",
            "name = \"x\"\nobjects = 5",
            "name=\"x\"\n[[objects]]\nrobot_from_object = 3\n",
        ] {
            assert!(parse(text).is_err(), "{text:?}");
        }
        let many = format!(
            "name = \"x\"\n{}",
            "[[objects]]\ndescription = \"juice_250ml\"\nrobot_from_object = { translation_mm = [500, 0, 0] }\n"
                .repeat(65)
        );
        assert!(err(&many).contains("objects"));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(5), ..ProptestConfig::default() })]

        /// Arbitrary text never panics the loader.
        #[test]
        fn garbage_never_panics(text in "\\PC{0,400}") {
            let _ = parse(&text);
        }

        /// A valid scene with one number replaced by anything loads and stands on the
        /// default layout, or is refused; it never panics.
        #[test]
        fn any_number_in_a_valid_scene_never_panics(
            value in prop_oneof![
                any::<f64>(),
                Just(f64::NAN),
                Just(f64::INFINITY),
                -1e4f64..1e4,
            ],
            slot in 0usize..5,
        ) {
            let base = format!("sensor_noise_mm = 1\n{}", obj("sigma_mm = [1, 1, 1]\nsigma_deg = [1, 1, 1]\n"));
            let v = if value.is_nan() { "nan".to_string() } else if value.is_infinite() { if value > 0.0 { "inf".into() } else { "-inf".into() } } else { format!("{value:e}") };
            let (needle, replacement) = match slot {
                0 => ("sensor_noise_mm = 1", format!("sensor_noise_mm = {v}")),
                1 => ("[500, 0, 0]", format!("[{v}, 0, 0]")),
                2 => ("[500, 0, 0] }", format!("[500, 0, 0], rpy_deg = [0, {v}, 0] }}")),
                3 => ("sigma_mm = [1, 1, 1]", format!("sigma_mm = [1, {v}, 1]")),
                _ => ("sigma_deg = [1, 1, 1]", format!("sigma_deg = [{v}, 1, 1]")),
            };
            let text = base.replacen(needle, &replacement, 1);
            if let Ok(f) = parse(&text) {
                let _ = f.on(&SceneSpec::empty("x"));
            }
        }
    }
}
