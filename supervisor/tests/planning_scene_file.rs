//! The scene file is untrusted input: every defect is refused with an error naming the
//! field, and nothing panics.

use proptest::prelude::*;
use supervisor::planning::scene::{MAX_CANDIDATES, MAX_OBJECTS};
use supervisor::planning::scene_file::MAX_SCENE_BYTES;
use supervisor::planning::{SceneError, parse_scene, plan};

const TABLE: &str = r#"
[table]
robot_from_table = { translation_mm = [300, -300, 0] }
size_mm = [600, 600]
thickness_mm = 30
"#;

fn object(name: &str, extra: &str, candidates: usize) -> String {
    let mut s = format!(
        r#"
[[objects]]
name = "{name}"
storage = "bin"
box_size_mm = [40, 40, 100]
box_center_mm = [0, 0, 50]
robot_from_object = {{ translation_mm = [500, 0, 0] }}
{extra}
"#
    );
    for k in 0..candidates {
        s += &format!(
            r#"
[[objects.candidates]]
name = "c{k}"
object_from_hand = {{ translation_mm = [0, 0, 70], rpy_deg = [180, 0, 0] }}
jaw_opening_mm = 70
"#
        );
    }
    s
}

fn error_of(text: &str) -> String {
    match parse_scene(text) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn shipped_scenes_parse_and_plan() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes");
    let mut count = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let text = std::fs::read_to_string(&path).unwrap();
            let scene = parse_scene(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            plan(&scene).unwrap();
            count += 1;
        }
    }
    assert!(count >= 2);
}

#[test]
fn minimal_scene_uses_the_defaults() {
    let scene = parse_scene(&format!("{TABLE}{}", object("a", "", 1))).unwrap();
    assert_eq!(scene.name, "scene");
    assert_eq!(scene.hand, supervisor::planning::HandModel::paper_like());
    assert_eq!(scene.config, supervisor::planning::PlannerConfig::default());
    assert!((scene.objects[0].shape.half_extents_m.z - 0.05).abs() < 1e-12);
    assert!((scene.objects[0].candidates[0].jaw_opening_m - 0.07).abs() < 1e-12);
}

#[test]
fn unknown_field_is_refused_by_name() {
    let e = error_of(&format!("{TABLE}{}", object("a", "colour = \"red\"", 1)));
    assert!(e.contains("colour"), "{e}");
    let e = error_of(&format!("{TABLE}[planner]\nstandof_mm = 100\n"));
    assert!(e.contains("standof_mm"), "{e}");
}

#[test]
fn nan_and_infinity_are_refused_by_field() {
    let text = format!("{TABLE}{}", object("a", "", 1))
        .replace("jaw_opening_mm = 70", "jaw_opening_mm = nan");
    let e = error_of(&text);
    assert!(e.contains("objects[0].candidates[0].jaw_opening_mm"), "{e}");
    let text = TABLE.replace("thickness_mm = 30", "thickness_mm = inf");
    assert!(error_of(&text).contains("table.thickness_mm"));
    let text = format!("{TABLE}{}", object("a", "sigma_mm = [1, nan, 1]", 0));
    assert!(error_of(&text).contains("objects[0].sigma_mm[1]"));
}

#[test]
fn absurd_sizes_and_poses_are_refused_by_field() {
    let text = format!("{TABLE}{}", object("a", "", 0)).replace("[40, 40, 100]", "[40, 40, -5]");
    assert!(error_of(&text).contains("objects[0].box_size_mm[2]"));
    let text = format!("{TABLE}{}", object("a", "", 0)).replace("[40, 40, 100]", "[40, 40, 1e9]");
    assert!(error_of(&text).contains("objects[0].box_size_mm[2]"));
    let text = format!("{TABLE}{}", object("a", "", 0)).replace("[500, 0, 0]", "[5e12, 0, 0]");
    assert!(error_of(&text).contains("objects[0].robot_from_object.translation_mm[0]"));
    let text = format!("{TABLE}[hand]\nmax_opening_mm = 0\n");
    assert!(error_of(&text).contains("hand.max_opening_mm"));
    let text = format!("{TABLE}[workspace]\nreach_min_mm = 900\nreach_max_mm = 800\n");
    assert!(error_of(&text).contains("workspace.reach_max"));
}

#[test]
fn counts_are_bounded() {
    let mut text = TABLE.to_string();
    for i in 0..=MAX_OBJECTS {
        text += &object(&format!("o{i}"), "", 0);
    }
    match parse_scene(&text) {
        Err(SceneError::TooMany { field, count, max }) => {
            assert_eq!(
                (field.as_str(), count, max),
                ("objects", MAX_OBJECTS + 1, MAX_OBJECTS)
            );
        }
        other => panic!("{other:?}"),
    }
    let text = format!("{TABLE}{}", object("a", "", MAX_CANDIDATES + 1));
    assert!(matches!(
        parse_scene(&text),
        Err(SceneError::TooMany { field, .. }) if field == "objects[0].candidates"
    ));
    let big = "#".repeat(MAX_SCENE_BYTES + 1);
    assert!(matches!(
        parse_scene(&big),
        Err(SceneError::TooLarge { .. })
    ));
}

#[test]
fn covariance_is_checked() {
    let ok: Vec<String> = (0..36)
        .map(|i| {
            if i % 7 == 0 {
                "1e-6".into()
            } else {
                "0".into()
            }
        })
        .collect();
    let text = format!(
        "{TABLE}{}",
        object("a", &format!("covariance_si = [{}]", ok.join(",")), 0)
    );
    parse_scene(&text).unwrap();

    let text = format!("{TABLE}{}", object("a", "covariance_si = [1, 2, 3]", 0));
    assert!(error_of(&text).contains("objects[0].covariance_si"));

    let mut asym = ok.clone();
    asym[1] = "5e-7".into();
    let text = format!(
        "{TABLE}{}",
        object("a", &format!("covariance_si = [{}]", asym.join(",")), 0)
    );
    assert!(error_of(&text).contains("not symmetric"));

    let mut big = ok.clone();
    big[1] = "5e-6".into();
    big[6] = "5e-6".into();
    let text = format!(
        "{TABLE}{}",
        object("a", &format!("covariance_si = [{}]", big.join(",")), 0)
    );
    assert!(error_of(&text).contains("not a covariance"));

    let text = format!(
        "{TABLE}{}",
        object(
            "a",
            &format!("sigma_mm = [1, 1, 1]\ncovariance_si = [{}]", ok.join(",")),
            0
        )
    );
    assert!(error_of(&text).contains("not both"));
}

#[test]
fn names_are_checked() {
    let text = format!("{TABLE}{}{}", object("twin", "", 0), object("twin", "", 0));
    assert!(error_of(&text).contains("objects[1].name"));
    let text = format!("{TABLE}{}", object("", "", 0));
    assert!(error_of(&text).contains("objects[0].name"));
    let long = "x".repeat(65);
    let text = format!("{TABLE}{}", object(&long, "", 0));
    assert!(error_of(&text).contains("objects[0].name"));
}

#[test]
fn sensor_parameters_are_checked() {
    let sensor = |dir: &str, angle: &str| {
        format!(
            "{TABLE}[hand]\n[[hand.sensors]]\nname = \"s\"\nmount = \"left_finger\"\ndirection = {dir}\nhalf_angle_deg = {angle}\nrange_mm = 100\n"
        )
    };
    assert!(error_of(&sensor("[0, 0, 0]", "30")).contains("hand.sensors[0].direction"));
    assert!(error_of(&sensor("[0, 0, 1]", "95")).contains("hand.sensors[0].half_angle_deg"));
    let text = sensor("[0, 0, 1]", "30").replace("left_finger", "thumb");
    assert!(error_of(&text).contains("thumb"));
    let mut many = format!("{TABLE}[hand]\n");
    for i in 0..9 {
        many += &format!(
            "[[hand.sensors]]\nname = \"s{i}\"\nmount = \"palm\"\ndirection = [0, 0, 1]\nhalf_angle_deg = 30\nrange_mm = 100\n"
        );
    }
    assert!(
        matches!(parse_scene(&many), Err(SceneError::TooMany { field, .. }) if field == "hand.sensors")
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(5), ..ProptestConfig::default() })]

    /// Arbitrary text never panics the parser.
    #[test]
    fn garbage_never_panics(text in "\\PC{0,400}") {
        let _ = parse_scene(&text);
    }

    /// A valid scene with one number replaced by anything either parses and plans, or is
    /// refused; it never panics.
    #[test]
    fn any_number_in_a_valid_scene_never_panics(
        value in prop_oneof![
            any::<f64>(),
            Just(f64::NAN),
            Just(f64::INFINITY),
            -1e6f64..1e6,
        ],
        slot in 0usize..6,
    ) {
        let base = format!("{TABLE}{}", object("a", "sigma_mm = [1, 1, 1]", 2));
        let needle = ["thickness_mm = 30", "jaw_opening_mm = 70", "[500, 0, 0]", "[40, 40, 100]", "[0, 0, 70]", "sigma_mm = [1, 1, 1]"][slot];
        let v = if value.is_nan() { "nan".to_string() } else if value.is_infinite() { if value > 0.0 { "inf".into() } else { "-inf".into() } } else { format!("{value:e}") };
        let replacement = match slot {
            0 => format!("thickness_mm = {v}"),
            1 => format!("jaw_opening_mm = {v}"),
            2 => format!("[{v}, 0, 0]"),
            3 => format!("[40, {v}, 100]"),
            4 => format!("[0, {v}, 70]"),
            _ => format!("sigma_mm = [1, {v}, 1]"),
        };
        let text = base.replacen(needle, &replacement, 1);
        if let Ok(scene) = parse_scene(&text) {
            plan(&scene).unwrap();
        }
    }
}
