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

use nalgebra::{Point2, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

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

    /// Load and validate a camera TOML file.
    pub fn load(path: &Path) -> Result<Self, CameraError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|error| CameraError::Io {
            path: p.clone(),
            error,
        })?;
        Self::from_toml_str(&text).map_err(|e| match e {
            CameraError::Toml { error, .. } => CameraError::Toml { path: p, error },
            other => other,
        })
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
