//! The supervisor's ports on the cell bus, and the blocking steps it is built from: move,
//! approach, grip, capture. Every wait polls with a deadline and marks the task's progress,
//! which keeps the supervisor's heartbeat going ([`super::heartbeat`]; the controller stops
//! the arm when it stops), and every step ends with an outcome that says what happened —
//! never a silent hang.
//!
//! Requests: this process is the controller's one trusted writer (`controller/requests`
//! allows one publisher; each request carries this process's id, which the controller checks
//! against the heartbeat's). The queue never overwrites: a request that cannot be delivered
//! fails here ([`WaitError::Undelivered`]), and a Stop is retried for [`STOP_RETRY_BUDGET`],
//! then escalated — the heartbeat is halted, so the controller stops the arm on its own —
//! and reported ([`WaitError::StopUndelivered`]). A request the controller refuses as stale
//! (it waited too long somewhere) is sent again, a few times, with a new id.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::SendError;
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
        Some(ArmFaultCause::SetpointsNotApplied) => {
            parts.push("the arm stopped applying the setpoints it was sent".to_owned());
        }
        Some(ArmFaultCause::FollowingError) => {
            parts.push("the arm strayed from the path of its setpoints".to_owned());
        }
        Some(ArmFaultCause::ArmBus) => {
            parts.push("the arm's CAN bus reported bus-off or error-passive".to_owned());
        }
        Some(ArmFaultCause::SensorBus) => {
            parts.push("the sensors' CAN bus reported bus-off or error-passive".to_owned());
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

/// The controller's newest state may be this old before it counts as hung: a thousand of
/// its iterations (it publishes one each), well past any scheduling delay of a loaded
/// machine, and well before a person would wonder why the arm stands.
pub const CONTROLLER_SILENT: Duration = Duration::from_secs(1);

/// How long a Stop that cannot be delivered is retried before the heartbeat is halted.
/// Each attempt on a full queue itself waits the catalogue's `FailSender` time.
pub const STOP_RETRY_BUDGET: Duration = Duration::from_secs(1);

/// How many times a request refused as stale is sent again.
const STALE_RETRIES: u32 = 2;

/// Request and capture ids: one counter for the process, so that a second link in the same
/// process (the demo's next trial, a run attached again) never reuses an id the controller
/// has already taken from this process (it refuses ids that do not increase).
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn fresh_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

/// Why a request did not reach the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Undelivered {
    /// No controller has `controller/requests` open.
    NoReader,
    /// The controller's queue stayed full for the catalogue's wait: it is not reading.
    QueueFull,
    Failed(SendError),
}

impl Undelivered {
    fn describe(self, service: &str) -> String {
        match self {
            Undelivered::NoReader => format!("no controller reads {service:?}"),
            Undelivered::QueueFull => {
                let spec = catalogue::MOTION_REQUESTS;
                let wait_ms = match spec.overflow {
                    catalogue::Overflow::FailSender { wait_ns } => wait_ns / 1_000_000,
                    catalogue::Overflow::DropOldest => 0,
                };
                format!(
                    "the controller's queue on {service:?} stayed full ({} requests unread) \
                     for {wait_ms} ms: the controller is not reading",
                    spec.subscriber_buffer
                )
            }
            Undelivered::Failed(e) => format!("sending on {service:?} failed: {e:?}"),
        }
    }
}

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
    /// A request could not be handed to the controller (nothing was sent).
    #[error("request not delivered: {0}")]
    Undelivered(String),
    /// A Stop could not be delivered within [`STOP_RETRY_BUDGET`]; the heartbeat was halted
    /// so that the controller stops the arm by itself.
    #[error("{0}")]
    StopUndelivered(String),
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
    /// Full name of `controller/requests`, for messages.
    requests_service: String,
    seq: u64,
    /// `Stamp::seq` of the requests, their own numbering (the controller counts its gaps as
    /// requests lost).
    request_seq: u64,
    /// This process: the sender of every request, as the heartbeat names it.
    pid: u32,
    /// Request sends that failed (each also reported as an error).
    pub requests_undelivered: u64,
    /// The newest controller state.
    pub last_state: Option<ControllerState>,
    /// Cell time the arm has moved for in the requests executed so far, as the controller's
    /// motion generator ran them ([`ControllerState::motion_elapsed_s`]).
    pub moved_cell_s: f64,
    /// Mark observations received, in order (drained by the task).
    pub mark_inbox: Vec<MarkObservation>,
    /// Object estimates received, in order (drained by the task).
    pub object_inbox: Vec<ObjectEstimate>,
    /// When this link opened (`CLOCK_MONOTONIC`): a heartbeat the controller accepted since
    /// is this supervisor's.
    pub opened_ns: u64,
    /// Perception's and the virtual cell's heartbeats.
    beats: crate::silence::Beats,
}

impl std::fmt::Debug for SupervisorLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SupervisorLink")
            .field("requests_service", &self.requests_service)
            .field("request_seq", &self.request_seq)
            .finish()
    }
}

impl SupervisorLink {
    /// Opens the supervisor's ports on `instance`: the request queue first (it allows one
    /// writer, so a second supervisor fails here, told which process holds it), then the
    /// heartbeat, whose first beat is out when this returns.
    pub fn open(instance: &str) -> anyhow::Result<Self> {
        let bus = CellBus::open(instance, "supervisor")?;
        let opened_ns = shm_schema::time::monotonic_ns();
        Ok(Self {
            opened_ns,
            requests_service: bus.service_name(catalogue::MOTION_REQUESTS.name, None),
            requests: bus.publisher(&catalogue::MOTION_REQUESTS)?,
            heartbeat: HeartbeatPacer::start(instance, PROGRESS_BOUND)?,
            captures: bus.publisher(&catalogue::CAPTURE_REQUESTS)?,
            commands: bus.publisher(&catalogue::PERCEPTION_COMMANDS)?,
            state: bus.subscriber(&catalogue::CONTROLLER_STATE)?,
            aborts: bus.subscriber(&catalogue::ABORT_EVENTS)?,
            reports: bus.subscriber(&catalogue::FRAME_REPORTS)?,
            marks: bus.subscriber(&catalogue::MARK_OBSERVATIONS)?,
            objects: bus.subscriber(&catalogue::OBJECT_ESTIMATES)?,
            beats: crate::silence::Beats::open(&bus, opened_ns)?,
            _bus: bus,
            seq: 0,
            request_seq: 0,
            pid: std::process::id(),
            requests_undelivered: 0,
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
        self.beats.drain().map_err(WaitError::Bus)?;
        Ok(())
    }

    /// Why the controller or the virtual cell counts as hung, if one does.
    fn hung(&self) -> Option<String> {
        self.controller_hung().or_else(|| self.sim_hung())
    }

    /// Why the virtual cell counts as hung, if it does ([`crate::silence::SIM_SILENT`]).
    pub fn sim_hung(&self) -> Option<String> {
        let now = shm_schema::time::monotonic_ns();
        self.beats
            .sim
            .hung("cell-sim", now, crate::silence::SIM_SILENT)
    }

    /// Why perception counts as hung, if it does ([`crate::silence::PERCEPTION_SILENT`]).
    pub fn perception_hung(&self) -> Option<String> {
        let now = shm_schema::time::monotonic_ns();
        self.beats
            .perception
            .hung("cell-perception", now, crate::silence::PERCEPTION_SILENT)
    }

    /// Perception is being restarted: the old one's heartbeats no longer count.
    pub fn perception_restarted(&mut self) {
        self.beats
            .perception_restarted(shm_schema::time::monotonic_ns());
    }

    /// Why the controller counts as hung, if it does: it publishes its state every
    /// iteration, so a newest state older than [`CONTROLLER_SILENT`] is a controller that no
    /// longer runs (stopped, SIGSTOP, or starved), though it lives. Asked after the process
    /// watch, which names a controller that died.
    fn controller_hung(&self) -> Option<String> {
        let s = self.last_state.as_ref()?;
        let age_ns = shm_schema::time::monotonic_ns().saturating_sub(s.stamp.tov_ns);
        (age_ns > CONTROLLER_SILENT.as_nanos() as u64).then(|| {
            format!(
                "cell-controller hung: its newest state is {} ms old (stopped, or starved of CPU); \
                 the arm's own watchdog stops the arm",
                age_ns / 1_000_000
            )
        })
    }

    /// Keeps ticking for `d` (heartbeat alive).
    pub fn idle(&mut self, d: Duration, watch: &mut dyn Watch) -> Result<(), WaitError> {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.tick()?;
            if let Some(why) = watch.check().or_else(|| self.hung()) {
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
            if let Some(why) = watch.check().or_else(|| self.hung()) {
                return Err(WaitError::Interrupted(why));
            }
            if Instant::now() >= end {
                return Ok(false);
            }
            std::thread::sleep(POLL);
        }
    }

    /// Sends `req` with a fresh id, this process as its sender and a fresh stamp; returns
    /// the id. A Stop is retried and escalated ([`Self::stop`]); any other request that
    /// cannot be delivered is an error at once.
    fn send(&mut self, mut req: MotionRequest) -> Result<u64, WaitError> {
        let id = fresh_id();
        req.request_id = id;
        req.sender_pid = self.pid;
        self.request_seq += 1;
        req.stamp = Stamp {
            tov_ns: shm_schema::time::monotonic_ns(),
            seq: self.request_seq,
        };
        if MotionKind::from_raw(req.kind) == Some(MotionKind::Stop) {
            self.deliver_stop(&req)?;
            return Ok(id);
        }
        self.deliver(&req).map_err(|u| {
            WaitError::Undelivered(format!(
                "request {id} ({:?}): {}",
                MotionKind::from_raw(req.kind),
                u.describe(&self.requests_service)
            ))
        })?;
        Ok(id)
    }

    /// One attempt to hand `req` to the controller.
    fn deliver(&mut self, req: &MotionRequest) -> Result<(), Undelivered> {
        let result = match self.requests.send_copy(*req) {
            Ok(0) => Err(Undelivered::NoReader),
            Ok(_) => Ok(()),
            Err(SendError::UnableToDeliver) => Err(Undelivered::QueueFull),
            Err(e) => Err(Undelivered::Failed(e)),
        };
        if result.is_err() {
            self.requests_undelivered += 1;
        }
        result
    }

    /// Delivers a Stop: retried while the controller's queue is full, for up to
    /// [`STOP_RETRY_BUDGET`]; when it cannot be delivered (no controller reads the queue, or
    /// it stayed full), the heartbeat is halted — the controller stops the arm when its
    /// heartbeat timeout runs out, and refuses motion until a new supervisor's Reset — and
    /// the error says so.
    fn deliver_stop(&mut self, req: &MotionRequest) -> Result<(), WaitError> {
        let start = Instant::now();
        let mut attempts = 0u32;
        loop {
            attempts += 1;
            let why = match self.deliver(req) {
                Ok(()) => {
                    if attempts > 1 {
                        tracing::warn!(
                            "Stop {} delivered at attempt {attempts}, after {} ms",
                            req.request_id,
                            start.elapsed().as_millis()
                        );
                    }
                    return Ok(());
                }
                Err(why) => why,
            };
            if why == Undelivered::NoReader || start.elapsed() >= STOP_RETRY_BUDGET {
                self.heartbeat.halt();
                let text = format!(
                    "Stop {} could not be delivered ({attempts} attempts over {} ms): {}. The \
                     supervisor heartbeat is stopped: the controller stops the arm when its \
                     heartbeat timeout runs out (the arm's own watchdog, if the controller is \
                     not running)",
                    req.request_id,
                    start.elapsed().as_millis(),
                    why.describe(&self.requests_service)
                );
                tracing::error!("{text}");
                return Err(WaitError::StopUndelivered(text));
            }
            std::thread::sleep(POLL);
        }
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
        let mut stale = 0;
        let (id, mut outcome) = loop {
            let id = self.send(req)?;
            let outcome = self.await_outcome(id, timeout, watch);
            match &outcome {
                // It waited too long between here and the controller (a starved process):
                // nothing was done, so ask again, as a new request.
                Ok(Outcome::Refused(r)) if r.is(&[RefusalCode::Stale]) && stale < STALE_RETRIES => {
                    stale += 1;
                    tracing::warn!("request {id} refused as stale ({r}): sending it again");
                }
                _ => break (id, outcome),
            }
        };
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
            if let Some(why) = watch.check().or_else(|| self.hung()) {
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

    /// Asks the controller to stop, without waiting for the arm. Never dropped silently: a
    /// Stop that cannot be delivered is retried, then escalated (the heartbeat is halted)
    /// and reported as [`WaitError::StopUndelivered`].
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
        let id = fresh_id();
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
            if let Some(why) = (watch.check())
                .or_else(|| self.hung())
                .or_else(|| self.perception_hung())
            {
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
        sender_pid: 0,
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
