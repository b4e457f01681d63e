//! The task sequence of one trial (the paper's §4): search the table from fixed viewpoints;
//! centre on every mark seen and measure it repeatedly; let perception fuse; plan the
//! conveyance order and the grasp; approach fingertips-first, and on a sensor trip back off
//! and try the next candidate; grasp; convey to the container the payload names; release;
//! search again until the table is empty.
//!
//! Every step has a deadline and ends with a reason. A process that dies (`CellWatch`)
//! interrupts the wait it happens in; the arm is stopped first, then the step is retried
//! after the process was restarted (perception) or the trial fails with that reason.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use nalgebra::{Matrix6, Point3, UnitQuaternion, Vector3};
use serde::Serialize;
use shm_schema::{
    AbortCause, ControllerMode, FrameReport, GripperObjectStatus, MotionKind, ObjectEstimate,
    PerceptionCommandKind, RefusalCode,
};

use perception::geometry::look_at;

use super::drops::{Bin, Drop as DropPlace, container_walls, drop_candidates};
use super::link::{self, Outcome, SupervisorLink, WaitError, Watch, request};
use super::views::{
    EdgeView, UNKNOWN_TOP_M, edge_views, fingers_up, in_free_space, raise_view, search_views,
    table_centre, turned_view, views_around, views_of,
};
use super::{candidates, clearance, shown};
use crate::planning::frames::{Transform, shm_pose_from_transform, transform_from_shm_pose};
use crate::planning::{Approach, BoxShape, HandModel, KnownObject, Scene, Table, Workspace};

pub use crate::task_config::TaskConfig;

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
    /// Controller faults not of the request's doing (watchdogs on a starved machine) that
    /// were acknowledged and the request sent again.
    pub recoveries: Vec<String>,
    /// A dry run's plan, as `cell plan` explains it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plan: Option<String>,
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

/// A description of an object, from its payload.
#[derive(Debug, Clone)]
struct Described {
    storage: String,
    shape: perception::description::BoxShape,
    grasps: Vec<perception::Pose>,
    /// The marks read so far: index, centre in the object frame.
    marks: Vec<(u8, Vector3<f64>)>,
}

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
        unreadable: 0,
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
    /// Centring views of the last search that saw a mark but read none.
    unreadable: usize,
    /// What was dropped into each container, where it stands (robot frame).
    placed: BTreeMap<String, Vec<clearance::KnownBox>>,
    /// Marks of the current search seen but not (yet) read: something is there.
    spots: Vec<Spot>,
    /// Where the marks of the last search that stayed unread are (robot frame).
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
        for round in 0..self.cfg.max_rounds {
            self.rec.rounds = round + 1;
            // Search at every round: the object picked last may have hidden another one
            // (its marks, or the object itself, behind it), and the way down to a side
            // standoff is not watched by the sensors: what stands there must be known.
            self.search(SEARCH_ELEVATION_DEG)?;
            self.absorb_perception();
            // Nothing known left: views that show what no image has, if the hand can take
            // any (an object whose marks face where no search view looks from).
            while self.estimates.is_empty() && self.search_unshown()? {
                self.absorb_perception();
            }
            if self.estimates.is_empty() {
                if self.unreadable > 0 {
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
            self.cfg.max_rounds
        )))
    }

    fn wait_ready(&mut self) -> Step<()> {
        let procs = &mut *self.procs;
        let ok = self
            .link
            .wait_state(Duration::from_secs(15), &mut ProcWatch(procs), |s| {
                s.gripper.ready == 1
                    && ControllerMode::from_raw(s.mode) == Some(ControllerMode::Holding)
                    && s.arm_report_ns > 0
            })?;
        if !ok {
            return Err(Failure(
                "the controller did not report holding with a ready gripper within 15 s".into(),
            ));
        }
        Ok(())
    }

    /// Cell time of a step that took `wall` (the virtual cell runs scaled).
    fn cell_s(&self, wall: Duration) -> f64 {
        wall.as_secs_f64() * self.cfg.time_scale
    }

    /// Cell time of a step of the arm's that took `wall`, from `moved_before` (the link's
    /// [`SupervisorLink::moved_cell_s`] when it began): the arm's motion for as long as the
    /// controller's generator ran it, and the rest of the step (requests and replies going
    /// between processes: milliseconds, on a real cell too) as the wall time it took.
    /// Scaling the whole step would count every millisecond of latency in the virtual cell
    /// as the time scale's worth (0.2 s at the default 200) — as much again as the motion,
    /// for a short move at 500 mm/s.
    fn arm_step_cell_s(&self, wall: Duration, moved_before: f64) -> f64 {
        step_cell_s(
            wall,
            self.link.moved_cell_s - moved_before,
            self.cfg.time_scale,
        )
    }

    fn motion_timeout(&self, distance_m: f64, speed_m_s: f64) -> Duration {
        let cell = distance_m / speed_m_s.max(1e-3) * 2.0 + 3.0;
        Duration::from_secs_f64(cell / self.cfg.time_scale + 3.0)
    }

    fn hand_pose(&self) -> Option<Transform> {
        self.link
            .last_state
            .as_ref()
            .and_then(|s| transform_from_shm_pose(&s.measured_tcp))
    }

    /// One MoveTo, the time charged to `search` or motion.
    fn move_to(&mut self, target: &Transform, search: bool, what: &str) -> Step<()> {
        let from = self.hand_pose().unwrap_or(*target);
        let d = (target.translation.vector - from.translation.vector).norm()
            + 0.2 * from.rotation.angle_to(&target.rotation);
        tracing::debug!(
            "{what}: move to {:?} rpy {:?}",
            target.translation.vector.as_slice(),
            target.rotation.euler_angles()
        );
        let mut req = request(MotionKind::MoveTo, shm_pose_from_transform(target));
        req.speed_m_s = self.cfg.speed_m_s;
        let t = Instant::now();
        let moved_before = self.link.moved_cell_s;
        let timeout = self.motion_timeout(d, self.cfg.speed_m_s);
        let outcome = self.execute_recovering(req, timeout, what);
        let cell = self.arm_step_cell_s(t.elapsed(), moved_before);
        tracing::debug!(
            "timing: {what}: {cell:.2} s cell for {:.0} mm, {:.0}°",
            (target.translation.vector - from.translation.vector).norm() * 1e3,
            from.rotation.angle_to(&target.rotation).to_degrees()
        );
        if search {
            self.rec.time.search_and_measurement_s += cell;
        } else {
            self.rec.time.motion_s += cell;
        }
        match outcome? {
            Outcome::Done => Ok(()),
            other => Err(Failure(format!("{what}: {other:?}"))),
        }
    }

    /// Executes a move or gripper request; when the controller went to a fault that is not
    /// the request's doing (the arm's or the gripper's watchdog on a starved machine: a
    /// stale stream, a late Modbus answer), acknowledges it and sends the request again
    /// (the arm stopped on the checked way, and goes on along it). Each recovery is
    /// recorded; a trial gives up after [`MAX_RECOVERIES`].
    fn execute_recovering(
        &mut self,
        req: shm_schema::MotionRequest,
        timeout: Duration,
        what: &str,
    ) -> Result<Outcome, WaitError> {
        loop {
            let procs = &mut *self.procs;
            let outcome = self.link.execute(req, timeout, &mut ProcWatch(procs))?;
            self.observer.step(what);
            let why = match recovery_of(&outcome) {
                Recovery::None => return Ok(outcome),
                Recovery::Now(why) => why,
                Recovery::AfterFault(c) => {
                    // The abort event can come before the state that says why: wait for it.
                    let procs = &mut *self.procs;
                    let latched = self.link.wait_state(
                        Duration::from_millis(50),
                        &mut ProcWatch(procs),
                        |s| ControllerMode::from_raw(s.mode) == Some(ControllerMode::Fault),
                    )?;
                    match (&self.link.last_state, latched) {
                        (Some(s), true) => format!("{c:?}: {}", link::fault_description(s)),
                        _ => format!("{c:?}"),
                    }
                }
            };
            if self.rec.recoveries.len() >= MAX_RECOVERIES {
                return Ok(outcome);
            }
            tracing::warn!("{what}: {why}; reset and again");
            self.rec.recoveries.push(format!("{what}: {why}"));
            // The waits are wall time, each millisecond 0.2 s of the cell's (at the default
            // scale): the arm brakes to a stop in well under a second of cell time; the
            // reset is asked again while it is refused (the arm not still yet).
            for _ in 0..50 {
                let procs = &mut *self.procs;
                self.link
                    .idle(Duration::from_millis(10), &mut ProcWatch(procs))?;
                let procs = &mut *self.procs;
                if !matches!(self.link.reset(&mut ProcWatch(procs))?, Outcome::Done) {
                    continue;
                }
                let procs = &mut *self.procs;
                if self
                    .link
                    .wait_state(Duration::from_millis(500), &mut ProcWatch(procs), |s| {
                        ControllerMode::from_raw(s.mode) == Some(ControllerMode::Holding)
                            && (s.gripper.ready == 1 || s.gripper.present == 0)
                    })?
                {
                    break;
                }
            }
            // Fresh feedback of an arm that holds still before the request goes again (it
            // is planned from where the arm is): two readings 10 ms apart (2 s of cell time
            // at the default scale, ten feedback periods) within 0.1 mm.
            let mut last: Option<Transform> = None;
            for _ in 0..100 {
                let procs = &mut *self.procs;
                self.link
                    .idle(Duration::from_millis(10), &mut ProcWatch(procs))?;
                let here = self.hand_pose();
                if let (Some(a), Some(b)) = (last, here)
                    && (a.translation.vector - b.translation.vector).norm() < 1e-4
                {
                    break;
                }
                last = here;
            }
        }
    }

    /// The jaw opening the controller reports (the hand's largest when none).
    fn opening(&self) -> f64 {
        self.link
            .last_state
            .as_ref()
            .map_or(HandModel::paper_like().max_opening_m, |s| {
                s.gripper.opening_m
            })
    }

    /// How [`Self::route`] plans a way of kind `how`.
    fn route_spec(&self, how: Way) -> clearance::RouteSpec {
        clearance::RouteSpec {
            safe_z_m: self.cfg.safe_z_m,
            min_turn_z_m: MIN_TURN_HAND_Z_M,
            margins: match how {
                Way::ToStandoff => clearance::Margins {
                    way_m: CLEARANCE_M,
                    end_m: 0.0,
                    end_zone_m: STANDOFF_END_ZONE_M,
                    step_m: ROUTE_STEP_M,
                },
                Way::Down => clearance::Margins::uniform(CLEARANCE_M, ROUTE_STEP_M),
            },
            sideways: matches!(how, Way::ToStandoff),
        }
    }

    /// The way [`Self::go`] would take from `from` to `target` for what moves (`moving`),
    /// clear of `obstacles` (a pure computation: nothing moves); `None` when there is none.
    fn route(
        &mut self,
        from: &Transform,
        target: &Transform,
        moving: &clearance::Moving,
        obstacles: &[clearance::KnownBox],
        how: Way,
    ) -> Option<Vec<Transform>> {
        if !in_workspace(target) {
            return None;
        }
        let spec = self.route_spec(how);
        let link = &mut self.link;
        // Straight there when all that moves stays over what may stand on the table unseen
        // and clear of what is known (no need to go up to the safe height and down again).
        let table = &self.cfg.table;
        if how == Way::Down && straight_over_unknown(moving, from, target, obstacles, table) {
            Some(vec![*target])
        } else if how == Way::Down
            && let Some(r) = low_ways(from, target, table, self.cfg.safe_z_m)
                .into_iter()
                .find(|r| {
                    r.iter().all(in_workspace)
                        && way_over_unknown(moving, from, r, obstacles, table)
                })
        {
            Some(r)
        } else {
            clearance::plan_route(moving, from, target, obstacles, &spec, &mut || {
                let _ = link.tick();
            })
        }
        .filter(|r| r.iter().all(in_workspace))
    }

    /// Goes to `target` along a way [`clearance::plan_route`] found clear of `obstacles`
    /// for what moves (`moving`). `Ok(false)` when there is none (nothing moved).
    fn go(
        &mut self,
        target: &Transform,
        moving: &clearance::Moving,
        obstacles: &[clearance::KnownBox],
        how: Way,
        search: bool,
        what: &str,
    ) -> Step<bool> {
        let Some(now) = self.hand_pose() else {
            return Err(Failure("no controller state".into()));
        };
        if !in_workspace(target) {
            tracing::debug!(
                "{what}: {:?} is outside the controller's workspace",
                target.translation.vector.as_slice()
            );
            return Ok(false);
        }
        let spec = self.route_spec(how);
        let route = self.route(&now, target, moving, obstacles, how);
        let Some(route) = route else {
            // Say what is in the way straight down.
            let mut over = *target;
            over.translation.z = self.cfg.safe_z_m.max(target.translation.z);
            let blocking: Vec<String> = obstacles
                .iter()
                .filter(|o| {
                    !clearance::path_clear_moving(
                        moving,
                        &over,
                        target,
                        std::slice::from_ref(*o),
                        &clearance::Margins::uniform(spec.margins.end_m, ROUTE_STEP_M),
                    )
                })
                .map(|o| {
                    let (lo, hi) = o.bounds();
                    format!("box {:.3?}–{:.3?}", lo.as_slice(), hi.as_slice())
                })
                .collect();
            tracing::debug!(
                "{what}: no clear way to {:?} (from {:?}); straight down meets {blocking:?}",
                target.translation.vector.as_slice(),
                now.translation.vector.as_slice()
            );
            return Ok(false);
        };
        let watch = self
            .standoff_watch
            .filter(|_| matches!(how, Way::ToStandoff));
        let mut from = now;
        for (k, p) in route.iter().enumerate() {
            let last = k + 1 == route.len();
            if let Some((mask, trip)) = watch
                && last
                && watched_leg(&from, p)
            {
                // Down to a standoff below what may stand on the table unseen: the last
                // part watched by the fingertip sensors, which look down along the way.
                // A slide in to a side standoff along its approach: watched all the way.
                if watched_descent(&from, p) {
                    let mut high = *p;
                    high.translation.z = (UNKNOWN_TOP_M + trip + DESCENT_WATCH_EXTRA_M)
                        .min(from.translation.z)
                        .max(p.translation.z);
                    if high.translation.z < from.translation.z - 0.005 {
                        self.move_to(&high, search, what)?;
                    }
                }
                if !self.descend_watched(&from, p, mask, trip, what)? {
                    return Ok(false);
                }
                continue;
            }
            self.move_to(p, search, what)?;
            from = *p;
        }
        Ok(true)
    }

    /// The hand from where it is straight to `target` along its approach axis (down, or in
    /// to a side standoff) watching the sensors of `mask`
    /// (trip at `trip_m`). A sensor that sees a known object is left out and the way goes
    /// on; one that sees something no known object explains stops it: that place is
    /// recorded in [`Self::felt`], the hand goes back up to `back` and `Ok(false)`.
    fn descend_watched(
        &mut self,
        back: &Transform,
        target: &Transform,
        mut mask: u32,
        trip_m: f64,
        what: &str,
    ) -> Step<bool> {
        let hand = HandModel::paper_like();
        let opening = self.opening();
        for _ in 0..8 {
            // What the sensors see before it starts (the controller refuses to start with
            // a watched one under the trip distance).
            let Some(here) = self.hand_pose() else {
                return Err(Failure("no controller state".into()));
            };
            let mut unknown = None;
            if let Some(st) = &self.link.last_state {
                for i in 0..(st.sensor_count as usize).min(st.sensors.len()) {
                    let d = f64::from(st.sensors[i].distance_m);
                    if mask & (1 << i) != 0 && d < trip_m + STANDOFF_SENSOR_MARGIN_M {
                        match felt_point(&hand, opening, &here, i, d) {
                            Some(p) if !self.explained(&p) => unknown = Some(p),
                            _ => mask &= !(1 << i),
                        }
                    }
                }
            }
            if unknown.is_none() && mask != 0 {
                let mut req = request(MotionKind::Approach, shm_pose_from_transform(target));
                req.speed_m_s = DESCENT_WATCH_SPEED_M_S;
                req.watched_sensors = mask;
                req.trip_distance_m = trip_m;
                let d = (target.translation.vector - here.translation.vector).norm();
                let t = Instant::now();
                let moved_before = self.link.moved_cell_s;
                let timeout = self.motion_timeout(d, DESCENT_WATCH_SPEED_M_S);
                let outcome = self.execute_recovering(req, timeout, what);
                self.rec.time.motion_s += self.arm_step_cell_s(t.elapsed(), moved_before);
                match outcome? {
                    Outcome::Done => return Ok(true),
                    Outcome::Aborted {
                        cause: Some(AbortCause::Proximity),
                        sensor,
                        distance_m,
                        tcp,
                    } => {
                        let procs = &mut *self.procs;
                        match self.link.reset(&mut ProcWatch(procs))? {
                            Outcome::Done => {}
                            other => {
                                return Err(Failure(format!("reset after a trip: {other:?}")));
                            }
                        }
                        let at = transform_from_shm_pose(&tcp).unwrap_or(here);
                        match felt_point(&hand, opening, &at, sensor as usize, distance_m) {
                            Some(p) if !self.explained(&p) => unknown = Some(p),
                            _ => {
                                mask &= !(1u32 << sensor.min(31));
                                continue;
                            }
                        }
                    }
                    other => return Err(Failure(format!("{what}: {other:?}"))),
                }
            }
            if let Some(p) = unknown {
                tracing::debug!(
                    "{what}: a sensor sees something not known at {:?}",
                    p.as_slice()
                );
                self.feel(p);
            }
            // Back the way it came.
            self.move_to(back, false, "back up")?;
            return Ok(false);
        }
        self.move_to(back, false, "back up")?;
        Ok(false)
    }

    /// Records a place a sensor saw something not known at.
    fn feel(&mut self, p: Vector3<f64>) {
        if !self.felt.iter().any(|q| (q - p).norm() < FELT_MERGE_M) {
            self.felt.push(p);
        }
    }

    /// Is `p` on or near a known object, a container or what stands in one?
    fn explained(&self, p: &Vector3<f64>) -> bool {
        self.explained_but(p, "")
    }

    /// [`Self::explained`] by anything but the object `except`.
    fn explained_but(&self, p: &Vector3<f64>, except: &str) -> bool {
        let others: BTreeMap<String, ObjectEstimate> = self
            .estimates
            .iter()
            .filter(|(n, _)| n.as_str() != except)
            .map(|(n, e)| (n.clone(), *e))
            .collect();
        self.boxes_of(&others)
            .iter()
            .chain(self.container_boxes().iter())
            .any(|b| {
                let q =
                    (b.robot_from_object.inverse() * Point3::from(*p)).coords - b.shape.center_m;
                (0..3).all(|k| q[k].abs() <= b.shape.half_extents_m[k] + FELT_EXPLAIN_MARGIN_M)
            })
            || p.z < FELT_EXPLAIN_MARGIN_M
    }

    /// Up to the safe height, across, down, every leg checked against the known boxes with
    /// the jaw at `opening_m`. `Ok(false)` when no way is clear (nothing moved).
    fn transit_checked(
        &mut self,
        target: &Transform,
        opening_m: f64,
        search: bool,
        what: &str,
    ) -> Step<bool> {
        let obstacles = self.known_boxes();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), opening_m);
        self.go(target, &moving, &obstacles, Way::Down, search, what)
    }

    /// Straight up to the safe height (a retreat: the way it came in was clear, and what is
    /// known stands on the table). Checked, and said so in the log when not clear.
    fn rise(&mut self, moving: &clearance::Moving, what: &str) -> Step<()> {
        let Some(now) = self.hand_pose() else {
            return Err(Failure("no controller state".into()));
        };
        if now.translation.z >= self.cfg.safe_z_m - 0.01 {
            return Ok(());
        }
        let mut up = now;
        up.translation.z = self.cfg.safe_z_m;
        let obstacles = self.known_boxes();
        if clearance::pose_clear(moving, &now, &obstacles, 0.0)
            && !clearance::path_clear_moving(
                moving,
                &now,
                &up,
                &obstacles,
                &clearance::Margins::uniform(0.0, ROUTE_STEP_M),
            )
        {
            tracing::warn!("{what}: the way straight up is not clear of what is known");
        }
        self.move_to(&up, false, what)
    }

    /// The boxes of every object perception has an estimate of, the containers' walls and
    /// floors and what was dropped into them.
    fn known_boxes(&self) -> Vec<clearance::KnownBox> {
        self.known_boxes_except(&Vector3::repeat(f64::INFINITY))
    }

    /// The containers: floor and walls, and what stands in them.
    fn container_boxes(&self) -> Vec<clearance::KnownBox> {
        let mut boxes = Vec::new();
        for (name, rim) in &self.cfg.containers {
            boxes.extend(container_walls(
                rim,
                self.cfg.container_half_m,
                self.cfg.container_depth_m,
                self.cfg.container_wall_m,
            ));
            if let Some(placed) = self.placed.get(name) {
                boxes.extend(placed.iter().copied());
            }
        }
        boxes
    }

    /// Is the unread mark seen along `spot`'s line of sight a mark of an object known
    /// already to within [`PRECISE_SIGMA_M`] and [`PRECISE_SIGMA_RAD`], one read before
    /// (its centre, where the estimate puts it, within [`KNOWN_MARK_RAY_M`] of the line)?
    fn known_mark_seen(&self, spot: &Spot) -> bool {
        self.estimates
            .iter()
            .filter(|(_, e)| precise(&e.covariance))
            .any(|(name, e)| {
                let (Some(d), Some(pose)) = (
                    self.described.get(name),
                    transform_from_shm_pose(&e.robot_from_object),
                ) else {
                    return false;
                };
                d.marks
                    .iter()
                    .any(|(_, c)| spot.passes_near(&(pose * Point3::from(*c)).coords))
            })
    }

    /// Does the line of sight of the unread spot at `point` meet a known object where its
    /// mark can be?
    fn spot_explained(&self, point: &Vector3<f64>) -> bool {
        let objects = self.object_boxes();
        self.spots
            .iter()
            .filter(|s| (s.point - point).norm() < 1e-9)
            .any(|s| objects.iter().any(|o| s.explained_by(o)))
    }

    /// [`Self::known_boxes`] without the unread spots near `spot` (the object looked at:
    /// its other marks are seen there too).
    fn known_boxes_except(&self, spot: &Vector3<f64>) -> Vec<clearance::KnownBox> {
        let mut boxes = self.container_boxes();
        let objects = self.object_boxes();
        // An unread mark: an unknown object around it, standing on the table — unless its
        // line of sight meets an object that is known where the mark can be (a mark of it
        // that did not read: what is known is opaque, the mark is on it).
        boxes.extend(
            self.spots
                .iter()
                .filter(|s| {
                    (s.point - spot).norm() > LOOKED_AT_RADIUS_M
                        && !objects.iter().any(|o| s.explained_by(o))
                })
                .map(|s| s.point)
                .map(|p| {
                    let top = (p.z + SPOT_HALF_M * 2.0).max(0.01);
                    clearance::KnownBox {
                        robot_from_object: Transform::translation(p.x, p.y, 0.0),
                        shape: BoxShape {
                            center_m: Vector3::new(0.0, 0.0, top / 2.0),
                            half_extents_m: Vector3::new(SPOT_HALF_M, SPOT_HALF_M, top / 2.0),
                        },
                    }
                }),
        );
        // Where a sensor saw something not known: an unknown object, as tall as any may be.
        boxes.extend(self.felt.iter().filter(|p| !self.explained(p)).map(|p| {
            clearance::KnownBox {
                robot_from_object: Transform::translation(p.x, p.y, 0.0),
                shape: BoxShape {
                    center_m: Vector3::new(0.0, 0.0, UNKNOWN_TOP_M / 2.0),
                    half_extents_m: Vector3::new(SPOT_HALF_M, SPOT_HALF_M, UNKNOWN_TOP_M / 2.0),
                },
            }
        }));
        boxes.extend(objects);
        boxes
    }

    /// The boxes of every object perception has an estimate of.
    fn object_boxes(&self) -> Vec<clearance::KnownBox> {
        self.boxes_of(&self.estimates)
    }

    /// The boxes of `estimates`.
    fn boxes_of(&self, estimates: &BTreeMap<String, ObjectEstimate>) -> Vec<clearance::KnownBox> {
        (estimates.iter())
            .filter_map(|(name, e)| self.box_of(name, e))
            .collect()
    }

    /// The box of object `name` where `e` puts it (its description's shape).
    fn box_of(&self, name: &str, e: &ObjectEstimate) -> Option<clearance::KnownBox> {
        let d = self.described.get(name)?;
        let pose = transform_from_shm_pose(&e.robot_from_object)?;
        Some(clearance::KnownBox {
            robot_from_object: pose,
            shape: candidates::box_of(&d.shape),
        })
    }

    fn gripper(&mut self, opening_m: f64, what: &str) -> Step<GripperObjectStatus> {
        let mut req = request(MotionKind::Gripper, shm_schema::Pose::IDENTITY);
        req.jaw_opening_m = opening_m;
        req.speed_m_s = JAW_SPEED_M_S;
        let opening = |link: &SupervisorLink| link.last_state.map(|s| s.gripper.opening_m);
        let before = opening(self.link);
        let t = Instant::now();
        let outcome = self.execute_recovering(req, Duration::from_secs(10), what)?;
        // The jaws' travel at their speed, and the rest of the step as the wall time it
        // took, as for the arm: the gripper's status is polled every 10 ms of wall time, 2 s
        // of cell time at scale 200, and scaling the whole step counted that wait too.
        let cell = match (before, opening(self.link)) {
            (Some(a), Some(b)) => step_cell_s(
                t.elapsed(),
                (b - a).abs() / JAW_SPEED_M_S,
                self.cfg.time_scale,
            ),
            _ => self.cell_s(t.elapsed()),
        };
        self.rec.time.motion_s += cell;
        tracing::debug!("timing: {what}: {cell:.2} s cell");
        match outcome {
            Outcome::Done => Ok(self
                .link
                .gripper_object()
                .unwrap_or(GripperObjectStatus::AtPosition)),
            other => Err(Failure(format!("{what}: {other:?}"))),
        }
    }

    /// Home, at the end: the checked way, else straight up and across over everything
    /// (home is above the safe height).
    fn go_home(&mut self) -> Step<()> {
        let home = self.cfg.home;
        let opening = self.opening();
        if self.transit_checked(&home, opening, false, "return home")? {
            return Ok(());
        }
        let moving = clearance::Moving::hand(&HandModel::paper_like(), opening);
        self.rise(&moving, "return home")?;
        if home.translation.z < self.cfg.safe_z_m {
            return Err(Failure("return home: no clear way to the target".into()));
        }
        self.move_to(&home, false, "return home")
    }

    /// Puts the camera at `robot_from_camera` (through the hand-eye calibration) if the way
    /// there is clear of the known objects; `Ok(false)` when it is not.
    fn camera_to(&mut self, robot_from_camera: &Transform) -> Step<bool> {
        let hand = robot_from_camera * self.cfg.hand_from_camera.inverse();
        let opening = self
            .link
            .last_state
            .as_ref()
            .map_or(HandModel::paper_like().max_opening_m, |s| {
                s.gripper.opening_m
            });
        if !clearance::hand_clear(
            &HandModel::paper_like(),
            opening,
            &hand,
            &self.known_boxes(),
            CLEARANCE_M,
        ) {
            return Ok(false);
        }
        self.transit_checked(&hand, opening, true, "move the camera")
    }

    /// A capture at the current pose; a perception crash is survived by restarting it and
    /// capturing again (its fused state is lost: the search starts over).
    fn capture(&mut self, frames: u32, zoom: f64) -> Step<Vec<FrameReport>> {
        for attempt in 0..3 {
            self.captures += 1;
            self.procs.maybe_kill_perception(self.captures);
            let timeout = Duration::from_secs(3 + u64::from(frames));
            let procs = &mut *self.procs;
            match self
                .link
                .capture(frames, zoom, timeout, &mut ProcWatch(procs))
            {
                Ok(reports) if !reports.is_empty() => {
                    self.rec.frames += reports.len() as u64;
                    tracing::debug!("timing: capture {} frames at zoom {zoom}", reports.len());
                    for r in &reports {
                        if let Some(robot_from_camera) =
                            transform_from_shm_pose(&r.robot_from_camera)
                        {
                            self.sights.push(shown::Sight {
                                robot_from_camera,
                                zoom: r.zoom,
                                picks_before: self.picked_boxes.len(),
                            });
                        }
                        let read = r.read_ns as f64 * 1e-9;
                        let qr = (r.qr_ns as f64 * 1e-9).min(read);
                        self.rec.time.search_and_measurement_s +=
                            self.cfg.frame_time_s + (read - qr);
                        self.rec.time.qr_reading_s += qr;
                    }
                    return Ok(reports);
                }
                Ok(_) => {
                    if let Some(why) = self.procs.check() {
                        self.recover_perception(&why)?;
                    } else if attempt == 2 {
                        return Err(Failure("no frame report within the timeout".into()));
                    }
                }
                Err(WaitError::Interrupted(why)) => self.recover_perception(&why)?,
                Err(e) => return Err(e.into()),
            }
        }
        Err(Failure("capture failed three times".into()))
    }

    fn recover_perception(&mut self, why: &str) -> Step<()> {
        if let Some(fatal) = self.procs.fatal() {
            self.link.stop()?;
            return Err(Failure(fatal));
        }
        tracing::warn!("{why}: restarting perception");
        self.link.stop()?;
        // Nothing moves while perception is down: wait for the arm to hold still, and
        // record what the controller said.
        let still =
            self.link
                .wait_state(Duration::from_secs(2), &mut super::link::NoWatch, |s| {
                    ControllerMode::from_raw(s.mode) == Some(ControllerMode::Holding)
                })?;
        let mode = self
            .link
            .last_state
            .as_ref()
            .and_then(|s| ControllerMode::from_raw(s.mode));
        self.rec
            .arm_during_perception_restart
            .push(format!("{mode:?}"));
        if !still {
            return Err(Failure(format!(
                "{why}; the arm did not come to a hold ({mode:?})"
            )));
        }
        self.procs
            .restart_perception()
            .map_err(|e| Failure(format!("{why}; restarting perception failed: {e:#}")))?;
        self.rec.perception_restarts += 1;
        // Its fusion state is gone: what it knew must be measured again.
        self.estimates.clear();
        self.edges_seen.clear();
        self.edges_taken = false;
        self.link.object_inbox.clear();
        if self.rec.perception_restarts > MAX_PERCEPTION_RESTARTS {
            return Err(Failure(format!(
                "{why}: perception restarted {} times in one trial",
                self.rec.perception_restarts
            )));
        }
        Ok(())
    }

    /// The point the search views look at.
    fn table_centre(&self) -> Vector3<f64> {
        table_centre(&self.cfg.table)
    }

    /// The edge views ([`edge_views`]) the hand can take, but those looked from since the
    /// last pick in their field.
    fn edge_views_due(&self) -> Vec<EdgeView> {
        let table = &self.cfg.table;
        let inv = self.cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        // Beside the table stand the containers: a low view there must keep the hand off
        // them too, or its move is refused and the view lost.
        let containers = self.container_boxes();
        edge_views(table, &|c| {
            let hand = c * inv;
            in_free_space(table, moving.corners_at(&hand))
                && clearance::pose_clear(&moving, &hand, &containers, CLEARANCE_M)
        })
        .into_iter()
        .filter(|e| !self.edges_seen.iter().any(|p| p.same_as(e)))
        .collect()
    }

    /// Search: every viewpoint, then centre on and measure every mark seen.
    fn search(&mut self, elevation_deg: f64) -> Step<()> {
        self.search_at(elevation_deg, Looks::Table)
    }

    /// [`Self::search`], or only the views of a place (a look before the hand goes down
    /// there) or the views given, keeping what the last search found.
    fn search_at(&mut self, elevation_deg: f64, looks: Looks) -> Step<()> {
        tracing::debug!("timing: search at {elevation_deg}° ({looks:?})");
        let kind = match &looks {
            Looks::Table => "table",
            Looks::Around(_) => "around",
            Looks::Views(_) => "chosen views",
        };
        let spent_before = self.rec.time.search_and_measurement_s;
        let frames_before = self.rec.frames;
        let whole_table = matches!(looks, Looks::Table);
        let restarts = self.rec.perception_restarts;
        // Objects measured in an earlier search (they stand where they stood) need no more
        // looks; a search after a pick is for what it may have uncovered.
        let known_before: Vec<String> = self.estimates.keys().cloned().collect();
        let hand_lowest_z = self.hand_lowest_z();
        let mut views: Vec<Transform> = Vec::new();
        let mut edges_looked: Vec<EdgeView> = Vec::new();
        if let Looks::Around(p) = looks {
            let c = Vector3::new(p.x, p.y, p.z.min(0.1));
            views.extend(
                views_of(&p, elevation_deg)
                    .iter()
                    .map(|v| raise_view(v, &c, &hand_lowest_z)),
            );
        } else if let Looks::Views(given) = looks {
            views = given;
        } else {
            self.unreadable = 0;
            self.unreadable_at.clear();
            self.spots.clear();
            views.extend(
                search_views(&self.cfg.table, elevation_deg)
                    .iter()
                    .map(|v| raise_view(v, &self.table_centre(), &hand_lowest_z)),
            );
            // The views from the table's centre look steeply down at the strips along its
            // edges (raised over the unknown top there): a mark there facing out of the
            // table is too oblique. Low views from the free space beside the edges look at
            // them: all of them at the first search. Those where something was picked since
            // (it may have hidden a mark there) are looked from again only where they show
            // what no image has since, among the views chosen once nothing known is left
            // ([`Self::search_unshown`]): taking them all again cost 15–30 s a trial.
            if !self.edges_taken {
                for e in self.edge_views_due() {
                    views.push(e.robot_from_camera);
                    edges_looked.push(e);
                }
            }
        }
        // And of every place a sensor saw something not known.
        let felt: Vec<Vector3<f64>> = (self.felt.iter().copied())
            .filter(|p| !self.explained(p))
            .collect();
        self.felt = felt;
        for f in self.felt.iter().filter(|_| whole_table) {
            let c = Vector3::new(f.x, f.y, f.z.min(0.1));
            views.extend(
                views_of(f, elevation_deg)
                    .iter()
                    .map(|v| raise_view(v, &c, &hand_lowest_z)),
            );
        }
        // Visited in the order of the shortest tour from where the hand is.
        let views: Vec<Transform> = match self.hand_pose() {
            Some(now) => {
                let inv = self.cfg.hand_from_camera.inverse();
                let hands: Vec<Transform> = views.iter().map(|v| v * inv).collect();
                shortest_tour(&now, &hands)
                    .into_iter()
                    .map(|k| views[k])
                    .collect()
            }
            None => views,
        };
        let mut targets: Vec<Target> = Vec::new();
        for view in &views {
            if !self.camera_to(view)? {
                continue;
            }
            let reports = self.capture(1, 1.0)?;
            self.absorb_perception();
            for r in &reports {
                let seen = &r.sightings[..(r.sightings_len as usize).min(r.sightings.len())];
                tracing::debug!(
                    "search view at {:?}: {:?}",
                    view.translation.vector.as_slice(),
                    seen.iter()
                        .map(|s| if s.read == 1 {
                            format!("{} #{}", s.object_name.as_str(), s.mark_index)
                        } else {
                            format!("unread at {:?} ({})", s.centre_px, s.reason.as_str())
                        })
                        .collect::<Vec<_>>()
                );
            }
            let mut found = Vec::new();
            let mut spots = std::mem::take(&mut self.spots);
            for r in &reports {
                let in_bin = |p: &Vector3<f64>| self.in_container(p);
                let on_table = |p: &Vector3<f64>| over_table(&self.cfg.table, p);
                collect_targets(
                    r,
                    &self.cfg.camera,
                    &self.cfg.table_marks_m,
                    &in_bin,
                    &on_table,
                    &mut found,
                    &mut spots,
                );
            }
            self.spots = spots;
            // What lies in a container was conveyed already.
            let in_bin = |p: &Vector3<f64>| self.in_container(p);
            targets.extend(found.into_iter().filter(|t| !in_bin(&t.point)));
            let spots = std::mem::take(&mut self.spots);
            self.spots = spots
                .into_iter()
                .filter(|p| !self.in_container(&p.point))
                .collect();
        }
        // An unread mark seen from two views is where their lines of sight meet (its depth
        // from its size is rough: a mark cut off at the image's edge, or seen obliquely,
        // looks small and far).
        let moved = triangulate(&mut targets);
        for s in &mut self.spots {
            if let Some((_, to)) = moved
                .iter()
                .find(|(from, _)| (from - s.point).norm() < 1e-9)
            {
                s.point = *to;
                s.depth_m = (to - s.eye).norm();
            }
        }
        // Centre on each target, merging duplicates; the read ones first (the objects they
        // fuse explain unread marks of theirs).
        targets.sort_by_key(|t| t.object.is_none());
        for (name, e) in &self.estimates {
            let c = &e.covariance;
            tracing::debug!(
                "estimate of {name}: σ {:.3?} mm, {:.3?}°",
                (0..3).map(|k| c[k * 7].sqrt() * 1e3).collect::<Vec<_>>(),
                (3..6)
                    .map(|k| c[k * 7].sqrt().to_degrees())
                    .collect::<Vec<_>>()
            );
        }
        let mut measured: Vec<Vector3<f64>> = Vec::new();
        for Target {
            point,
            towards_camera,
            seen_from,
            object,
        } in targets
        {
            if measured.iter().any(|m| (m - point).norm() < 0.03) {
                tracing::debug!("target at {:?}: looked at already", point.as_slice());
                continue;
            }
            measured.push(point);
            // An object already fused from two marks or more needs no more looks.
            if object.as_ref().is_some_and(|o| {
                known_before.contains(o)
                    || self.estimates.get(o).is_some_and(|e| e.marks_used_len >= 2)
            }) {
                tracing::debug!("target at {:?}: {object:?} known", point.as_slice());
                continue;
            }
            // An unread sighting of a mark read before, of an object known precisely
            // already: nothing more to learn from it.
            if object.is_none()
                && self
                    .spots
                    .iter()
                    .any(|s| (s.point - point).norm() < 1e-9 && self.known_mark_seen(s))
            {
                tracing::debug!(
                    "unread at {:?}: a mark read before, not looked at again",
                    point.as_slice()
                );
                continue;
            }
            // First along the very line of sight it was seen on (free of anything, or the
            // mark would not have been seen), moving the camera straight in from that view.
            // When that would take the hand low over what may not be known yet, or there
            // is no clear way in, it is looked at again from the search view, zoomed.
            // Else the camera is turned, where it saw the mark, to put the mark in the middle
            // of the image (seen at the image's edge it may be cut off, and zooming would lose
            // it): its line of sight is free, and its direction is known whatever its depth.
            let (on_ray, high) = self.centring_view(&point, &towards_camera);
            let mut outcome = Measured::Unread;
            let mut looking = false;
            // A mark read from the search view reads here too, most likely: no probe.
            let probe = object.is_none();
            let aim = Aim {
                eye: seen_from.translation.vector,
                point,
                object: object.clone(),
            };
            if high && self.zoom_in(&seen_from, &on_ray, &point)? {
                looking = true;
                outcome = self.measure_here(1.0, probe, &aim)?;
            } else if let Some(turned) = self.turned_view(&seen_from, &point)
                && self.camera_to_except(&turned, &point, "turn to a mark")?
            {
                looking = true;
                outcome = self.measure_here(1.0, probe, &aim)?;
            } else if self.camera_to_except(&seen_from, &point, "back to the search view")? {
                looking = true;
            }
            if outcome == Measured::Read {
                continue;
            }
            // Seen but not read there: zoom in (the mark twice as large in the image).
            if looking && outcome == Measured::Unread {
                outcome = self.measure_here(ZOOM_ON_UNREAD, true, &aim)?;
            }
            // Still not read: from straight above it (a mark facing up, or one seen too
            // obliquely from the side).
            if outcome == Measured::Unread && self.look_from_above(&point)? {
                outcome = self.measure_here(1.0, true, &aim)?;
                if outcome == Measured::Unread {
                    outcome = self.measure_here(ZOOM_ON_UNREAD, true, &aim)?;
                }
                if outcome == Measured::Nothing {
                    outcome = Measured::Unread;
                }
            }
            // Still not read: from other sides (a mark on a curved surface is read only
            // nearly head-on).
            // Not for a mark whose line of sight meets a known object: a mark of that
            // object, most likely, that did not read (what is known is opaque).
            if outcome == Measured::Unread && !self.spot_explained(&point) {
                outcome = self.look_around(&aim)?;
            }
            tracing::debug!(
                "target at {:?} ({:?}): {outcome:?}",
                point.as_slice(),
                aim.object
            );
            if outcome == Measured::Unread {
                self.unreadable += 1;
                self.unreadable_at.push(point);
            }
        }
        if self.rec.perception_restarts != restarts {
            // Perception restarted mid-search: search again with a fresh fusion.
            return self.search(elevation_deg);
        }
        self.edges_taken |= !edges_looked.is_empty();
        self.edges_seen.extend(edges_looked);
        tracing::debug!(
            "cost: search ({kind}, {elevation_deg}°): {} views, {} frames, {:.1} s cell",
            views.len(),
            self.rec.frames - frames_before,
            self.rec.time.search_and_measurement_s - spent_before
        );
        Ok(())
    }

    /// Looks from views that show marks no image has shown yet ([`shown`]): up to
    /// [`UNSHOWN_VIEWS_A_SEARCH`] of them, [`UNSHOWN_VIEWS_A_TRIAL`] in all. Were any taken?
    fn search_unshown(&mut self) -> Step<bool> {
        let budget = UNSHOWN_VIEWS_A_TRIAL.saturating_sub(self.unshown_views);
        if budget == 0 {
            return Ok(false);
        }
        // On the whole table, the low views from beside its edges due again are candidates too.
        let edges = self.edge_views_due();
        let Some(views) = self.views_of_unshown(
            None,
            &edges,
            budget.min(UNSHOWN_VIEWS_A_SEARCH),
            UNSHOWN_MIN_GAIN,
        ) else {
            return Ok(false);
        };
        if views.is_empty() {
            return Ok(false);
        }
        self.unshown_views += views.len();
        // An edge view chosen is looked from again: not due until the next pick in its field.
        self.edges_seen.extend(edges.into_iter().filter(|e| {
            views.iter().any(|v| {
                (v.translation.vector - e.robot_from_camera.translation.vector).norm() < 1e-9
            })
        }));
        self.search_at(SEARCH_ELEVATION_DEG, Looks::Views(views))?;
        Ok(true)
    }

    /// Up to `max` views ([`shown::covering_views`], each showing at least `min_gain`) of the
    /// marks no image has shown — on the whole table, or within [`UNSHOWN_NEAR_M`] of
    /// `near` (horizontally) — from the candidate views the hand can take and the `edges`:
    /// `None` when there are no such marks, empty when no view shows them.
    fn views_of_unshown(
        &mut self,
        near: Option<&Vector3<f64>>,
        edges: &[EdgeView],
        max: usize,
        min_gain: usize,
    ) -> Option<Vec<Transform>> {
        let t = Instant::now();
        let table = &self.cfg.table;
        let mut all = shown::facings(table);
        if let Some(p) = near {
            all.retain(|f| (f.point - p).xy().norm() < UNSHOWN_NEAR_M);
        }
        let standing = self.object_boxes();
        // No other object's mark is in (or at) one that is known.
        all.retain(|f| !standing.iter().any(|b| shown::within(b, &f.point, 0.02)));
        let unshown = shown::unshown(
            &self.cfg.camera,
            &all,
            &self.sights,
            &self.picked_boxes,
            &standing,
        );
        let inv = self.cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        let containers = self.container_boxes();
        let mut candidates = shown::candidate_views(table, &|c| {
            let hand = c * inv;
            in_workspace(&hand)
                && hand.translation.z >= MIN_VIEW_HAND_Z_M
                && (moving.lowest_z(&hand) >= UNKNOWN_TOP_M
                    || in_free_space(table, moving.corners_at(&hand)))
                && clearance::pose_clear(&moving, &hand, &containers, CLEARANCE_M)
        });
        candidates.extend(edges.iter().map(|e| e.robot_from_camera));
        let views = if unshown.is_empty() {
            Vec::new()
        } else {
            shown::covering_views(&self.cfg.camera, &unshown, &candidates, max, min_gain)
        };
        self.rec.time.planning_s += t.elapsed().as_secs_f64();
        tracing::debug!(
            "{} of {} marks unshown by {} images; {} candidate views, {} chosen ({:.0} ms)",
            unshown.len(),
            all.len(),
            self.sights.len(),
            candidates.len(),
            views.len(),
            t.elapsed().as_secs_f64() * 1e3
        );
        (!unshown.is_empty()).then_some(views)
    }

    /// From the search view `from` (reached before: free), straight to the centring view
    /// `to` on its line of sight, if that move is clear of what is known.
    fn zoom_in(&mut self, from: &Transform, to: &Transform, mark: &Vector3<f64>) -> Step<bool> {
        let inv = self.cfg.hand_from_camera.inverse();
        let (hand_from, hand_to) = (from * inv, to * inv);
        if hand_to.translation.z < MIN_VIEW_HAND_Z_M || !in_workspace(&hand_to) {
            return Ok(false);
        }
        let opening = self
            .link
            .last_state
            .as_ref()
            .map_or(HandModel::paper_like().max_opening_m, |s| {
                s.gripper.opening_m
            });
        // The mark looked at is no obstacle to looking at it.
        let obstacles = self.known_boxes_except(mark);
        if !clearance::path_clear(
            &HandModel::paper_like(),
            opening,
            &hand_from,
            &hand_to,
            &obstacles,
            CLEARANCE_M,
            0.005,
        ) {
            return Ok(false);
        }
        // From where the hand is straight to the centring view when the whole way is over
        // what may be unseen; else back to the search view and in along the line of sight.
        let moving = clearance::Moving::hand(&HandModel::paper_like(), opening);
        if let Some(now) = self.hand_pose()
            && straight_over_unknown(&moving, &now, &hand_to, &obstacles, &self.cfg.table)
        {
            self.move_to(&hand_to, true, "to the centring view")?;
            return Ok(true);
        }
        // In from the search view with all that moves kept over what may stand unseen (or
        // beside the table): the line of sight is free, but not the space the hand sweeps
        // beside it — a turn on the way swings the fingers down (random scenes 10057 and
        // 10157: a finger into a bottle no view had read). Else turned at the search view
        // first, then in; else not this way.
        let table = &self.cfg.table;
        let mut turned = hand_from;
        turned.rotation = hand_to.rotation;
        let Some(legs) = [vec![hand_to], vec![turned, hand_to]]
            .into_iter()
            .find(|way| way_over_unknown(&moving, &hand_from, way, &obstacles, table))
        else {
            return Ok(false);
        };
        if !self.transit_checked(&hand_from, opening, true, "back to the search view")? {
            return Ok(false);
        }
        for leg in &legs {
            self.move_to(leg, true, "zoom in on a mark")?;
        }
        Ok(true)
    }

    /// The height of the lowest point of the hand, at the current jaw opening, for a camera
    /// pose.
    fn hand_lowest_z(&self) -> impl Fn(&Transform) -> f64 + use<> {
        let inv = self.cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        move |camera| moving.lowest_z(&(camera * inv))
    }

    /// The camera where it was at `seen_from`, turned to look at `point` (a mark on its line
    /// of sight: in the middle of the image, however far along it is), raised in steps of
    /// 20 mm (at most 100 mm) until the whole hand is over [`UNKNOWN_TOP_M`]; `None` when
    /// it does not get there.
    fn turned_view(&self, seen_from: &Transform, point: &Vector3<f64>) -> Option<Transform> {
        let hand_lowest_z = self.hand_lowest_z();
        turned_view(seen_from, point, &hand_lowest_z)
    }

    /// The view to centre on a mark seen from `towards_camera`: on that line of sight at the
    /// centring distance, or farther out, or looking more steeply down, whichever first
    /// keeps the whole hand over [`UNKNOWN_TOP_M`] (something not yet known may stand
    /// under it); the highest of them when none does.
    fn centring_view(
        &self,
        point: &Vector3<f64>,
        towards_camera: &Vector3<f64>,
    ) -> (Transform, bool) {
        let hand_lowest_z = self.hand_lowest_z();
        let mut best: Option<(f64, Transform)> = None;
        let axis = towards_camera.cross(&Vector3::z()).try_normalize(1e-9);
        for boost_deg in [0.0f64, 10.0, 20.0] {
            let dir = match axis {
                Some(a) if boost_deg > 0.0 => {
                    let d = UnitQuaternion::from_axis_angle(
                        &nalgebra::Unit::new_unchecked(a),
                        boost_deg.to_radians(),
                    ) * towards_camera;
                    if d.z > 0.97 {
                        continue;
                    }
                    d
                }
                _ => *towards_camera,
            };
            for extra in [0.0, 0.05, 0.10] {
                let view = fingers_up(&look_at(
                    &(point + dir * (self.cfg.centre_distance_m + extra)),
                    point,
                ));
                let lowest = hand_lowest_z(&view);
                if lowest >= UNKNOWN_TOP_M {
                    return (view, true);
                }
                if best.is_none_or(|(l, _)| lowest > l) {
                    best = Some((lowest, view));
                }
            }
        }
        best.map_or_else(
            || {
                (
                    fingers_up(&look_at(
                        &(point + towards_camera * self.cfg.centre_distance_m),
                        point,
                    )),
                    false,
                )
            },
            |(_, v)| (v, false),
        )
    }

    /// Looks at an unread mark at `point` (seen from `seen_from`) from up to
    /// [`AROUND_VIEWS`] other sides ([`views_around`]) where the hand is in space known free
    /// or over [`UNKNOWN_TOP_M`], and measures there (zoomed when still unread) until a
    /// mark is read.
    fn look_around(&mut self, aim: &Aim) -> Step<Measured> {
        let point = &aim.point;
        let inv = self.cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        let table = &self.cfg.table;
        let views = views_around(point, &aim.eye, self.cfg.centre_distance_m, &|c| {
            let hand = c * inv;
            moving.lowest_z(&hand) >= UNKNOWN_TOP_M
                || in_free_space(table, moving.corners_at(&hand))
        });
        let mut outcome = Measured::Unread;
        for v in views.iter().take(AROUND_VIEWS) {
            if !self.camera_to_except(v, point, "look around an unread mark")? {
                continue;
            }
            outcome = self.measure_here(1.0, true, aim)?;
            if outcome == Measured::Unread {
                outcome = self.measure_here(ZOOM_ON_UNREAD, true, aim)?;
            }
            if outcome == Measured::Read {
                return Ok(outcome);
            }
        }
        Ok(match outcome {
            Measured::Nothing => Measured::Unread,
            o => o,
        })
    }

    /// The camera straight over `point`, looking down from the centring distance (higher
    /// when the hand would come under [`UNKNOWN_TOP_M`]), if the way there is clear.
    fn look_from_above(&mut self, point: &Vector3<f64>) -> Step<bool> {
        let hand_lowest_z = self.hand_lowest_z();
        let mut eye = point + Vector3::new(-0.02, 0.0, self.cfg.centre_distance_m);
        let view = loop {
            let v = fingers_up(&look_at(&eye, point));
            if hand_lowest_z(&v) >= UNKNOWN_TOP_M || eye.z > 0.6 {
                break v;
            }
            eye.z += 0.02;
        };
        self.camera_to_except(&view, point, "look from above")
    }

    /// The camera to `robot_from_camera` past the known boxes, the unread spots near
    /// `spot` left out (the mark looked at).
    fn camera_to_except(
        &mut self,
        robot_from_camera: &Transform,
        spot: &Vector3<f64>,
        what: &str,
    ) -> Step<bool> {
        let hand = robot_from_camera * self.cfg.hand_from_camera.inverse();
        let obstacles = self.known_boxes_except(spot);
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        self.go(&hand, &moving, &obstacles, Way::Down, true, what)
    }

    /// Repeated measurement at the current view, at `zoom`, of the mark `aim` looks at. With
    /// `probe`, one frame first, and the repeated measurement only when that frame read it:
    /// most looks at a mark not read yet fail (it faces away, or is too oblique or cut
    /// off), and the frames after the first would be taken for nothing (a read does not
    /// depend on the frames before).
    fn measure_here(&mut self, zoom: f64, probe: bool, aim: &Aim) -> Step<Measured> {
        let frames = self.cfg.frames_per_view;
        if probe && frames > 1 {
            let (first, _) = self.look(1, zoom, aim)?;
            if first != Measured::Read {
                return Ok(first);
            }
        }
        let (outcome, read) = self.look(frames, zoom, aim)?;
        self.rec.marks_measured += read as u64;
        Ok(outcome)
    }

    /// A capture of `frames` at `zoom` here: what its last frame saw of the mark `aim` looks
    /// at (read only when that mark read: another mark read in the same image — a table
    /// mark, a neighbour's — leaves it as unread as it was), and how many marks it read.
    fn look(&mut self, frames: u32, zoom: f64, aim: &Aim) -> Step<(Measured, usize)> {
        let reports = self.capture(frames, zoom)?;
        self.absorb_perception();
        let Some(r) = reports.last() else {
            return Ok((Measured::Nothing, 0));
        };
        let seen = &r.sightings[..(r.sightings_len as usize).min(r.sightings.len())];
        let read = seen.iter().filter(|s| s.read == 1).count();
        let aimed = seen.iter().any(|s| {
            s.read == 1
                && s.object_name.as_str() != TABLE_NAME
                && aim.meets(s.object_name.as_str(), &vec3(&s.robot_from_mark))
        });
        Ok((
            if aimed {
                Measured::Read
            } else if seen.is_empty() {
                Measured::Nothing
            } else {
                Measured::Unread
            },
            read,
        ))
    }

    fn in_container(&self, p: &Vector3<f64>) -> bool {
        self.cfg.in_container(p)
    }

    fn absorb_perception(&mut self) {
        let _ = self.link.tick();
        for m in self.link.mark_inbox.drain(..) {
            let name = m.object_name.as_str().to_owned();
            let len = (m.payload_len as usize).min(m.payload.len());
            if let Ok(p) = perception::MarkPayload::decode(&m.payload[..len])
                && p.kind == perception::description::Kind::Object
            {
                let d = self.described.entry(name).or_insert_with(|| Described {
                    storage: p.container.clone(),
                    shape: p.shape,
                    grasps: p.grasps.clone(),
                    marks: Vec::new(),
                });
                if !d.marks.iter().any(|(k, _)| *k == p.mark_index) {
                    let c = p.object_from_mark.translation.vector;
                    d.marks.push((p.mark_index, c));
                }
            }
        }
        let inbox = std::mem::take(&mut self.link.object_inbox);
        for e in inbox {
            let name = e.object_name.as_str().to_owned();
            let conveyed = self.rec.picked.contains(&name)
                || self.in_container(&Vector3::from(e.robot_from_object.translation_m));
            if self.described.contains_key(&name) && !conveyed {
                self.estimates.insert(name, e);
            }
        }
    }

    fn scene(&self) -> Step<Scene> {
        let hand = HandModel::paper_like();
        let mut objects = Vec::new();
        for (name, e) in &self.estimates {
            let Some(d) = self.described.get(name) else {
                continue;
            };
            let Some((pose, cov)) = crate::planning::scene::pose_from_estimate(e) else {
                continue;
            };
            let shape = candidates::box_of(&d.shape);
            let candidates = candidates::grasp_candidates(&shape, &d.grasps, hand.max_opening_m);
            objects.push(KnownObject {
                name: name.clone(),
                storage: d.storage.clone(),
                shape,
                robot_from_object: pose,
                covariance: symmetric(&cov),
                candidates,
            });
        }
        Ok(Scene {
            name: "cell".into(),
            table: self.cfg.table,
            objects,
            unseen: self.container_regions(),
            hand,
            workspace: Workspace::default(),
            config: self.cfg.planner,
        })
    }

    /// The containers' walls and what stands in them, for the planner (the hand may not
    /// enter them).
    fn container_regions(&self) -> Vec<crate::planning::UnseenRegion> {
        self.container_boxes()
            .iter()
            .enumerate()
            .map(|(k, b)| crate::planning::UnseenRegion {
                name: format!("container box {k}"),
                robot_from_region: b.robot_from_object,
                shape: b.shape,
            })
            .collect()
    }

    fn record_estimate(&mut self, name: &str) {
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

    /// Rises to the safe height first when the jaw is to change while the hand is low
    /// (the fingers widen and narrow where they are).
    fn set_opening(&mut self, opening_m: f64, what: &str) -> Step<()> {
        if (opening_m - self.opening()).abs() <= 0.002 {
            return Ok(()); // there already (the next candidate of the same object)
        }
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        self.rise(&moving, what)?;
        self.gripper(opening_m, what)?;
        Ok(())
    }

    /// The `drops` into which the way from the lift (the hand at `grasp` raised to the safe
    /// height, as [`Self::rise`] does) is clear for the hand holding object `name` at
    /// `hand_from_object`, among what will be known then (everything known but the object).
    fn reachable_drops(
        &mut self,
        name: &str,
        grasp: &Transform,
        hand_from_object: &Transform,
        shape: &BoxShape,
        drops: Vec<DropPlace>,
    ) -> Vec<DropPlace> {
        let closed_m = candidates::width_across_jaw(shape, &hand_from_object.inverse());
        let held = clearance::Moving::hand(&HandModel::paper_like(), closed_m)
            .carrying(hand_from_object, shape);
        let mut lift = *grasp;
        lift.translation.z = lift.translation.z.max(self.cfg.safe_z_m);
        let estimate = self.estimates.remove(name);
        let obstacles = self.known_boxes();
        if let Some(e) = estimate {
            self.estimates.insert(name.to_owned(), e);
        }
        drops
            .into_iter()
            .filter(|d| {
                self.route(&lift, &d.robot_from_hand, &held, &obstacles, Way::Down)
                    .is_some()
            })
            .collect()
    }

    /// Tries the candidates in order; true when the object was conveyed.
    fn pick(&mut self, name: &str, storage: &str, candidates: &[Approach]) -> Step<bool> {
        let Some(rim) = self.cfg.containers.get(storage).copied() else {
            return Err(Failure(format!(
                "no container named {storage:?} in this cell"
            )));
        };
        let hand = HandModel::paper_like();
        for a in candidates {
            let (Some(standoff), Some(grasp)) = (
                a.robot_from_hand_standoff.to_transform(),
                a.robot_from_hand_grasp.to_transform(),
            ) else {
                continue;
            };
            // A record of this candidate that was not tried, and why.
            let skipped = |why: String, trip_at_m: Option<[f64; 3]>| ApproachRecord {
                object: name.to_owned(),
                candidate: a.candidate_name.clone(),
                from_m: arr(&standoff.translation.vector),
                to_m: arr(&grasp.translation.vector),
                outcome: format!("skipped: {why}"),
                trip_at_m,
            };
            let object = self
                .estimates
                .get(name)
                .and_then(|e| transform_from_shm_pose(&e.robot_from_object));
            let (Some(robot_from_object), Some(shape)) = (
                object,
                self.described
                    .get(name)
                    .map(|d| candidates::box_of(&d.shape)),
            ) else {
                continue;
            };
            // Where it can go in its container, before anything moves.
            let bin = Bin {
                rim,
                half_m: self.cfg.container_half_m,
                depth_m: self.cfg.container_depth_m,
            };
            let placed = self.placed.get(storage).cloned().unwrap_or_default();
            let hand_from_object = grasp.inverse() * robot_from_object;
            let link = &mut self.link;
            let drops = drop_candidates(
                &hand,
                &grasp,
                &hand_from_object,
                &shape,
                a.jaw_opening_m,
                &bin,
                &placed,
                &mut || {
                    let _ = link.tick();
                },
            );
            if drops.is_empty() {
                self.rec.approaches.push(skipped(
                    format!("no room left in {storage} for it held this way"),
                    None,
                ));
                continue;
            }
            // Of those, the places the hand can carry it into, from where it lifts it: a
            // grasp after which it cannot be put away leaves it stuck in the hand (random
            // scene 10132: a bottle held from the side, past a box beside the bin).
            let t = Instant::now();
            let drops = self.reachable_drops(name, &grasp, &hand_from_object, &shape, drops);
            self.rec.time.planning_s += t.elapsed().as_secs_f64();
            if drops.is_empty() {
                self.rec.approaches.push(skipped(
                    format!("no clear way into {storage} for it held this way"),
                    None,
                ));
                continue;
            }
            self.set_opening(a.jaw_opening_m, "set the jaw opening")?;
            // The way down to a standoff of a hand not pointing down is not watched by its
            // sensors (they look ahead, across the way): look at that place first, from
            // closer and four sides, for what the search did not see there; then from
            // views chosen for the marks there no image has shown yet, if any (random scene
            // 10188: a finger, on the way down, into a bottle whose one mark faced away
            // from all four).
            let down = (standoff.rotation * Vector3::z()).z < -0.9;
            let near = standoff.translation.vector;
            if !down && !self.looked.iter().any(|q| (q - near).norm() < LOOK_REUSE_M) {
                self.looked.push(near);
                let known = self.estimates.len();
                self.search_at(SEARCH_ELEVATION_DEG, Looks::Around(near))?;
                self.absorb_perception();
                if self.estimates.len() == known
                    && let Some(views) =
                        self.views_of_unshown(Some(&near), &[], UNSHOWN_VIEWS_A_SEARCH, 1)
                    && !views.is_empty()
                {
                    self.search_at(SEARCH_ELEVATION_DEG, Looks::Views(views))?;
                }
                self.absorb_perception();
                if self.estimates.len() != known || !self.estimates.contains_key(name) {
                    // Something new is known there: plan again with it.
                    self.rec.approaches.push(skipped(
                        "the look at the standoff found an object not known".into(),
                        None,
                    ));
                    self.replan = true;
                    return Ok(false);
                }
            }
            let obstacles = self.known_boxes();
            let moving = clearance::Moving::hand(&hand, a.jaw_opening_m);
            let felt = self.felt.len();
            self.standoff_watch = Some((a.watched_sensors, a.trip_distance_m));
            let reached = self.go(
                &standoff,
                &moving,
                &obstacles,
                Way::ToStandoff,
                false,
                "move to the standoff",
            );
            self.standoff_watch = None;
            if !reached? {
                self.rec.approaches.push(skipped(
                    if self.felt.len() > felt {
                        "on the way down to the standoff a sensor saw something not known".into()
                    } else {
                        "no clear way to the standoff".into()
                    },
                    self.felt.get(felt).map(arr),
                ));
                continue;
            }
            let mut req = a.approach_request(0, shm_schema::Stamp::default());
            // A watched sensor that already reads under the trip distance at the standoff
            // sees a surface the planner's model placed just out of range (the table, the
            // target's side): leave it out rather than have the controller refuse; the
            // others still watch.
            let mut unwatched = Vec::new();
            // Fresh readings at the standoff, the arm settled.
            {
                let procs = &mut *self.procs;
                self.link
                    .idle(Duration::from_millis(20), &mut ProcWatch(procs))?;
            }
            // One that sees something no known object (nor the table) explains sees an object
            // not known, right by the hand: no approach past it.
            let mut unknown = None;
            if let (Some(st), Some(here)) = (self.link.last_state, self.hand_pose()) {
                for i in 0..(st.sensor_count as usize).min(st.sensors.len()) {
                    let d = f64::from(st.sensors[i].distance_m);
                    if req.watched_sensors & (1 << i) != 0
                        && d < req.trip_distance_m + STANDOFF_SENSOR_MARGIN_M
                    {
                        if let Some(p) = felt_point(&hand, a.jaw_opening_m, &here, i, d)
                            && !self.explained(&p)
                        {
                            unknown = Some((i, d, p));
                        }
                        req.watched_sensors &= !(1 << i);
                        unwatched.push(format!("sensor {i} ({:.0} mm)", d * 1e3));
                    }
                }
            }
            if let Some((i, d, p)) = unknown {
                self.feel(p);
                self.rec.approaches.push(skipped(
                    format!(
                        "at the standoff sensor {i} sees something not known at {:.0} mm",
                        d * 1e3
                    ),
                    Some(arr(&p)),
                ));
                continue;
            }
            if req.watched_sensors == 0 {
                // Every sensor it would watch already sees something: it cannot approach
                // watching; the next candidate.
                self.rec.approaches.push(skipped(
                    format!(
                        "every watched sensor reads under the trip distance at the standoff ({})",
                        unwatched.join(", ")
                    ),
                    None,
                ));
                continue;
            }
            let t = Instant::now();
            let moved_before = self.link.moved_cell_s;
            let timeout = self.motion_timeout(a.approach_length_m, a.speed_m_s);
            let mut outcome;
            let mut tries = 0;
            let mut passed = 0;
            loop {
                let procs = &mut *self.procs;
                outcome = self.link.execute(req, timeout, &mut ProcWatch(procs))?;
                self.observer.step("approach");
                // A sensor or the arm's stream late for a moment on a starved machine: the
                // controller refuses to start; wait a little and ask again.
                match &outcome {
                    Outcome::Refused(w)
                        if tries < 3
                            && w.is(&[
                                RefusalCode::SensorSilent,
                                RefusalCode::ArmFeedbackStale,
                            ]) =>
                    {
                        tries += 1;
                        self.rec.recoveries.push(format!("approach: {w}"));
                        let procs = &mut *self.procs;
                        self.link
                            .idle(Duration::from_millis(200), &mut ProcWatch(procs))?;
                    }
                    // A trip on another known object (not the target): the planner checked
                    // the approach clear of it; that sensor is left out and the approach
                    // goes on from where it stopped, if every other watched sensor sees
                    // nothing under the trip distance that is not known.
                    Outcome::Aborted {
                        cause: Some(AbortCause::Proximity),
                        sensor,
                        distance_m,
                        tcp,
                    } if passed < 3
                        && req.watched_sensors & !(1u32 << (*sensor).min(31)) != 0
                        && transform_from_shm_pose(tcp)
                            .and_then(|at| {
                                felt_point(
                                    &hand,
                                    a.jaw_opening_m,
                                    &at,
                                    *sensor as usize,
                                    *distance_m,
                                )
                            })
                            .is_some_and(|p| self.explained_but(&p, name)) =>
                    {
                        passed += 1;
                        let (sensor, distance_m) = (*sensor, *distance_m);
                        let procs = &mut *self.procs;
                        match self.link.reset(&mut ProcWatch(procs))? {
                            Outcome::Done => {}
                            other => return Err(Failure(format!("reset after a trip: {other:?}"))),
                        }
                        let procs = &mut *self.procs;
                        self.link
                            .idle(Duration::from_millis(20), &mut ProcWatch(procs))?;
                        let mut mask = req.watched_sensors & !(1u32 << sensor);
                        let mut clear = true;
                        if let (Some(st), Some(here)) = (self.link.last_state, self.hand_pose()) {
                            for i in 0..(st.sensor_count as usize).min(st.sensors.len()) {
                                let d = f64::from(st.sensors[i].distance_m);
                                if mask & (1 << i) != 0
                                    && d < req.trip_distance_m + STANDOFF_SENSOR_MARGIN_M
                                {
                                    if felt_point(&hand, a.jaw_opening_m, &here, i, d)
                                        .is_some_and(|p| self.explained_but(&p, name))
                                    {
                                        mask &= !(1 << i);
                                    } else {
                                        clear = false;
                                    }
                                }
                            }
                        }
                        if !clear || mask == 0 {
                            break;
                        }
                        req.watched_sensors = mask;
                        unwatched.push(format!(
                            "sensor {sensor} (tripped at {:.0} mm on a known neighbour)",
                            distance_m * 1e3
                        ));
                    }
                    _ => break,
                }
            }
            let cell = self.arm_step_cell_s(t.elapsed(), moved_before);
            self.rec.time.motion_s += cell;
            tracing::debug!("timing: approach: {cell:.2} s cell");
            let mut record = ApproachRecord {
                object: name.to_owned(),
                candidate: a.candidate_name.clone(),
                from_m: arr(&standoff.translation.vector),
                to_m: arr(&grasp.translation.vector),
                outcome: String::new(),
                trip_at_m: None,
            };
            match outcome {
                Outcome::Done => {
                    record.outcome = if unwatched.is_empty() {
                        "done".into()
                    } else {
                        format!("done (left out at the standoff: {})", unwatched.join(", "))
                    };
                    self.rec.approaches.push(record);
                }
                Outcome::Aborted {
                    cause,
                    sensor,
                    distance_m,
                    tcp,
                } => {
                    record.outcome = format!(
                        "aborted ({cause:?}): sensor {sensor} at {:.0} mm",
                        distance_m * 1e3
                    );
                    record.trip_at_m = Some(arr(&vec3(&tcp)));
                    self.rec.approaches.push(record);
                    // What the sensor saw, if no known object explains it, is an object not
                    // known yet: an obstacle from now on, and the next search looks at it.
                    if cause == Some(AbortCause::Proximity)
                        && let Some(at) = transform_from_shm_pose(&tcp)
                        && let Some(p) =
                            felt_point(&hand, a.jaw_opening_m, &at, sensor as usize, distance_m)
                        && !self.explained(&p)
                    {
                        self.feel(p);
                    }
                    let procs = &mut *self.procs;
                    match self.link.reset(&mut ProcWatch(procs))? {
                        Outcome::Done => {}
                        other => return Err(Failure(format!("reset after abort: {other:?}"))),
                    }
                    self.move_to(&standoff, false, "back off after the abort")?;
                    continue;
                }
                other => {
                    record.outcome = format!("{other:?}");
                    self.rec.approaches.push(record);
                    return Err(Failure(format!("approach to {name}: {other:?}")));
                }
            }
            let status = self.gripper(0.0, "close the gripper")?;
            if status != GripperObjectStatus::ContactClosing {
                return Err(Failure(format!(
                    "grasp of {name} missed: the jaws closed on nothing ({status:?})"
                )));
            }
            // Held: no longer an obstacle, but part of what moves.
            let estimate = self.estimates.remove(name);
            if let Some(e) = &estimate {
                // What stood here may have hidden a mark from the edge views whose field it
                // was in.
                let at = vec3(&e.robot_from_object);
                self.edges_seen.retain(|v| !v.may_be_hidden_by(&at));
            }
            let held =
                clearance::Moving::hand(&hand, self.opening()).carrying(&hand_from_object, &shape);
            // Lift straight up first, then convey.
            self.rise(&held, "lift")?;
            let obstacles = self.known_boxes();
            let mut dropped = None;
            for d in &drops {
                if self.go(
                    &d.robot_from_hand,
                    &held,
                    &obstacles,
                    Way::Down,
                    false,
                    "convey",
                )? {
                    dropped = Some(*d);
                    break;
                }
            }
            let Some(d) = dropped else {
                if let Some(e) = estimate {
                    self.estimates.insert(name.to_owned(), e);
                }
                return Err(Failure(format!(
                    "convey {name}: no clear way into {storage} ({} places tried)",
                    drops.len()
                )));
            };
            self.gripper(a.jaw_opening_m, "release")?;
            self.placed
                .entry(storage.to_owned())
                .or_default()
                .push(d.landed);
            let open = clearance::Moving::hand(&hand, self.opening());
            self.rise(&open, "out of the container")?;
            self.link
                .perception_command(PerceptionCommandKind::Forget, name)?;
            self.rec.picked.push(name.to_owned());
            if let Some(b) = estimate.and_then(|e| self.box_of(name, &e)) {
                self.picked_boxes.push(b);
            }
            self.looked.clear();
            return Ok(true);
        }
        Ok(false)
    }
}

/// How a way to a target may go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Way {
    /// Straight down from the move across only.
    Down,
    /// Also down beside the target and in (a standoff among close neighbours).
    ToStandoff,
}

/// What a measurement at one view got.
/// What a search looks at.
#[derive(Debug)]
enum Looks {
    /// The whole table: the search views, the edge views when due, and the places felt.
    Table,
    /// The views of one place.
    Around(Vector3<f64>),
    /// These camera poses.
    Views(Vec<Transform>),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Measured {
    Nothing,
    Unread,
    Read,
}

/// A mark looked at: seen from `eye`, at about `point` on that line of sight (an unread
/// mark's depth is known only roughly), of `object` when it read there.
struct Aim {
    eye: Vector3<f64>,
    point: Vector3<f64>,
    object: Option<String>,
}

/// A mark read this close to the line of sight an aimed-at mark was seen on is that mark
/// (m): half a mark's size and the error of a depth from an unread mark's size across it.
const AIM_RADIUS_M: f64 = 0.05;

impl Aim {
    /// Is a mark of `object` read at `p` the mark aimed at: of the same object, or on its
    /// line of sight?
    fn meets(&self, object: &str, p: &Vector3<f64>) -> bool {
        if self.object.as_deref() == Some(object) {
            return true;
        }
        let Some(dir) = (self.point - self.eye).try_normalize(1e-9) else {
            return (p - self.point).norm() < AIM_RADIUS_M;
        };
        let off = p - self.eye;
        off.dot(&dir) > 0.0 && off.cross(&dir).norm() < AIM_RADIUS_M
    }
}

/// At most this many views a search to show what no image has, and this many a trial
/// ([`Task::search_unshown`]); a view shows at least this many such marks
/// ([`shown::facings`]: 13 a place), or is not taken.
const UNSHOWN_VIEWS_A_SEARCH: usize = 4;
const UNSHOWN_VIEWS_A_TRIAL: usize = 12;
const UNSHOWN_MIN_GAIN: usize = 6;
/// The marks no image has shown within this of a side standoff (horizontally, m) are looked
/// for before the hand goes down to it: the hand's reach beside the standoff and an
/// object's half-width.
const UNSHOWN_NEAR_M: f64 = 0.15;

/// Zoom of the second look at a mark seen but not read.
const ZOOM_ON_UNREAD: f64 = 2.0;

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

/// A watched sensor reading within this of the trip distance at the standoff is left out
/// (its noise would trip the approach at its start) (m).
const STANDOFF_SENSOR_MARGIN_M: f64 = 0.005;

/// The lowest a mark of an object sits above the table (m).
const LOWEST_MARK_Z_M: f64 = 0.03;

/// The name the table's marks carry.
const TABLE_NAME: &str = "table";

/// Elevation of the search viewpoints above the table (deg).
const SEARCH_ELEVATION_DEG: f64 = 35.0;

/// Unread spots this close to the mark looked at are taken for the same object (m).
const LOOKED_AT_RADIUS_M: f64 = 0.05;

/// Half width of the column kept free around a mark seen but not read (it rises this much
/// again above the mark) (m).
const SPOT_HALF_M: f64 = 0.06;

/// Cell time of a step that took `wall`, `moved_s` of it (cell time) a device's own motion,
/// in a cell running `time_scale` times the wall clock: that motion, and the rest of the
/// step as the wall time it took (at scale 1, the wall time).
fn step_cell_s(wall: Duration, moved_s: f64, time_scale: f64) -> f64 {
    moved_s + (wall.as_secs_f64() - moved_s / time_scale).max(0.0)
}

/// Whether a request's outcome is one [`Task::execute_recovering`] recovers from (and why):
/// not the request's doing, nothing seen.
#[derive(Debug, PartialEq)]
enum Recovery {
    /// The outcome stands (done, a trip, a refusal of the request itself, a timeout).
    None,
    /// A controller fault, a refusal while the arm's stream or a device was faulted, or an
    /// approach aborted because a watched sensor fell silent (a starved process on a loaded
    /// machine, random 10106: the arm was stopped, nothing was seen; the controller watches
    /// it again when the request is sent again).
    Now(String),
    /// An abort for the arm's or the gripper's fault: why is in the fault state to come.
    AfterFault(AbortCause),
}

fn recovery_of(outcome: &Outcome) -> Recovery {
    match outcome {
        Outcome::Fault(w) => Recovery::Now(w.clone()),
        Outcome::Refused(w)
            if w.is(&[
                RefusalCode::ArmFeedbackStale,
                RefusalCode::Faulted,
                RefusalCode::SensorSilent,
            ]) =>
        {
            Recovery::Now(w.to_string())
        }
        Outcome::Aborted {
            cause: Some(c @ (AbortCause::ArmFault | AbortCause::GripperFault)),
            ..
        } => Recovery::AfterFault(*c),
        Outcome::Aborted {
            cause: Some(AbortCause::SensorSilent),
            sensor,
            ..
        } => Recovery::Now(format!("sensor {sensor} fell silent")),
        _ => Recovery::None,
    }
}

/// Speed of the gripper's jaws (m/s): asked for in every gripper request.
const JAW_SPEED_M_S: f64 = 0.1;

/// Lowest hand origin of a point a way to a standoff turns at (m).
const MIN_TURN_HAND_Z_M: f64 = 0.03;

/// The last stretch of a way to a standoff, kept with no margin of its own beyond the hand
/// model's clearance (the planner checked the standoff with its margins) (m).
const STANDOFF_END_ZONE_M: f64 = 0.03;

/// Sampling step of the checked moves (m).
const ROUTE_STEP_M: f64 = 0.005;

/// Margin kept around known boxes by the supervisor's own moves (m).
pub(super) const CLEARANCE_M: f64 = 0.005;

/// The controller's workspace for the hand origin (its default limits, less 20 mm), min
/// and max corner (m).
const CONTROLLER_WORKSPACE_M: ([f64; 3], [f64; 3]) = ([-0.88, -0.88, -0.03], [0.88, 0.88, 0.98]);

/// Is the hand's origin at `hand` inside [`CONTROLLER_WORKSPACE_M`] (a move there is not
/// refused)?
fn in_workspace(hand: &Transform) -> bool {
    let v = hand.translation.vector;
    (0..3).all(|k| v[k] >= CONTROLLER_WORKSPACE_M.0[k] && v[k] <= CONTROLLER_WORKSPACE_M.1[k])
}

/// Lowest fingertip height of a measuring view (m).
const MIN_VIEW_HAND_Z_M: f64 = 0.10;

/// Views from other sides an unread mark is looked at from, at most.
const AROUND_VIEWS: usize = 3;

/// Restarts of perception within one trial before it fails.
const MAX_PERCEPTION_RESTARTS: u32 = 3;

/// Controller faults acknowledged within one trial before it fails.
const MAX_RECOVERIES: usize = 12;

/// Below [`UNKNOWN_TOP_M`] plus the trip distance plus this, the way down to a standoff is
/// watched (m).
const DESCENT_WATCH_EXTRA_M: f64 = 0.02;
/// Speed of the watched way down (m/s): its stopping distance (≈ 1.5 mm) is far under the
/// trip distance.
const DESCENT_WATCH_SPEED_M_S: f64 = 0.04;
/// A look at a standoff also serves standoffs this close to it (m).
const LOOK_REUSE_M: f64 = 0.10;
/// Places felt this close are one (m).
const FELT_MERGE_M: f64 = 0.03;
/// A felt place this close to a known box is that box (m): a sensor sees the nearest
/// point in its 30° cone, up to d·sin 30° from its axis (20 mm at the 40 mm trip distance).
const FELT_EXPLAIN_MARGIN_M: f64 = 0.02;

/// Is the straight move `from` → `to` (over 5 cm, the hand not turning) along the hand's
/// approach axis, so that its fingertip sensors, which look along that axis, watch it? A
/// way down of a hand pointing down, or a slide in along the approach of a side grasp.
fn watched_leg(from: &Transform, to: &Transform) -> bool {
    let d = to.translation.vector - from.translation.vector;
    let approach = to.rotation * Vector3::z();
    d.norm() > 0.05
        && d.normalize().dot(&approach) > WATCHED_LEG_COS
        && from.rotation.angle_to(&to.rotation) < 1e-3
}

/// Is the straight move a way down of a hand pointing down (a [`watched_leg`] that passes
/// the height under which something unseen may stand)?
fn watched_descent(from: &Transform, to: &Transform) -> bool {
    watched_leg(from, to) && (to.rotation * Vector3::z()).z < -0.9
}

/// A leg within 3° of the approach axis is watched by the sensors looking along it.
const WATCHED_LEG_COS: f64 = 0.9986;

/// Where sensor `sensor` of `hand` (jaw at `opening_m`, the hand at `robot_from_hand`) sees
/// something at `distance_m`: on its axis (robot frame).
fn felt_point(
    hand: &HandModel,
    opening_m: f64,
    robot_from_hand: &Transform,
    sensor: usize,
    distance_m: f64,
) -> Option<Vector3<f64>> {
    let s = hand.sensors.get(sensor)?;
    if !distance_m.is_finite() {
        return None;
    }
    let p = hand.sensor_apex(s, opening_m) + s.direction.into_inner() * distance_m;
    Some((robot_from_hand * Point3::from(p)).coords)
}

/// An estimate this precise (largest standard deviation of its position, of its rotation)
/// gains nothing from looking at unread marks of its object again.
const PRECISE_SIGMA_M: f64 = 0.0001;
const PRECISE_SIGMA_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

/// An unread sighting whose line of sight passes this close to the centre of a mark read
/// before is taken for that mark (m; marks are 30–55 mm across).
const KNOWN_MARK_RAY_M: f64 = 0.015;

/// Is an estimate of covariance `c` (6x6 row-major, x y z rx ry rz) within
/// [`PRECISE_SIGMA_M`] and [`PRECISE_SIGMA_RAD`]?
fn precise(c: &[f64; 36]) -> bool {
    let var = |k: usize| c[k * 6 + k];
    (0..3).all(|k| var(k) <= PRECISE_SIGMA_M * PRECISE_SIGMA_M)
        && (3..6).all(|k| var(k) <= PRECISE_SIGMA_RAD * PRECISE_SIGMA_RAD)
}

/// Length a turn counts for when ordering moves (m per rad; as in the motion timeout).
const TURN_LENGTH_M_PER_RAD: f64 = 0.2;

/// The travel of a straight move `a` → `b` as the controller's profile sees it: the larger
/// of the distance and the turn as a length.
fn travel_m(a: &Transform, b: &Transform) -> f64 {
    (b.translation.vector - a.translation.vector)
        .norm()
        .max(a.rotation.angle_to(&b.rotation) * TURN_LENGTH_M_PER_RAD)
}

/// The order of visiting every pose of `poses` from `start` with the least total travel
/// ([`travel_m`]); exhaustive, with pruning, up to 9 poses, else nearest next.
fn shortest_tour(start: &Transform, poses: &[Transform]) -> Vec<usize> {
    fn extend(
        at: &Transform,
        poses: &[Transform],
        used: &mut Vec<bool>,
        path: &mut Vec<usize>,
        so_far: f64,
        best: &mut (f64, Vec<usize>),
    ) {
        if so_far >= best.0 {
            return;
        }
        if path.len() == poses.len() {
            *best = (so_far, path.clone());
            return;
        }
        for k in 0..poses.len() {
            if used[k] {
                continue;
            }
            used[k] = true;
            path.push(k);
            extend(
                &poses[k],
                poses,
                used,
                path,
                so_far + travel_m(at, &poses[k]),
                best,
            );
            path.pop();
            used[k] = false;
        }
    }
    if poses.len() > 9 {
        // Too many for the exhaustive search (9! orders): the nearest one next.
        let (mut at, mut left): (Transform, Vec<usize>) = (*start, (0..poses.len()).collect());
        let mut order = Vec::with_capacity(poses.len());
        while !left.is_empty() {
            let i = (0..left.len())
                .min_by(|&a, &b| {
                    travel_m(&at, &poses[left[a]]).total_cmp(&travel_m(&at, &poses[left[b]]))
                })
                .unwrap_or(0);
            let k = left.swap_remove(i);
            order.push(k);
            at = poses[k];
        }
        return order;
    }
    let mut best = (f64::INFINITY, (0..poses.len()).collect());
    extend(
        start,
        poses,
        &mut vec![false; poses.len()],
        &mut Vec::new(),
        0.0,
        &mut best,
    );
    best.1
}

/// True when the straight move `from` → `to` keeps all that moves in space known free —
/// over [`UNKNOWN_TOP_M`] where over the table (nothing unseen can stand in its way), and
/// over the table's top beside it ([`in_free_space`]: objects stand only on the table) —
/// and clear of the known boxes by [`CLEARANCE_M`].
fn straight_over_unknown(
    moving: &clearance::Moving,
    from: &Transform,
    to: &Transform,
    obstacles: &[clearance::KnownBox],
    table: &Table,
) -> bool {
    let length = (to.translation.vector - from.translation.vector).norm()
        + 0.1 * from.rotation.angle_to(&to.rotation);
    let steps = ((length / ROUTE_STEP_M).ceil() as usize).clamp(1, 2000);
    (0..=steps).all(|k| {
        let at = from.lerp_slerp(to, k as f64 / steps as f64);
        moving.lowest_z(&at) >= UNKNOWN_TOP_M || in_free_space(table, moving.corners_at(&at))
    }) && clearance::path_clear_moving(
        moving,
        from,
        to,
        obstacles,
        &clearance::Margins::uniform(CLEARANCE_M, ROUTE_STEP_M),
    )
}

/// [`straight_over_unknown`] for every leg of `way` (its waypoints, in order) from `from`.
fn way_over_unknown(
    moving: &clearance::Moving,
    from: &Transform,
    way: &[Transform],
    obstacles: &[clearance::KnownBox],
    table: &Table,
) -> bool {
    legs(from, way).all(|(a, b)| straight_over_unknown(moving, a, b, obstacles, table))
}

/// The legs of `way` from `from`: (start, end) of each straight move.
fn legs<'a>(
    from: &'a Transform,
    way: &'a [Transform],
) -> impl Iterator<Item = (&'a Transform, &'a Transform)> {
    std::iter::once(from).chain(way.iter()).zip(way.iter())
}

/// Ways for a move that cannot go straight, shortest first, for each leg to be checked
/// with [`straight_over_unknown`] (the last point is `to`): up or down at the start to a
/// crossing height, across, down or up at the end — from the higher end's height up to
/// below the safe height (a crossing at the safe height is [`clearance::plan_route`]'s) —
/// and, at the lower end's height, around a near corner of the table (two low views beside
/// the table on different sides: the way across the table would have to rise over what may
/// stand on it unseen). The start's orientation is kept up to the crossing, the end's from
/// there.
fn low_ways(from: &Transform, to: &Transform, table: &Table, safe_z_m: f64) -> Vec<Vec<Transform>> {
    let (a, b) = (from.translation.vector, to.translation.vector);
    let length = |r: &[Transform]| {
        legs(from, r)
            .map(|(p, q)| (q.translation.vector - p.translation.vector).norm())
            .sum::<f64>()
    };
    let at = |pose: &Transform, p: Vector3<f64>| {
        let mut t = *pose;
        t.translation.vector = p;
        t
    };
    let mut ways: Vec<Vec<Transform>> = Vec::new();
    let mut h = a.z.max(b.z);
    while h < safe_z_m - 0.01 {
        let up = at(from, Vector3::new(a.x, a.y, h));
        let over = at(to, Vector3::new(b.x, b.y, h));
        let mut r: Vec<Transform> = Vec::new();
        if (h - a.z).abs() > 1e-3 {
            r.push(up);
        }
        if (h - b.z).abs() > 1e-3 {
            r.push(over);
        }
        r.push(*to);
        ways.push(r);
        h += LOW_CROSSING_STEP_M;
    }
    let z = a.z.min(b.z);
    let width = table.size_m[1];
    let mid = from.lerp_slerp(to, 0.5);
    for (corner, out) in [([0.0, 0.0], [-1.0, -1.0]), ([0.0, width], [-1.0, 1.0])] {
        for d in CORNER_OFFSETS_M {
            let p = table.robot_from_table
                * Point3::new(corner[0] + out[0] * d, corner[1] + out[1] * d, 0.0);
            let mut r = Vec::new();
            if (z - a.z).abs() > 1e-3 {
                r.push(at(from, Vector3::new(a.x, a.y, z)));
            }
            r.push(at(&mid, Vector3::new(p.x, p.y, z)));
            if (z - b.z).abs() > 1e-3 {
                r.push(at(to, Vector3::new(b.x, b.y, z)));
            }
            r.push(*to);
            ways.push(r);
        }
    }
    ways.sort_by(|p, q| length(p).total_cmp(&length(q)));
    ways
}

/// Steps of the crossing heights [`low_ways`] tries (m).
const LOW_CROSSING_STEP_M: f64 = 0.03;

/// How far out from a near corner of the table, along both edges, the ways around it
/// pass (m): the hand's corners must stay off the table's margin.
const CORNER_OFFSETS_M: [f64; 2] = [0.12, 0.2];

/// A mark seen but not read: somewhere along its line of sight.
#[derive(Debug, Clone, Copy)]
struct Spot {
    /// Where it is taken to be (at the depth its size suggests).
    point: Vector3<f64>,
    /// The camera that saw it, and the unit direction from there.
    eye: Vector3<f64>,
    dir: Vector3<f64>,
    /// Distance from the camera to `point` (m).
    depth_m: f64,
}

/// The share of a spot's depth its mark may really be at (its size gives the depth only
/// roughly: marks differ in size).
const SPOT_DEPTH_RANGE: (f64, f64) = (0.5, 1.6);

/// Grown by this, a known box explains a spot whose line of sight meets it (m).
const SPOT_EXPLAIN_MARGIN_M: f64 = 0.015;

impl Spot {
    /// Does its line of sight pass within [`KNOWN_MARK_RAY_M`] of `p`, ahead of the camera?
    fn passes_near(&self, p: &Vector3<f64>) -> bool {
        let v = p - self.eye;
        let along = v.dot(&self.dir);
        along > 0.0 && (v - self.dir * along).norm() < KNOWN_MARK_RAY_M
    }

    /// Does its line of sight meet `known` (grown by [`SPOT_EXPLAIN_MARGIN_M`]) within the
    /// depths the mark can be at?
    fn explained_by(&self, known: &clearance::KnownBox) -> bool {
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

/// A mark to centre on.
#[derive(Debug, Clone)]
struct Target {
    point: Vector3<f64>,
    /// Unit vector from the mark to the camera that saw it.
    towards_camera: Vector3<f64>,
    /// That camera, `T_robot_camera`.
    seen_from: Transform,
    /// The object its payload names, when it was read.
    object: Option<String>,
}

/// Lines of sight of unread marks this close are one mark's (m).
const MEET_M: f64 = 0.015;
/// Lines of sight this close to parallel do not fix a depth (rad).
const MIN_MEET_ANGLE_RAD: f64 = 0.25;

/// Unread targets whose lines of sight from two different cameras pass within [`MEET_M`],
/// both at a depth their size allows ([`SPOT_DEPTH_RANGE`]), are moved to where the lines
/// meet (the middle of their closest points), and look back along their own line of sight.
/// Returns (old point, new point) of every target moved.
fn triangulate(targets: &mut [Target]) -> Vec<(Vector3<f64>, Vector3<f64>)> {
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
fn collect_targets(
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

/// Is `p` where an object standing on `table` may be: over its top, up to
/// [`UNKNOWN_TOP_M`] above it?
fn over_table(table: &Table, p: &Vector3<f64>) -> bool {
    table
        .over_footprint(p)
        .is_some_and(|l| (0.0..=UNKNOWN_TOP_M).contains(&l.z))
}

fn symmetric(c: &Matrix6<f64>) -> Matrix6<f64> {
    (c + c.transpose()) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::Refusal;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn a_mark_read_is_the_one_aimed_at_when_on_its_line_of_sight_or_of_its_object() {
        let aim = Aim {
            eye: Vector3::new(0.3, 0.0, 0.4),
            point: Vector3::new(0.6, 0.0, 0.1),
            object: None,
        };
        // On the line of sight, nearer or farther than the rough depth: that mark.
        assert!(aim.meets("bottle", &Vector3::new(0.5, 0.0, 0.2)));
        assert!(aim.meets("bottle", &Vector3::new(0.68, 0.03, 0.02)));
        // Beside it (a neighbour's mark, a table mark), or behind the camera: not.
        assert!(!aim.meets("juice", &Vector3::new(0.6, 0.08, 0.1)));
        assert!(!aim.meets("juice", &Vector3::new(0.1, 0.0, 0.6)));
        // A mark read before: any mark of its object.
        let read = Aim {
            object: Some("juice".into()),
            ..aim
        };
        assert!(read.meets("juice", &Vector3::new(0.6, 0.08, 0.1)));
        assert!(!read.meets("bottle", &Vector3::new(0.6, 0.08, 0.1)));
    }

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

    #[test]
    fn only_a_straight_way_down_of_a_hand_pointing_down_is_watched() {
        let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let side = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        let at = |x: f64, z: f64, r: UnitQuaternion<f64>| {
            Transform::from_parts(Translation3::new(x, 0.0, z), r)
        };
        assert!(watched_descent(&at(0.5, 0.38, down), &at(0.5, 0.13, down)));
        // Up, across, too short, or a hand pointing sideways: not.
        assert!(!watched_descent(&at(0.5, 0.13, down), &at(0.5, 0.38, down)));
        assert!(!watched_descent(&at(0.4, 0.38, down), &at(0.5, 0.13, down)));
        assert!(!watched_descent(&at(0.5, 0.16, down), &at(0.5, 0.13, down)));
        assert!(!watched_descent(&at(0.5, 0.38, side), &at(0.5, 0.13, side)));
        // A side grasp's slide in along its approach axis (+x here) is watched; across
        // it, or backwards, not.
        assert!(watched_leg(&at(0.4, 0.13, side), &at(0.5, 0.13, side)));
        assert!(!watched_descent(&at(0.4, 0.13, side), &at(0.5, 0.13, side)));
        assert!(!watched_leg(&at(0.5, 0.13, side), &at(0.4, 0.13, side)));
        assert!(!watched_leg(&at(0.5, 0.38, side), &at(0.5, 0.13, side)));
        assert!(watched_leg(&at(0.5, 0.38, down), &at(0.5, 0.13, down)));
    }

    #[test]
    fn a_felt_point_lies_ahead_of_the_sensor_along_its_axis() {
        let hand = HandModel::paper_like();
        // Hand pointing down, fingertips at 200 mm: a sensor reading 40 mm sees a point
        // about 40 mm lower, near the fingertip.
        let at = Transform::from_parts(
            Translation3::new(0.5, 0.0, 0.20),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        for i in 0..hand.sensors.len() {
            let p = felt_point(&hand, 0.09, &at, i, 0.04).expect("a sensor");
            assert!(p.z < 0.20 - 0.025 && p.z > 0.20 - 0.045, "{i}: {p:?}");
            assert!(
                (p.xy() - Vector3::new(0.5, 0.0, 0.0).xy()).norm() < 0.09,
                "{i}: {p:?}"
            );
        }
        assert!(felt_point(&hand, 0.09, &at, 99, 0.04).is_none());
        assert!(felt_point(&hand, 0.09, &at, 0, f64::NAN).is_none());
    }

    #[test]
    fn a_spot_is_explained_by_a_known_box_its_line_of_sight_meets() {
        let known = clearance::KnownBox {
            robot_from_object: Transform::translation(0.6, 0.0, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, 0.05),
                half_extents_m: Vector3::new(0.03, 0.03, 0.05),
            },
        };
        let eye = Vector3::new(0.2, 0.0, 0.3);
        let spot = |target: Vector3<f64>| Spot {
            point: target,
            eye,
            dir: (target - eye).normalize(),
            depth_m: (target - eye).norm(),
        };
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
    fn what_is_not_the_requests_doing_is_recovered_from_and_a_trip_is_not() {
        let aborted = |cause| Outcome::Aborted {
            cause: Some(cause),
            sensor: 2,
            distance_m: 0.01,
            tcp: shm_schema::Pose::IDENTITY,
        };
        assert_eq!(
            recovery_of(&aborted(AbortCause::SensorSilent)),
            Recovery::Now("sensor 2 fell silent".into())
        );
        assert_eq!(recovery_of(&aborted(AbortCause::Proximity)), Recovery::None);
        assert_eq!(
            recovery_of(&aborted(AbortCause::SensorFault)),
            Recovery::None
        );
        assert_eq!(
            recovery_of(&aborted(AbortCause::ArmFault)),
            Recovery::AfterFault(AbortCause::ArmFault)
        );
        assert_eq!(
            recovery_of(&Outcome::Refused(Refusal::new(
                RefusalCode::ArmFeedbackStale,
                "arm feedback is stale"
            ))),
            Recovery::Now("arm feedback is stale".into())
        );
        assert_eq!(
            recovery_of(&Outcome::Refused(Refusal::new(
                RefusalCode::SensorSilent,
                "sensor 3 is silent"
            ))),
            Recovery::Now("sensor 3 is silent".into())
        );
        assert_eq!(
            recovery_of(&Outcome::Refused(Refusal::new(
                RefusalCode::OutOfLimits,
                "target outside the workspace"
            ))),
            Recovery::None
        );
        // What is decided is the code, never the text.
        assert_eq!(
            recovery_of(&Outcome::Refused(Refusal::new(
                RefusalCode::Invalid,
                "the word stale in a reason"
            ))),
            Recovery::None
        );
        assert_eq!(recovery_of(&Outcome::Done), Recovery::None);
        assert_eq!(recovery_of(&Outcome::Timeout), Recovery::None);
    }

    #[test]
    fn a_step_counts_the_devices_motion_in_cell_time_and_the_rest_as_it_took() {
        // Jaws 120 mm at 100 mm/s in a step of 20 ms wall at scale 200: 1.2 s of motion
        // (6 ms wall) and 14 ms of polls and replies — not 20 ms × 200 = 4 s.
        let s = step_cell_s(Duration::from_millis(20), 1.2, 200.0);
        assert!((s - 1.214).abs() < 1e-9, "{s}");
        // At scale 1 a step takes what it took.
        let s = step_cell_s(Duration::from_millis(1500), 1.2, 1.0);
        assert!((s - 1.5).abs() < 1e-9, "{s}");
        // A motion reported longer than the step (a status read late) is not cut.
        assert!((step_cell_s(Duration::from_millis(1), 1.2, 200.0) - 1.2).abs() < 1e-9);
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
        let on_table = |p: &Vector3<f64>| over_table(&table, p);
        let seen = |eye: Vector3<f64>, mark: Vector3<f64>| {
            let d = mark - eye;
            conveyed(&eye, &d.normalize(), d.norm(), &in_bin, &on_table)
        };
        // From over the bin, a mark on the table 45 mm from its edge (random 10001): the ray
        // passes over the bin's space, the mark may be on the table.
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
        // both on the way (random 10010: a column there blocked the way into the bin).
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
    fn a_tour_of_many_views_visits_each_once_nearest_first() {
        let at = |x: f64| {
            Transform::from_parts(
                Translation3::new(x, 0.0, 0.4),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
            )
        };
        let xs = [0.9, 0.1, 0.5, 0.3, 0.7, 0.2, 0.8, 0.4, 0.6, 1.0, 0.0, 1.1];
        let poses: Vec<Transform> = xs.iter().map(|&x| at(x)).collect();
        let tour = shortest_tour(&at(-0.05), &poses);
        let visited: Vec<f64> = tour.iter().map(|&k| xs[k]).collect();
        let mut sorted = xs.to_vec();
        sorted.sort_by(f64::total_cmp);
        assert_eq!(visited, sorted);
    }

    #[test]
    fn the_shortest_tour_goes_round_the_circle_from_the_nearest_view() {
        let at = |deg: f64| {
            let a = deg.to_radians();
            Transform::from_parts(
                Translation3::new(0.5 + 0.3 * a.cos(), 0.3 * a.sin(), 0.4),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, a),
            )
        };
        // The search views' order: across the circle and back.
        let azimuths = [180.0, 135.0, 225.0, 90.0, 270.0, 0.0];
        let poses: Vec<Transform> = azimuths.iter().map(|&d| at(d)).collect();
        let tour = shortest_tour(&at(170.0), &poses);
        let visited: Vec<f64> = tour.iter().map(|&k| azimuths[k]).collect();
        let total = |order: &[usize]| {
            let mut from = at(170.0);
            order.iter().fold(0.0, |sum, &k| {
                let d = travel_m(&from, &poses[k]);
                from = poses[k];
                sum + d
            })
        };
        assert_eq!(visited[0], 180.0, "{visited:?}");
        // Round the circle one way, each neighbour once.
        assert!(
            visited == [180.0, 135.0, 90.0, 0.0, 270.0, 225.0]
                || visited == [180.0, 225.0, 270.0, 0.0, 90.0, 135.0],
            "{visited:?}"
        );
        assert!(total(&tour) < total(&[0, 1, 2, 3, 4, 5]));
        let mut sorted = tour.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, vec![0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn a_straight_move_is_taken_only_over_what_may_be_unseen_and_clear_of_the_known() {
        let moving = clearance::Moving::hand(&HandModel::paper_like(), 0.1);
        let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let hand_at = |x: f64, z: f64| Transform::from_parts(Translation3::new(x, 0.0, z), down);
        // Hand origin heights whose lowest point is 30 mm over, and 30 mm under, the limit.
        let drop = 0.5 - moving.lowest_z(&hand_at(0.0, 0.5));
        let (high, low) = (UNKNOWN_TOP_M + drop + 0.03, UNKNOWN_TOP_M + drop - 0.03);
        // The table under the whole way, from x = 0.2 to 0.8.
        let table = Table {
            robot_from_table: Transform::translation(0.2, -0.3, 0.0),
            size_m: [0.6, 0.6],
            thickness_m: 0.02,
            sigma_m: 0.001,
        };
        let (a, b) = (hand_at(0.3, high), hand_at(0.7, high));
        assert!(straight_over_unknown(&moving, &a, &b, &[], &table));
        assert!(!straight_over_unknown(
            &moving,
            &a,
            &hand_at(0.7, low),
            &[],
            &table
        ));
        // Low beside the table (in front of its near edge): free; low into it: not.
        let (c, d) = (hand_at(-0.05, low), hand_at(0.0, 0.12));
        assert!(straight_over_unknown(&moving, &c, &d, &[], &table));
        assert!(!straight_over_unknown(
            &moving,
            &c,
            &hand_at(0.3, low),
            &[],
            &table
        ));
        // A known box that reaches up into the way (over the fingertips, to the palm).
        let top = high + 0.10;
        let tall = clearance::KnownBox {
            robot_from_object: Transform::translation(0.5, 0.0, 0.0),
            shape: BoxShape {
                center_m: Vector3::new(0.0, 0.0, top / 2.0),
                half_extents_m: Vector3::new(0.06, 0.06, top / 2.0),
            },
        };
        assert!(!straight_over_unknown(&moving, &a, &b, &[tall], &table));
    }

    #[test]
    fn a_move_that_cannot_go_straight_rises_only_as_high_as_it_must_or_goes_round_a_corner() {
        let moving = clearance::Moving::hand(&HandModel::paper_like(), 0.1);
        let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let hand_at =
            |x: f64, y: f64, z: f64| Transform::from_parts(Translation3::new(x, y, z), down);
        let drop = 0.5 - moving.lowest_z(&hand_at(0.0, 0.0, 0.5));
        let high = UNKNOWN_TOP_M + drop + 0.03;
        let table = Table {
            robot_from_table: Transform::translation(0.3, -0.3, 0.0),
            size_m: [0.6, 0.6],
            thickness_m: 0.02,
            sigma_m: 0.001,
        };
        let safe_z = 0.6;
        let first_clear = |from: &Transform, to: &Transform| {
            low_ways(from, to, &table, safe_z)
                .into_iter()
                .find(|r| way_over_unknown(&moving, from, r, &[], &table))
        };
        // Low in front of the near edge to high over the table: straight up to the
        // target's height, then across (not up to the safe height).
        let (low, over) = (hand_at(0.15, 0.0, 0.12), hand_at(0.5, 0.0, high));
        assert!(!straight_over_unknown(&moving, &low, &over, &[], &table));
        let r = first_clear(&low, &over).expect("a way");
        assert_eq!(r.len(), 2, "{r:?}");
        assert!((r[0].translation.z - high).abs() < 1e-9);
        assert_eq!(r[1], over);
        // Low in front of the near edge to low beside the right edge: round the near right
        // corner at that height, outside the table.
        let side = hand_at(0.5, -0.45, 0.12);
        assert!(!straight_over_unknown(&moving, &low, &side, &[], &table));
        let r = first_clear(&low, &side).expect("a way");
        assert_eq!(r.len(), 2, "{r:?}");
        let corner = r[0].translation.vector;
        assert!(corner.x < 0.3 && corner.y < -0.3 && (corner.z - 0.12).abs() < 1e-9);
        // Every way ends at the target, shortest first.
        let ways = low_ways(&low, &side, &table, safe_z);
        assert!(ways.iter().all(|w| w.last() == Some(&side)));
    }

    #[test]
    fn an_unread_sighting_is_a_known_mark_when_its_line_of_sight_passes_the_centre() {
        let spot = Spot {
            point: Vector3::new(0.5, 0.0, 0.05),
            eye: Vector3::new(0.2, 0.0, 0.35),
            dir: Vector3::new(0.3, 0.0, -0.3).normalize(),
            depth_m: 0.3f64.hypot(0.3),
        };
        let across = Vector3::new(0.0, 1.0, 0.0);
        // On the line of sight, nearer or farther than its depth from the size: the same.
        assert!(spot.passes_near(&Vector3::new(0.45, 0.0, 0.1)));
        assert!(spot.passes_near(&(Vector3::new(0.6, 0.0, -0.05) + across * 0.01)));
        // Beside it, or behind the camera: another mark.
        assert!(!spot.passes_near(&(Vector3::new(0.5, 0.0, 0.05) + across * 0.02)));
        assert!(!spot.passes_near(&Vector3::new(0.1, 0.0, 0.45)));
    }

    #[test]
    fn an_estimate_is_precise_when_every_standard_deviation_is_small() {
        let deg = std::f64::consts::PI / 180.0;
        let cov = |sigma: [f64; 6]| {
            let mut c = [0.0; 36];
            for (k, s) in sigma.iter().enumerate() {
                c[k * 7] = s * s;
            }
            c
        };
        assert!(precise(&cov([
            5e-5,
            5e-5,
            9e-5,
            0.05 * deg,
            0.05 * deg,
            0.09 * deg
        ])));
        assert!(
            !precise(&cov([5e-5, 2e-4, 5e-5, 0.05 * deg, 0.05 * deg, 0.05 * deg])),
            "0.2 mm in y"
        );
        assert!(
            !precise(&cov([5e-5, 5e-5, 5e-5, 0.05 * deg, 0.2 * deg, 0.05 * deg])),
            "0.2° about y"
        );
    }
}
