//! The scene file: TOML, human units at the edge (`_mm`, `_deg`), every table
//! `deny_unknown_fields`, every number checked with the field named in the error.
//!
//! ```toml
//! name = "demo"
//! [table]
//! robot_from_table = { translation_mm = [300, -300, 0], rpy_deg = [0, 0, 0] }
//! size_mm = [600, 600]
//! thickness_mm = 30
//! [[objects]]
//! name = "box"
//! storage = "bin-a"
//! box_size_mm = [60, 60, 120]
//! box_center_mm = [0, 0, 60]
//! robot_from_object = { translation_mm = [500, 0, 0] }
//! sigma_mm = [2, 2, 2]
//! sigma_deg = [1, 1, 1]
//! [[objects.candidates]]
//! name = "top"
//! object_from_hand = { translation_mm = [0, 0, 80], rpy_deg = [180, 0, 0] }
//! jaw_opening_mm = 90
//! ```
//!
//! Optional tables `[hand]`, `[[hand.sensors]]`, `[workspace]`, `[planner]` override the
//! defaults ([`HandModel::paper_like`], [`Workspace::default`], [`PlannerConfig::default`]);
//! `[[unseen]]` lists unseen-space boxes. Roll-pitch-yaw: `R = Rz(yaw) Ry(pitch) Rx(roll)`.

use nalgebra::{Matrix6, Unit, Vector3};
use serde::Deserialize;

use super::config::{PlannerConfig, Workspace};
use super::error::{SceneError, check_count, check_positive, check_range};
use super::frames::{Transform, transform_from_translation_rpy};
use super::hand::{HandModel, MAX_HAND_SENSORS, ProximitySensor, SensorMount};
use super::scene::{
    BoxShape, GraspCandidate, KnownObject, MAX_CANDIDATES, MAX_OBJECTS, MAX_UNSEEN, Scene, Table,
    UnseenRegion,
};
use super::uncertainty::diagonal_covariance;

/// Largest scene text accepted (bytes).
pub const MAX_SCENE_BYTES: usize = 1 << 20;

const MAX_TRANSLATION_MM: f64 = 20_000.0;
const MAX_ANGLE_DEG: f64 = 720.0;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseFile {
    translation_mm: [f64; 3],
    #[serde(default)]
    rpy_deg: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TableFile {
    robot_from_table: PoseFile,
    size_mm: [f64; 2],
    thickness_mm: f64,
    #[serde(default)]
    sigma_mm: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorFile {
    name: String,
    mount: SensorMount,
    #[serde(default)]
    offset_mm: [f64; 3],
    direction: [f64; 3],
    half_angle_deg: f64,
    range_mm: f64,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct HandFile {
    palm_mm: Option<[f64; 3]>,
    finger_mm: Option<[f64; 3]>,
    max_opening_mm: Option<f64>,
    clearance_mm: Option<f64>,
    sensors: Option<Vec<SensorFile>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct WorkspaceFile {
    reach_min_mm: Option<f64>,
    reach_max_mm: Option<f64>,
    z_min_mm: Option<f64>,
    z_max_mm: Option<f64>,
    max_tilt_deg: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlannerFile {
    sigma_multiplier: Option<f64>,
    target_sigma_multiplier: Option<f64>,
    standoff_mm: Option<f64>,
    approach_speed_mm_s: Option<f64>,
    slow_speed_mm_s: Option<f64>,
    trip_distance_mm: Option<f64>,
    min_trip_distance_mm: Option<f64>,
    sensor_margin_mm: Option<f64>,
    stop_latency_ms: Option<f64>,
    stop_decel_mm_s2: Option<f64>,
    max_blind_depth_mm: Option<f64>,
    overlap_threshold_mm: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CandidateFile {
    name: String,
    object_from_hand: PoseFile,
    jaw_opening_mm: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObjectFile {
    name: String,
    storage: String,
    box_size_mm: [f64; 3],
    #[serde(default)]
    box_center_mm: [f64; 3],
    robot_from_object: PoseFile,
    sigma_mm: Option<[f64; 3]>,
    sigma_deg: Option<[f64; 3]>,
    /// Row-major 6x6 in SI (m², m·rad, rad²), as perception publishes it.
    covariance_si: Option<Vec<f64>>,
    #[serde(default)]
    candidates: Vec<CandidateFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct UnseenFile {
    name: String,
    robot_from_region: PoseFile,
    size_mm: [f64; 3],
    #[serde(default)]
    center_mm: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    name: Option<String>,
    table: TableFile,
    hand: Option<HandFile>,
    workspace: Option<WorkspaceFile>,
    planner: Option<PlannerFile>,
    #[serde(default)]
    objects: Vec<ObjectFile>,
    #[serde(default)]
    unseen: Vec<UnseenFile>,
}

fn pose(field: &str, p: &PoseFile) -> Result<Transform, SceneError> {
    for (i, v) in p.translation_mm.iter().enumerate() {
        check_range(
            || format!("{field}.translation_mm[{i}]"),
            *v,
            -MAX_TRANSLATION_MM,
            MAX_TRANSLATION_MM,
            "mm",
        )?;
    }
    for (i, v) in p.rpy_deg.iter().enumerate() {
        check_range(
            || format!("{field}.rpy_deg[{i}]"),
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

fn sizes_mm<const N: usize>(
    field: &str,
    v: &[f64; N],
    max_mm: f64,
) -> Result<[f64; N], SceneError> {
    for (i, x) in v.iter().enumerate() {
        check_positive(|| format!("{field}[{i}]"), *x, max_mm, "mm")?;
    }
    Ok(v.map(|x| x / 1000.0))
}

fn offsets_mm(field: &str, v: &[f64; 3], max_mm: f64) -> Result<Vector3<f64>, SceneError> {
    for (i, x) in v.iter().enumerate() {
        check_range(|| format!("{field}[{i}]"), *x, -max_mm, max_mm, "mm")?;
    }
    Ok(Vector3::new(v[0], v[1], v[2]) / 1000.0)
}

fn opt_mm(
    field: &str,
    v: Option<f64>,
    lo: f64,
    hi: f64,
    default_m: f64,
) -> Result<f64, SceneError> {
    match v {
        None => Ok(default_m),
        Some(x) => {
            check_range(|| field.to_string(), x, lo, hi, "mm")?;
            Ok(x / 1000.0)
        }
    }
}

fn covariance(i: usize, o: &ObjectFile) -> Result<Matrix6<f64>, SceneError> {
    let f = |name: &str| format!("objects[{i}].{name}");
    if let Some(c) = &o.covariance_si {
        if o.sigma_mm.is_some() || o.sigma_deg.is_some() {
            return Err(SceneError::invalid(
                f("covariance_si"),
                "give either covariance_si or sigma_mm/sigma_deg, not both",
            ));
        }
        if c.len() != 36 {
            return Err(SceneError::invalid(
                f("covariance_si"),
                format!("{} numbers; a 6x6 row-major matrix has 36", c.len()),
            ));
        }
        if let Some(k) = c.iter().position(|v| !v.is_finite()) {
            return Err(SceneError::invalid(
                format!("objects[{i}].covariance_si[{k}]"),
                "not a finite number",
            ));
        }
        return Ok(Matrix6::from_row_slice(c));
    }
    let sp = o.sigma_mm.unwrap_or([0.0; 3]);
    let sr = o.sigma_deg.unwrap_or([0.0; 3]);
    for (k, v) in sp.iter().enumerate() {
        check_range(
            || format!("objects[{i}].sigma_mm[{k}]"),
            *v,
            0.0,
            1000.0,
            "mm",
        )?;
    }
    for (k, v) in sr.iter().enumerate() {
        check_range(
            || format!("objects[{i}].sigma_deg[{k}]"),
            *v,
            0.0,
            180.0,
            "deg",
        )?;
    }
    Ok(diagonal_covariance(
        sp.map(|v| v / 1000.0),
        sr.map(f64::to_radians),
    ))
}

fn hand(file: Option<HandFile>) -> Result<HandModel, SceneError> {
    let mut hand = HandModel::paper_like();
    let Some(h) = file else { return Ok(hand) };
    if let Some(p) = h.palm_mm {
        hand.palm_size_m = Vector3::from(sizes_mm("hand.palm_mm", &p, 500.0)?);
    }
    if let Some(f) = h.finger_mm {
        hand.finger_size_m = Vector3::from(sizes_mm("hand.finger_mm", &f, 500.0)?);
    }
    if let Some(m) = h.max_opening_mm {
        check_positive(|| "hand.max_opening_mm".into(), m, 500.0, "mm")?;
        hand.max_opening_m = m / 1000.0;
    }
    hand.clearance_m = opt_mm(
        "hand.clearance_mm",
        h.clearance_mm,
        0.0,
        50.0,
        hand.clearance_m,
    )?;
    if let Some(sensors) = h.sensors {
        check_count(|| "hand.sensors".into(), sensors.len(), MAX_HAND_SENSORS)?;
        hand.sensors = sensors
            .into_iter()
            .enumerate()
            .map(|(i, s)| {
                let f = |name: &str| format!("hand.sensors[{i}].{name}");
                let offset = offsets_mm(&f("offset_mm"), &s.offset_mm, 200.0)?;
                let d = Vector3::from(s.direction);
                if !d.iter().all(|v| v.is_finite()) || d.norm() < 1e-9 || d.norm() > 1e9 {
                    return Err(SceneError::invalid(
                        f("direction"),
                        "must be a finite, non-zero vector",
                    ));
                }
                check_positive(|| f("half_angle_deg"), s.half_angle_deg, 80.0, "deg")?;
                check_positive(|| f("range_mm"), s.range_mm, 2000.0, "mm")?;
                Ok(ProximitySensor {
                    name: s.name,
                    mount: s.mount,
                    offset_m: offset,
                    direction: Unit::new_normalize(d),
                    half_angle_rad: s.half_angle_deg.to_radians(),
                    range_m: s.range_mm / 1000.0,
                })
            })
            .collect::<Result<_, _>>()?;
    }
    Ok(hand)
}

fn workspace(file: Option<WorkspaceFile>) -> Result<Workspace, SceneError> {
    let mut ws = Workspace::default();
    let Some(w) = file else { return Ok(ws) };
    ws.reach_min_m = opt_mm(
        "workspace.reach_min_mm",
        w.reach_min_mm,
        0.0,
        5000.0,
        ws.reach_min_m,
    )?;
    ws.reach_max_m = opt_mm(
        "workspace.reach_max_mm",
        w.reach_max_mm,
        0.0,
        5000.0,
        ws.reach_max_m,
    )?;
    ws.z_min_m = opt_mm(
        "workspace.z_min_mm",
        w.z_min_mm,
        -5000.0,
        5000.0,
        ws.z_min_m,
    )?;
    ws.z_max_m = opt_mm(
        "workspace.z_max_mm",
        w.z_max_mm,
        -5000.0,
        5000.0,
        ws.z_max_m,
    )?;
    if let Some(t) = w.max_tilt_deg {
        check_range(|| "workspace.max_tilt_deg".into(), t, 0.0, 180.0, "deg")?;
        ws.max_tilt_rad = t.to_radians();
    }
    Ok(ws)
}

fn planner(file: Option<PlannerFile>) -> Result<PlannerConfig, SceneError> {
    let mut c = PlannerConfig::default();
    let Some(p) = file else { return Ok(c) };
    if let Some(k) = p.sigma_multiplier {
        check_range(|| "planner.sigma_multiplier".into(), k, 0.0, 10.0, "")?;
        c.sigma_multiplier = k;
    }
    if let Some(k) = p.target_sigma_multiplier {
        check_range(
            || "planner.target_sigma_multiplier".into(),
            k,
            0.0,
            10.0,
            "",
        )?;
        c.target_sigma_multiplier = k;
    }
    c.standoff_m = opt_mm(
        "planner.standoff_mm",
        p.standoff_mm,
        1.0,
        1000.0,
        c.standoff_m,
    )?;
    c.approach_speed_m_s = opt_mm(
        "planner.approach_speed_mm_s",
        p.approach_speed_mm_s,
        0.1,
        2000.0,
        c.approach_speed_m_s,
    )?;
    c.slow_speed_m_s = opt_mm(
        "planner.slow_speed_mm_s",
        p.slow_speed_mm_s,
        0.1,
        2000.0,
        c.slow_speed_m_s,
    )?;
    c.trip_distance_m = opt_mm(
        "planner.trip_distance_mm",
        p.trip_distance_mm,
        0.1,
        2000.0,
        c.trip_distance_m,
    )?;
    c.min_trip_distance_m = opt_mm(
        "planner.min_trip_distance_mm",
        p.min_trip_distance_mm,
        0.1,
        2000.0,
        c.min_trip_distance_m,
    )?;
    c.sensor_margin_m = opt_mm(
        "planner.sensor_margin_mm",
        p.sensor_margin_mm,
        0.0,
        100.0,
        c.sensor_margin_m,
    )?;
    if let Some(ms) = p.stop_latency_ms {
        check_range(|| "planner.stop_latency_ms".into(), ms, 0.0, 1000.0, "ms")?;
        c.stop_latency_s = ms / 1000.0;
    }
    c.stop_decel_m_s2 = opt_mm(
        "planner.stop_decel_mm_s2",
        p.stop_decel_mm_s2,
        1.0,
        100_000.0,
        c.stop_decel_m_s2,
    )?;
    c.max_blind_depth_m = opt_mm(
        "planner.max_blind_depth_mm",
        p.max_blind_depth_mm,
        0.0,
        1000.0,
        c.max_blind_depth_m,
    )?;
    if let Some(t) = p.overlap_threshold_mm {
        check_range(
            || "planner.overlap_threshold_mm".into(),
            t,
            0.0,
            2000.0,
            "mm",
        )?;
        c.overlap_threshold_m = Some(t / 1000.0);
    }
    Ok(c)
}

/// Parses and validates a scene file.
///
/// # Errors
/// Too large, not TOML, an unknown field, a number out of range or not finite, too many
/// entries: the error names the field.
pub fn parse_scene(text: &str) -> Result<Scene, SceneError> {
    if text.len() > MAX_SCENE_BYTES {
        return Err(SceneError::TooLarge {
            size: text.len(),
            max: MAX_SCENE_BYTES,
        });
    }
    let file: SceneFile = toml::from_str(text)?;
    check_count(|| "objects".into(), file.objects.len(), MAX_OBJECTS)?;
    check_count(|| "unseen".into(), file.unseen.len(), MAX_UNSEEN)?;

    let table = Table {
        robot_from_table: pose("table.robot_from_table", &file.table.robot_from_table)?,
        size_m: sizes_mm("table.size_mm", &file.table.size_mm, 10_000.0)?,
        thickness_m: {
            check_positive(
                || "table.thickness_mm".into(),
                file.table.thickness_mm,
                1000.0,
                "mm",
            )?;
            file.table.thickness_mm / 1000.0
        },
        sigma_m: {
            check_range(
                || "table.sigma_mm".into(),
                file.table.sigma_mm,
                0.0,
                100.0,
                "mm",
            )?;
            file.table.sigma_mm / 1000.0
        },
    };

    let mut objects = Vec::with_capacity(file.objects.len());
    for (i, o) in file.objects.iter().enumerate() {
        check_count(
            || format!("objects[{i}].candidates"),
            o.candidates.len(),
            MAX_CANDIDATES,
        )?;
        let mut candidates = Vec::with_capacity(o.candidates.len());
        for (k, c) in o.candidates.iter().enumerate() {
            let f = format!("objects[{i}].candidates[{k}]");
            check_range(
                || format!("{f}.jaw_opening_mm"),
                c.jaw_opening_mm,
                0.0,
                1000.0,
                "mm",
            )?;
            candidates.push(GraspCandidate {
                name: c.name.clone(),
                object_from_hand: pose(&format!("{f}.object_from_hand"), &c.object_from_hand)?,
                jaw_opening_m: c.jaw_opening_mm / 1000.0,
            });
        }
        let size = sizes_mm(&format!("objects[{i}].box_size_mm"), &o.box_size_mm, 2000.0)?;
        objects.push(KnownObject {
            name: o.name.clone(),
            storage: o.storage.clone(),
            shape: BoxShape {
                center_m: offsets_mm(
                    &format!("objects[{i}].box_center_mm"),
                    &o.box_center_mm,
                    2000.0,
                )?,
                half_extents_m: Vector3::from(size) / 2.0,
            },
            robot_from_object: pose(
                &format!("objects[{i}].robot_from_object"),
                &o.robot_from_object,
            )?,
            covariance: covariance(i, o)?,
            candidates,
        });
    }

    let mut unseen = Vec::with_capacity(file.unseen.len());
    for (i, u) in file.unseen.iter().enumerate() {
        let size = sizes_mm(&format!("unseen[{i}].size_mm"), &u.size_mm, 10_000.0)?;
        unseen.push(UnseenRegion {
            name: u.name.clone(),
            robot_from_region: pose(
                &format!("unseen[{i}].robot_from_region"),
                &u.robot_from_region,
            )?,
            shape: BoxShape {
                center_m: offsets_mm(&format!("unseen[{i}].center_mm"), &u.center_mm, 2000.0)?,
                half_extents_m: Vector3::from(size) / 2.0,
            },
        });
    }

    let scene = Scene {
        name: file.name.unwrap_or_else(|| "scene".to_string()),
        table,
        objects,
        unseen,
        hand: hand(file.hand)?,
        workspace: workspace(file.workspace)?,
        config: planner(file.planner)?,
    };
    scene.validate()?;
    Ok(scene)
}
