//! The scene model the planner works on, in SI units: the table, the known objects (box,
//! pose, covariance, grasp candidates, container), the unseen space, the hand, the
//! workspace and the tunables.
//!
//! Build one in code: the supervisor does, from fused estimates and QR descriptions, and
//! `cell plan` from a cell file and a scene file. [`Scene::validate`] runs at
//! the start of every [`super::plan`], so a scene built in code is bounded too.

use nalgebra::{Matrix6, Point3, Vector3};

use super::config::{PlannerConfig, Workspace};
use super::error::{SceneError, check_count, check_name, check_positive, check_range};
use super::frames::Transform;
use super::hand::HandModel;

/// Most known objects a scene may hold.
pub const MAX_OBJECTS: usize = 256;
/// Most grasp candidates per object.
pub const MAX_CANDIDATES: usize = 64;
/// Most unseen-space regions.
pub const MAX_UNSEEN: usize = 64;

/// An axis-aligned box in its owner's frame (object, region).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxShape {
    /// Centre in the owner's frame (m).
    pub center_m: Vector3<f64>,
    /// Half extents (m).
    pub half_extents_m: Vector3<f64>,
}

impl BoxShape {
    fn validate(&self, field: &str, max_half_m: f64) -> Result<(), SceneError> {
        for (i, v) in self.half_extents_m.iter().enumerate() {
            check_positive(
                || format!("{field}.half_extents_m[{i}]"),
                *v,
                max_half_m,
                "m",
            )?;
        }
        for (i, v) in self.center_m.iter().enumerate() {
            check_range(|| format!("{field}.center_m[{i}]"), *v, -2.0, 2.0, "m")?;
        }
        Ok(())
    }
}

/// The table: its frame has the origin at a corner, `x`/`y` along the edges, `z` up; the
/// top surface is `z = 0`, the top spans `[0, size_x] x [0, size_y]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    /// `T_robot_table`.
    pub robot_from_table: Transform,
    /// Size of the top along table x and y (m).
    pub size_m: [f64; 2],
    /// Thickness of the top (m).
    pub thickness_m: f64,
    /// Standard deviation of the table's position (m), from its marks.
    pub sigma_m: f64,
}

impl Table {
    /// The table top as a box in the table frame.
    pub fn shape(&self) -> BoxShape {
        BoxShape {
            center_m: Vector3::new(
                self.size_m[0] / 2.0,
                self.size_m[1] / 2.0,
                -self.thickness_m / 2.0,
            ),
            half_extents_m: Vector3::new(
                self.size_m[0] / 2.0,
                self.size_m[1] / 2.0,
                self.thickness_m / 2.0,
            ),
        }
    }

    /// Point `p` (robot frame) in the table frame, when it is over or under the top's
    /// footprint.
    pub fn over_footprint(&self, p: &Vector3<f64>) -> Option<Point3<f64>> {
        let l = self
            .robot_from_table
            .inverse_transform_point(&Point3::from(*p));
        ((0.0..=self.size_m[0]).contains(&l.x) && (0.0..=self.size_m[1]).contains(&l.y))
            .then_some(l)
    }
}

/// One stored grasp-pose candidate of an object.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspCandidate {
    /// Name used in explanations.
    pub name: String,
    /// `T_object_hand` at the grasp.
    pub object_from_hand: Transform,
    /// Jaw opening during the approach (m), 0–[`HandModel::max_opening_m`].
    pub jaw_opening_m: f64,
}

/// An object whose marks were seen: description plus fused estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct KnownObject {
    /// Unique name.
    pub name: String,
    /// The container it goes to.
    pub storage: String,
    /// Its box in the object frame.
    pub shape: BoxShape,
    /// `T_robot_object`, fused.
    pub robot_from_object: Transform,
    /// Covariance of the pose in (x, y, z, rx, ry, rz): m², rad². Position of the object
    /// origin in robot axes; rotation as a small rotation vector about the object origin in
    /// robot axes.
    pub covariance: Matrix6<f64>,
    /// Grasp candidates in the user's order of preference.
    pub candidates: Vec<GraspCandidate>,
}

/// Space where no mark was seen (occluded from every viewpoint, or outside the views);
/// treated as possibly occupied: the hand must not enter it.
#[derive(Debug, Clone, PartialEq)]
pub struct UnseenRegion {
    /// Name used in explanations.
    pub name: String,
    /// `T_robot_region`.
    pub robot_from_region: Transform,
    /// The region's box in its frame.
    pub shape: BoxShape,
}

/// Everything the planner needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Name used in explanations.
    pub name: String,
    /// The table.
    pub table: Table,
    /// Known objects.
    pub objects: Vec<KnownObject>,
    /// Unseen space.
    pub unseen: Vec<UnseenRegion>,
    /// The hand.
    pub hand: HandModel,
    /// The arm's workspace.
    pub workspace: Workspace,
    /// Tunables.
    pub config: PlannerConfig,
}

fn check_transform(field: &str, t: &Transform, max_m: f64) -> Result<(), SceneError> {
    for (i, v) in t.translation.vector.iter().enumerate() {
        check_range(
            || format!("{field}.translation_m[{i}]"),
            *v,
            -max_m,
            max_m,
            "m",
        )?;
    }
    let q = t.rotation.quaternion();
    let norm = q.norm();
    if !norm.is_finite() || (norm - 1.0).abs() > 1e-6 {
        return Err(SceneError::invalid(
            format!("{field}.rotation"),
            "is not a finite unit rotation",
        ));
    }
    Ok(())
}

fn check_covariance(field: &str, c: &Matrix6<f64>) -> Result<(), SceneError> {
    for r in 0..6 {
        for k in 0..6 {
            let v = c[(r, k)];
            if !v.is_finite() {
                return Err(SceneError::invalid(
                    format!("{field}[{r}][{k}]"),
                    format!("{v} is not a finite number"),
                ));
            }
        }
    }
    for d in 0..6 {
        let (max, unit) = if d < 3 { (1.0, "m²") } else { (10.0, "rad²") };
        check_range(|| format!("{field}[{d}][{d}]"), c[(d, d)], 0.0, max, unit)?;
    }
    for r in 0..6 {
        for k in (r + 1)..6 {
            let (a, b) = (c[(r, k)], c[(k, r)]);
            let scale = (c[(r, r)] * c[(k, k)]).sqrt();
            if (a - b).abs() > 1e-9 + 1e-6 * scale {
                return Err(SceneError::invalid(
                    format!("{field}[{r}][{k}]"),
                    "the covariance is not symmetric",
                ));
            }
            if a.abs() > scale * (1.0 + 1e-6) + 1e-12 {
                return Err(SceneError::invalid(
                    format!("{field}[{r}][{k}]"),
                    "exceeds the geometric mean of its variances: not a covariance",
                ));
            }
        }
    }
    Ok(())
}

/// The fused pose and covariance of a perception estimate, for a [`KnownObject`]; `None`
/// when the pose is not a finite unit transform or the covariance is not finite.
pub fn pose_from_estimate(
    estimate: &shm_schema::ObjectEstimate,
) -> Option<(Transform, Matrix6<f64>)> {
    let pose = super::frames::transform_from_shm_pose(&estimate.robot_from_object)?;
    if !estimate.covariance.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some((pose, Matrix6::from_row_slice(&estimate.covariance)))
}

impl Scene {
    /// Checks counts, ranges, finiteness and name uniqueness; SI field names.
    pub fn validate(&self) -> Result<(), SceneError> {
        check_name(|| "name".into(), &self.name)?;
        check_transform("table.robot_from_table", &self.table.robot_from_table, 20.0)?;
        for (i, v) in self.table.size_m.iter().enumerate() {
            check_positive(|| format!("table.size_m[{i}]"), *v, 10.0, "m")?;
        }
        check_positive(
            || "table.thickness_m".into(),
            self.table.thickness_m,
            1.0,
            "m",
        )?;
        check_range(|| "table.sigma_m".into(), self.table.sigma_m, 0.0, 0.1, "m")?;
        self.hand.validate()?;
        self.workspace.validate()?;
        self.config.validate()?;

        check_count(|| "objects".into(), self.objects.len(), MAX_OBJECTS)?;
        check_count(|| "unseen".into(), self.unseen.len(), MAX_UNSEEN)?;
        for (i, o) in self.objects.iter().enumerate() {
            let f = || format!("objects[{i}]");
            check_name(|| format!("objects[{i}].name"), &o.name)?;
            check_name(|| format!("objects[{i}].storage"), &o.storage)?;
            if self.objects[..i].iter().any(|p| p.name == o.name) {
                return Err(SceneError::invalid(
                    format!("objects[{i}].name"),
                    format!("'{}' is used by an earlier object", o.name),
                ));
            }
            o.shape.validate(&format!("{}.shape", f()), 1.0)?;
            check_transform(
                &format!("{}.robot_from_object", f()),
                &o.robot_from_object,
                20.0,
            )?;
            check_covariance(&format!("{}.covariance", f()), &o.covariance)?;
            check_count(
                || format!("objects[{i}].candidates"),
                o.candidates.len(),
                MAX_CANDIDATES,
            )?;
            for (k, c) in o.candidates.iter().enumerate() {
                check_name(|| format!("objects[{i}].candidates[{k}].name"), &c.name)?;
                check_transform(
                    &format!("objects[{i}].candidates[{k}].object_from_hand"),
                    &c.object_from_hand,
                    2.0,
                )?;
                check_range(
                    || format!("objects[{i}].candidates[{k}].jaw_opening_m"),
                    c.jaw_opening_m,
                    0.0,
                    1.0,
                    "m",
                )?;
            }
        }
        for (i, u) in self.unseen.iter().enumerate() {
            check_name(|| format!("unseen[{i}].name"), &u.name)?;
            u.shape.validate(&format!("unseen[{i}].shape"), 5.0)?;
            check_transform(
                &format!("unseen[{i}].robot_from_region"),
                &u.robot_from_region,
                20.0,
            )?;
        }
        Ok(())
    }
}
