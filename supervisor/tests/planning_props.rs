//! Property tests: frame helpers, inflation, and invariants of plans on seeded random
//! scenes, including an independent re-check that chosen approaches are collision-free.

use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use parry3d::query::intersection_test;
use parry3d::shape::Cuboid;
use proptest::prelude::*;
use supervisor::planning::bench_scenes::random_scene;
use supervisor::planning::frames::{
    shm_pose_from_transform, transform_from_shm_pose, transform_from_translation_rpy,
};
use supervisor::planning::uncertainty::{box_inflation, diagonal_covariance};
use supervisor::planning::{Approach, Scene, plan};

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        rng_seed: proptest::test_runner::RngSeed::Fixed(2003),
        ..ProptestConfig::default()
    }
}

fn transform() -> impl Strategy<Value = Isometry3<f64>> {
    (
        prop::array::uniform3(-2.0f64..2.0),
        prop::array::uniform3(-3.0f64..3.0),
    )
        .prop_map(|(t, rpy)| transform_from_translation_rpy(t, rpy))
}

fn to_parry(t: &Isometry3<f64>) -> parry3d::math::Pose {
    let single: Isometry3<f32> = t.cast::<f32>();
    single.into()
}

fn cuboid(half: &Vector3<f64>) -> Cuboid {
    Cuboid::new(parry3d::math::Vector::new(
        half.x as f32,
        half.y as f32,
        half.z as f32,
    ))
}

/// Boxes (pose of centre, half extents) the hand of `approach` on object `target` must
/// avoid, inflated the way the planner documents it.
fn obstacles(scene: &Scene, target: usize) -> Vec<(Isometry3<f64>, Vector3<f64>)> {
    let k = scene.config.sigma_multiplier;
    let mut out = Vec::new();
    let table = scene.table.shape();
    out.push((
        scene.table.robot_from_table * Translation3::from(table.center_m),
        table.half_extents_m + Vector3::repeat(k * scene.table.sigma_m),
    ));
    for (i, o) in scene.objects.iter().enumerate() {
        let kk = if i == target {
            scene.config.target_sigma_multiplier
        } else {
            k
        };
        let margin = box_inflation(&o.robot_from_object.rotation, &o.shape, &o.covariance, kk);
        out.push((
            o.robot_from_object * Translation3::from(o.shape.center_m),
            o.shape.half_extents_m + margin,
        ));
    }
    for u in &scene.unseen {
        out.push((
            u.robot_from_region * Translation3::from(u.shape.center_m),
            u.shape.half_extents_m,
        ));
    }
    out
}

/// Samples the approach at 41 points and tests every hand box against every obstacle.
fn approach_hits(scene: &Scene, target: usize, a: &Approach) -> Option<String> {
    let grasp = a.robot_from_hand_grasp.to_transform()?;
    let standoff = a.robot_from_hand_standoff.to_transform()?;
    let obstacles = obstacles(scene, target);
    // 0.2 mm less than the planner's boxes: the sampled check must not flag touching.
    let shrink = Vector3::repeat(0.0002);
    for step in 0..=40 {
        let f = step as f64 / 40.0;
        let origin = standoff
            .translation
            .vector
            .lerp(&grasp.translation.vector, f);
        let robot_from_hand = Isometry3::from_parts(Translation3::from(origin), grasp.rotation);
        for b in scene.hand.boxes(a.jaw_opening_m) {
            let pose = robot_from_hand * Translation3::from(b.center_m);
            let hand_box = cuboid(&(b.half_extents_m - shrink));
            for (i, (obstacle_pose, half)) in obstacles.iter().enumerate() {
                let hit = intersection_test(
                    &to_parry(&pose),
                    &hand_box,
                    &to_parry(obstacle_pose),
                    &cuboid(half),
                )
                .map(|r| r.intersecting)
                .unwrap_or(true);
                if hit {
                    return Some(format!("{:?} hits obstacle {i} at fraction {f}", b.part));
                }
            }
        }
    }
    None
}

proptest! {
    #![proptest_config(config(64))]

    #[test]
    fn a_from_b_times_b_from_a_is_identity(t in transform()) {
        let product = t * t.inverse();
        prop_assert!((product.to_homogeneous() - nalgebra::Matrix4::identity()).norm() < 1e-12);
        let product = t.inverse() * t;
        prop_assert!((product.to_homogeneous() - nalgebra::Matrix4::identity()).norm() < 1e-12);
    }

    #[test]
    fn composition_maps_points_through_frames(a_from_b in transform(), b_from_c in transform(), p in prop::array::uniform3(-1.0f64..1.0)) {
        let p_c = Point3::from(p);
        let a_from_c = a_from_b * b_from_c;
        prop_assert!((a_from_c * p_c - a_from_b * (b_from_c * p_c)).norm() < 1e-12);
    }

    #[test]
    fn shm_pose_round_trip(t in transform()) {
        let pose = shm_pose_from_transform(&t);
        prop_assert!(pose.is_valid());
        let back = transform_from_shm_pose(&pose).unwrap();
        prop_assert!((back.to_homogeneous() - t.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn inflation_is_non_negative_and_linear_in_k(
        t in transform(),
        sp in prop::array::uniform3(0.0f64..0.01),
        sr in prop::array::uniform3(0.0f64..0.1),
        k in 0.0f64..5.0,
    ) {
        let shape = supervisor::planning::BoxShape {
            center_m: Vector3::new(0.0, 0.0, 0.05),
            half_extents_m: Vector3::new(0.02, 0.03, 0.05),
        };
        let c = diagonal_covariance(sp, sr);
        let one = box_inflation(&t.rotation, &shape, &c, 1.0);
        let many = box_inflation(&t.rotation, &shape, &c, k);
        for i in 0..3 {
            prop_assert!(one[i] >= 0.0);
            prop_assert!((many[i] - k * one[i]).abs() < 1e-12);
            // Never less than the position part along that axis.
            let u = t.rotation * Vector3::ith(i, 1.0);
            let pos_sigma = (u.x * u.x * sp[0] * sp[0] + u.y * u.y * sp[1] * sp[1] + u.z * u.z * sp[2] * sp[2]).sqrt();
            prop_assert!(one[i] + 1e-12 >= pos_sigma);
        }
    }
}

proptest! {
    #![proptest_config(config(24))]

    #[test]
    fn plans_of_random_scenes_are_consistent(seed in 0u64..1_000_000, objects in 1usize..12, candidates in 1usize..10) {
        let scene = random_scene(seed, objects, candidates);
        let p = plan(&scene).unwrap();
        prop_assert_eq!(&p, &plan(&scene).unwrap(), "deterministic");

        // Every object exactly once; picks and deferrals partition the order.
        let mut seen: Vec<usize> = p.objects.iter().map(|o| o.object).collect();
        seen.sort_unstable();
        prop_assert_eq!(seen, (0..objects).collect::<Vec<_>>());
        let mut both: Vec<usize> = p.pick_sequence.iter().chain(p.deferred.iter()).copied().collect();
        both.sort_unstable();
        prop_assert_eq!(both, (0..objects).collect::<Vec<_>>());
        prop_assert_eq!(p.next_pick, p.pick_sequence.first().copied());

        // The first object in the order is within the threshold of the nearest one.
        let nearest = p.objects.iter().map(|o| o.sweep_m).fold(f64::INFINITY, f64::min);
        prop_assert!(p.objects[0].sweep_m <= nearest + p.sweep.overlap_threshold_m + 1e-12);

        for o in &p.objects {
            let object = &scene.objects[o.object];
            prop_assert_eq!(o.chosen.iter().count() + o.fallbacks.len() + o.refused.len(), object.candidates.len());
            let ranked: Vec<_> = o.chosen.iter().chain(o.fallbacks.iter()).collect();
            for w in ranked.windows(2) {
                prop_assert!(w[0].coverage_class <= w[1].coverage_class, "ranked by coverage");
                if w[0].coverage_class == w[1].coverage_class {
                    prop_assert!(w[0].candidate < w[1].candidate, "user order within a class");
                }
            }
            for a in ranked {
                prop_assert!(a.watched_sensors < (1 << scene.hand.sensors.len()));
                prop_assert!(a.trip_distance_m <= scene.config.trip_distance_m + 1e-12);
                prop_assert!(a.trip_distance_m >= scene.config.min_trip_distance_m - 1e-12);
                prop_assert!((0.0..=1.0).contains(&a.coverage.covered_fraction));
                prop_assert_eq!(a.slowed, a.coverage_class != supervisor::planning::CoverageClass::Covered);
                if let Some(hit) = approach_hits(&scene, o.object, a) {
                    prop_assert!(false, "{} candidate {} planned free but {}", o.name, a.candidate_name, hit);
                }
            }
        }
    }
}

#[test]
fn estimate_pose_feeds_a_known_object() {
    use shm_schema::{MAX_MARKS_PER_OBJECT, Name, ObjectEstimate, RejectedMark, Stamp};
    use supervisor::planning::scene::pose_from_estimate;
    let t = transform_from_translation_rpy([0.5, 0.1, 0.0], [0.0, 0.0, 0.3]);
    let mut covariance = [0.0; 36];
    covariance[0] = 4e-6;
    covariance[35] = 1e-4;
    let mut estimate = ObjectEstimate {
        stamp: Stamp::default(),
        object_name: Name::truncated("bottle"),
        robot_from_object: shm_pose_from_transform(&t),
        covariance,
        marks_used_len: 0,
        marks_used: [0; MAX_MARKS_PER_OBJECT],
        marks_rejected_len: 0,
        marks_rejected: [RejectedMark::default(); MAX_MARKS_PER_OBJECT],
    };
    let (pose, cov) = pose_from_estimate(&estimate).unwrap();
    assert!((pose.to_homogeneous() - t.to_homogeneous()).norm() < 1e-12);
    assert_eq!(cov[(0, 0)], 4e-6);
    assert_eq!(cov[(5, 5)], 1e-4);
    estimate.covariance[7] = f64::NAN;
    assert!(pose_from_estimate(&estimate).is_none());
    estimate.covariance[7] = 0.0;
    estimate.robot_from_object.rotation_xyzw = [0.0, 0.0, 0.0, 0.5];
    assert!(pose_from_estimate(&estimate).is_none());
}
