//! Seeded random scenes for the planning benchmarks (`cell bench plan`, `benches/plan.rs`)
//! and the property tests: boxes on a jittered grid on a 0.8 m x 1.2 m table in front of
//! the robot, each with top and side grasp candidates (jaw across a face, 12–45 mm of
//! slack), some too wide for the hand, some blocked by neighbours, the table or the target's
//! own uncertainty.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::config::{PlannerConfig, Workspace};
use super::frames::transform_from_translation_rpy;
use super::hand::HandModel;
use super::scene::{BoxShape, GraspCandidate, KnownObject, Scene, Table};
use super::uncertainty::diagonal_covariance;

/// Table depth (along robot x) and width (along robot y) of the random scenes (m).
pub const TABLE_SIZE_M: [f64; 2] = [0.8, 1.2];

/// A random scene of `objects` boxes with `candidates` grasp candidates each, fully
/// determined by `seed`. `objects` is capped at [`super::scene::MAX_OBJECTS`] and
/// `candidates` at [`super::scene::MAX_CANDIDATES`].
pub fn random_scene(seed: u64, objects: usize, candidates: usize) -> Scene {
    let objects = objects.min(super::scene::MAX_OBJECTS);
    let candidates = candidates.min(super::scene::MAX_CANDIDATES);
    let mut rng = StdRng::seed_from_u64(seed);
    let [depth, width] = TABLE_SIZE_M;
    let table = Table {
        robot_from_table: transform_from_translation_rpy([0.30, -width / 2.0, 0.0], [0.0; 3]),
        size_m: TABLE_SIZE_M,
        thickness_m: 0.03,
        sigma_m: 0.001,
    };
    let rows = ((objects as f64 * depth / width).sqrt().ceil() as usize).max(1);
    let cols = objects.div_ceil(rows).max(1);
    let cell = [depth / rows as f64, width / cols as f64];
    let max_footprint = (cell[0].min(cell[1]) * 0.6).min(0.08);

    let mut list = Vec::with_capacity(objects);
    for i in 0..objects {
        let (r, c) = (i / cols, i % cols);
        let hx = rng.random_range(0.35..1.0) * max_footprint / 2.0;
        let hy = rng.random_range(0.35..1.0) * max_footprint / 2.0;
        let hz = rng.random_range(0.025..0.125);
        let slack = [
            (cell[0] - 2.0 * hx.max(hy) * std::f64::consts::SQRT_2).max(0.0) / 2.0,
            (cell[1] - 2.0 * hx.max(hy) * std::f64::consts::SQRT_2).max(0.0) / 2.0,
        ];
        let tx = 0.30 + (r as f64 + 0.5) * cell[0] + rng.random_range(-0.5..=0.5) * slack[0];
        let ty =
            -width / 2.0 + (c as f64 + 0.5) * cell[1] + rng.random_range(-0.5..=0.5) * slack[1];
        let yaw = rng.random_range(-PI..PI);
        let shape = BoxShape {
            center_m: Vector3::new(0.0, 0.0, hz),
            half_extents_m: Vector3::new(hx, hy, hz),
        };
        let mut cands = Vec::with_capacity(candidates);
        for k in 0..candidates {
            cands.push(if k % 3 == 2 {
                side_candidate(&mut rng, k, &shape)
            } else {
                top_candidate(&mut rng, k, &shape)
            });
        }
        let sp = [0; 3].map(|_| rng.random_range(0.0005..0.003));
        let sr = [0; 3].map(|_| rng.random_range(0.2f64..1.5).to_radians());
        list.push(KnownObject {
            name: format!("object-{i}"),
            storage: format!("bin-{}", i % 3),
            shape,
            robot_from_object: transform_from_translation_rpy([tx, ty, 0.0], [0.0, 0.0, yaw]),
            covariance: diagonal_covariance(sp, sr),
            candidates: cands,
        });
    }
    Scene {
        name: format!("random-{seed}-{objects}x{candidates}"),
        table,
        objects: list,
        unseen: Vec::new(),
        hand: HandModel::paper_like(),
        workspace: Workspace::default(),
        config: PlannerConfig::default(),
    }
}

fn top_candidate(rng: &mut StdRng, k: usize, shape: &BoxShape) -> GraspCandidate {
    let h = shape.half_extents_m;
    // Jaw across a face, give or take 10°.
    let yaw = (rng.random_range(0..4) as f64) * FRAC_PI_2 + rng.random_range(-0.17..0.17);
    let across = 2.0 * (h.x * yaw.sin().abs() + h.y * yaw.cos().abs());
    let depth = rng.random_range(0.015..(2.0 * h.z - 0.005).clamp(0.02, 0.07));
    let top = shape.center_m.z + h.z;
    GraspCandidate {
        name: format!("top-{k}"),
        object_from_hand: transform_from_translation_rpy(
            [shape.center_m.x, shape.center_m.y, top - depth],
            [PI, 0.0, yaw],
        ),
        jaw_opening_m: across + rng.random_range(0.012..0.040),
    }
}

fn side_candidate(rng: &mut StdRng, k: usize, shape: &BoxShape) -> GraspCandidate {
    let h = shape.half_extents_m;
    let phi = (rng.random_range(0..4) as f64) * FRAC_PI_2 + rng.random_range(-0.2..0.2);
    let along = h.x * phi.cos().abs() + h.y * phi.sin().abs();
    let across = 2.0 * (h.x * phi.sin().abs() + h.y * phi.cos().abs());
    let reach = along * rng.random_range(-0.2..0.4);
    let height = shape.center_m.z + (rng.random_range(0.3..0.8) - 0.5) * 2.0 * h.z;
    GraspCandidate {
        name: format!("side-{k}"),
        object_from_hand: transform_from_translation_rpy(
            [
                shape.center_m.x + phi.cos() * reach,
                shape.center_m.y + phi.sin() * reach,
                height,
            ],
            [0.0, FRAC_PI_2, phi],
        ),
        jaw_opening_m: across + rng.random_range(0.012..0.045),
    }
}
