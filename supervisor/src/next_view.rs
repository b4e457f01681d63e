//! The next views to take, once nothing known is left: camera poses sampled around the marks
//! no image has shown ([`shown::unshown`]) — each looked at from several distances,
//! elevations and azimuths about the way it may face, kept where the hand can go — and
//! chosen one after another by how many of those marks each would show per second of the
//! motion to it (next-best-view), until no view the hand can take shows enough.
//!
//! A fixed set of candidate views (a grid over the table, [`shown::candidate_views`]) misses
//! what none of them shows: a mark facing the table's far edge from near it, one in a
//! corner beside a container (`tests/tests/scenes.rs`). Views aimed at what is unshown
//! cannot miss it when the hand can take one.

use nalgebra::{UnitQuaternion, Vector3};

use perception::geometry::look_at;

use crate::planning::frames::Transform;
use crate::shown::{Facing, Seeing};
use crate::views::fingers_up;

/// At most this many unshown marks are aimed at (spread evenly over them): neighbours on the
/// grid are shown by the same views, and each aim multiplies the candidates.
const MAX_AIMS: usize = 32;
/// Elevations of the line of sight over a side mark's horizon (deg): from nearly level (the
/// camera beside the table, low) to steep (over the table, above what may stand on it).
const SIDE_ELEVATIONS_DEG: [f64; 4] = [10.0, 25.0, 40.0, 55.0];
/// Turns of the line of sight about the vertical from a side mark's normal (deg).
const SIDE_TURNS_DEG: [f64; 3] = [-30.0, 0.0, 30.0];
/// Elevations a mark facing up is looked at from (deg), from every `UP_AZIMUTHS`-th azimuth.
const UP_ELEVATIONS_DEG: [f64; 3] = [55.0, 70.0, 85.0];
const UP_AZIMUTHS: usize = 8;
/// The distances from the mark as a share of the way from the nearest to the farthest a
/// mark shows from ([`Seeing::range_m`]).
const DISTANCE_SHARES: [f64; 3] = [0.2, 0.5, 0.8];

/// Camera poses looking at marks of `unshown` from directions about the way each faces (see
/// the constants), at distances within `seeing`'s range, as looked at or turned
/// [`fingers_up`] — the first of the two `free` accepts (the hand where it may go).
pub fn aimed_views(
    unshown: &[Facing],
    seeing: &Seeing,
    free: &dyn Fn(&Transform) -> bool,
) -> Vec<Transform> {
    let step = unshown.len().div_ceil(MAX_AIMS).max(1);
    let (near, far) = seeing.range_m;
    let distances = DISTANCE_SHARES.map(|s| near + (far - near) * s);
    let mut out = Vec::new();
    for f in unshown.iter().step_by(step) {
        for dir in directions_about(&f.normal) {
            for d in distances {
                let plain = look_at(&(f.point + dir * d), &f.point);
                if let Some(v) = [plain, fingers_up(&plain)].into_iter().find(|v| free(v)) {
                    out.push(v);
                }
            }
        }
    }
    out
}

/// Unit lines of sight (from the mark to the camera) about a mark facing `normal`.
fn directions_about(normal: &Vector3<f64>) -> Vec<Vector3<f64>> {
    let from = |azimuth: f64, elevation_deg: f64| {
        let e = elevation_deg.to_radians();
        Vector3::new(azimuth.cos() * e.cos(), azimuth.sin() * e.cos(), e.sin())
    };
    if normal.z > 0.7 {
        let mut out = Vec::new();
        for k in 0..UP_AZIMUTHS {
            let a = std::f64::consts::TAU * k as f64 / UP_AZIMUTHS as f64;
            out.extend(UP_ELEVATIONS_DEG.iter().map(|&e| from(a, e)));
        }
        return out;
    }
    let a = normal.y.atan2(normal.x);
    let mut out = Vec::new();
    for turn in SIDE_TURNS_DEG {
        out.extend(
            SIDE_ELEVATIONS_DEG
                .iter()
                .map(|&e| from(a + turn.to_radians(), e)),
        );
    }
    out
}

/// How long the camera takes to go from one view to another, and to take its image there:
/// a free move at `speed_m_s` or at `turn_rad_s`, whichever is the longer, and
/// `per_view_s` (capture, settling).
#[derive(Debug, Clone, Copy)]
pub struct MotionCost {
    pub speed_m_s: f64,
    pub turn_rad_s: f64,
    pub per_view_s: f64,
}

impl MotionCost {
    /// Seconds from camera pose `a` to `b`, the image taken.
    pub fn seconds(&self, a: &Transform, b: &Transform) -> f64 {
        let travel = (b.translation.vector - a.translation.vector).norm() / self.speed_m_s;
        let turn = UnitQuaternion::angle_to(&a.rotation, &b.rotation) / self.turn_rad_s;
        travel.max(turn) + self.per_view_s
    }
}

/// How many views to choose: at most `max`, each showing at least `min_gain` marks no view
/// chosen before it shows.
#[derive(Debug, Clone, Copy)]
pub struct Wanted {
    pub max: usize,
    pub min_gain: usize,
}

/// Up to `wanted.max` of `candidates`, chosen one after another from `start` (the camera
/// now): each the one that `shows` the most of `unshown` not shown by those chosen before
/// it per second of the motion from the last chosen ([`MotionCost`]), showing at least
/// `wanted.min_gain` of them. `shows` is [`shown::shows_for_choice`] past what stands in
/// the way, in the task.
pub fn next_best_views(
    unshown: &[Facing],
    candidates: &[Transform],
    shows: &dyn Fn(&Transform, &Facing) -> bool,
    start: Option<&Transform>,
    cost: &MotionCost,
    wanted: Wanted,
) -> Vec<Transform> {
    let Wanted { max, min_gain } = wanted;
    let shown_by: Vec<Vec<usize>> = candidates
        .iter()
        .map(|v| {
            (0..unshown.len())
                .filter(|&k| shows(v, &unshown[k]))
                .collect()
        })
        .collect();
    let mut covered = vec![false; unshown.len()];
    let mut chosen: Vec<Transform> = Vec::new();
    let mut at = start.copied();
    while chosen.len() < max {
        let mut best: Option<(f64, usize, usize)> = None;
        for (c, ks) in shown_by.iter().enumerate() {
            let gain = ks.iter().filter(|&&k| !covered[k]).count();
            if gain < min_gain.max(1) {
                continue;
            }
            let seconds = at.map_or(cost.per_view_s, |a| cost.seconds(&a, &candidates[c]));
            let rate = gain as f64 / seconds.max(1e-3);
            if best.is_none_or(|(r, _, _)| rate > r) {
                best = Some((rate, gain, c));
            }
        }
        let Some((_, _, c)) = best else { break };
        for &k in &shown_by[c] {
            covered[k] = true;
        }
        chosen.push(candidates[c]);
        at = Some(candidates[c]);
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::Table;
    use crate::shown;
    use perception::Camera;

    const SEEING: Seeing = Seeing {
        cone_deg: 65.0,
        range_m: (0.15, 0.45),
        border_px: 40.0,
    };

    const COST: MotionCost = MotionCost {
        speed_m_s: 0.07,
        turn_rad_s: 1.5,
        per_view_s: 0.5,
    };

    fn camera() -> Camera {
        Camera::pinhole(640, 480, 600.0)
    }

    fn shows(v: &Transform, f: &Facing) -> bool {
        shown::shows_for_choice(&camera(), &SEEING, v, f, &[])
    }

    /// The paper cell's table.
    fn table() -> Table {
        Table {
            robot_from_table: Transform::translation(0.3, -0.225, 0.0),
            size_m: [0.6, 0.45],
            thickness_m: 0.02,
            sigma_m: 0.001,
        }
    }

    /// Within reach (x under 1 m), and over the table only high: where the hand may go in
    /// a cell whose table's far edge is at x = 0.9 m and whose unknown top is 0.23 m (the
    /// camera taken for the hand).
    fn free(v: &Transform) -> bool {
        let p = v.translation.vector;
        p.x < 1.0 && (p.z > 0.23 || (p.x > 0.92 && p.z > 0.03))
    }

    /// The marks near the table's far edge facing away from the robot: only a low view from
    /// beyond that edge shows them.
    fn far_edge_facing_out() -> Vec<Facing> {
        shown::facings(&table())
            .into_iter()
            .filter(|f| f.point.x > 0.82 && f.normal.x > 0.99)
            .collect()
    }

    #[test]
    fn views_aimed_at_marks_facing_the_far_edge_show_them_where_the_grid_shows_none() {
        let (cam, unshown) = (camera(), far_edge_facing_out());
        assert!(!unshown.is_empty());
        let grid = shown::candidate_views(&table(), 0.34, &[35.0, 45.0, 55.0], &free);
        let from_grid = next_best_views(
            &unshown,
            &grid,
            &shows,
            None,
            &COST,
            Wanted {
                max: 4,
                min_gain: 1,
            },
        );
        let aimed = aimed_views(&unshown, &SEEING, &free);
        assert!(
            aimed.iter().all(free),
            "every aimed view is one the hand may take"
        );
        let chosen = next_best_views(
            &unshown,
            &aimed,
            &shows,
            None,
            &COST,
            Wanted {
                max: 4,
                min_gain: 1,
            },
        );
        let shown_by = |views: &[Transform]| {
            (unshown.iter())
                .filter(|f| views.iter().any(|v| shown::shows(&cam, &SEEING, v, 1.0, f)))
                .count()
        };
        assert!(
            shown_by(&chosen) > shown_by(&from_grid),
            "aimed: {} of {}, grid: {}",
            shown_by(&chosen),
            unshown.len(),
            shown_by(&from_grid)
        );
        assert!(shown_by(&chosen) * 2 >= unshown.len());
    }

    #[test]
    fn of_two_views_that_show_as_much_the_nearer_is_taken_first() {
        let f = Facing {
            point: Vector3::new(0.6, 0.0, 0.06),
            normal: Vector3::z(),
        };
        let near_start = look_at(&Vector3::new(0.6, 0.2, 0.4), &f.point);
        let a = look_at(&Vector3::new(0.58, 0.05, 0.35), &f.point);
        let b = look_at(&Vector3::new(0.62, -0.05, 0.35), &f.point);
        let chosen = next_best_views(
            &[f],
            &[b, a],
            &shows,
            Some(&near_start),
            &COST,
            Wanted {
                max: 2,
                min_gain: 1,
            },
        );
        assert_eq!(chosen.len(), 1, "the second shows nothing new");
        assert_eq!(chosen[0].translation, a.translation);
    }

    #[test]
    fn no_view_is_chosen_that_shows_fewer_than_asked() {
        let unshown = far_edge_facing_out();
        let aimed = aimed_views(&unshown, &SEEING, &free);
        let chosen = next_best_views(
            &unshown,
            &aimed,
            &shows,
            None,
            &COST,
            Wanted {
                max: 4,
                min_gain: 10_000,
            },
        );
        assert!(chosen.is_empty());
        assert!(
            next_best_views(
                &[],
                &aimed,
                &shows,
                None,
                &COST,
                Wanted {
                    max: 4,
                    min_gain: 1
                }
            )
            .is_empty()
        );
        assert!(aimed_views(&[], &SEEING, &free).is_empty());
    }
}
