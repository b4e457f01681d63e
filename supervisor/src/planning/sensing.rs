//! Which sensors to watch on an approach, at what trip distance and speed (paper §4.4).
//!
//! A watched sensor must not trip on something known: the target it approaches, the table
//! under the fingertips, a neighbour beside the path. A sensor *sees* a known box at trip
//! distance `T` when its cone, cut by a plane at `T` from the apex (a superset of what it
//! trips on), meets the box anywhere along the approach (parry3d shape cast of a cone; the
//! table top analytically). Such a sensor is left out. The trip distance is tried at
//! `T0`, `0.75 T0` and `0.5 T0` (never below the smallest useful one, stopping distance plus
//! margin); the level giving the best coverage wins. If the approach is not covered at the
//! normal speed, the slow speed is planned instead.

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::query::{ShapeCastOptions, cast_shapes};
use parry3d::shape::Cone;

use super::coverage::{SensorView, coverage};
use super::frames::{Aabb, PoseRecord, Transform, to_parry_pose, to_parry_vector};
use super::grasp::CandidateGeometry;
use super::hand::MAX_HAND_SENSORS;
use super::scene::{GraspCandidate, Scene};
use super::types::{Approach, Coverage, CoverageClass, UnwatchedSensor};
use super::world::{ObstacleKind, World};

const LEVELS: [f64; 3] = [1.0, 0.75, 0.5];

#[derive(Debug, Clone, Copy)]
struct SensorPose {
    apex_hand: Vector3<f64>,
    axis_hand: Vector3<f64>,
    apex_standoff: Vector3<f64>,
    axis_robot: Vector3<f64>,
    tan_half: f64,
    cos_half: f64,
    range_m: f64,
}

/// What sensor `s` sees within `trip_m` along the approach, if anything known.
fn sees_known(
    world: &World,
    geom: &CandidateGeometry,
    s: &SensorPose,
    trip_m: f64,
) -> Option<ObstacleKind> {
    let reach = trip_m.min(s.range_m);
    let radius = reach * s.tan_half;
    // Table top: the lowest point of the truncated cone over the approach.
    let up = world.table_up_robot;
    let a_up = s.axis_robot.dot(&up).clamp(-1.0, 1.0);
    let base_lowest = reach * a_up - radius * (1.0 - a_up * a_up).max(0.0).sqrt();
    let apex_height = world
        .table_height(&s.apex_standoff)
        .min(world.table_height(&(s.apex_standoff + geom.motion_m)));
    if apex_height + base_lowest.min(0.0) < 0.0 {
        let apex_grasp = world.table_from_robot * Point3::from(s.apex_standoff + geom.motion_m);
        let [sx, sy] = world.table_size_m;
        if apex_grasp.x >= -reach
            && apex_grasp.x <= sx + reach
            && apex_grasp.y >= -reach
            && apex_grasp.y <= sy + reach
        {
            return Some(ObstacleKind::Table);
        }
    }
    // Known objects (nominal boxes): broad phase on the swept cone's bounds, then a cast.
    let base_center = s.apex_standoff + s.axis_robot * reach;
    let disc = Vector3::new(
        radius * (1.0 - s.axis_robot.x * s.axis_robot.x).max(0.0).sqrt(),
        radius * (1.0 - s.axis_robot.y * s.axis_robot.y).max(0.0).sqrt(),
        radius * (1.0 - s.axis_robot.z * s.axis_robot.z).max(0.0).sqrt(),
    );
    let at_standoff = Aabb {
        min: s.apex_standoff.inf(&(base_center - disc)),
        max: s.apex_standoff.sup(&(base_center + disc)),
    };
    let swept = at_standoff.union(&Aabb {
        min: at_standoff.min + geom.motion_m,
        max: at_standoff.max + geom.motion_m,
    });
    let mut cone_pose = None;
    for obstacle in &world.obstacles {
        if !matches!(obstacle.kind, ObstacleKind::Object(_))
            || !swept.intersects(&obstacle.nominal_aabb)
            || separated_on_box_axes(s, reach, radius, &geom.motion_m, obstacle)
        {
            continue;
        }
        let (pose, cone) = *cone_pose.get_or_insert_with(|| {
            let rotation = UnitQuaternion::rotation_between(&(-Vector3::y()), &s.axis_robot)
                .unwrap_or_else(|| {
                    UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0)
                });
            let center = s.apex_standoff + s.axis_robot * (reach / 2.0);
            let pose = to_parry_pose(&Transform::from_parts(Translation3::from(center), rotation));
            (pose, Cone::new((reach / 2.0) as f32, radius as f32))
        });
        let options = ShapeCastOptions {
            max_time_of_impact: 1.0,
            target_distance: 0.0,
            stop_at_penetration: true,
            compute_impact_geometry_on_penetration: false,
        };
        let hit = cast_shapes(
            &pose,
            to_parry_vector(&geom.motion_m),
            &cone,
            &obstacle.pose,
            parry3d::math::Vector::ZERO,
            &obstacle.nominal,
            options,
        );
        if !matches!(hit, Ok(None)) {
            return Some(obstacle.kind);
        }
    }
    None
}

/// True when a face axis of the obstacle's nominal box separates it from the swept,
/// plane-truncated cone (the convex hull of the apex and base disc at both ends of the
/// approach). A cheap exact reject before the parry cast.
fn separated_on_box_axes(
    s: &SensorPose,
    reach: f64,
    radius: f64,
    motion: &Vector3<f64>,
    obstacle: &super::world::Obstacle,
) -> bool {
    let base = s.apex_standoff + s.axis_robot * reach;
    for j in 0..3 {
        let u = obstacle.axes.column(j);
        let apex = s.apex_standoff.dot(&u);
        let a_u = s.axis_robot.dot(&u);
        let spread = radius * (1.0 - a_u * a_u).max(0.0).sqrt();
        let base_c = base.dot(&u);
        let m = motion.dot(&u);
        let lo = apex.min(base_c - spread) + m.min(0.0);
        let hi = apex.max(base_c + spread) + m.max(0.0);
        let c = obstacle.center_m.dot(&u);
        let h = obstacle.half_extents_m[j];
        if hi < c - h || lo > c + h {
            return true;
        }
    }
    false
}

#[derive(Debug, Clone, Copy)]
struct Choice {
    level: usize,
    trip_m: f64,
    mask: u32,
    coverage: Coverage,
}

fn better(a: &Coverage, a_trip: f64, b: &Coverage, b_trip: f64) -> bool {
    (a.fully_covered, a.covered_fraction, a_trip) > (b.fully_covered, b.covered_fraction, b_trip)
}

/// For each of `speeds`, the trip-distance level and watch mask giving the best coverage.
fn choose(
    scene: &Scene,
    opening_m: f64,
    sensors: &[SensorPose],
    sees: &[[Option<ObstacleKind>; MAX_HAND_SENSORS]; LEVELS.len()],
    speeds_m_s: [f64; 2],
) -> [Choice; 2] {
    let cfg = &scene.config;
    let d_stops = speeds_m_s.map(|v| cfg.stopping_distance_m(v));
    let t_mins = d_stops.map(|d| cfg.min_trip_distance_m.max(d + cfg.sensor_margin_m));
    let mut best: [Option<Choice>; 2] = [None; 2];
    let mut previous_mask = None;
    for (level, factor) in LEVELS.iter().enumerate() {
        let trip = cfg.trip_distance_m * factor;
        // The first level always counts; later ones only if at least one speed can use them.
        let usable: [bool; 2] = std::array::from_fn(|k| level == 0 || trip >= t_mins[k]);
        if !usable.iter().any(|&u| u) {
            break;
        }
        let mut views = [SensorView {
            apex: Vector3::zeros(),
            axis: Vector3::z(),
            cos_half_angle: 1.0,
            reach_m: 0.0,
        }; MAX_HAND_SENSORS];
        let mut n = 0;
        let mut mask = 0u32;
        for (i, s) in sensors.iter().enumerate() {
            let free = sees
                .get(level)
                .and_then(|row| row.get(i))
                .is_some_and(|seen| seen.is_none());
            if free && let Some(view) = views.get_mut(n) {
                *view = SensorView {
                    apex: s.apex_hand,
                    axis: s.axis_hand,
                    cos_half_angle: s.cos_half,
                    reach_m: trip.min(s.range_m),
                };
                n += 1;
                mask |= 1 << i;
            }
        }
        // Same sensors at a shorter trip distance can only cover less.
        if previous_mask == Some(mask) {
            continue;
        }
        previous_mask = Some(mask);
        let covs = coverage(
            &scene.hand,
            opening_m,
            views.get(..n).unwrap_or(&[]),
            d_stops,
            cfg.standoff_m,
            cfg.max_blind_depth_m,
        );
        for k in 0..2 {
            if !usable[k] {
                continue;
            }
            let replace = match &best[k] {
                None => true,
                Some(b) => better(&covs[k], trip, &b.coverage, b.trip_m),
            };
            if replace {
                best[k] = Some(Choice {
                    level,
                    trip_m: trip,
                    mask,
                    coverage: covs[k],
                });
            }
        }
        // Nothing left out: a shorter trip distance only loses coverage.
        if mask.count_ones() as usize == sensors.len() {
            break;
        }
    }
    std::array::from_fn(|k| {
        best[k].unwrap_or_else(|| {
            let [cov] = coverage(
                &scene.hand,
                opening_m,
                &[],
                [d_stops[k]],
                cfg.standoff_m,
                cfg.max_blind_depth_m,
            );
            Choice {
                level: 0,
                trip_m: cfg.trip_distance_m,
                mask: 0,
                coverage: cov,
            }
        })
    })
}

/// Turns a collision-free candidate into an executable approach.
pub(crate) fn plan_approach(
    scene: &Scene,
    world: &World,
    object: usize,
    candidate_index: usize,
    candidate: &GraspCandidate,
    geom: &CandidateGeometry,
) -> Approach {
    let hand = &scene.hand;
    let opening = candidate.jaw_opening_m;
    let rotation = geom.robot_from_hand_grasp.rotation;
    let mut sensors = [SensorPose {
        apex_hand: Vector3::zeros(),
        axis_hand: Vector3::z(),
        apex_standoff: Vector3::zeros(),
        axis_robot: Vector3::z(),
        tan_half: 0.0,
        cos_half: 1.0,
        range_m: 0.0,
    }; MAX_HAND_SENSORS];
    let count = hand.sensors.len().min(MAX_HAND_SENSORS);
    for (slot, s) in sensors.iter_mut().zip(hand.sensors.iter()) {
        let apex_hand = hand.sensor_apex(s, opening);
        *slot = SensorPose {
            apex_hand,
            axis_hand: s.direction.into_inner(),
            apex_standoff: (geom.robot_from_hand_standoff * Point3::from(apex_hand)).coords,
            axis_robot: rotation * s.direction.into_inner(),
            tan_half: s.half_angle_rad.tan(),
            cos_half: s.half_angle_rad.cos(),
            range_m: s.range_m,
        };
    }
    let sensors = sensors.get(..count).unwrap_or(&[]);

    let mut sees = [[None; MAX_HAND_SENSORS]; LEVELS.len()];
    for (level, factor) in LEVELS.iter().enumerate() {
        let trip = scene.config.trip_distance_m * factor;
        for (i, s) in sensors.iter().enumerate() {
            // A sensor clear at a longer trip distance is clear at a shorter one.
            let clear_before = level > 0 && sees[level - 1][i].is_none();
            sees[level][i] = if clear_before {
                None
            } else {
                sees_known(world, geom, s, trip)
            };
        }
    }

    let cfg = &scene.config;
    let [normal, slow] = choose(
        scene,
        opening,
        sensors,
        &sees,
        [cfg.approach_speed_m_s, cfg.slow_speed_m_s],
    );
    let (choice, speed, slowed, class) = if normal.coverage.fully_covered {
        (
            normal,
            cfg.approach_speed_m_s,
            false,
            CoverageClass::Covered,
        )
    } else {
        let class = if slow.coverage.fully_covered {
            CoverageClass::CoveredWhenSlow
        } else {
            CoverageClass::NotCovered
        };
        (slow, cfg.slow_speed_m_s, true, class)
    };

    let unwatched = sensors
        .iter()
        .enumerate()
        .filter(|(i, _)| choice.mask & (1 << i) == 0)
        .filter_map(|(i, _)| {
            let kind = sees.get(choice.level)?.get(i).copied().flatten()?;
            Some(UnwatchedSensor {
                sensor: i,
                name: hand
                    .sensors
                    .get(i)
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                sees: World::describe(scene, kind, object),
            })
        })
        .collect();

    Approach {
        candidate: candidate_index,
        candidate_name: candidate.name.clone(),
        jaw_opening_m: opening,
        robot_from_hand_standoff: PoseRecord::from_transform(&geom.robot_from_hand_standoff),
        robot_from_hand_grasp: PoseRecord::from_transform(&geom.robot_from_hand_grasp),
        approach_length_m: geom.motion_m.norm(),
        speed_m_s: speed,
        slowed,
        watched_sensors: choice.mask,
        trip_distance_m: choice.trip_m,
        unwatched,
        coverage: choice.coverage,
        coverage_class: class,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::frames::transform_from_translation_rpy;
    use crate::planning::scene::BoxShape;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// The cheap separating-axis reject never rejects a pair the parry cast finds touching.
    #[test]
    fn box_axis_reject_agrees_with_the_cast() {
        let mut rng = StdRng::seed_from_u64(11);
        let mut rejected = 0;
        for _ in 0..2000 {
            let dir = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            if dir.norm() < 1e-3 {
                continue;
            }
            let axis = dir.normalize();
            let half = 25f64.to_radians();
            let s = SensorPose {
                apex_hand: Vector3::zeros(),
                axis_hand: Vector3::z(),
                apex_standoff: Vector3::new(
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                ),
                axis_robot: axis,
                tan_half: half.tan(),
                cos_half: half.cos(),
                range_m: 0.1,
            };
            let motion = Vector3::new(0.0, 0.0, rng.random_range(-0.1..0.1));
            let robot_from_box = transform_from_translation_rpy(
                [
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    0.0,
                ],
                [0.0, 0.0, rng.random_range(-3.0..3.0)],
            );
            let shape = BoxShape {
                center_m: Vector3::zeros(),
                half_extents_m: Vector3::new(0.02, 0.03, 0.04),
            };
            let mut scene = crate::planning::bench_scenes::random_scene(1, 0, 0);
            scene.objects.push(crate::planning::scene::KnownObject {
                name: "box".into(),
                storage: "bin".into(),
                shape,
                robot_from_object: robot_from_box,
                covariance: nalgebra::Matrix6::zeros(),
                candidates: Vec::new(),
            });
            let world = World::build(&scene);
            let obstacle = &world.obstacles[1];
            let reach = 0.04;
            let radius = reach * s.tan_half;
            if separated_on_box_axes(&s, reach, radius, &motion, obstacle) {
                rejected += 1;
                let rotation = UnitQuaternion::rotation_between(&(-Vector3::y()), &axis)
                    .unwrap_or_else(|| {
                        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0)
                    });
                let center = s.apex_standoff + axis * (reach / 2.0);
                let pose =
                    to_parry_pose(&Transform::from_parts(Translation3::from(center), rotation));
                let hit = cast_shapes(
                    &pose,
                    to_parry_vector(&motion),
                    &Cone::new((reach / 2.0) as f32, radius as f32),
                    &obstacle.pose,
                    parry3d::math::Vector::ZERO,
                    &obstacle.nominal,
                    ShapeCastOptions::with_max_time_of_impact(1.0),
                )
                .unwrap();
                assert!(hit.is_none(), "rejected a touching pair: {hit:?}");
            }
        }
        assert!(rejected > 100, "the reject should fire often: {rejected}");
    }
}
