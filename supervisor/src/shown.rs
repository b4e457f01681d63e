//! What the images of a trial have shown of the table: for places on it and the ways a mark
//! there may face, whether some image showed such a mark near and head-on enough to be seen
//! (and nothing then standing on the table hid it); and the views that would show what no
//! image has, a few of which the task takes before it calls the table empty.
//!
//! The fixed search views look at the table's centre and the edge views at its edges: a
//! mark facing a corner from the middle of a side, behind where an object stood, is shown
//! by neither (`scenes_10029_and_10051_…` in `tests/tests/scenes.rs`).

use nalgebra::{Point3, Vector3};

use perception::Camera;
use perception::geometry::look_at;

use parry3d::query::{Ray, RayCast};

use super::clearance::KnownBox;
use super::views::fingers_up;
use crate::planning::Table;
use crate::planning::frames::{Transform, parry_cuboid, to_parry_vector};

/// One image taken: where the camera was, its zoom, and how many objects had been picked
/// before it (those picked after stood on the table then, and may have hidden a mark).
#[derive(Debug, Clone, Copy)]
pub struct Sight {
    pub robot_from_camera: Transform,
    pub zoom: f64,
    pub picks_before: usize,
}

/// A mark that may be on the table: its centre and the way it faces (robot frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Facing {
    pub point: Vector3<f64>,
    pub normal: Vector3<f64>,
}

/// Spacing of the places on the table a mark may be at (m): about a mark's size (30–55 mm),
/// so that a mark anywhere is near one; finer multiplies the work of every choice of views.
const GRID_M: f64 = 0.05;
/// How far in from the table's edges the places start (m): a mark's centre is on an
/// object, and an object stands wholly on the table.
const INSET_M: f64 = 0.03;
/// Height over the table of the marks considered (m): mid-height of the marks on the sides
/// of the objects the cell handles.
const MARK_HEIGHT_M: f64 = 0.06;
/// Ways a side mark may face: this many azimuths, evenly spaced.
const AZIMUTHS: usize = 12;

/// When an image shows a mark well enough for it to be seen, and then looked at closely.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seeing {
    /// Within this angle of head-on (degrees): a mark on a curved surface, a bottle's side,
    /// reads only within about 45°, elevation and azimuth together, but its band is found
    /// much farther round, and then it is looked at closely and from around.
    pub cone_deg: f64,
    /// From the camera, at zoom 1, no nearer than the first (the closest the camera
    /// focuses) and no farther than the second (farther in proportion to the zoom) (m).
    pub range_m: (f64, f64),
    /// Wholly in the image: its centre this far in from the image's edges (px at zoom 1).
    pub border_px: f64,
}

/// The marks that may be on `table`: on a grid over its top, each facing every
/// `AZIMUTHS`-th azimuth sideways and one facing up.
pub fn facings(table: &Table) -> Vec<Facing> {
    let [depth, width] = table.size_m;
    let steps = |len: f64| ((len - 2.0 * INSET_M) / GRID_M).floor().max(0.0) as usize;
    let mut out = Vec::new();
    for i in 0..=steps(depth) {
        for j in 0..=steps(width) {
            let local = Point3::new(
                INSET_M + i as f64 * GRID_M,
                INSET_M + j as f64 * GRID_M,
                MARK_HEIGHT_M,
            );
            let point = (table.robot_from_table * local).coords;
            out.push(Facing {
                point,
                normal: Vector3::z(),
            });
            for k in 0..AZIMUTHS {
                let a = std::f64::consts::TAU * k as f64 / AZIMUTHS as f64;
                out.push(Facing {
                    point,
                    normal: Vector3::new(a.cos(), a.sin(), 0.0),
                });
            }
        }
    }
    out
}

/// Would an image from `robot_from_camera` at `zoom` show a mark at `f` (nothing standing in
/// between) well enough to be seen ([`Seeing`]), and then looked at closely?
pub fn shows(
    camera: &Camera,
    seeing: &Seeing,
    robot_from_camera: &Transform,
    zoom: f64,
    f: &Facing,
) -> bool {
    shows_within(camera, seeing, robot_from_camera, zoom, f, 0.0)
}

/// [`shows`] by `margin` (0 to 1) of its limits: the angle from head-on, the border: a view
/// chosen for the marks on a grid shows the marks between its points too.
fn shows_within(
    camera: &Camera,
    seeing: &Seeing,
    robot_from_camera: &Transform,
    zoom: f64,
    f: &Facing,
    margin: f64,
) -> bool {
    let eye = robot_from_camera.translation.vector;
    let to_eye = eye - f.point;
    let d = to_eye.norm();
    if d < seeing.range_m.0 || d > seeing.range_m.1 * zoom.max(1.0) {
        return false;
    }
    if to_eye.dot(&f.normal) < d * (seeing.cone_deg * (1.0 - margin)).to_radians().cos() {
        return false;
    }
    let in_camera = robot_from_camera.inverse_transform_point(&Point3::from(f.point));
    let Some(px) = camera.project(&in_camera.coords) else {
        return false;
    };
    let zoomed = nalgebra::Point2::new(
        camera.cx_px + zoom * (px.x - camera.cx_px),
        camera.cy_px + zoom * (px.y - camera.cy_px),
    );
    camera.in_image(&zoomed, seeing.border_px * zoom * (1.0 + 3.0 * margin))
}

/// Does the segment from `a` to `b` pass through `known` (or start in it)? A ray cast on
/// the box in its own frame, the segment's length as the longest time of impact.
fn crosses(a: &Vector3<f64>, b: &Vector3<f64>, known: &KnownBox) -> bool {
    let inv = known.robot_from_object.inverse();
    let p = inv * Point3::from(*a) - Point3::from(known.shape.center_m);
    let q = inv * Point3::from(*b) - Point3::from(known.shape.center_m);
    let ray = Ray::new(to_parry_vector(&p), to_parry_vector(&(q - p)));
    parry_cuboid(&known.shape.half_extents_m).intersects_local_ray(&ray, 1.0)
}

/// Is `p` in `known`'s box grown by `grow_m`?
pub fn within(known: &KnownBox, p: &Vector3<f64>, grow_m: f64) -> bool {
    let local = known
        .robot_from_object
        .inverse_transform_point(&Point3::from(*p));
    (0..3).all(|k| {
        (local[k] - known.shape.center_m[k]).abs() <= known.shape.half_extents_m[k] + grow_m
    })
}

/// The marks of `all` no sight shows: a sight counts for a mark when it showed it and
/// nothing stood in between then — the objects `picked` after it (in the order they were
/// picked) and those still `standing`.
pub fn unshown(
    camera: &Camera,
    seeing: &Seeing,
    all: &[Facing],
    sights: &[Sight],
    picked: &[KnownBox],
    standing: &[KnownBox],
) -> Vec<Facing> {
    all.iter()
        .filter(|f| {
            !sights.iter().any(|s| {
                let eye = s.robot_from_camera.translation.vector;
                shows(camera, seeing, &s.robot_from_camera, s.zoom, f)
                    && !(picked.iter().skip(s.picks_before))
                        .chain(standing)
                        .any(|b| crosses(&f.point, &eye, b))
            })
        })
        .copied()
        .collect()
}

/// Spacing of the points the candidate views look at (m): a grid coarser than the marks'
/// ([`GRID_M`]), each view showing many of them; finer only multiplies the candidates.
const VIEW_GRID_M: f64 = 0.10;

/// Camera poses to choose views from: looking from `distance_m` at points on a coarse grid
/// over `table`, at mark height, from every azimuth and each of `elevations_deg` (down), as
/// looked at or turned [`fingers_up`] — the first of the two that `free` accepts (the hand
/// where it may go).
pub fn candidate_views(
    table: &Table,
    distance_m: f64,
    elevations_deg: &[f64],
    free: &dyn Fn(&Transform) -> bool,
) -> Vec<Transform> {
    let [depth, width] = table.size_m;
    let steps = |len: f64| ((len - 2.0 * INSET_M) / VIEW_GRID_M).round().max(0.0) as usize;
    let (ni, nj) = (steps(depth), steps(width));
    let mut out = Vec::new();
    for i in 0..=ni {
        for j in 0..=nj {
            let local = Point3::new(
                INSET_M + (depth - 2.0 * INSET_M) * i as f64 / ni.max(1) as f64,
                INSET_M + (width - 2.0 * INSET_M) * j as f64 / nj.max(1) as f64,
                MARK_HEIGHT_M,
            );
            let c = (table.robot_from_table * local).coords;
            for k in 0..AZIMUTHS {
                let a = std::f64::consts::TAU * k as f64 / AZIMUTHS as f64;
                for e in elevations_deg.iter().map(|e| e.to_radians()) {
                    let dir = Vector3::new(a.cos() * e.cos(), a.sin() * e.cos(), e.sin());
                    let plain = look_at(&(c + dir * distance_m), &c);
                    if let Some(v) = [plain, fingers_up(&plain)].into_iter().find(|v| free(v)) {
                        out.push(v);
                        break;
                    }
                }
            }
        }
    }
    out
}

/// A chosen view shows the marks it is chosen for by this margin ([`shows_within`]).
const CHOICE_MARGIN: f64 = 0.25;

/// [`shows`] by a margin of its limits (at zoom 1), none of `in_the_way` between: a view
/// chosen for the marks on a grid shows the marks between its points too.
pub fn shows_for_choice(
    camera: &Camera,
    seeing: &Seeing,
    robot_from_camera: &Transform,
    f: &Facing,
    in_the_way: &[KnownBox],
) -> bool {
    let eye = robot_from_camera.translation.vector;
    shows_within(camera, seeing, robot_from_camera, 1.0, f, CHOICE_MARGIN)
        && !in_the_way.iter().any(|b| crosses(&f.point, &eye, b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::BoxShape;
    use nalgebra::UnitQuaternion;

    /// `robot_from_camera` turned by `deg` about the vertical through its eye.
    fn turned(robot_from_camera: &Transform, deg: f64) -> Transform {
        let mut t = *robot_from_camera;
        t.rotation =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians()) * t.rotation;
        t
    }

    /// The paper cell's (cells/paper.toml).
    const SEEING: Seeing = Seeing {
        cone_deg: 65.0,
        range_m: (0.15, 0.45),
        border_px: 40.0,
    };

    fn camera() -> Camera {
        Camera::pinhole(640, 480, 600.0)
    }

    fn table() -> Table {
        Table {
            robot_from_table: Transform::translation(0.3, -0.3, 0.0),
            size_m: [0.5, 0.6],
            thickness_m: 0.02,
            sigma_m: 0.001,
        }
    }

    fn facing_x() -> Facing {
        Facing {
            point: Vector3::new(0.5, 0.0, 0.06),
            normal: Vector3::x(),
        }
    }

    #[test]
    fn a_mark_shows_only_head_on_enough_in_range_and_in_the_image() {
        let (cam, f) = (camera(), facing_x());
        let head_on = look_at(&Vector3::new(0.8, 0.0, 0.06), &f.point);
        assert!(shows(&cam, &SEEING, &head_on, 1.0, &f));
        // From behind, from 70° off, too far, or looking away: not.
        let behind = look_at(&Vector3::new(0.2, 0.0, 0.06), &f.point);
        assert!(!shows(&cam, &SEEING, &behind, 1.0, &f));
        let oblique = look_at(
            &(f.point
                + Vector3::new(70f64.to_radians().cos(), 70f64.to_radians().sin(), 0.0) * 0.3),
            &f.point,
        );
        assert!(!shows(&cam, &SEEING, &oblique, 1.0, &f));
        let far = look_at(&Vector3::new(1.1, 0.0, 0.06), &f.point);
        assert!(!shows(&cam, &SEEING, &far, 1.0, &f));
        assert!(
            shows(&cam, &SEEING, &far, 2.0, &f),
            "zoomed, the far view reads it"
        );
        assert!(!shows(&cam, &SEEING, &turned(&head_on, 40.0), 1.0, &f));
    }

    #[test]
    fn a_mark_hidden_then_by_an_object_picked_since_is_unshown() {
        let (cam, f) = (camera(), facing_x());
        let sight = Sight {
            robot_from_camera: look_at(&Vector3::new(0.8, 0.0, 0.06), &f.point),
            zoom: 1.0,
            picks_before: 0,
        };
        let between = KnownBox {
            robot_from_object: Transform::translation(0.65, 0.0, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, 0.1),
                half_extents_m: Vector3::new(0.03, 0.03, 0.1),
            },
        };
        let aside = KnownBox {
            robot_from_object: Transform::translation(0.65, 0.2, 0.0),
            ..between
        };
        let all = [f];
        assert!(unshown(&cam, &SEEING, &all, &[sight], &[], &[]).is_empty());
        assert_eq!(
            unshown(&cam, &SEEING, &all, &[sight], &[between], &[]),
            vec![f]
        );
        assert!(unshown(&cam, &SEEING, &all, &[sight], &[aside], &[]).is_empty());
        // Picked before the image was taken: it no longer stood there.
        let later = Sight {
            picks_before: 1,
            ..sight
        };
        assert!(unshown(&cam, &SEEING, &all, &[later], &[between], &[]).is_empty());
        assert_eq!(
            unshown(&cam, &SEEING, &all, &[later], &[], &[between]),
            vec![f]
        );
        assert!(within(&between, &Vector3::new(0.65, 0.0, 0.1), 0.0));
        assert!(!within(&between, &Vector3::new(0.69, 0.0, 0.1), 0.0));
        assert!(within(&between, &Vector3::new(0.69, 0.0, 0.1), 0.02));
    }

    #[test]
    fn the_views_chosen_show_what_no_image_showed() {
        use crate::next_view::{MotionCost, Wanted, next_best_views};
        let (cam, t) = (camera(), table());
        let all = facings(&t);
        let candidates = candidate_views(&t, 0.34, &[35.0, 45.0, 55.0], &|v| v.translation.z > 0.2);
        assert!(!candidates.is_empty());
        let unshown_marks: Vec<Facing> = (all.iter())
            .filter(|f| f.normal.x > 0.9 && (f.point.y).abs() < 0.06)
            .copied()
            .collect();
        let cost = MotionCost {
            speed_m_s: 0.07,
            turn_rad_s: 1.5,
            per_view_s: 0.5,
        };
        let for_choice = |v: &Transform, f: &Facing| shows_for_choice(&cam, &SEEING, v, f, &[]);
        let chosen = next_best_views(
            &unshown_marks,
            &candidates,
            &for_choice,
            None,
            &cost,
            Wanted {
                max: 4,
                min_gain: 1,
            },
        );
        assert!(!chosen.is_empty() && chosen.len() <= 4);
        let first = chosen[0];
        let n = (unshown_marks.iter())
            .filter(|f| shows(&cam, &SEEING, &first, 1.0, f))
            .count();
        assert!(n >= 2, "the first view shows several of them, not {n}");
    }
}
