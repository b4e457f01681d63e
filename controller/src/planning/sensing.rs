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

struct Choice {
    level: usize,
    trip_m: f64,
    mask: u32,
    coverage: Coverage,
}

fn better(a: &Coverage, a_trip: f64, b: &Coverage, b_trip: f64) -> bool {
    (a.fully_covered, a.covered_fraction, a_trip) > (b.fully_covered, b.covered_fraction, b_trip)
}

/// Picks the trip-distance level and watch mask giving the best coverage at `speed`.
fn choose(
    scene: &Scene,
    opening_m: f64,
    sensors: &[SensorPose],
    sees: &[[Option<ObstacleKind>; MAX_HAND_SENSORS]; LEVELS.len()],
    speed_m_s: f64,
) -> Choice {
    let cfg = &scene.config;
    let d_stop = cfg.stopping_distance_m(speed_m_s);
    let t_min = cfg.min_trip_distance_m.max(d_stop + cfg.sensor_margin_m);
    let mut best: Option<Choice> = None;
    for (level, factor) in LEVELS.iter().enumerate() {
        let trip = cfg.trip_distance_m * factor;
        if trip < t_min && level > 0 {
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
        let cov = coverage(
            &scene.hand,
            opening_m,
            views.get(..n).unwrap_or(&[]),
            d_stop,
            cfg.standoff_m,
            cfg.max_blind_depth_m,
        );
        let replace = match &best {
            None => true,
            Some(b) => better(&cov, trip, &b.coverage, b.trip_m),
        };
        if replace {
            best = Some(Choice {
                level,
                trip_m: trip,
                mask,
                coverage: cov,
            });
        }
        // Nothing left out: a shorter trip distance only loses coverage.
        if mask.count_ones() as usize == sensors.len() {
            break;
        }
    }
    best.unwrap_or(Choice {
        level: 0,
        trip_m: cfg.trip_distance_m,
        mask: 0,
        coverage: coverage(
            &scene.hand,
            opening_m,
            &[],
            d_stop,
            cfg.standoff_m,
            cfg.max_blind_depth_m,
        ),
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
    let normal = choose(scene, opening, sensors, &sees, cfg.approach_speed_m_s);
    let (choice, speed, slowed, class) = if normal.coverage.fully_covered {
        (
            normal,
            cfg.approach_speed_m_s,
            false,
            CoverageClass::Covered,
        )
    } else {
        let slow = choose(scene, opening, sensors, &sees, cfg.slow_speed_m_s);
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
        .map(|(i, _)| UnwatchedSensor {
            sensor: i,
            name: hand
                .sensors
                .get(i)
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            sees: sees
                .get(choice.level)
                .and_then(|row| row.get(i).copied().flatten())
                .map(|kind| World::describe(scene, kind, object))
                .unwrap_or(super::types::ObstacleRef::Table),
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
