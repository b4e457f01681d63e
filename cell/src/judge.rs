//! The demo's judge: what the virtual cell's truth (`sim/truth`) says of a run. It watches
//! the run as an observer (the truth at each step and at each estimate) and never feeds
//! anything back into the task.

use std::collections::BTreeMap;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::Serialize;
use shm_schema::{CellBus, SimTruth, TruthState, catalogue};
use supervisor::planning::frames::transform_from_shm_pose;
use supervisor::task::{EstimateJudgement, EstimateRecord, TaskObserver, TrialRecord};

/// What the truth says of a trial.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrialJudgement {
    /// Every object in the container its description names, no collision, no failure.
    pub success: bool,
    /// Objects' true final state: name → "in bin_a", "on the table", …
    pub final_state: BTreeMap<String, String>,
    pub collisions: u32,
    pub first_collision: Option<String>,
    /// The step during which the virtual cell first reported a collision.
    pub collision_during: Option<String>,
    /// An object was left on the table of a run that certified the table clear: the end
    /// the task must never report ([`supervisor::task::TableEnd`]).
    pub left_on_certified_table: bool,
}

/// A trial of the demo: the run's record and the truth's judgement of it.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DemoTrial {
    /// Its number in the series (1-based): trial k of `--seed S` is random scene
    /// S·1000 + k − 1.
    pub number: usize,
    #[serde(flatten)]
    pub run: TrialRecord,
    #[serde(flatten)]
    pub judged: TrialJudgement,
}

/// The observer that reads the truth.
pub struct Judge {
    _bus: CellBus,
    truth: Subscriber<ipc::Service, SimTruth, ()>,
    last: Option<SimTruth>,
    collision_during: Option<String>,
}

impl std::fmt::Debug for Judge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Judge")
            .field("collision_during", &self.collision_during)
            .finish()
    }
}

impl Judge {
    pub fn open(instance: &str) -> anyhow::Result<Self> {
        let bus = CellBus::open(instance, "demo-judge")?;
        Ok(Self {
            truth: bus.subscriber(&catalogue::SIM_TRUTH)?,
            _bus: bus,
            last: None,
            collision_during: None,
        })
    }

    fn drain(&mut self) {
        while let Ok(Some(s)) = self.truth.receive() {
            self.last = Some(*s);
        }
    }

    /// The judgement of a finished run (the truth read last).
    pub fn judge(&mut self, run: &TrialRecord) -> TrialJudgement {
        self.drain();
        let mut j = TrialJudgement {
            collision_during: self.collision_during.clone(),
            ..TrialJudgement::default()
        };
        let Some(truth) = self.last else {
            return j;
        };
        j.collisions = truth.collisions;
        if truth.collisions > 0 {
            j.first_collision = Some(truth.first_collision.as_str().to_owned());
        }
        let mut all_in = truth.objects_len > 0;
        let mut any_on_table = false;
        for o in truth.objects.iter().take(truth.objects_len as usize) {
            let state = match TruthState::from_raw(o.state) {
                Some(TruthState::InContainer) => format!("in {}", o.container.as_str()),
                Some(TruthState::OnTable) => "on the table".into(),
                Some(TruthState::Grasped) => "in the hand".into(),
                Some(TruthState::Elsewhere) | None => "dropped elsewhere".into(),
            };
            if TruthState::from_raw(o.state) != Some(TruthState::InContainer) {
                all_in = false;
            }
            any_on_table |= TruthState::from_raw(o.state) == Some(TruthState::OnTable);
            j.final_state.insert(o.name.as_str().to_owned(), state);
        }
        j.success = run.failure.is_none() && all_in && truth.collisions == 0;
        j.left_on_certified_table =
            any_on_table && run.end.as_ref().is_some_and(|e| e.certified_clear);
        j
    }
}

/// Why a trial failed, as the table prints it: the run's reason, else the truth's.
pub fn failure_of(t: &DemoTrial) -> Option<String> {
    if let Some(f) = &t.run.failure {
        return Some(f.clone());
    }
    if t.judged.success {
        return None;
    }
    Some(match (&t.judged.first_collision, &t.run.end) {
        (Some(c), _) => format!("collision: {c}"),
        (None, Some(end)) => format!("not every object ended in a container ({})", end.how),
        (None, None) => "not every object ended in a container".into(),
    })
}

impl TaskObserver for Judge {
    fn step(&mut self, what: &str) {
        self.drain();
        if self.collision_during.is_none() && self.last.is_some_and(|t| t.collisions > 0) {
            self.collision_during = Some(what.to_owned());
        }
    }

    fn estimate(&mut self, record: &mut EstimateRecord) {
        self.drain();
        let Some(truth) = self.last else {
            return;
        };
        let Some(t) = truth
            .objects
            .iter()
            .take(truth.objects_len as usize)
            .find(|o| o.name.as_str() == record.object)
        else {
            return;
        };
        let Some(tru) = transform_from_shm_pose(&t.robot_from_object) else {
            return;
        };
        let q = record.estimated_rotation_xyzw;
        let estimated = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[3], q[0], q[1], q[2],
        ));
        let v = tru.translation.vector;
        record.judged = Some(EstimateJudgement {
            true_m: [v.x, v.y, v.z],
            true_yaw_deg: tru.rotation.euler_angles().2.to_degrees(),
            translation_error_mm: (nalgebra::Vector3::from(record.estimated_m) - v).norm() * 1e3,
            rotation_error_deg: estimated.angle_to(&tru.rotation).to_degrees(),
        });
    }
}
