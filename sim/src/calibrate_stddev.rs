//! `cell calibrate stddev` against the virtual hand camera: the reference mark (the juice
//! pack's 60 mm planar mark) is rendered at every grid pose of
//! [`perception::reliability::calibrate::CalibrationPlan`] with operating-condition image
//! effects, read by the real [`MarkReader`], and the maps are built from the errors against
//! the renderer's exact ground truth. Writes the maps file and one SVG heat map per map.

use crate::bench_perception::{bench_camera, texture_of};
use crate::camera::{Effects, MarkTexture, Scene, SceneMark, Shape, VirtualCamera};
use perception::geometry::Pose;
use perception::reliability::calibrate::{
    CalibrationPlan, ReferenceMeasurer, ViewReadings, calibrate, heat_map_svg,
};
use perception::reliability::stddev_map::MapKind;
use perception::{MarkReader, ReaderConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::sync::Arc;

/// `cell calibrate stddev`
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateStddevArgs {
    /// Output directory: `stddev_maps.toml` and `stddev_<map>.svg` go there.
    #[arg(long, short = 'o', default_value = "stddev-maps")]
    pub out: PathBuf,
    /// Views per grid cell (sign of the angle alternating, position jittered).
    #[arg(long, default_value_t = 24)]
    pub views_per_cell: u32,
    /// Frames read and averaged per view (the maps then describe an average of this many).
    #[arg(long, default_value_t = 1)]
    pub frames: u32,
    /// Position jitter per view, mm (uniform ±).
    #[arg(long, default_value_t = 2.0)]
    pub jitter_mm: f64,
    /// Seed of the whole run.
    #[arg(long, default_value_t = 2003)]
    pub seed: u64,
    /// Worker threads for rendering (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Image effects of normal operation (the camera centred and close on the mark): mild blur,
/// sensor noise, light and white-balance variation. The fusion benchmark uses the same.
pub fn operating_effects(rng: &mut StdRng) -> Effects {
    Effects {
        blur_sigma_px: rng.random_range(0.3..1.0),
        noise_sigma: rng.random_range(0.5..4.0),
        light_gain: rng.random_range(0.8..1.2),
        light_gradient: [rng.random_range(-0.15..0.15), rng.random_range(-0.15..0.15)],
        colour_gain: [
            rng.random_range(0.92..1.08),
            rng.random_range(0.92..1.08),
            rng.random_range(0.92..1.08),
        ],
    }
}

/// Render `scene` variants (one per seed) and read each; returns the poses read.
pub fn read_frames(
    vc: &VirtualCamera,
    reader: &MarkReader,
    mark: &SceneMark,
    seeds: &[u64],
    threads: usize,
) -> Vec<Pose> {
    let one = |seed: u64| -> Option<Pose> {
        let mut rng = StdRng::seed_from_u64(seed);
        let scene = Scene {
            marks: vec![mark.clone()],
            occluders: Vec::new(),
            effects: operating_effects(&mut rng),
            seed: rng.random(),
        };
        let frame = vc.render(&scene);
        reader
            .read(&frame.image)
            .marks
            .first()
            .map(|m| m.camera_from_mark)
    };
    if threads <= 1 || seeds.len() <= 1 {
        return seeds.iter().filter_map(|s| one(*s)).collect();
    }
    let chunk = seeds.len().div_ceil(threads);
    std::thread::scope(|s| {
        let handles: Vec<_> = seeds
            .chunks(chunk)
            .map(|c| s.spawn(move || c.iter().filter_map(|s| one(*s)).collect::<Vec<_>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_default())
            .collect()
    })
}

/// The virtual cell's reference-mark measurer: exact truth, real reader.
pub struct VirtualReference {
    vc: VirtualCamera,
    reader: MarkReader,
    texture: Arc<MarkTexture>,
    threads: usize,
    /// Views measured ahead in parallel (the calibration asks for them one by one).
    pending: Vec<(Pose, u64, ViewReadings)>,
}

impl VirtualReference {
    /// The benchmark camera and the juice pack's 60 mm mark.
    pub fn new(threads: usize) -> anyhow::Result<Self> {
        let cam = bench_camera();
        let (texture, _) = texture_of(perception::objects::JUICE_250ML, 0)?;
        Ok(VirtualReference {
            vc: VirtualCamera::new(cam),
            reader: MarkReader::new(cam, ReaderConfig::default()),
            texture,
            threads: threads.max(1),
            pending: Vec::new(),
        })
    }

    /// Side of the reference mark, metres.
    pub fn mark_size_m(&self) -> f64 {
        self.texture.size_m
    }

    fn scene_mark(&self, target: &Pose, rng: &mut StdRng) -> SceneMark {
        SceneMark {
            texture: self.texture.clone(),
            camera_from_mark: *target,
            shape: Shape::Plane,
            body_colour: crate::camera::random_plain_colour(rng),
            body_half_m: self.texture.size_m * 0.8,
        }
    }

    /// Measure several views at once, in parallel (one frame each thread at a time).
    pub fn prefetch(&mut self, views: &[(Pose, u64)], frames: u32) {
        let jobs: Vec<(Pose, u64, SceneMark, Vec<u64>)> = views
            .iter()
            .map(|(t, seed)| {
                let mut rng = StdRng::seed_from_u64(*seed);
                let m = self.scene_mark(t, &mut rng);
                let seeds: Vec<u64> = (0..frames).map(|_| rng.random()).collect();
                (*t, *seed, m, seeds)
            })
            .collect();
        let (vc, reader) = (&self.vc, &self.reader);
        let chunk = jobs.len().div_ceil(self.threads).max(1);
        let done: Vec<(Pose, u64, ViewReadings)> = std::thread::scope(|s| {
            let handles: Vec<_> = jobs
                .chunks(chunk)
                .map(|c| {
                    s.spawn(move || {
                        c.iter()
                            .map(|(t, seed, m, seeds)| {
                                let readings = read_frames(vc, reader, m, seeds, 1);
                                (
                                    *t,
                                    *seed,
                                    ViewReadings {
                                        truth: *t,
                                        readings,
                                    },
                                )
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().unwrap_or_default())
                .collect()
        });
        self.pending.extend(done);
    }
}

impl ReferenceMeasurer for VirtualReference {
    fn measure(
        &mut self,
        target: &Pose,
        frames: u32,
        view_seed: u64,
    ) -> anyhow::Result<ViewReadings> {
        if let Some(k) = self
            .pending
            .iter()
            .position(|(t, s, _)| *s == view_seed && t == target)
        {
            return Ok(self.pending.swap_remove(k).2);
        }
        let mut rng = StdRng::seed_from_u64(view_seed);
        let m = self.scene_mark(target, &mut rng);
        let seeds: Vec<u64> = (0..frames).map(|_| rng.random()).collect();
        let readings = read_frames(&self.vc, &self.reader, &m, &seeds, self.threads);
        // The virtual camera puts the mark exactly where asked: the target is the truth.
        Ok(ViewReadings {
            truth: *target,
            readings,
        })
    }
}

fn threads(n: usize) -> usize {
    if n > 0 {
        n
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }
}

/// Run `cell calibrate stddev` against the virtual camera.
pub fn run_calibrate_stddev(args: CalibrateStddevArgs) -> anyhow::Result<()> {
    if args.threads > 256 {
        anyhow::bail!("--threads {} is more than 256", args.threads);
    }
    if !(args.jitter_mm.is_finite() && (0.0..=50.0).contains(&args.jitter_mm)) {
        anyhow::bail!("--jitter-mm {} is outside 0..50", args.jitter_mm);
    }
    let mut measurer = VirtualReference::new(threads(args.threads))?;
    let plan = CalibrationPlan {
        views_per_cell: args.views_per_cell,
        frames_per_view: args.frames,
        min_views: (args.views_per_cell / 4).max(1),
        jitter_m: args.jitter_mm * 1e-3,
        reference_mark_size_m: measurer.mark_size_m(),
        seed: args.seed,
        ..CalibrationPlan::default()
    };
    plan.validate()?;
    // Render everything up front in parallel; the calibration then consumes the results.
    let views: Vec<(Pose, u64)> = plan.views().iter().map(|v| (v.target, v.seed)).collect();
    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(views.len() as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "calibrating StdDev maps {bar:40} {pos}/{len} views ({eta} left)",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    for chunk in views.chunks(32) {
        measurer.prefetch(chunk, plan.frames_per_view);
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    let description = format!(
        "virtual hand camera (640x480, fx = fy = 900 px), reference mark: juice pack 60 mm planar; \
         cell calibrate stddev, seed {}, {} views per cell, {} frame(s) per view, ±{} mm jitter",
        args.seed, args.views_per_cell, args.frames, args.jitter_mm
    );
    let result = calibrate(&mut measurer, &plan, &description, |_, _| {})?;
    std::fs::create_dir_all(&args.out)?;
    let maps_path = args.out.join("stddev_maps.toml");
    let header = "# StdDev maps (markcell), written by `cell calibrate stddev`.\n\
                  # Rows: distances_mm; columns: angles_deg. position: σ per axis in mm; rx/ry/rz: σ in\n\
                  # degrees about the facing frame's axes. position, rx, ry are indexed by the tilt\n\
                  # (angle between the mark normal and the line of sight), rz by |rz|.\n\
                  # samples = 0: not measurable there (filled in conservatively).\n";
    std::fs::write(
        &maps_path,
        format!("{header}{}", result.maps.to_toml_string()?),
    )?;
    let mut written = vec![maps_path.display().to_string()];
    for kind in MapKind::ALL {
        let p = args.out.join(format!("stddev_{}.svg", kind.name()));
        std::fs::write(&p, heat_map_svg(result.maps.map(kind), kind))?;
        written.push(p.display().to_string());
    }
    let unreadable = result
        .cells
        .iter()
        .filter(|c| c.readable_views < plan.min_views)
        .count();
    println!(
        "StdDev maps calibrated on the virtual camera: {} cells, {} not measurable (filled in).",
        result.cells.len(),
        unreadable
    );
    for w in written {
        println!("wrote {w}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs the full calibration (a tool, not a test):
    /// `STDDEV_OUT=perception/data/stddev cargo test --release -p sim --lib calibrate_stddev -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn run_calibration() {
        let out = std::env::var("STDDEV_OUT").unwrap_or_else(|_| "target/stddev-maps".into());
        let views = std::env::var("STDDEV_VIEWS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(24);
        run_calibrate_stddev(CalibrateStddevArgs {
            out: out.into(),
            views_per_cell: views,
            frames: 1,
            jitter_mm: 2.0,
            seed: 2003,
            threads: 0,
            quiet: false,
        })
        .expect("calibration");
    }

    /// Probe (diagnostic tool): RMS error per facing-frame component at compound tilts.
    #[test]
    #[ignore]
    fn probe_compound_tilts() {
        use perception::reliability::propagation::difference;
        use perception::reliability::stddev_map::{camera_from_mark_on_axis, view_geometry};
        let cam = bench_camera();
        let vc = VirtualCamera::new(cam);
        let reader = MarkReader::new(cam, ReaderConfig::default());
        let which = std::env::var("PROBE_SHAPE").unwrap_or_default();
        let (texture, shape) = match which.as_str() {
            "bottle" => (
                texture_of(perception::objects::BOTTLE_500ML, 0).unwrap().0,
                Shape::Cylinder { radius_m: 0.033 },
            ),
            "flash" => (
                texture_of(perception::objects::FLASHLIGHT, 0).unwrap().0,
                Shape::Cylinder { radius_m: 0.030 },
            ),
            _ => (
                texture_of(perception::objects::JUICE_250ML, 0).unwrap().0,
                Shape::Plane,
            ),
        };
        let d: f64 = std::env::var("PROBE_D")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.25);
        let mut rng = StdRng::seed_from_u64(7);
        for rxd in [0.0f64, 20.0, 35.0, 50.0] {
            for ryd in [0.0f64, 20.0, 35.0, 50.0] {
                let mut acc = [0.0; 6];
                let mut n = 0;
                for v in 0..24 {
                    let sx = if v % 2 == 0 { 1.0 } else { -1.0 };
                    let sy = if (v / 2) % 2 == 0 { 1.0 } else { -1.0 };
                    let mut t = camera_from_mark_on_axis(
                        d,
                        sx * rxd.to_radians(),
                        sy * ryd.to_radians(),
                        0.0,
                    );
                    t.translation.vector += nalgebra::Vector3::new(
                        rng.random_range(-0.002..0.002),
                        rng.random_range(-0.002..0.002),
                        rng.random_range(-0.002..0.002),
                    );
                    let m = SceneMark {
                        texture: texture.clone(),
                        camera_from_mark: t,
                        shape,
                        body_colour: crate::camera::random_plain_colour(&mut rng),
                        body_half_m: texture.size_m * 0.8,
                    };
                    let r = read_frames(&vc, &reader, &m, &[rng.random()], 1);
                    if let Some(p) = r.first() {
                        let e = difference(p, &t);
                        let f = view_geometry(&t).facing_from_camera;
                        let et = f * nalgebra::Vector3::new(e[0], e[1], e[2]);
                        let er = f * nalgebra::Vector3::new(e[3], e[4], e[5]);
                        for k in 0..3 {
                            acc[k] += et[k] * et[k];
                            acc[3 + k] += er[k] * er[k];
                        }
                        n += 1;
                    }
                }
                let r: Vec<String> = (0..6)
                    .map(|k| {
                        let s = (acc[k] / f64::from(n.max(1))).sqrt();
                        if k < 3 {
                            format!("{:.3}", s * 1e3)
                        } else {
                            format!("{:.3}", s.to_degrees())
                        }
                    })
                    .collect();
                println!(
                    "rx {rxd:>3} ry {ryd:>3} n {n:>2}: t mm {} | r deg {}",
                    r[..3].join(" "),
                    r[3..].join(" ")
                );
            }
        }
    }

    #[test]
    fn cli_args_parse() {
        use clap::{CommandFactory, Parser};
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: CalibrateStddevArgs,
        }
        Cli::command().debug_assert();
        let c = Cli::try_parse_from(["x", "-o", "/tmp/m", "--views-per-cell", "4"]).expect("parse");
        assert_eq!(c.args.views_per_cell, 4);
        let mut bad = c.args.clone();
        bad.jitter_mm = f64::INFINITY;
        assert!(run_calibrate_stddev(bad).is_err());
        let mut bad = c.args;
        bad.views_per_cell = 0;
        assert!(run_calibrate_stddev(bad).is_err());
    }

    #[test]
    fn a_small_calibration_writes_valid_maps() {
        let mut measurer = VirtualReference::new(1).expect("reference");
        let plan = CalibrationPlan {
            distances_m: vec![0.2, 0.3],
            tilt_angles_rad: vec![0.0, 0.7],
            rz_angles_rad: vec![0.0, 1.0],
            views_per_cell: 2,
            frames_per_view: 1,
            min_views: 1,
            ..CalibrationPlan::default()
        };
        let r = calibrate(&mut measurer, &plan, "test", |_, _| {}).expect("calibrate");
        let text = r.maps.to_toml_string().expect("toml");
        let back = perception::reliability::StdDevMaps::from_toml_str(&text).expect("reload");
        assert_eq!(back.to_file(), r.maps.to_file());
        // Sub-millimetre, sub-degree at these easy poses.
        assert!(r.maps.position.at(0, 0).is_some_and(|s| s < 1e-3));
        assert!(r.maps.rx.at(0, 0).is_some_and(|s| s < 0.02));
        assert!(heat_map_svg(&r.maps.rx, MapKind::Rx).starts_with("<svg"));
    }
}
