//! The scene file: TOML, millimetres and degrees, every field checked (the file is untrusted
//! input: at most [`MAX_SCENE_FILE_BYTES`], unknown fields are errors, NaN/inf refused, every
//! error names the field).
//!
//! ```toml
//! name = "paper"                  # 1..=64 bytes
//! sensor_noise_mm = 1.0           # optional, 0..=50 (default 1)
//! floor_z_mm = -750               # optional: where objects dropped over nothing land
//! home_opening_mm = 100           # optional: jaw opening at the start (default: max)
//!
//! [home]                          # optional: the hand's start pose (robot_from_hand)
//! translation_mm = [350, 0, 450]
//! rpy_deg = [180, 0, 0]           # R = Rz(yaw) Ry(pitch) Rx(roll)
//!
//! [hand_from_camera]              # optional: the hand camera's mount
//! translation_mm = [60, 0, -120]
//! rpy_deg = [0, 0, 0]
//!
//! [table]                         # optional (default: the shipped table 300 mm ahead)
//! translation_mm = [300, -225, 0] # robot_from_table: a corner of the top, top at z = 0
//! rpy_deg = [0, 0, 0]
//! size_mm = [600, 450]
//! thickness_mm = 25
//! description = "table"           # optional: marks on the top (built-in or a path)
//!
//! [[containers]]                  # optional (absent: bin_a and bin_b; `containers = []`: none)
//! name = "bin_a"
//! translation_mm = [420, 350, 0]  # robot_from_container: centre of the inner floor
//! rpy_deg = [0, 0, 0]
//! inner_size_mm = [180, 180]
//! height_mm = 100
//! wall_mm = 5
//!
//! [[objects]]                     # up to 64
//! description = "bottle_500ml"    # built-in (bottle_500ml, juice_250ml, flashlight) or a
//!                                 # description file, relative to this file
//! name = "bottle_500ml"           # optional (default: the description's); unique
//! translation_mm = [500, 110, 0]  # robot_from_object
//! rpy_deg = [0, 0, 0]
//! hidden_marks = []               # optional: marks not on the object
//! ```

use super::error::{WorldError, invalid};
use super::spec::{
    ContainerSpec, MAX_CONTAINERS, MAX_OBJECTS, ObjectSpec, SceneSpec, TableSpec,
    builtin_description, default_containers, default_table, pose_m_deg,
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

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FilePose {
    translation_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileTable {
    translation_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
    size_mm: [f64; 2],
    thickness_mm: f64,
    #[serde(default)]
    description: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileContainer {
    name: String,
    translation_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
    inner_size_mm: [f64; 2],
    height_mm: f64,
    wall_mm: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileObject {
    description: String,
    #[serde(default)]
    name: Option<String>,
    translation_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
    #[serde(default)]
    hidden_marks: Vec<i64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileScene {
    name: String,
    #[serde(default)]
    sensor_noise_mm: Option<f64>,
    #[serde(default)]
    floor_z_mm: Option<f64>,
    #[serde(default)]
    home_opening_mm: Option<f64>,
    #[serde(default)]
    home: Option<FilePose>,
    #[serde(default)]
    hand_from_camera: Option<FilePose>,
    #[serde(default)]
    table: Option<FileTable>,
    #[serde(default)]
    containers: Option<Vec<FileContainer>>,
    #[serde(default)]
    objects: Vec<FileObject>,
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

fn pose(field: &str, t_mm: [f64; 3], rpy_deg: [f64; 3]) -> Result<Pose, WorldError> {
    finite(&format!("{field}translation_mm"), &t_mm, MAX_MM)?;
    finite(&format!("{field}rpy_deg"), &rpy_deg, 360.0)?;
    Ok(pose_m_deg(t_mm.map(|v| v * 1e-3), rpy_deg))
}

fn positive_mm(field: &str, v: f64, min: f64, max: f64) -> Result<f64, WorldError> {
    if !(v.is_finite() && v >= min && v <= max) {
        return Err(invalid(
            field,
            format!("{v} mm is outside [{min}, {max}] mm"),
        ));
    }
    Ok(v * 1e-3)
}

/// Read at most `limit` bytes of a file as UTF-8.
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
            return Err(invalid(field, "must be a built-in name or a file path"));
        }
        let path = self.base_dir.join(what);
        if let Some(d) = self.cache.get(&path) {
            return Ok(d.clone());
        }
        let text = read_limited(&path, MAX_DESCRIPTION_FILE_BYTES).map_err(|e| {
            invalid(
                field,
                format!("`{what}` is neither a built-in description nor a readable file: {e}"),
            )
        })?;
        let d = ObjectDescription::from_toml_str(&text)
            .map_err(|e| invalid(field, format!("{}: {e}", path.display())))?;
        self.cache.insert(path, d.clone());
        Ok(d)
    }
}

impl SceneSpec {
    /// Read and check a scene file; description paths are relative to its directory.
    pub fn from_file(path: &Path) -> Result<SceneSpec, WorldError> {
        let text = read_limited(path, MAX_SCENE_FILE_BYTES)?;
        let base = path.parent().unwrap_or(Path::new("."));
        SceneSpec::from_toml_str(&text, base).map_err(|e| match e {
            WorldError::Toml { why, .. } => WorldError::Toml {
                path: path.display().to_string(),
                why,
            },
            other => other,
        })
    }

    /// Parse and check scene TOML text; description paths are relative to `base_dir`.
    pub fn from_toml_str(text: &str, base_dir: &Path) -> Result<SceneSpec, WorldError> {
        if text.len() as u64 > MAX_SCENE_FILE_BYTES {
            return Err(WorldError::TooLarge {
                path: "<text>".into(),
                bytes: text.len() as u64,
                limit: MAX_SCENE_FILE_BYTES,
            });
        }
        let f: FileScene = toml::from_str(text).map_err(|e| WorldError::Toml {
            path: "<text>".into(),
            why: e.to_string(),
        })?;
        let mut s = SceneSpec::empty(&f.name);
        let mut descriptions = Descriptions {
            base_dir,
            cache: HashMap::new(),
        };
        if let Some(v) = f.sensor_noise_mm {
            s.sensor_noise_m = positive_mm("sensor_noise_mm", v, 0.0, 50.0)?;
        }
        if let Some(v) = f.floor_z_mm {
            finite("floor_z_mm", &[v], MAX_MM)?;
            s.floor_z_m = v * 1e-3;
        }
        if let Some(v) = f.home_opening_mm {
            s.home_opening_m = positive_mm("home_opening_mm", v, 0.0, s.hand.max_opening_m * 1e3)?;
        }
        if let Some(p) = f.home {
            s.robot_from_hand_home = pose("home.", p.translation_mm, p.rpy_deg)?;
        }
        if let Some(p) = f.hand_from_camera {
            s.hand_from_camera = pose("hand_from_camera.", p.translation_mm, p.rpy_deg)?;
        }
        if let Some(t) = f.table {
            let description = match &t.description {
                Some(d) => Some(descriptions.get("table.description", d)?),
                None => None,
            };
            s.table = TableSpec {
                robot_from_table: pose("table.", t.translation_mm, t.rpy_deg)?,
                size_m: [
                    positive_mm("table.size_mm[0]", t.size_mm[0], 50.0, MAX_MM)?,
                    positive_mm("table.size_mm[1]", t.size_mm[1], 50.0, MAX_MM)?,
                ],
                thickness_m: positive_mm("table.thickness_mm", t.thickness_mm, 1.0, 500.0)?,
                description,
            };
        } else {
            s.table = default_table();
        }
        s.containers = match f.containers {
            None => default_containers(),
            Some(cs) => {
                if cs.len() > MAX_CONTAINERS {
                    return Err(invalid(
                        "containers",
                        format!("{} containers, at most {MAX_CONTAINERS}", cs.len()),
                    ));
                }
                let mut out = Vec::new();
                for (i, c) in cs.into_iter().enumerate() {
                    let fld = |s: &str| format!("containers[{i}].{s}");
                    out.push(ContainerSpec {
                        name: c.name,
                        robot_from_container: pose(&fld(""), c.translation_mm, c.rpy_deg)?,
                        inner_size_m: [
                            positive_mm(
                                &fld("inner_size_mm[0]"),
                                c.inner_size_mm[0],
                                20.0,
                                2000.0,
                            )?,
                            positive_mm(
                                &fld("inner_size_mm[1]"),
                                c.inner_size_mm[1],
                                20.0,
                                2000.0,
                            )?,
                        ],
                        height_m: positive_mm(&fld("height_mm"), c.height_mm, 5.0, 1000.0)?,
                        wall_m: positive_mm(&fld("wall_mm"), c.wall_mm, 1.0, 100.0)?,
                    });
                }
                out
            }
        };
        if f.objects.len() > MAX_OBJECTS {
            return Err(invalid(
                "objects",
                format!("{} objects, at most {MAX_OBJECTS}", f.objects.len()),
            ));
        }
        for (i, o) in f.objects.into_iter().enumerate() {
            let fld = |s: &str| format!("objects[{i}].{s}");
            let mut d = descriptions.get(&fld("description"), &o.description)?;
            if let Some(n) = o.name {
                check_name(&fld("name"), &n, MAX_NAME_LEN, false)
                    .map_err(|e| invalid(fld("name"), e.to_string()))?;
                d.name = n;
            }
            let mut hidden = Vec::new();
            for (k, &m) in o.hidden_marks.iter().enumerate() {
                let m = usize::try_from(m)
                    .ok()
                    .filter(|&m| m < d.marks.len())
                    .ok_or_else(|| {
                        invalid(
                            fld(&format!("hidden_marks[{k}]")),
                            format!("{m}: the description has {} marks", d.marks.len()),
                        )
                    })?;
                hidden.push(m);
            }
            s.objects.push(ObjectSpec {
                robot_from_object: pose(&fld(""), o.translation_mm, o.rpy_deg)?,
                description: d,
                hidden_marks: hidden,
            });
        }
        // Field names of the checks below are the SI names of SceneSpec (e.g.
        // `objects[1].robot_from_object`), which map one to one onto the file's.
        s.validate()?;
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<SceneSpec, WorldError> {
        SceneSpec::from_toml_str(text, Path::new("."))
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    #[test]
    fn the_shipped_paper_scene_file_is_the_paper_scene() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
        let s = SceneSpec::from_file(&dir.join("paper.toml")).unwrap();
        let p = SceneSpec::paper();
        assert_eq!(s.objects.len(), p.objects.len());
        for (a, b) in s.objects.iter().zip(&p.objects) {
            assert_eq!(a.description, b.description);
            assert_eq!(a.hidden_marks, b.hidden_marks);
            let (dt, dr) =
                perception::geometry::pose_error(&a.robot_from_object, &b.robot_from_object);
            assert!(dt < 1e-9 && dr < 1e-9);
        }
        assert_eq!(s.containers.len(), p.containers.len());
        for (a, b) in s.containers.iter().zip(&p.containers) {
            assert_eq!(a.name, b.name);
            let (dt, _) =
                perception::geometry::pose_error(&a.robot_from_container, &b.robot_from_container);
            assert!(dt < 1e-9 && a.inner_size_m == b.inner_size_m && a.height_m == b.height_m);
        }
        let e = SceneSpec::from_file(&dir.join("example-files.toml")).unwrap();
        assert_eq!(e.objects[0].name(), "my_juice");
        assert_eq!(e.objects[0].description.container, "bin_b");
        assert!(e.containers.len() == 1 && e.table.description.is_none());
    }

    #[test]
    fn minimal_file_gets_defaults() {
        let s = parse(
            r#"name = "x"
[[objects]]
description = "juice_250ml"
translation_mm = [500, 0, 0]
"#,
        )
        .unwrap();
        assert_eq!(s.containers.len(), 2);
        assert!(s.table.description.is_some());
        assert!((s.sensor_noise_m - 0.001).abs() < 1e-12);
        let s = parse("name = \"x\"\ncontainers = []\n").unwrap();
        assert!(s.containers.is_empty() && s.objects.is_empty());
    }

    #[test]
    fn errors_name_the_field() {
        let obj = |extra: &str| {
            format!(
                "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\ntranslation_mm = [500, 0, 0]\n{extra}"
            )
        };
        assert!(err(&obj("colour = 3\n")).contains("colour"));
        assert!(err(&obj("hidden_marks = [2]\n")).contains("objects[0].hidden_marks[0]"));
        assert!(err(&obj("hidden_marks = [-1]\n")).contains("objects[0].hidden_marks[0]"));
        assert!(err(&obj("rpy_deg = [nan, 0, 0]\n")).contains("objects[0].rpy_deg"));
        assert!(err(&obj("name = \"a b\"\n")).contains("objects[0].name"));
        let e = err(
            "name = \"x\"\n[[objects]]\ndescription = \"nope.toml\"\ntranslation_mm = [500, 0, 0]\n",
        );
        assert!(e.contains("objects[0].description"), "{e}");
        let e = err(
            "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\ntranslation_mm = [5000, 0, 0]\n",
        );
        assert!(e.contains("objects[0].translation_mm"), "{e}");
        let e = err("name = \"x\"\nsensor_noise_mm = inf\n");
        assert!(e.contains("sensor_noise_mm"), "{e}");
        let e = err(
            "name = \"x\"\n[table]\ntranslation_mm = [0,0,0]\nsize_mm = [600, -1]\nthickness_mm = 20\n",
        );
        assert!(e.contains("table.size_mm[1]"), "{e}");
        let e = err(
            "name = \"x\"\n[[containers]]\nname = \"b\"\ntranslation_mm = [0,400,0]\ninner_size_mm = [100,100]\nheight_mm = 0\nwall_mm = 5\n",
        );
        assert!(e.contains("containers[0].height_mm"), "{e}");
        let e = err("name = \"\"\n");
        assert!(e.contains("`name`"), "{e}");
        // Two objects at one place.
        let two = "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\ntranslation_mm = [500, 0, 0]\n[[objects]]\ndescription = \"bottle_500ml\"\ntranslation_mm = [510, 0, 0]\n";
        let e = err(two);
        assert!(
            e.contains("objects[1].robot_from_object") && e.contains("overlaps"),
            "{e}"
        );
        // Duplicate names.
        let e = err(
            "name = \"x\"\n[[objects]]\ndescription = \"juice_250ml\"\ntranslation_mm = [500, 0, 0]\n[[objects]]\ndescription = \"juice_250ml\"\ntranslation_mm = [600, 0, 0]\n",
        );
        assert!(e.contains("objects[1].name"), "{e}");
        assert!(err("name = 3").contains("name"));
        assert!(err("").contains("name"));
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
            "name=\"x\"\n[home]\ntranslation_mm=[1,2]\n",
        ] {
            assert!(parse(text).is_err(), "{text:?}");
        }
        let many = format!(
            "name = \"x\"\n{}",
            "[[objects]]\ndescription = \"juice_250ml\"\ntranslation_mm = [500, 0, 0]\n".repeat(65)
        );
        assert!(err(&many).contains("objects"));
    }
}
