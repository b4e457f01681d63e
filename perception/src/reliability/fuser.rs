//! The perception process's per-object accumulator: observations arrive mark by mark, view
//! by view; each arrival re-fuses that object and gives the estimate to publish
//! (`shm-schema`'s `ObjectEstimate`). Identity comes from the payload (object name).

use super::fusion::{FusedObject, FusionConfig, FusionError, MAX_OBSERVATIONS, fuse};
use super::propagation::to_row_major;
use super::{ObjectObservation, RejectReason};
use crate::geometry::Pose;
use std::collections::BTreeMap;

/// Most objects tracked at once.
pub const MAX_OBJECTS: usize = 64;

/// Why an observation could not be added.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AddError {
    /// Already [`MAX_OBJECTS`] objects, and this is a new one.
    #[error("already tracking {MAX_OBJECTS} objects; {0:?} not added")]
    TooManyObjects(String),
    /// The object already has [`MAX_OBSERVATIONS`] observations.
    #[error("object {0:?} already has {MAX_OBSERVATIONS} observations")]
    TooManyObservations(String),
    /// The name is empty or longer than the bus can carry.
    #[error(
        "object name {0:?} is empty or longer than the bus carries (shm_schema::NAME_CAPACITY bytes)"
    )]
    BadName(String),
}

/// Accumulates observations per object and fuses them.
#[derive(Debug, Clone, Default)]
pub struct ObjectFuser {
    config: FusionConfig,
    objects: BTreeMap<String, Vec<ObjectObservation>>,
}

impl ObjectFuser {
    /// A fuser with these settings.
    pub fn new(config: FusionConfig) -> Result<Self, FusionError> {
        config.validate()?;
        Ok(ObjectFuser {
            config,
            objects: BTreeMap::new(),
        })
    }

    /// Add one observation of `object` and return the object's new fusion.
    pub fn add(
        &mut self,
        object: &str,
        observation: ObjectObservation,
    ) -> Result<Result<FusedObject, FusionError>, AddError> {
        if object.is_empty() || object.len() > shm_schema::NAME_CAPACITY {
            return Err(AddError::BadName(object.chars().take(64).collect()));
        }
        if !self.objects.contains_key(object) && self.objects.len() >= MAX_OBJECTS {
            return Err(AddError::TooManyObjects(object.to_string()));
        }
        let list = self.objects.entry(object.to_string()).or_default();
        if list.len() >= MAX_OBSERVATIONS {
            return Err(AddError::TooManyObservations(object.to_string()));
        }
        list.push(observation);
        Ok(fuse(list, &self.config))
    }

    /// The current fusion of `object`, if it has observations.
    pub fn estimate(&self, object: &str) -> Option<Result<FusedObject, FusionError>> {
        self.objects.get(object).map(|l| fuse(l, &self.config))
    }

    /// The observations of `object`.
    pub fn observations(&self, object: &str) -> &[ObjectObservation] {
        self.objects.get(object).map_or(&[], |v| v.as_slice())
    }

    /// Forget one object (it was conveyed away).
    pub fn remove(&mut self, object: &str) {
        self.objects.remove(object);
    }

    /// Forget everything (a new search of the table).
    pub fn clear(&mut self) {
        self.objects.clear();
    }

    /// Names of the objects tracked.
    pub fn objects(&self) -> impl Iterator<Item = &str> {
        self.objects.keys().map(|s| s.as_str())
    }
}

/// A pose as `shm-schema` carries it.
pub fn to_shm_pose(p: &Pose) -> shm_schema::Pose {
    let t = p.translation.vector;
    let q = p.rotation.coords; // (x, y, z, w)
    shm_schema::Pose {
        translation_m: [t.x, t.y, t.z],
        rotation_xyzw: [q.x, q.y, q.z, q.w],
    }
}

/// A `shm-schema` pose (e.g. `CameraFrameHeader::robot_from_camera`) as an isometry;
/// `None` when it is not finite or its quaternion is not unit (a foreign writer's garbage).
pub fn from_shm_pose(p: &shm_schema::Pose) -> Option<Pose> {
    if !p.is_valid() {
        return None;
    }
    let [x, y, z] = p.translation_m;
    let [qx, qy, qz, qw] = p.rotation_xyzw;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qw, qx, qy, qz));
    Some(Pose::from_parts(nalgebra::Translation3::new(x, y, z), q))
}

/// The bus message for a fused object. Marks are listed once each (a mark is "used" when
/// any of its observations was used; "rejected" when all of its observations were), at
/// most `MAX_MARKS_PER_OBJECT` of each.
pub fn to_object_estimate(
    name: &str,
    stamp: shm_schema::Stamp,
    fused: &FusedObject,
    observations: &[ObjectObservation],
) -> shm_schema::ObjectEstimate {
    use shm_schema::{MAX_MARKS_PER_OBJECT, Name, RejectedMark};
    let mut used: Vec<u32> = fused
        .used
        .iter()
        .filter_map(|&k| observations.get(k).map(|o| o.mark_index))
        .collect();
    used.sort_unstable();
    used.dedup();
    let mut rejected: Vec<(u32, RejectReason)> = Vec::new();
    for r in &fused.rejected {
        if !used.contains(&r.mark_index) && !rejected.iter().any(|(m, _)| *m == r.mark_index) {
            rejected.push((r.mark_index, r.reason));
        }
    }
    let mut marks_used = [0u32; MAX_MARKS_PER_OBJECT];
    let n_used = used.len().min(MAX_MARKS_PER_OBJECT);
    marks_used[..n_used].copy_from_slice(&used[..n_used]);
    let mut marks_rejected = [RejectedMark::default(); MAX_MARKS_PER_OBJECT];
    let n_rej = rejected.len().min(MAX_MARKS_PER_OBJECT);
    for (slot, (m, reason)) in marks_rejected.iter_mut().zip(rejected.iter()) {
        *slot = RejectedMark {
            mark_index: *m,
            reason: shm_schema::Reason::truncated(&reason.to_string()),
        };
    }
    shm_schema::ObjectEstimate {
        stamp,
        object_name: Name::truncated(name),
        robot_from_object: to_shm_pose(&fused.robot_from_object),
        covariance: to_row_major(&fused.covariance),
        marks_used_len: n_used as u32,
        marks_used,
        marks_rejected_len: n_rej as u32,
        marks_rejected,
    }
}
