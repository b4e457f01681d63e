//! Object (and table) descriptions: the TOML a person writes once per object.
//!
//! ```toml
//! name = "juice_250ml"          # [A-Za-z0-9_.-], 1..=24 characters
//! kind = "object"               # or "table"
//! container = "bin_b"           # where the object is stored; [A-Za-z0-9_.-], 0..=16 chars
//!
//! [shape]                       # the object's box in the object frame, millimetres
//! x_min_mm = -35.0
//! x_max_mm = 35.0
//! # ... y_min_mm, y_max_mm, z_min_mm, z_max_mm
//!
//! [[marks]]                     # up to 16 marks
//! size_mm = 60.0                # side of the coloured square (outer edge), 5..=500 mm
//! surface = "plane"             # or "cylinder" (then radius_mm; the mark's y axis is the
//! # radius_mm = 33.0            #  cylinder axis)
//! translation_mm = [0.0, -24.0, 52.0]  # object_from_mark
//! rpy_deg = [90.0, 0.0, 0.0]           # R = Rz(yaw) Ry(pitch) Rx(roll)
//!
//! [[grasps]]                    # up to 8 grasp candidates object_from_hand
//! translation_mm = [0.0, 0.0, 60.0]
//! rpy_deg = [180.0, 0.0, 0.0]
//! ```

use crate::geometry::{Pose, pose_from_mm_rpy_deg};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Longest object name.
pub const MAX_NAME_LEN: usize = 24;
/// Longest container name.
pub const MAX_CONTAINER_LEN: usize = 16;
/// Most marks per object.
pub const MAX_MARKS: usize = 16;
/// Most grasp candidates per object.
pub const MAX_GRASPS: usize = 8;
/// Smallest and largest mark side, metres.
pub const MARK_SIZE_RANGE_M: (f64, f64) = (0.005, 0.5);
/// Smallest cylinder radius a mark may be wrapped on, metres.
pub const MIN_CYLINDER_RADIUS_M: f64 = 0.01;
/// Largest arc a wrapped mark may span (size / radius), radians.
pub const MAX_WRAP_RAD: f64 = 2.6;
/// Largest coordinate anywhere in a description, metres (the payload's fixed-point range).
pub const MAX_COORD_M: f64 = 3.2;

/// Object or table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Object,
    Table,
}

/// The surface a mark is printed on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Surface {
    /// Flat.
    Plane,
    /// Wrapped round a cylinder whose axis is parallel to the mark's y axis, the printed
    /// face outwards (convex).
    Cylinder { radius_m: f64 },
}

impl Surface {
    /// Curvature in units of the mark side: `size / radius`, 0 for a plane.
    pub fn curvature_per_side(&self, size_m: f64) -> f64 {
        match self {
            Surface::Plane => 0.0,
            Surface::Cylinder { radius_m } => size_m / radius_m,
        }
    }
}

/// Axis-aligned box in the object frame, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxShape {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// One mark on an object.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkSpec {
    pub size_m: f64,
    pub surface: Surface,
    pub object_from_mark: Pose,
}

/// A validated object description.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectDescription {
    pub name: String,
    pub kind: Kind,
    pub container: String,
    pub shape: BoxShape,
    pub marks: Vec<MarkSpec>,
    pub grasps: Vec<Pose>,
}

#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct FileShape {
    x_min_mm: f64,
    x_max_mm: f64,
    y_min_mm: f64,
    y_max_mm: f64,
    z_min_mm: f64,
    z_max_mm: f64,
}

#[derive(Debug, Deserialize, Serialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
enum FileSurface {
    Plane,
    Cylinder,
}

#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct FileMark {
    size_mm: f64,
    surface: FileSurface,
    #[serde(default)]
    radius_mm: Option<f64>,
    translation_mm: [f64; 3],
    rpy_deg: [f64; 3],
}

#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct FilePose {
    translation_mm: [f64; 3],
    rpy_deg: [f64; 3],
}

#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct FileDescription {
    name: String,
    kind: Kind,
    #[serde(default)]
    container: String,
    shape: FileShape,
    marks: Vec<FileMark>,
    #[serde(default)]
    grasps: Vec<FilePose>,
}

/// Why a description was refused.
#[derive(Debug, thiserror::Error)]
pub enum DescriptionError {
    #[error("object file {path}: cannot read: {error}")]
    Io { path: String, error: std::io::Error },
    #[error("object file {path}: {error}")]
    Toml {
        path: String,
        error: Box<toml::de::Error>,
    },
    #[error("object description: `{field}`: {why}")]
    Invalid { field: String, why: String },
}

fn invalid(field: impl Into<String>, why: impl Into<String>) -> DescriptionError {
    DescriptionError::Invalid {
        field: field.into(),
        why: why.into(),
    }
}

/// Names: 1..=max characters from [A-Za-z0-9_.-] (0 allowed where `allow_empty`).
pub fn check_name(
    field: &str,
    s: &str,
    max: usize,
    allow_empty: bool,
) -> Result<(), DescriptionError> {
    if s.is_empty() && !allow_empty {
        return Err(invalid(field, "must not be empty"));
    }
    if s.len() > max {
        return Err(invalid(field, format!("longer than {max} characters")));
    }
    if !s
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
    {
        return Err(invalid(field, "only A-Z a-z 0-9 _ . - are allowed"));
    }
    Ok(())
}

fn check_finite(field: &str, v: &[f64], limit: f64) -> Result<(), DescriptionError> {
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

impl ObjectDescription {
    /// Load and validate an object TOML file.
    pub fn load(path: &Path) -> Result<Self, DescriptionError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|error| DescriptionError::Io {
            path: p.clone(),
            error,
        })?;
        Self::from_toml_str(&text).map_err(|e| match e {
            DescriptionError::Toml { error, .. } => DescriptionError::Toml { path: p, error },
            other => other,
        })
    }

    /// Parse and validate object TOML text.
    pub fn from_toml_str(text: &str) -> Result<Self, DescriptionError> {
        let f: FileDescription = toml::from_str(text).map_err(|e| DescriptionError::Toml {
            path: "<text>".into(),
            error: Box::new(e),
        })?;
        check_name("name", &f.name, MAX_NAME_LEN, false)?;
        check_name("container", &f.container, MAX_CONTAINER_LEN, true)?;
        let s = &f.shape;
        let lim = MAX_COORD_M * 1e3;
        check_finite(
            "shape",
            &[
                s.x_min_mm, s.x_max_mm, s.y_min_mm, s.y_max_mm, s.z_min_mm, s.z_max_mm,
            ],
            lim,
        )?;
        for (axis, lo, hi) in [
            ("x", s.x_min_mm, s.x_max_mm),
            ("y", s.y_min_mm, s.y_max_mm),
            ("z", s.z_min_mm, s.z_max_mm),
        ] {
            if hi - lo < 1.0 {
                return Err(invalid(
                    format!("shape.{axis}_max_mm"),
                    format!("must exceed {axis}_min_mm by at least 1 mm"),
                ));
            }
        }
        let shape = BoxShape {
            min: [s.x_min_mm * 1e-3, s.y_min_mm * 1e-3, s.z_min_mm * 1e-3],
            max: [s.x_max_mm * 1e-3, s.y_max_mm * 1e-3, s.z_max_mm * 1e-3],
        };
        if f.marks.is_empty() || f.marks.len() > MAX_MARKS {
            return Err(invalid(
                "marks",
                format!("need 1..={MAX_MARKS} marks, got {}", f.marks.len()),
            ));
        }
        if f.grasps.len() > MAX_GRASPS {
            return Err(invalid(
                "grasps",
                format!(
                    "at most {MAX_GRASPS} grasp candidates, got {}",
                    f.grasps.len()
                ),
            ));
        }
        let mut marks = Vec::new();
        for (i, m) in f.marks.iter().enumerate() {
            let field = |x: &str| format!("marks[{i}].{x}");
            check_finite(&field("size_mm"), &[m.size_mm], 1e6)?;
            let size_m = m.size_mm * 1e-3;
            if size_m < MARK_SIZE_RANGE_M.0 || size_m > MARK_SIZE_RANGE_M.1 {
                return Err(invalid(field("size_mm"), "must be 5..=500 mm"));
            }
            check_finite(&field("translation_mm"), &m.translation_mm, lim)?;
            check_finite(&field("rpy_deg"), &m.rpy_deg, 720.0)?;
            let surface = match (m.surface, m.radius_mm) {
                (FileSurface::Plane, None) => Surface::Plane,
                (FileSurface::Plane, Some(_)) => {
                    return Err(invalid(
                        field("radius_mm"),
                        "only for surface = \"cylinder\"",
                    ));
                }
                (FileSurface::Cylinder, None) => {
                    return Err(invalid(
                        field("radius_mm"),
                        "required for surface = \"cylinder\"",
                    ));
                }
                (FileSurface::Cylinder, Some(r)) => {
                    check_finite(&field("radius_mm"), &[r], 1e6)?;
                    let radius_m = r * 1e-3;
                    if !(MIN_CYLINDER_RADIUS_M..=6.5).contains(&radius_m) {
                        return Err(invalid(field("radius_mm"), "must be 10..=6500 mm"));
                    }
                    if size_m / radius_m > MAX_WRAP_RAD {
                        return Err(invalid(
                            field("radius_mm"),
                            format!(
                                "a {} mm mark would wrap more than {:.0} deg round it",
                                m.size_mm,
                                MAX_WRAP_RAD.to_degrees()
                            ),
                        ));
                    }
                    Surface::Cylinder { radius_m }
                }
            };
            marks.push(MarkSpec {
                size_m,
                surface,
                object_from_mark: pose_from_mm_rpy_deg(m.translation_mm, m.rpy_deg),
            });
        }
        let mut grasps = Vec::new();
        for (i, g) in f.grasps.iter().enumerate() {
            check_finite(
                &format!("grasps[{i}].translation_mm"),
                &g.translation_mm,
                1000.0,
            )?;
            check_finite(&format!("grasps[{i}].rpy_deg"), &g.rpy_deg, 720.0)?;
            grasps.push(pose_from_mm_rpy_deg(g.translation_mm, g.rpy_deg));
        }
        Ok(ObjectDescription {
            name: f.name,
            kind: f.kind,
            container: f.container,
            shape,
            marks,
            grasps,
        })
    }
}
