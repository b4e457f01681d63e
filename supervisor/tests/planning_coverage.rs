//! Approach with the fingertips leading (§4.4) and proximity-sensor coverage: blind spots
//! the coverage check catches, the preference for covered candidates, the slowed approach,
//! and the motion request the supervisor sends. Scenes built in code (the shipped
//! `scenes/blind-spot.toml` is planned by `cell plan`'s tests).

use nalgebra::Vector3;
use shm_schema::{MotionKind, Stamp};
use supervisor::planning::frames::transform_from_translation_rpy;
use supervisor::planning::{
    BoxShape, CoverageClass, GraspCandidate, HandModel, HandPart, KnownObject, ObstacleRef, Plan,
    PlannerConfig, Scene, Table, Workspace, plan,
};

/// A 600 x 600 mm table whose near edge is 300 mm in front of the robot, with `objects`.
fn scene(objects: Vec<KnownObject>) -> Scene {
    Scene {
        name: "coverage".into(),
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

/// A grasp from above, jaw across robot y, fingertips `height_mm` above the table.
fn top(name: &str, height_mm: f64, opening_mm: f64) -> GraspCandidate {
    GraspCandidate {
        name: name.into(),
        object_from_hand: transform_from_translation_rpy(
            [0.0, 0.0, height_mm / 1e3],
            [std::f64::consts::PI, 0.0, 0.0],
        ),
        jaw_opening_m: opening_mm / 1e3,
    }
}

/// A short box (40 x 40 x 60 mm) at (500, 0) mm and top grasps with their fingertips
/// `heights_mm` above the table, at a 70 mm opening.
fn short_box(heights_mm: &[f64]) -> KnownObject {
    KnownObject {
        name: "short".into(),
        storage: "bin".into(),
        shape: BoxShape {
            center_m: Vector3::new(0.0, 0.0, 0.03),
            half_extents_m: Vector3::new(0.02, 0.02, 0.03),
        },
        robot_from_object: transform_from_translation_rpy([0.5, 0.0, 0.0], [0.0; 3]),
        covariance: nalgebra::Matrix6::zeros(),
        candidates: heights_mm
            .iter()
            .map(|h| top(&format!("tips-at-{h}"), *h, 70.0))
            .collect(),
    }
}

fn object<'a>(plan: &'a Plan, name: &str) -> &'a supervisor::planning::ObjectPlan {
    plan.object(name).expect("object planned")
}

#[test]
fn grasp_near_the_table_blinds_the_sensors_and_a_covered_candidate_is_preferred() {
    // Listed first: fingertips 8 mm above the table. Every fingertip sensor would see the
    // table within the trip distance, so none can be watched: the approach is blind.
    let plan = plan(&scene(vec![short_box(&[8.0, 55.0])])).unwrap();
    let o = object(&plan, "short");
    let chosen = o.chosen.as_ref().unwrap();
    assert_eq!(chosen.candidate_name, "tips-at-55");
    assert_eq!(chosen.coverage_class, CoverageClass::Covered);
    assert!(chosen.coverage.fully_covered);
    assert!(!chosen.slowed);
    assert_ne!(chosen.watched_sensors, 0);

    assert_eq!(o.fallbacks.len(), 1);
    let low = &o.fallbacks[0];
    assert_eq!(low.candidate_name, "tips-at-8");
    assert_eq!(low.coverage_class, CoverageClass::NotCovered);
    assert!(!low.coverage.fully_covered);
    assert_eq!(low.watched_sensors, 0);
    assert!(low.unwatched.iter().all(|u| u.sees == ObstacleRef::Table));
    assert!(low.slowed);
}

#[test]
fn when_no_candidate_is_covered_the_plan_says_so_and_slows_down() {
    let s = scene(vec![short_box(&[8.0])]);
    let plan = plan(&s).unwrap();
    let chosen = object(&plan, "short").chosen.as_ref().unwrap();
    assert_eq!(chosen.coverage_class, CoverageClass::NotCovered);
    assert!(chosen.slowed);
    assert_eq!(chosen.speed_m_s, s.config.slow_speed_m_s);
    let text = supervisor::planning::explain(&plan);
    assert!(text.contains("NOT fully covered"), "{text}");
    assert!(text.contains("approach slowed"), "{text}");
    assert!(text.contains("would see the table"), "{text}");
}

#[test]
fn missing_right_finger_sensors_leave_a_blind_spot_the_check_catches() {
    // Only the left finger carries sensors, its two tip sensors (8 mm before and behind
    // the tip's middle, tilted 10° outwards): the right fingertip's columns are blind.
    let mut s = scene(vec![short_box(&[55.0])]);
    s.hand
        .sensors
        .retain(|x| x.name == "left tip front" || x.name == "left tip back");
    assert_eq!(s.hand.sensors.len(), 2);
    let partial = plan(&s).unwrap();
    let chosen = object(&partial, "short").chosen.as_ref().unwrap();
    assert!(!chosen.coverage.fully_covered);
    assert_eq!(chosen.coverage.worst_part, HandPart::RightFinger);
    assert!(
        chosen.coverage.worst_point_hand_m[1] < 0.0,
        "right finger is at -y"
    );
    assert_eq!(chosen.coverage_class, CoverageClass::NotCovered);
    assert!(chosen.slowed);
    assert_eq!(chosen.watched_sensors, 0b11);

    // The full paper-like hand covers the same approach.
    let full = plan(&scene(vec![short_box(&[55.0])])).unwrap();
    assert!(
        object(&full, "short")
            .chosen
            .as_ref()
            .unwrap()
            .coverage
            .fully_covered
    );
}

#[test]
fn fingertips_lead_and_the_standoff_is_behind_the_grasp() {
    let s = scene(vec![short_box(&[55.0])]);
    let plan = plan(&s).unwrap();
    let a = object(&plan, "short").chosen.as_ref().unwrap();
    let grasp = a.robot_from_hand_grasp.to_transform().unwrap();
    let standoff = a.robot_from_hand_standoff.to_transform().unwrap();
    // Top grasp: the hand's +z (the fingertips' direction) points down, and the approach
    // moves along it.
    let approach = grasp.rotation * nalgebra::Vector3::z();
    assert!((approach.z + 1.0).abs() < 1e-9);
    let motion = grasp.translation.vector - standoff.translation.vector;
    assert!((motion.norm() - s.config.standoff_m).abs() < 1e-9);
    assert!((motion.normalize() - approach).norm() < 1e-9);
    assert!((a.approach_length_m - s.config.standoff_m).abs() < 1e-9);
    assert!((grasp.rotation.angle_to(&standoff.rotation)).abs() < 1e-12);
}

#[test]
fn approach_becomes_the_motion_requests_the_controller_executes() {
    let plan = plan(&scene(vec![short_box(&[55.0])])).unwrap();
    let a = object(&plan, "short").chosen.as_ref().unwrap();
    let stamp = Stamp { tov_ns: 5, seq: 9 };
    let approach = a.approach_request(42, stamp);
    assert_eq!(
        MotionKind::from_raw(approach.kind),
        Some(MotionKind::Approach)
    );
    assert_eq!(approach.request_id, 42);
    assert_eq!(approach.stamp, stamp);
    assert_eq!(approach.target, a.robot_from_hand_grasp.to_shm());
    assert!(approach.target.is_valid());
    assert_eq!(approach.speed_m_s, a.speed_m_s);
    assert_eq!(approach.watched_sensors, a.watched_sensors);
    assert_eq!(approach.trip_distance_m, a.trip_distance_m);
    assert!(approach.trip_distance_m > 0.0);

    let pre = a.standoff_request(41, stamp);
    assert_eq!(MotionKind::from_raw(pre.kind), Some(MotionKind::MoveTo));
    assert_eq!(pre.target, a.robot_from_hand_standoff.to_shm());
    assert_eq!(pre.watched_sensors, 0);
}

#[test]
fn sensor_that_would_see_the_target_is_not_watched_at_the_full_trip_distance() {
    // A narrow jaw around the box (6 mm per side): the tip sensors see the box's top edge
    // during the approach at 40 mm, so the trip distance is shortened or they are dropped;
    // whatever is watched must not see the target.
    let mut short = short_box(&[]);
    short.candidates.push(top("tight", 30.0, 52.0));
    let plan = plan(&scene(vec![short])).unwrap();
    let a = object(&plan, "short").chosen.as_ref().unwrap();
    let sees_target = a.unwatched.iter().any(|u| u.sees == ObstacleRef::Target);
    assert!(
        sees_target || a.trip_distance_m < 0.040,
        "trip {} unwatched {:?}",
        a.trip_distance_m,
        a.unwatched
    );
}
