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

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorText {
    pub speed_mm_s: f64,
    pub approach_speed_mm_s: f64,
    pub slow_speed_mm_s: f64,
    pub standoff_mm: f64,
    pub safe_height_mm: f64,
    pub centre_distance_mm: f64,
    pub max_rounds: usize,
    pub frame_time_s: f64,
}

impl Default for SupervisorText {
    fn default() -> Self {
        let t = Tuning::default();
        SupervisorText {
            speed_mm_s: t.speed_m_s * 1e3,
            approach_speed_mm_s: t.approach_speed_m_s * 1e3,
            slow_speed_mm_s: t.slow_speed_m_s * 1e3,
            standoff_mm: t.standoff_m * 1e3,
            safe_height_mm: t.safe_height_m * 1e3,
            centre_distance_mm: t.centre_distance_m * 1e3,
            max_rounds: t.max_rounds,
            frame_time_s: t.frame_time_s,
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

    let s = &file.supervisor;
    let max_speed = controller.limits.max_speed_mm_s;
    let max_approach = controller.limits.max_approach_speed_mm_s;
    let tuning = Tuning {
        speed_m_s: c.positive("supervisor.speed_mm_s", s.speed_mm_s, max_speed, "mm/s")? / 1e3,
        approach_speed_m_s: c.positive(
            "supervisor.approach_speed_mm_s",
            s.approach_speed_mm_s,
            max_approach,
            "mm/s",
        )? / 1e3,
        slow_speed_m_s: c.positive(
            "supervisor.slow_speed_mm_s",
            s.slow_speed_mm_s,
            s.approach_speed_mm_s.min(max_approach),
            "mm/s",
        )? / 1e3,
        standoff_m: c.range("supervisor.standoff_mm", s.standoff_mm, 20.0, 300.0, "mm")? / 1e3,
        safe_height_m: c.range(
            "supervisor.safe_height_mm",
            s.safe_height_mm,
            100.0,
            controller.limits.workspace_max_mm[2],
            "mm",
        )? / 1e3,
        centre_distance_m: c.range(
            "supervisor.centre_distance_mm",
            s.centre_distance_mm,
            150.0,
            450.0,
            "mm",
        )? / 1e3,
        max_rounds: if (1..=200).contains(&s.max_rounds) {
            s.max_rounds
        } else {
            return c.fail(
                "supervisor.max_rounds",
                format!("{} is outside 1..=200", s.max_rounds),
            );
        },
        frame_time_s: c.range("supervisor.frame_time_s", s.frame_time_s, 0.0, 10.0, "s")?,
    };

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
