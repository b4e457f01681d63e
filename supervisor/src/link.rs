//! The supervisor's ports on the cell bus, and the blocking steps it is built from: move,
//! approach, grip, capture. Every wait polls with a deadline and marks the task's progress,
//! which keeps the supervisor's heartbeat going ([`super::heartbeat`]; the controller stops
//! the arm when it stops), and every step ends with an outcome that says what happened —
//! never a silent hang.

use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::heartbeat::{HeartbeatPacer, PROGRESS_BOUND};
use crate::planning::frames::transform_from_shm_pose;
use drivers::protocol::arm_can;
use shm_schema::{
    AbortCause, AbortEvent, ArmFaultCause, CaptureRequest, CellBus, ControllerMode,
    ControllerState, FrameReport, GripperFaultCause, GripperObjectStatus, MarkObservation,
    MotionKind, MotionRequest, Name, ObjectEstimate, PerceptionCommand, PerceptionCommandKind,
    Pose, RefusalCode, Stamp, catalogue,
};

/// What a controller in mode `Fault` says about why: the arm's cause (with the arm's own
/// error code) and the gripper's, whichever is set.
pub fn fault_description(s: &ControllerState) -> String {
    let mut parts = Vec::new();
    match ArmFaultCause::from_raw(s.arm_fault_cause) {
        Some(ArmFaultCause::None) => {}
        Some(ArmFaultCause::Device) => {
            let code = u8::try_from(s.arm_error_code).unwrap_or(u8::MAX);
            parts.push(format!(
                "the arm faulted: {} (error {})",
                arm_can::error_code::describe(code),
                s.arm_error_code
            ));
        }
        Some(ArmFaultCause::FeedbackLost) => {
            parts.push("the arm's feedback stopped arriving".to_owned());
        }
        None => parts.push(format!("arm fault cause {}", s.arm_fault_cause)),
    }
    match GripperFaultCause::from_raw(s.gripper.fault_cause) {
        Some(GripperFaultCause::None) => {}
        Some(c) => parts.push(format!(
            "the gripper faulted: {c:?} (fault code {:#04x})",
            s.gripper.fault_code
        )),
        None => parts.push(format!("gripper fault cause {}", s.gripper.fault_cause)),
    }
    if parts.is_empty() {
        "controller fault (no cause reported)".to_owned()
    } else {
        format!("controller fault: {}", parts.join("; "))
    }
}

/// How long [`SupervisorLink::execute`] waits after a motion for feedback of the arm there.
const SETTLE_TIMEOUT: Duration = Duration::from_millis(50);

/// Is the arm's feedback within 0.2 mm and 0.1° of the setpoint last sent?
fn arm_is_at_setpoint(s: &ControllerState) -> bool {
    match (
        transform_from_shm_pose(&s.commanded_tcp),
        transform_from_shm_pose(&s.measured_tcp),
    ) {
        (Some(c), Some(m)) => {
            (c.translation.vector - m.translation.vector).norm() < 2e-4
                && c.rotation.angle_to(&m.rotation) < 0.1f64.to_radians()
        }
        _ => false,
    }
}

/// Poll interval of every wait.
const POLL: Duration = Duration::from_micros(500);

/// A controller's refusal: its code (what the supervisor decides by) and its text (what a
/// person reads). `code` is `None` for a code this build does not know.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub code: Option<RefusalCode>,
    pub why: String,
}

impl Refusal {
    pub fn new(code: RefusalCode, why: impl Into<String>) -> Self {
        Refusal {
            code: Some(code),
            why: why.into(),
        }
    }

    /// One of these codes.
    pub fn is(&self, codes: &[RefusalCode]) -> bool {
        self.code.is_some_and(|c| codes.contains(&c))
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.why)
    }
}

/// How a motion (or gripper) request ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Done,
    /// The controller refused it, with its reason.
    Refused(Refusal),
    /// An approach aborted: which sensor tripped at what distance (or another cause).
    Aborted {
        cause: Option<AbortCause>,
        sensor: u32,
        distance_m: f64,
        tcp: Pose,
    },
    /// The controller went to a fault or lost the supervisor.
    Fault(String),
    /// No answer within the deadline (the request was then stopped).
    Timeout,
}

/// Something that makes the current wait pointless (a process died): checked every poll.
pub trait Watch {
    /// `Some(reason)` to give up the wait.
    fn check(&mut self) -> Option<String>;
}

/// No watch.
#[derive(Debug, Default)]
pub struct NoWatch;

impl Watch for NoWatch {
    fn check(&mut self) -> Option<String> {
        None
    }
}

/// Why a wait ended early.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WaitError {
    #[error("{0}")]
    Interrupted(String),
    #[error("bus: {0}")]
    Bus(String),
}

fn bus_err(e: impl std::fmt::Debug) -> WaitError {
    WaitError::Bus(format!("{e:?}"))
}

/// Everything the supervisor publishes and reads.
pub struct SupervisorLink {
    _bus: CellBus,
    requests: Publisher<ipc::Service, MotionRequest, ()>,
    heartbeat: HeartbeatPacer,
    captures: Publisher<ipc::Service, CaptureRequest, ()>,
    commands: Publisher<ipc::Service, PerceptionCommand, ()>,
    state: Subscriber<ipc::Service, ControllerState, ()>,
    aborts: Subscriber<ipc::Service, AbortEvent, ()>,
    reports: Subscriber<ipc::Service, FrameReport, ()>,
    marks: Subscriber<ipc::Service, MarkObservation, ()>,
    objects: Subscriber<ipc::Service, ObjectEstimate, ()>,
    seq: u64,
    next_id: u64,
    /// The newest controller state.
    pub last_state: Option<ControllerState>,
    /// Cell time the arm has moved for in the requests executed so far, as the controller's
    /// motion generator ran them ([`ControllerState::motion_elapsed_s`]).
    pub moved_cell_s: f64,
    /// Mark observations received, in order (drained by the task).
    pub mark_inbox: Vec<MarkObservation>,
    /// Object estimates received, in order (drained by the task).
    pub object_inbox: Vec<ObjectEstimate>,
}

impl std::fmt::Debug for SupervisorLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SupervisorLink")
            .field("next_id", &self.next_id)
            .finish()
    }
}

impl SupervisorLink {
    pub fn open(instance: &str) -> anyhow::Result<Self> {
        let bus = CellBus::open(instance, "supervisor")?;
        Ok(Self {
            requests: bus.publisher(&catalogue::MOTION_REQUESTS)?,
            heartbeat: HeartbeatPacer::start(instance, PROGRESS_BOUND)?,
            captures: bus.publisher(&catalogue::CAPTURE_REQUESTS)?,
            commands: bus.publisher(&catalogue::PERCEPTION_COMMANDS)?,
            state: bus.subscriber(&catalogue::CONTROLLER_STATE)?,
            aborts: bus.subscriber(&catalogue::ABORT_EVENTS)?,
            reports: bus.subscriber(&catalogue::FRAME_REPORTS)?,
            marks: bus.subscriber(&catalogue::MARK_OBSERVATIONS)?,
            objects: bus.subscriber(&catalogue::OBJECT_ESTIMATES)?,
            _bus: bus,
            seq: 0,
            next_id: 1,
            last_state: None,
            moved_cell_s: 0.0,
            mark_inbox: Vec::new(),
            object_inbox: Vec::new(),
        })
    }

    fn stamp(&mut self) -> Stamp {
        self.seq += 1;
        Stamp {
            tov_ns: shm_schema::time::monotonic_ns(),
            seq: self.seq,
        }
    }

    /// Marks the task's progress (the heartbeat thread beats while it is recent), and
    /// drains the state, marks and objects.
    pub fn tick(&mut self) -> Result<(), WaitError> {
        if let Some(e) = self.heartbeat.failure() {
            return Err(WaitError::Bus(e));
        }
        self.heartbeat.progress();
        while let Some(s) = self.state.receive().map_err(bus_err)? {
            self.last_state = Some(*s);
        }
        while let Some(m) = self.marks.receive().map_err(bus_err)? {
            self.mark_inbox.push(*m);
        }
        while let Some(o) = self.objects.receive().map_err(bus_err)? {
            self.object_inbox.push(*o);
        }
        Ok(())
    }

    /// Keeps ticking for `d` (heartbeat alive).
    pub fn idle(&mut self, d: Duration, watch: &mut dyn Watch) -> Result<(), WaitError> {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.tick()?;
            if let Some(why) = watch.check() {
                return Err(WaitError::Interrupted(why));
            }
            std::thread::sleep(POLL);
        }
        Ok(())
    }

    /// Waits until the controller state satisfies `f`.
    pub fn wait_state(
        &mut self,
        timeout: Duration,
        watch: &mut dyn Watch,
        mut f: impl FnMut(&ControllerState) -> bool,
    ) -> Result<bool, WaitError> {
        let end = Instant::now() + timeout;
        loop {
            self.tick()?;
            if self.last_state.as_ref().is_some_and(&mut f) {
                return Ok(true);
            }
            if let Some(why) = watch.check() {
                return Err(WaitError::Interrupted(why));
            }
            if Instant::now() >= end {
                return Ok(false);
            }
            std::thread::sleep(POLL);
        }
    }

    fn send(&mut self, mut req: MotionRequest) -> Result<u64, WaitError> {
        let id = self.next_id;
        self.next_id += 1;
        req.request_id = id;
        req.stamp = self.stamp();
        self.requests.send_copy(req).map_err(bus_err)?;
        Ok(id)
    }

    /// Sends a request and waits for its end; the cell time the arm moved for it is added
    /// to [`Self::moved_cell_s`].
    pub fn execute(
        &mut self,
        req: MotionRequest,
        timeout: Duration,
        watch: &mut dyn Watch,
    ) -> Result<Outcome, WaitError> {
        // Drop stale abort events first.
        while self.aborts.receive().map_err(bus_err)?.is_some() {}
        let id = self.send(req)?;
        let mut outcome = self.await_outcome(id, timeout, watch);
        let moves_the_arm = matches!(
            MotionKind::from_raw(req.kind),
            Some(MotionKind::MoveTo | MotionKind::Approach)
        );
        if moves_the_arm && matches!(outcome, Ok(Outcome::Done)) {
            outcome = self.await_settled(watch).map(|()| Outcome::Done);
        }
        // The newest state of this request has how long its motion ran (up to a cycle
        // short of the end of an aborted one, whose event can come first).
        if let Some(s) = &self.last_state
            && s.active_request_id == id
        {
            self.moved_cell_s += s.motion_elapsed_s;
        }
        outcome
    }

    /// After a motion is done (its setpoints ended), waits for feedback that has the arm
    /// there: the feedback at that moment can be a report period old (0.2 s of cell time at
    /// scale 200, 100 mm or 30° at full speed), and the next step is planned from where the
    /// arm is. Bounded: an arm that does not arrive is the controller's to judge.
    fn await_settled(&mut self, watch: &mut dyn Watch) -> Result<(), WaitError> {
        let Some(done) = self.last_state.map(|s| s.arm_report_ns) else {
            return Ok(());
        };
        let settled = self.wait_state(SETTLE_TIMEOUT, watch, |s| {
            s.arm_report_ns > done && arm_is_at_setpoint(s)
        })?;
        if !settled {
            tracing::debug!(
                "the arm's feedback did not reach the setpoint within {SETTLE_TIMEOUT:?} of the motion's end"
            );
        }
        Ok(())
    }

    fn await_outcome(
        &mut self,
        id: u64,
        timeout: Duration,
        watch: &mut dyn Watch,
    ) -> Result<Outcome, WaitError> {
        let end = Instant::now() + timeout;
        loop {
            self.tick()?;
            while let Some(a) = self.aborts.receive().map_err(bus_err)? {
                if a.request_id == id {
                    return Ok(Outcome::Aborted {
                        cause: AbortCause::from_raw(a.cause),
                        sensor: a.sensor,
                        distance_m: a.distance_m,
                        tcp: a.tcp,
                    });
                }
            }
            if let Some(s) = &self.last_state {
                if s.completed_request_id == id {
                    return Ok(Outcome::Done);
                }
                if s.refused_request_id == id {
                    return Ok(Outcome::Refused(Refusal {
                        code: RefusalCode::from_raw(s.refusal_code),
                        why: s.refusal.as_str().to_owned(),
                    }));
                }
                match ControllerMode::from_raw(s.mode) {
                    Some(ControllerMode::Fault) => {
                        return Ok(Outcome::Fault(fault_description(s)));
                    }
                    Some(ControllerMode::SupervisorLost) => {
                        return Ok(Outcome::Fault("the controller lost the supervisor".into()));
                    }
                    _ => {}
                }
            }
            if let Some(why) = watch.check() {
                self.stop()?;
                return Err(WaitError::Interrupted(why));
            }
            if Instant::now() >= end {
                self.stop()?;
                return Ok(Outcome::Timeout);
            }
            std::thread::sleep(POLL);
        }
    }

    /// Asks the controller to stop (fire and forget).
    pub fn stop(&mut self) -> Result<(), WaitError> {
        self.send(request(MotionKind::Stop, Pose::IDENTITY))?;
        Ok(())
    }

    /// Acknowledges an abort or fault.
    pub fn reset(&mut self, watch: &mut dyn Watch) -> Result<Outcome, WaitError> {
        self.execute(
            request(MotionKind::Reset, Pose::IDENTITY),
            Duration::from_secs(2),
            watch,
        )
    }

    /// Asks for `frames` frames at the current pose and waits for perception's report of
    /// each; returns the reports (fewer when frames were lost within the timeout).
    pub fn capture(
        &mut self,
        frames: u32,
        zoom: f64,
        timeout: Duration,
        watch: &mut dyn Watch,
    ) -> Result<Vec<FrameReport>, WaitError> {
        while self.reports.receive().map_err(bus_err)?.is_some() {}
        let id = self.next_id;
        self.next_id += 1;
        let stamp = self.stamp();
        self.captures
            .send_copy(CaptureRequest {
                stamp,
                capture_id: id,
                frames,
                reserved: 0,
                zoom,
            })
            .map_err(bus_err)?;
        let mut got = Vec::new();
        let end = Instant::now() + timeout;
        loop {
            self.tick()?;
            while let Some(r) = self.reports.receive().map_err(bus_err)? {
                if r.capture_id == id {
                    got.push(*r);
                }
            }
            if got.iter().any(|r| r.frame_index + 1 >= r.frames_in_capture) {
                // The last frame's report comes after its observations were published:
                // one more drain picks them up.
                self.tick()?;
                return Ok(got);
            }
            if let Some(why) = watch.check() {
                return Err(WaitError::Interrupted(why));
            }
            if Instant::now() >= end {
                return Ok(got);
            }
            std::thread::sleep(POLL);
        }
    }

    /// Tells perception to forget one object or everything.
    pub fn perception_command(
        &mut self,
        kind: PerceptionCommandKind,
        object: &str,
    ) -> Result<(), WaitError> {
        let stamp = self.stamp();
        self.commands
            .send_copy(PerceptionCommand {
                stamp,
                kind: kind as u32,
                reserved: 0,
                object_name: Name::truncated(object),
            })
            .map(|_| ())
            .map_err(bus_err)
    }

    /// The gripper's object status in the newest state.
    pub fn gripper_object(&self) -> Option<GripperObjectStatus> {
        self.last_state
            .as_ref()
            .and_then(|s| GripperObjectStatus::from_raw(s.gripper.object_status))
    }
}

/// A request of `kind` to `target` with every other field neutral.
pub fn request(kind: MotionKind, target: Pose) -> MotionRequest {
    MotionRequest {
        stamp: Stamp::default(),
        request_id: 0,
        kind: kind as u32,
        target,
        speed_m_s: 0.0,
        watched_sensors: 0,
        trip_distance_m: 0.0,
        jaw_opening_m: 0.0,
        grip_force_n: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fault_says_which_device_and_why() {
        let mut s = ControllerState {
            mode: ControllerMode::Fault as u32,
            arm_fault_cause: ArmFaultCause::Device as u32,
            arm_error_code: u32::from(arm_can::error_code::SETPOINT_JUMP),
            ..Default::default()
        };
        let arm = fault_description(&s);
        assert!(
            arm.contains("the arm faulted") && arm.contains("jumped"),
            "{arm}"
        );
        assert!(!arm.contains("gripper"), "{arm}");
        s.arm_fault_cause = ArmFaultCause::None as u32;
        s.gripper.fault_cause = GripperFaultCause::NoResponse as u32;
        let gripper = fault_description(&s);
        assert!(
            gripper.contains("the gripper faulted: NoResponse"),
            "{gripper}"
        );
        assert!(!gripper.contains("arm"), "{gripper}");
        s.gripper.fault_cause = 0;
        assert!(fault_description(&s).contains("no cause reported"));
        s.arm_fault_cause = 77;
        assert!(fault_description(&s).contains("arm fault cause 77"));
    }
}
