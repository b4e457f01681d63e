//! The calibrated camera: OpenCV-compatible pinhole intrinsics with the
//! Brown-Conrady distortion (k1, k2, p1, p2, k3), loaded from a camera TOML.
//!
//! ```toml
//! width_px = 640
//! height_px = 480
//! fx_px = 900.0
//! fy_px = 900.0
//! cx_px = 319.5
//! cy_px = 239.5
//! [distortion]      # optional; all zero when absent
//! k1 = -0.05
//! k2 = 0.01
//! p1 = 0.0
//! p2 = 0.0
//! k3 = 0.0
//! ```
//!
//! Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), x to the
//! right, y down. The camera frame is x right, y down, z along the optical axis.
//!
//! The same camera may come as the `camera_info` YAML that ROS `camera_calibration` writes
//! ([`Camera::from_camera_info_yaml`]); [`Camera::load`] picks the format by the file's
//! extension (`.toml`, `.yaml`/`.yml`). ROS uses the OpenCV conventions too, so its `K` and
//! `D` map one to one.

use nalgebra::{Point2, Vector3};
use serde::{Deserialize, Serialize};
use std::io::Read;
use std::path::Path;

/// Largest camera file read (either format), bytes.
pub const MAX_CAMERA_FILE_BYTES: u64 = 1 << 20;

/// Lens distortion coefficients (OpenCV order).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    #[serde(default)]
    pub k1: f64,
    #[serde(default)]
    pub k2: f64,
    #[serde(default)]
    pub p1: f64,
    #[serde(default)]
    pub p2: f64,
    #[serde(default)]
    pub k3: f64,
}

/// A calibrated camera (the camera TOML, validated).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    #[serde(default)]
    pub distortion: Distortion,
}

/// Why a camera description was refused.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera file {path}: cannot read: {error}")]
    Io { path: String, error: std::io::Error },
    #[error("camera file {path}: {error}")]
    Toml {
        path: String,
        error: Box<toml::de::Error>,
    },
    #[error("camera file {path}: larger than {limit} bytes: not a camera file")]
    TooLarge { path: String, limit: u64 },
    #[error(
        "camera file {path}: unknown format: name it .toml (the project's camera TOML) or \
         .yaml/.yml (ROS camera_info)"
    )]
    Format { path: String },
    #[error("camera file {path}: {error}")]
    Yaml {
        path: String,
        error: Box<yaml_serde::Error>,
    },
    #[error("camera file {path}: `{field}`: {why}")]
    CameraInfo {
        path: String,
        field: String,
        why: String,
    },
    #[error("camera: field `{field}` = {value}: {why}")]
    Invalid {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
}

impl Camera {
    /// A distortion-free camera.
    pub fn pinhole(width_px: u32, height_px: u32, f_px: f64) -> Self {
        Camera {
            width_px,
            height_px,
            fx_px: f_px,
            fy_px: f_px,
            cx_px: (width_px as f64 - 1.0) / 2.0,
            cy_px: (height_px as f64 - 1.0) / 2.0,
            distortion: Distortion::default(),
        }
    }

    /// Load and validate a camera file: the camera TOML (`.toml`) or a ROS `camera_info`
    /// YAML (`.yaml`, `.yml`), at most [`MAX_CAMERA_FILE_BYTES`].
    pub fn load(path: &Path) -> Result<Self, CameraError> {
        let p = path.display().to_string();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let yaml = match ext.as_deref() {
            Some("toml") => false,
            Some("yaml" | "yml") => true,
            _ => return Err(CameraError::Format { path: p }),
        };
        let text = read_bounded(path)?;
        let with_path = |e| match e {
            CameraError::Toml { error, .. } => CameraError::Toml {
                path: p.clone(),
                error,
            },
            CameraError::Yaml { error, .. } => CameraError::Yaml {
                path: p.clone(),
                error,
            },
            CameraError::CameraInfo { field, why, .. } => CameraError::CameraInfo {
                path: p.clone(),
                field,
                why,
            },
            other => other,
        };
        if yaml {
            Self::from_camera_info_yaml(&text).map_err(with_path)
        } else {
            Self::from_toml_str(&text).map_err(with_path)
        }
    }

    /// Parse and validate camera TOML text.
    pub fn from_toml_str(text: &str) -> Result<Self, CameraError> {
        let cam: Camera = toml::from_str(text).map_err(|e| CameraError::Toml {
            path: "<text>".into(),
            error: Box::new(e),
        })?;
        cam.validate()?;
        Ok(cam)
    }

    /// Check every field for sense.
    pub fn validate(&self) -> Result<(), CameraError> {
        let inv = |field, value: f64, why| Err(CameraError::Invalid { field, value, why });
        if !(16..=16384).contains(&self.width_px) {
            return inv("width_px", self.width_px as f64, "must be 16..=16384");
        }
        if !(16..=16384).contains(&self.height_px) {
            return inv("height_px", self.height_px as f64, "must be 16..=16384");
        }
        for (field, v) in [("fx_px", self.fx_px), ("fy_px", self.fy_px)] {
            if !v.is_finite() || !(1.0..=1e6).contains(&v) {
                return inv(field, v, "focal length must be finite, 1..=1e6 px");
            }
        }
        let (w, h) = (self.width_px as f64, self.height_px as f64);
        if !self.cx_px.is_finite() || self.cx_px < 0.0 || self.cx_px > w {
            return inv(
                "cx_px",
                self.cx_px,
                "principal point must lie inside the image",
            );
        }
        if !self.cy_px.is_finite() || self.cy_px < 0.0 || self.cy_px > h {
            return inv(
                "cy_px",
                self.cy_px,
                "principal point must lie inside the image",
            );
        }
        let d = self.distortion;
        for (field, v) in [
            ("distortion.k1", d.k1),
            ("distortion.k2", d.k2),
            ("distortion.p1", d.p1),
            ("distortion.p2", d.p2),
            ("distortion.k3", d.k3),
        ] {
            if !v.is_finite() || v.abs() > 10.0 {
                return inv(field, v, "must be finite with |value| <= 10");
            }
        }
        Ok(())
    }

    /// Apply distortion to normalised (undistorted) image coordinates.
    #[inline]
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let d = &self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
        let xd = x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
        (xd, yd)
    }

    /// Project a point in the camera frame to pixels; `None` behind the camera.
    #[inline]
    pub fn project(&self, p: &Vector3<f64>) -> Option<Point2<f64>> {
        if p.z <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.distort(p.x / p.z, p.y / p.z);
        Some(Point2::new(
            self.fx_px * xd + self.cx_px,
            self.fy_px * yd + self.cy_px,
        ))
    }

    /// Normalised undistorted coordinates of a pixel (iterative inverse of `distort`).
    pub fn undistort_px(&self, u: f64, v: f64) -> (f64, f64) {
        let xd = (u - self.cx_px) / self.fx_px;
        let yd = (v - self.cy_px) / self.fy_px;
        let d = &self.distortion;
        if d.k1 == 0.0 && d.k2 == 0.0 && d.p1 == 0.0 && d.p2 == 0.0 && d.k3 == 0.0 {
            return (xd, yd);
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
            let dx = 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
            let dy = d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
            let nx = (xd - dx) / radial;
            let ny = (yd - dy) / radial;
            let step = (nx - x).abs() + (ny - y).abs();
            x = nx;
            y = ny;
            if step < 1e-12 {
                break;
            }
        }
        (x, y)
    }

    /// Ray direction (z = 1) through a pixel.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        let (x, y) = self.undistort_px(u, v);
        Vector3::new(x, y, 1.0)
    }

    /// Is a pixel position inside the image (with a border)?
    pub fn in_image(&self, p: &Point2<f64>, border: f64) -> bool {
        p.x >= border
            && p.y >= border
            && p.x <= self.width_px as f64 - 1.0 - border
            && p.y <= self.height_px as f64 - 1.0 - border
    }
}

/// Reads a file of at most [`MAX_CAMERA_FILE_BYTES`] (through a bounded reader: a huge or
/// endless file is refused without reading it all).
fn read_bounded(path: &Path) -> Result<String, CameraError> {
    let p = path.display().to_string();
    let io = |error| CameraError::Io {
        path: p.clone(),
        error,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut text = String::new();
    file.take(MAX_CAMERA_FILE_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(io)?;
    if text.len() as u64 > MAX_CAMERA_FILE_BYTES {
        return Err(CameraError::TooLarge {
            path: p,
            limit: MAX_CAMERA_FILE_BYTES,
        });
    }
    Ok(text)
}

/// A matrix of ROS `camera_info` YAML: `{rows, cols, data}` with `data` row-major.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct YamlMatrix {
    rows: u32,
    cols: u32,
    data: Vec<f64>,
}

/// The file ROS `camera_calibration` (`camera_calibration_parsers`) writes.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraInfoYaml {
    image_width: u32,
    image_height: u32,
    #[serde(default)]
    #[allow(dead_code)] // read so that the field is allowed; the cell names cameras itself
    camera_name: Option<String>,
    camera_matrix: YamlMatrix,
    /// Absent in old files: ROS then reads the coefficients as `plumb_bob`.
    #[serde(default)]
    distortion_model: Option<String>,
    distortion_coefficients: YamlMatrix,
    #[serde(default)]
    rectification_matrix: Option<YamlMatrix>,
    #[serde(default)]
    projection_matrix: Option<YamlMatrix>,
}

/// Largest magnitude of a rectification or projection entry taken for sense.
const MAX_MATRIX_ENTRY: f64 = 1e7;

impl Camera {
    /// Parse and validate ROS `camera_info` YAML (what `camera_calibration` writes).
    ///
    /// `camera_matrix` (K) and `distortion_coefficients` (D) give the camera; the model has
    /// no skew and OpenCV's k1, k2, p1, p2, k3, so `plumb_bob` (0, 4 or 5 coefficients) is
    /// taken as it is and `rational_polynomial` (8) only when k4 = k5 = k6 = 0; any other
    /// model, a skew or a K whose last row is not (0, 0, 1) is refused naming the field.
    /// `rectification_matrix` and `projection_matrix` describe the rectified image, which
    /// the cell does not use (it measures in the raw image with K and D): they are checked
    /// for shape and finite values only.
    pub fn from_camera_info_yaml(text: &str) -> Result<Self, CameraError> {
        let info: CameraInfoYaml =
            yaml_serde::from_str(text).map_err(|error| CameraError::Yaml {
                path: "<text>".into(),
                error: Box::new(error),
            })?;
        let refuse = |field: &str, why: String| CameraError::CameraInfo {
            path: "<text>".into(),
            field: field.to_owned(),
            why,
        };
        for (field, v) in [
            ("image_width", info.image_width),
            ("image_height", info.image_height),
        ] {
            if !(16..=16384).contains(&v) {
                return Err(refuse(field, format!("{v} px: must be 16..=16384")));
            }
        }
        let k =
            matrix(&info.camera_matrix, "camera_matrix", 3, 3).map_err(|(f, w)| refuse(&f, w))?;
        for (i, want) in [(1, 0.0), (3, 0.0), (6, 0.0), (7, 0.0), (8, 1.0)] {
            if (k[i] - want).abs() > 1e-9 {
                let why = if i == 1 {
                    format!("skew {}: the camera model has none (must be 0)", k[i])
                } else {
                    format!("{}: must be {want} in a pinhole camera matrix", k[i])
                };
                return Err(refuse(&format!("camera_matrix.data[{i}]"), why));
            }
        }
        let model = info.distortion_model.as_deref().unwrap_or("plumb_bob");
        let d = &info.distortion_coefficients;
        let n = d.data.len();
        let allowed: &[usize] = match model {
            "plumb_bob" => &[0, 4, 5],
            "rational_polynomial" => &[8],
            other => {
                return Err(refuse(
                    "distortion_model",
                    format!(
                        "{other:?} cannot be represented: the camera model is OpenCV's \
                         k1, k2, p1, p2, k3 (plumb_bob; rational_polynomial with k4 = k5 = k6 = 0)"
                    ),
                ));
            }
        };
        if !allowed.contains(&n) {
            return Err(refuse(
                "distortion_coefficients.data",
                format!("{n} coefficients: {model} takes {allowed:?}"),
            ));
        }
        let d = matrix(d, "distortion_coefficients", if n == 0 { 0 } else { 1 }, n)
            .or_else(|e| {
                // An empty D may be written as 1 x 0 as well as 0 x 0.
                if n == 0 && d.rows == 1 && d.cols == 0 {
                    Ok(Vec::new())
                } else {
                    Err(e)
                }
            })
            .map_err(|(f, w)| refuse(&f, w))?;
        for (i, name) in [(5, "k4"), (6, "k5"), (7, "k6")] {
            if let Some(&v) = d.get(i)
                && v != 0.0
            {
                return Err(refuse(
                    &format!("distortion_coefficients.data[{i}]"),
                    format!("{name} = {v}: the camera model has no {name} (must be 0)"),
                ));
            }
        }
        if let Some(r) = &info.rectification_matrix {
            matrix(r, "rectification_matrix", 3, 3).map_err(|(f, w)| refuse(&f, w))?;
        }
        if let Some(p) = &info.projection_matrix {
            matrix(p, "projection_matrix", 3, 4).map_err(|(f, w)| refuse(&f, w))?;
        }
        let at = |i: usize| d.get(i).copied().unwrap_or(0.0);
        let cam = Camera {
            width_px: info.image_width,
            height_px: info.image_height,
            fx_px: k[0],
            fy_px: k[4],
            cx_px: k[2],
            cy_px: k[5],
            distortion: Distortion {
                k1: at(0),
                k2: at(1),
                p1: at(2),
                p2: at(3),
                k3: at(4),
            },
        };
        cam.validate().map_err(|e| match e {
            CameraError::Invalid { field, value, why } => {
                refuse(yaml_field(field), format!("{value}: {why}"))
            }
            other => other,
        })?;
        Ok(cam)
    }
}

/// The `camera_info` name of a [`Camera`] field, for errors.
fn yaml_field(field: &str) -> &str {
    match field {
        "width_px" => "image_width",
        "height_px" => "image_height",
        "fx_px" => "camera_matrix.data[0]",
        "cx_px" => "camera_matrix.data[2]",
        "fy_px" => "camera_matrix.data[4]",
        "cy_px" => "camera_matrix.data[5]",
        "distortion.k1" => "distortion_coefficients.data[0]",
        "distortion.k2" => "distortion_coefficients.data[1]",
        "distortion.p1" => "distortion_coefficients.data[2]",
        "distortion.p2" => "distortion_coefficients.data[3]",
        "distortion.k3" => "distortion_coefficients.data[4]",
        other => other,
    }
}

/// The data of a `rows` x `cols` YAML matrix, every entry finite and of sensible size;
/// errors are (field, why).
fn matrix(
    m: &YamlMatrix,
    field: &str,
    rows: u32,
    cols: usize,
) -> Result<Vec<f64>, (String, String)> {
    if m.rows != rows || m.cols as usize != cols || m.data.len() != rows as usize * cols {
        return Err((
            field.to_owned(),
            format!(
                "{} x {} with {} values; expected {rows} x {cols} with {}",
                m.rows,
                m.cols,
                m.data.len(),
                rows as usize * cols
            ),
        ));
    }
    if let Some((i, v)) = m
        .data
        .iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite() || v.abs() > MAX_MATRIX_ENTRY)
    {
        return Err((
            format!("{field}.data[{i}]"),
            format!("{v}: must be finite with |value| <= {MAX_MATRIX_ENTRY}"),
        ));
    }
    Ok(m.data.clone())
}
