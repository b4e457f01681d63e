//! The paper's Fig. 8 arrangement: bottle first, then the juice pack; the flashlight,
//! whose mark the juice pack hides, is planned only after a new search.

use supervisor::planning::{ObstacleRef, OrderRule, RefusalReason, parse_scene, plan};

fn scene(path: &str) -> supervisor::planning::Scene {
    let text = std::fs::read_to_string(format!("{}/scenes/{path}", env!("CARGO_MANIFEST_DIR")))
        .expect("scene file shipped with the crate");
    parse_scene(&text).expect("shipped scene parses")
}

#[test]
fn fig8_bottle_first_then_juice_pack_then_search_again() {
    let plan = plan(&scene("paper-fig8.toml")).unwrap();
    assert_eq!(plan.pick_names(), vec!["bottle", "juice pack"]);
    assert_eq!(plan.next_pick, Some(0));

    // The juice pack's line is met first, but the bottle overlaps it and is higher.
    let bottle = plan.object("bottle").unwrap();
    let juice = plan.object("juice pack").unwrap();
    assert!(juice.sweep_m < bottle.sweep_m);
    assert!(bottle.sweep_m - juice.sweep_m < plan.sweep.overlap_threshold_m);
    assert!(bottle.top_m > juice.top_m);
    assert_eq!(
        bottle.order_rule,
        OrderRule::HigherTop {
            over: vec!["juice pack".to_string()]
        }
    );
    assert_eq!(plan.sweep.table_axis, "+x");

    // The flashlight is unknown: not planned; the unseen space asks for a new search.
    assert!(plan.object("flashlight").is_none());
    assert!(plan.search_again);
    assert_eq!(plan.unseen_regions, vec!["behind juice pack".to_string()]);

    // The juice pack's grasp from behind would reach into that unseen space.
    let from_behind = juice
        .refused
        .iter()
        .find(|r| r.candidate_name == "side-back")
        .expect("side-back refused");
    assert!(matches!(
        &from_behind.reason,
        RefusalReason::Collision { obstacle: ObstacleRef::Unseen { name, .. }, .. } if name == "behind juice pack"
    ));
    assert_eq!(juice.chosen.as_ref().unwrap().candidate_name, "top");
    assert_eq!(bottle.chosen.as_ref().unwrap().candidate_name, "top");
}

#[test]
fn fig8_after_the_bottle_the_juice_pack_is_next() {
    let mut s = scene("paper-fig8.toml");
    s.objects.retain(|o| o.name != "bottle");
    let plan = plan(&s).unwrap();
    assert_eq!(plan.pick_names(), vec!["juice pack"]);
    assert!(plan.search_again);
}

#[test]
fn fig8_flashlight_is_planned_after_the_new_search() {
    let plan = plan(&scene("paper-fig8-flashlight.toml")).unwrap();
    assert_eq!(plan.pick_names(), vec!["flashlight"]);
    let flashlight = plan.object("flashlight").unwrap();
    assert_eq!(flashlight.storage, "tool drawer");
    assert!(flashlight.chosen.is_some());
    assert!(!plan.search_again);
}

#[test]
fn fig8_explanation_names_order_rule_and_refusals() {
    let plan = plan(&scene("paper-fig8.toml")).unwrap();
    let text = supervisor::planning::explain(&plan);
    assert!(text.contains("'bottle'"), "{text}");
    assert!(text.contains("its top is higher"), "{text}");
    assert!(text.contains("unseen space 'behind juice pack'"), "{text}");
    assert!(text.contains("Search the table again"), "{text}");
    assert!(text.contains("Next pick: 'bottle'"), "{text}");
}

#[test]
fn fig8_plan_serialises_for_cell_plan_json() {
    let plan = plan(&scene("paper-fig8.toml")).unwrap();
    let v = serde_json::to_value(&plan).unwrap();
    assert_eq!(v["objects"][0]["name"], "bottle");
    assert_eq!(v["objects"][0]["order_rule"]["rule"], "higher_top");
    assert_eq!(v["pick_sequence"], serde_json::json!([0, 1]));
    let juice = &v["objects"][1];
    let refused: Vec<&str> = juice["refused"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["reason"]["kind"].as_str().unwrap())
        .collect();
    assert!(refused.contains(&"collision") && refused.contains(&"jaw_opening"));
    let chosen = &v["objects"][0]["chosen"];
    assert!(chosen["robot_from_hand_grasp"]["rotation_xyzw"].is_array());
    assert!(chosen["watched_sensors"].is_u64());
    assert!(chosen["trip_distance_m"].is_f64());
}
