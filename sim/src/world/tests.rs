//! Tests of the world as `cell-sim` uses it: moves, collisions, sensors, grasp and release,
//! the camera's view.

use super::spec::{ObjectSpec, SceneSpec, pose_m_deg};
use super::*;
use nalgebra::{Point3, Vector3};
use perception::description::ObjectDescription;

/// A box standing on its base, `x`, `y`, `z` sizes in mm, one small mark on top.
fn box_description(name: &str, size_mm: [f64; 3]) -> ObjectDescription {
    let mark = (size_mm[0].min(size_mm[1]) * 0.8).clamp(5.0, 60.0);
    let text = format!(
        r#"name = "{name}"
kind = "object"
container = "bin_a"
[shape]
x_min_mm = {x0}
x_max_mm = {x1}
y_min_mm = {y0}
y_max_mm = {y1}
z_min_mm = 0.0
z_max_mm = {z}
[[marks]]
size_mm = {mark}
surface = "plane"
translation_mm = [0.0, 0.0, {z}]
rpy_deg = [0.0, 0.0, 0.0]
"#,
        x0 = -size_mm[0] / 2.0,
        x1 = size_mm[0] / 2.0,
        y0 = -size_mm[1] / 2.0,
        y1 = size_mm[1] / 2.0,
        z = size_mm[2],
    );
    ObjectDescription::from_toml_str(&text).unwrap()
}

fn scene_with(objects: Vec<(ObjectDescription, Pose)>, noise_m: f64) -> SceneSpec {
    let mut s = SceneSpec::empty("test");
    s.sensor_noise_m = noise_m;
    s.objects = objects
        .into_iter()
        .map(|(description, robot_from_object)| ObjectSpec {
            description,
            robot_from_object,
            hidden_marks: vec![],
        })
        .collect();
    s
}

/// The hand pointing straight down with its fingertip centre at `p`, jaw along robot -y.
fn down_at(p: [f64; 3]) -> Pose {
    pose_m_deg(p, [180.0, 0.0, 0.0])
}

#[test]
fn the_hand_starts_free_and_moving_into_an_object_collides() {
    let mut w = World::new(&SceneSpec::paper(), 1).unwrap();
    assert!(w.collisions().is_empty());
    assert!(w.grasped().is_none());
    // Above the juice pack (top at 105 mm), jaw nearly closed, then straight down.
    let juice = w.object_index("juice_250ml").unwrap();
    assert_eq!(w.move_hand(&down_at([0.54, 0.0, 0.25]), 0.02), None);
    let c = w
        .move_hand(&down_at([0.54, 0.0, 0.06]), 0.02)
        .expect("a collision");
    assert_eq!(c.obstacle, Obstacle::Object(juice));
    assert!(matches!(
        c.mover,
        Mover::Hand(HandPart::LeftFinger | HandPart::RightFinger)
    ));
    // Found at the top face, within a sub-step of it.
    assert!(
        (c.robot_from_hand.translation.z - 0.105).abs() < 0.003,
        "{c:?}"
    );
    assert!((c.point_m.z - 0.105).abs() < 0.003, "{c:?}");
    assert!(c.what.contains("juice_250ml"), "{}", c.what);
    assert_eq!(c.move_count, 2);
    // The hand went on (kinematic world); staying in contact is not a new collision.
    assert!((w.hand_pose().translation.z - 0.06).abs() < 1e-12);
    assert_eq!(w.move_hand(&down_at([0.54, 0.0, 0.07]), 0.02), None);
    // Going down further, the palm meets the pack's top, then the fingertips the table.
    let c = w
        .move_hand(&down_at([0.54, 0.0, -0.002]), 0.02)
        .expect("the palm");
    assert_eq!(
        (c.mover, c.obstacle),
        (Mover::Hand(HandPart::Palm), Obstacle::Object(juice))
    );
    assert!(
        (c.robot_from_hand.translation.z - 0.015).abs() < 0.003,
        "{c:?}"
    );
    let all: Vec<(Mover, Obstacle)> = w
        .collisions()
        .iter()
        .map(|c| (c.mover, c.obstacle))
        .collect();
    assert_eq!(
        all.len(),
        5,
        "both fingers, the palm, both fingers: {all:?}"
    );
    assert!(all[3..].contains(&(Mover::Hand(HandPart::LeftFinger), Obstacle::Table)));
    assert!(all[3..].contains(&(Mover::Hand(HandPart::RightFinger), Obstacle::Table)));
    // Non-finite poses are ignored.
    let mut bad = w.hand_pose();
    bad.translation.x = f64::NAN;
    assert_eq!(w.move_hand(&bad, 0.05), None);
    assert!(w.hand_pose().translation.x.is_finite());
}

#[test]
fn a_fast_move_through_a_thin_object_is_caught() {
    // A 2 mm sheet standing across the hand's path.
    let sheet = box_description("sheet", [2.0, 150.0, 150.0]);
    let s = scene_with(vec![(sheet, pose_m_deg([0.55, 0.0, 0.0], [0.0; 3]))], 0.0);
    let mut w = World::new(&s, 1).unwrap();
    assert_eq!(w.move_hand(&down_at([0.40, 0.0, 0.20]), 0.05), None);
    assert_eq!(w.move_hand(&down_at([0.40, 0.0, 0.10]), 0.05), None);
    // 300 mm sideways in one call, fingertips 50 mm below the sheet's top.
    let c = w
        .move_hand(&down_at([0.70, 0.0, 0.10]), 0.05)
        .expect("no tunnelling");
    assert_eq!(c.obstacle, Obstacle::Object(0));
    // The first contact: the fingers' leading face reaches x = 0.549 at hand x = 0.534.
    let x = c.robot_from_hand.translation.x;
    assert!((0.532..0.538).contains(&x), "{x}");
    // A rotation sweeps too: a hand turning 90° about a vertical axis next to the sheet.
    let s = scene_with(
        vec![(
            box_description("sheet", [2.0, 150.0, 300.0]),
            pose_m_deg([0.55, 0.0, 0.0], [0.0; 3]),
        )],
        0.0,
    );
    let mut w = World::new(&s, 1).unwrap();
    let start = pose_m_deg([0.50, 0.0, 0.10], [180.0, 0.0, 0.0]);
    assert_eq!(w.move_hand(&start, 0.0), None);
    // The palm (130 mm along the jaw) swings through the sheet at x = 0.55.
    let turned = pose_m_deg([0.50, 0.0, 0.10], [180.0, 0.0, 90.0]);
    assert!(w.move_hand(&turned, 0.0).is_some());
}

#[test]
fn closing_on_an_object_is_not_a_collision_and_grasp_carries_it_into_a_container() {
    let mut w = World::new(&SceneSpec::paper(), 7).unwrap();
    let juice = w.object_index("juice_250ml").unwrap();
    let o = w.objects()[juice].clone();
    // The description's "wide grip from azimuth 180": from the robot's -y side here.
    let grasp = o.robot_from_object * o.description.grasps[5];
    let standoff = grasp * nalgebra::Translation3::new(0.0, 0.0, -0.08);
    let above = nalgebra::Translation3::new(0.0, 0.0, 0.25) * standoff;
    assert_eq!(w.move_hand(&above, 0.065), None);
    assert_eq!(w.move_hand(&standoff, 0.065), None);
    assert_eq!(w.move_hand(&grasp, 0.065), None);
    let (i, width) = w.object_between_fingers().expect("between the fingers");
    assert_eq!(i, juice);
    assert!((width - 0.045).abs() < 1e-6, "{width}");
    assert!(matches!(w.grasp(5), Err(WorldError::NoSuchObject { .. })));
    assert!(matches!(w.grasp(0), Err(WorldError::NotBetweenFingers(0))));
    // Close onto it, a little too far (the jaw squeezes): no collision.
    assert_eq!(w.move_hand(&grasp, width - 0.0005), None);
    w.grasp(juice).unwrap();
    assert!(matches!(
        w.grasp(juice),
        Err(WorldError::AlreadyGrasping(_))
    ));
    assert_eq!(w.grasped(), Some(juice));
    assert_eq!(w.objects()[juice].state, ObjectState::Grasped);
    // Lift: it comes along rigidly.
    let lifted = nalgebra::Translation3::new(0.0, 0.0, 0.2) * grasp;
    assert_eq!(w.move_hand(&lifted, width - 0.0005), None);
    let p = w.objects()[juice].robot_from_object;
    assert!((p.translation.z - 0.2).abs() < 1e-9);
    assert!(
        (p.translation.vector.xy() - o.robot_from_object.translation.vector.xy()).norm() < 1e-9
    );
    // The sensors do not see the held object.
    for k in 0..6 {
        if let Some(d) = w.sense_exact(k) {
            panic!("sensor {k} sees {d}");
        }
    }
    // Over bin_b (bottom of the pack 130 mm above the floor of the bin), and let go.
    let bin = &w.spec().containers[1];
    assert_eq!(bin.name, "bin_b");
    let over = bin.robot_from_container.translation.vector + Vector3::new(0.0, 0.0, 0.19);
    let target = Pose::from_parts(nalgebra::Translation3::from(over), grasp.rotation);
    assert_eq!(w.move_hand(&target, width - 0.0005), None);
    let r = w.release().expect("released");
    assert_eq!(r.object, juice);
    assert_eq!(r.state, ObjectState::InContainer("bin_b".into()));
    assert_eq!(r.support, Support::Container(1));
    assert!((r.drop_m - 0.13).abs() < 1e-3, "{}", r.drop_m);
    let p = w.objects()[juice].robot_from_object;
    assert!(p.translation.z.abs() < 1e-3, "{p:?}");
    // Upright still.
    assert!((p.rotation * Vector3::z()).z > 0.9999);
    assert_eq!(w.grasped(), None);
    assert!(w.release().is_none());
    // Opening the jaw now touches nothing new.
    assert_eq!(w.move_hand(&target, 0.1), None);
    assert!(w.collisions().is_empty(), "{:?}", w.collisions());
}

#[test]
fn release_over_the_table_and_the_floor() {
    let mut w = World::new(&SceneSpec::paper(), 7).unwrap();
    let juice = w.object_index("juice_250ml").unwrap();
    let o = w.objects()[juice].clone();
    let grasp = o.robot_from_object * o.description.grasps[5];
    let up = nalgebra::Translation3::new(0.0, 0.0, 0.25);
    w.move_hand(
        &(up * grasp * nalgebra::Translation3::new(0.0, 0.0, -0.08)),
        0.065,
    );
    w.move_hand(
        &(grasp * nalgebra::Translation3::new(0.0, 0.0, -0.08)),
        0.065,
    );
    w.move_hand(&grasp, 0.065);
    w.move_hand(&grasp, 0.045);
    w.grasp(juice).unwrap();
    // Over a free part of the table, tilted by 20° about the jaw: it lands level.
    let over = Pose::from_parts(
        nalgebra::Translation3::new(0.40, -0.12, 0.20),
        grasp.rotation * nalgebra::UnitQuaternion::from_euler_angles(0.0, 20f64.to_radians(), 0.0),
    );
    assert_eq!(w.move_hand(&over, 0.045), None);
    let r = w.release().unwrap();
    assert_eq!(r.state, ObjectState::OnTable);
    assert_eq!(r.support, Support::Table);
    let body = body::Body::of_object(&r.robot_from_object, &o.description.shape);
    let bottom = body
        .corners()
        .iter()
        .map(|c| c.z)
        .fold(f64::INFINITY, f64::min);
    assert!(bottom.abs() < 1e-3, "{bottom}");
    assert!((r.robot_from_object.rotation * Vector3::z()).z > 0.9999);
    // Another one dropped beside everything: the floor.
    let mut w = World::new(&SceneSpec::paper(), 7).unwrap();
    w.move_hand(
        &(up * grasp * nalgebra::Translation3::new(0.0, 0.0, -0.08)),
        0.065,
    );
    w.move_hand(
        &(grasp * nalgebra::Translation3::new(0.0, 0.0, -0.08)),
        0.065,
    );
    w.move_hand(&grasp, 0.065);
    w.grasp(juice).unwrap();
    let away = Pose::from_parts(nalgebra::Translation3::new(0.2, 0.6, 0.3), grasp.rotation);
    w.move_hand(&away, 0.045);
    let r = w.release().unwrap();
    assert_eq!(r.support, Support::Floor);
    assert_eq!(r.state, ObjectState::Elsewhere);
}

#[test]
fn sensors_see_what_is_in_front_at_the_right_distance() {
    // A wide board, its top 50 mm below the fingertips.
    let board = box_description("board", [300.0, 300.0, 20.0]);
    let s = scene_with(vec![(board, pose_m_deg([0.55, 0.0, 0.0], [0.0; 3]))], 0.0);
    let mut w = World::new(&s, 3).unwrap();
    assert_eq!(w.move_hand(&down_at([0.55, 0.0, 0.07]), 0.1), None);
    let h = w.hand().clone();
    let mut out = [0f32; 6];
    w.sense(&mut out);
    for (k, v) in out.iter().enumerate() {
        // Expected: the shortest of the bundle's rays to the plane 50 mm below the apex.
        let cone = h.cone(k, 0.1).unwrap();
        let axis =
            nalgebra::Unit::new_normalize(w.hand_pose().rotation * cone.direction.into_inner());
        let best_cos = sensing::ray_directions(&axis, cone.half_angle_rad)
            .iter()
            .map(|d| -d.z)
            .fold(0.0, f64::max);
        let want = 0.05 / best_cos;
        assert!((*v as f64 - want).abs() < 1e-4, "sensor {k}: {v} vs {want}");
    }
    // With noise: within a few σ, deterministic in the seed.
    let s = scene_with(
        vec![(
            box_description("board", [300.0, 300.0, 20.0]),
            pose_m_deg([0.55, 0.0, 0.0], [0.0; 3]),
        )],
        0.002,
    );
    let read = |seed| {
        let mut w = World::new(&s, seed).unwrap();
        w.move_hand(&down_at([0.55, 0.0, 0.07]), 0.1);
        let mut v = [0f32; 8];
        w.sense(&mut v);
        v
    };
    let a = read(11);
    assert_eq!(a, read(11));
    assert_ne!(a, read(12));
    for (k, v) in a.iter().take(6).enumerate() {
        assert!((*v as f64 - out[k] as f64).abs() < 0.01, "{k}: {v}");
    }
    assert!(
        a[6].is_infinite() && a[7].is_infinite(),
        "beyond the sensor count"
    );
}

#[test]
fn nothing_in_range_reads_infinity() {
    let mut w = World::new(&SceneSpec::paper(), 1).unwrap();
    let mut out = [0f32; 6];
    w.sense(&mut out);
    assert!(out.iter().all(|v| v.is_infinite()), "{out:?}");
    // The table is seen when it is close.
    w.move_hand(&down_at([0.35, 0.0, 0.05]), 0.1);
    w.sense(&mut out);
    assert!(
        out[..4]
            .iter()
            .all(|v| v.is_finite() && *v > 0.045 && *v < 0.06),
        "{out:?}"
    );
}

#[test]
fn an_object_in_the_blind_spot_between_the_cones_is_not_seen() {
    // A 10 mm pin, 150 mm tall, straight ahead of the middle of the open jaw, its top 40 mm
    // below the fingertips (the table is beyond the range).
    let pin = || box_description("pin", [10.0, 10.0, 150.0]);
    let s = scene_with(vec![(pin(), pose_m_deg([0.55, 0.0, 0.0], [0.0; 3]))], 0.0);
    let mut w = World::new(&s, 1).unwrap();
    let mut out = [0f32; 6];
    // Coming down, it is not seen (until the table comes in range) while the fingers
    // straddle it, and the palm hits it (the paper's blind-spot failure).
    for k in 0..=7 {
        let z = 0.19 - 0.01 * k as f64;
        assert_eq!(w.move_hand(&down_at([0.55, 0.0, z]), 0.1), None, "{z}");
        w.sense(&mut out);
        assert!(out.iter().all(|v| v.is_infinite()), "{z}: {out:?}");
    }
    let c = w
        .move_hand(&down_at([0.55, 0.0, 0.05]), 0.1)
        .expect("the palm hits the pin");
    assert_eq!(
        (c.mover, c.obstacle),
        (Mover::Hand(HandPart::Palm), Obstacle::Object(0))
    );
    // The same pin under the left fingertip (hand y = -robot y here) is seen.
    let s = scene_with(vec![(pin(), pose_m_deg([0.55, -0.06, 0.0], [0.0; 3]))], 0.0);
    let mut w = World::new(&s, 1).unwrap();
    w.move_hand(&down_at([0.55, 0.0, 0.19]), 0.1);
    w.sense(&mut out);
    let tip = out[0].min(out[1]);
    assert!((0.0399..0.05).contains(&tip), "{out:?}");
    assert!(out[2].is_infinite() && out[3].is_infinite(), "{out:?}");
}

fn front_camera() -> Pose {
    look_at(
        &Vector3::new(0.23, 0.0, 0.28),
        &Vector3::new(0.55, 0.0, 0.06),
    )
}

#[test]
fn the_front_view_sees_the_juice_pack_not_the_flashlight_behind_it() {
    let w = World::new(&SceneSpec::paper(), 1).unwrap();
    let (bottle, juice, torch) = (0, 1, 2);
    let seen: Vec<(MarkOwner, usize)> = w
        .visible_marks(&front_camera())
        .iter()
        .map(|v| (v.owner, v.mark))
        .collect();
    assert!(seen.contains(&(MarkOwner::Object(juice), 0)), "{seen:?}");
    assert!(!seen.contains(&(MarkOwner::Object(juice), 1)), "faces away");
    assert!(seen.contains(&(MarkOwner::Object(bottle), 2)), "{seen:?}");
    assert!(
        !seen.contains(&(MarkOwner::Object(bottle), 0)),
        "faces away"
    );
    assert!(
        !seen.iter().any(|s| s.0 == MarkOwner::Object(torch)),
        "{seen:?}"
    );
    assert!(seen.iter().any(|s| s.0 == MarkOwner::Table), "{seen:?}");
    // Its mark faces the camera: without the juice pack it is seen.
    let mut s = SceneSpec::paper();
    s.objects.remove(juice);
    let w = World::new(&s, 1).unwrap();
    let seen: Vec<(MarkOwner, usize)> = w
        .visible_marks(&front_camera())
        .iter()
        .map(|v| (v.owner, v.mark))
        .collect();
    assert!(seen.contains(&(MarkOwner::Object(1), 1)), "{seen:?}");
    // Hidden marks never are: from above, the flashlight's top mark would face the camera.
    let above = look_at(
        &Vector3::new(0.65, 0.0, 0.35),
        &Vector3::new(0.65, 0.0, 0.0),
    );
    assert!(
        !w.visible_marks(&above)
            .iter()
            .any(|v| v.owner == MarkOwner::Object(1) && v.mark == 0)
    );
    let mut s2 = s.clone();
    s2.objects[1].hidden_marks.clear();
    let w2 = World::new(&s2, 1).unwrap();
    assert!(
        w2.visible_marks(&above)
            .iter()
            .any(|v| v.owner == MarkOwner::Object(1) && v.mark == 0)
    );
}

#[test]
fn a_rendered_view_reads_back_the_true_pose() {
    use crate::camera::VirtualCamera;
    use perception::{MarkReader, ReaderConfig};
    let cam = crate::bench_perception::bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = MarkReader::new(cam, ReaderConfig::default());
    // A random scene with a renamed copy (its marks must carry the unique name).
    let (spec, obj) = (0..200u64)
        .find_map(|seed| {
            let s = SceneSpec::random(seed);
            let i = s
                .objects
                .iter()
                .position(|o| o.name().starts_with("juice_250ml_") && o.hidden_marks.is_empty())?;
            // Alone on the table (its neighbours there may cover the mark).
            let mut alone = s.clone();
            alone.objects = vec![s.objects[i].clone()];
            Some((alone, 0))
        })
        .expect("a scene with a second juice pack");
    let mut w = World::new(&spec, 5).unwrap();
    let o = w.objects()[obj].clone();
    let robot_from_mark = o.robot_from_object * o.description.marks[0].object_from_mark;
    let centre = robot_from_mark.translation.vector;
    let normal = robot_from_mark.rotation * Vector3::z();
    // 250 mm along the mark's normal, tilted 20° up.
    let eye = centre + (normal + Vector3::new(0.0, 0.0, 0.36)).normalize() * 0.25;
    let camera = look_at(&eye, &centre);
    let scene = w.camera_scene(&camera);
    assert!(!scene.marks.is_empty());
    let frame = vc.render(&scene);
    let result = reader.read(&frame.image);
    let read = result
        .marks
        .iter()
        .find(|m| m.payload.name == o.name && m.payload.mark_index == 0)
        .unwrap_or_else(|| panic!("not read: {:?} {:?}", result.marks.len(), result.rejected));
    let truth = camera.inverse() * robot_from_mark;
    let (dt, dr) = perception::geometry::pose_error(&read.camera_from_mark, &truth);
    assert!(
        dt < 0.004 && dr < 3f64.to_radians(),
        "{dt} m, {} deg",
        dr.to_degrees()
    );
    // The camera's own scene is deterministic in the world's seed, and textures are cached.
    let again = w.camera_scene(&camera);
    assert!(std::sync::Arc::ptr_eq(
        &scene.marks[0].texture,
        &again.marks[0].texture
    ));
    let _ = Point3::<f64>::origin();
}

#[test]
fn bad_scenes_are_refused() {
    let mut s = SceneSpec::paper();
    s.robot_from_hand_home = down_at([0.54, 0.0, 0.05]);
    s.home_opening_m = 0.02;
    let e = World::new(&s, 1).unwrap_err().to_string();
    assert!(
        e.contains("robot_from_hand_home") && e.contains("juice_250ml"),
        "{e}"
    );
    let mut s = SceneSpec::paper();
    s.objects[0].hidden_marks = vec![9];
    assert!(World::new(&s, 1).is_err());
}

#[test]
fn place_hand_jumps_and_reports_what_it_lands_in() {
    let mut w = World::new(&SceneSpec::paper(), 1).unwrap();
    let c = w
        .place_hand(&down_at([0.54, 0.0, 0.06]), 0.02)
        .expect("in the pack");
    assert_eq!(c.obstacle, Obstacle::Object(1));
    assert_eq!(c.step, 1);
    assert!((w.hand_pose().translation.z - 0.06).abs() < 1e-12);
    assert_eq!(w.place_hand(&down_at([0.54, 0.0, 0.30]), 0.02), None);
    // Closing while the arm still creeps is fine too.
    let o = w.objects()[1].clone();
    let grasp = o.robot_from_object * o.description.grasps[5];
    assert_eq!(w.place_hand(&grasp, 0.065), None);
    let creep = grasp * nalgebra::Translation3::new(0.0, 0.0, 0.002);
    assert_eq!(w.move_hand(&creep, 0.044), None);
    assert!(w.collisions().len() == 2, "{:?}", w.collisions());
}

#[test]
fn random_worlds_build_and_are_seen() {
    for seed in 0..30 {
        let s = SceneSpec::random(seed);
        let w = World::new(&s, seed).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let seen = w.visible_marks(&front_camera());
        assert!(!seen.is_empty(), "seed {seed}");
        for v in &seen {
            if let MarkOwner::Object(i) = v.owner {
                assert!(!w.objects()[i].hidden_marks.contains(&v.mark));
            }
        }
    }
}

/// The scenes a diagnosis looks at: `DIAG_SEEDS` (comma-separated), else `default`.
fn diag_seeds(default: &str) -> Vec<u64> {
    std::env::var("DIAG_SEEDS")
        .unwrap_or(default.into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

#[test]
#[ignore]
fn diag_never_seen() {
    let seeds = diag_seeds("3013");
    for seed in seeds {
        let s = SceneSpec::random(seed);
        let t = &s.table;
        let c =
            (t.robot_from_table * Point3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, 0.06)).coords;
        let mut views = vec![];
        for az in [180.0f64, 135.0, 225.0, 90.0, 270.0, 0.0, 45.0, 315.0] {
            for el in [35.0f64, 25.0] {
                let (a, e) = (az.to_radians(), el.to_radians());
                let dir = Vector3::new(a.cos() * e.cos(), a.sin() * e.cos(), e.sin());
                views.push((format!("az{az}el{el}"), look_at(&(c + dir * 0.42), &c)));
            }
        }
        views.push((
            "top".into(),
            look_at(&(c + Vector3::new(-0.05, 0.0, 0.45)), &c),
        ));
        // The supervisor's edge views (at 35°, 300 mm from points 90 mm in from the edge).
        let (d, wd) = (t.size_m[0], t.size_m[1]);
        for (name, x, y, ox, oy) in [
            ("nearR", 0.09, wd / 6.0, -1.0, 0.0),
            ("nearC", 0.09, wd / 2.0, -1.0, 0.0),
            ("nearL", 0.09, wd * 5.0 / 6.0, -1.0, 0.0),
            ("right1", d * 0.25, 0.09, 0.0, -1.0),
            ("right2", d * 0.6, 0.09, 0.0, -1.0),
            ("left1", d * 0.25, wd - 0.09, 0.0, 1.0),
            ("left2", d * 0.6, wd - 0.09, 0.0, 1.0),
        ] {
            let p = (t.robot_from_table * Point3::new(x, y, 0.06)).coords;
            let e = 35f64.to_radians();
            let dir = Vector3::new(ox * e.cos(), oy * e.cos(), e.sin());
            views.push((name.into(), look_at(&(p + dir * 0.30), &p)));
        }
        let w = World::new(&s, seed).unwrap();
        println!("== seed {seed}: {} objects", s.objects.len());
        for (i, o) in s.objects.iter().enumerate() {
            let p = o.robot_from_object.translation.vector;
            println!(
                "  obj {i} {} at ({:.3},{:.3}) hidden {:?}",
                o.description.name, p.x, p.y, o.hidden_marks
            );
            for (k, m) in o.description.marks.iter().enumerate() {
                if o.hidden_marks.contains(&k) {
                    continue;
                }
                let rm = o.robot_from_object * m.object_from_mark;
                let n = rm.rotation * Vector3::z();
                let az = n.y.atan2(n.x).to_degrees();
                let mut line = format!(
                    "    mark {k} normal az {az:.0} el {:.0}:",
                    n.z.asin().to_degrees()
                );
                // alone
                let mut alone = s.clone();
                alone.objects = vec![o.clone()];
                let wa = World::new(&alone, seed).unwrap();
                for (name, v) in &views {
                    let centre = rm.translation.vector;
                    let ang = n
                        .dot(&(v.translation.vector - centre).normalize())
                        .acos()
                        .to_degrees();
                    let seen = w
                        .visible_marks(v)
                        .iter()
                        .any(|x| x.owner == MarkOwner::Object(i) && x.mark == k);
                    let seen_alone = wa
                        .visible_marks(v)
                        .iter()
                        .any(|x| x.owner == MarkOwner::Object(0) && x.mark == k);
                    if ang < 80.0 {
                        line += &format!(
                            " {name}:{ang:.0}{}{}",
                            if seen { "S" } else { "-" },
                            if seen_alone { "A" } else { "-" }
                        );
                    }
                }
                println!("{line}");
            }
        }
    }
}

/// Diagnosis (not a test): for every mark of every object of the scenes `DIAG_SEEDS` names,
/// whether a camera within the arm's reach can see it ([`World::knowable`]), hidden or not.
#[test]
#[ignore]
fn diag_knowable() {
    let seeds = diag_seeds("10001");
    for seed in seeds {
        let s = SceneSpec::random(seed);
        let mut w = World::new(&s, seed).unwrap();
        println!("== seed {seed}: {} objects", s.objects.len());
        for (i, o) in s.objects.iter().enumerate() {
            let p = o.robot_from_object.translation.vector;
            let mut line = String::new();
            let mut any = false;
            for (k, m) in o.description.marks.iter().enumerate() {
                let n = (o.robot_from_object * m.object_from_mark).rotation * Vector3::z();
                let ok = w.knowable(i, k);
                any |= ok && !o.hidden_marks.contains(&k);
                line += &format!(
                    " m{k}{}(az {:.0} el {:.0}):{}",
                    if o.hidden_marks.contains(&k) {
                        " hidden"
                    } else {
                        ""
                    },
                    n.y.atan2(n.x).to_degrees(),
                    n.z.asin().to_degrees(),
                    if ok { "ok" } else { "NO" }
                );
            }
            println!(
                "  obj {i} {} at ({:.3},{:.3}) {}{line}",
                o.description.name,
                p.x,
                p.y,
                if any { "ok" } else { "UNKNOWABLE" }
            );
        }
    }
}

/// Diagnosis (not a test): which objects of `DIAG_SEEDS` scenes (each alone on the table) a
/// ring of low views from beside the table would see a mark of, head-on enough to read.
#[test]
#[ignore]
fn diag_sweep() {
    use perception::description::Surface;
    let seeds = diag_seeds("10001");
    let only: Vec<String> = std::env::var("DIAG_ONLY")
        .map(|s| s.split(',').map(String::from).collect())
        .unwrap_or_default();
    let dist: f64 = std::env::var("DIAG_DIST")
        .map(|s| s.parse().unwrap())
        .unwrap_or(0.35);
    let (mut total, mut covered) = (0, 0);
    let mut sets: Vec<Vec<String>> = vec![];
    for seed in seeds {
        let s = SceneSpec::random(seed);
        let t = &s.table;
        let (d, wd) = (t.size_m[0], t.size_m[1]);
        // Points looked at (table-local x, y, height), and azimuths (robot frame) looked from.
        let mut views = vec![];
        let pts: [(f64, f64); 9] = [
            (0.12, wd / 6.0),
            (0.12, wd / 2.0),
            (0.12, wd * 5.0 / 6.0),
            (0.3, wd / 6.0),
            (0.3, wd / 2.0),
            (0.3, wd * 5.0 / 6.0),
            (0.48, wd / 6.0),
            (0.48, wd / 2.0),
            (0.48, wd * 5.0 / 6.0),
        ];
        for &(x, y) in &pts {
            for az in [180.0f64, 135.0, 225.0, 90.0, 270.0, 45.0, 315.0] {
                let c = (t.robot_from_table * Point3::new(x.min(d), y, 0.08)).coords;
                for el in [15.0f64, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0] {
                    let (a, e) = (az.to_radians(), el.to_radians());
                    let dir = Vector3::new(a.cos() * e.cos(), a.sin() * e.cos(), e.sin());
                    let cam = look_at(&(c + dir * dist), &c);
                    // Hand corners (camera frame), roughly.
                    let free = [-0.14, 0.02].iter().all(|&hx| {
                        [-0.04, 0.04].iter().all(|&hy| {
                            [0.0, 0.14].iter().all(|&hz| {
                                let p = cam * Point3::new(hx, hy, hz);
                                let l = t.robot_from_table.inverse_transform_point(&p);
                                let over =
                                    l.x > -0.03 && l.x < d + 0.03 && l.y > -0.03 && l.y < wd + 0.03;
                                l.z >= 0.03 && (!over || p.z >= 0.215) && p.x <= 0.9
                            })
                        })
                    });
                    if free {
                        views.push((format!("({x:.2},{y:.2})az{az}el{el}"), cam));
                        break;
                    }
                }
            }
        }
        for (i, o) in s.objects.iter().enumerate() {
            if !only.is_empty() && !only.contains(&format!("{seed}:{}", o.description.name)) {
                continue;
            }
            let mut alone = s.clone();
            alone.objects = vec![o.clone()];
            let mut w = World::new(&alone, seed).unwrap();
            w.hand_pose = pose_m_deg([-0.5, 0.0, 0.9], [180.0, 0.0, 0.0]);
            let mut hits = vec![];
            for (name, v) in &views {
                for vm in w.visible_marks(v) {
                    if vm.owner != MarkOwner::Object(0) {
                        continue;
                    }
                    let m = &o.description.marks[vm.mark];
                    let limit = if matches!(m.surface, Surface::Plane) {
                        60.0f64
                    } else {
                        40.0
                    };
                    let c = vm.camera_from_mark.translation.vector;
                    let n = vm.camera_from_mark.rotation * Vector3::z();
                    let ang = n.dot(&(-c.normalize())).acos().to_degrees();
                    let (u, vv) = (900.0 * c.x / c.z, 900.0 * c.y / c.z);
                    if ang <= limit && u.abs() < 290.0 && vv.abs() < 210.0 && c.z < 0.5 {
                        hits.push(format!("{name}:m{}@{ang:.0}", vm.mark));
                    }
                }
            }
            total += 1;
            {
                let mut names: Vec<String> = hits
                    .iter()
                    .map(|h| h.split(':').next().unwrap().to_string())
                    .collect();
                names.dedup();
                sets.push(names);
            }
            if !hits.is_empty() {
                covered += 1;
            }
            if !only.is_empty() || hits.is_empty() {
                println!(
                    "seed {seed} obj {i} {}: {} views, {:?}",
                    o.description.name,
                    views.len(),
                    &hits[..hits.len().min(4)]
                );
            }
        }
    }
    println!("covered {covered}/{total}");
    // Greedy cover.
    let mut left: Vec<Vec<String>> = sets.into_iter().filter(|s| !s.is_empty()).collect();
    while !left.is_empty() {
        let mut count: std::collections::BTreeMap<String, usize> = Default::default();
        for s in &left {
            for n in s {
                *count.entry(n.clone()).or_default() += 1;
            }
        }
        let Some((best, c)) = count.into_iter().max_by_key(|(_, c)| *c) else {
            break;
        };
        println!("pick {best}: {c} (left {})", left.len());
        left.retain(|s| !s.contains(&best));
    }
}

#[test]
fn a_still_hand_reads_fresh_noise_about_the_same_surfaces_and_a_moved_one_new_ones() {
    let mut w = World::new(&SceneSpec::paper(), 1).unwrap();
    w.move_hand(&down_at([0.35, 0.0, 0.05]), 0.1);
    let exact: Vec<Option<f64>> = (0..6).map(|i| w.sense_exact(i)).collect();
    let (mut a, mut b) = ([0f32; 6], [0f32; 6]);
    w.sense(&mut a);
    w.sense(&mut b);
    assert_ne!(a, b, "the noise is drawn anew each time");
    for (k, e) in exact.iter().enumerate() {
        match e {
            Some(d) => {
                assert!((f64::from(a[k]) - d).abs() < 0.01, "{k}: {a:?} {exact:?}");
                assert!((f64::from(b[k]) - d).abs() < 0.01, "{k}: {b:?} {exact:?}");
            }
            None => assert!(a[k].is_infinite() && b[k].is_infinite()),
        }
    }
    // 20 mm higher: every reading that saw the table reads about 20 mm more.
    w.move_hand(&down_at([0.35, 0.0, 0.07]), 0.1);
    w.sense(&mut b);
    for k in 0..4 {
        assert!(
            (f64::from(b[k]) - f64::from(a[k]) - 0.02).abs() < 0.01,
            "{k}: {a:?} -> {b:?}"
        );
    }
}

/// Diagnosis (not a test): which scenes of `DIAG_SEEDS` the knowable-mark rule changes
/// (`uncovered`: the same layout with a hidden mark uncovered; `redrawn`: another layout).
#[test]
#[ignore]
fn diag_knowable_rule() {
    for seed in diag_seeds("10000") {
        let (with, without) = (
            SceneSpec::random(seed),
            SceneSpec::random_ruled(seed, false),
        );
        if with == without {
            continue;
        }
        let same_layout = with.objects.len() == without.objects.len()
            && (with.objects.iter())
                .zip(&without.objects)
                .all(|(a, b)| a.robot_from_object == b.robot_from_object);
        println!(
            "seed {seed}: {}",
            if same_layout { "uncovered" } else { "redrawn" }
        );
    }
}
