//! A planning scene is bounded and checked whoever built it (the task from its estimates,
//! `cell plan` from a cell file and a scene file): every defect is refused by `plan` with an
//! error naming the field, and nothing panics. (The scene file's own refusals are the
//! virtual cell's loader's: sim/src/world/file.rs.)

use nalgebra::{Matrix6, Unit, Vector3};
use proptest::prelude::*;
use supervisor::planning::frames::transform_from_translation_rpy;
use supervisor::planning::scene::{MAX_CANDIDATES, MAX_OBJECTS, MAX_UNSEEN};
use supervisor::planning::uncertainty::diagonal_covariance;
use supervisor::planning::{
    BoxShape, GraspCandidate, HandModel, KnownObject, PlannerConfig, ProximitySensor, Scene,
    SceneError, SensorMount, Table, UnseenRegion, Workspace, plan,
};

fn table() -> Table {
    Table {
        robot_from_table: transform_from_translation_rpy([0.3, -0.3, 0.0], [0.0; 3]),
        size_m: [0.6, 0.6],
        thickness_m: 0.03,
        sigma_m: 0.0,
    }
}

/// A 40 x 40 x 100 mm box at (500, 0) mm with `candidates` grasps from above.
fn object(name: &str, candidates: usize) -> KnownObject {
    KnownObject {
        name: name.into(),
        storage: "bin".into(),
        shape: BoxShape {
            center_m: Vector3::new(0.0, 0.0, 0.05),
            half_extents_m: Vector3::new(0.02, 0.02, 0.05),
        },
        robot_from_object: transform_from_translation_rpy([0.5, 0.0, 0.0], [0.0; 3]),
        covariance: diagonal_covariance([0.001; 3], [0.0; 3]),
        candidates: (0..candidates)
            .map(|k| GraspCandidate {
                name: format!("c{k}"),
                object_from_hand: transform_from_translation_rpy(
                    [0.0, 0.0, 0.07],
                    [std::f64::consts::PI, 0.0, 0.0],
                ),
                jaw_opening_m: 0.07,
            })
            .collect(),
    }
}

fn scene(objects: Vec<KnownObject>) -> Scene {
    Scene {
        name: "checks".into(),
        table: table(),
        objects,
        unseen: Vec::new(),
        hand: HandModel::paper_like(),
        workspace: Workspace::default(),
        config: PlannerConfig::default(),
    }
}

fn error_of(s: &Scene) -> String {
    match plan(s) {
        Ok(_) => panic!("accepted: {s:?}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_valid_scene_plans() {
    let p = plan(&scene(vec![object("a", 2)])).unwrap();
    assert_eq!(p.pick_names(), vec!["a"]);
}

#[test]
fn nan_and_infinity_are_refused_by_field() {
    let mut s = scene(vec![object("a", 1)]);
    s.objects[0].candidates[0].jaw_opening_m = f64::NAN;
    assert!(error_of(&s).contains("objects[0].candidates[0].jaw_opening_m"));
    let mut s = scene(vec![object("a", 1)]);
    s.table.thickness_m = f64::INFINITY;
    assert!(error_of(&s).contains("table.thickness_m"));
    let mut s = scene(vec![object("a", 0)]);
    s.objects[0].covariance[(1, 1)] = f64::NAN;
    assert!(error_of(&s).contains("objects[0].covariance[1][1]"));
    let mut s = scene(vec![object("a", 0)]);
    s.objects[0].robot_from_object.translation.vector.x = f64::NAN;
    assert!(error_of(&s).contains("objects[0].robot_from_object.translation_m[0]"));
}

#[test]
fn absurd_sizes_and_poses_are_refused_by_field() {
    let mut s = scene(vec![object("a", 0)]);
    s.objects[0].shape.half_extents_m.z = -0.005;
    assert!(error_of(&s).contains("objects[0].shape.half_extents_m[2]"));
    let mut s = scene(vec![object("a", 0)]);
    s.objects[0].shape.half_extents_m.z = 1e6;
    assert!(error_of(&s).contains("objects[0].shape.half_extents_m[2]"));
    let mut s = scene(vec![object("a", 0)]);
    s.objects[0].robot_from_object.translation.vector.x = 5e9;
    assert!(error_of(&s).contains("objects[0].robot_from_object.translation_m[0]"));
    let mut s = scene(vec![object("a", 0)]);
    s.hand.max_opening_m = 0.0;
    assert!(error_of(&s).contains("hand.max_opening_m"));
    let mut s = scene(vec![object("a", 0)]);
    s.workspace.reach_min_m = 0.9;
    s.workspace.reach_max_m = 0.8;
    assert!(error_of(&s).contains("workspace.reach_max"));
    let mut s = scene(vec![object("a", 0)]);
    s.config.standoff_m = -0.1;
    assert!(error_of(&s).contains("planner.standoff_m"));
}

#[test]
fn counts_are_bounded() {
    let s = scene(
        (0..=MAX_OBJECTS)
            .map(|i| object(&format!("o{i}"), 0))
            .collect(),
    );
    match plan(&s) {
        Err(SceneError::TooMany { field, count, max }) => {
            assert_eq!(
                (field.as_str(), count, max),
                ("objects", MAX_OBJECTS + 1, MAX_OBJECTS)
            );
        }
        other => panic!("{other:?}"),
    }
    let s = scene(vec![object("a", MAX_CANDIDATES + 1)]);
    assert!(matches!(
        plan(&s),
        Err(SceneError::TooMany { field, .. }) if field == "objects[0].candidates"
    ));
    let mut s = scene(vec![]);
    s.unseen = (0..=MAX_UNSEEN)
        .map(|i| UnseenRegion {
            name: format!("u{i}"),
            robot_from_region: transform_from_translation_rpy([0.6, 0.0, 0.05], [0.0; 3]),
            shape: BoxShape {
                center_m: Vector3::zeros(),
                half_extents_m: Vector3::repeat(0.05),
            },
        })
        .collect();
    assert!(matches!(
        plan(&s),
        Err(SceneError::TooMany { field, .. }) if field == "unseen"
    ));
}

#[test]
fn covariance_is_checked() {
    let ok = Matrix6::from_diagonal_element(1e-6);
    let with = |c: Matrix6<f64>| {
        let mut s = scene(vec![object("a", 0)]);
        s.objects[0].covariance = c;
        s
    };
    plan(&with(ok)).unwrap();

    let mut asym = ok;
    asym[(0, 1)] = 5e-7;
    assert!(error_of(&with(asym)).contains("not symmetric"));

    let mut big = ok;
    big[(0, 1)] = 5e-6;
    big[(1, 0)] = 5e-6;
    assert!(error_of(&with(big)).contains("not a covariance"));

    let mut negative = ok;
    negative[(2, 2)] = -1e-6;
    assert!(error_of(&with(negative)).contains("objects[0].covariance[2][2]"));
}

#[test]
fn names_are_checked() {
    let e = error_of(&scene(vec![object("twin", 0), object("twin", 0)]));
    assert!(e.contains("objects[1].name"), "{e}");
    assert!(error_of(&scene(vec![object("", 0)])).contains("objects[0].name"));
    let long = "x".repeat(65);
    assert!(error_of(&scene(vec![object(&long, 0)])).contains("objects[0].name"));
    let mut s = scene(vec![object("a", 1)]);
    s.objects[0].candidates[0].name = "\u{7}".into();
    assert!(error_of(&s).contains("objects[0].candidates[0].name"));
}

#[test]
fn sensor_parameters_are_checked() {
    let sensor = |half_angle_deg: f64, range_m: f64| ProximitySensor {
        name: "s".into(),
        mount: SensorMount::LeftFinger,
        offset_m: Vector3::zeros(),
        direction: Unit::new_normalize(Vector3::z()),
        half_angle_rad: half_angle_deg.to_radians(),
        range_m,
    };
    let with = |sensors: Vec<ProximitySensor>| {
        let mut s = scene(vec![object("a", 1)]);
        s.hand.sensors = sensors;
        s
    };
    plan(&with(vec![sensor(30.0, 0.1)])).unwrap();
    assert!(error_of(&with(vec![sensor(95.0, 0.1)])).contains("hand.sensors[0].half_angle_rad"));
    assert!(error_of(&with(vec![sensor(30.0, -1.0)])).contains("hand.sensors[0].range_m"));
    let mut bent = sensor(30.0, 0.1);
    bent.direction = Unit::new_unchecked(Vector3::new(0.0, 0.0, 2.0));
    assert!(error_of(&with(vec![bent])).contains("hand.sensors[0].direction"));
    assert!(matches!(
        plan(&with(vec![sensor(30.0, 0.1); 9])),
        Err(SceneError::TooMany { field, .. }) if field == "hand.sensors"
    ));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(5), ..ProptestConfig::default() })]

    /// A valid scene with one number replaced by anything either plans or is refused; it
    /// never panics.
    #[test]
    fn any_number_in_a_valid_scene_never_panics(
        value in prop_oneof![
            any::<f64>(),
            Just(f64::NAN),
            Just(f64::INFINITY),
            -1e3f64..1e3,
        ],
        slot in 0usize..8,
    ) {
        let mut s = scene(vec![object("a", 2), object("b", 1)]);
        s.objects[1].robot_from_object.translation.vector.y = 0.12;
        match slot {
            0 => s.table.thickness_m = value,
            1 => s.objects[0].candidates[0].jaw_opening_m = value,
            2 => s.objects[0].robot_from_object.translation.vector.x = value,
            3 => s.objects[0].shape.half_extents_m.y = value,
            4 => s.objects[0].candidates[1].object_from_hand.translation.vector.y = value,
            5 => s.objects[1].covariance[(1, 1)] = value,
            6 => s.config.sigma_multiplier = value,
            _ => s.hand.clearance_m = value,
        }
        let _ = plan(&s);
    }
}
