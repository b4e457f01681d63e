//! `cell bench fusion [--json]`: Monte Carlo of the object-pose fusion on the paper's scene.
//!
//! Method. Each seeded trial places the paper's three objects (500 ml bottle, 250 ml juice
//! pack, flashlight lying down) close together on the table in front of the robot, each
//! shifted by up to ±20 mm and turned to a uniformly random yaw. The search looks from six
//! viewpoints (front, front-left, front-right, left, right, above); every mark that faces a viewpoint
//! within 60° and is not hidden behind another object's box is then measured the way the
//! cell does it: the camera moves to 200–300 mm from the mark along the viewpoint's line of
//! sight with the mark in the image centre, and reads it (`--frames` frames, averaged).
//!
//! With the default `--source camera` every reading is a frame rendered by the virtual hand
//! camera (the mark's own printed raster, planar or wrapped on its cylinder, blur, noise,
//! light, white balance: [`crate::calibrate_stddev::operating_effects`]) and read by the
//! real [`MarkReader`]; the ground truth is exact. With `--source synthetic` the readings are
//! drawn instead from the StdDev maps' own noise model (Gaussian, the map covariance): a
//! check of the fusion under its own assumptions, not of the cell.
//!
//! The camera pose at exposure carries an arm error (per exposure, `--arm-sigma-mm`) and a
//! hand-eye calibration error (one per trial, `--hand-eye-sigma-mm`, `--hand-eye-sigma-deg`);
//! both are in the covariance the propagation is given. Per object, four estimates from the
//! same observations: the best single mark (smallest predicted position variance), the
//! unweighted mean, method (a) (paper Eq. 1, WLS per component) and method (b) (SE(3) with
//! full covariances and the χ² gate). Then one observation of one object (one with ≥ 3
//! observations) is corrupted by 30 mm in a random direction and method (b) is run again:
//! the outlier rejection rate is the fraction of trials where the gate rejected it.

use crate::bench_perception::bench_camera;
use crate::calibrate_stddev::operating_effects;
use crate::camera::{MarkTexture, Scene, SceneMark, Shape, VirtualCamera, random_plain_colour};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use perception::description::Surface;
use perception::geometry::{Pose, look_at, pose_error};
use perception::mark::MarkDesign;
use perception::payload::MarkPayload;
use perception::reliability::averaging::average_poses;
use perception::reliability::fusion::{
    DEFAULT_GATE_CHI2, ObjectObservation, best_single, fuse_se3, fuse_wls, unweighted_mean,
};
use perception::reliability::propagation::{Cov6, UncertainPose, perturb};
use perception::reliability::stddev_map::from_reader_order;
use perception::reliability::{CameraAtExposure, MarkMeasurement, StdDevMaps, propagate_mark};
use perception::{MarkReader, ObjectDescription, ReaderConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;

/// Where the readings come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Source {
    /// Frames rendered by the virtual hand camera, read by the real mark reader.
    Camera,
    /// Drawn from the StdDev maps' Gaussian noise model (no images).
    Synthetic,
}

/// `cell bench fusion`
#[derive(Debug, Clone, clap::Args)]
pub struct BenchFusionArgs {
    /// Print one JSON object instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Seeded trials.
    #[arg(long, default_value_t = 1000)]
    pub trials: usize,
    /// Seed of the whole run.
    #[arg(long, default_value_t = 2003)]
    pub seed: u64,
    /// Where readings come from.
    #[arg(long, value_enum, default_value_t = Source::Camera)]
    pub source: Source,
    /// Frames read and averaged per observation.
    #[arg(long, default_value_t = 1)]
    pub frames: u32,
    /// StdDev maps file (default: the shipped maps).
    #[arg(long)]
    pub maps: Option<PathBuf>,
    /// Arm position error per exposure, mm (σ per axis; rotation σ = this / 200 mm). The
    /// default 0 is the virtual cell as it is: its arm reports its exact pose.
    #[arg(long, default_value_t = 0.0)]
    pub arm_sigma_mm: f64,
    /// Hand-eye calibration position error, mm (σ per axis, one draw per trial, fixed in
    /// the flange frame). Default 0: the virtual cell has no hand-eye calibration to get
    /// wrong; 0.1 mm / 0.02° is a good real calibration.
    #[arg(long, default_value_t = 0.0)]
    pub hand_eye_sigma_mm: f64,
    /// Hand-eye calibration rotation error, degrees (σ per axis, one draw per trial).
    #[arg(long, default_value_t = 0.0)]
    pub hand_eye_sigma_deg: f64,
    /// χ² gate of method (b).
    #[arg(long, default_value_t = DEFAULT_GATE_CHI2)]
    pub gate_chi2: f64,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Use only the maps for the camera-frame covariance (the paper's model), not the maps
    /// shaped by the reader's own first-order covariance.
    #[arg(long)]
    pub maps_only: bool,
}

impl Default for BenchFusionArgs {
    fn default() -> Self {
        BenchFusionArgs {
            json: false,
            trials: 1000,
            seed: 2003,
            source: Source::Camera,
            frames: 1,
            maps: None,
            arm_sigma_mm: 0.0,
            hand_eye_sigma_mm: 0.0,
            hand_eye_sigma_deg: 0.0,
            gate_chi2: DEFAULT_GATE_CHI2,
            threads: 0,
            maps_only: false,
        }
    }
}

/// One mark of a scene object, ready to render.
struct BenchMark {
    index: u32,
    texture: Arc<MarkTexture>,
    shape: Shape,
    size_m: f64,
    object_from_mark: Pose,
}

/// A scene object.
struct BenchObject {
    name: String,
    shape: perception::description::BoxShape,
    marks: Vec<BenchMark>,
    /// Nominal position on the table (robot frame), metres.
    nominal_xy: [f64; 2],
}

fn load_objects() -> anyhow::Result<Vec<BenchObject>> {
    let specs = [
        (perception::objects::BOTTLE_500ML, [0.50, 0.07]),
        (perception::objects::JUICE_250ML, [0.50, -0.06]),
        (perception::objects::FLASHLIGHT, [0.63, 0.0]),
    ];
    let mut out = Vec::new();
    for (text, xy) in specs {
        let d = ObjectDescription::from_toml_str(text)?;
        let mut marks = Vec::new();
        for (i, m) in d.marks.iter().enumerate() {
            let p = MarkPayload::from_description(&d, i)?;
            let design = MarkDesign::new(&p)?;
            let shape = match m.surface {
                Surface::Plane => Shape::Plane,
                Surface::Cylinder { radius_m } => Shape::Cylinder { radius_m },
            };
            marks.push(BenchMark {
                index: u32::try_from(i)?,
                texture: Arc::new(MarkTexture::from_design(&design, 300.0)),
                shape,
                size_m: m.size_m,
                object_from_mark: m.object_from_mark,
            });
        }
        out.push(BenchObject {
            name: d.name.clone(),
            shape: d.shape,
            marks,
            nominal_xy: xy,
        });
    }
    Ok(out)
}

/// The search viewpoints, robot frame, looking at the scene centre: front, front-left,
/// front-right, left, right (each about 45° down) and one from above.
fn viewpoints() -> [Vector3<f64>; 6] {
    let c = Vector3::new(0.55, 0.0, 0.06);
    [
        c + Vector3::new(-0.32, 0.0, 0.22),
        c + Vector3::new(-0.20, 0.28, 0.22),
        c + Vector3::new(-0.20, -0.28, 0.22),
        c + Vector3::new(0.05, 0.34, 0.20),
        c + Vector3::new(0.05, -0.34, 0.20),
        c + Vector3::new(-0.08, 0.0, 0.36),
    ]
}

/// Does the segment a→b pass through the box `shape` of an object at `robot_from_object`?
fn segment_hits_box(
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    robot_from_object: &Pose,
    shape: &perception::description::BoxShape,
) -> bool {
    let inv = robot_from_object.inverse();
    let pa = inv * Point3::from(*a);
    let pb = inv * Point3::from(*b);
    let d = pb - pa;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if pa[k] < shape.min[k] || pa[k] > shape.max[k] {
                return false;
            }
            continue;
        }
        let (mut ta, mut tb) = ((shape.min[k] - pa[k]) / d[k], (shape.max[k] - pa[k]) / d[k]);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 > t1 {
            return false;
        }
    }
    true
}

fn gaussian6(rng: &mut StdRng, sigmas: [f64; 6]) -> Vector6<f64> {
    Vector6::from_fn(|k, _| {
        let z: f64 = StandardNormal.sample(rng);
        z * sigmas[k]
    })
}

/// Errors of one object in one trial.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct ObjectErrors {
    /// Observations available.
    pub observations: usize,
    /// (mm, deg) per method; `None` when the method gave no estimate.
    pub best_single: Option<(f64, f64)>,
    /// Unweighted mean.
    pub mean: Option<(f64, f64)>,
    /// Method (a).
    pub wls: Option<(f64, f64)>,
    /// Method (b).
    pub se3: Option<(f64, f64)>,
    /// Good observations method (b) rejected (clean run).
    pub se3_false_rejections: usize,
    /// Frames of this object's marks attempted / read.
    pub frames_attempted: usize,
    /// See `frames_attempted`.
    pub frames_read: usize,
}

/// One trial's outcome.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrialOutcome {
    /// Per object, in scene order.
    pub objects: Vec<ObjectErrors>,
    /// Whether a corrupted observation was injected (needs an object with ≥ 3).
    pub outlier_injected: bool,
    /// Whether method (b) rejected it.
    pub outlier_rejected: bool,
    /// Readings attempted / read.
    pub readings_attempted: usize,
    /// See `readings_attempted`.
    pub readings_ok: usize,
    /// Per observation: prediction against truth (for the diagnostics).
    #[serde(skip)]
    pub diag: Vec<ObsDiag>,
}

/// One observation's predicted uncertainty against its actual error (diagnostics).
#[derive(Debug, Clone, Copy)]
pub struct ObsDiag {
    /// Object index in scene order.
    pub object: usize,
    /// Mark index.
    pub mark: u32,
    /// Wrapped on a cylinder.
    pub cylinder: bool,
    /// Distance, m, and the facing angles rx, ry, rz, rad.
    pub view: [f64; 4],
    /// Camera-frame error (read ⊟ truth) in facing axes, m / rad.
    pub cam_err: [f64; 6],
    /// Camera-frame predicted σ in facing axes (diagonal), m / rad.
    pub cam_sigma: [f64; 6],
    /// Object error in robot axes: translation (m) and roll-pitch-yaw difference (rad).
    pub obj_err: [f64; 6],
    /// Predicted σ of the same components (diagonal of the propagated covariance).
    pub obj_sigma: [f64; 6],
}

struct Context {
    objects: Vec<BenchObject>,
    maps: StdDevMaps,
    vc: VirtualCamera,
    reader: MarkReader,
    args: BenchFusionArgs,
}

fn diagnose(
    object: usize,
    m: &BenchMark,
    truth_cfm: &Pose,
    read_cfm: &Pose,
    prop: &perception::reliability::PropagatedMark,
    truth_object: &Pose,
) -> ObsDiag {
    use perception::reliability::propagation::{
        covariance_to_rpy, difference, rotate_covariance, rpy,
    };
    let view = &prop.camera.view;
    let f = UnitQuaternion::from_rotation_matrix(&view.facing_from_camera);
    let e = difference(read_cfm, truth_cfm);
    let et = f * Vector3::new(e[0], e[1], e[2]);
    let er = f * Vector3::new(e[3], e[4], e[5]);
    let c = rotate_covariance(&f, &prop.camera.camera_covariance);
    let o = &prop.observation;
    let dt = o.robot_from_object.translation.vector - truth_object.translation.vector;
    let a = rpy(&o.robot_from_object.rotation);
    let b = rpy(&truth_object.rotation);
    let w = perception::reliability::fusion::wrap_angle;
    let co = covariance_to_rpy(&o.robot_from_object, &o.covariance).unwrap_or(o.covariance);
    ObsDiag {
        object,
        mark: m.index,
        cylinder: matches!(m.shape, Shape::Cylinder { .. }),
        view: [view.distance_m, view.rx_rad, view.ry_rad, view.rz_rad],
        cam_err: [et.x, et.y, et.z, er.x, er.y, er.z],
        cam_sigma: std::array::from_fn(|k| c[(k, k)].sqrt()),
        obj_err: [dt.x, dt.y, dt.z, w(a.x - b.x), w(a.y - b.y), w(a.z - b.z)],
        obj_sigma: std::array::from_fn(|k| co[(k, k)].sqrt()),
    }
}

/// Write the per-observation diagnostics as CSV (one row per observation).
pub fn write_diag_csv(outcomes: &[TrialOutcome], path: &std::path::Path) -> std::io::Result<()> {
    use std::io::Write;
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        f,
        "trial,object,mark,cylinder,d,rx,ry,rz,ce0,ce1,ce2,ce3,ce4,ce5,cs0,cs1,cs2,cs3,cs4,cs5,oe0,oe1,oe2,oe3,oe4,oe5,os0,os1,os2,os3,os4,os5"
    )?;
    for (t, o) in outcomes.iter().enumerate() {
        for d in &o.diag {
            let mut row = format!("{t},{},{},{}", d.object, d.mark, u8::from(d.cylinder));
            for v in d
                .view
                .iter()
                .chain(&d.cam_err)
                .chain(&d.cam_sigma)
                .chain(&d.obj_err)
                .chain(&d.obj_sigma)
            {
                row.push_str(&format!(",{v:.6e}"));
            }
            writeln!(f, "{row}")?;
        }
    }
    Ok(())
}

fn err_of(est: &Pose, truth: &Pose) -> (f64, f64) {
    let (t, r) = pose_error(est, truth);
    (t * 1e3, r.to_degrees())
}

fn run_trial(ctx: &Context, trial: usize) -> TrialOutcome {
    let a = &ctx.args;
    let mut rng = StdRng::seed_from_u64(
        a.seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(trial as u64),
    );
    // Scene.
    let truths: Vec<Pose> = ctx
        .objects
        .iter()
        .map(|o| {
            let x = o.nominal_xy[0] + rng.random_range(-0.02..0.02);
            let y = o.nominal_xy[1] + rng.random_range(-0.02..0.02);
            let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            Pose::from_parts(
                Translation3::new(x, y, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            )
        })
        .collect();
    let he_r = a.hand_eye_sigma_deg.to_radians();
    let he_t = a.hand_eye_sigma_mm * 1e-3;
    let arm_t = a.arm_sigma_mm * 1e-3;
    let arm_r = arm_t / 0.2;
    let hand_eye_error = gaussian6(&mut rng, [he_t, he_t, he_t, he_r, he_r, he_r]);
    let arm_cov = Cov6::from_diagonal(&Vector6::new(
        arm_t * arm_t,
        arm_t * arm_t,
        arm_t * arm_t,
        arm_r * arm_r,
        arm_r * arm_r,
        arm_r * arm_r,
    ));
    let hand_eye_cov = Cov6::from_diagonal(&Vector6::new(
        he_t * he_t,
        he_t * he_t,
        he_t * he_t,
        he_r * he_r,
        he_r * he_r,
        he_r * he_r,
    ));
    let mut out = TrialOutcome::default();
    let mut per_object: Vec<Vec<ObjectObservation>> = vec![Vec::new(); ctx.objects.len()];
    let mut frames_of: Vec<(usize, usize)> = vec![(0, 0); ctx.objects.len()];
    for (view_index, eye) in viewpoints().iter().enumerate() {
        for (oi, obj) in ctx.objects.iter().enumerate() {
            for m in &obj.marks {
                let robot_from_mark = truths[oi] * m.object_from_mark;
                let centre = robot_from_mark.translation.vector;
                let normal = robot_from_mark.rotation * Vector3::z();
                let to_eye = (eye - centre).normalize();
                if normal.dot(&to_eye) < 60f64.to_radians().cos() {
                    continue;
                }
                let hidden = ctx.objects.iter().enumerate().any(|(k, other)| {
                    k != oi
                        && segment_hits_box(
                            &(centre + to_eye * 0.004),
                            eye,
                            &truths[k],
                            &other.shape,
                        )
                });
                if hidden {
                    continue;
                }
                // Centre on the mark at 200–300 mm along the viewpoint's line of sight.
                let d = rng.random_range(0.20..0.30);
                let robot_from_camera = look_at(&(centre + to_eye * d), &centre);
                let camera_from_mark = robot_from_camera.inverse() * robot_from_mark;
                let frame_seeds: Vec<u64> = (0..a.frames.max(1)).map(|_| rng.random()).collect();
                let body: [u8; 3] = random_plain_colour(&mut rng);
                out.readings_attempted += frame_seeds.len();
                let readings: Vec<(Pose, Option<Cov6>)> = match a.source {
                    Source::Camera => {
                        let sm = SceneMark {
                            texture: m.texture.clone(),
                            camera_from_mark,
                            shape: m.shape,
                            body_colour: body,
                            body_half_m: m.size_m * 0.8,
                        };
                        frame_seeds
                            .iter()
                            .filter_map(|s| {
                                let mut r = StdRng::seed_from_u64(*s);
                                let scene = Scene {
                                    marks: vec![sm.clone()],
                                    occluders: Vec::new(),
                                    effects: operating_effects(&mut r),
                                    seed: r.random(),
                                };
                                let frame = ctx.vc.render(&scene);
                                let res = ctx.reader.read(&frame.image);
                                // Identity from the payload: the mark we centred on.
                                res.marks
                                    .iter()
                                    .find(|o| {
                                        o.payload.name == obj.name
                                            && u32::from(o.payload.mark_index) == m.index
                                    })
                                    .map(|o| {
                                        (o.camera_from_mark, Some(from_reader_order(&o.covariance)))
                                    })
                            })
                            .collect()
                    }
                    Source::Synthetic => {
                        let c = ctx.maps.camera_covariance(&camera_from_mark, m.size_m, 1);
                        match c.camera_covariance.cholesky() {
                            Some(l) => {
                                let l = l.l();
                                frame_seeds
                                    .iter()
                                    .map(|s| {
                                        let mut r = StdRng::seed_from_u64(*s);
                                        let z = gaussian6(&mut r, [1.0; 6]);
                                        (perturb(&camera_from_mark, &(l * z)), None)
                                    })
                                    .collect()
                            }
                            None => Vec::new(),
                        }
                    }
                };
                out.readings_ok += readings.len();
                frames_of[oi].0 += frame_seeds.len();
                frames_of[oi].1 += readings.len();
                let poses: Vec<Pose> = readings.iter().map(|r| r.0).collect();
                let fits: Vec<Cov6> = readings.iter().filter_map(|r| r.1).collect();
                let fit_covariance =
                    (!a.maps_only && !fits.is_empty() && fits.len() == readings.len())
                        .then(|| fits.iter().sum::<Cov6>() / fits.len() as f64);
                let Ok(avg) = average_poses(&poses) else {
                    continue;
                };
                // The pose the cell believes the camera had: hand-eye bias + arm noise.
                let arm_error = gaussian6(&mut rng, [arm_t, arm_t, arm_t, arm_r, arm_r, arm_r]);
                // The hand-eye error is fixed in the flange frame, so seen from the robot it
                // turns with the camera from view to view. True flange pose such that flange · (true hand-eye) = the camera pose; the
                // cell believes the flange pose with arm noise and the hand-eye estimate.
                let true_flange_from_camera = perturb(&Pose::identity(), &hand_eye_error);
                let true_flange = robot_from_camera * true_flange_from_camera.inverse();
                let camera = CameraAtExposure {
                    robot_from_flange: UncertainPose {
                        pose: perturb(&true_flange, &arm_error),
                        covariance: arm_cov,
                    },
                    flange_from_camera: UncertainPose {
                        pose: Pose::identity(),
                        covariance: hand_eye_cov,
                    },
                };
                let meas = MarkMeasurement {
                    mark_index: m.index,
                    view_index: u32::try_from(view_index).unwrap_or(u32::MAX),
                    camera_from_mark: avg.pose,
                    frames: u32::try_from(avg.samples).unwrap_or(1),
                    mark_size_m: m.size_m,
                    object_from_mark: m.object_from_mark,
                    scatter_of_mean: (avg.samples > 2).then_some(avg.covariance_of_mean),
                    fit_covariance,
                };
                let prop = propagate_mark(&ctx.maps, &camera, &meas);
                out.diag.push(diagnose(
                    oi,
                    m,
                    &camera_from_mark,
                    &avg.pose,
                    &prop,
                    &truths[oi],
                ));
                per_object[oi].push(prop.observation);
            }
        }
    }
    for (oi, obs) in per_object.iter().enumerate() {
        let truth = &truths[oi];
        let mut e = ObjectErrors {
            observations: obs.len(),
            frames_attempted: frames_of[oi].0,
            frames_read: frames_of[oi].1,
            ..ObjectErrors::default()
        };
        if !obs.is_empty() {
            e.best_single = best_single(obs).map(|k| err_of(&obs[k].robot_from_object, truth));
            e.mean = unweighted_mean(obs).map(|p| err_of(&p, truth));
            e.wls = fuse_wls(obs)
                .ok()
                .map(|f| err_of(&f.robot_from_object, truth));
            match fuse_se3(obs, a.gate_chi2, 50) {
                Ok(f) => {
                    e.se3 = Some(err_of(&f.robot_from_object, truth));
                    e.se3_false_rejections = f.rejected.len();
                }
                Err(perception::reliability::FusionError::NoneUsable(r)) => {
                    e.se3_false_rejections = r.len();
                }
                Err(_) => {}
            }
        }
        out.objects.push(e);
    }
    // Outlier: one observation of an object with ≥ 3, off by 30 mm.
    let candidates: Vec<usize> = (0..per_object.len())
        .filter(|&k| per_object[k].len() >= 3)
        .collect();
    if !candidates.is_empty() {
        let oi = candidates[trial % candidates.len()];
        let mut obs = per_object[oi].clone();
        let bad = rng.random_range(0..obs.len());
        let dir = loop {
            let v = Vector3::new(
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
            );
            if let Some(v) = v.try_normalize(1e-6) {
                break v;
            }
        };
        let p = obs[bad].robot_from_object;
        obs[bad].robot_from_object = Pose::from_parts(
            Translation3::from(p.translation.vector + dir * 0.030),
            p.rotation,
        );
        out.outlier_injected = true;
        let res = fuse_se3(&obs, a.gate_chi2, 50);
        out.outlier_rejected = match res {
            Ok(f) => f.rejected.iter().any(|r| r.observation == bad),
            Err(perception::reliability::FusionError::NoneUsable(r)) => {
                r.iter().any(|r| r.observation == bad)
            }
            Err(_) => false,
        };
    }
    out
}

/// The figures `--json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct FusionSummary {
    /// Trials run.
    pub trials: usize,
    /// Worst method (b) translation error over all trials and objects, mm.
    pub worst_mm: f64,
    /// Worst method (b) rotation error, degrees.
    pub worst_deg: f64,
    /// Median translation error of method (a), mm.
    pub median_mm_wls: f64,
    /// Median translation error of method (b), mm.
    pub median_mm_se3: f64,
    /// Median translation error of the unweighted mean, mm.
    pub median_mm_mean: f64,
    /// Median translation error of the best single mark, mm.
    pub median_mm_best_single: f64,
    /// Fraction of trials where (b) rejected the 30 mm outlier.
    pub outlier_rejection_rate: f64,
    /// `camera` (rendered frames read by the real reader) or `synthetic` (the maps' noise
    /// model).
    pub source: &'static str,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let k = ((v.len() - 1) as f64 * q).round() as usize;
    v[k.min(v.len() - 1)]
}

/// Run the trials (in parallel) and return every outcome.
pub fn run_trials(args: &BenchFusionArgs) -> anyhow::Result<(Vec<TrialOutcome>, Vec<String>)> {
    if args.trials == 0 || args.trials > 1_000_000 {
        anyhow::bail!("--trials {} is outside 1..1000000", args.trials);
    }
    if args.frames == 0 || args.frames > 100 {
        anyhow::bail!("--frames {} is outside 1..100", args.frames);
    }
    for (name, v) in [
        ("--arm-sigma-mm", args.arm_sigma_mm),
        ("--hand-eye-sigma-mm", args.hand_eye_sigma_mm),
        ("--hand-eye-sigma-deg", args.hand_eye_sigma_deg),
    ] {
        if !(v.is_finite() && (0.0..100.0).contains(&v)) {
            anyhow::bail!("{name} {v} is outside [0, 100)");
        }
    }
    if !(args.gate_chi2.is_finite() && args.gate_chi2 > 0.0) {
        anyhow::bail!("--gate-chi2 {} is not a finite value > 0", args.gate_chi2);
    }
    let maps = match &args.maps {
        Some(p) => StdDevMaps::load(p)?,
        None => StdDevMaps::shipped()?,
    };
    let cam = bench_camera();
    let ctx = Context {
        objects: load_objects()?,
        maps,
        vc: VirtualCamera::new(cam),
        reader: MarkReader::new(cam, ReaderConfig::default()),
        args: args.clone(),
    };
    let names = ctx.objects.iter().map(|o| o.name.clone()).collect();
    if args.threads > 256 {
        anyhow::bail!("--threads {} is more than 256", args.threads);
    }
    let threads = if args.threads > 0 {
        args.threads
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    };
    let bar = if args.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(args.trials as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "bench fusion {bar:40} {pos}/{len} trials ({eta} left)",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut outcomes: Vec<(usize, TrialOutcome)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let t = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if t >= args.trials {
                            break;
                        }
                        mine.push((t, run_trial(&ctx, t)));
                        bar.inc(1);
                    }
                    mine
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_default())
            .collect()
    });
    bar.finish_and_clear();
    if outcomes.len() != args.trials {
        anyhow::bail!(
            "a worker thread failed ({} of {} trials)",
            outcomes.len(),
            args.trials
        );
    }
    outcomes.sort_by_key(|(t, _)| *t);
    Ok((outcomes.into_iter().map(|(_, o)| o).collect(), names))
}

/// Summarise outcomes.
pub fn summarise(args: &BenchFusionArgs, outcomes: &[TrialOutcome]) -> FusionSummary {
    let all = |f: fn(&ObjectErrors) -> Option<(f64, f64)>| -> Vec<(f64, f64)> {
        outcomes
            .iter()
            .flat_map(|t| t.objects.iter())
            .filter_map(f)
            .collect()
    };
    let mm = |v: &[(f64, f64)]| -> Vec<f64> { v.iter().map(|e| e.0).collect() };
    let se3 = all(|o| o.se3);
    let injected = outcomes.iter().filter(|t| t.outlier_injected).count();
    let rejected = outcomes.iter().filter(|t| t.outlier_rejected).count();
    FusionSummary {
        trials: outcomes.len(),
        worst_mm: se3.iter().map(|e| e.0).fold(0.0, f64::max),
        worst_deg: se3.iter().map(|e| e.1).fold(0.0, f64::max),
        median_mm_wls: median(&mut mm(&all(|o| o.wls))),
        median_mm_se3: median(&mut mm(&se3)),
        median_mm_mean: median(&mut mm(&all(|o| o.mean))),
        median_mm_best_single: median(&mut mm(&all(|o| o.best_single))),
        outlier_rejection_rate: if injected > 0 {
            rejected as f64 / injected as f64
        } else {
            f64::NAN
        },
        source: match args.source {
            Source::Camera => "camera",
            Source::Synthetic => "synthetic",
        },
    }
}

/// Run `cell bench fusion`.
pub fn run_bench_fusion(args: BenchFusionArgs) -> anyhow::Result<()> {
    let (outcomes, names) = run_trials(&args)?;
    let s = summarise(&args, &outcomes);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    print_report(&args, &outcomes, &names, &s);
    Ok(())
}

fn print_report(
    args: &BenchFusionArgs,
    outcomes: &[TrialOutcome],
    names: &[String],
    s: &FusionSummary,
) {
    match args.source {
        Source::Camera => println!(
            "cell bench fusion: {} trials, readings rendered by the virtual hand camera and read by the mark reader",
            s.trials
        ),
        Source::Synthetic => println!(
            "cell bench fusion: {} trials, SYNTHETIC readings drawn from the StdDev maps' noise model (no images)",
            s.trials
        ),
    }
    let attempted: usize = outcomes.iter().map(|t| t.readings_attempted).sum();
    let ok: usize = outcomes.iter().map(|t| t.readings_ok).sum();
    println!(
        "readings: {ok}/{attempted} read ({:.1} %), {} frame(s) per observation; arm σ {} mm, hand-eye σ {} mm / {}°",
        100.0 * ok as f64 / attempted.max(1) as f64,
        args.frames,
        args.arm_sigma_mm,
        args.hand_eye_sigma_mm,
        args.hand_eye_sigma_deg
    );
    println!(
        "camera-frame covariance: {}",
        if args.maps_only || args.source == Source::Synthetic {
            "StdDev maps only (the paper's model)"
        } else {
            "StdDev maps, shaped by the reader's first-order fit covariance"
        }
    );
    println!();
    println!(
        "{:<22} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "method", "median mm", "p95 mm", "worst mm", "median °", "p95 °", "worst °"
    );
    type Pick = fn(&ObjectErrors) -> Option<(f64, f64)>;
    let methods: [(&str, Pick); 4] = [
        ("best single mark", |o| o.best_single),
        ("unweighted mean", |o| o.mean),
        ("(a) WLS, paper Eq. 1", |o| o.wls),
        ("(b) SE(3) + gate", |o| o.se3),
    ];
    for (name, f) in methods {
        let v: Vec<(f64, f64)> = outcomes
            .iter()
            .flat_map(|t| t.objects.iter())
            .filter_map(f)
            .collect();
        let mut t: Vec<f64> = v.iter().map(|e| e.0).collect();
        let mut r: Vec<f64> = v.iter().map(|e| e.1).collect();
        println!(
            "{:<22} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
            name,
            median(&mut t),
            quantile(&mut t, 0.95),
            t.iter().copied().fold(0.0, f64::max),
            median(&mut r),
            quantile(&mut r, 0.95),
            r.iter().copied().fold(0.0, f64::max)
        );
    }
    println!();
    for (k, name) in names.iter().enumerate() {
        let objs: Vec<&ObjectErrors> = outcomes.iter().filter_map(|t| t.objects.get(k)).collect();
        let seen = objs.iter().filter(|o| o.observations > 0).count();
        let mut nobs: Vec<f64> = objs.iter().map(|o| o.observations as f64).collect();
        let mut se3: Vec<f64> = objs.iter().filter_map(|o| o.se3.map(|e| e.0)).collect();
        let mut wls: Vec<f64> = objs.iter().filter_map(|o| o.wls.map(|e| e.0)).collect();
        let mut mean: Vec<f64> = objs.iter().filter_map(|o| o.mean.map(|e| e.0)).collect();
        let worst_deg = objs
            .iter()
            .filter_map(|o| o.se3.map(|e| e.1))
            .fold(0.0, f64::max);
        let false_rej: usize = objs.iter().map(|o| o.se3_false_rejections).sum();
        let fa: usize = objs.iter().map(|o| o.frames_attempted).sum();
        let fr: usize = objs.iter().map(|o| o.frames_read).sum();
        println!("{name:<14} frames read {fr}/{fa}");
        println!(
            "{name:<14} seen in {seen}/{} trials, median {} observations; median mean {:.3} mm, (a) {:.3} mm, (b) {:.3} mm; worst (b) {:.3} mm / {:.3}°; good observations rejected by the gate: {false_rej}",
            objs.len(),
            median(&mut nobs),
            median(&mut mean),
            median(&mut wls),
            median(&mut se3),
            se3.iter().copied().fold(0.0, f64::max),
            worst_deg
        );
    }
    let injected = outcomes.iter().filter(|t| t.outlier_injected).count();
    println!();
    println!(
        "30 mm outlier rejected by (b): {}/{} trials ({:.1} %)",
        outcomes.iter().filter(|t| t.outlier_rejected).count(),
        injected,
        100.0 * s.outlier_rejection_rate
    );
    println!(
        "median (b) / (a) = {:.3} (target ≤ 0.8); worst (b) {:.3} mm / {:.3}° (target ≤ 5 mm / 1.5°)",
        s.median_mm_se3 / s.median_mm_wls,
        s.worst_mm,
        s.worst_deg
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The benchmark as a tool (not a test):
    /// `BENCH_TRIALS=1000 cargo test --release -p sim --lib bench_fusion -- --ignored --nocapture`
    /// (`BENCH_SOURCE=synthetic` for the noise-model run).
    #[test]
    #[ignore]
    fn run_bench() {
        let trials = std::env::var("BENCH_TRIALS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(100);
        let source = match std::env::var("BENCH_SOURCE").as_deref() {
            Ok("synthetic") => Source::Synthetic,
            _ => Source::Camera,
        };
        let json = std::env::var("BENCH_JSON").is_ok();
        let env_f = |k: &str, d: f64| {
            std::env::var(k)
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(d)
        };
        let d = BenchFusionArgs::default();
        let args = BenchFusionArgs {
            trials,
            source,
            json,
            hand_eye_sigma_mm: env_f("BENCH_HE_MM", d.hand_eye_sigma_mm),
            hand_eye_sigma_deg: env_f("BENCH_HE_DEG", d.hand_eye_sigma_deg),
            arm_sigma_mm: env_f("BENCH_ARM_MM", d.arm_sigma_mm),
            gate_chi2: env_f("BENCH_GATE", d.gate_chi2),
            maps_only: std::env::var("BENCH_MAPS_ONLY").is_ok(),
            maps: std::env::var("BENCH_MAPS").ok().map(Into::into),
            ..d
        };
        let (outcomes, names) = run_trials(&args).expect("bench");
        if let Ok(p) = std::env::var("BENCH_DIAG_CSV") {
            write_diag_csv(&outcomes, std::path::Path::new(&p)).expect("diag csv");
        }
        let s = summarise(&args, &outcomes);
        if !json {
            print_report(&args, &outcomes, &names, &s);
        }
        println!("{}", serde_json::to_string_pretty(&s).expect("json"));
    }

    #[test]
    fn synthetic_trials_are_deterministic_and_sane() {
        let args = BenchFusionArgs {
            trials: 6,
            source: Source::Synthetic,
            threads: 2,
            ..BenchFusionArgs::default()
        };
        let (a, _) = run_trials(&args).expect("run");
        let (b, _) = run_trials(&args).expect("run");
        let s = summarise(&args, &a);
        let t = summarise(&args, &b);
        assert_eq!(s.median_mm_se3, t.median_mm_se3);
        assert_eq!(s.worst_mm, t.worst_mm);
        assert!(s.worst_mm < 5.0);
        assert!(
            a.iter()
                .all(|t| t.objects.iter().all(|o| o.observations > 0))
        );
    }

    #[test]
    fn diagnostics_cover_every_observation_and_are_consistent() {
        let args = BenchFusionArgs {
            trials: 3,
            source: Source::Synthetic,
            threads: 1,
            ..BenchFusionArgs::default()
        };
        let (outcomes, _) = run_trials(&args).expect("run");
        for t in &outcomes {
            let n: usize = t.objects.iter().map(|o| o.observations).sum();
            assert_eq!(t.diag.len(), n);
            for d in &t.diag {
                assert!(d.cam_sigma.iter().chain(&d.obj_sigma).all(|s| *s > 0.0));
                // Synthetic readings are drawn from the maps: errors of a few σ at most.
                assert!(
                    d.cam_err
                        .iter()
                        .zip(&d.cam_sigma)
                        .all(|(e, s)| e.abs() < 8.0 * s)
                );
                assert!(d.view[0] > 0.15 && d.view[0] < 0.35);
            }
        }
        let path =
            std::env::temp_dir().join(format!("bench-fusion-diag-{}.csv", std::process::id()));
        write_diag_csv(&outcomes, &path).expect("csv");
        let text = std::fs::read_to_string(&path).expect("read");
        let _ = std::fs::remove_file(&path);
        let rows: usize = outcomes.iter().map(|t| t.diag.len()).sum();
        assert_eq!(text.lines().count(), rows + 1);
        assert!(text.starts_with("trial,object,mark,cylinder,d,"));
    }

    #[test]
    fn cli_args_parse() {
        use clap::{CommandFactory, Parser};
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: BenchFusionArgs,
        }
        Cli::command().debug_assert();
        let c = Cli::try_parse_from(["x", "--json", "--trials", "5", "--source", "synthetic"])
            .expect("parse");
        assert!(c.args.json && c.args.trials == 5 && c.args.source == Source::Synthetic);
        assert!(Cli::try_parse_from(["x", "--trials", "-3"]).is_err());
        let bad = BenchFusionArgs {
            trials: 0,
            ..BenchFusionArgs::default()
        };
        assert!(run_trials(&bad).is_err());
        let bad = BenchFusionArgs {
            hand_eye_sigma_mm: f64::NAN,
            ..BenchFusionArgs::default()
        };
        assert!(run_trials(&bad).is_err());
    }

    #[test]
    fn boxes_hide_segments_through_them() {
        let b = perception::description::BoxShape {
            min: [-0.05, -0.05, 0.0],
            max: [0.05, 0.05, 0.1],
        };
        let at = Pose::from_parts(Translation3::new(0.5, 0.0, 0.0), UnitQuaternion::identity());
        assert!(segment_hits_box(
            &Vector3::new(0.3, 0.0, 0.05),
            &Vector3::new(0.7, 0.0, 0.05),
            &at,
            &b
        ));
        assert!(!segment_hits_box(
            &Vector3::new(0.3, 0.2, 0.05),
            &Vector3::new(0.7, 0.2, 0.05),
            &at,
            &b
        ));
    }
}
