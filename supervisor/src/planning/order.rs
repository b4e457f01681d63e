//! Conveyance order (paper §4.2).
//!
//! A line parallel to the table edge facing the robot is swept across the table, away from
//! the robot. The robot-facing edge is the one whose outward direction points most towards
//! the robot; the sweep runs along the table axis opposite to it. Each object's *sweep
//! distance* is the distance, along the sweep, from that edge to the object's nearest box
//! corner: where the line meets it. Repeatedly, among the objects left, those within the
//! overlap threshold of the nearest count as overlapping and the one with the highest top
//! goes first (ties: nearer, then scene order).

use nalgebra::{Point3, Vector3};

use super::scene::{KnownObject, Table};

/// The sweep line's geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SweepFrame {
    /// Sweep direction, robot frame.
    pub direction: Vector3<f64>,
    /// Table up, robot frame.
    pub up: Vector3<f64>,
    /// Table origin, robot frame.
    pub origin: Vector3<f64>,
    /// Sweep coordinate of the robot-facing edge.
    pub near_edge: f64,
    /// "+x", "-x", "+y" or "-y".
    pub axis_label: &'static str,
}

impl SweepFrame {
    pub fn new(table: &Table) -> Self {
        let t = &table.robot_from_table;
        let [sx, sy] = table.size_m;
        let up = t.rotation * Vector3::z();
        let origin = t.translation.vector;
        let center = (t * Point3::new(sx / 2.0, sy / 2.0, 0.0)).coords;
        // From the robot towards the table centre, in the table plane.
        let towards = center - up * center.dot(&up);
        let axes = [
            ("+x", t.rotation * Vector3::x()),
            ("-x", -(t.rotation * Vector3::x())),
            ("+y", t.rotation * Vector3::y()),
            ("-y", -(t.rotation * Vector3::y())),
        ];
        let mut best = axes[0];
        for a in axes {
            if a.1.dot(&towards) > best.1.dot(&towards) + 1e-12 {
                best = a;
            }
        }
        let (label, direction) = best;
        let corners = [(0.0, 0.0), (sx, 0.0), (0.0, sy), (sx, sy)];
        let near_edge = corners
            .iter()
            .map(|&(x, y)| (t * Point3::new(x, y, 0.0)).coords.dot(&direction))
            .fold(f64::INFINITY, f64::min);
        Self {
            direction,
            up,
            origin,
            near_edge,
            axis_label: label,
        }
    }

    /// Sweep distance and top height (above the table) of an object's nominal box.
    pub fn key(&self, object: &KnownObject) -> (f64, f64) {
        let mut sweep = f64::INFINITY;
        let mut top = f64::NEG_INFINITY;
        let h = object.shape.half_extents_m;
        for corner in 0..8u8 {
            let s = Vector3::new(
                if corner & 1 == 0 { -1.0 } else { 1.0 },
                if corner & 2 == 0 { -1.0 } else { 1.0 },
                if corner & 4 == 0 { -1.0 } else { 1.0 },
            );
            let p = object.robot_from_object
                * Point3::from(object.shape.center_m + h.component_mul(&s));
            sweep = sweep.min(p.coords.dot(&self.direction) - self.near_edge);
            top = top.max((p.coords - self.origin).dot(&self.up));
        }
        (sweep, top)
    }
}

/// The conveyance order of objects with `(sweep, top)` keys: each index with the nearer
/// objects it was taken before (empty when the line met it first).
pub(crate) fn conveyance_order(keys: &[(f64, f64)], threshold_m: f64) -> Vec<(usize, Vec<usize>)> {
    let mut left: Vec<usize> = (0..keys.len()).collect();
    let mut out = Vec::with_capacity(keys.len());
    let key = |i: usize| {
        keys.get(i)
            .copied()
            .unwrap_or((f64::INFINITY, f64::NEG_INFINITY))
    };
    while !left.is_empty() {
        let nearest = left.iter().map(|&i| key(i).0).fold(f64::INFINITY, f64::min);
        let mut pick: Option<usize> = None;
        for &i in &left {
            let (s, top) = key(i);
            if s > nearest + threshold_m {
                continue;
            }
            pick = match pick {
                None => Some(i),
                Some(p) => {
                    let (ps, ptop) = key(p);
                    let better = top > ptop || (top == ptop && (s < ps || (s == ps && i < p)));
                    Some(if better { i } else { p })
                }
            };
        }
        let Some(p) = pick else { break };
        let (ps, _) = key(p);
        let over: Vec<usize> = left
            .iter()
            .copied()
            .filter(|&i| i != p && key(i).0 < ps)
            .collect();
        left.retain(|&i| i != p);
        out.push((p, over));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_first_when_far_apart() {
        let order = conveyance_order(&[(0.5, 0.1), (0.1, 0.1), (0.3, 0.3)], 0.05);
        let idx: Vec<usize> = order.iter().map(|o| o.0).collect();
        assert_eq!(idx, vec![1, 2, 0]);
    }

    #[test]
    fn higher_top_first_within_threshold() {
        let order = conveyance_order(&[(0.10, 0.1), (0.14, 0.3)], 0.05);
        assert_eq!(order[0], (1, vec![0]));
        assert_eq!(order[1], (0, vec![]));
    }
}
