//! A pick: where the object can go in its container (before anything moves), the look at a
//! standoff the sensors do not watch the way to, the approach with fallbacks and the trips
//! past known neighbours, grasp, lift, convey, release.

use std::time::{Duration, Instant};

use nalgebra::Vector3;
use shm_schema::{
    AbortCause, GripperObjectStatus, MotionRequest, PerceptionCommandKind, RefusalCode,
};

use super::belief::felt_point;
use super::record::ApproachRecord;
use super::routing::Way;
use super::search::Looks;
use super::{Failure, ProcWatch, Step, Task, arr, vec3};
use crate::candidates;
use crate::clearance;
use crate::drops::{Bin, Drop as DropPlace, drop_candidates};
use crate::link::Outcome;
use crate::planning::frames::{Transform, transform_from_shm_pose};
use crate::planning::{Approach, BoxShape, HandModel};

/// How a candidate holds the object: the hand at the grasp, the object in the hand, its box.
struct Hold {
    grasp: Transform,
    hand_from_object: Transform,
    shape: BoxShape,
}

impl Task<'_> {
    /// Tries the candidates in order; true when the object was conveyed.
    pub(super) fn pick(
        &mut self,
        name: &str,
        storage: &str,
        candidates: &[Approach],
    ) -> Step<bool> {
        let Some(bin) = self.cfg.containers.get(storage).copied() else {
            return Err(Failure(format!(
                "no container named {storage:?} in this cell"
            )));
        };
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
            let hold = Hold {
                grasp,
                hand_from_object: grasp.inverse() * robot_from_object,
                shape,
            };
            // Where it can go in its container, before anything moves.
            let drops = match self.drop_places(name, storage, &bin, a.jaw_opening_m, &hold) {
                Ok(drops) => drops,
                Err(why) => {
                    self.rec.approaches.push(skipped(why, None));
                    continue;
                }
            };
            self.set_opening(a.jaw_opening_m, "set the jaw opening")?;
            if self.look_at_standoff(name, &standoff)? {
                // Something new is known there: plan again with it.
                self.rec.approaches.push(skipped(
                    "the look at the standoff found an object not known".into(),
                    None,
                ));
                self.replan = true;
                return Ok(false);
            }
            let obstacles = self.known_boxes();
            let moving = clearance::Moving::hand(&HandModel::paper_like(), a.jaw_opening_m);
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
            let unknown = self.sensors_at_standoff(&mut req, a.jaw_opening_m, &mut unwatched)?;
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
            let outcome = self.approach(name, a, req, &mut unwatched)?;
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
                        && let Some(p) = felt_point(
                            &HandModel::paper_like(),
                            a.jaw_opening_m,
                            &at,
                            sensor as usize,
                            distance_m,
                        )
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
            self.grasp_and_convey(name, storage, a.jaw_opening_m, &hold, &drops)?;
            return Ok(true);
        }
        Ok(false)
    }

    /// The places in `bin` (the container `storage`) the object `name`, held as `hold`, can
    /// be dropped at and carried into from where it is lifted, released at `release_m`; why
    /// not when there are none.
    fn drop_places(
        &mut self,
        name: &str,
        storage: &str,
        bin: &Bin,
        release_m: f64,
        hold: &Hold,
    ) -> Result<Vec<DropPlace>, String> {
        let placed = self.placed.get(storage).cloned().unwrap_or_default();
        let link = &mut self.link;
        let drops = drop_candidates(
            &HandModel::paper_like(),
            &hold.grasp,
            &hold.hand_from_object,
            &hold.shape,
            release_m,
            bin,
            &self.cfg.packing,
            &placed,
            &mut || {
                let _ = link.tick();
            },
        );
        if drops.is_empty() {
            return Err(format!("no room left in {storage} for it held this way"));
        }
        // Of those, the places the hand can carry it into, from where it lifts it: a
        // grasp after which it cannot be put away leaves it stuck in the hand (random
        // scene 10132: a bottle held from the side, past a box beside the bin).
        let t = Instant::now();
        let drops = self.reachable_drops(name, hold, drops);
        self.rec.time.planning_s += t.elapsed().as_secs_f64();
        if drops.is_empty() {
            return Err(format!("no clear way into {storage} for it held this way"));
        }
        Ok(drops)
    }

    /// The `drops` into which the way from the lift (the hand at the grasp raised to the safe
    /// height, as [`Self::rise`] does) is clear for the hand holding object `name` as `hold`,
    /// among what will be known then (everything known but the object).
    fn reachable_drops(
        &mut self,
        name: &str,
        hold: &Hold,
        drops: Vec<DropPlace>,
    ) -> Vec<DropPlace> {
        let closed_m = candidates::width_across_jaw(&hold.shape, &hold.hand_from_object.inverse());
        let held = clearance::Moving::hand(&HandModel::paper_like(), closed_m)
            .carrying(&hold.hand_from_object, &hold.shape);
        let mut lift = hold.grasp;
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

    /// The way down to a standoff of a hand not pointing down is not watched by its sensors
    /// (they look ahead, across the way): looks at that place first, from closer and four
    /// sides, for what the search did not see there; then from views chosen for the marks
    /// there no image has shown yet, if any (a bottle whose one mark faces away from all
    /// four: `scene_10188_…` in tests/tests/scenes.rs). True when that found an object
    /// not known (or lost the object `name`): the plan is to be made again.
    fn look_at_standoff(&mut self, name: &str, standoff: &Transform) -> Step<bool> {
        let down = (standoff.rotation * Vector3::z()).z < -0.9;
        let near = standoff.translation.vector;
        if down
            || self
                .looked
                .iter()
                .any(|q| (q - near).norm() < self.cfg.tuning.standoff_look_reuse_m)
        {
            return Ok(false);
        }
        self.looked.push(near);
        let known = self.estimates.len();
        self.search_at(Looks::Around(near))?;
        self.absorb_perception();
        if self.estimates.len() == known
            && let Some(views) = self.views_of_unshown(
                Some(&near),
                &[],
                self.cfg.tuning.unshown_views_per_search,
                1,
            )
            && !views.is_empty()
        {
            self.search_at(Looks::Views(views))?;
        }
        self.absorb_perception();
        Ok(self.estimates.len() != known || !self.estimates.contains_key(name))
    }

    /// The sensors `req` watches, read at the standoff with the arm settled: each reading
    /// under its trip distance is left out of `req` (and said so in `unwatched`). The sensor,
    /// distance and place of one that sees something no known object (nor the table)
    /// explains: an object not known, right by the hand (jaw at `opening_m`).
    fn sensors_at_standoff(
        &mut self,
        req: &mut MotionRequest,
        opening_m: f64,
        unwatched: &mut Vec<String>,
    ) -> Step<Option<(usize, f64, Vector3<f64>)>> {
        // Fresh readings at the standoff, the arm settled.
        {
            let procs = &mut *self.procs;
            self.link
                .idle(Duration::from_millis(20), &mut ProcWatch(procs))?;
        }
        let hand = HandModel::paper_like();
        let mut unknown = None;
        if let (Some(st), Some(here)) = (self.link.last_state, self.hand_pose()) {
            for i in 0..(st.sensor_count as usize).min(st.sensors.len()) {
                let d = f64::from(st.sensors[i].distance_m);
                if req.watched_sensors & (1 << i) != 0
                    && d < req.trip_distance_m + self.cfg.tuning.standoff_sensor_margin_m
                {
                    if let Some(p) = felt_point(&hand, opening_m, &here, i, d)
                        && !self.explained(&p)
                    {
                        unknown = Some((i, d, p));
                    }
                    req.watched_sensors &= !(1 << i);
                    unwatched.push(format!("sensor {i} ({:.0} mm)", d * 1e3));
                }
            }
        }
        Ok(unknown)
    }

    /// The approach of candidate `a` to object `name` (`req`, from its standoff), asked
    /// again when refused for a sensor or the arm's stream late for a moment, and gone on
    /// past a trip on a known neighbour (that sensor left out, said so in `unwatched`). Its
    /// outcome, its time charged to motion.
    fn approach(
        &mut self,
        name: &str,
        a: &Approach,
        mut req: MotionRequest,
        unwatched: &mut Vec<String>,
    ) -> Step<Outcome> {
        let hand = HandModel::paper_like();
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
                    if tries < APPROACH_RETRIES
                        && w.is(&[RefusalCode::SensorSilent, RefusalCode::ArmFeedbackStale]) =>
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
                } if passed < NEIGHBOUR_TRIPS_PASSED
                    && req.watched_sensors & !(1u32 << (*sensor).min(31)) != 0
                    && transform_from_shm_pose(tcp)
                        .and_then(|at| {
                            felt_point(&hand, a.jaw_opening_m, &at, *sensor as usize, *distance_m)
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
                                && d < req.trip_distance_m
                                    + self.cfg.tuning.standoff_sensor_margin_m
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
        Ok(outcome)
    }

    /// At the grasp: closes the jaws, lifts the object `name` held as `hold` straight up,
    /// carries it into the first of `drops` in `storage` with a clear way and releases it
    /// (to `release_m`); then it is picked.
    fn grasp_and_convey(
        &mut self,
        name: &str,
        storage: &str,
        release_m: f64,
        hold: &Hold,
        drops: &[DropPlace],
    ) -> Step<()> {
        let hand = HandModel::paper_like();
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
        let held = clearance::Moving::hand(&hand, self.opening())
            .carrying(&hold.hand_from_object, &hold.shape);
        // Lift straight up first, then convey.
        self.rise(&held, "lift")?;
        let obstacles = self.known_boxes();
        let mut dropped = None;
        for d in drops {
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
        self.gripper(release_m, "release")?;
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
        Ok(())
    }
}

/// An approach refused because a sensor or the arm's stream was late for a moment is asked
/// again this many times (200 ms of wall time apart) before its refusal stands.
const APPROACH_RETRIES: u32 = 3;

/// Trips on known neighbours an approach goes on past, at most (each leaves a sensor out).
const NEIGHBOUR_TRIPS_PASSED: u32 = 3;
