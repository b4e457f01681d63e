//! Proximity-sensor coverage of the approach volume (paper §4.4).
//!
//! The approach moves the hand along its `+z`, fingertips leading. Its volume, as far as
//! unknown obstacles go, is the set of columns `{(x, y, h) : 0 ≤ h ≤ L}` in the hand frame at
//! the standoff, one for each point `(x, y)` of the hand's silhouette (palm and fingers seen
//! along `z`, minus the channel between the fingers, where the known target goes), `L` the
//! approach length. A point obstacle in a column at height `h` meets the hand's leading face
//! of that column (height `z_face`: 0 for a fingertip, `-finger_z` for the palm) after the
//! hand has moved `h - z_face`. Relative to the hand it slides down the column, so it is
//! seen in time when, at some height `h' ≥ z_face + d_stop` (`d_stop`: the stopping distance
//! at the approach speed), it lies inside a watched sensor's cone and closer to its apex than
//! the trip distance. The cone meets a column in one interval `[lo, hi]` (both sets are
//! convex), so a column is seen for every obstacle starting above
//! `b = max(lo, z_face + d_stop)` (if `b ≤ hi`): `b` is the column's blind depth.
//!
//! The approach is *covered* when every sampled column's blind depth is at most
//! `max_blind_depth_m`. The columns are sampled on a 3 x 3 grid per fingertip face and a
//! 3 x 5 grid on the palm's front face. All of it is in the hand frame, so it depends only
//! on the hand, the jaw opening, the watched sensors, the trip distance and the speed.

use nalgebra::Vector3;

use super::hand::{HandModel, HandPart, MAX_HAND_SENSORS};
use super::types::Coverage;

/// A watched sensor's field of view in the hand frame, truncated at `reach_m` from the apex.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SensorView {
    pub apex: Vector3<f64>,
    pub axis: Vector3<f64>,
    pub cos_half_angle: f64,
    pub reach_m: f64,
}

/// Up to this many columns are sampled.
const MAX_SAMPLES: usize = 9 + 9 + 15;

#[derive(Debug, Clone, Copy)]
struct Column {
    x: f64,
    y: f64,
    z_face: f64,
    part: HandPart,
}

/// The columns sampled at `opening_m` (nominal geometry, no clearance).
fn columns(hand: &HandModel, opening_m: f64, out: &mut [Column; MAX_SAMPLES]) -> usize {
    let f = hand.finger_size_m;
    let p = hand.palm_size_m;
    let inner = opening_m / 2.0;
    let outer = inner + f.y;
    let mut n = 0;
    let mut push = |c: Column, n: &mut usize| {
        if let Some(slot) = out.get_mut(*n) {
            *slot = c;
            *n += 1;
        }
    };
    for (sign, part) in [(1.0, HandPart::LeftFinger), (-1.0, HandPart::RightFinger)] {
        for xi in [-0.5, 0.0, 0.5] {
            for y in [inner, (inner + outer) / 2.0, outer] {
                push(
                    Column {
                        x: xi * f.x,
                        y: sign * y,
                        z_face: 0.0,
                        part,
                    },
                    &mut n,
                );
            }
        }
    }
    let eps = 1e-9;
    for xi in [-0.5, 0.0, 0.5] {
        for yi in [-0.5, -0.25, 0.0, 0.25, 0.5] {
            let x = xi * p.x;
            let y = yi * p.y;
            let in_channel = y.abs() < inner - eps;
            let under_finger =
                x.abs() <= f.x / 2.0 + eps && y.abs() >= inner - eps && y.abs() <= outer + eps;
            if in_channel || under_finger {
                continue;
            }
            push(
                Column {
                    x,
                    y,
                    z_face: -f.z,
                    part: HandPart::Palm,
                },
                &mut n,
            );
        }
    }
    n
}

/// The interval of heights `h` where the column through `(x, y)` (parallel to hand `z`)
/// lies inside the view: inside the cone's forward nappe and within `reach_m` of the apex.
pub(crate) fn column_interval(x: f64, y: f64, view: &SensorView) -> Option<(f64, f64)> {
    let dx = x - view.apex.x;
    let dy = y - view.apex.y;
    let r2 = dx * dx + dy * dy;
    let reach2 = view.reach_m * view.reach_m;
    if r2 > reach2 {
        return None;
    }
    let s = (reach2 - r2).sqrt();
    let (ax, ay, az) = (view.axis.x, view.axis.y, view.axis.z);
    let c2 = view.cos_half_angle * view.cos_half_angle;
    let k = dx * ax + dy * ay;
    // t = h - apex.z; inside when k + az t ≥ 0 and (k + az t)² ≥ c² (r² + t²).
    let inside = |t: f64| {
        let f = k + az * t;
        let tol = 1e-12 * (1.0 + r2 + t * t);
        f >= -1e-12 && f * f - c2 * (r2 + t * t) >= -tol
    };
    // The feasible set is one interval (a convex set cut by a line), and its ends are
    // among the critical points: the ball's limits, the roots of the cone's quadratic and
    // the apex plane. The smallest and largest critical points that test inside bound it.
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    let mut consider = |t: f64| {
        if t.is_finite() && (-s..=s).contains(&t) && inside(t) {
            lo = lo.min(t);
            hi = hi.max(t);
        }
    };
    consider(-s);
    consider(s);
    let a = az * az - c2;
    let b = 2.0 * k * az;
    let cc = k * k - c2 * r2;
    if a.abs() > 1e-12 {
        let disc = b * b - 4.0 * a * cc;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            consider((-b - sq) / (2.0 * a));
            consider((-b + sq) / (2.0 * a));
        }
    } else if b.abs() > 1e-12 {
        consider(-cc / b);
    }
    if az.abs() > 1e-12 {
        consider(-k / az);
    }
    (lo <= hi).then_some((lo + view.apex.z, hi + view.apex.z))
}

/// Coverage of an approach of length `length_m` by `views`, for each stopping distance in
/// `d_stops_m` (one per candidate speed; the cone intervals are computed once).
pub(crate) fn coverage<const N: usize>(
    hand: &HandModel,
    opening_m: f64,
    views: &[SensorView],
    d_stops_m: [f64; N],
    length_m: f64,
    max_blind_depth_m: f64,
) -> [Coverage; N] {
    let mut cols = [Column {
        x: 0.0,
        y: 0.0,
        z_face: 0.0,
        part: HandPart::Palm,
    }; MAX_SAMPLES];
    let n = columns(hand, opening_m, &mut cols);
    let views = views
        .get(..views.len().min(MAX_HAND_SENSORS))
        .unwrap_or(&[]);
    let mut seen_total = [0.0; N];
    let mut worst = [(f64::NEG_INFINITY, cols[0]); N];
    let mut uncovered = [0usize; N];
    for col in cols.iter().take(n) {
        let mut blind = [length_m; N];
        for view in views {
            if let Some((lo, hi)) = column_interval(col.x, col.y, view) {
                for (b, d_stop) in blind.iter_mut().zip(d_stops_m) {
                    let e = lo.max(col.z_face + d_stop);
                    if e <= hi {
                        *b = b.min(e.max(0.0));
                    }
                }
            }
        }
        for k in 0..N {
            let b = blind[k].clamp(0.0, length_m);
            seen_total[k] += length_m - b;
            if b > max_blind_depth_m {
                uncovered[k] += 1;
            }
            if b > worst[k].0 {
                worst[k] = (b, *col);
            }
        }
    }
    std::array::from_fn(|k| {
        let fraction = if n == 0 || length_m <= 0.0 {
            0.0
        } else {
            seen_total[k] / (n as f64 * length_m)
        };
        let (depth, col) = worst[k];
        Coverage {
            fully_covered: uncovered[k] == 0 && n > 0,
            covered_fraction: fraction,
            worst_blind_depth_m: depth.max(0.0),
            worst_point_hand_m: [col.x, col.y, col.z_face],
            worst_part: col.part,
            samples: n,
            uncovered_samples: uncovered[k],
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn forward(apex: Vector3<f64>, half_deg: f64, reach: f64) -> SensorView {
        SensorView {
            apex,
            axis: Vector3::z(),
            cos_half_angle: half_deg.to_radians().cos(),
            reach_m: reach,
        }
    }

    #[test]
    fn on_axis_column_is_seen_from_the_apex_to_the_reach() {
        let v = forward(Vector3::zeros(), 30.0, 0.1);
        let (lo, hi) = column_interval(0.0, 0.0, &v).unwrap();
        assert!(lo.abs() < 1e-9);
        assert!((hi - 0.1).abs() < 1e-9);
    }

    #[test]
    fn off_axis_column_enters_the_cone_later() {
        let v = forward(Vector3::zeros(), 45.0, 0.1);
        let (lo, hi) = column_interval(0.02, 0.0, &v).unwrap();
        assert!((lo - 0.02).abs() < 1e-9, "lo {lo}");
        assert!((hi - (0.01f64 - 0.0004).sqrt()).abs() < 1e-9, "hi {hi}");
    }

    #[test]
    fn column_outside_reach_is_never_seen() {
        let v = forward(Vector3::zeros(), 45.0, 0.01);
        assert!(column_interval(0.02, 0.0, &v).is_none());
    }

    #[test]
    fn sideways_sensor_meets_a_column_in_a_bounded_interval() {
        let v = SensorView {
            apex: Vector3::zeros(),
            axis: Vector3::x(),
            cos_half_angle: 20f64.to_radians().cos(),
            reach_m: 1.0,
        };
        let (lo, hi) = column_interval(0.1, 0.0, &v).unwrap();
        let expected = 0.1 * 20f64.to_radians().tan();
        assert!((lo + expected).abs() < 1e-9 && (hi - expected).abs() < 1e-9);
    }

    #[test]
    fn no_sensor_means_no_coverage() {
        let hand = HandModel::paper_like();
        let [c] = coverage(&hand, 0.06, &[], [0.005], 0.1, 0.04);
        assert!(!c.fully_covered);
        assert_eq!(c.covered_fraction, 0.0);
        assert_eq!(c.uncovered_samples, c.samples);
    }
}
