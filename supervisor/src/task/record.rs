//! The trial's record (what it picked, what it believed of each object, every approach, where
//! the cell's time went) and what an observer is told as the trial goes.

use nalgebra::Matrix6;
use serde::Serialize;

use super::{Task, arr};
use crate::candidates;
use crate::planning::frames::transform_from_shm_pose;

impl Task<'_> {
    pub(super) fn record_estimate(&mut self, name: &str) {
        self.rec.estimates.retain(|e| e.object != name);
        let Some(e) = self.estimates.get(name) else {
            return;
        };
        let Some(est) = transform_from_shm_pose(&e.robot_from_object) else {
            return;
        };
        let d = self.described.get(name);
        let c = Matrix6::from_row_slice(&e.covariance);
        let (half, centre) = d.map_or(([0.02; 3], [0.0; 3]), |d| {
            let b = candidates::box_of(&d.shape);
            (b.half_extents_m.into(), b.center_m.into())
        });
        let mut record = EstimateRecord {
            object: name.to_owned(),
            estimated_m: arr(&est.translation.vector),
            estimated_yaw_deg: est.rotation.euler_angles().2.to_degrees(),
            estimated_rotation_xyzw: est.rotation.coords.into(),
            covariance_xy_m2: [[c[(0, 0)], c[(0, 1)]], [c[(1, 0)], c[(1, 1)]]],
            marks_used: e.marks_used_len as usize,
            marks_rejected: e.marks_rejected_len as usize,
            half_extents_m: half,
            box_centre_m: centre,
            judged: None,
        };
        self.observer.estimate(&mut record);
        self.rec.estimates.push(record);
    }
}

/// Where cell time went, in the paper's Fig. 12 categories (seconds of cell time).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct TimeBreakdown {
    pub search_and_measurement_s: f64,
    pub qr_reading_s: f64,
    pub motion_s: f64,
    pub planning_s: f64,
}

impl TimeBreakdown {
    pub fn total_s(&self) -> f64 {
        self.search_and_measurement_s + self.qr_reading_s + self.motion_s + self.planning_s
    }
}

/// One approach tried.
#[derive(Debug, Clone, Serialize)]
pub struct ApproachRecord {
    pub object: String,
    pub candidate: String,
    pub from_m: [f64; 3],
    pub to_m: [f64; 3],
    /// "done", "aborted: sensor 2 at 31 mm", …
    pub outcome: String,
    /// Where the hand stopped on a trip.
    pub trip_at_m: Option<[f64; 3]>,
}

/// What was believed of an object when it was picked, against the truth.
#[derive(Debug, Clone, Serialize)]
pub struct EstimateRecord {
    pub object: String,
    pub estimated_m: [f64; 3],
    pub estimated_yaw_deg: f64,
    /// The estimated orientation as a unit quaternion (x, y, z, w).
    pub estimated_rotation_xyzw: [f64; 4],
    /// 2x2 covariance of x, y (m²).
    pub covariance_xy_m2: [[f64; 2]; 2],
    pub marks_used: usize,
    pub marks_rejected: usize,
    /// Box half extents and centre in the object frame (for drawing).
    pub half_extents_m: [f64; 3],
    pub box_centre_m: [f64; 3],
    /// The estimate judged against the truth, where a virtual cell has one (the demo fills
    /// it in; the task never reads it).
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub judged: Option<EstimateJudgement>,
}

/// An estimate against the virtual cell's truth at the time it was recorded.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct EstimateJudgement {
    pub true_m: [f64; 3],
    pub true_yaw_deg: f64,
    pub translation_error_mm: f64,
    pub rotation_error_deg: f64,
}

/// One trial's account.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrialRecord {
    /// Why the run ended before the table was clear; `None`: the task found nothing left.
    pub failure: Option<String>,
    pub picked: Vec<String>,
    pub estimates: Vec<EstimateRecord>,
    pub approaches: Vec<ApproachRecord>,
    pub time: TimeBreakdown,
    pub cell_time_s: f64,
    pub wall_time_s: f64,
    pub frames: u64,
    pub marks_measured: u64,
    pub perception_restarts: u32,
    /// The controller's mode when each perception restart began (the arm held still).
    pub arm_during_perception_restart: Vec<String>,
    pub rounds: usize,
    /// Marks still seen but never read when the table was declared empty (robot frame, mm).
    pub unread_marks_at_end: Vec<[f64; 3]>,
    /// How the table was judged clear when nothing known was left (`None`: the trial ended
    /// before, with its `failure`).
    pub end: Option<TableEnd>,
    /// Controller faults not of the request's doing (watchdogs on a starved machine) that
    /// were acknowledged and the request sent again.
    pub recoveries: Vec<String>,
    /// A dry run's plan, as `cell plan` explains it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plan: Option<String>,
}

/// How the task judged the table clear at its end. A place is one of [`crate::shown::facings`]'s
/// points on the table (50 mm apart); a mark there may face up or one of 12 ways sideways.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TableEnd {
    /// No mark seen was left unread, and every way a mark may face at every place was shown
    /// by some image, but for those no view the hand can take shows
    /// (`out_of_sight_places_mm`): nothing the cell can find is left on the table.
    pub certified_clear: bool,
    /// The same in words, for the report.
    pub how: String,
    /// Places with a way a mark may face that a view the hand can take shows, though no
    /// image has (the trial's budget of views spent) (robot frame, mm).
    pub unseen_places_mm: Vec<[f64; 3]>,
    /// Places with a way a mark may face that no view the hand can take shows: the cell's
    /// blind spots (an object whose every mark faces one is not found by looking).
    pub out_of_sight_places_mm: Vec<[f64; 3]>,
    /// Ways a mark may face at a place, out of sight, in all.
    pub out_of_sight_facings: usize,
    /// Images the trial took.
    pub images: usize,
}

/// What a run tells whoever drives it, as it goes: `cell run` prints a line per step, the
/// demo judges each estimate against the virtual cell's truth. Nothing flows back into
/// the task.
pub trait TaskObserver {
    /// A step ended (`what` says which).
    fn step(&mut self, _what: &str) {}
    /// The estimate of an object about to be picked was recorded.
    fn estimate(&mut self, _record: &mut EstimateRecord) {}
}

/// An observer that looks at nothing.
#[derive(Debug, Default)]
pub struct NoObserver;

impl TaskObserver for NoObserver {}
