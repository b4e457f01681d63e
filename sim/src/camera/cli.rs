//! `cell mark render OBJECT.toml -o FRAME.png`: one virtual hand-camera frame of a mark,
//! with its ground truth printed (so `cell mark read` can be checked by hand).

use super::{Effects, MarkTexture, Scene, SceneMark, Shape, VirtualCamera};
use crate::bench_perception::{bench_camera, view_pose};
use anyhow::{Context, bail};
use perception::description::Surface;
use perception::geometry::{rpy_deg, translation_mm};
use perception::{Camera, MarkDesign, MarkPayload, ObjectDescription};
use std::path::PathBuf;
use std::sync::Arc;

/// Arguments of `cell mark render`.
#[derive(Debug, Clone, clap::Args)]
pub struct MarkRenderArgs {
    /// Object (or table) description TOML.
    pub object: PathBuf,
    /// Output image (.png or .jpg).
    #[arg(short = 'o', long = "out")]
    pub out: PathBuf,
    /// Which mark of the object.
    #[arg(long, default_value_t = 0)]
    pub mark: usize,
    /// Camera TOML; default: the benchmark's 640x480 fx = 900 px camera.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Distance from the camera to the mark centre, mm (50..=2000).
    #[arg(long, default_value_t = 250.0)]
    pub distance_mm: f64,
    /// Angle between the mark normal and the direction to the camera, degrees (0..=85).
    #[arg(long, default_value_t = 20.0)]
    pub view_deg: f64,
    /// Rotation of the mark about its normal, degrees.
    #[arg(long, default_value_t = 0.0)]
    pub roll_deg: f64,
    /// Gaussian blur, pixels (0..=5).
    #[arg(long, default_value_t = 0.7)]
    pub blur_px: f64,
    /// Sensor noise, grey levels (0..=50).
    #[arg(long, default_value_t = 3.0)]
    pub noise: f64,
    /// Seed of the background clutter and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// Run `cell mark render`.
pub fn run_mark_render(args: MarkRenderArgs) -> anyhow::Result<()> {
    let check = |name: &str, v: f64, lo: f64, hi: f64| -> anyhow::Result<()> {
        if !v.is_finite() || v < lo || v > hi {
            bail!("--{name} {v} must be within {lo}..={hi}");
        }
        Ok(())
    };
    check("distance-mm", args.distance_mm, 50.0, 2000.0)?;
    check("view-deg", args.view_deg, 0.0, 85.0)?;
    check("roll-deg", args.roll_deg, -3600.0, 3600.0)?;
    check("blur-px", args.blur_px, 0.0, 5.0)?;
    check("noise", args.noise, 0.0, 50.0)?;
    let cam = match &args.camera {
        Some(p) => Camera::load(p)?,
        None => bench_camera(),
    };
    let desc = ObjectDescription::load(&args.object)?;
    if args.mark >= desc.marks.len() {
        bail!(
            "--mark {}: {} has {} marks",
            args.mark,
            desc.name,
            desc.marks.len()
        );
    }
    let payload = MarkPayload::from_description(&desc, args.mark)?;
    let design = MarkDesign::new(&payload)?;
    let texture = Arc::new(MarkTexture::from_design(&design, 300.0));
    let shape = match payload.surface {
        Surface::Plane => Shape::Plane,
        Surface::Cylinder { radius_m } => Shape::Cylinder { radius_m },
    };
    let pose = view_pose(
        &cam,
        args.distance_mm * 1e-3,
        args.view_deg.to_radians(),
        0.7,
        args.roll_deg.to_radians(),
        [0.0, 0.0],
    );
    let scene = Scene {
        marks: vec![SceneMark {
            texture,
            camera_from_mark: pose,
            shape,
            body_colour: [120, 140, 130],
            body_half_m: payload.size_m,
        }],
        occluders: Vec::new(),
        effects: Effects {
            blur_sigma_px: args.blur_px,
            noise_sigma: args.noise,
            ..Effects::default()
        },
        seed: args.seed,
    };
    let frame = VirtualCamera::new(cam).render(&scene);
    frame
        .image
        .save(&args.out)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let t = &frame.truth[0];
    let tr = translation_mm(&t.camera_from_mark);
    let r = rpy_deg(&t.camera_from_mark);
    println!(
        "{}: {} mark {} at t = [{:.2}, {:.2}, {:.2}] mm, rpy = [{:.2}, {:.2}, {:.2}] deg (camera_from_mark), view {:.1} deg, {:.1} px/module",
        args.out.display(),
        desc.name,
        args.mark,
        tr[0],
        tr[1],
        tr[2],
        r[0],
        r[1],
        r[2],
        t.view_angle_rad.to_degrees(),
        t.px_per_module
    );
    Ok(())
}
