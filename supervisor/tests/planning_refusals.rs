//! Grasp choice (§4.3): candidates refused by the table, by a neighbour, by the approach
//! path, by uncertainty inflation, by the workspace; "no candidate free → next object".
//! Scenes built in code: each test states its boxes and candidates exactly.

use nalgebra::Vector3;
use supervisor::planning::frames::transform_from_translation_rpy;
use supervisor::planning::uncertainty::diagonal_covariance;
use supervisor::planning::{
    BoxShape, GraspCandidate, HandModel, HandPart, KnownObject, ObstacleRef, PathPoint, Plan,
    PlannerConfig, RefusalReason, Scene, Table, Workspace, WorkspaceLimit, plan,
};

/// A 600 x 600 mm table whose near edge is 300 mm in front of the robot, with `objects`.
fn scene(objects: Vec<KnownObject>) -> Scene {
    Scene {
        name: "test".into(),
        table: Table {
            robot_from_table: transform_from_translation_rpy([0.3, -0.3, 0.0], [0.0; 3]),
            size_m: [0.6, 0.6],
            thickness_m: 0.03,
            sigma_m: 0.0,
        },
        objects,
        unseen: Vec::new(),
        hand: HandModel::paper_like(),
        workspace: Workspace::default(),
        config: PlannerConfig::default(),
    }
}

fn plan_of(objects: Vec<KnownObject>) -> Plan {
    plan(&scene(objects)).expect("test scene plans")
}

/// A 40 x 40 mm box standing at (x, y) mm, `h` mm tall, with standard deviations
/// `sigma_mm`, and its candidates.
fn object(
    name: &str,
    x: f64,
    y: f64,
    h: f64,
    sigma_mm: [f64; 3],
    candidates: Vec<GraspCandidate>,
) -> KnownObject {
    KnownObject {
        name: name.into(),
        storage: "bin".into(),
        shape: BoxShape {
            center_m: Vector3::new(0.0, 0.0, h / 2e3),
            half_extents_m: Vector3::new(0.02, 0.02, h / 2e3),
        },
        robot_from_object: transform_from_translation_rpy([x / 1e3, y / 1e3, 0.0], [0.0; 3]),
        covariance: diagonal_covariance(sigma_mm.map(|v| v / 1e3), [0.0; 3]),
        candidates,
    }
}

/// A candidate: hand at `t_mm` in the object frame with roll-pitch-yaw `rpy_deg`.
fn candidate(name: &str, t_mm: [f64; 3], rpy_deg: [f64; 3], opening_mm: f64) -> GraspCandidate {
    GraspCandidate {
        name: name.into(),
        object_from_hand: transform_from_translation_rpy(
            t_mm.map(|v| v / 1e3),
            rpy_deg.map(f64::to_radians),
        ),
        jaw_opening_m: opening_mm / 1e3,
    }
}

/// From above, jaw across robot y.
const TOP_JAW_Y: [f64; 3] = [180.0, 0.0, 0.0];
/// From above, jaw across robot x.
const TOP_JAW_X: [f64; 3] = [180.0, 0.0, 90.0];
/// Horizontal, moving away from the robot (+x), jaw across robot y.
const SIDE_FROM_ROBOT: [f64; 3] = [0.0, 90.0, 0.0];

fn refusal<'a>(plan: &'a Plan, object: &str, candidate: &str) -> &'a RefusalReason {
    &plan
        .object(object)
        .unwrap()
        .refused
        .iter()
        .find(|r| r.candidate_name == candidate)
        .unwrap_or_else(|| panic!("{candidate} of {object} was not refused"))
        .reason
}

fn chosen<'a>(plan: &'a Plan, object: &str) -> &'a str {
    &plan
        .object(object)
        .unwrap()
        .chosen
        .as_ref()
        .expect("a candidate is chosen")
        .candidate_name
}

#[test]
fn candidate_refused_by_the_table() {
    let plan = plan_of(vec![object(
        "short",
        500.0,
        0.0,
        40.0,
        [0.0; 3],
        vec![
            // Fingertips 2 mm above the table top: the finger's clearance reaches below it.
            candidate("too-deep", [0.0, 0.0, 2.0], TOP_JAW_Y, 70.0),
            candidate("top", [0.0, 0.0, 25.0], TOP_JAW_Y, 70.0),
        ],
    )]);
    match refusal(&plan, "short", "too-deep") {
        RefusalReason::Collision {
            obstacle,
            hand_part,
            ..
        } => {
            assert_eq!(*obstacle, ObstacleRef::Table);
            assert!(matches!(
                hand_part,
                HandPart::LeftFinger | HandPart::RightFinger
            ));
        }
        other => panic!("unexpected {other:?}"),
    }
    assert_eq!(chosen(&plan, "short"), "top");
}

#[test]
fn candidate_refused_by_a_neighbour_at_the_grasp_pose() {
    let plan = plan_of(vec![
        object(
            "target",
            500.0,
            0.0,
            100.0,
            [0.0; 3],
            vec![
                candidate("jaw-towards-neighbour", [0.0, 0.0, 70.0], TOP_JAW_Y, 70.0),
                candidate("jaw-along-x", [0.0, 0.0, 70.0], TOP_JAW_X, 70.0),
            ],
        ),
        // Its near face at y = 50 mm: inside the left finger (y 30–55 mm with clearance).
        object("neighbour", 500.0, 70.0, 100.0, [0.0; 3], vec![]),
    ]);
    match refusal(&plan, "target", "jaw-towards-neighbour") {
        RefusalReason::Collision {
            obstacle,
            at,
            only_with_uncertainty,
            ..
        } => {
            assert!(
                matches!(obstacle, ObstacleRef::Object { name, .. } if name == "neighbour"),
                "{obstacle:?}"
            );
            assert_eq!(*at, PathPoint::Grasp);
            assert!(!only_with_uncertainty);
        }
        other => panic!("unexpected {other:?}"),
    }
    assert_eq!(chosen(&plan, "target"), "jaw-along-x");
}

#[test]
fn candidate_refused_by_the_approach_path_only() {
    // A long standoff: the hand starts with its fingertips at x = 350 mm and ends with the
    // back of its palm at 445 mm; a low block in between (x 400–440 mm, 50 mm high) passes
    // between the fingers but is in the way of the palm during the approach.
    let mut s = scene(vec![
        object(
            "target",
            600.0,
            0.0,
            100.0,
            [0.0; 3],
            vec![
                candidate("side", [0.0, 0.0, 60.0], SIDE_FROM_ROBOT, 70.0),
                candidate("top", [0.0, 0.0, 70.0], TOP_JAW_Y, 70.0),
            ],
        ),
        object("low block", 420.0, 0.0, 50.0, [0.0; 3], vec![]),
    ]);
    s.config.standoff_m = 0.250;
    let plan = plan(&s).unwrap();
    match refusal(&plan, "target", "side") {
        RefusalReason::Collision {
            obstacle,
            hand_part,
            at,
            hand_origin_m,
            ..
        } => {
            assert!(matches!(obstacle, ObstacleRef::Object { name, .. } if name == "low block"));
            assert_eq!(*hand_part, HandPart::Palm);
            let PathPoint::Approach { fraction } = at else {
                panic!("expected a contact along the approach, got {at:?}");
            };
            // The palm's front face (85 mm behind the fingertips, clearance included)
            // reaches the block's face at x = 400 mm after 135 mm of the 250 mm approach.
            assert!(
                (fraction - 135.0 / 250.0).abs() < 0.01,
                "fraction {fraction}"
            );
            assert!(
                (hand_origin_m[0] - 0.485).abs() < 0.003,
                "{hand_origin_m:?}"
            );
        }
        other => panic!("unexpected {other:?}"),
    }
    assert_eq!(chosen(&plan, "target"), "top");
}

#[test]
fn candidate_refused_only_by_uncertainty_inflation() {
    // The neighbour's near face is 5 mm from the finger (clearance included); its 3 mm
    // standard deviation inflates it by 9 mm.
    let scene = |sigma: f64| {
        vec![
            object(
                "target",
                500.0,
                0.0,
                100.0,
                [0.0; 3],
                vec![candidate("top", [0.0, 0.0, 70.0], TOP_JAW_Y, 70.0)],
            ),
            object("neighbour", 500.0, 80.0, 100.0, [sigma, sigma, 0.0], vec![]),
        ]
    };
    let uncertain = plan_of(scene(3.0));
    match refusal(&uncertain, "target", "top") {
        RefusalReason::Collision {
            obstacle,
            only_with_uncertainty,
            inflation_m,
            ..
        } => {
            assert!(matches!(obstacle, ObstacleRef::Object { name, .. } if name == "neighbour"));
            assert!(only_with_uncertainty);
            assert!((inflation_m[1] - 0.009).abs() < 1e-9, "{inflation_m:?}");
        }
        other => panic!("unexpected {other:?}"),
    }
    assert!(uncertain.object("target").unwrap().chosen.is_none());

    // With a 1 mm standard deviation (3 mm inflation) the same grasp is free.
    let certain = plan_of(scene(1.0));
    assert_eq!(chosen(&certain, "target"), "top");
}

#[test]
fn no_free_candidate_means_the_next_object_is_taken() {
    // "first" and "second" are met together and "first" is taller, so it comes first in
    // the order, but both its candidates put a finger into "second"; "second" can be
    // taken, then "first" planned again.
    let plan = plan_of(vec![
        object(
            "first",
            450.0,
            0.0,
            150.0,
            [0.0; 3],
            vec![
                candidate("top", [0.0, 0.0, 120.0], TOP_JAW_Y, 70.0),
                candidate("side", [0.0, 0.0, 60.0], SIDE_FROM_ROBOT, 70.0),
            ],
        ),
        object(
            "second",
            450.0,
            70.0,
            140.0,
            [0.0; 3],
            vec![candidate("top", [0.0, 0.0, 110.0], TOP_JAW_X, 70.0)],
        ),
    ]);
    assert_eq!(plan.objects[0].name, "first");
    assert!(plan.objects[0].chosen.is_none());
    assert_eq!(plan.objects[0].refused.len(), 2);
    assert_eq!(plan.deferred, vec![0]);
    assert_eq!(plan.next_pick, Some(1));
    assert_eq!(plan.pick_names(), vec!["second"]);
    assert!(
        matches!(&plan.objects[0].blocked_by[..], [ObstacleRef::Object { name, .. }] if name == "second")
    );
    assert_eq!(plan.objects[0].retry_after, vec!["second".to_string()]);
    assert!(plan.search_again);
    let text = supervisor::planning::explain(&plan);
    assert!(text.contains("skipped for the next object"), "{text}");
    assert!(text.contains("plan again after second"), "{text}");
}

#[test]
fn candidate_refused_by_the_workspace_and_the_jaw() {
    let mut s = scene(vec![
        object(
            "far",
            850.0,
            0.0,
            100.0,
            [0.0; 3],
            vec![candidate("top", [0.0, 0.0, 70.0], TOP_JAW_Y, 70.0)],
        ),
        object(
            "near",
            450.0,
            -150.0,
            100.0,
            [0.0; 3],
            vec![
                // From below: the approach points up.
                candidate("from-below", [0.0, 0.0, 30.0], [0.0, 0.0, 0.0], 70.0),
                candidate("too-wide", [0.0, 0.0, 70.0], TOP_JAW_Y, 120.0),
            ],
        ),
    ]);
    s.workspace.reach_max_m = 0.800;
    let plan = plan(&s).unwrap();
    assert!(matches!(
        refusal(&plan, "far", "top"),
        RefusalReason::Workspace {
            limit: WorkspaceLimit::ReachMax,
            ..
        }
    ));
    assert!(matches!(
        refusal(&plan, "near", "from-below"),
        RefusalReason::Workspace {
            limit: WorkspaceLimit::Tilt,
            ..
        }
    ));
    assert!(matches!(
        refusal(&plan, "near", "too-wide"),
        RefusalReason::JawOpening { .. }
    ));
    assert!(plan.pick_sequence.is_empty());
    assert_eq!(plan.next_pick, None);
}

#[test]
fn jaw_narrower_than_the_target_is_refused_by_the_target_itself() {
    let plan = plan_of(vec![object(
        "box",
        500.0,
        0.0,
        100.0,
        [0.0; 3],
        vec![candidate("narrow", [0.0, 0.0, 70.0], TOP_JAW_Y, 35.0)],
    )]);
    assert!(matches!(
        refusal(&plan, "box", "narrow"),
        RefusalReason::Collision {
            obstacle: ObstacleRef::Target,
            ..
        }
    ));
}
