//! Checks of the cell's layout as a whole: containers clear of the table and of each
//! other (in plan view: they stand beside the table), the home pose inside the
//! controller's workspace.

use controller::config::ControllerConfig;
use nalgebra::{Point2, Vector2};

use super::Container;
use crate::planning::Table;
use crate::planning::frames::Transform;

/// A rectangle in plan view (robot x, y): its four corners in order.
type Footprint = [Point2<f64>; 4];

fn footprint(robot_from_local: &Transform, min: [f64; 2], max: [f64; 2]) -> Footprint {
    [
        [min[0], min[1]],
        [max[0], min[1]],
        [max[0], max[1]],
        [min[0], max[1]],
    ]
    .map(|[x, y]| {
        let p = robot_from_local * nalgebra::Point3::new(x, y, 0.0);
        Point2::new(p.x, p.y)
    })
}

/// How far two convex footprints overlap along the axis that separates them best (m); 0
/// or less: apart (the separating-axis theorem on their edge normals).
fn overlap_m(a: &Footprint, b: &Footprint) -> f64 {
    let mut least = f64::INFINITY;
    for poly in [a, b] {
        for i in 0..4 {
            let e = poly[(i + 1) % 4] - poly[i];
            let n = Vector2::new(-e.y, e.x).normalize();
            let span = |p: &Footprint| {
                p.iter()
                    .map(|q| q.coords.dot(&n))
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                        (lo.min(v), hi.max(v))
                    })
            };
            let (a0, a1) = span(a);
            let (b0, b1) = span(b);
            least = least.min(a1.min(b1) - a0.max(b0));
        }
    }
    least
}

fn container_footprint(c: &Container) -> Footprint {
    let h = [
        c.inner_size_m[0] / 2.0 + c.wall_m,
        c.inner_size_m[1] / 2.0 + c.wall_m,
    ];
    footprint(&c.robot_from_container, [-h[0], -h[1]], h)
}

/// The first container whose outside overlaps the table's top or an earlier container,
/// with why.
pub(super) fn container_overlap(
    table: &Table,
    containers: &[Container],
) -> Option<(usize, String)> {
    let top = footprint(&table.robot_from_table, [0.0, 0.0], table.size_m);
    for (k, c) in containers.iter().enumerate() {
        let f = container_footprint(c);
        let d = overlap_m(&top, &f);
        if d > 0.0 {
            return Some((
                k,
                format!(
                    "{} overlaps the table's top by {:.0} mm in plan view (containers stand beside the table)",
                    c.name,
                    d * 1e3
                ),
            ));
        }
        for other in &containers[..k] {
            let d = overlap_m(&container_footprint(other), &f);
            if d > 0.0 {
                return Some((
                    k,
                    format!("{} overlaps {} by {:.0} mm", c.name, other.name, d * 1e3),
                ));
            }
        }
    }
    None
}

/// Why the home pose is outside the controller's workspace, if it is.
pub(super) fn home_outside_workspace(
    home: &Transform,
    controller: &ControllerConfig,
) -> Option<String> {
    let p = home.translation.vector * 1e3;
    let (lo, hi) = (
        controller.limits.workspace_min_mm,
        controller.limits.workspace_max_mm,
    );
    (0..3).find(|&i| p[i] < lo[i] || p[i] > hi[i]).map(|i| {
        format!(
            "{:.0} mm along {} is outside the controller's workspace {:.0}..{:.0} mm (devices.controller.limits)",
            p[i],
            ["x", "y", "z"][i],
            lo[i],
            hi[i]
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::frames::transform_from_translation_rpy;

    fn bin(x: f64, y: f64, yaw_deg: f64) -> Container {
        Container {
            name: format!("bin at {x} {y}"),
            robot_from_container: transform_from_translation_rpy(
                [x, y, 0.0],
                [0.0, 0.0, yaw_deg.to_radians()],
            ),
            inner_size_m: [0.24, 0.24],
            height_m: 0.1,
            wall_m: 0.005,
        }
    }

    fn table() -> Table {
        Table {
            robot_from_table: transform_from_translation_rpy([0.3, -0.225, 0.0], [0.0; 3]),
            size_m: [0.6, 0.45],
            thickness_m: 0.025,
            sigma_m: 0.0005,
        }
    }

    #[test]
    fn the_papers_bins_stand_clear_beside_the_table() {
        assert_eq!(
            container_overlap(&table(), &[bin(0.42, 0.38, 0.0), bin(0.42, -0.38, 0.0)]),
            None
        );
    }

    #[test]
    fn a_bin_reaching_over_the_table_edge_is_refused_with_the_overlap() {
        // The table's +y edge is at 0.225; the bin's outside starts 0.125 from its centre.
        let (k, why) = container_overlap(&table(), &[bin(0.42, 0.38, 0.0), bin(0.42, -0.33, 0.0)])
            .expect("overlap");
        assert_eq!(k, 1);
        assert!(why.contains("overlaps the table's top by 20 mm"), "{why}");
    }

    #[test]
    fn a_turned_bin_is_checked_by_its_corners() {
        // Turned 45°, its corner reaches 0.177 from its centre: 0.39 - 0.177 < 0.225.
        assert!(container_overlap(&table(), &[bin(0.42, 0.39, 45.0)]).is_some());
        assert!(container_overlap(&table(), &[bin(0.42, 0.39, 0.0)]).is_none());
    }

    #[test]
    fn two_bins_on_one_place_are_refused() {
        let (k, why) = container_overlap(&table(), &[bin(0.42, 0.38, 0.0), bin(0.5, 0.38, 0.0)])
            .expect("overlap");
        assert_eq!(k, 1);
        assert!(why.contains("overlaps bin at 0.42"), "{why}");
    }
}
