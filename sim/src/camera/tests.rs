//! The optimised renderer against the reference, pixel by pixel.

use super::*;
use crate::bench_perception::{bench_camera, cylinder_case, planar_case, texture_of};
use crate::world::{SceneSpec, World, look_at};
use nalgebra::Vector3;

/// Per-pixel comparison: (largest difference, pixels that differ at all).
fn compare(a: &RgbImage, b: &RgbImage) -> (u8, usize) {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut worst = 0u8;
    let mut differ = 0usize;
    for (p, q) in a.as_raw().chunks(3).zip(b.as_raw().chunks(3)) {
        let d = p
            .iter()
            .zip(q)
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap_or(0);
        worst = worst.max(d);
        differ += usize::from(d > 0);
    }
    (worst, differ)
}

fn assert_same(vc: &VirtualCamera, scene: &Scene, what: &str) {
    let fast = vc.render(scene);
    let reference = vc.render_reference(scene);
    let (worst, differ) = compare(&fast.image, &reference.image);
    // The same arithmetic on every value: the same image.
    assert!(
        worst == 0 && differ == 0,
        "{what}: {differ} pixels differ, by up to {worst} grey levels"
    );
    assert_eq!(fast.truth.len(), reference.truth.len());
    for (a, b) in fast.truth.iter().zip(&reference.truth) {
        assert_eq!(a.visible_fraction, b.visible_fraction);
        assert_eq!(a.px_per_module, b.px_per_module);
    }
}

#[test]
fn planar_and_occluded_frames_match_the_reference() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let (tex, _) = texture_of(perception::objects::JUICE_250ML, 0).expect("texture");
    let mut occluded = 0;
    for seed in 0..24 {
        let case = planar_case(&cam, &tex, 9000 + seed, true);
        occluded += usize::from(!case.scene.occluders.is_empty());
        assert_same(&vc, &case.scene, &format!("planar seed {seed}"));
    }
    // And with an occluder forced onto a few of them.
    for seed in 0..4 {
        let mut case = planar_case(&cam, &tex, 9100 + seed, false);
        let mut rng = rng(seed);
        case.scene
            .occluders
            .push(crate::bench_perception::occluder_over(
                &cam,
                &case.scene.marks[0].camera_from_mark,
                tex.size_m,
                &mut rng,
            ));
        assert_same(&vc, &case.scene, &format!("occluded seed {seed}"));
    }
    let _ = occluded;
}

#[test]
fn cylinder_frames_match_the_reference() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let (tex, _) = texture_of(perception::objects::BOTTLE_500ML, 0).expect("texture");
    for seed in 0..12 {
        let case = cylinder_case(&cam, &tex, 0.033, 7000 + seed);
        assert_same(&vc, &case.scene, &format!("cylinder seed {seed}"));
    }
}

#[test]
fn no_blur_no_noise_and_odd_effects_match_the_reference() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let (tex, _) = texture_of(perception::objects::JUICE_250ML, 0).expect("texture");
    let base = planar_case(&cam, &tex, 42, false).scene;
    for (blur, noise) in [(0.0, 0.0), (0.0, 3.0), (1.4, 0.0), (2.5, 8.0)] {
        let mut s = base.clone();
        s.effects.blur_sigma_px = blur;
        s.effects.noise_sigma = noise;
        s.effects.light_gain = 1.3;
        s.effects.light_gradient = [0.4, -0.3];
        assert_same(&vc, &s, &format!("blur {blur} noise {noise}"));
    }
}

/// The frames `cell demo` takes on the paper scene: search views with several marks
/// (planes and cylinders, the table's marks) and close views at zoom 1 and 2.
#[test]
fn paper_scene_views_match_the_reference() {
    let mut world = World::new(&SceneSpec::paper(), 1).expect("paper scene");
    let cam = perception::Camera::from_toml_str(perception::cameras::HAND_CAMERA).expect("camera");
    let vc = VirtualCamera::new(cam);
    let zoomed = vc.zoomed(2.0);
    let t = &world.spec().table;
    let c = (t.robot_from_table
        * nalgebra::Point3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, 0.06))
    .coords;
    let mut marks_seen = 0;
    for az in [180.0f64, 90.0, 0.0] {
        let (s, e) = (az.to_radians(), 35f64.to_radians());
        let dir = Vector3::new(s.cos() * e.cos(), s.sin() * e.cos(), e.sin());
        let eye = look_at(&(c + dir * 0.42), &c);
        let hand = eye * world.spec().hand_from_camera.inverse();
        world.place_hand(&hand, 0.08);
        let scene = world.camera_scene(&world.robot_from_camera());
        marks_seen += scene.marks.len();
        assert_same(&vc, &scene, &format!("search view {az}"));
        if let Some(m) = world.visible_marks(&world.robot_from_camera()).first() {
            let p = m.robot_from_mark.translation.vector;
            let close = look_at(&(p + (eye.translation.vector - p).normalize() * 0.3), &p);
            world.place_hand(&(close * world.spec().hand_from_camera.inverse()), 0.08);
            let scene = world.camera_scene(&world.robot_from_camera());
            assert_same(&vc, &scene, &format!("close view {az}"));
            assert_same(&zoomed, &scene, &format!("close view {az}, zoom 2"));
        }
    }
    assert!(marks_seen >= 3, "the search views see {marks_seen} marks");
}

#[test]
fn a_mark_behind_the_camera_or_edge_on_is_handled_like_the_reference() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let (tex, _) = texture_of(perception::objects::BOTTLE_500ML, 0).expect("texture");
    let base = cylinder_case(&cam, &tex, 0.033, 3).scene;
    // Straddling the camera plane, and nearly edge-on, next to a normal mark.
    let mut near = base.marks[0].clone();
    near.camera_from_mark = Pose::from_parts(
        nalgebra::Translation3::new(0.01, 0.0, 0.01),
        nalgebra::UnitQuaternion::from_euler_angles(1.2, 0.3, 0.0),
    );
    let mut edge = base.marks[0].clone();
    edge.shape = Shape::Plane;
    edge.camera_from_mark = Pose::from_parts(
        nalgebra::Translation3::new(-0.03, 0.01, 0.2),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 89.9f64.to_radians(), 0.0),
    );
    let mut s = base.clone();
    s.marks.push(near);
    s.marks.push(edge);
    assert_same(&vc, &s, "near and edge-on marks");
}
