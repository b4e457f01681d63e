//! The mark reader against the virtual camera: planes, cylinders, occlusion, hostile
//! payloads, several marks, determinism.

use perception::geometry::pose_error;
use perception::mark::MarkDesign;
use perception::reader::RejectReason;
use perception::{MarkReader, ReaderConfig};
use sim::bench_perception::{bench_camera, occluder_over, texture_of, view_pose};
use sim::camera::{Effects, MarkTexture, Scene, SceneMark, Shape, VirtualCamera};
use std::sync::Arc;

fn scene(marks: Vec<SceneMark>, seed: u64) -> Scene {
    Scene {
        marks,
        occluders: Vec::new(),
        effects: Effects::default(),
        seed,
    }
}

fn placed(tex: &Arc<MarkTexture>, pose: perception::Pose, shape: Shape) -> SceneMark {
    SceneMark {
        texture: tex.clone(),
        camera_from_mark: pose,
        shape,
        body_colour: [90, 110, 100],
        body_half_m: 0.05,
    }
}

#[test]
fn planar_mark_reads_with_correct_pose_at_every_in_plane_rotation() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let (tex, payload) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
    for (k, roll_deg) in [10.0f64, 100.0, 190.0, 280.0].iter().enumerate() {
        let pose = view_pose(
            &cam,
            0.22,
            30f64.to_radians(),
            1.0,
            roll_deg.to_radians(),
            [10.0, -5.0],
        );
        let f = vc.render(&scene(vec![placed(&tex, pose, Shape::Plane)], k as u64));
        let r = reader.read(&f.image);
        assert_eq!(r.marks.len(), 1, "roll {roll_deg}: {:?}", r.rejected);
        let m = &r.marks[0];
        assert_eq!(
            m.payload,
            perception::MarkPayload::decode(&payload.encode().unwrap()).unwrap()
        );
        let (dt, dr) = pose_error(&m.camera_from_mark, &f.truth[0].camera_from_mark);
        assert!(
            dt < 1e-3 && dr < 0.5f64.to_radians(),
            "roll {roll_deg}: {dt} m {dr} rad"
        );
        assert!(m.reprojection_rms_px < 0.5);
    }
}

#[test]
fn mark_wrapped_on_the_bottle_reads_with_the_cylinder_model() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let (tex, payload) = texture_of(perception::objects::BOTTLE_500ML, 0).unwrap();
    let pose = view_pose(&cam, 0.19, 15f64.to_radians(), 0.3, 0.4, [0.0, 0.0]);
    let f = vc.render(&scene(
        vec![placed(&tex, pose, Shape::Cylinder { radius_m: 0.033 })],
        7,
    ));
    let r = reader.read(&f.image);
    assert_eq!(r.marks.len(), 1, "{:?}", r.rejected);
    let m = &r.marks[0];
    assert_eq!(m.payload.name, "bottle_500ml");
    assert!((m.kappa - payload.size_m / 0.033).abs() < 1e-6);
    let (dt, dr) = pose_error(&m.camera_from_mark, &f.truth[0].camera_from_mark);
    assert!(dt < 1e-3 && dr < 1f64.to_radians(), "{dt} m {dr} rad");
}

#[test]
fn half_hidden_mark_gives_no_pose_and_a_reason() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let (tex, _) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
    let mut rng = sim::camera::rng(5);
    for seed in 0..6u64 {
        let pose = view_pose(
            &cam,
            0.25,
            20f64.to_radians(),
            seed as f64,
            seed as f64 * 0.7,
            [0.0, 0.0],
        );
        let mut s = scene(vec![placed(&tex, pose, Shape::Plane)], seed);
        s.occluders
            .push(occluder_over(&cam, &pose, tex.size_m, &mut rng));
        let f = vc.render(&s);
        let r = reader.read(&f.image);
        for m in &r.marks {
            // If anything is accepted it must be right.
            let (dt, dr) = pose_error(&m.camera_from_mark, &f.truth[0].camera_from_mark);
            assert!(
                dt < 0.01 && dr < 5f64.to_radians(),
                "wrong pose accepted: {dt} {dr}"
            );
        }
        if r.marks.is_empty() {
            assert!(
                !r.rejected.is_empty(),
                "seed {seed}: hidden mark not reported"
            );
        }
    }
}

#[test]
fn hostile_payloads_are_rejected_with_the_reason() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    // A mark whose QR holds foreign text, and one whose CRC is right but rotation is not.
    let foreign = MarkDesign::from_bytes(b"https://example.com/not-a-mark", 0.06).unwrap();
    let d = perception::ObjectDescription::from_toml_str(perception::objects::TABLE).unwrap();
    let p = perception::MarkPayload::from_description(&d, 0).unwrap();
    let mut body = p.encode().unwrap();
    body.truncate(body.len() - 2);
    let q_at = 5 + 1 + p.name.len() + 1 + p.container.len() + 4 + 12 + 6;
    body[q_at..q_at + 2].copy_from_slice(&30000i16.to_le_bytes());
    body[q_at + 2..q_at + 4].copy_from_slice(&30000i16.to_le_bytes());
    let crc = perception::payload::crc16(&body);
    body.extend_from_slice(&crc.to_le_bytes());
    let bad_rotation = MarkDesign::from_bytes(&body, 0.06).unwrap();
    for design in [foreign, bad_rotation] {
        let tex = Arc::new(MarkTexture::from_design(&design, 300.0));
        let pose = view_pose(&cam, 0.2, 10f64.to_radians(), 0.0, 0.2, [0.0, 0.0]);
        let f = vc.render(&scene(vec![placed(&tex, pose, Shape::Plane)], 3));
        let r = reader.read(&f.image);
        assert!(r.marks.is_empty());
        assert_eq!(r.rejected.len(), 1);
        assert!(
            matches!(r.rejected[0].reason, RejectReason::Payload(_)),
            "{}",
            r.rejected[0].reason
        );
    }
}

#[test]
fn two_marks_in_one_frame_are_both_read() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let (juice, _) = texture_of(perception::objects::JUICE_250ML, 1).unwrap();
    let (table, _) = texture_of(perception::objects::TABLE, 2).unwrap();
    let a = view_pose(&cam, 0.30, 20f64.to_radians(), 0.5, 0.3, [-140.0, 0.0]);
    let b = view_pose(&cam, 0.30, 25f64.to_radians(), 2.5, 2.0, [140.0, 0.0]);
    let f = vc.render(&scene(
        vec![
            placed(&juice, a, Shape::Plane),
            placed(&table, b, Shape::Plane),
        ],
        11,
    ));
    let r = reader.read(&f.image);
    assert_eq!(r.marks.len(), 2, "{:?}", r.rejected);
    let mut names: Vec<_> = r
        .marks
        .iter()
        .map(|m| (m.payload.name.clone(), m.payload.mark_index))
        .collect();
    names.sort();
    assert_eq!(
        names,
        vec![("juice_250ml".to_string(), 1), ("table".to_string(), 2)]
    );
}

#[test]
fn rendering_is_deterministic_for_a_seed() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let (tex, _) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
    let pose = view_pose(&cam, 0.25, 0.3, 0.1, 0.2, [0.0, 0.0]);
    let mut s = scene(vec![placed(&tex, pose, Shape::Plane)], 42);
    s.effects.noise_sigma = 5.0;
    let a = vc.render(&s);
    let b = vc.render(&s);
    assert_eq!(a.image.as_raw(), b.image.as_raw());
    s.seed = 43;
    assert_ne!(vc.render(&s).image.as_raw(), a.image.as_raw());
}

#[test]
fn an_image_of_the_wrong_size_reads_as_nothing() {
    let reader = MarkReader::new(bench_camera(), ReaderConfig::default());
    let r = reader.read(&image::RgbImage::new(10, 7));
    assert!(r.marks.is_empty() && r.rejected.is_empty());
}

#[test]
fn blank_and_solid_magenta_frames_give_no_pose() {
    let cam = bench_camera();
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let blank = image::RgbImage::from_pixel(640, 480, image::Rgb([128, 128, 128]));
    assert!(reader.read(&blank).marks.is_empty());
    let mut img = blank.clone();
    for y in 100..300 {
        for x in 200..400 {
            img.put_pixel(x, y, image::Rgb(perception::mark::MAGENTA));
        }
    }
    let r = reader.read(&img);
    assert!(r.marks.is_empty());
    assert!(matches!(r.rejected[0].reason, RejectReason::NotABand(_)));
}

#[test]
fn cell_mark_read_reads_a_rendered_png_with_the_shipped_camera_file() {
    let cam_path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../perception/cameras/hand_camera.toml");
    let cam = perception::Camera::load(&cam_path).unwrap();
    assert_eq!(cam, bench_camera());
    let vc = VirtualCamera::new(cam);
    let (tex, _) = texture_of(perception::objects::FLASHLIGHT, 0).unwrap();
    let pose = view_pose(&cam, 0.18, 10f64.to_radians(), 0.0, 1.0, [0.0, 0.0]);
    let f = vc.render(&scene(
        vec![placed(&tex, pose, Shape::Cylinder { radius_m: 0.030 })],
        1,
    ));
    let dir = std::env::temp_dir().join(format!("sim-read-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let img = dir.join("frame.png");
    f.image.save(&img).unwrap();
    let res = perception::cli::read_image_file(&img, &cam_path).unwrap();
    let json = serde_json::to_value(perception::cli::ReadJson::from(&res)).unwrap();
    let marks = json["marks"].as_array().unwrap();
    assert_eq!(marks.len(), 1, "{json}");
    assert_eq!(marks[0]["object"], "flashlight");
    assert_eq!(marks[0]["surface"], "cylinder");
    let t = marks[0]["translation_mm"].as_array().unwrap();
    let truth = perception::geometry::translation_mm(&f.truth[0].camera_from_mark);
    for k in 0..3 {
        assert!(
            (t[k].as_f64().unwrap() - truth[k]).abs() < 1.0,
            "{t:?} vs {truth:?}"
        );
    }
    assert!(json["rejected"].as_array().unwrap().is_empty());
    // JPEG input too.
    let jpg = dir.join("frame.jpg");
    f.image.save(&jpg).unwrap();
    let res = perception::cli::read_image_file(&jpg, &cam_path).unwrap();
    assert_eq!(res.marks.len() + res.rejected.len(), 1);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cell_mark_render_then_read_round_trip() {
    let dir = std::env::temp_dir().join(format!("sim-render-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let objects = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../perception/objects");
    let out = dir.join("bottle.png");
    sim::camera::cli::run_mark_render(sim::camera::cli::MarkRenderArgs {
        object: objects.join("bottle_500ml.toml"),
        out: out.clone(),
        mark: 2,
        camera: None,
        distance_mm: 200.0,
        view_deg: 15.0,
        roll_deg: 30.0,
        blur_px: 0.7,
        noise: 3.0,
        seed: 1,
    })
    .unwrap();
    let cam = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../perception/cameras/hand_camera.toml");
    let res = perception::cli::read_image_file(&out, &cam).unwrap();
    assert_eq!(res.marks.len(), 1, "{:?}", res.rejected);
    assert_eq!(res.marks[0].payload.mark_index, 2);
    let bad = sim::camera::cli::run_mark_render(sim::camera::cli::MarkRenderArgs {
        object: objects.join("bottle_500ml.toml"),
        out: dir.join("x.png"),
        mark: 9,
        camera: None,
        distance_mm: 200.0,
        view_deg: 15.0,
        roll_deg: 0.0,
        blur_px: 0.7,
        noise: 3.0,
        seed: 1,
    });
    assert!(bad.unwrap_err().to_string().contains("--mark 9"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn edge_fit_covariance_is_the_right_order_of_magnitude() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let (tex, _) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
    let mut ratios = Vec::new();
    for seed in 0..12u64 {
        let pose = view_pose(
            &cam,
            0.2 + 0.01 * seed as f64,
            (10.0 + 3.0 * seed as f64).to_radians(),
            seed as f64,
            0.5 * seed as f64,
            [0.0, 0.0],
        );
        let mut s = scene(vec![placed(&tex, pose, Shape::Plane)], seed);
        s.effects.noise_sigma = 6.0;
        s.effects.blur_sigma_px = 1.0;
        let f = vc.render(&s);
        let r = reader.read(&f.image);
        let Some(m) = r.marks.first() else { continue };
        let e =
            m.camera_from_mark.translation.vector - f.truth[0].camera_from_mark.translation.vector;
        let cov_t = m.covariance.fixed_view::<3, 3>(3, 3).into_owned();
        let sigma = cov_t.trace().sqrt();
        assert!(sigma.is_finite() && sigma > 0.0);
        ratios.push(e.norm() / sigma);
    }
    assert!(ratios.len() >= 10);
    ratios.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let med = ratios[ratios.len() / 2];
    println!("median |error| / sigma = {med:.2} ({ratios:?})");
    assert!(
        (0.05..20.0).contains(&med),
        "covariance off by more than an order of magnitude: {med}"
    );
}

#[test]
fn a_mark_cut_by_the_image_border_gives_no_wrong_pose() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    let (tex, _) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
    let mut rejected = 0;
    for (k, off) in [[300.0, 0.0], [-290.0, 30.0], [0.0, 215.0], [20.0, -225.0]]
        .iter()
        .enumerate()
    {
        let pose = view_pose(&cam, 0.22, 0.2, k as f64, 0.3 * k as f64, *off);
        let f = vc.render(&scene(vec![placed(&tex, pose, Shape::Plane)], k as u64));
        let r = reader.read(&f.image);
        for m in &r.marks {
            let (dt, dr) = pose_error(&m.camera_from_mark, &f.truth[0].camera_from_mark);
            assert!(
                dt < 0.01 && dr < 5f64.to_radians(),
                "offset {off:?}: wrong pose {dt} {dr}"
            );
        }
        rejected += r.rejected.len();
    }
    assert!(
        rejected >= 2,
        "half-visible marks should be reported as rejected"
    );
}

#[test]
fn a_tiny_camera_renders_and_reads_without_panicking() {
    let cam = perception::Camera::pinhole(16, 16, 20.0);
    let vc = VirtualCamera::new(cam);
    let (tex, _) = texture_of(perception::objects::TABLE, 0).unwrap();
    let pose = view_pose(&cam, 0.3, 0.1, 0.0, 0.0, [0.0, 0.0]);
    let f = vc.render(&scene(vec![placed(&tex, pose, Shape::Plane)], 1));
    assert_eq!(f.image.dimensions(), (16, 16));
    let _ = MarkReader::new(cam, ReaderConfig::default()).read(&f.image);
}
