//! Reliability of mark poses and fusion of an object's pose from its marks (paper §3).
//!
//! The pipeline, per mark seen from one view:
//! 1. read the mark `n` times with the camera still and average ([`averaging`]);
//! 2. look its σ up in the StdDev maps ([`stddev_map`]) → camera-frame covariance;
//! 3. carry pose and covariance into the robot frame through the camera pose at exposure
//!    (arm pose × hand-eye) and on to the object origin through the payload's
//!    `object_from_mark` ([`propagation`]) → an [`ObjectObservation`];
//! 4. fuse all observations of one object, from every mark and view ([`fusion`]).
//!
//! [`calibrate`] builds the maps by measuring a reference mark on the grid.
//!
//! Covariance convention everywhere: 6x6 in (x, y, z, rx, ry, rz), metres and radians, of a
//! left perturbation in the axes of the pose's target frame (see [`propagation`]).

pub mod averaging;
pub mod calibrate;
pub mod fuser;
pub mod fusion;
pub mod propagation;
pub mod stddev_map;

pub use averaging::{AveragedPose, average_poses};
pub use fuser::{ObjectFuser, to_object_estimate};
pub use fusion::{
    FusedObject, FusionConfig, FusionError, FusionMethod, ObjectObservation, RejectReason,
    Rejected, fuse,
};
pub use propagation::{Cov6, UncertainPose};
pub use stddev_map::{MapError, StdDevMap, StdDevMaps};

use crate::geometry::Pose;

/// Where the camera was at exposure: the arm's flange pose and the hand-eye calibration,
/// each with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraAtExposure {
    /// `robot_from_flange`, from the arm's joint readings at exposure.
    pub robot_from_flange: UncertainPose,
    /// `flange_from_camera`, the hand-eye calibration.
    pub flange_from_camera: UncertainPose,
}

impl CameraAtExposure {
    /// A camera pose known exactly (the virtual cell's ground truth, or a test).
    pub fn exact(robot_from_camera: Pose) -> Self {
        CameraAtExposure {
            robot_from_flange: UncertainPose::exact(robot_from_camera),
            flange_from_camera: UncertainPose::exact(Pose::identity()),
        }
    }

    /// `robot_from_camera` with its covariance.
    pub fn robot_from_camera(&self) -> UncertainPose {
        self.robot_from_flange.compose(&self.flange_from_camera)
    }
}

/// A mark measured from one view, ready to become an [`ObjectObservation`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkMeasurement {
    /// Index of the mark on its object (payload).
    pub mark_index: u32,
    /// Which view.
    pub view_index: u32,
    /// The (averaged) `camera_from_mark`.
    pub camera_from_mark: Pose,
    /// Frames averaged into it.
    pub frames: u32,
    /// Side of the mark, metres (payload).
    pub mark_size_m: f64,
    /// `object_from_mark` from the payload.
    pub object_from_mark: Pose,
    /// Covariance of the mean from the readings' own scatter, when known: the camera-frame
    /// covariance used is the larger (in each variance) of this and the map's.
    pub scatter_of_mean: Option<Cov6>,
    /// The reader's first-order covariance of the pose (camera frame, this crate's order:
    /// convert with [`stddev_map::from_reader_order`]), when known: it gives the shape of the
    /// covariance, the maps its size ([`StdDevMaps::camera_covariance_shaped`]).
    pub fit_covariance: Option<Cov6>,
}

/// Everything one observation carries after propagation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PropagatedMark {
    /// `robot_from_mark` with covariance (the `shm-schema` `MarkObservation` fields).
    pub robot_from_mark: UncertainPose,
    /// The object pose it gives, with covariance, ready to fuse.
    pub observation: ObjectObservation,
    /// The camera-frame covariance and the σ looked up.
    pub camera: stddev_map::MarkCovariance,
}

/// Steps 2 and 3 of the pipeline: σ from the maps, propagation into the robot frame and to
/// the object origin.
pub fn propagate_mark(
    maps: &StdDevMaps,
    camera: &CameraAtExposure,
    m: &MarkMeasurement,
) -> PropagatedMark {
    let mut cam = match &m.fit_covariance {
        Some(fit) => {
            maps.camera_covariance_shaped(&m.camera_from_mark, m.mark_size_m, m.frames, fit)
        }
        None => maps.camera_covariance(&m.camera_from_mark, m.mark_size_m, m.frames),
    };
    if let Some(s) = &m.scatter_of_mean {
        // Never claim less than the readings themselves show (per variance, diagonal
        // entries; off-diagonals kept from the map model).
        for k in 0..6 {
            if s[(k, k)].is_finite() && s[(k, k)] > cam.camera_covariance[(k, k)] {
                cam.camera_covariance[(k, k)] = s[(k, k)];
            }
        }
    }
    let camera_from_mark = UncertainPose {
        pose: m.camera_from_mark,
        covariance: cam.camera_covariance,
    };
    let robot_from_mark = camera.robot_from_camera().compose(&camera_from_mark);
    let robot_from_object =
        robot_from_mark.compose(&UncertainPose::exact(m.object_from_mark.inverse()));
    PropagatedMark {
        robot_from_mark,
        observation: ObjectObservation {
            mark_index: m.mark_index,
            view_index: m.view_index,
            robot_from_object: robot_from_object.pose,
            covariance: robot_from_object.covariance,
        },
        camera: cam,
    }
}

/// The `[reliability]` table of the perception process's config (TOML, typo-proof).
///
/// ```toml
/// [reliability]
/// stddev_maps = "perception/data/stddev/default.toml"  # omit: the shipped maps
/// frames_per_view = 3        # readings averaged per mark and view
/// use_fit_shape = true       # maps give the size, the reader's fit the shape
///
/// [reliability.fusion]
/// method = "se3"             # or "wls" (the paper's Eq. 1)
/// gate_chi2 = 89.83          # 4 x chi2(6, 0.999)
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReliabilityConfig {
    /// Maps file; `None`: the maps shipped in the binary.
    pub stddev_maps: Option<std::path::PathBuf>,
    /// Readings averaged per mark and view (paper §3.2).
    pub frames_per_view: u32,
    /// Shape the map covariance with the reader's first-order fit covariance.
    pub use_fit_shape: bool,
    /// Fusion settings.
    pub fusion: FusionConfig,
}

impl Default for ReliabilityConfig {
    fn default() -> Self {
        ReliabilityConfig {
            stddev_maps: None,
            frames_per_view: 3,
            use_fit_shape: true,
            fusion: FusionConfig::default(),
        }
    }
}

impl ReliabilityConfig {
    /// Validate the settings and load the maps they name (at process start).
    pub fn load_maps(&self) -> Result<StdDevMaps, MapError> {
        if self.frames_per_view == 0 || self.frames_per_view > averaging::MAX_SAMPLES as u32 {
            return Err(MapError::Field {
                field: "reliability.frames_per_view".into(),
                reason: format!(
                    "{} is outside 1..{}",
                    self.frames_per_view,
                    averaging::MAX_SAMPLES
                ),
            });
        }
        if let Err(e) = self.fusion.validate() {
            return Err(MapError::Field {
                field: "reliability.fusion".into(),
                reason: e.to_string(),
            });
        }
        match &self.stddev_maps {
            Some(p) => StdDevMaps::load(p),
            None => StdDevMaps::shipped(),
        }
    }
}
