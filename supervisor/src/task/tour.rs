//! The order of visiting a set of views with the least travel.

use crate::planning::frames::Transform;

/// Length a turn counts for when ordering moves (m per rad; as in the motion timeout).
const TURN_LENGTH_M_PER_RAD: f64 = 0.2;

/// The travel of a straight move `a` → `b` as the controller's profile sees it: the larger
/// of the distance and the turn as a length.
fn travel_m(a: &Transform, b: &Transform) -> f64 {
    (b.translation.vector - a.translation.vector)
        .norm()
        .max(a.rotation.angle_to(&b.rotation) * TURN_LENGTH_M_PER_RAD)
}

/// The order of visiting every pose of `poses` from `start` with the least total travel
/// ([`travel_m`]); exhaustive, with pruning, up to 9 poses, else nearest next.
pub(super) fn shortest_tour(start: &Transform, poses: &[Transform]) -> Vec<usize> {
    fn extend(
        at: &Transform,
        poses: &[Transform],
        used: &mut Vec<bool>,
        path: &mut Vec<usize>,
        so_far: f64,
        best: &mut (f64, Vec<usize>),
    ) {
        if so_far >= best.0 {
            return;
        }
        if path.len() == poses.len() {
            *best = (so_far, path.clone());
            return;
        }
        for k in 0..poses.len() {
            if used[k] {
                continue;
            }
            used[k] = true;
            path.push(k);
            extend(
                &poses[k],
                poses,
                used,
                path,
                so_far + travel_m(at, &poses[k]),
                best,
            );
            path.pop();
            used[k] = false;
        }
    }
    if poses.len() > 9 {
        // Too many for the exhaustive search (9! orders): the nearest one next.
        let (mut at, mut left): (Transform, Vec<usize>) = (*start, (0..poses.len()).collect());
        let mut order = Vec::with_capacity(poses.len());
        while !left.is_empty() {
            let i = (0..left.len())
                .min_by(|&a, &b| {
                    travel_m(&at, &poses[left[a]]).total_cmp(&travel_m(&at, &poses[left[b]]))
                })
                .unwrap_or(0);
            let k = left.swap_remove(i);
            order.push(k);
            at = poses[k];
        }
        return order;
    }
    let mut best = (f64::INFINITY, (0..poses.len()).collect());
    extend(
        start,
        poses,
        &mut vec![false; poses.len()],
        &mut Vec::new(),
        0.0,
        &mut best,
    );
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn a_tour_of_many_views_visits_each_once_nearest_first() {
        let at = |x: f64| {
            Transform::from_parts(
                Translation3::new(x, 0.0, 0.4),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
            )
        };
        let xs = [0.9, 0.1, 0.5, 0.3, 0.7, 0.2, 0.8, 0.4, 0.6, 1.0, 0.0, 1.1];
        let poses: Vec<Transform> = xs.iter().map(|&x| at(x)).collect();
        let tour = shortest_tour(&at(-0.05), &poses);
        let visited: Vec<f64> = tour.iter().map(|&k| xs[k]).collect();
        let mut sorted = xs.to_vec();
        sorted.sort_by(f64::total_cmp);
        assert_eq!(visited, sorted);
    }

    #[test]
    fn the_shortest_tour_goes_round_the_circle_from_the_nearest_view() {
        let at = |deg: f64| {
            let a = deg.to_radians();
            Transform::from_parts(
                Translation3::new(0.5 + 0.3 * a.cos(), 0.3 * a.sin(), 0.4),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, a),
            )
        };
        // The search views' order: across the circle and back.
        let azimuths = [180.0, 135.0, 225.0, 90.0, 270.0, 0.0];
        let poses: Vec<Transform> = azimuths.iter().map(|&d| at(d)).collect();
        let tour = shortest_tour(&at(170.0), &poses);
        let visited: Vec<f64> = tour.iter().map(|&k| azimuths[k]).collect();
        let total = |order: &[usize]| {
            let mut from = at(170.0);
            order.iter().fold(0.0, |sum, &k| {
                let d = travel_m(&from, &poses[k]);
                from = poses[k];
                sum + d
            })
        };
        assert_eq!(visited[0], 180.0, "{visited:?}");
        // Round the circle one way, each neighbour once.
        assert!(
            visited == [180.0, 135.0, 90.0, 0.0, 270.0, 225.0]
                || visited == [180.0, 225.0, 270.0, 0.0, 90.0, 135.0],
            "{visited:?}"
        );
        assert!(total(&tour) < total(&[0, 1, 2, 3, 4, 5]));
        let mut sorted = tour.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, vec![0, 1, 2, 3, 4, 5]);
    }
}
