//! Can a camera the arm carries see a mark at all? The random scenes promise every object
//! a mark some camera within the arm's reach sees unoccluded and nearly enough head-on to
//! read; a mark facing the far edge from beside it, or pressed against a neighbour, is
//! one no cell could read (the arm cannot take the camera there), and a scene whose only
//! mark of an object is such a one cannot be completed. The test is physical, not the
//! supervisor's view strategy: camera poses around the mark's normal at 200–400 mm,
//! tilted up to the readable angle, the hand within the controller's workspace box and
//! neither inside anything.

use super::World;
use super::body::Body;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use perception::description::Surface;
use perception::geometry::{Pose, look_at};

/// The hand origin's reach (the controller's workspace box, m): |x|, |y| within this.
const REACH_XY_M: f64 = 0.88;
/// Distance from the camera back to the hand origin along the line of sight (about the
/// hand camera's offset, m).
const CAMERA_TO_HAND_M: f64 = 0.12;
/// How far off its normal a mark reads (deg): a flat print, and one on a curved surface.
const PLANE_READ_DEG: f64 = 60.0;
const CURVED_READ_DEG: f64 = 45.0;

impl World {
    /// Whether some camera within reach sees mark `mark` of object `object` (hidden or
    /// not: the marks' printing does not change what stands in the way).
    pub(super) fn knowable(&mut self, object: usize, mark: usize) -> bool {
        let Some(o) = self.objects.get(object) else {
            return false;
        };
        let Some(m) = o.description.marks.get(mark) else {
            return false;
        };
        let rm = o.robot_from_object * m.object_from_mark;
        let n = rm.rotation * Vector3::z();
        let c = rm.translation.vector;
        let limit = match m.surface {
            Surface::Plane => PLANE_READ_DEG,
            _ => CURVED_READ_DEG,
        };
        let (u, v) = super::sensing::perpendicular_basis(&n);
        // Out of every line of sight, and unhidden for the test.
        let (hand, hidden) = (
            self.hand_pose,
            std::mem::take(&mut self.objects[object].hidden_marks),
        );
        self.hand_pose = Pose::from_parts(
            Translation3::new(-0.5, 0.0, 0.9),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        let probe = |q: &Vector3<f64>| {
            Body::new(
                Pose::from_parts(Translation3::from(*q), UnitQuaternion::identity()),
                Vector3::repeat(0.02),
            )
        };
        let mut seen = false;
        'search: for off in (0..=(limit as i32)).step_by(15) {
            for az in (0..360).step_by(30) {
                let (o_r, a_r) = (f64::from(off).to_radians(), f64::from(az).to_radians());
                let dir = n * o_r.cos() + (u * a_r.cos() + v * a_r.sin()) * o_r.sin();
                for dist in [0.2, 0.3, 0.4] {
                    let eye = c + dir * dist;
                    let tcp = eye - dir * CAMERA_TO_HAND_M;
                    if tcp.x.abs() > REACH_XY_M
                        || tcp.y.abs() > REACH_XY_M
                        || eye.z < 0.02
                        || tcp.z < 0.005
                    {
                        continue;
                    }
                    let (pe, pt) = (probe(&eye), probe(&tcp));
                    let inside = (self.object_bodies.iter())
                        .chain(self.statics.iter().map(|(_, b)| b))
                        .any(|b| b.distance(&pe) <= 0.0 || b.distance(&pt) <= 0.0);
                    if inside {
                        continue;
                    }
                    if self
                        .visible_marks(&look_at(&eye, &c))
                        .iter()
                        .any(|x| x.owner == super::MarkOwner::Object(object) && x.mark == mark)
                    {
                        seen = true;
                        break 'search;
                    }
                }
            }
        }
        self.hand_pose = hand;
        self.objects[object].hidden_marks = hidden;
        seen
    }
}
