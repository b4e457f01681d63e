//! The cell file as written (`_mm`, `_deg`, paths) and its resolution into a [`Cell`].

use std::path::{Path, PathBuf};

use controller::config::ControllerConfig;
use serde::{Deserialize, Serialize};

use super::{
    CameraSection, CameraSource, Cell, CellFileError, Container, PerceptionSection, Tuning, layout,
    read_bounded,
};
use crate::planning::Table;
use crate::planning::frames::{Transform, transform_from_translation_rpy};

const MAX_TRANSLATION_MM: f64 = 5_000.0;
const MAX_ANGLE_DEG: f64 = 360.0;
const MAX_SIZE_MM: f64 = 5_000.0;

/// A pose in the file.
#[derive(Debug, Clone, Copy, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PoseText {
    pub translation_mm: [f64; 3],
    #[serde(default)]
    pub rpy_deg: [f64; 3],
}

/// The file's top level.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CellFileText {
    pub name: String,
    pub robot: RobotText,
    pub table: TableText,
    pub containers: Vec<ContainerText>,
    pub camera: CameraText,
    pub devices: DevicesText,
    pub perception: PerceptionText,
    #[serde(default)]
    pub supervisor: SupervisorText,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RobotText {
    /// `T_robot_flange` where the task starts and ends.
    pub home: PoseText,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TableText {
    pub robot_from_table: PoseText,
    pub size_mm: [f64; 2],
    pub thickness_mm: f64,
    /// 1-σ of the table's position as the cell knows it.
    pub sigma_mm: f64,
    /// A shipped description's name (`table`) or a description file.
    pub description: String,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ContainerText {
    pub name: String,
    pub robot_from_container: PoseText,
    pub inner_size_mm: [f64; 2],
    pub height_mm: f64,
    pub wall_mm: f64,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CameraText {
    /// Camera TOML or ROS `camera_info` YAML.
    pub intrinsics: String,
    pub flange_from_camera: PoseText,
    pub flange_from_camera_sigma_mm: [f64; 3],
    pub flange_from_camera_sigma_deg: [f64; 3],
    /// `virtual`, `v4l2:/dev/videoN` or `folder:DIR`.
    pub source: String,
}

/// The controller's configuration: a file, or the table itself.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(untagged)]
pub enum ControllerText {
    File(String),
    Inline(toml::Table),
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DevicesText {
    pub controller: ControllerText,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionText {
    pub stddev_maps: String,
    #[serde(default = "default_frames")]
    pub frames_per_view: u32,
}

fn default_frames() -> u32 {
    3
}

/// The supervisor's tuning as written; every field may be left out (its default is the
/// paper cell's, [`Tuning::default`]).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorText {
    /// Free-motion speed of the arm (up to the controller's `limits.max_speed_mm_s`).
    pub speed_mm_s: f64,
    /// Approach speed when the fingertip sensors cover the way (up to the controller's
    /// `limits.max_approach_speed_mm_s`).
    pub approach_speed_mm_s: f64,
    /// Approach speed when they do not (up to `approach_speed_mm_s`).
    pub slow_speed_mm_s: f64,
    /// Distance of the pre-grasp standoff before the grasp pose, 20–300 mm.
    pub standoff_mm: f64,
    /// Height of the transits over the table (robot z), 100 mm to the workspace's top.
    pub safe_height_mm: f64,
    /// Distance of the camera from a mark it centres on, and of the views around an unread
    /// mark, 150–450 mm.
    pub centre_distance_mm: f64,
    /// Most search rounds (a search, then a pick) before the run gives up, 1–200.
    pub max_rounds: usize,
    /// Exposure and transfer time charged per frame in cell time, 0–10 s.
    pub frame_time_s: f64,

    /// How steeply the search views look down at the table's centre (and the views of a
    /// place felt, or of a standoff), 10–80°.
    pub search_elevation_deg: f64,
    /// Distance of the camera from the point a search view, or a view of a place, looks at,
    /// 200–800 mm.
    pub search_distance_mm: f64,
    /// Distance of the low edge views (from beside the table) from the point of the strip
    /// along its edge they look at, 150–800 mm.
    pub edge_view_distance_mm: f64,
    /// How steeply the edge views look down, 0–60° (up to 25° steeper where the hand would
    /// not be in known free space).
    pub edge_view_elevation_deg: f64,
    /// How steeply the views around a mark seen but not read look down, 0–80°.
    pub around_elevation_deg: f64,
    /// Distance of the views chosen to show what no image has from the point they look at,
    /// 150–800 mm.
    pub unshown_view_distance_mm: f64,
    /// How steeply those views look down, each 10–85° (the first the hand can take).
    pub unshown_view_elevations_deg: [f64; 3],
    /// Nothing on the table reaches higher than this (robot z): the tallest object the cell
    /// handles and a margin. Measuring views keep the whole hand above it where what is not
    /// known yet may stand. 10 mm to `safe_height_mm`.
    pub unknown_top_mm: f64,
    /// Lowest hand origin of a measuring view (robot z), 0 to `safe_height_mm`.
    pub min_view_hand_height_mm: f64,

    /// What an image shows of a mark, for the views chosen to show what none has: within
    /// this angle of head-on, 1–89°.
    pub seen_cone_deg: f64,
    /// From this near to this far from the camera at zoom 1 (farther in proportion to the
    /// zoom): 10 mm ≤ near < far ≤ 3000 mm.
    pub seen_range_mm: [f64; 2],
    /// With its centre this far inside the image's edges at zoom 1, 0–500 px.
    pub seen_border_px: f64,

    /// Zoom of the second look at a mark seen but not read, 1–8.
    pub unread_zoom: f64,
    /// Views from other sides a mark seen but not read is looked at from, at most, 0–6.
    pub around_views: usize,
    /// Views taken to show what no image has, at most, in one search (0–50) and in one
    /// trial (0–500).
    pub unshown_views_per_search: usize,
    pub unshown_views_per_trial: usize,
    /// Such a view is taken only when it shows at least this many marks no image has,
    /// 1–1000.
    pub unshown_min_marks: usize,
    /// Before the way down to a side standoff (not watched by the sensors), the marks no
    /// image has shown within this of it (horizontally) are looked for, 1–1000 mm.
    pub unshown_near_standoff_mm: f64,
    /// A look at a standoff serves standoffs this close to it too, 0–1000 mm.
    pub standoff_look_reuse_mm: f64,

    /// Controller faults not of the request's doing (watchdogs on a starved machine)
    /// acknowledged within one trial, at most, 0–100.
    pub max_recoveries: usize,
    /// Restarts of perception within one trial, at most, 0–20.
    pub max_perception_restarts: u32,
    /// The controller must report holding with a ready gripper within this at the start,
    /// up to 600 s.
    pub ready_timeout_s: f64,
    /// A gripper request must be done within this (wall time), up to 600 s.
    pub gripper_timeout_s: f64,
    /// A capture must be reported within this and 1 s more per frame (wall time), up to
    /// 600 s.
    pub capture_timeout_s: f64,
    /// A motion must be done within this many times its time at the speed asked for (1–20)
    /// plus `motion_timeout_extra_s` of cell time and as much again of wall time (0–600 s).
    pub motion_timeout_factor: f64,
    pub motion_timeout_extra_s: f64,

    /// Margin the supervisor's own moves (views, ways to a standoff, conveying, drops) keep
    /// from the boxes it knows, 0–50 mm.
    pub clearance_mm: f64,
    /// A watched sensor reading within this of the trip distance at the standoff is left out
    /// (its noise would trip the approach at its start), 0–50 mm.
    pub standoff_sensor_margin_mm: f64,
    /// Speed of the way down to a standoff watched by the fingertip sensors (up to the
    /// controller's `limits.max_approach_speed_mm_s`); its stopping distance must be far
    /// under the trip distance.
    pub watched_descent_speed_mm_s: f64,
    /// That way is watched below `unknown_top_mm` plus the trip distance plus this,
    /// 0–200 mm.
    pub watched_descent_extra_mm: f64,
    /// Speed of the gripper's jaws, within the gripper model's range.
    pub jaw_speed_mm_s: f64,
    /// Margin between a dropped object's footprint and the container's walls, 0–100 mm.
    pub drop_wall_gap_mm: f64,
    /// Gap kept between objects dropped into a container, 0–100 mm.
    pub drop_placed_gap_mm: f64,
    /// Height of the lowest of the held object and the hand over the rim where the jaws
    /// open, 0–300 mm.
    pub drop_over_rim_mm: f64,
    /// Half width of the column kept free around a mark seen but not read (an object not
    /// known stands there), 1–300 mm.
    pub unread_column_half_mm: f64,
}

impl Default for SupervisorText {
    fn default() -> Self {
        let t = Tuning::default();
        let mm = |m: f64| m * 1e3;
        SupervisorText {
            speed_mm_s: mm(t.speed_m_s),
            approach_speed_mm_s: mm(t.approach_speed_m_s),
            slow_speed_mm_s: mm(t.slow_speed_m_s),
            standoff_mm: mm(t.standoff_m),
            safe_height_mm: mm(t.safe_height_m),
            centre_distance_mm: mm(t.centre_distance_m),
            max_rounds: t.max_rounds,
            frame_time_s: t.frame_time_s,
            search_elevation_deg: t.search_elevation_deg,
            search_distance_mm: mm(t.search_distance_m),
            edge_view_distance_mm: mm(t.edge_view_distance_m),
            edge_view_elevation_deg: t.edge_view_elevation_deg,
            around_elevation_deg: t.around_elevation_deg,
            unshown_view_distance_mm: mm(t.unshown_view_distance_m),
            unshown_view_elevations_deg: t.unshown_view_elevations_deg,
            unknown_top_mm: mm(t.unknown_top_m),
            min_view_hand_height_mm: mm(t.min_view_hand_height_m),
            seen_cone_deg: t.seen_cone_deg,
            seen_range_mm: t.seen_range_m.map(mm),
            seen_border_px: t.seen_border_px,
            unread_zoom: t.unread_zoom,
            around_views: t.around_views,
            unshown_views_per_search: t.unshown_views_per_search,
            unshown_views_per_trial: t.unshown_views_per_trial,
            unshown_min_marks: t.unshown_min_marks,
            unshown_near_standoff_mm: mm(t.unshown_near_standoff_m),
            standoff_look_reuse_mm: mm(t.standoff_look_reuse_m),
            max_recoveries: t.max_recoveries,
            max_perception_restarts: t.max_perception_restarts,
            ready_timeout_s: t.ready_timeout_s,
            gripper_timeout_s: t.gripper_timeout_s,
            capture_timeout_s: t.capture_timeout_s,
            motion_timeout_factor: t.motion_timeout_factor,
            motion_timeout_extra_s: t.motion_timeout_extra_s,
            clearance_mm: mm(t.clearance_m),
            standoff_sensor_margin_mm: mm(t.standoff_sensor_margin_m),
            watched_descent_speed_mm_s: mm(t.watched_descent_speed_m_s),
            watched_descent_extra_mm: mm(t.watched_descent_extra_m),
            jaw_speed_mm_s: mm(t.jaw_speed_m_s),
            drop_wall_gap_mm: mm(t.drop_wall_gap_m),
            drop_placed_gap_mm: mm(t.drop_placed_gap_m),
            drop_over_rim_mm: mm(t.drop_over_rim_m),
            unread_column_half_mm: mm(t.unread_column_half_m),
        }
    }
}

/// Checks of one file's fields, each error naming the file and the field.
struct Check<'a> {
    path: &'a Path,
}

impl Check<'_> {
    fn fail<T>(
        &self,
        field: impl Into<String>,
        reason: impl Into<String>,
    ) -> Result<T, CellFileError> {
        Err(CellFileError::Field {
            path: self.path.display().to_string(),
            field: field.into(),
            reason: reason.into(),
        })
    }

    fn range(
        &self,
        field: &str,
        v: f64,
        lo: f64,
        hi: f64,
        unit: &str,
    ) -> Result<f64, CellFileError> {
        if !v.is_finite() || v < lo || v > hi {
            return self.fail(field, format!("{v} {unit} is outside {lo}..={hi} {unit}"));
        }
        Ok(v)
    }

    fn positive(&self, field: &str, v: f64, hi: f64, unit: &str) -> Result<f64, CellFileError> {
        if !v.is_finite() || v <= 0.0 || v > hi {
            return self.fail(field, format!("{v} {unit} is not in (0, {hi}] {unit}"));
        }
        Ok(v)
    }

    fn pose(&self, field: &str, p: &PoseText) -> Result<Transform, CellFileError> {
        for (i, v) in p.translation_mm.iter().enumerate() {
            self.range(
                &format!("{field}.translation_mm[{i}]"),
                *v,
                -MAX_TRANSLATION_MM,
                MAX_TRANSLATION_MM,
                "mm",
            )?;
        }
        for (i, v) in p.rpy_deg.iter().enumerate() {
            self.range(
                &format!("{field}.rpy_deg[{i}]"),
                *v,
                -MAX_ANGLE_DEG,
                MAX_ANGLE_DEG,
                "deg",
            )?;
        }
        Ok(transform_from_translation_rpy(
            p.translation_mm.map(|v| v / 1000.0),
            p.rpy_deg.map(f64::to_radians),
        ))
    }

    /// A path named in the file, relative to its folder.
    fn path_of(&self, name: &str) -> PathBuf {
        let p = Path::new(name);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.path.parent().unwrap_or_else(|| Path::new(".")).join(p)
        }
    }
}

/// `text` with its paths (relative to `path`'s folder) made absolute.
pub(super) fn absolute_paths(text: &CellFileText, path: &Path) -> CellFileText {
    let c = Check { path };
    let abs = |name: &str| {
        let p = c.path_of(name);
        std::path::absolute(&p).unwrap_or(p).display().to_string()
    };
    let mut t = text.clone();
    t.camera.intrinsics = abs(&t.camera.intrinsics);
    t.perception.stddev_maps = abs(&t.perception.stddev_maps);
    if !is_shipped_description(&t.table.description) {
        t.table.description = abs(&t.table.description);
    }
    if let ControllerText::File(f) = &t.devices.controller {
        t.devices.controller = ControllerText::File(abs(f));
    }
    if let Some(dir) = t.camera.source.strip_prefix("folder:") {
        t.camera.source = format!("folder:{}", abs(dir));
    }
    t
}

fn is_shipped_description(name: &str) -> bool {
    perception::objects::ALL
        .iter()
        .any(|(file, _)| file.strip_suffix(".toml") == Some(name))
}

pub(super) fn resolve(file: CellFileText, path: &Path) -> Result<Cell, CellFileError> {
    let c = Check { path };
    let text = file.clone();
    if file.name.is_empty() || file.name.len() > 64 {
        return c.fail("name", "must be 1 to 64 characters");
    }
    let home = c.pose("robot.home", &file.robot.home)?;

    let t = &file.table;
    let table = Table {
        robot_from_table: c.pose("table.robot_from_table", &t.robot_from_table)?,
        size_m: [
            c.positive("table.size_mm[0]", t.size_mm[0], MAX_SIZE_MM, "mm")? / 1e3,
            c.positive("table.size_mm[1]", t.size_mm[1], MAX_SIZE_MM, "mm")? / 1e3,
        ],
        thickness_m: c.positive("table.thickness_mm", t.thickness_mm, 500.0, "mm")? / 1e3,
        sigma_m: c.positive("table.sigma_mm", t.sigma_mm, 50.0, "mm")? / 1e3,
    };
    let (table_description, table_description_ref) = description(&c, &t.description)?;
    if table_description.kind != perception::description::Kind::Table {
        return c.fail(
            "table.description",
            format!("{table_description_ref} describes an object, not a table"),
        );
    }

    if file.containers.is_empty() {
        return c.fail("containers", "a cell needs at least one container");
    }
    let mut containers = Vec::new();
    for (k, ct) in file.containers.iter().enumerate() {
        let f = |name: &str| format!("containers[{k}].{name}");
        if ct.name.is_empty() || ct.name.len() > 32 {
            return c.fail(f("name"), "must be 1 to 32 characters");
        }
        if containers.iter().any(|o: &Container| o.name == ct.name) {
            return c.fail(f("name"), format!("{} is named twice", ct.name));
        }
        let [roll, pitch, yaw] = ct.robot_from_container.rpy_deg;
        let off_quarter = (yaw / 90.0 - (yaw / 90.0).round()).abs() * 90.0;
        if roll.abs() > 0.5 || pitch.abs() > 0.5 || off_quarter > 0.5 {
            return c.fail(
                f("robot_from_container.rpy_deg"),
                format!(
                    "{:?}: a container must stand upright and square with the robot's axes \
                     (roll and pitch 0, yaw a multiple of 90°)",
                    ct.robot_from_container.rpy_deg
                ),
            );
        }
        containers.push(Container {
            name: ct.name.clone(),
            robot_from_container: c.pose(&f("robot_from_container"), &ct.robot_from_container)?,
            inner_size_m: [
                c.positive(&f("inner_size_mm[0]"), ct.inner_size_mm[0], 2_000.0, "mm")? / 1e3,
                c.positive(&f("inner_size_mm[1]"), ct.inner_size_mm[1], 2_000.0, "mm")? / 1e3,
            ],
            height_m: c.positive(&f("height_mm"), ct.height_mm, 1_000.0, "mm")? / 1e3,
            wall_m: c.positive(&f("wall_mm"), ct.wall_mm, 100.0, "mm")? / 1e3,
        });
    }
    if let Some((k, reason)) = layout::container_overlap(&table, &containers) {
        return c.fail(format!("containers[{k}]"), reason);
    }

    let cam = &file.camera;
    let intrinsics_path = c.path_of(&cam.intrinsics);
    let intrinsics =
        perception::Camera::load(&intrinsics_path).map_err(|e| CellFileError::Field {
            path: path.display().to_string(),
            field: "camera.intrinsics".into(),
            reason: e.to_string(),
        })?;
    let mut sigma = [0.0; 6];
    for i in 0..3 {
        sigma[i] = c.positive(
            &format!("camera.flange_from_camera_sigma_mm[{i}]"),
            cam.flange_from_camera_sigma_mm[i],
            50.0,
            "mm",
        )? / 1e3;
        sigma[3 + i] = c
            .positive(
                &format!("camera.flange_from_camera_sigma_deg[{i}]"),
                cam.flange_from_camera_sigma_deg[i],
                10.0,
                "deg",
            )?
            .to_radians();
    }
    let source = match cam.source.split_once(':') {
        None if cam.source == "virtual" => CameraSource::Virtual,
        Some(("v4l2", dev)) if dev.starts_with("/dev/") => CameraSource::V4l2(dev.into()),
        Some(("folder", dir)) if !dir.is_empty() => CameraSource::Folder(c.path_of(dir)),
        _ => {
            return c.fail(
                "camera.source",
                format!(
                    "{:?} is not `virtual`, `v4l2:/dev/videoN` or `folder:DIR`",
                    cam.source
                ),
            );
        }
    };
    let camera = CameraSection {
        intrinsics_path,
        intrinsics,
        flange_from_camera: c.pose("camera.flange_from_camera", &cam.flange_from_camera)?,
        flange_from_camera_sigma: sigma,
        source,
    };

    let (controller_table, origin) = match &file.devices.controller {
        ControllerText::Inline(t) => (t.clone(), "devices.controller".to_owned()),
        ControllerText::File(name) => {
            let p = c.path_of(name);
            let text = read_bounded(&p).map_err(|e| CellFileError::Field {
                path: path.display().to_string(),
                field: "devices.controller".into(),
                reason: e.to_string(),
            })?;
            let table: toml::Table = toml::from_str(&text).map_err(|e| CellFileError::Parse {
                path: p.display().to_string(),
                message: e.to_string(),
            })?;
            (table, p.display().to_string())
        }
    };
    let controller_text = toml::to_string(&controller_table).unwrap_or_default();
    let controller = ControllerConfig::parse(&controller_text, &origin)
        .and_then(|cfg| cfg.resolve().map(|_| cfg))
        .map_err(|e| CellFileError::Field {
            path: path.display().to_string(),
            field: "devices.controller".into(),
            reason: e.to_string(),
        })?;
    if let Some(reason) = layout::home_outside_workspace(&home, &controller) {
        return c.fail("robot.home", reason);
    }

    let perception = PerceptionSection {
        stddev_maps: c.path_of(&file.perception.stddev_maps),
        frames_per_view: file.perception.frames_per_view,
    };
    if !(1..=16).contains(&perception.frames_per_view) {
        return c.fail(
            "perception.frames_per_view",
            format!("{} is outside 1..=16", perception.frames_per_view),
        );
    }
    if !perception.stddev_maps.is_file() {
        return c.fail(
            "perception.stddev_maps",
            format!("{} is not a file", perception.stddev_maps.display()),
        );
    }

    let tuning = tuning(&c, &file.supervisor, &controller)?;

    Ok(Cell {
        name: file.name,
        path: path.to_path_buf(),
        text,
        table,
        table_description,
        table_description_ref,
        containers,
        home,
        camera,
        controller_table,
        controller,
        perception,
        tuning,
    })
}

/// The `[supervisor]` section resolved into SI units, each value checked (the speeds and
/// heights against the controller's limits and the gripper model's range).
fn tuning(
    c: &Check,
    s: &SupervisorText,
    controller: &ControllerConfig,
) -> Result<Tuning, CellFileError> {
    let f = |name: &str| format!("supervisor.{name}");
    let mm = |name: &str, v: f64, lo: f64, hi: f64| Ok(c.range(&f(name), v, lo, hi, "mm")? / 1e3);
    let positive_mm = |name: &str, v: f64, hi: f64| Ok(c.positive(&f(name), v, hi, "mm")? / 1e3);
    let deg = |name: &str, v: f64, lo: f64, hi: f64| c.range(&f(name), v, lo, hi, "deg");
    let seconds = |name: &str, v: f64| c.positive(&f(name), v, 600.0, "s");
    let ratio = |name: &str, v: f64, lo: f64, hi: f64| {
        if v.is_finite() && (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            c.fail(f(name), format!("{v} is outside {lo}..={hi}"))
        }
    };
    let count = |name: &str, v: usize, lo: usize, hi: usize| {
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            c.fail(f(name), format!("{v} is outside {lo}..={hi}"))
        }
    };
    let max_speed = controller.limits.max_speed_mm_s;
    let max_approach = controller.limits.max_approach_speed_mm_s;
    let safe_height_mm = s.safe_height_mm;
    let jaw = controller.gripper.model.spec();
    let (jaw_lo, jaw_hi) = (
        f64::from(jaw.min_speed_m_s) * 1e3,
        f64::from(jaw.max_speed_m_s) * 1e3,
    );
    let mut unshown_view_elevations_deg = [0.0; 3];
    for (i, e) in s.unshown_view_elevations_deg.iter().enumerate() {
        unshown_view_elevations_deg[i] =
            deg(&format!("unshown_view_elevations_deg[{i}]"), *e, 10.0, 85.0)?;
    }
    let near = mm("seen_range_mm[0]", s.seen_range_mm[0], 10.0, 3_000.0)?;
    let far = mm(
        "seen_range_mm[1]",
        s.seen_range_mm[1],
        s.seen_range_mm[0],
        3_000.0,
    )?;
    if far <= near {
        return c.fail(
            f("seen_range_mm"),
            "the far end must be beyond the near one",
        );
    }
    Ok(Tuning {
        speed_m_s: c.positive(&f("speed_mm_s"), s.speed_mm_s, max_speed, "mm/s")? / 1e3,
        approach_speed_m_s: c.positive(
            &f("approach_speed_mm_s"),
            s.approach_speed_mm_s,
            max_approach,
            "mm/s",
        )? / 1e3,
        slow_speed_m_s: c.positive(
            &f("slow_speed_mm_s"),
            s.slow_speed_mm_s,
            s.approach_speed_mm_s.min(max_approach),
            "mm/s",
        )? / 1e3,
        standoff_m: mm("standoff_mm", s.standoff_mm, 20.0, 300.0)?,
        safe_height_m: mm(
            "safe_height_mm",
            safe_height_mm,
            100.0,
            controller.limits.workspace_max_mm[2],
        )?,
        centre_distance_m: mm("centre_distance_mm", s.centre_distance_mm, 150.0, 450.0)?,
        max_rounds: count("max_rounds", s.max_rounds, 1, 200)?,
        frame_time_s: c.range(&f("frame_time_s"), s.frame_time_s, 0.0, 10.0, "s")?,
        search_elevation_deg: deg("search_elevation_deg", s.search_elevation_deg, 10.0, 80.0)?,
        search_distance_m: mm("search_distance_mm", s.search_distance_mm, 200.0, 800.0)?,
        edge_view_distance_m: mm(
            "edge_view_distance_mm",
            s.edge_view_distance_mm,
            150.0,
            800.0,
        )?,
        edge_view_elevation_deg: deg(
            "edge_view_elevation_deg",
            s.edge_view_elevation_deg,
            0.0,
            60.0,
        )?,
        around_elevation_deg: deg("around_elevation_deg", s.around_elevation_deg, 0.0, 80.0)?,
        unshown_view_distance_m: mm(
            "unshown_view_distance_mm",
            s.unshown_view_distance_mm,
            150.0,
            800.0,
        )?,
        unshown_view_elevations_deg,
        unknown_top_m: mm("unknown_top_mm", s.unknown_top_mm, 10.0, safe_height_mm)?,
        min_view_hand_height_m: mm(
            "min_view_hand_height_mm",
            s.min_view_hand_height_mm,
            0.0,
            safe_height_mm,
        )?,
        seen_cone_deg: deg("seen_cone_deg", s.seen_cone_deg, 1.0, 89.0)?,
        seen_range_m: [near, far],
        seen_border_px: c.range(&f("seen_border_px"), s.seen_border_px, 0.0, 500.0, "px")?,
        unread_zoom: ratio("unread_zoom", s.unread_zoom, 1.0, 8.0)?,
        around_views: count("around_views", s.around_views, 0, 6)?,
        unshown_views_per_search: count(
            "unshown_views_per_search",
            s.unshown_views_per_search,
            0,
            50,
        )?,
        unshown_views_per_trial: count(
            "unshown_views_per_trial",
            s.unshown_views_per_trial,
            0,
            500,
        )?,
        unshown_min_marks: count("unshown_min_marks", s.unshown_min_marks, 1, 1_000)?,
        unshown_near_standoff_m: positive_mm(
            "unshown_near_standoff_mm",
            s.unshown_near_standoff_mm,
            1_000.0,
        )?,
        standoff_look_reuse_m: mm(
            "standoff_look_reuse_mm",
            s.standoff_look_reuse_mm,
            0.0,
            1_000.0,
        )?,
        max_recoveries: count("max_recoveries", s.max_recoveries, 0, 100)?,
        max_perception_restarts: if s.max_perception_restarts <= 20 {
            s.max_perception_restarts
        } else {
            return c.fail(
                f("max_perception_restarts"),
                format!("{} is outside 0..=20", s.max_perception_restarts),
            );
        },
        ready_timeout_s: seconds("ready_timeout_s", s.ready_timeout_s)?,
        gripper_timeout_s: seconds("gripper_timeout_s", s.gripper_timeout_s)?,
        capture_timeout_s: seconds("capture_timeout_s", s.capture_timeout_s)?,
        motion_timeout_factor: ratio("motion_timeout_factor", s.motion_timeout_factor, 1.0, 20.0)?,
        motion_timeout_extra_s: c.range(
            &f("motion_timeout_extra_s"),
            s.motion_timeout_extra_s,
            0.0,
            600.0,
            "s",
        )?,
        clearance_m: mm("clearance_mm", s.clearance_mm, 0.0, 50.0)?,
        standoff_sensor_margin_m: mm(
            "standoff_sensor_margin_mm",
            s.standoff_sensor_margin_mm,
            0.0,
            50.0,
        )?,
        watched_descent_speed_m_s: c.positive(
            &f("watched_descent_speed_mm_s"),
            s.watched_descent_speed_mm_s,
            max_approach,
            "mm/s",
        )? / 1e3,
        watched_descent_extra_m: mm(
            "watched_descent_extra_mm",
            s.watched_descent_extra_mm,
            0.0,
            200.0,
        )?,
        jaw_speed_m_s: c.range(
            &f("jaw_speed_mm_s"),
            s.jaw_speed_mm_s,
            jaw_lo,
            jaw_hi,
            "mm/s",
        )? / 1e3,
        drop_wall_gap_m: mm("drop_wall_gap_mm", s.drop_wall_gap_mm, 0.0, 100.0)?,
        drop_placed_gap_m: mm("drop_placed_gap_mm", s.drop_placed_gap_mm, 0.0, 100.0)?,
        drop_over_rim_m: mm("drop_over_rim_mm", s.drop_over_rim_mm, 0.0, 300.0)?,
        unread_column_half_m: positive_mm("unread_column_half_mm", s.unread_column_half_mm, 300.0)?,
    })
}

/// A shipped description by name, or a description file.
fn description(
    c: &Check,
    name: &str,
) -> Result<(perception::ObjectDescription, String), CellFileError> {
    if let Some((_, text)) = perception::objects::ALL
        .iter()
        .find(|(file, _)| file.strip_suffix(".toml") == Some(name))
    {
        let d = perception::ObjectDescription::from_toml_str(text).map_err(|e| {
            CellFileError::Field {
                path: c.path.display().to_string(),
                field: "table.description".into(),
                reason: e.to_string(),
            }
        })?;
        return Ok((d, name.to_owned()));
    }
    let p = c.path_of(name);
    if !p.is_file() {
        return c.fail(
            "table.description",
            format!(
                "{name} is neither a shipped description ({}) nor a file ({} does not exist)",
                perception::objects::ALL
                    .iter()
                    .map(|(f, _)| f.trim_end_matches(".toml"))
                    .collect::<Vec<_>>()
                    .join(", "),
                p.display()
            ),
        );
    }
    let d = perception::ObjectDescription::load(&p).map_err(|e| CellFileError::Field {
        path: c.path.display().to_string(),
        field: "table.description".into(),
        reason: e.to_string(),
    })?;
    Ok((d, p.display().to_string()))
}
