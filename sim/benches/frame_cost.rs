//! Per-frame cost of the hand camera in `cell demo`: rendering (`VirtualCamera::render`)
//! and reading (`MarkReader::read`) of the frames the demo takes on the paper scene — the
//! seven search views (35° down, 420 mm from the table's centre, and one from above), and
//! for every mark seen from them a centring view 300 mm along the line of sight, at zoom 1
//! and zoom 2. Each frame is rendered and read `--samples` times (a new image seed each
//! time); medians and p90 per kind of view, wall clock, single process.
//!
//! Also the process CPU time per render (all its threads): on a shared machine the wall
//! clock depends on the other load, the CPU time much less. `--reference` renders with
//! `VirtualCamera::render_reference` (the straightforward single-threaded renderer the
//! optimised one matches bit for bit) instead.
//!
//! `cargo bench -p sim --bench frame_cost [-- --samples N] [--reference]`

use nalgebra::{Point3, Vector3};
use perception::geometry::{Pose, look_at};
use perception::{MarkReader, ReaderConfig};
use sim::camera::{Scene, VirtualCamera};
use sim::world::{SceneSpec, World};
use std::time::Instant;

struct View {
    kind: &'static str,
    zoom: f64,
    scene: Scene,
}

fn camera_at(world: &mut World, robot_from_camera: &Pose) -> Scene {
    let hand = robot_from_camera * world.spec().hand_from_camera.inverse();
    world.place_hand(&hand, 0.08);
    world.camera_scene(&world.robot_from_camera())
}

fn views(world: &mut World) -> Vec<View> {
    let t = &world.spec().table;
    let c = (t.robot_from_table * Point3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, 0.06)).coords;
    let mut eyes = Vec::new();
    for az in [180.0f64, 135.0, 225.0, 90.0, 270.0, 0.0] {
        let (s, e) = (az.to_radians(), 35f64.to_radians());
        let dir = Vector3::new(s.cos() * e.cos(), s.sin() * e.cos(), e.sin());
        eyes.push(look_at(&(c + dir * 0.42), &c));
    }
    eyes.push(look_at(&(c + Vector3::new(-0.05, 0.0, 0.45)), &c));
    let mut out = Vec::new();
    let mut targets = Vec::new();
    for eye in &eyes {
        let scene = camera_at(world, eye);
        for m in world.visible_marks(&world.robot_from_camera()) {
            let p = m.robot_from_mark.translation.vector;
            let to_eye = (eye.translation.vector - p).normalize();
            if !targets
                .iter()
                .any(|(q, _): &(Vector3<f64>, Vector3<f64>)| (q - p).norm() < 0.01)
            {
                targets.push((p, to_eye));
            }
        }
        out.push(View {
            kind: "search",
            zoom: 1.0,
            scene,
        });
    }
    // The cost of a frame without marks: background, light, blur, noise, quantisation.
    let mut empty = out[0].scene.clone();
    empty.marks.clear();
    out.push(View {
        kind: "no marks",
        zoom: 1.0,
        scene: empty,
    });
    for (p, to_eye) in targets {
        let eye = look_at(&(p + to_eye * 0.30), &p);
        let scene = camera_at(world, &eye);
        if scene.marks.is_empty() {
            continue;
        }
        for zoom in [1.0, 2.0] {
            out.push(View {
                kind: if zoom == 1.0 {
                    "centre"
                } else {
                    "centre zoom 2"
                },
                zoom,
                scene: scene.clone(),
            });
        }
    }
    out
}

/// CPU time of this process (every thread), seconds.
fn process_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer given.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let samples = args
        .iter()
        .position(|a| a == "--samples")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(10usize);
    let reference = args.iter().any(|a| a == "--reference");
    // What cell-sim does once per trial before its first frame (and at the first zoom 2).
    let t = Instant::now();
    let mut world = World::new(&SceneSpec::paper(), 1).expect("paper scene");
    let world_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    world.prepare_textures();
    let textures_ms = t.elapsed().as_secs_f64() * 1e3;
    let cam = perception::Camera::from_toml_str(perception::cameras::HAND_CAMERA).expect("camera");
    let t = Instant::now();
    let base = VirtualCamera::new(cam);
    let camera_ms = t.elapsed().as_secs_f64() * 1e3;
    let zoomed = base.zoomed(2.0);
    println!(
        "setup: world {world_ms:.1} ms, textures {textures_ms:.1} ms, camera ray table {camera_ms:.1} ms"
    );
    let readers = [
        MarkReader::new(base.camera, ReaderConfig::default()),
        MarkReader::new(zoomed.camera, ReaderConfig::default()),
    ];
    let views = views(&mut world);
    let kinds = ["search", "centre", "centre zoom 2", "no marks"];
    let mut render: Vec<Vec<f64>> = vec![Vec::new(); kinds.len() + 1];
    let mut read: Vec<Vec<f64>> = vec![Vec::new(); kinds.len() + 1];
    let mut cpu: Vec<Vec<f64>> = vec![Vec::new(); kinds.len() + 1];
    let mut marks_read = vec![0usize; kinds.len() + 1];
    let mut frames = vec![0usize; kinds.len() + 1];
    for s in 0..samples {
        for v in &views {
            let (vc, reader) = if v.zoom == 1.0 {
                (&base, &readers[0])
            } else {
                (&zoomed, &readers[1])
            };
            let mut scene = v.scene.clone();
            scene.seed = scene.seed.wrapping_add(s as u64 * 7919);
            let (t, c) = (Instant::now(), process_cpu_s());
            let frame = if reference {
                vc.render_reference(&scene)
            } else {
                vc.render(&scene)
            };
            let tr = t.elapsed().as_secs_f64() * 1e3;
            let tc = (process_cpu_s() - c) * 1e3;
            let t = Instant::now();
            let res = reader.read(&frame.image);
            let tp = t.elapsed().as_secs_f64() * 1e3;
            let k = kinds.iter().position(|k| *k == v.kind).unwrap_or(0);
            for i in [k, kinds.len()] {
                render[i].push(tr);
                cpu[i].push(tc);
                read[i].push(tp);
                marks_read[i] += res.marks.len();
                frames[i] += 1;
            }
        }
    }
    println!(
        "{} views ({} samples each), {}; ms per frame, wall clock (render cpu: process CPU time)",
        views.len(),
        samples,
        if reference {
            "reference renderer"
        } else {
            "render()"
        }
    );
    println!(
        "{:<15} {:>6} {:>11} {:>11} {:>11} {:>11} {:>11} {:>11}",
        "view",
        "frames",
        "render p50",
        "render p90",
        "cpu p50",
        "read p50",
        "read p90",
        "marks/frame"
    );
    for (i, name) in kinds.iter().chain(std::iter::once(&"all")).enumerate() {
        println!(
            "{:<15} {:>6} {:>11.2} {:>11.2} {:>11.2} {:>11.2} {:>11.2} {:>11.2}",
            name,
            frames[i],
            pct(&mut render[i], 0.5),
            pct(&mut render[i], 0.9),
            pct(&mut cpu[i], 0.5),
            pct(&mut read[i], 0.5),
            pct(&mut read[i], 0.9),
            marks_read[i] as f64 / frames[i].max(1) as f64
        );
    }
}
