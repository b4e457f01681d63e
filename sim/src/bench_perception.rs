//! `cell bench perception`: the seeded mark-reading benchmark on the virtual camera.
//!
//! Method: `--frames` planar frames (default 600) of the juice pack's 60 mm mark, 640x480,
//! fx = fy = 900 px, mild lens distortion, distance 150–400 mm, view angle 0–80°, any tilt
//! direction and in-plane rotation, mark centre within ±40 px of the image centre, blur
//! σ 0.3–1.5 px, noise σ 0–8 grey levels, light 0.5–1.3 with a ±30% gradient, colour
//! gains 0.85–1.15, cluttered background; 10% of frames have an occluder over a third to
//! two thirds of the mark. Then `--cylinder-frames` (default 150) of the bottle's 50 mm mark
//! wrapped on r = 33 mm, distance 150–250 mm, view angle 0–30°. Only
//! `MarkReader::read` is timed (single thread, wall clock per frame).
//! A wrong pose: translation error > 10 mm or rotation error > 5°.

use crate::camera::{
    Effects, MarkTexture, Occluder, Scene, SceneMark, Shape, VirtualCamera, random_plain_colour,
};
use nalgebra::{Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use perception::camera::{Camera, Distortion};
use perception::geometry::{Pose, pose_error};
use perception::mark::MarkDesign;
use perception::payload::MarkPayload;
use perception::{MarkReader, ObjectDescription, ReaderConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;

/// `cell bench perception [--json]`
#[derive(Debug, Clone, clap::Args)]
pub struct BenchPerceptionArgs {
    /// Print one JSON object instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Number of planar frames.
    #[arg(long, default_value_t = 600)]
    pub frames: usize,
    /// Number of cylinder (bottle) frames.
    #[arg(long, default_value_t = 150)]
    pub cylinder_frames: usize,
    /// Seed of the whole run.
    #[arg(long, default_value_t = 2003)]
    pub seed: u64,
}

/// The benchmark camera: 640x480, fx = fy = 900 px, mild barrel distortion.
pub fn bench_camera() -> Camera {
    let mut c = Camera::pinhole(640, 480, 900.0);
    c.distortion = Distortion {
        k1: -0.08,
        k2: 0.05,
        p1: 0.0005,
        p2: -0.0003,
        k3: 0.0,
    };
    c
}

/// Texture of mark `index` of a shipped description.
pub fn texture_of(
    toml_text: &str,
    index: usize,
) -> anyhow::Result<(Arc<MarkTexture>, MarkPayload)> {
    let d = ObjectDescription::from_toml_str(toml_text)?;
    let p = MarkPayload::from_description(&d, index)?;
    let design = MarkDesign::new(&p)?;
    Ok((Arc::new(MarkTexture::from_design(&design, 300.0)), p))
}

/// A random viewpoint: mark at `d_m` along a ray near the image centre, its normal tilted
/// `view_rad` away from the camera, rotated `roll_rad` about its normal.
pub fn view_pose(
    cam: &Camera,
    d_m: f64,
    view_rad: f64,
    tilt_dir_rad: f64,
    roll_rad: f64,
    offset_px: [f64; 2],
) -> Pose {
    let ray = cam
        .ray(cam.cx_px + offset_px[0], cam.cy_px + offset_px[1])
        .normalize();
    let p = ray * d_m;
    let n0 = -ray;
    let e1 = ray.cross(&Vector3::y()).normalize();
    let e2 = ray.cross(&e1).normalize();
    let axis = Unit::new_normalize(e1 * tilt_dir_rad.cos() + e2 * tilt_dir_rad.sin());
    let n = Rotation3::from_axis_angle(&axis, view_rad) * n0;
    let x0 = n
        .cross(&Vector3::y())
        .try_normalize(1e-9)
        .unwrap_or_else(|| n.cross(&Vector3::x()).normalize());
    let x = Rotation3::from_axis_angle(&Unit::new_normalize(n), roll_rad) * x0;
    let y = n.cross(&x);
    let r = Rotation3::from_basis_unchecked(&[x, y, n]);
    Pose::from_parts(
        Translation3::from(p),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

fn random_effects(rng: &mut StdRng) -> Effects {
    Effects {
        blur_sigma_px: rng.random_range(0.3..1.5),
        noise_sigma: rng.random_range(0.0..8.0),
        light_gain: rng.random_range(0.5..1.3),
        light_gradient: [rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)],
        colour_gain: [
            rng.random_range(0.85..1.15),
            rng.random_range(0.85..1.15),
            rng.random_range(0.85..1.15),
        ],
    }
}

/// One benchmark case.
#[derive(Debug, Clone)]
pub struct Case {
    /// The seed the case was generated from (reproduce with `planar_case` / `cylinder_case`).
    pub seed: u64,
    pub scene: Scene,
    pub cylinder: bool,
    pub occluded: bool,
    pub distance_m: f64,
}

fn fully_visible(cam: &Camera, pose: &Pose, shape: Shape, half: f64) -> bool {
    for (u, v) in [
        (-half, -half),
        (half, -half),
        (half, half),
        (-half, half),
        (0.0, half),
        (0.0, -half),
    ] {
        let p = match shape {
            Shape::Plane => Vector3::new(u, v, 0.0),
            Shape::Cylinder { radius_m: r } => {
                Vector3::new(r * (u / r).sin(), v, -r * (1.0 - (u / r).cos()))
            }
        };
        let pc = pose * Point3::from(p);
        match cam.project(&pc.coords) {
            Some(px) if cam.in_image(&px, 3.0) => {}
            _ => return false,
        }
    }
    true
}

/// A seeded planar case.
pub fn planar_case(cam: &Camera, tex: &Arc<MarkTexture>, seed: u64, allow_occlusion: bool) -> Case {
    let mut rng = StdRng::seed_from_u64(seed);
    loop {
        let d = rng.random_range(0.150..0.400);
        let view = rng.random_range(0.0..80f64.to_radians());
        let pose = view_pose(
            cam,
            d,
            view,
            rng.random_range(0.0..std::f64::consts::TAU),
            rng.random_range(0.0..std::f64::consts::TAU),
            [rng.random_range(-40.0..40.0), rng.random_range(-40.0..40.0)],
        );
        if !fully_visible(cam, &pose, Shape::Plane, tex.printed_side_m / 2.0) {
            continue;
        }
        let occluded = allow_occlusion && rng.random_bool(0.1);
        let mut occluders = Vec::new();
        if occluded {
            occluders.push(occluder_over(cam, &pose, tex.size_m, &mut rng));
        }
        return Case {
            seed,
            scene: Scene {
                marks: vec![SceneMark {
                    texture: tex.clone(),
                    camera_from_mark: pose,
                    shape: Shape::Plane,
                    body_colour: random_plain_colour(&mut rng),
                    body_half_m: tex.size_m * rng.random_range(0.6..1.2),
                }],
                occluders,
                effects: random_effects(&mut rng),
                seed: rng.random(),
            },
            cylinder: false,
            occluded,
            distance_m: d,
        };
    }
}

/// An occluder covering a third to two thirds of the mark from one side.
pub fn occluder_over(cam: &Camera, pose: &Pose, size_m: f64, rng: &mut StdRng) -> Occluder {
    let frac = rng.random_range(0.33..0.66);
    let h = size_m / 2.0 * 1.6;
    let cut = -size_m / 2.0 + frac * size_m;
    let side = rng.random_range(0..4);
    let pts = [(-h, -h), (cut, -h), (cut, h), (-h, h)];
    let polygon_px = pts
        .iter()
        .filter_map(|&(a, b)| {
            let (u, v) = match side {
                0 => (a, b),
                1 => (-a, b),
                2 => (b, a),
                _ => (b, -a),
            };
            let pc = pose * Point3::new(u, v, 0.0);
            cam.project(&pc.coords).map(|p| [p.x, p.y])
        })
        .collect();
    Occluder {
        polygon_px,
        colour: random_plain_colour(rng),
    }
}

/// A seeded cylinder case (mark wrapped on r = 33 mm).
pub fn cylinder_case(cam: &Camera, tex: &Arc<MarkTexture>, radius_m: f64, seed: u64) -> Case {
    let mut rng = StdRng::seed_from_u64(seed);
    loop {
        let d = rng.random_range(0.150..0.250);
        let view = rng.random_range(0.0..30f64.to_radians());
        let pose = view_pose(
            cam,
            d,
            view,
            rng.random_range(0.0..std::f64::consts::TAU),
            rng.random_range(0.0..std::f64::consts::TAU),
            [rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0)],
        );
        let shape = Shape::Cylinder { radius_m };
        if !fully_visible(cam, &pose, shape, tex.printed_side_m / 2.0) {
            continue;
        }
        return Case {
            seed,
            scene: Scene {
                marks: vec![SceneMark {
                    texture: tex.clone(),
                    camera_from_mark: pose,
                    shape,
                    body_colour: random_plain_colour(&mut rng),
                    body_half_m: 0.06,
                }],
                occluders: Vec::new(),
                effects: random_effects(&mut rng),
                seed: rng.random(),
            },
            cylinder: true,
            occluded: false,
            distance_m: d,
        };
    }
}

/// CPU time consumed by the calling thread, seconds (immune to other processes on a
/// shared machine, unlike the wall clock).
pub fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_THREAD_CPUTIME_ID is
    // supported on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Outcome of one frame.
#[derive(Debug, Clone, Serialize)]
pub struct FrameOutcome {
    pub seed: u64,
    pub cylinder: bool,
    pub occluded: bool,
    pub distance_mm: f64,
    pub view_angle_deg: f64,
    pub px_per_module: f64,
    pub px_per_module_area: f64,
    pub decoded: bool,
    pub wrong: bool,
    pub err_mm: Option<f64>,
    pub err_deg: Option<f64>,
    /// Wall-clock milliseconds of `MarkReader::read`.
    pub wall_ms: f64,
    /// Thread CPU milliseconds of `MarkReader::read`.
    pub ms: f64,
    pub reject: Option<String>,
}

/// Run one case through the reader.
pub fn run_case(vc: &VirtualCamera, reader: &MarkReader, case: &Case) -> FrameOutcome {
    let frame = vc.render(&case.scene);
    let t0 = Instant::now();
    let c0 = thread_cpu_s();
    let res = reader.read(&frame.image);
    let ms = (thread_cpu_s() - c0) * 1e3;
    let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    let truth = &frame.truth[0];
    let obs = res.marks.first();
    let (mut err_mm, mut err_deg, mut wrong) = (None, None, false);
    if let Some(o) = obs {
        let (dt, dr) = pose_error(&o.camera_from_mark, &truth.camera_from_mark);
        err_mm = Some(dt * 1e3);
        err_deg = Some(dr.to_degrees());
        wrong = dt > 0.010 || dr > 5f64.to_radians();
    }
    FrameOutcome {
        seed: case.seed,
        cylinder: case.cylinder,
        occluded: case.occluded,
        distance_mm: case.distance_m * 1e3,
        view_angle_deg: truth.view_angle_rad.to_degrees(),
        px_per_module: truth.px_per_module,
        px_per_module_area: truth.px_per_module_area,
        decoded: obs.is_some(),
        wrong,
        err_mm,
        err_deg,
        ms,
        wall_ms,
        reject: if obs.is_none() {
            res.rejected.first().map(|r| r.reason.to_string())
        } else {
            None
        },
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    v[v.len() / 2]
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

/// The summary `--json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub frames: usize,
    pub decoded: usize,
    pub wrong_poses: usize,
    /// Per frame, thread CPU time of the reader (see `median_wall_ms` for wall clock).
    pub median_ms: f64,
    pub p99_ms: f64,
    pub median_wall_ms: f64,
    /// Median thread CPU time over the planar frames that decoded.
    pub median_ms_decoded: f64,
    pub median_err_mm: f64,
    pub median_err_deg: f64,
    pub cylinder_frames: usize,
    pub cylinder_decoded: usize,
    pub cylinder_wrong_poses: usize,
    /// Frames with ≥ 4 px/module and view angle ≤ 60°, not occluded.
    pub target_frames: usize,
    pub target_decoded: usize,
    pub target_wrong_poses: usize,
    /// Same with the mean measure (sqrt of the code's projected area / modules ≥ 4).
    pub target_frames_area: usize,
    pub target_decoded_area: usize,
    pub occluded_frames: usize,
    pub occluded_decoded: usize,
    pub median_err_mm_d_le_300: f64,
    pub median_err_deg_d_le_300: f64,
    pub cylinder_median_err_mm: f64,
    pub cylinder_median_err_deg: f64,
}

/// Compute the summary of outcomes.
pub fn summarise(o: &[FrameOutcome]) -> Summary {
    let planar: Vec<&FrameOutcome> = o.iter().filter(|f| !f.cylinder).collect();
    let cyl: Vec<&FrameOutcome> = o.iter().filter(|f| f.cylinder).collect();
    let mut ms: Vec<f64> = planar.iter().map(|f| f.ms).collect();
    let mut wall: Vec<f64> = planar.iter().map(|f| f.wall_ms).collect();
    let mut e_mm: Vec<f64> = planar.iter().filter_map(|f| f.err_mm).collect();
    let mut e_deg: Vec<f64> = planar.iter().filter_map(|f| f.err_deg).collect();
    let near: Vec<&&FrameOutcome> = planar.iter().filter(|f| f.distance_mm <= 300.0).collect();
    let mut n_mm: Vec<f64> = near.iter().filter_map(|f| f.err_mm).collect();
    let mut n_deg: Vec<f64> = near.iter().filter_map(|f| f.err_deg).collect();
    let target: Vec<&&FrameOutcome> = planar
        .iter()
        .filter(|f| !f.occluded && f.px_per_module >= 4.0 && f.view_angle_deg <= 60.0)
        .collect();
    let target_area: Vec<&&FrameOutcome> = planar
        .iter()
        .filter(|f| !f.occluded && f.px_per_module_area >= 4.0 && f.view_angle_deg <= 60.0)
        .collect();
    let occ: Vec<&&FrameOutcome> = planar.iter().filter(|f| f.occluded).collect();
    let mut c_mm: Vec<f64> = cyl.iter().filter_map(|f| f.err_mm).collect();
    let mut c_deg: Vec<f64> = cyl.iter().filter_map(|f| f.err_deg).collect();
    Summary {
        frames: planar.len(),
        decoded: planar.iter().filter(|f| f.decoded).count(),
        wrong_poses: planar.iter().filter(|f| f.wrong).count(),
        median_ms: median(&mut ms),
        p99_ms: percentile(&mut ms, 0.99),
        median_wall_ms: median(&mut wall),
        median_ms_decoded: median(
            &mut planar
                .iter()
                .filter(|f| f.decoded)
                .map(|f| f.ms)
                .collect::<Vec<_>>(),
        ),
        median_err_mm: median(&mut e_mm),
        median_err_deg: median(&mut e_deg),
        cylinder_frames: cyl.len(),
        cylinder_decoded: cyl.iter().filter(|f| f.decoded).count(),
        cylinder_wrong_poses: cyl.iter().filter(|f| f.wrong).count(),
        target_frames: target.len(),
        target_decoded: target.iter().filter(|f| f.decoded).count(),
        target_wrong_poses: target.iter().filter(|f| f.wrong).count(),
        target_frames_area: target_area.len(),
        target_decoded_area: target_area.iter().filter(|f| f.decoded).count(),
        occluded_frames: occ.len(),
        occluded_decoded: occ.iter().filter(|f| f.decoded).count(),
        median_err_mm_d_le_300: median(&mut n_mm),
        median_err_deg_d_le_300: median(&mut n_deg),
        cylinder_median_err_mm: median(&mut c_mm),
        cylinder_median_err_deg: median(&mut c_deg),
    }
}

/// Table by distance and view angle: decoded/frames and median errors.
pub fn table(o: &[FrameOutcome]) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "planar frames (not occluded): decoded/frames, median error mm / deg"
    );
    let _ = write!(s, "{:>12}", "d \\ angle");
    let angles = [(0.0, 20.0), (20.0, 40.0), (40.0, 60.0), (60.0, 80.0)];
    for (a, b) in angles {
        let _ = write!(s, " | {:>22}", format!("{a:.0}-{b:.0} deg"));
    }
    let _ = writeln!(s);
    for d0 in [150.0, 200.0, 250.0, 300.0, 350.0] {
        let _ = write!(s, "{:>12}", format!("{d0:.0}-{:.0} mm", d0 + 50.0));
        for (a, b) in angles {
            let cell: Vec<&FrameOutcome> = o
                .iter()
                .filter(|f| {
                    !f.cylinder
                        && !f.occluded
                        && f.distance_mm >= d0
                        && f.distance_mm < d0 + 50.0
                        && f.view_angle_deg >= a
                        && f.view_angle_deg < b
                })
                .collect();
            let dec = cell.iter().filter(|f| f.decoded).count();
            let mut mm: Vec<f64> = cell.iter().filter_map(|f| f.err_mm).collect();
            let mut dg: Vec<f64> = cell.iter().filter_map(|f| f.err_deg).collect();
            let txt = if mm.is_empty() {
                format!("{dec}/{}", cell.len())
            } else {
                format!(
                    "{dec}/{} {:.2}/{:.2}",
                    cell.len(),
                    median(&mut mm),
                    median(&mut dg)
                )
            };
            let _ = write!(s, " | {txt:>22}");
        }
        let _ = writeln!(s);
    }
    s
}

/// Run the benchmark and print it.
pub fn run_bench_perception(args: BenchPerceptionArgs) -> anyhow::Result<()> {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let (juice, _) = texture_of(perception::objects::JUICE_250ML, 0)?;
    let (bottle, bp) = texture_of(perception::objects::BOTTLE_500ML, 0)?;
    let radius = match bp.surface {
        perception::description::Surface::Cylinder { radius_m } => radius_m,
        perception::description::Surface::Plane => {
            anyhow::bail!("bottle mark is not on a cylinder")
        }
    };
    let mut outcomes = Vec::new();
    let bar = if args.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new((args.frames + args.cylinder_frames) as u64)
    };
    for i in 0..args.frames {
        let case = planar_case(
            &cam,
            &juice,
            args.seed.wrapping_mul(1_000_003).wrapping_add(i as u64),
            true,
        );
        outcomes.push(run_case(&vc, &reader, &case));
        bar.inc(1);
    }
    for i in 0..args.cylinder_frames {
        let case = cylinder_case(
            &cam,
            &bottle,
            radius,
            args.seed.wrapping_mul(7_000_003).wrapping_add(i as u64),
        );
        outcomes.push(run_case(&vc, &reader, &case));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let sum = summarise(&outcomes);
    if args.json {
        println!("{}", serde_json::to_string(&sum)?);
    } else {
        println!("{}", table(&outcomes));
        println!("{}", serde_json::to_string_pretty(&sum)?);
        if std::env::var_os("BENCH_DUMP").is_some() {
            for o in &outcomes {
                if !o.decoded || o.wrong {
                    println!("{}", serde_json::to_string(o)?);
                }
            }
        }
    }
    Ok(())
}
