//! Where the camera looks from: the search views around the table, the edge views from
//! the free space beside it, the views of a place, and the turns of a view that keep the
//! hand above what may be unseen. Geometry only: which views a search takes, and in what
//! order, is the task's ([`super::task`]).

use nalgebra::{Point3, UnitQuaternion, Vector3};

use perception::geometry::look_at;

use crate::planning::Table;
use crate::planning::frames::Transform;

/// The space known free before anything is known of what stands on the table: beside the
/// table over its top (objects stand only on the table), and over the table above the
/// highest anything on it may stand.
#[derive(Debug, Clone, Copy)]
pub struct FreeSpace {
    pub table: Table,
    /// Nothing on the table stands higher than this (robot z, m): measuring views keep the
    /// whole hand above it where they can, since what is not yet known may stand under it.
    pub unknown_top_m: f64,
}

impl FreeSpace {
    /// Are `points` (the hand's corners) in space known free: over the table's top by
    /// `TABLE_MARGIN_M` at least, and over [`Self::unknown_top_m`] where over the table's
    /// footprint (grown by `TABLE_MARGIN_M`)?
    pub fn contains(&self, points: impl IntoIterator<Item = Point3<f64>>) -> bool {
        let table = &self.table;
        points.into_iter().all(|p| {
            let l = table.robot_from_table.inverse_transform_point(&p);
            let over = l.x > -TABLE_MARGIN_M
                && l.x < table.size_m[0] + TABLE_MARGIN_M
                && l.y > -TABLE_MARGIN_M
                && l.y < table.size_m[1] + TABLE_MARGIN_M;
            l.z >= TABLE_MARGIN_M && (!over || p.z >= self.unknown_top_m)
        })
    }

    /// Is `p` where an object standing on the table may be: over its top, up to
    /// [`Self::unknown_top_m`] above it?
    pub fn may_hold(&self, p: &Vector3<f64>) -> bool {
        self.table
            .over_footprint(p)
            .is_some_and(|l| (0.0..=self.unknown_top_m).contains(&l.z))
    }
}

/// Views of a place felt but not known: the camera `distance_m` away, `elevation_deg` down,
/// from four directions (to find a mark of what stands there).
pub(super) fn views_of(
    point: &Vector3<f64>,
    elevation_deg: f64,
    distance_m: f64,
) -> Vec<Transform> {
    let c = Vector3::new(point.x, point.y, point.z.min(0.1));
    [45.0f64, 135.0, 225.0, 315.0]
        .iter()
        .map(|&az| view_towards(&c, az, elevation_deg, distance_m))
        .collect()
}

/// The camera `distance_m` from `centre`, looking at it from azimuth `azimuth_deg`,
/// `elevation_deg` down.
pub(super) fn view_towards(
    centre: &Vector3<f64>,
    azimuth_deg: f64,
    elevation_deg: f64,
    distance_m: f64,
) -> Transform {
    let (s, e) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    let dir = Vector3::new(s.cos() * e.cos(), s.sin() * e.cos(), e.sin());
    look_at(&(centre + dir * distance_m), centre)
}

/// The point the search views look at: the table's centre, 60 mm up.
pub(super) fn table_centre(table: &Table) -> Vector3<f64> {
    (table.robot_from_table * Point3::new(table.size_m[0] / 2.0, table.size_m[1] / 2.0, 0.06))
        .coords
}

/// The search viewpoints: the camera `distance_m` from the table's centre, `elevation_deg`
/// down, from six directions around it, and one from above (`TOP_VIEW_EYE_M`). Not
/// turned [`fingers_up`]: the image's wide side stays across the table (the hand is over
/// the table's edge there).
pub fn search_views(table: &Table, elevation_deg: f64, distance_m: f64) -> Vec<Transform> {
    let c = table_centre(table);
    let mut views: Vec<Transform> = [180.0f64, 135.0, 225.0, 90.0, 270.0, 0.0]
        .iter()
        .map(|&az| view_towards(&c, az, elevation_deg, distance_m))
        .collect();
    views.push(look_at(&(c + Vector3::from(TOP_VIEW_EYE_M)), &c));
    views
}

/// The eye of the search view from above, from the table's centre (m): nearly straight over
/// it, a little towards the robot (straight down, [`look_at`] has no horizontal to keep).
const TOP_VIEW_EYE_M: [f64; 3] = [-0.05, 0.0, 0.45];

/// Margin around the table's footprint inside which the hand counts as over it (m): the
/// hand's boxes are checked at their corners, and an edge of a box between two corners
/// outside the footprint may pass over its edge.
const TABLE_MARGIN_M: f64 = 0.03;

/// `view` (looking at `centre`) turned up about `centre` in steps of 2° (at most 20°) until
/// the hand's lowest point (`lowest` of the camera pose) is over `unknown_top_m`: the
/// search views come before anything is known.
pub(super) fn raise_view(
    view: &Transform,
    centre: &Vector3<f64>,
    lowest: &dyn Fn(&Transform) -> f64,
    unknown_top_m: f64,
) -> Transform {
    let offset = view.translation.vector - centre;
    let Some(axis) = offset.cross(&Vector3::z()).try_normalize(1e-9) else {
        return *view;
    };
    for k in 0..=10 {
        let turn = UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_unchecked(axis),
            f64::from(k) * 2f64.to_radians(),
        );
        let eye = centre + turn * offset;
        if eye.z > centre.z + offset.norm() * 0.97 {
            break;
        }
        let v = look_at(&eye, centre);
        if lowest(&v) >= unknown_top_m {
            return v;
        }
    }
    *view
}

/// The camera at `seen_from`'s eye (raised by up to 100 mm in 20 mm steps while the hand's
/// lowest point, `lowest` of the camera pose, is under `unknown_top_m`) looking at
/// `point`, the image's x axis kept as horizontal as [`look_at`] keeps it (as the search
/// views). `None` when the hand is still too low, or the camera is already looking at it
/// (within 2°).
pub(super) fn turned_view(
    seen_from: &Transform,
    point: &Vector3<f64>,
    lowest: &dyn Fn(&Transform) -> f64,
    unknown_top_m: f64,
) -> Option<Transform> {
    let eye = seen_from.translation.vector;
    let axis = seen_from.rotation * Vector3::z();
    let to = (point - eye).try_normalize(1e-9)?;
    if axis.dot(&to) > 2f64.to_radians().cos() {
        return None;
    }
    (0..=5).find_map(|k| {
        let e = eye + Vector3::new(0.0, 0.0, 0.02 * f64::from(k));
        let v = look_at(&e, point);
        (lowest(&v) >= unknown_top_m).then_some(v)
    })
}

/// A camera pose from [`look_at`] (image x horizontal, y down the view) turned a quarter
/// about the optical axis: image x down the view, so the hand, mounted on the camera's −x
/// side, is above the line of sight rather than beside it and its lower finger under it (a
/// finger under the line of sight meets what the camera looks over).
pub fn fingers_up(robot_from_camera: &Transform) -> Transform {
    robot_from_camera
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2)
}

/// Views of a mark seen but not read, from other sides than the one it was seen from
/// (`seen_from_eye`): the camera `distance_m` from `point`, `elevation_deg` down,
/// turned 45°, 90° and 135° either way about it (nearest turns first), each steeper in 5°
/// steps (at most 25°) until `free` of the camera pose holds, left out when it never does.
/// A mark on a curved surface, seen obliquely, is read only nearly head-on, and its
/// facing is not known until it is read.
pub fn views_around(
    point: &Vector3<f64>,
    seen_from_eye: &Vector3<f64>,
    distance_m: f64,
    elevation_deg: f64,
    free: &dyn Fn(&Transform) -> bool,
) -> Vec<Transform> {
    let back = seen_from_eye - point;
    let a0 = back.y.atan2(back.x);
    [45.0f64, -45.0, 90.0, -90.0, 135.0, -135.0]
        .iter()
        .filter_map(|turn| {
            let a = a0 + turn.to_radians();
            let out = Vector3::new(a.cos(), a.sin(), 0.0);
            first_free_view(point, &out, elevation_deg, distance_m, &[fingers_up], free)
        })
        .collect()
}

/// The camera `distance_m` from `point` looking at it from the horizontal unit direction
/// `out`, `elevation_deg` down or up to 25° steeper in 5° steps: the first of those poses
/// (turned by one of `orients`, in their order, at each elevation) that `free` accepts.
fn first_free_view(
    point: &Vector3<f64>,
    out: &Vector3<f64>,
    elevation_deg: f64,
    distance_m: f64,
    orients: &[fn(&Transform) -> Transform],
    free: &dyn Fn(&Transform) -> bool,
) -> Option<Transform> {
    (0..=5).find_map(|k| {
        let e = (elevation_deg + 5.0 * f64::from(k)).to_radians();
        let dir = out * e.cos() + Vector3::z() * e.sin();
        let v = look_at(&(point + dir * distance_m), point);
        orients.iter().map(|o| o(&v)).find(|v| free(v))
    })
}

/// A camera pose turned half round its optical axis: the hand, beside the camera, on its
/// other side (where a container stands beside the table on one side of the camera, the
/// view rolled over keeps the hand off it; the image upside down reads the same).
pub fn rolled_over(robot_from_camera: &Transform) -> Transform {
    robot_from_camera * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
}

/// How far into the table from its edge the edge views look (m): the strip the search
/// views, raised over the table, see only steeply from above.
const EDGE_STRIP_M: f64 = 0.12;

/// Height over the table's top of the point an edge view looks at (m): mid-height of the
/// marks on the sides of the objects.
const EDGE_VIEW_HEIGHT_M: f64 = 0.06;

/// An object picked within this angle of an edge view's optical axis (degrees: the
/// camera's half field of view across the image, 20°, and the object's own width) may have
/// hidden a mark from it.
const EDGE_REFRESH_CONE_DEG: f64 = 28.0;

/// A side of the table an edge view looks from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Edge {
    /// The robot's side (table-local x = 0).
    Near,
    /// Table-local y = 0.
    Right,
    /// Table-local y = the table's width.
    Left,
}

/// One edge view: the camera pose and the point of the table's strip it looks at.
#[derive(Debug, Clone, Copy)]
pub struct EdgeView {
    pub edge: Edge,
    /// Robot frame (m).
    pub looks_at: Vector3<f64>,
    pub robot_from_camera: Transform,
}

impl EdgeView {
    /// The same point looked at from the same side (however steeply).
    pub fn same_as(&self, other: &EdgeView) -> bool {
        let side = |v: &EdgeView| {
            (v.robot_from_camera.translation.vector - v.looks_at)
                .xy()
                .try_normalize(1e-9)
        };
        (self.looks_at - other.looks_at).norm() < 1e-6
            && matches!((side(self), side(other)), (Some(a), Some(b)) if a.dot(&b) > 0.99)
    }

    /// Could an object that stood at `robot_p` (its origin on the table, robot frame) have
    /// hidden a mark from this view? If it stood in the view's field, in front of the
    /// camera: a low view looks across the table, so anything in its field may stand in
    /// front of a mark farther on.
    pub fn may_be_hidden_by(&self, robot_p: &Vector3<f64>) -> bool {
        let eye = self.robot_from_camera.translation.vector;
        let axis = self.robot_from_camera.rotation * Vector3::z();
        let to = robot_p + Vector3::new(0.0, 0.0, EDGE_VIEW_HEIGHT_M) - eye;
        to.try_normalize(1e-9)
            .is_some_and(|d| d.dot(&axis) > EDGE_REFRESH_CONE_DEG.to_radians().cos())
    }
}

/// Views of the strips along the table's near and side edges from outside them: the
/// camera `distance_m` from points `EDGE_STRIP_M` in from the edge (three along the near
/// edge, two along each side), at `elevation_deg` down or, where
/// the hand would not be in known free space (`free` of the camera pose), up to 25° steeper
/// in 5° steps, rolled over where the hand is free only so; a point with no free view is
/// left out. Each point is looked at square to
/// its edge, and the near edge's outer points and the sides' middle ones also at 45° (from
/// the near corners, and from towards the far corners): a mark on a curved surface facing
/// a corner reads from neither edge. The search views, all aimed at the table's centre
/// from over it, see those strips nearly from above, and a mark there facing out of the
/// table too obliquely to read. The far edge is out of the arm's reach.
pub fn edge_views(
    table: &Table,
    distance_m: f64,
    elevation_deg: f64,
    free: &dyn Fn(&Transform) -> bool,
) -> Vec<EdgeView> {
    let [depth, width] = table.size_m;
    let s = EDGE_STRIP_M;
    // Edge, table-local point, outward direction, and the turn (degrees, anticlockwise
    // about z) of the direction looked from.
    let strips: [(Edge, [f64; 2], [f64; 2], f64); 11] = [
        (Edge::Near, [s, width / 6.0], [-1.0, 0.0], 0.0),
        (Edge::Near, [s, width / 6.0], [-1.0, 0.0], 45.0),
        (Edge::Near, [s, width / 2.0], [-1.0, 0.0], 0.0),
        (Edge::Near, [s, width * 5.0 / 6.0], [-1.0, 0.0], 0.0),
        (Edge::Near, [s, width * 5.0 / 6.0], [-1.0, 0.0], -45.0),
        (Edge::Right, [depth * 0.5, s], [0.0, -1.0], 0.0),
        (Edge::Right, [depth * 0.5, s], [0.0, -1.0], 45.0),
        (Edge::Right, [depth * 0.8, s], [0.0, -1.0], 0.0),
        (Edge::Left, [depth * 0.5, width - s], [0.0, 1.0], 0.0),
        (Edge::Left, [depth * 0.5, width - s], [0.0, 1.0], -45.0),
        (Edge::Left, [depth * 0.8, width - s], [0.0, 1.0], 0.0),
    ];
    strips
        .iter()
        .filter_map(|&(edge, [x, y], [ox, oy], turn_deg)| {
            let c = (table.robot_from_table * Point3::new(x, y, EDGE_VIEW_HEIGHT_M)).coords;
            let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn_deg.to_radians());
            let out =
                (table.robot_from_table.rotation * (turn * Vector3::new(ox, oy, 0.0))).normalize();
            first_free_view(
                &c,
                &out,
                elevation_deg,
                distance_m,
                &[|v| *v, rolled_over],
                free,
            )
            .map(|v| EdgeView {
                edge,
                looks_at: c,
                robot_from_camera: v,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    // The paper cell's tuning (cells/paper.toml).
    const UNKNOWN_TOP_M: f64 = 0.215;
    const EDGE_VIEW_DISTANCE_M: f64 = 0.35;
    const EDGE_VIEW_ELEVATION_DEG: f64 = 15.0;
    const AROUND_ELEVATION_DEG: f64 = 30.0;

    fn edge_views(table: &Table, free: &dyn Fn(&Transform) -> bool) -> Vec<EdgeView> {
        super::edge_views(table, EDGE_VIEW_DISTANCE_M, EDGE_VIEW_ELEVATION_DEG, free)
    }

    fn in_free_space(table: &Table, points: impl IntoIterator<Item = Point3<f64>>) -> bool {
        FreeSpace {
            table: *table,
            unknown_top_m: UNKNOWN_TOP_M,
        }
        .contains(points)
    }

    /// A 600 x 400 mm table, its near edge 300 mm in front of the robot, centred on y = 0.
    fn test_table() -> Table {
        Table {
            robot_from_table: Transform::translation(0.3, -0.2, 0.0),
            size_m: [0.6, 0.4],
            thickness_m: 0.02,
            sigma_m: 0.001,
        }
    }

    #[test]
    fn a_low_search_view_is_turned_up_until_the_hand_is_high_enough() {
        let centre = Vector3::new(0.6, 0.0, 0.06);
        let view = look_at(&(centre + Vector3::new(-0.34, 0.0, 0.24)), &centre);
        // "Lowest point": the camera's own height less 150 mm.
        let lowest = |v: &Transform| v.translation.z - 0.15;
        assert!(lowest(&view) < UNKNOWN_TOP_M);
        let raised = raise_view(&view, &centre, &lowest, UNKNOWN_TOP_M);
        assert!(lowest(&raised) >= UNKNOWN_TOP_M, "{raised:?}");
        // Same distance from the centre, still looking at it.
        let d0 = (view.translation.vector - centre).norm();
        let d1 = (raised.translation.vector - centre).norm();
        assert!((d0 - d1).abs() < 1e-9);
        let axis = raised.rotation * Vector3::z();
        let to_centre = (centre - raised.translation.vector).normalize();
        assert!(axis.dot(&to_centre) > 0.9999);
        // High enough already: unchanged.
        let high = |v: &Transform| v.translation.z;
        assert_eq!(raise_view(&view, &centre, &high, UNKNOWN_TOP_M), view);
    }

    #[test]
    fn a_view_turned_to_a_mark_keeps_its_eye_and_centres_the_mark() {
        let centre = Vector3::new(0.6, 0.0, 0.06);
        let eye = Vector3::new(0.3, 0.0, 0.30);
        let view = look_at(&eye, &centre);
        // A mark near the image's edge, on its line of sight from `eye`.
        let mark = Vector3::new(0.55, 0.15, 0.05);
        // "Lowest point": the camera's own height less 100 mm (the eye must be ≥ 315 mm).
        let lowest = |v: &Transform| v.translation.z - 0.10;
        let turned = turned_view(&view, &mark, &lowest, UNKNOWN_TOP_M).expect("a view");
        let e = turned.translation.vector;
        assert!((e.xy() - eye.xy()).norm() < 1e-12);
        assert!((e.z - 0.32).abs() < 1e-9, "{e:?}");
        assert!(lowest(&turned) >= UNKNOWN_TOP_M);
        let axis = turned.rotation * Vector3::z();
        assert!(axis.dot(&(mark - e).normalize()) > 0.99999);
        // Its image x axis stays horizontal, as the search views'.
        assert!((turned.rotation * Vector3::x()).z.abs() < 1e-9);
        // Already looking at it: nothing to turn.
        assert!(turned_view(&view, &centre, &lowest, UNKNOWN_TOP_M).is_none());
        // The hand cannot get high enough: none.
        assert!(
            turned_view(
                &view,
                &mark,
                &|v: &Transform| v.translation.z - 0.3,
                UNKNOWN_TOP_M
            )
            .is_none()
        );
    }

    #[test]
    fn views_of_a_place_look_at_it_from_four_sides() {
        let p = Vector3::new(0.6, 0.1, 0.15);
        let views = views_of(&p, 35.0, 0.42);
        assert_eq!(views.len(), 4);
        let c = Vector3::new(0.6, 0.1, 0.1);
        let mut sum = Vector3::zeros();
        for v in &views {
            let to = (c - v.translation.vector).normalize();
            assert!((v.rotation * Vector3::z()).dot(&to) > 0.99999);
            assert!(((v.translation.vector - c).norm() - 0.42).abs() < 1e-9);
            sum += v.translation.vector - c;
        }
        // Around it: the horizontal offsets cancel.
        assert!(sum.xy().norm() < 1e-9);
    }

    #[test]
    fn edge_views_look_at_the_strips_along_the_near_and_side_edges_from_outside() {
        let table = test_table();
        let views = edge_views(&table, &|_| true);
        let count = |e: Edge| views.iter().filter(|v| v.edge == e).count();
        assert_eq!(
            (count(Edge::Near), count(Edge::Right), count(Edge::Left)),
            (5, 3, 3)
        );
        let mut diagonal = 0;
        for v in &views {
            let eye = v.robot_from_camera.translation.vector;
            let c = v.looks_at;
            // The point: in the strip along its edge, at the marks' height.
            let (strip, out) = match v.edge {
                Edge::Near => (c.x - 0.3, -Vector3::x()),
                Edge::Right => (c.y + 0.2, -Vector3::y()),
                Edge::Left => (0.2 - c.y, Vector3::y()),
            };
            assert!((strip - EDGE_STRIP_M).abs() < 1e-9, "{v:?}");
            assert!((c.z - EDGE_VIEW_HEIGHT_M).abs() < 1e-9);
            // The eye: outside that edge, looking at the point from the set distance and
            // elevation, square to the edge or 45° off it.
            let side = (eye - c).xy().normalize();
            let off = side.dot(&out.xy()).clamp(-1.0, 1.0).acos().to_degrees();
            assert!(off < 1e-6 || (off - 45.0).abs() < 1e-6, "{off}");
            if off > 1.0 {
                diagonal += 1;
            }
            let axis = v.robot_from_camera.rotation * Vector3::z();
            assert!(((c - eye).normalize() - axis).norm() < 1e-9);
            assert!(((c - eye).norm() - EDGE_VIEW_DISTANCE_M).abs() < 1e-9);
            assert!((axis.z.asin().to_degrees() + EDGE_VIEW_ELEVATION_DEG).abs() < 1e-6);
            // The far side (+x) is never looked from.
            assert!(side.x < 0.72, "{side:?}");
        }
        assert_eq!(diagonal, 4);
        // Steeper where the lower one is not free; left out where none is.
        let steep = edge_views(&table, &|v| v.translation.z > 0.20);
        assert_eq!(steep.len(), 11);
        for v in &steep {
            assert!(v.robot_from_camera.translation.z > 0.20);
            let axis = v.robot_from_camera.rotation * Vector3::z();
            let down = -axis.z.asin().to_degrees();
            assert!(
                down > EDGE_VIEW_ELEVATION_DEG + 1e-6
                    && down <= EDGE_VIEW_ELEVATION_DEG + 25.0 + 1e-6,
                "{down}"
            );
        }
        assert!(edge_views(&table, &|_| false).is_empty());
    }

    #[test]
    fn an_edge_view_whose_hand_side_is_blocked_is_rolled_over_not_raised() {
        let table = test_table();
        let square = edge_views(&table, &|_| true);
        // Free only with the camera's x axis (horizontal in these views; the hand is on its
        // −x side) pointing one way of each pair of opposite directions.
        let one_way = |x: Vector3<f64>| x.x + 0.5 * x.y < -1e-6;
        let rolled = edge_views(&table, &|v| one_way(v.rotation * Vector3::x()));
        assert_eq!(rolled.len(), square.len());
        for (r, s) in rolled.iter().zip(&square) {
            let (ax, bx) = (
                r.robot_from_camera.rotation * Vector3::x(),
                s.robot_from_camera.rotation * Vector3::x(),
            );
            // Same eye and line of sight, and the same elevation: only the roll differs.
            let eyes =
                r.robot_from_camera.translation.vector - s.robot_from_camera.translation.vector;
            assert!(eyes.norm() < 1e-9);
            let (az, bz) = (
                r.robot_from_camera.rotation * Vector3::z(),
                s.robot_from_camera.rotation * Vector3::z(),
            );
            assert!((az - bz).norm() < 1e-9);
            assert!(one_way(ax));
            assert!((ax + bx).norm() < 1e-9 || (ax - bx).norm() < 1e-9);
        }
        // Some views are rolled (those whose hand side pointed the other way).
        assert!(rolled.iter().zip(&square).any(|(r, s)| {
            let d = (r.robot_from_camera.rotation * Vector3::x())
                .dot(&(s.robot_from_camera.rotation * Vector3::x()));
            d < -0.99
        }));
    }

    #[test]
    fn views_around_an_unread_mark_look_at_it_from_the_other_sides_nearest_first() {
        let point = Vector3::new(0.5, 0.0, 0.08);
        let eye = Vector3::new(0.2, 0.0, 0.3);
        let views = views_around(&point, &eye, 0.3, AROUND_ELEVATION_DEG, &|_| true);
        assert_eq!(views.len(), 6);
        let azimuth = |v: &Transform| {
            let b = v.translation.vector - point;
            b.y.atan2(b.x).to_degrees()
        };
        // Seen from azimuth 180°: first 135° and -135°, then ±90°, then ±45°.
        let got: Vec<f64> = views.iter().map(azimuth).collect();
        for (g, want) in got.iter().zip([-135.0, 135.0, -90.0, 90.0, -45.0, 45.0]) {
            assert!((g - want).abs() < 1e-6, "{got:?}");
        }
        for v in &views {
            let axis = v.rotation * Vector3::z();
            let to = point - v.translation.vector;
            assert!((to.norm() - 0.3).abs() < 1e-9);
            assert!((to.normalize() - axis).norm() < 1e-9);
            assert!((axis.z.asin().to_degrees() + AROUND_ELEVATION_DEG).abs() < 1e-6);
        }
        // Steeper where the hand is not free; left out where it never is.
        let high = views_around(&point, &eye, 0.3, AROUND_ELEVATION_DEG, &|v| {
            v.translation.z > 0.28
        });
        assert_eq!(high.len(), 6);
        assert!(high.iter().all(|v| v.translation.z > 0.28));
        assert!(views_around(&point, &eye, 0.3, AROUND_ELEVATION_DEG, &|_| false).is_empty());
    }

    #[test]
    fn an_edge_view_is_due_again_only_after_a_pick_in_its_field() {
        let table = test_table();
        let views = edge_views(&table, &|_| true);
        let near_middle = views
            .iter()
            .find(|v| v.edge == Edge::Near && v.looks_at.y.abs() < 1e-9)
            .unwrap();
        // On its axis, before the point or far beyond it: yes; off to the side: no; behind
        // the camera: no.
        assert!(near_middle.may_be_hidden_by(&Vector3::new(0.40, 0.02, 0.0)));
        assert!(near_middle.may_be_hidden_by(&Vector3::new(0.85, -0.05, 0.0)));
        assert!(!near_middle.may_be_hidden_by(&Vector3::new(0.42, 0.19, 0.0)));
        assert!(!near_middle.may_be_hidden_by(&Vector3::new(-0.2, 0.0, 0.0)));
        // A view from the left edge: objects across the table along its axis, not beside.
        let left = views
            .iter()
            .find(|v| {
                v.edge == Edge::Left
                    && (v.robot_from_camera.translation.x - v.looks_at.x).abs() < 1e-6
            })
            .unwrap();
        let c = left.looks_at;
        assert!(left.may_be_hidden_by(&Vector3::new(c.x, -0.15, 0.0)));
        assert!(!left.may_be_hidden_by(&Vector3::new(c.x + 0.25, c.y, 0.0)));
    }

    #[test]
    fn free_space_is_off_the_table_or_over_the_unknown_top() {
        let table = test_table();
        let p = |x, y, z| Point3::new(x, y, z);
        // In front of the near edge, low: free.
        assert!(in_free_space(
            &table,
            [p(0.2, 0.0, 0.1), p(0.25, 0.1, 0.05)]
        ));
        // Low over the table (or its margin): not free.
        assert!(!in_free_space(
            &table,
            [p(0.2, 0.0, 0.1), p(0.35, 0.0, 0.1)]
        ));
        assert!(!in_free_space(&table, [p(0.28, 0.0, 0.1)]));
        // High over the table: free.
        assert!(in_free_space(&table, [p(0.5, 0.0, UNKNOWN_TOP_M + 0.01)]));
        // Under the table's top, even off it: not free.
        assert!(!in_free_space(&table, [p(0.1, 0.0, 0.01)]));
    }

    #[test]
    fn search_views_look_at_the_table() {
        let table = test_table();
        for v in search_views(&table, 35.0, 0.42) {
            let axis = v.rotation * Vector3::z();
            assert!(axis.z < -0.5, "looks down");
            assert!(v.translation.z > 0.3);
        }
    }
}
