//! One step of the cell at a time: a move, the gripper, a capture; the recovery from what is
//! not the request's doing (a controller fault, a perception crash); and the cell time each
//! step takes, in the paper's categories.

use std::time::{Duration, Instant};

use shm_schema::{
    AbortCause, ControllerMode, FrameReport, GripperObjectStatus, MotionKind, RefusalCode,
};

use super::{Failure, ProcWatch, Step, Task};
use crate::link::{self, Outcome, SupervisorLink, WaitError, request};
use crate::planning::HandModel;
use crate::planning::frames::{Transform, shm_pose_from_transform, transform_from_shm_pose};
use crate::shown;

impl Task<'_> {
    /// Waits for the controller to hold with a ready gripper (the cell's ready timeout).
    pub(super) fn wait_ready(&mut self) -> Step<()> {
        let procs = &mut *self.procs;
        let within = self.cfg.tuning.ready_timeout_s;
        // Requests are admitted only from the process whose heartbeat the controller holds:
        // the first is sent once it holds ours (on a loaded machine the first beat can
        // reach it after the controller says it is holding).
        let opened_ns = self.link.opened_ns;
        let ok = self.link.wait_state(
            Duration::from_secs_f64(within),
            &mut ProcWatch(procs),
            |s| {
                s.gripper.ready == 1
                    && ControllerMode::from_raw(s.mode) == Some(ControllerMode::Holding)
                    && s.arm_report_ns > 0
                    && s.supervisor_heartbeat_ns >= opened_ns
            },
        )?;
        if !ok {
            return Err(Failure(format!(
                "the controller did not report holding with a ready gripper and this supervisor's heartbeat within {within} s"
            )));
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
    pub(super) fn arm_step_cell_s(&self, wall: Duration, moved_before: f64) -> f64 {
        step_cell_s(
            wall,
            self.link.moved_cell_s - moved_before,
            self.cfg.time_scale,
        )
    }

    pub(super) fn motion_timeout(&self, distance_m: f64, speed_m_s: f64) -> Duration {
        let (factor, extra) = (
            self.cfg.tuning.motion_timeout_factor,
            self.cfg.tuning.motion_timeout_extra_s,
        );
        let cell = distance_m / speed_m_s.max(1e-3) * factor + extra;
        Duration::from_secs_f64(cell / self.cfg.time_scale + extra)
    }

    pub(super) fn hand_pose(&self) -> Option<Transform> {
        self.link
            .last_state
            .as_ref()
            .and_then(|s| transform_from_shm_pose(&s.measured_tcp))
    }

    /// One MoveTo, the time charged to `search` or motion.
    pub(super) fn move_to(&mut self, target: &Transform, search: bool, what: &str) -> Step<()> {
        let from = self.hand_pose().unwrap_or(*target);
        let d = (target.translation.vector - from.translation.vector).norm()
            + 0.2 * from.rotation.angle_to(&target.rotation);
        tracing::debug!(
            "{what}: move to {:?} rpy {:?}",
            target.translation.vector.as_slice(),
            target.rotation.euler_angles()
        );
        let mut req = request(MotionKind::MoveTo, shm_pose_from_transform(target));
        req.speed_m_s = self.cfg.tuning.speed_m_s;
        let t = Instant::now();
        let moved_before = self.link.moved_cell_s;
        let timeout = self.motion_timeout(d, self.cfg.tuning.speed_m_s);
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
    /// recorded; a trial gives up after the cell's `max_recoveries`.
    pub(super) fn execute_recovering(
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
            if self.rec.recoveries.len() >= self.cfg.tuning.max_recoveries {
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
    pub(super) fn opening(&self) -> f64 {
        self.link
            .last_state
            .as_ref()
            .map_or(HandModel::paper_like().max_opening_m, |s| {
                s.gripper.opening_m
            })
    }

    pub(super) fn gripper(&mut self, opening_m: f64, what: &str) -> Step<GripperObjectStatus> {
        let mut req = request(MotionKind::Gripper, shm_schema::Pose::IDENTITY);
        req.jaw_opening_m = opening_m;
        let speed = self.cfg.tuning.jaw_speed_m_s;
        req.speed_m_s = speed;
        let opening = |link: &SupervisorLink| link.last_state.map(|s| s.gripper.opening_m);
        let before = opening(self.link);
        let t = Instant::now();
        let timeout = Duration::from_secs_f64(self.cfg.tuning.gripper_timeout_s);
        let outcome = self.execute_recovering(req, timeout, what)?;
        // The jaws' travel at their speed, and the rest of the step as the wall time it
        // took, as for the arm: the gripper's status is polled every 10 ms of wall time, 2 s
        // of cell time at scale 200, and scaling the whole step counted that wait too.
        let cell = match (before, opening(self.link)) {
            (Some(a), Some(b)) => {
                step_cell_s(t.elapsed(), (b - a).abs() / speed, self.cfg.time_scale)
            }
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

    /// A capture at the current pose; a perception crash is survived by restarting it and
    /// capturing again (its fused state is lost: the search starts over).
    pub(super) fn capture(&mut self, frames: u32, zoom: f64) -> Step<Vec<FrameReport>> {
        for attempt in 0..3 {
            self.captures += 1;
            self.procs.maybe_kill_perception(self.captures);
            let timeout =
                Duration::from_secs_f64(self.cfg.tuning.capture_timeout_s + f64::from(frames));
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
                            self.cfg.tuning.frame_time_s + (read - qr);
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
        // A hung virtual cell leaves no frames to measure whatever perception does.
        if let Some(hung) = self.link.sim_hung() {
            let _ = self.link.stop();
            return Err(Failure(hung));
        }
        tracing::warn!("{why}: restarting perception");
        self.rec
            .recoveries
            .push(format!("{why}: perception restarted"));
        self.link.stop()?;
        // Nothing moves while perception is down: wait for the arm to hold still, and
        // record what the controller said.
        let still = self
            .link
            .wait_state(RESTART_HOLD_TIMEOUT, &mut link::NoWatch, |s| {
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
        self.link.perception_restarted();
        self.procs
            .restart_perception()
            .map_err(|e| Failure(format!("{why}; restarting perception failed: {e:#}")))?;
        self.rec.perception_restarts += 1;
        // Its fusion state is gone: what it knew must be measured again.
        self.estimates.clear();
        self.edges_seen.clear();
        self.edges_taken = false;
        self.link.object_inbox.clear();
        if self.rec.perception_restarts > self.cfg.tuning.max_perception_restarts {
            return Err(Failure(format!(
                "{why}: perception restarted {} times in one trial",
                self.rec.perception_restarts
            )));
        }
        Ok(())
    }
}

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
    /// machine: the arm was stopped, nothing was seen; the controller watches it again when
    /// the request is sent again; `recovery_of`'s tests).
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

/// Before perception is restarted the arm must hold still within this (wall time): it
/// brakes to a stop in well under a second of cell time.
const RESTART_HOLD_TIMEOUT: Duration = Duration::from_secs(2);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::Refusal;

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
}
