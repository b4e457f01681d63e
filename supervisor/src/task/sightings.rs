//! What the sightings of a frame report say: marks to centre on (read, or along the line of
//! sight of one not read), unread spots, where two lines of sight of an unread mark meet, and
//! what is a table mark or was conveyed already.

use nalgebra::{Point3, Vector3};
use shm_schema::FrameReport;

use super::vec3;
use crate::clearance;
use crate::planning::frames::{Transform, transform_from_shm_pose};

/// An unread mark this close in the image to where a table mark projects is that table
/// mark (px) — or closer than the mark's own projected half-diagonal, when that is more:
/// a table mark cut off by the image's edge is detected at the middle of what is in the
/// image, away from its centre.
const TABLE_MARK_RADIUS_PX: f64 = 25.0;

/// Half the diagonal of a table mark (60 mm a side; the table's description) (m).
const TABLE_MARK_HALF_DIAGONAL_M: f64 = 0.0425;

/// Does pixel `px` of a frame taken at `robot_from_camera` lie on a table mark?
fn near_table_mark(
    robot_from_camera: &Transform,
    camera: &perception::Camera,
    zoom: f64,
    px: &[f64; 2],
    table_marks: &[Vector3<f64>],
) -> bool {
    let camera_from_robot = robot_from_camera.inverse();
    table_marks.iter().any(|m| {
        let p = camera_from_robot * Point3::from(*m);
        camera.project(&p.coords).is_some_and(|q| {
            let u = camera.cx_px + (q.x - camera.cx_px) * zoom;
            let v = camera.cy_px + (q.y - camera.cy_px) * zoom;
            let half_px = camera.fx_px * zoom * TABLE_MARK_HALF_DIAGONAL_M / p.z.max(1e-3);
            (u - px[0]).hypot(v - px[1]) < TABLE_MARK_RADIUS_PX.max(half_px)
        })
    })
}

/// The lowest a mark of an object sits above the table (m).
const LOWEST_MARK_Z_M: f64 = 0.03;

/// The name the table's marks carry.
pub(super) const TABLE_NAME: &str = "table";

/// A mark seen but not read: somewhere along its line of sight.
#[derive(Debug, Clone, Copy)]
pub(super) struct Spot {
    /// Where it is taken to be (at the depth its size suggests).
    pub(super) point: Vector3<f64>,
    /// The camera that saw it, and the unit direction from there.
    pub(super) eye: Vector3<f64>,
    pub(super) dir: Vector3<f64>,
    /// Distance from the camera to `point` (m).
    pub(super) depth_m: f64,
    /// Kept from an earlier search of the table ([`kept_spots`]).
    pub(super) earlier: bool,
}

/// An unread sighting whose line of sight passes this close to the centre of a mark read
/// before is taken for that mark (m; marks are 30–55 mm across).
pub(super) const KNOWN_MARK_RAY_M: f64 = 0.015;

/// The share of a spot's depth its mark may really be at (its size gives the depth only
/// roughly: marks differ in size).
const SPOT_DEPTH_RANGE: (f64, f64) = (0.5, 1.6);

/// Grown by this, a known box explains a spot whose line of sight meets it (m).
const SPOT_EXPLAIN_MARGIN_M: f64 = 0.015;

impl Spot {
    /// Does its line of sight pass within [`KNOWN_MARK_RAY_M`] of `p`, ahead of the camera?
    pub(super) fn passes_near(&self, p: &Vector3<f64>) -> bool {
        let v = p - self.eye;
        let along = v.dot(&self.dir);
        along > 0.0 && (v - self.dir * along).norm() < KNOWN_MARK_RAY_M
    }

    /// Does its line of sight meet `known` (grown by [`SPOT_EXPLAIN_MARGIN_M`]) within the
    /// depths the mark can be at?
    pub(super) fn explained_by(&self, known: &clearance::KnownBox) -> bool {
        let inv = known.robot_from_object.inverse();
        let o = (inv * Point3::from(self.eye)).coords - known.shape.center_m;
        let d = inv.rotation * self.dir;
        let h = known.shape.half_extents_m + Vector3::repeat(SPOT_EXPLAIN_MARGIN_M);
        let (mut t0, mut t1) = (
            self.depth_m * SPOT_DEPTH_RANGE.0,
            self.depth_m * SPOT_DEPTH_RANGE.1,
        );
        for k in 0..3 {
            if d[k].abs() < 1e-12 {
                if o[k].abs() > h[k] {
                    return false;
                }
                continue;
            }
            let (a, b) = ((-h[k] - o[k]) / d[k], (h[k] - o[k]) / d[k]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        t0 <= t1
    }
}

/// Spots this close are one (m): the same mark seen again.
const SPOT_MERGE_M: f64 = 0.005;

/// The most spots kept from one search to the next (the newest).
const MAX_KEPT_SPOTS: usize = 256;

/// The unread spots that still say an object stands there at a new search of the table:
/// those at a place looked at and still `unread`, but not those whose line of sight meets
/// an object conveyed since (`conveyed`: its box where it stood); one of each place, the
/// newest [`MAX_KEPT_SPOTS`].
pub(super) fn kept_spots(
    spots: Vec<Spot>,
    unread: &[Vector3<f64>],
    conveyed: &[clearance::KnownBox],
) -> Vec<Spot> {
    let mut kept: Vec<Spot> = Vec::new();
    for s in spots.into_iter().rev() {
        if kept.len() < MAX_KEPT_SPOTS
            && unread.iter().any(|p| (p - s.point).norm() < 1e-9)
            && !conveyed.iter().any(|b| s.explained_by(b))
            && !kept
                .iter()
                .any(|k| (k.point - s.point).norm() < SPOT_MERGE_M)
        {
            kept.push(Spot { earlier: true, ..s });
        }
    }
    kept.reverse();
    kept
}

/// A later view whose line of sight to a spot is this close to the spot's own sees the same
/// face of what is there (rad).
const SAME_FACE_RAD: f64 = 0.5;

/// A sighting this close to where a spot projects is that spot seen again (px).
const SEEN_AGAIN_PX: f64 = 60.0;

/// Is the spot `s`, kept from an earlier search, refuted by the frame `r`: its place well in
/// the image, seen along nearly its own line of sight from no farther than it was, and
/// nothing sighted (read or not) where it projects? A mark facing the camera that saw it then
/// faces this one: not seen now, it was not there (a reflection, or one since moved away).
pub(super) fn refuted_by(s: &Spot, r: &FrameReport, camera: &perception::Camera) -> bool {
    let Some(cam) = transform_from_shm_pose(&r.robot_from_camera) else {
        return false;
    };
    let eye = cam.translation.vector;
    let to_spot = s.point - eye;
    let Some(dir) = to_spot.try_normalize(1e-9) else {
        return false;
    };
    if !s.earlier || dir.dot(&s.dir) < SAME_FACE_RAD.cos() || to_spot.norm() > s.depth_m * 1.2 {
        return false;
    }
    let p = cam.inverse() * Point3::from(s.point);
    let Some(q) = camera.project(&p.coords) else {
        return false;
    };
    let (u, v) = (
        camera.cx_px + (q.x - camera.cx_px) * r.zoom,
        camera.cy_px + (q.y - camera.cy_px) * r.zoom,
    );
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    let margin = 0.1 * w.min(h);
    if !(margin..w - margin).contains(&u) || !(margin..h - margin).contains(&v) {
        return false;
    }
    !r.sightings
        .iter()
        .take(r.sightings_len as usize)
        .any(|g| (g.centre_px[0] - u).hypot(g.centre_px[1] - v) < SEEN_AGAIN_PX)
}

/// A mark to centre on.
#[derive(Debug, Clone)]
pub(super) struct Target {
    pub(super) point: Vector3<f64>,
    /// Unit vector from the mark to the camera that saw it.
    pub(super) towards_camera: Vector3<f64>,
    /// That camera, `T_robot_camera`.
    pub(super) seen_from: Transform,
    /// The object its payload names, when it was read.
    pub(super) object: Option<String>,
}

/// Lines of sight of unread marks this close are one mark's (m).
const MEET_M: f64 = 0.015;

/// Lines of sight this close to parallel do not fix a depth (rad).
const MIN_MEET_ANGLE_RAD: f64 = 0.25;

/// Unread targets whose lines of sight from two different cameras pass within [`MEET_M`],
/// both at a depth their size allows ([`SPOT_DEPTH_RANGE`]), are moved to where the lines
/// meet (the middle of their closest points), and look back along their own line of sight.
/// Returns (old point, new point) of every target moved.
pub(super) fn triangulate(targets: &mut [Target]) -> Vec<(Vector3<f64>, Vector3<f64>)> {
    let ray = |t: &Target| {
        let eye = t.seen_from.translation.vector;
        (eye, -t.towards_camera, (t.point - eye).norm())
    };
    let mut moved = Vec::new();
    let n = targets.len();
    let mut new_points: Vec<Option<Vector3<f64>>> = vec![None; n];
    for i in 0..n {
        if targets[i].object.is_some() {
            continue;
        }
        let (e1, d1, r1) = ray(&targets[i]);
        let mut best: Option<(f64, Vector3<f64>)> = None;
        for (j, other) in targets.iter().enumerate() {
            if j == i || other.object.is_some() {
                continue;
            }
            let (e2, d2, r2) = ray(other);
            if (e1 - e2).norm() < 0.05 || d1.dot(&d2) > MIN_MEET_ANGLE_RAD.cos() {
                continue;
            }
            // Closest points of the two lines.
            let w = e1 - e2;
            let (b, d, e) = (d1.dot(&d2), d1.dot(&w), d2.dot(&w));
            let den = 1.0 - b * b;
            let t1 = (b * e - d) / den;
            let t2 = (e - b * d) / den;
            let in_range =
                |t: f64, r: f64| t >= r * SPOT_DEPTH_RANGE.0 && t <= r * SPOT_DEPTH_RANGE.1;
            let (p1, p2) = (e1 + d1 * t1, e2 + d2 * t2);
            let gap = (p1 - p2).norm();
            if gap < MEET_M
                && in_range(t1, r1)
                && in_range(t2, r2)
                && best.is_none_or(|(g, _)| gap < g)
            {
                best = Some((gap, (p1 + p2) / 2.0));
            }
        }
        new_points[i] = best.map(|(_, p)| p);
    }
    for (t, p) in targets.iter_mut().zip(new_points) {
        if let Some(p) = p
            && let Some(back) = (t.seen_from.translation.vector - p).try_normalize(1e-9)
        {
            moved.push((t.point, p));
            t.point = p;
            t.towards_camera = back;
        }
    }
    moved
}

/// Mark points to centre on, with the direction back to the camera that saw them.
pub(super) fn collect_targets(
    r: &FrameReport,
    camera: &perception::Camera,
    table_marks: &[Vector3<f64>],
    in_bin: &dyn Fn(&Vector3<f64>) -> bool,
    on_table: &dyn Fn(&Vector3<f64>) -> bool,
    out: &mut Vec<Target>,
    unread: &mut Vec<Spot>,
) {
    let Some(cam) = transform_from_shm_pose(&r.robot_from_camera) else {
        return;
    };
    let eye = cam.translation.vector;
    for s in r.sightings.iter().take(r.sightings_len as usize) {
        if s.read == 1 && s.object_name.as_str() == TABLE_NAME {
            continue; // the table's marks: its pose is configured
        }
        let point = if s.read == 1 {
            vec3(&s.robot_from_mark)
        } else {
            // Unread: along its pixel's ray, at the depth a 55 mm mark of that size (its
            // longest side, the least foreshortened) has.
            if s.size_px < 8.0 {
                tracing::debug!("unread at {:?}: too small ({} px)", s.centre_px, s.size_px);
                continue;
            }
            let ray = camera.ray(s.centre_px[0], s.centre_px[1]).normalize();
            let depth = camera.fx_px * r.zoom * 0.055 / s.size_px;
            if near_table_mark(&cam, camera, r.zoom, &s.centre_px, table_marks) {
                tracing::debug!("unread at {:?}: a table mark", s.centre_px);
                continue;
            }
            let depth = depth.clamp(0.1, 1.0);
            let world_ray = cam.rotation * ray;
            if conveyed(&eye, &world_ray, depth, in_bin, on_table) {
                tracing::debug!("unread at {:?}: in a container", s.centre_px);
                continue;
            }
            let mut p = (cam * Point3::from(ray * depth)).coords;
            // Nothing is below the table top, and no mark lower than 30 mm: the depth from the
            // size is too large then (a smaller mark); take the point up the ray.
            let down = world_ray.z;
            if p.z < LOWEST_MARK_Z_M && down < -1e-3 {
                p = eye + world_ray * ((LOWEST_MARK_Z_M - eye.z) / down);
            }
            tracing::debug!(
                "unread at {:?}: a target at {:?} ({} px)",
                s.centre_px,
                p.as_slice(),
                s.size_px
            );
            unread.push(Spot {
                point: p,
                eye,
                dir: world_ray.normalize(),
                depth_m: (p - eye).norm(),
                earlier: false,
            });
            p
        };
        let Some(back) = (eye - point).try_normalize(1e-9) else {
            continue;
        };
        out.push(Target {
            point,
            towards_camera: back,
            seen_from: cam,
            object: (s.read == 1).then(|| s.object_name.as_str().to_owned()),
        });
    }
}

/// Is the unread mark seen from `eye` along `ray`, at about `depth` (from its size), in a
/// container: something conveyed? Its size gives the depth only roughly (marks differ in
/// size): anywhere from 0.6 to 1.4 times that along the ray. It is when its likeliest place
/// is in one, or off the table with one of its possible places in one. Not when that is
/// over the table: a ray from a camera over a container starts in its space, also on the
/// way to a mark on the table beside it (a juice pack by a bin whose one mark faces over the
/// bin is seen only from there).
fn conveyed(
    eye: &Vector3<f64>,
    ray: &Vector3<f64>,
    depth: f64,
    in_bin: &dyn Fn(&Vector3<f64>) -> bool,
    on_table: &dyn Fn(&Vector3<f64>) -> bool,
) -> bool {
    let likeliest = eye + ray * depth;
    in_bin(&likeliest)
        || (!on_table(&likeliest)
            && (0..=16).any(|k| in_bin(&(eye + ray * (depth * (0.6 + 0.05 * f64::from(k)))))))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::{BoxShape, Table};
    use crate::views::FreeSpace;
    use perception::geometry::look_at;

    #[test]
    fn unread_marks_seen_from_two_views_are_where_their_lines_of_sight_meet() {
        let mark = Vector3::new(0.6, 0.05, 0.10);
        let target = |eye: Vector3<f64>, depth_factor: f64, object: Option<&str>| {
            let dir = (mark - eye).normalize();
            let point = eye + dir * (mark - eye).norm() * depth_factor;
            Target {
                point,
                towards_camera: -dir,
                seen_from: look_at(&eye, &mark),
                object: object.map(str::to_owned),
            }
        };
        let (e1, e2) = (Vector3::new(0.3, 0.0, 0.36), Vector3::new(0.6, 0.35, 0.36));
        // Sizes said 1.3× and 0.8× the true depth; a read mark elsewhere stays put.
        let read = target(Vector3::new(0.9, 0.0, 0.36), 1.0, Some("juice"));
        let mut targets = vec![target(e1, 1.3, None), target(e2, 0.8, None), read.clone()];
        let moved = triangulate(&mut targets);
        assert_eq!(moved.len(), 2);
        for t in &targets[..2] {
            assert!((t.point - mark).norm() < 1e-9, "{:?}", t.point);
            let back = (t.seen_from.translation.vector - mark).normalize();
            assert!((t.towards_camera - back).norm() < 1e-9);
        }
        assert_eq!(targets[2].point, read.point);
        // Seen from one view only (or from two nearly the same way): nothing to meet.
        let mut one = vec![target(e1, 1.3, None)];
        assert!(triangulate(&mut one).is_empty());
        let mut parallel = vec![
            target(e1, 1.3, None),
            target(e1 + Vector3::new(0.0, 0.0, 0.06), 0.8, None),
        ];
        assert!(triangulate(&mut parallel).is_empty());
    }

    /// A box 60 mm square and 100 mm tall standing 600 mm along x.
    fn box_at_600_mm() -> clearance::KnownBox {
        clearance::KnownBox {
            robot_from_object: Transform::translation(0.6, 0.0, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, 0.05),
                half_extents_m: Vector3::new(0.03, 0.03, 0.05),
            },
        }
    }

    /// An unread mark at `target`, seen from `eye` at its true depth.
    fn spot_of(eye: Vector3<f64>, target: Vector3<f64>) -> Spot {
        Spot {
            point: target,
            eye,
            dir: (target - eye).normalize(),
            depth_m: (target - eye).norm(),
            earlier: false,
        }
    }

    #[test]
    fn a_spot_is_explained_by_a_known_box_its_line_of_sight_meets() {
        let known = box_at_600_mm();
        let eye = Vector3::new(0.2, 0.0, 0.3);
        let spot = |target: Vector3<f64>| spot_of(eye, target);
        // Looking at the box's front face: explained.
        assert!(spot(Vector3::new(0.57, 0.0, 0.06)).explained_by(&known));
        // Looking 150 mm beside it: an unknown object.
        assert!(!spot(Vector3::new(0.57, 0.15, 0.06)).explained_by(&known));
        // The box far behind where the mark can be (its depth says it is much nearer).
        let near = Vector3::new(0.3, 0.0, 0.25);
        let mut s = spot(near);
        s.dir = (Vector3::new(0.57, 0.0, 0.06) - eye).normalize();
        assert!(!s.explained_by(&known));
    }

    #[test]
    fn unread_marks_looked_at_outlive_a_search_until_a_conveyed_object_explains_them() {
        let conveyed = box_at_600_mm();
        let eye = Vector3::new(0.2, 0.0, 0.3);
        let spot = |target: Vector3<f64>| spot_of(eye, target);
        let on_conveyed = spot(Vector3::new(0.57, 0.0, 0.06));
        let beside = spot(Vector3::new(0.57, 0.15, 0.06));
        let again = spot(Vector3::new(0.571, 0.15, 0.06));
        let seen_once = spot(Vector3::new(0.4, 0.1, 0.06));
        let all = vec![on_conveyed, beside, again, seen_once];
        let looked_at: Vec<Vector3<f64>> = [on_conveyed, beside, again]
            .iter()
            .map(|s| s.point)
            .collect();
        let kept = kept_spots(all.clone(), &looked_at, &[conveyed]);
        assert_eq!(kept.len(), 1, "{kept:?}");
        assert!(
            (kept[0].point - again.point).norm() < 1e-12,
            "the newest kept"
        );
        // Nothing conveyed: every place looked at kept, none other.
        assert_eq!(kept_spots(all, &looked_at, &[]).len(), 2);
        let many: Vec<Spot> = (0..1000)
            .map(|k| {
                spot(Vector3::new(
                    0.3 + 0.01 * f64::from(k % 50),
                    0.01 * f64::from(k / 50),
                    0.05,
                ))
            })
            .collect();
        let points: Vec<Vector3<f64>> = many.iter().map(|s| s.point).collect();
        assert_eq!(kept_spots(many, &points, &[]).len(), MAX_KEPT_SPOTS);
    }

    #[test]
    fn an_earlier_spot_is_refuted_by_a_view_along_its_line_of_sight_that_sees_nothing_there() {
        let camera = perception::Camera::pinhole(640, 480, 600.0);
        let (eye, mark) = (Vector3::new(0.2, 0.0, 0.3), Vector3::new(0.5, 0.0, 0.05));
        let kept = Spot {
            earlier: true,
            ..spot_of(eye, mark)
        };
        let frame_from = |at: Vector3<f64>| FrameReport {
            zoom: 1.0,
            robot_from_camera: crate::planning::frames::shm_pose_from_transform(&look_at(
                &at, &mark,
            )),
            ..Default::default()
        };
        let closer = eye + (mark - eye) * 0.2;
        let empty = frame_from(closer);
        assert!(refuted_by(&kept, &empty, &camera));
        // Seen again there: not refuted.
        let mut again = frame_from(closer);
        again.sightings_len = 1;
        again.sightings[0].centre_px = [325.0, 236.0];
        assert!(!refuted_by(&kept, &again, &camera));
        // From the other side a mark facing the first camera is not in sight.
        let behind = frame_from(mark + (mark - eye));
        assert!(!refuted_by(&kept, &behind, &camera));
        // A spot of this search is not judged by its own frames.
        assert!(!refuted_by(&spot_of(eye, mark), &empty, &camera));
    }

    #[test]
    fn an_unread_mark_is_conveyed_only_when_it_cannot_be_on_the_table() {
        // The table at x 0.3–0.9, y ±0.225; a bin beside it at y 0.26–0.50.
        let table = Table {
            robot_from_table: Transform::translation(0.3, -0.225, 0.0),
            size_m: [0.6, 0.45],
            thickness_m: 0.02,
            sigma_m: 0.001,
        };
        let in_bin = |p: &Vector3<f64>| {
            (0.30..0.54).contains(&p.x) && (0.26..0.50).contains(&p.y) && p.z < 0.35
        };
        let free = FreeSpace {
            table,
            unknown_top_m: 0.215,
        };
        let on_table = |p: &Vector3<f64>| free.may_hold(p);
        let seen = |eye: Vector3<f64>, mark: Vector3<f64>| {
            let d = mark - eye;
            conveyed(&eye, &d.normalize(), d.norm(), &in_bin, &on_table)
        };
        // From over the bin, a mark on the table 45 mm from its edge: the ray passes over
        // the bin's space, the mark may be on the table.
        let over_bin = Vector3::new(0.438, 0.376, 0.255);
        assert!(!seen(over_bin, Vector3::new(0.385, 0.178, 0.055)));
        // From there, a mark in the bin below: conveyed.
        assert!(seen(over_bin, Vector3::new(0.40, 0.38, 0.05)));
        // From over the table, a mark in the bin, its likeliest place there: conveyed.
        assert!(seen(
            Vector3::new(0.6, 0.0, 0.3),
            Vector3::new(0.45, 0.40, 0.05)
        ));
        // From over the table, likeliest just off it beside the bin, the ray passing over
        // both on the way: conveyed, not a column blocking the way into the bin
        // (`scene_10010_…` in tests/tests/scenes.rs).
        assert!(seen(
            Vector3::new(0.6, 0.0, 0.3),
            Vector3::new(0.262, 0.36, 0.03)
        ));
        // From over the table, a mark on it: not.
        assert!(!seen(
            Vector3::new(0.6, 0.0, 0.3),
            Vector3::new(0.5, 0.1, 0.05)
        ));
    }

    #[test]
    fn an_unread_sighting_is_a_known_mark_when_its_line_of_sight_passes_the_centre() {
        let spot = Spot {
            point: Vector3::new(0.5, 0.0, 0.05),
            eye: Vector3::new(0.2, 0.0, 0.35),
            dir: Vector3::new(0.3, 0.0, -0.3).normalize(),
            depth_m: 0.3f64.hypot(0.3),
            earlier: false,
        };
        let across = Vector3::new(0.0, 1.0, 0.0);
        // On the line of sight, nearer or farther than its depth from the size: the same.
        assert!(spot.passes_near(&Vector3::new(0.45, 0.0, 0.1)));
        assert!(spot.passes_near(&(Vector3::new(0.6, 0.0, -0.05) + across * 0.01)));
        // Beside it, or behind the camera: another mark.
        assert!(!spot.passes_near(&(Vector3::new(0.5, 0.0, 0.05) + across * 0.02)));
        assert!(!spot.passes_near(&Vector3::new(0.1, 0.0, 0.45)));
    }
}
