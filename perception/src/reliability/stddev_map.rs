//! StdDev maps (paper §3): the standard deviation of a mark pose measurement as a function of
//! the viewing distance `d` and a viewing angle `θ`, measured beforehand on a grid and
//! interpolated linearly in between.
//!
//! Four maps, as the paper has them:
//! - `position`: σ_d, the position σ (per axis, isotropic), indexed by the tilt;
//! - `rx`, `ry`: the rotation σ about the *facing frame*'s x and y axes, indexed by the tilt;
//! - `rz`: the rotation σ about the facing frame's z axis (in-plane), indexed by `|rz|`.
//!
//! The tilt is the angle between the mark's normal and the line of sight,
//! `acos(cos rx · cos ry)`. The paper indexes σ_rx by |rx| and σ_ry by |ry|; measured on the
//! virtual camera that is wrong where it matters: a mark tilted 35° about x is as well
//! constrained about y (σ_ry ≈ 0.06°) as about x, not like a face-on mark (σ_ry ≈ 0.3° at
//! 250 mm). Face-on is weak about *both* in-plane axes, and any tilt, whatever its
//! direction, cures both. Indexed by |ry| alone, a mark seen at rx = 35°, ry = 0 got five
//! times its real σ_ry, which through the lever arm to the object origin made its object
//! position σ several times too large, and the weights of the per-component fusion
//! uninformative (format version 1 had that indexing; version 2 has the tilt).
//!
//! The facing frame is the camera frame turned to look along the line of sight to the mark
//! and flipped by π about x, so that a mark seen face-on and upright has the identity
//! orientation in it: x right, y up, z from the mark towards the camera. `rx, ry, rz` are the
//! roll-pitch-yaw angles of `facing_from_mark` (`R = Rz(rz) Ry(ry) Rx(rx)`); for a mark in
//! the image centre the facing frame differs from the camera frame only by the flip. Rotation
//! errors are rotation vectors of `R_measured · R_trueᵀ` expressed in the facing frame (a
//! left perturbation); see [`super::propagation`].
//!
//! Outside the grid a look-up clamps to the edge and sets a flag; the caller decides whether
//! a clamped σ is acceptable. The file format (TOML, units in the field names) is described
//! in docs/reliability.md; the file is untrusted
//! input and validated field by field.

use super::propagation::Cov6;
use crate::geometry::Pose;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `format` field value of a maps file.
pub const FORMAT: &str = "markcell-stddev-maps";
/// The file format version this code reads and writes.
pub const VERSION: u32 = 2;
/// Most grid points along one axis of a map.
pub const MAX_GRID_POINTS: usize = 64;
/// Largest maps file accepted, bytes.
pub const MAX_FILE_BYTES: usize = 256 * 1024;
/// Longest free-text `description`, bytes.
pub const MAX_DESCRIPTION_BYTES: usize = 1024;
/// Largest position σ accepted in a file, millimetres.
pub const MAX_SIGMA_MM: f64 = 1000.0;
/// Largest rotation σ accepted in a file, degrees.
pub const MAX_SIGMA_DEG: f64 = 180.0;
/// Largest grid distance accepted, millimetres.
pub const MAX_DISTANCE_MM: f64 = 10_000.0;

/// The maps shipped with the project (`perception/data/stddev/default.toml`), calibrated
/// against the virtual hand camera by `cell calibrate stddev`.
pub const DEFAULT_MAPS_TOML: &str = include_str!("../../data/stddev/default.toml");

/// Why a maps file was refused.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// The file could not be read.
    #[error("StdDev maps file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The file is larger than [`MAX_FILE_BYTES`].
    #[error("StdDev maps file is {bytes} bytes, more than the {max} accepted")]
    TooLarge {
        /// Its size.
        bytes: usize,
        /// The limit.
        max: usize,
    },
    /// Not valid TOML for the format (unknown or missing field, wrong type).
    #[error("StdDev maps file does not parse: {0}")]
    Parse(String),
    /// A field has a value that makes no sense.
    #[error("StdDev maps field `{field}`: {reason}")]
    Field {
        /// Dotted path of the field, e.g. `rx.sigma_deg[2][3]`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
}

fn field_err(field: impl Into<String>, reason: impl Into<String>) -> MapError {
    MapError::Field {
        field: field.into(),
        reason: reason.into(),
    }
}

/// One map in a file: position σ in millimetres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PositionMapFile {
    /// Grid distances, mm, strictly increasing.
    pub distances_mm: Vec<f64>,
    /// Grid angles (the tilt), degrees, strictly increasing, within 0–180.
    pub angles_deg: Vec<f64>,
    /// σ per axis, mm: one row per distance, one column per angle.
    pub sigma_mm: Vec<Vec<f64>>,
    /// Views that were averaged into each cell (0: not measurable there, the value was
    /// filled in conservatively). Optional, for the reader of the file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<Vec<Vec<u32>>>,
}

/// One map in a file: rotation σ in degrees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AngleMapFile {
    /// Grid distances, mm, strictly increasing.
    pub distances_mm: Vec<f64>,
    /// Grid angles (the tilt for rx and ry, |rz| for rz), degrees, strictly increasing,
    /// within 0–180.
    pub angles_deg: Vec<f64>,
    /// σ about the map's axis, degrees: one row per distance, one column per angle.
    pub sigma_deg: Vec<Vec<f64>>,
    /// As [`PositionMapFile::samples`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<Vec<Vec<u32>>>,
}

/// A maps file as written on disk (see docs/reliability.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StdDevMapsFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// Free text: where the maps come from.
    #[serde(default)]
    pub description: String,
    /// Side of the reference mark the maps were measured with, mm. Other mark sizes are
    /// handled by scaling (see [`StdDevMaps::sigmas`]).
    pub reference_mark_size_mm: f64,
    /// Frames averaged per measurement when the maps were measured.
    pub frames_averaged: u32,
    /// σ_d.
    pub position: PositionMapFile,
    /// σ_rx.
    pub rx: AngleMapFile,
    /// σ_ry.
    pub ry: AngleMapFile,
    /// σ_rz.
    pub rz: AngleMapFile,
}

/// One StdDev map in SI units: σ on a (distance, |angle|) grid, bilinear in between.
#[derive(Debug, Clone, PartialEq)]
pub struct StdDevMap {
    distances_m: Vec<f64>,
    angles_rad: Vec<f64>,
    /// Row-major: `sigma[i * angles.len() + j]` at `distances[i]`, `angles[j]`.
    sigma: Vec<f64>,
    samples: Option<Vec<u32>>,
}

/// A σ looked up in a map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lookup {
    /// The interpolated σ (m or rad).
    pub sigma: f64,
    /// True when the query lay outside the grid and was clamped to its edge.
    pub clamped: bool,
}

impl StdDevMap {
    /// A map from its grid (SI: metres, radians) and its σ values, row-major
    /// (`sigma[i * angles.len() + j]`). Validates everything.
    pub fn new(
        distances_m: Vec<f64>,
        angles_rad: Vec<f64>,
        sigma: Vec<f64>,
    ) -> Result<Self, MapError> {
        check_axis(
            "distances_m",
            &distances_m,
            0.0,
            MAX_DISTANCE_MM * 1e-3,
            false,
        )?;
        check_axis("angles_rad", &angles_rad, 0.0, std::f64::consts::PI, true)?;
        if sigma.len() != distances_m.len() * angles_rad.len() {
            return Err(field_err(
                "sigma",
                format!(
                    "{} values for a {}x{} grid",
                    sigma.len(),
                    distances_m.len(),
                    angles_rad.len()
                ),
            ));
        }
        for (k, s) in sigma.iter().enumerate() {
            if !(s.is_finite() && *s > 0.0) {
                return Err(field_err(
                    format!("sigma[{}][{}]", k / angles_rad.len(), k % angles_rad.len()),
                    format!("{s} is not a finite σ > 0"),
                ));
            }
        }
        Ok(StdDevMap {
            distances_m,
            angles_rad,
            sigma,
            samples: None,
        })
    }

    /// Grid distances, metres.
    pub fn distances_m(&self) -> &[f64] {
        &self.distances_m
    }

    /// Grid angles, radians.
    pub fn angles_rad(&self) -> &[f64] {
        &self.angles_rad
    }

    /// σ at grid point (`i` distance, `j` angle), SI; `None` outside the grid.
    pub fn at(&self, i: usize, j: usize) -> Option<f64> {
        if i < self.distances_m.len() && j < self.angles_rad.len() {
            self.sigma.get(i * self.angles_rad.len() + j).copied()
        } else {
            None
        }
    }

    /// Views measured at grid point (`i`, `j`), when the file says.
    pub fn samples_at(&self, i: usize, j: usize) -> Option<u32> {
        let s = self.samples.as_ref()?;
        if i < self.distances_m.len() && j < self.angles_rad.len() {
            s.get(i * self.angles_rad.len() + j).copied()
        } else {
            None
        }
    }

    /// Attach per-cell sample counts (row-major, same shape as σ).
    pub fn with_samples(mut self, samples: Vec<u32>) -> Result<Self, MapError> {
        if samples.len() != self.sigma.len() {
            return Err(field_err(
                "samples",
                format!("{} counts for {} cells", samples.len(), self.sigma.len()),
            ));
        }
        self.samples = Some(samples);
        Ok(self)
    }

    /// Bilinear σ at distance `d_m` and angle `angle_rad` (its absolute value is used).
    /// Outside the grid the query is clamped to the edge and `clamped` is set; a non-finite
    /// query is clamped to the grid's far corner (the largest distance and angle).
    pub fn lookup(&self, d_m: f64, angle_rad: f64) -> Lookup {
        let (i, fd, cd) = bracket(&self.distances_m, d_m);
        let (j, fa, ca) = bracket(&self.angles_rad, angle_rad.abs());
        let n = self.angles_rad.len();
        let s = |a: usize, b: usize| self.sigma[a * n + b];
        let i1 = (i + 1).min(self.distances_m.len() - 1);
        let j1 = (j + 1).min(n - 1);
        let top = s(i, j) * (1.0 - fa) + s(i, j1) * fa;
        let bottom = s(i1, j) * (1.0 - fa) + s(i1, j1) * fa;
        Lookup {
            sigma: top * (1.0 - fd) + bottom * fd,
            clamped: cd || ca,
        }
    }
}

/// Index of the cell holding `x`, the fraction within it, and whether `x` was clamped.
fn bracket(axis: &[f64], x: f64) -> (usize, f64, bool) {
    let last = axis.len() - 1;
    if !x.is_finite() {
        return (last, 0.0, true);
    }
    if x < axis[0] {
        return (0, 0.0, true);
    }
    if x > axis[last] {
        return (last, 0.0, true);
    }
    if last == 0 {
        return (0, 0.0, false);
    }
    let mut i = 0;
    while i + 1 < last && x > axis[i + 1] {
        i += 1;
    }
    let f = ((x - axis[i]) / (axis[i + 1] - axis[i])).clamp(0.0, 1.0);
    (i, f, false)
}

fn check_axis(
    field: &str,
    v: &[f64],
    min: f64,
    max: f64,
    min_inclusive: bool,
) -> Result<(), MapError> {
    if v.len() < 2 || v.len() > MAX_GRID_POINTS {
        return Err(field_err(
            field,
            format!("{} grid points; 2 to {MAX_GRID_POINTS} accepted", v.len()),
        ));
    }
    for (k, x) in v.iter().enumerate() {
        let low_ok = if min_inclusive { *x >= min } else { *x > min };
        if !(x.is_finite() && low_ok && *x <= max) {
            return Err(field_err(
                format!("{field}[{k}]"),
                format!("{x} is outside {min}..{max}"),
            ));
        }
        if k > 0 && *x <= v[k - 1] {
            return Err(field_err(
                format!("{field}[{k}]"),
                format!("{x} does not increase on {}", v[k - 1]),
            ));
        }
    }
    Ok(())
}

/// The four maps, SI inside, plus how they were measured.
#[derive(Debug, Clone, PartialEq)]
pub struct StdDevMaps {
    /// σ_d (m), indexed by the tilt.
    pub position: StdDevMap,
    /// σ_rx (rad), indexed by the tilt.
    pub rx: StdDevMap,
    /// σ_ry (rad), indexed by the tilt.
    pub ry: StdDevMap,
    /// σ_rz (rad), indexed by `|rz|`.
    pub rz: StdDevMap,
    /// Side of the reference mark, metres.
    pub reference_mark_size_m: f64,
    /// Frames averaged per measurement when measured.
    pub frames_averaged: u32,
    /// Free text about their origin.
    pub description: String,
}

/// Which of the four maps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapKind {
    /// σ_d.
    Position,
    /// σ_rx.
    Rx,
    /// σ_ry.
    Ry,
    /// σ_rz.
    Rz,
}

impl MapKind {
    /// All four, in file order.
    pub const ALL: [MapKind; 4] = [MapKind::Position, MapKind::Rx, MapKind::Ry, MapKind::Rz];

    /// The file's table name.
    pub fn name(self) -> &'static str {
        match self {
            MapKind::Position => "position",
            MapKind::Rx => "rx",
            MapKind::Ry => "ry",
            MapKind::Rz => "rz",
        }
    }
}

/// Where a mark is seen from: the quantities the maps are indexed by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewGeometry {
    /// Distance camera–mark centre, metres.
    pub distance_m: f64,
    /// Roll-pitch-yaw of `facing_from_mark`, radians.
    pub rx_rad: f64,
    /// See `rx_rad`.
    pub ry_rad: f64,
    /// See `rx_rad`.
    pub rz_rad: f64,
    /// The tilt: angle between the mark's normal and the line of sight to the camera,
    /// `acos(cos rx · cos ry)`, radians in [0, π].
    pub tilt_rad: f64,
    /// `facing_from_camera`: turns camera-frame vectors into the facing frame.
    pub facing_from_camera: Rotation3<f64>,
}

/// The facing frame of a mark seen at `camera_from_mark` (see the module docs) and the
/// viewing angles in it.
pub fn view_geometry(camera_from_mark: &Pose) -> ViewGeometry {
    let t = camera_from_mark.translation.vector;
    let d = t.norm();
    // Turn the optical axis onto the line of sight (smallest rotation), then flip about x.
    let sight_from_camera = if d > 1e-9 {
        Rotation3::rotation_between(&(t / d), &Vector3::z()).unwrap_or_else(Rotation3::identity)
    } else {
        Rotation3::identity()
    };
    let flip = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let facing_from_camera = flip * sight_from_camera;
    let facing_from_mark = facing_from_camera * camera_from_mark.rotation.to_rotation_matrix();
    let (rx, ry, rz) = facing_from_mark.euler_angles();
    // The mark's normal in the facing frame is (…, …, cos rx · cos ry).
    let normal = facing_from_mark * Vector3::z();
    ViewGeometry {
        distance_m: d,
        rx_rad: rx,
        ry_rad: ry,
        rz_rad: rz,
        tilt_rad: normal.z.clamp(-1.0, 1.0).acos(),
        facing_from_camera,
    }
}

/// The σ of one measurement, looked up in the maps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sigmas {
    /// Position σ per axis, metres.
    pub position_m: f64,
    /// Rotation σ about the facing frame's x, y, z, radians.
    pub rotation_rad: [f64; 3],
    /// Which maps clamped the query (position, rx, ry, rz).
    pub clamped: [bool; 4],
}

impl Sigmas {
    /// True when any map clamped.
    pub fn any_clamped(&self) -> bool {
        self.clamped.iter().any(|c| *c)
    }
}

/// A mark measurement's covariance in the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkCovariance {
    /// 6x6 in (x, y, z, rx, ry, rz) of the camera frame (left perturbation), m² and rad².
    pub camera_covariance: Cov6,
    /// The σ it was built from.
    pub sigmas: Sigmas,
    /// The viewing geometry.
    pub view: ViewGeometry,
}

impl StdDevMaps {
    /// The maps shipped with the project.
    pub fn shipped() -> Result<Self, MapError> {
        Self::from_toml_str(DEFAULT_MAPS_TOML)
    }

    /// Load and validate a maps file.
    pub fn load(path: &Path) -> Result<Self, MapError> {
        let meta = std::fs::metadata(path).map_err(|source| MapError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        if meta.len() > MAX_FILE_BYTES as u64 {
            return Err(MapError::TooLarge {
                bytes: usize::try_from(meta.len()).unwrap_or(usize::MAX),
                max: MAX_FILE_BYTES,
            });
        }
        let text = std::fs::read_to_string(path).map_err(|source| MapError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// Parse and validate a maps file's text.
    pub fn from_toml_str(text: &str) -> Result<Self, MapError> {
        if text.len() > MAX_FILE_BYTES {
            return Err(MapError::TooLarge {
                bytes: text.len(),
                max: MAX_FILE_BYTES,
            });
        }
        let file: StdDevMapsFile =
            toml::from_str(text).map_err(|e| MapError::Parse(e.to_string()))?;
        Self::from_file(&file)
    }

    /// Validate a parsed file and convert it to SI.
    pub fn from_file(f: &StdDevMapsFile) -> Result<Self, MapError> {
        if f.format != FORMAT {
            return Err(field_err(
                "format",
                format!("{:?} is not {FORMAT:?}", f.format),
            ));
        }
        if f.version != VERSION {
            return Err(field_err(
                "version",
                format!("{} is not the supported version {VERSION}", f.version),
            ));
        }
        if f.description.len() > MAX_DESCRIPTION_BYTES {
            return Err(field_err(
                "description",
                format!("longer than {MAX_DESCRIPTION_BYTES} bytes"),
            ));
        }
        if !(f.reference_mark_size_mm.is_finite()
            && f.reference_mark_size_mm >= 1.0
            && f.reference_mark_size_mm <= 1000.0)
        {
            return Err(field_err(
                "reference_mark_size_mm",
                format!("{} is outside 1..1000", f.reference_mark_size_mm),
            ));
        }
        if f.frames_averaged == 0 || f.frames_averaged > 1000 {
            return Err(field_err(
                "frames_averaged",
                format!("{} is outside 1..1000", f.frames_averaged),
            ));
        }
        let p = &f.position;
        let position = map_from_file(
            "position",
            "sigma_mm",
            &p.distances_mm,
            &p.angles_deg,
            &p.sigma_mm,
            p.samples.as_ref(),
            1e-3,
            MAX_SIGMA_MM,
        )?;
        let angle = |name: &str, m: &AngleMapFile| {
            map_from_file(
                name,
                "sigma_deg",
                &m.distances_mm,
                &m.angles_deg,
                &m.sigma_deg,
                m.samples.as_ref(),
                std::f64::consts::PI / 180.0,
                MAX_SIGMA_DEG,
            )
        };
        Ok(StdDevMaps {
            position,
            rx: angle("rx", &f.rx)?,
            ry: angle("ry", &f.ry)?,
            rz: angle("rz", &f.rz)?,
            reference_mark_size_m: f.reference_mark_size_mm * 1e-3,
            frames_averaged: f.frames_averaged,
            description: f.description.clone(),
        })
    }

    /// The file form (mm, degrees).
    pub fn to_file(&self) -> StdDevMapsFile {
        let grid = |m: &StdDevMap, scale: f64| -> Vec<Vec<f64>> {
            m.sigma
                .chunks(m.angles_rad.len())
                .map(|row| row.iter().map(|s| round6(s * scale)).collect())
                .collect()
        };
        let samples = |m: &StdDevMap| -> Option<Vec<Vec<u32>>> {
            m.samples
                .as_ref()
                .map(|s| s.chunks(m.angles_rad.len()).map(|r| r.to_vec()).collect())
        };
        let dist = |m: &StdDevMap| m.distances_m.iter().map(|d| round6(d * 1e3)).collect();
        let ang = |m: &StdDevMap| {
            m.angles_rad
                .iter()
                .map(|a| round6(a.to_degrees()))
                .collect()
        };
        let amap = |m: &StdDevMap| AngleMapFile {
            distances_mm: dist(m),
            angles_deg: ang(m),
            sigma_deg: grid(m, 180.0 / std::f64::consts::PI),
            samples: samples(m),
        };
        StdDevMapsFile {
            format: FORMAT.to_string(),
            version: VERSION,
            description: self.description.clone(),
            reference_mark_size_mm: round6(self.reference_mark_size_m * 1e3),
            frames_averaged: self.frames_averaged,
            position: PositionMapFile {
                distances_mm: dist(&self.position),
                angles_deg: ang(&self.position),
                sigma_mm: grid(&self.position, 1e3),
                samples: samples(&self.position),
            },
            rx: amap(&self.rx),
            ry: amap(&self.ry),
            rz: amap(&self.rz),
        }
    }

    /// The file text.
    pub fn to_toml_string(&self) -> Result<String, MapError> {
        toml::to_string(&self.to_file()).map_err(|e| MapError::Parse(e.to_string()))
    }

    /// One of the maps.
    pub fn map(&self, kind: MapKind) -> &StdDevMap {
        match kind {
            MapKind::Position => &self.position,
            MapKind::Rx => &self.rx,
            MapKind::Ry => &self.ry,
            MapKind::Rz => &self.rz,
        }
    }

    /// σ of one measurement of a mark of side `mark_size_m` seen with `view`.
    ///
    /// A mark of another size than the reference is handled by similarity: a mark `k` times
    /// larger at `k` times the distance gives the same image, so the maps are indexed at
    /// `d · s_ref / s` and the position σ is scaled by `s / s_ref` (angles unchanged). This
    /// ignores that a different size may carry a different QR version.
    pub fn sigmas(&self, view: &ViewGeometry, mark_size_m: f64) -> Sigmas {
        let scale = if mark_size_m.is_finite() && mark_size_m > 0.0 {
            mark_size_m / self.reference_mark_size_m
        } else {
            1.0
        };
        let d = view.distance_m / scale;
        // Position and both out-of-plane rotations by the tilt, whatever its direction: a
        // mark tilted about x is as well constrained about y as about x (the face-on
        // weakness goes away with any tilt), which indexing σ_ry by |ry| alone misses.
        let p = self.position.lookup(d, view.tilt_rad);
        let x = self.rx.lookup(d, view.tilt_rad);
        let y = self.ry.lookup(d, view.tilt_rad);
        let z = self.rz.lookup(d, view.rz_rad);
        Sigmas {
            position_m: p.sigma * scale,
            rotation_rad: [x.sigma, y.sigma, z.sigma],
            clamped: [p.clamped, x.clamped, y.clamped, z.clamped],
        }
    }

    /// Covariance in the camera frame of a measurement `camera_from_mark` of a mark of side
    /// `mark_size_m`, averaged over `frames` frames. The maps were measured averaging
    /// [`StdDevMaps::frames_averaged`] frames; another count scales the variances by
    /// `frames_averaged / frames` (which assumes independent frames: optimistic for more
    /// frames, so the scale is never below 1/4).
    pub fn camera_covariance(
        &self,
        camera_from_mark: &Pose,
        mark_size_m: f64,
        frames: u32,
    ) -> MarkCovariance {
        let view = view_geometry(camera_from_mark);
        let sigmas = self.sigmas(&view, mark_size_m);
        let k = (f64::from(self.frames_averaged) / f64::from(frames.max(1))).max(0.25);
        let pos = Matrix3::identity() * (sigmas.position_m.powi(2) * k);
        let r = sigmas.rotation_rad;
        let facing = Matrix3::from_diagonal(&Vector3::new(r[0] * r[0], r[1] * r[1], r[2] * r[2]));
        let camera_from_facing = view.facing_from_camera.inverse();
        let m = camera_from_facing.matrix();
        let rot = m * facing * m.transpose() * k;
        let mut c = Cov6::zeros();
        c.fixed_view_mut::<3, 3>(0, 0).copy_from(&pos);
        c.fixed_view_mut::<3, 3>(3, 3).copy_from(&rot);
        MarkCovariance {
            camera_covariance: c,
            sigmas,
            view,
        }
    }
}

impl StdDevMaps {
    /// As [`StdDevMaps::camera_covariance`], but with the *shape* (anisotropy and
    /// correlations) of the measurement's own first-order covariance `fit` (camera frame,
    /// this crate's (x, y, z, rx, ry, rz) order; see [`from_reader_order`]) and the
    /// *magnitudes* of the maps: the position block keeps the fit's relative axis variances
    /// rescaled so that its mean per-axis variance is σ_d², the rotation variances about the
    /// facing axes are the maps' σ², and every correlation coefficient comes from the fit.
    /// The maps are calibrated, the fit knows which directions are weak: together they give
    /// a full covariance the SE(3) fusion can use. Falls back to the map-only covariance
    /// when `fit` is not a usable covariance.
    pub fn camera_covariance_shaped(
        &self,
        camera_from_mark: &Pose,
        mark_size_m: f64,
        frames: u32,
        fit: &Cov6,
    ) -> MarkCovariance {
        let base = self.camera_covariance(camera_from_mark, mark_size_m, frames);
        if !super::propagation::is_valid_covariance(fit) {
            return base;
        }
        // Work in the facing frame, where the maps' rotation σ are diagonal.
        let facing_from_camera =
            UnitQuaternion::from_rotation_matrix(&base.view.facing_from_camera);
        let f = super::propagation::rotate_covariance(&facing_from_camera, fit);
        let b = super::propagation::rotate_covariance(&facing_from_camera, &base.camera_covariance);
        let pos_trace = f[(0, 0)] + f[(1, 1)] + f[(2, 2)];
        let target_pos = b[(0, 0)] + b[(1, 1)] + b[(2, 2)];
        let mut sd = [0.0; 6];
        for k in 0..3 {
            sd[k] = (f[(k, k)] / pos_trace * target_pos).sqrt();
            sd[3 + k] = b[(3 + k, 3 + k)].sqrt();
        }
        let mut c = Cov6::zeros();
        for i in 0..6 {
            for j in 0..6 {
                // Correlations shrunk by SHAPE_SHRINKAGE towards none: the fit is
                // first-order and knows only the edge noise.
                let rho = if i == j {
                    1.0
                } else {
                    (1.0 - SHAPE_SHRINKAGE) * f[(i, j)] / (f[(i, i)] * f[(j, j)]).sqrt()
                };
                c[(i, j)] = rho * sd[i] * sd[j];
            }
        }
        let camera = super::propagation::rotate_covariance(&facing_from_camera.inverse(), &c);
        if !super::propagation::is_valid_covariance(&camera) {
            return base;
        }
        MarkCovariance {
            camera_covariance: camera,
            ..base
        }
    }
}

/// How much [`StdDevMaps::camera_covariance_shaped`] shrinks the fit's correlation
/// coefficients towards zero (0: keep them, 1: drop them).
pub const SHAPE_SHRINKAGE: f64 = 0.2;

/// Reorder a covariance from the mark reader's (ω_x, ω_y, ω_z, t_x, t_y, t_z) order
/// (`perception::reader::MarkObservation::covariance`) to (x, y, z, rx, ry, rz).
pub fn from_reader_order(c: &Cov6) -> Cov6 {
    let idx = [3, 4, 5, 0, 1, 2];
    Cov6::from_fn(|i, j| c[(idx[i], idx[j])])
}

/// `camera_from_mark` of a mark on the optical axis at `distance_m` whose viewing angles
/// (roll-pitch-yaw of `facing_from_mark`) are (rx, ry, rz): how the calibration places the
/// reference mark.
pub fn camera_from_mark_on_axis(distance_m: f64, rx: f64, ry: f64, rz: f64) -> Pose {
    let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let facing_from_mark = UnitQuaternion::from_euler_angles(rx, ry, rz);
    Pose::from_parts(
        Vector3::new(0.0, 0.0, distance_m).into(),
        flip * facing_from_mark,
    )
}

fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

#[allow(clippy::too_many_arguments)]
fn map_from_file(
    name: &str,
    sigma_field: &str,
    distances_mm: &[f64],
    angles_deg: &[f64],
    sigma: &[Vec<f64>],
    samples: Option<&Vec<Vec<u32>>>,
    to_si: f64,
    max_sigma: f64,
) -> Result<StdDevMap, MapError> {
    check_axis(
        &format!("{name}.distances_mm"),
        distances_mm,
        0.0,
        MAX_DISTANCE_MM,
        false,
    )?;
    check_axis(&format!("{name}.angles_deg"), angles_deg, 0.0, 180.0, true)?;
    if sigma.len() != distances_mm.len() {
        return Err(field_err(
            format!("{name}.{sigma_field}"),
            format!(
                "{} rows, one per distance ({}) expected",
                sigma.len(),
                distances_mm.len()
            ),
        ));
    }
    let mut flat = Vec::with_capacity(distances_mm.len() * angles_deg.len());
    for (i, row) in sigma.iter().enumerate() {
        if row.len() != angles_deg.len() {
            return Err(field_err(
                format!("{name}.{sigma_field}[{i}]"),
                format!(
                    "{} values, one per angle ({}) expected",
                    row.len(),
                    angles_deg.len()
                ),
            ));
        }
        for (j, s) in row.iter().enumerate() {
            if !(s.is_finite() && *s > 0.0 && *s <= max_sigma) {
                return Err(field_err(
                    format!("{name}.{sigma_field}[{i}][{j}]"),
                    format!("{s} is not a finite σ in (0, {max_sigma}]"),
                ));
            }
            flat.push(s * to_si);
        }
    }
    let map = StdDevMap::new(
        distances_mm.iter().map(|d| d * 1e-3).collect(),
        angles_deg.iter().map(|a| a.to_radians()).collect(),
        flat,
    )
    .map_err(|e| match e {
        MapError::Field { field, reason } => field_err(format!("{name}.{field}"), reason),
        other => other,
    })?;
    match samples {
        None => Ok(map),
        Some(rows) => {
            if rows.len() != distances_mm.len() || rows.iter().any(|r| r.len() != angles_deg.len())
            {
                return Err(field_err(
                    format!("{name}.samples"),
                    "shape differs from the σ grid",
                ));
            }
            map.with_samples(rows.iter().flatten().copied().collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tilt_is_the_angle_between_normal_and_line_of_sight() {
        for (rx, ry) in [
            (0.0f64, 0.0f64),
            (0.6, 0.0),
            (0.0, -0.5),
            (0.6, 0.35),
            (-0.4, 0.9),
        ] {
            let p = camera_from_mark_on_axis(0.25, rx, ry, 0.7);
            let v = view_geometry(&p);
            let expected = (rx.cos() * ry.cos()).acos();
            assert!((v.tilt_rad - expected).abs() < 1e-9, "{rx} {ry}: {v:?}");
            // The same thing from the vectors: mark normal against mark → camera.
            let n = p.rotation * Vector3::z();
            let to_cam = -p.translation.vector.normalize();
            assert!((v.tilt_rad - n.dot(&to_cam).clamp(-1.0, 1.0).acos()).abs() < 1e-9);
        }
    }

    #[test]
    fn out_of_plane_sigmas_follow_the_tilt_not_their_own_angle() {
        let maps = StdDevMaps::shipped().unwrap();
        // Tilted 40° about x only: σ_ry is the map's 40° column, not its face-on column.
        let v = view_geometry(&camera_from_mark_on_axis(
            0.25,
            40f64.to_radians(),
            0.0,
            0.0,
        ));
        let s = maps.sigmas(&v, 0.060);
        let col40 = maps.ry.at(2, 2).unwrap();
        assert!((s.rotation_rad[1] - col40).abs() < 1e-12);
        assert!((s.rotation_rad[0] - maps.rx.at(2, 2).unwrap()).abs() < 1e-12);
        assert!((s.position_m - maps.position.at(2, 2).unwrap()).abs() < 1e-12);
        assert!(s.rotation_rad[1] < 0.5 * maps.ry.at(2, 0).unwrap());
        // Tilted about y instead: the same σ (only the tilt counts).
        let w = view_geometry(&camera_from_mark_on_axis(
            0.25,
            0.0,
            -40f64.to_radians(),
            0.0,
        ));
        let t = maps.sigmas(&w, 0.060);
        assert!((t.rotation_rad[0] - s.rotation_rad[0]).abs() < 1e-12);
        assert!((t.rotation_rad[1] - s.rotation_rad[1]).abs() < 1e-12);
        assert!((t.position_m - s.position_m).abs() < 1e-12);
        // A compound tilt of 28.3° + 28.3° is a 40° tilt.
        let a = (40f64.to_radians().cos().sqrt()).acos();
        let u = view_geometry(&camera_from_mark_on_axis(0.25, a, a, 0.0));
        assert!((u.tilt_rad - 40f64.to_radians()).abs() < 1e-9);
        let c = maps.sigmas(&u, 0.060);
        assert!((c.rotation_rad[1] - s.rotation_rad[1]).abs() < 1e-12);
    }

    #[test]
    fn version_1_files_are_refused() {
        // Version 1 indexed σ_rx by |rx| and σ_ry by |ry|: the same numbers mean something
        // else, so an old file must not load silently.
        let text = DEFAULT_MAPS_TOML.replace("version = 2", "version = 1");
        match StdDevMaps::from_toml_str(&text) {
            Err(MapError::Field { field, .. }) => assert_eq!(field, "version"),
            other => panic!("expected a version error, got {other:?}"),
        }
    }
}
