//! The cell file (`cells/*.toml`): everything the cell knows and nothing it does not — the
//! table, the containers, the robot's home, the hand-eye transform with its uncertainty, the
//! camera, the devices (the controller's configuration), perception and the supervisor's
//! tuning. The supervisor reads its world from this file and from what it measures, never
//! from the simulator.
//!
//! Units: `_mm`, `_deg` in the file, SI once loaded ([`Cell`]). Paths are relative to the
//! cell file's folder. Every field has a default only where a real cell would accept one
//! (the paper's frames per view, the supervisor's speeds and limits); the layout, the
//! calibrations and the devices must be stated. Errors name the file and the field.

mod file;
mod layout;

use std::path::{Path, PathBuf};

use controller::config::ControllerConfig;
use nalgebra::Vector3;
use perception::ObjectDescription;

use crate::planning::Table;
use crate::planning::frames::Transform;

pub use file::{
    CameraText, CellFileText, ContainerText, ControllerText, PoseText, RobotText, TableText,
};

/// Largest cell file (and file it references) read, bytes.
pub const MAX_FILE_BYTES: u64 = 1 << 20;

/// Why a cell file was refused.
#[derive(Debug, thiserror::Error)]
pub enum CellFileError {
    #[error("cannot read {path}: {reason}")]
    Read { path: String, reason: String },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {field}: {reason}")]
    Field {
        path: String,
        field: String,
        reason: String,
    },
}

/// A container the objects are put in (a box open at the top, standing beside the table).
#[derive(Debug, Clone, PartialEq)]
pub struct Container {
    pub name: String,
    /// `T_robot_container`: origin at the centre of its floor's top (inner) surface, z up.
    pub robot_from_container: Transform,
    /// Inside size along its x and y (m).
    pub inner_size_m: [f64; 2],
    /// Height of the walls above the floor's top, to the rim (m).
    pub height_m: f64,
    /// Thickness of the walls and the floor (m).
    pub wall_m: f64,
}

impl Container {
    /// Centre of the rim (robot frame).
    pub fn rim_centre(&self) -> Vector3<f64> {
        (self.robot_from_container * nalgebra::Point3::new(0.0, 0.0, self.height_m)).coords
    }
}

/// Where the camera's frames come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraSource {
    /// The virtual cell's renderer (`cell sim`).
    Virtual,
    /// A V4L2 device (`v4l2:/dev/video0`).
    V4l2(PathBuf),
    /// A folder of images with their poses (`folder:DIR`).
    Folder(PathBuf),
}

/// The camera: calibration, hand-eye transform, source.
#[derive(Debug, Clone)]
pub struct CameraSection {
    /// The intrinsics file as given (camera TOML or ROS `camera_info` YAML), resolved.
    pub intrinsics_path: PathBuf,
    pub intrinsics: perception::Camera,
    /// `T_flange_camera`: the camera in the frame the arm reports and is commanded in.
    pub flange_from_camera: Transform,
    /// 1-σ of the hand-eye transform: x, y, z (m) and rotations about x, y, z (rad).
    pub flange_from_camera_sigma: [f64; 6],
    pub source: CameraSource,
}

/// Perception's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PerceptionSection {
    /// StdDev maps (`cell calibrate stddev` writes them).
    pub stddev_maps: PathBuf,
    /// Frames averaged per mark measurement (paper §3.2).
    pub frames_per_view: u32,
}

/// The supervisor's tuning (the file's `[supervisor]`, in SI units; angles stay in degrees).
/// The defaults are the paper cell's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tuning {
    /// Free-motion speed of the arm (m/s).
    pub speed_m_s: f64,
    /// Approach speed when the fingertip sensors cover the way (m/s).
    pub approach_speed_m_s: f64,
    /// Approach speed when they do not (m/s).
    pub slow_speed_m_s: f64,
    /// Distance of the pre-grasp standoff before the grasp pose (m).
    pub standoff_m: f64,
    /// Height of transits over the table (m, robot frame).
    pub safe_height_m: f64,
    /// Distance of the camera from a mark it centres on, and of the views around an unread
    /// mark (m).
    pub centre_distance_m: f64,
    /// Most search rounds (search, then a pick) before the task gives up.
    pub max_rounds: usize,
    /// Exposure and transfer time charged per frame in cell time (s).
    pub frame_time_s: f64,

    // Views.
    /// How steeply the search views look down at the table's centre, and the views of a
    /// place (degrees).
    pub search_elevation_deg: f64,
    /// Distance of the camera from the point a search view, or a view of a place, looks at (m).
    pub search_distance_m: f64,
    /// Distance of the low edge views from the point of the table's strip they look at (m).
    pub edge_view_distance_m: f64,
    /// How steeply the edge views look down (degrees; steeper where the hand would not be
    /// in known free space).
    pub edge_view_elevation_deg: f64,
    /// How steeply the views around an unread mark look down (degrees).
    pub around_elevation_deg: f64,
    /// Distance of the views chosen to show what no image has from the point they look at (m).
    pub unshown_view_distance_m: f64,
    /// How steeply those views look down (degrees, each tried).
    pub unshown_view_elevations_deg: [f64; 3],
    /// Nothing on the table reaches higher than this (m, robot z): the tallest object the
    /// cell handles and a margin. Measuring views keep the whole hand above it where
    /// what is not known yet may stand.
    pub unknown_top_m: f64,
    /// Lowest hand origin of a measuring view (m, robot frame).
    pub min_view_hand_height_m: f64,

    // What an image shows (the views chosen for what no image has).
    /// A mark is seen within this angle of head-on (degrees).
    pub seen_cone_deg: f64,
    /// A mark is seen from this near to this far at zoom 1 (m).
    pub seen_range_m: [f64; 2],
    /// A mark is seen when its centre is this far inside the image's edges (px at zoom 1).
    pub seen_border_px: f64,

    // Looks and their limits.
    /// Zoom of the second look at a mark seen but not read.
    pub unread_zoom: f64,
    /// Views from other sides an unread mark is looked at from, at most.
    pub around_views: usize,
    /// Views taken to show what no image has, at most, per search and per trial.
    pub unshown_views_per_search: usize,
    pub unshown_views_per_trial: usize,
    /// A view to show what no image has is taken only when it shows this many such marks,
    /// until none does; then views showing fewer, before the table is certified clear.
    pub unshown_min_marks: usize,
    /// Before the way down to a side standoff, the marks no image has shown within this of
    /// it (horizontally) are looked for (m).
    pub unshown_near_standoff_m: f64,
    /// A look at a standoff also serves standoffs this close to it (m).
    pub standoff_look_reuse_m: f64,

    // Recoveries and timeouts.
    /// Controller faults not of the request's doing acknowledged within one trial, at most.
    pub max_recoveries: usize,
    /// Restarts of perception within one trial, at most.
    pub max_perception_restarts: u32,
    /// The controller must report holding with a ready gripper within this at the start (s).
    pub ready_timeout_s: f64,
    /// A gripper request must be done within this (s, wall time).
    pub gripper_timeout_s: f64,
    /// A capture must be reported within this, and 1 s more per frame (s, wall time).
    pub capture_timeout_s: f64,
    /// A motion must be done within this many times its time at the speed asked for, plus
    /// [`Self::motion_timeout_extra_s`] of cell time and as much again of wall time.
    pub motion_timeout_factor: f64,
    pub motion_timeout_extra_s: f64,

    // Margins and speeds.
    /// Margin the supervisor's own moves keep from the boxes it knows (m).
    pub clearance_m: f64,
    /// A watched sensor reading within this of the trip distance at the standoff is left
    /// out (m).
    pub standoff_sensor_margin_m: f64,
    /// Speed of the way down to a standoff watched by the fingertip sensors (m/s).
    pub watched_descent_speed_m_s: f64,
    /// That way is watched below the unknown top plus the trip distance plus this (m).
    pub watched_descent_extra_m: f64,
    /// Speed of the gripper's jaws (m/s).
    pub jaw_speed_m_s: f64,
    /// Margin between a dropped object's footprint and the container's walls (m).
    pub drop_wall_gap_m: f64,
    /// Gap kept between objects dropped into a container (m).
    pub drop_placed_gap_m: f64,
    /// Height of the lowest of the held object and the hand over the rim when it opens (m).
    pub drop_over_rim_m: f64,
    /// Half width of the column kept free around a mark seen but not read (m).
    pub unread_column_half_m: f64,
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            speed_m_s: 0.070,
            approach_speed_m_s: 0.010,
            slow_speed_m_s: 0.005,
            standoff_m: 0.060,
            safe_height_m: 0.38,
            centre_distance_m: 0.30,
            max_rounds: 40,
            frame_time_s: 0.1,
            search_elevation_deg: 35.0,
            search_distance_m: 0.42,
            edge_view_distance_m: 0.35,
            edge_view_elevation_deg: 15.0,
            around_elevation_deg: 30.0,
            unshown_view_distance_m: 0.34,
            unshown_view_elevations_deg: [35.0, 45.0, 55.0],
            unknown_top_m: 0.215,
            min_view_hand_height_m: 0.10,
            seen_cone_deg: 65.0,
            seen_range_m: [0.15, 0.45],
            seen_border_px: 40.0,
            unread_zoom: 2.0,
            around_views: 3,
            unshown_views_per_search: 4,
            unshown_views_per_trial: 40,
            unshown_min_marks: 6,
            unshown_near_standoff_m: 0.15,
            standoff_look_reuse_m: 0.10,
            max_recoveries: 12,
            max_perception_restarts: 3,
            ready_timeout_s: 15.0,
            gripper_timeout_s: 10.0,
            capture_timeout_s: 3.0,
            motion_timeout_factor: 2.0,
            motion_timeout_extra_s: 3.0,
            clearance_m: 0.005,
            standoff_sensor_margin_m: 0.005,
            watched_descent_speed_m_s: 0.04,
            watched_descent_extra_m: 0.02,
            jaw_speed_m_s: 0.1,
            drop_wall_gap_m: 0.010,
            drop_placed_gap_m: 0.010,
            drop_over_rim_m: 0.03,
            unread_column_half_m: 0.06,
        }
    }
}

/// A loaded, validated cell file.
#[derive(Debug, Clone)]
pub struct Cell {
    pub name: String,
    /// The file it came from.
    pub path: PathBuf,
    /// The file as written (to write a changed copy: [`Cell::with_text`]).
    pub text: CellFileText,
    pub table: Table,
    /// The table's description (its marks define its frame).
    pub table_description: ObjectDescription,
    /// The description as named in the file (a shipped name or a resolved path).
    pub table_description_ref: String,
    pub containers: Vec<Container>,
    /// `T_robot_flange` where the task starts and ends.
    pub home: Transform,
    pub camera: CameraSection,
    /// The controller's configuration as a TOML table (written out for `cell-controller`).
    pub controller_table: toml::Table,
    /// The same, parsed.
    pub controller: ControllerConfig,
    pub perception: PerceptionSection,
    pub tuning: Tuning,
}

impl Cell {
    /// Reads, parses and validates a cell file.
    pub fn load(path: &Path) -> Result<Cell, CellFileError> {
        let text = read_bounded(path)?;
        Self::parse(&text, path)
    }

    /// Parses and validates cell-file text that came from `path` (its folder resolves the
    /// paths inside).
    pub fn parse(text: &str, path: &Path) -> Result<Cell, CellFileError> {
        let file: CellFileText = toml::from_str(text).map_err(|e| CellFileError::Parse {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        file::resolve(file, path)
    }

    /// A cell from file text already parsed (a changed copy of a cell file, to be written
    /// at `path`: its relative paths are taken from there), validated as a file is.
    pub fn with_text(text: CellFileText, path: &Path) -> Result<Cell, CellFileError> {
        file::resolve(text, path)
    }

    /// The file text with every path in it made absolute (from this file's folder), so
    /// that a copy written elsewhere names the same files.
    pub fn text_with_absolute_paths(&self) -> CellFileText {
        file::absolute_paths(&self.text, &self.path)
    }

    /// The cell file's text (TOML).
    pub fn to_toml(&self) -> String {
        toml::to_string(&self.text).unwrap_or_default()
    }

    /// The controller's configuration as file text.
    pub fn controller_toml(&self) -> String {
        toml::to_string(&self.controller_table).unwrap_or_default()
    }

    /// The iceoryx2 instance the cell's processes meet on.
    pub fn instance(&self) -> &str {
        &self.controller.bus.instance
    }

    /// Cell time per wall time (1 on a real cell; the virtual cell may run faster).
    pub fn time_scale(&self) -> f64 {
        self.controller.motion.time_scale
    }

    /// The centres of the table's own marks (robot frame).
    pub fn table_marks_m(&self) -> Vec<Vector3<f64>> {
        self.table_description
            .marks
            .iter()
            .map(|m| {
                (self.table.robot_from_table * m.object_from_mark)
                    .translation
                    .vector
            })
            .collect()
    }

    /// Sets a value of the controller's configuration (`section.key`), e.g. the instance
    /// or the gripper's port of a trial, and parses the result again.
    pub fn set_controller(
        &mut self,
        section: &str,
        key: &str,
        value: toml::Value,
    ) -> Result<(), CellFileError> {
        let entry = self
            .controller_table
            .entry(section.to_owned())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let toml::Value::Table(t) = entry else {
            return Err(self.field_error(
                format!("devices.controller.{section}"),
                "is not a table".into(),
            ));
        };
        t.insert(key.to_owned(), value);
        self.controller = ControllerConfig::parse(&self.controller_toml(), "devices.controller")
            .map_err(|e| self.field_error("devices.controller".into(), e.to_string()))?;
        self.text.devices.controller = file::ControllerText::Inline(self.controller_table.clone());
        Ok(())
    }

    fn field_error(&self, field: String, reason: String) -> CellFileError {
        CellFileError::Field {
            path: self.path.display().to_string(),
            field,
            reason,
        }
    }
}

/// Reads a file of at most [`MAX_FILE_BYTES`], checked while reading (a FIFO or
/// `/dev/zero` is refused, not read until memory runs out).
pub fn read_bounded(path: &Path) -> Result<String, CellFileError> {
    use std::io::Read as _;
    let err = |reason: String| CellFileError::Read {
        path: path.display().to_string(),
        reason,
    };
    let f = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    let mut bytes = Vec::new();
    f.take(MAX_FILE_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| err(e.to_string()))?;
    if bytes.len() as u64 > MAX_FILE_BYTES {
        return Err(err(format!("larger than {MAX_FILE_BYTES} bytes")));
    }
    String::from_utf8(bytes).map_err(|_| err("not UTF-8 text".into()))
}
