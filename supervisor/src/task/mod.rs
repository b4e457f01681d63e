//! The task sequence of one trial (the paper's §4): search the table from fixed viewpoints;
//! centre on every mark seen and measure it repeatedly; let perception fuse; plan the
//! conveyance order and the grasp; approach fingertips-first, and on a sensor trip back off
//! and try the next candidate; grasp; convey to the container the payload names; release;
//! search again until the table is empty.
//!
//! Every step has a deadline and ends with a reason. A process that dies (`CellWatch`)
//! interrupts the wait it happens in; the arm is stopped first, then the step is retried
//! after the process was restarted (perception) or the trial fails with that reason.
//!
//! | module | job |
//! | --- | --- |
//! | this one | the trial: its state (`Task`) and the rounds of search, plan and pick |
//! | `steps` | one step of the cell: a move, the gripper, a capture; recoveries and the cell time they take |
//! | `routing` | the ways the hand goes: checked routes, low ways over what may be unseen, watched descents |
//! | `belief` | what is believed on the table: estimates, described objects, unread spots, felt places, container contents |
//! | `sightings` | what a frame's sightings say: marks to centre on, unread spots, lines of sight that meet |
//! | `search` | the searches: search views, edge views, views of what no image has shown |
//! | `looking` | the looks at one mark: centring, zoom, from above, around an unread mark |
//! | `picking` | a pick: drop places, the look at a standoff, approach with fallbacks, grasp, lift, convey, release |
//! | `record` | the trial's record and what an observer is told |
//! | `table_end` | how the table was judged clear at the end: places unseen, out of sight, marks unread |
//! | `tour` | the shortest tour of a set of views |

mod belief;
mod looking;
mod picking;
mod record;
mod routing;
mod search;
mod sightings;
mod steps;
mod table_end;
mod tour;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use shm_schema::{ObjectEstimate, PerceptionCommandKind};

use super::link::{SupervisorLink, WaitError, Watch};
use super::views::EdgeView;
use super::{clearance, shown};
use crate::planning::{Approach, HandModel};

pub use crate::task_config::TaskConfig;
pub use record::{
    ApproachRecord, EstimateJudgement, EstimateRecord, NoObserver, TableEnd, TaskObserver,
    TimeBreakdown, TrialRecord,
};

use belief::Described;
use sightings::Spot;

/// The processes the task depends on, as the task sees them.
pub trait CellProcesses: Watch {
    /// Restart the perception process (after it died); returns when it is up.
    fn restart_perception(&mut self) -> anyhow::Result<()>;
    /// Fault injection: SIGKILL perception at the next opportunity if armed.
    fn maybe_kill_perception(&mut self, capture_index: u64);
    /// Why the task cannot go on whatever it does (a user's stop, the controller or the
    /// virtual cell gone), if so: restarting perception would not help.
    fn fatal(&mut self) -> Option<String> {
        None
    }
}

/// Why the trial stopped early.
#[derive(Debug)]
struct Failure(String);

impl From<WaitError> for Failure {
    fn from(e: WaitError) -> Self {
        Failure(e.to_string())
    }
}

type Step<T> = Result<T, Failure>;

/// Runs one trial until the table is empty or a step fails.
pub fn run_trial(
    link: &mut SupervisorLink,
    procs: &mut dyn CellProcesses,
    observer: &mut dyn TaskObserver,
    cfg: &TaskConfig,
) -> TrialRecord {
    let wall = Instant::now();
    let mut task = Task {
        link,
        procs,
        observer,
        cfg,
        rec: TrialRecord::default(),
        described: BTreeMap::new(),
        estimates: BTreeMap::new(),
        captures: 0,
        placed: BTreeMap::new(),
        spots: Vec::new(),
        unreadable_at: Vec::new(),
        felt: Vec::new(),
        standoff_watch: None,
        looked: Vec::new(),
        edges_seen: Vec::new(),
        edges_taken: false,
        replan: false,
        sights: Vec::new(),
        picked_boxes: Vec::new(),
        unshown_views: 0,
    };
    let result = task.run();
    let mut rec = std::mem::take(&mut task.rec);
    if let Err(Failure(why)) = result {
        rec.failure = Some(why);
    }
    // Leave the arm still whatever happened.
    let _ = task.link.stop();
    let _ = task
        .link
        .idle(Duration::from_millis(50), &mut super::link::NoWatch);
    rec.wall_time_s = wall.elapsed().as_secs_f64();
    rec.cell_time_s = rec.time.total_s();
    rec
}

struct Task<'a> {
    link: &'a mut SupervisorLink,
    procs: &'a mut dyn CellProcesses,
    observer: &'a mut dyn TaskObserver,
    cfg: &'a TaskConfig,
    rec: TrialRecord,
    described: BTreeMap<String, Described>,
    estimates: BTreeMap<String, ObjectEstimate>,
    captures: u64,
    /// What was dropped into each container, where it stands (robot frame).
    placed: BTreeMap<String, Vec<clearance::KnownBox>>,
    /// Marks of the current search seen but not (yet) read: something is there.
    spots: Vec<Spot>,
    /// Where the marks looked at and still unread are (robot frame): the last search's, and
    /// those kept from earlier ones ([`sightings::kept_spots`]).
    unreadable_at: Vec<Vector3<f64>>,
    /// Where a proximity sensor saw something no known object explains (robot frame):
    /// an object not known yet stands there.
    felt: Vec<Vector3<f64>>,
    /// The sensors (mask, trip distance) to watch on the way straight down to the standoff
    /// being gone to, when the hand points down.
    standoff_watch: Option<(u32, f64)>,
    /// Standoffs looked at before going down to them since the last pick.
    looked: Vec<Vector3<f64>>,
    /// The edge views taken that nothing picked since could have hidden a mark from.
    edges_seen: Vec<EdgeView>,
    /// Every edge view was taken (at the first search, or the first after perception
    /// restarted).
    edges_taken: bool,
    /// A look found an object not known: the plan is to be made again.
    replan: bool,
    /// Every image taken, for what they showed of the table ([`shown`]).
    sights: Vec<shown::Sight>,
    /// The boxes of the objects picked, in the order they were.
    picked_boxes: Vec<clearance::KnownBox>,
    /// Views taken so far to show what no image had.
    unshown_views: usize,
}

/// A watch that forwards to the processes.
struct ProcWatch<'p>(&'p mut dyn CellProcesses);

impl Watch for ProcWatch<'_> {
    fn check(&mut self) -> Option<String> {
        self.0.check()
    }
}

fn vec3(p: &shm_schema::Pose) -> Vector3<f64> {
    Vector3::from(p.translation_m)
}

fn arr(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

impl Task<'_> {
    fn run(&mut self) -> Step<()> {
        self.wait_ready()?;
        self.link
            .perception_command(PerceptionCommandKind::Reset, "")?;
        if !self.cfg.dry_run {
            let open = HandModel::paper_like().max_opening_m;
            self.gripper(open, "open the gripper")?;
        }
        // Nothing could be picked of what is known: search once more (measuring again from
        // closer views may free a candidate) before giving up.
        let mut stuck = false;
        for round in 0..self.cfg.tuning.max_rounds {
            self.rec.rounds = round + 1;
            // Search at every round: the object picked last may have hidden another one
            // (its marks, or the object itself, behind it), and the way down to a side
            // standoff is not watched by the sensors: what stands there must be known.
            self.search()?;
            self.absorb_perception();
            // Nothing known left: views that show what no image has, if the hand can take
            // any (an object whose marks face where no search view looks from).
            while self.estimates.is_empty()
                && self.search_unshown(self.cfg.tuning.unshown_min_marks)?
            {
                self.absorb_perception();
            }
            // Before the table is called clear, every view the hand can take that shows a
            // mark no image has: the end must say where the cell did not look.
            while self.estimates.is_empty() && self.search_unshown(1)? {
                self.absorb_perception();
            }
            if self.estimates.is_empty() {
                if !self.unreadable_at.is_empty() {
                    // Seen, never read, however closely looked at: not an object the cell
                    // knows. Reported, and the task ends (what counts is where the objects
                    // are, judged from the truth).
                    self.rec.unread_marks_at_end = self
                        .unreadable_at
                        .iter()
                        .map(|p| [p.x * 1e3, p.y * 1e3, p.z * 1e3])
                        .collect();
                }
                if self.cfg.dry_run {
                    self.rec.plan = Some("nothing known on the table: nothing to pick".into());
                }
                self.rec.end = Some(self.table_end());
                self.go_home()?;
                return Ok(());
            }
            let t = Instant::now();
            let scene = self.scene()?;
            let plan =
                crate::planning::plan(&scene).map_err(|e| Failure(format!("planning: {e}")))?;
            self.rec.time.planning_s += t.elapsed().as_secs_f64();
            if self.cfg.dry_run {
                self.rec.plan = Some(crate::planning::explain::explain(&plan));
                self.go_home()?;
                return Ok(());
            }
            if plan.pick_sequence.is_empty() {
                // Why, per object: the refusal of its first candidate (the others are in the
                // plan's explanation; one line each keeps the trial table readable).
                let why: Vec<String> = plan
                    .objects
                    .iter()
                    .map(|o| match o.refused.first() {
                        Some(r) => format!(
                            "{} ({}: {})",
                            o.name,
                            r.candidate_name,
                            crate::planning::explain::describe_refusal(&r.reason)
                        ),
                        None => o.name.clone(),
                    })
                    .collect();
                tracing::debug!("{}", crate::planning::explain::explain(&plan));
                return Err(Failure(format!(
                    "no collision-free grasp candidate for any of: {}",
                    why.join("; ")
                )));
            }
            // The planner's order first; an object none of whose candidates can be completed
            // now (each aborted, or no clear way to its standoff) waits for the next round,
            // when its neighbours may be gone.
            let mut picked = false;
            let mut replanned = false;
            let mut blocked = Vec::new();
            for &next in &plan.pick_sequence {
                let object = plan.objects[next].clone();
                let mut candidates: Vec<Approach> = object.chosen.iter().cloned().collect();
                candidates.extend(object.fallbacks.iter().cloned());
                self.record_estimate(&object.name);
                if self.pick(&object.name, &object.storage, &candidates)? {
                    picked = true;
                    break;
                }
                blocked.push(object.name.clone());
                if std::mem::take(&mut self.replan) {
                    replanned = true;
                    break;
                }
            }
            if !picked && replanned {
                // A look found an object not known: plan again with it.
                continue;
            }
            if !picked && !stuck {
                stuck = true;
                continue;
            }
            stuck = false;
            if !picked {
                return Err(Failure(format!(
                    "no grasp candidate of {blocked:?} could be completed (each aborted or had no clear way to its standoff)"
                )));
            }
        }
        Err(Failure(format!(
            "the table was not empty after {} rounds",
            self.cfg.tuning.max_rounds
        )))
    }
}
