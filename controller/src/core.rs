//! The controller's logic, free of I/O: modes, request validation, sensor trips, watchdogs
//! and motion. The hard loop ([`crate::hard_loop`]) feeds it decoded inputs with the time,
//! and sends what it leaves in its [`Outbox`]. Every method is bounded and allocation-free;
//! time is passed in, so tests drive it deterministically.
//!
//! Fail-safe rules, all enforced here:
//! * a watched sensor that reads under the trip distance, reports a bad status, or is silent
//!   past its timeout aborts the approach in the same call that noticed it;
//! * a lost supervisor heartbeat stops any motion; no motion is accepted without one;
//! * missing arm feedback or an arm fault during motion stops the arm;
//! * implausible devices (see [`plausibility`]): a watched sensor whose sample counter stops
//!   advancing (`sensors.max_repeated_counter` frames in a row) aborts an approach
//!   (`AbortCause::SensorFrozen`) and refuses one (`RefusalCode::SensorFrozen`) until the
//!   counter advances; frames that repeat or go back, or name another sensor, are counted
//!   and never used; an arm that, while moving, does not acknowledge the setpoints
//!   (`applied_seq`) or does not follow them within `arm.max_following_error_mm` is stopped
//!   and latches `Fault` (`ArmFaultCause::SetpointsNotApplied` / `FollowingError`) until a
//!   Reset;
//! * a malformed or out-of-workspace request is refused with a reason;
//! * the controller starts in `Holding` with the arm told to halt (and a configured gripper
//!   told to activate);
//! * a gripper that stops answering, reports a major fault, does not finish activating or
//!   does not stop its jaws in time latches mode `Fault`: an arm motion is aborted with a
//!   quick-stop (`AbortCause::GripperFault`), a holding arm leaves streaming mode, a running
//!   Gripper request fails with the reason, and nothing moves until a Reset (which
//!   re-activates the gripper).
//!
//! Time: `now_ns` is wall time (`CLOCK_MONOTONIC`) and every timeout is in wall time; only
//! the motion generator advances in cell time, `dt × time_scale` per tick (1 on a real cell).

use crate::config::{GripperResolved, Resolved};
use crate::geometry::{from_isometry, to_isometry};
use crate::motion::{Segment, SegmentLimits, SegmentStatus};
use drivers::protocol::arm_can::{ArmReport, ArmState, ControlCommand, StopReason};
use drivers::protocol::gripper::{GripperError, GripperFault, GripperStatus, ObjectStatus};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use nalgebra::Isometry3;
use plausibility::{CounterWatch, MotionWatch, SetpointLog, Window};
use shm_schema::{
    AbortCause, AbortEvent, ArmFaultCause, ControllerMode, GripperFaultCause, GripperRequestState,
    GripperState, MAX_SENSORS, MotionKind, MotionRequest, Pose, Reason, RefusalCode, SensorReading,
    Stamp,
};

mod gripper;
pub mod plausibility;

pub use plausibility::{SensorFrameFault, SensorHealth};

/// Marker for "no sensor involved" in an abort.
pub const NO_SENSOR: u32 = u32::MAX;

/// What the plausibility checks of the arm measured so far (for tests and tuning).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ArmPlausibility {
    /// Largest following error judged (metres, cell space).
    pub max_following_error_m: f64,
    /// Largest acknowledgement lag judged (wall ns between sending the setpoint the arm
    /// reported applied and sending the newest one).
    pub max_ack_lag_ns: u64,
    /// Feedback frames whose following error was judged.
    pub following_checks: u64,
}

/// A command for the gripper driver (SI, already validated against the model's ranges).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GripperCommand {
    /// Reset, then activate (the family opens its jaws fully while activating).
    Activate,
    MoveTo {
        opening_m: f32,
        speed_m_s: f32,
        force_n: f32,
    },
    /// Stop the jaws where they are.
    Stop,
}

/// What the loop must send after a call into the core.
#[derive(Debug, Clone, Copy, Default)]
pub struct Outbox {
    /// Send QUICK_STOP first (highest priority).
    pub quick_stop: Option<StopReason>,
    pub control: Option<ControlCommand>,
    pub setpoint: Option<Pose>,
    pub abort: Option<AbortEvent>,
    /// Hand to the gripper driver.
    pub gripper: Option<GripperCommand>,
    /// A request finished or was refused: wake the supervisor.
    pub request_done: bool,
}

impl Outbox {
    pub fn is_empty(&self) -> bool {
        self.quick_stop.is_none()
            && self.control.is_none()
            && self.setpoint.is_none()
            && self.abort.is_none()
            && self.gripper.is_none()
            && !self.request_done
    }
}

/// A Gripper request being executed.
#[derive(Debug, Clone, Copy)]
struct GripperMove {
    request_id: u64,
    /// The opening asked for, as the wire will carry it (rounded to a count).
    opening_m: f32,
    started_ns: u64,
}

/// What the core knows of the gripper.
#[derive(Debug, Clone, Copy)]
struct GripperSlot {
    /// The driver says activation completed (a status read after it, no major fault).
    driver_ready: bool,
    /// An activation was queued and has not completed yet.
    activating: bool,
    /// When the activation's deadline started (the first tick after it was queued).
    activation_started_ns: Option<u64>,
    status: Option<GripperStatus>,
    fault_cause: GripperFaultCause,
    executing: Option<GripperMove>,
    request_id: u64,
    request_state: GripperRequestState,
}

impl GripperSlot {
    fn new() -> Self {
        Self {
            driver_ready: false,
            activating: true,
            activation_started_ns: None,
            status: None,
            fault_cause: GripperFaultCause::None,
            executing: None,
            request_id: 0,
            request_state: GripperRequestState::None,
        }
    }

    fn ready(&self) -> bool {
        self.driver_ready && !self.activating && self.fault_cause == GripperFaultCause::None
    }
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    request_id: u64,
    kind: MotionKind,
    segment: Segment,
    watched: u32,
    trip_distance_m: f64,
    /// The arm's acknowledgements and feedback during this motion.
    arm: MotionWatch,
}

#[derive(Debug, Clone, Copy, Default)]
struct SensorSlot {
    /// The last reading used (its counter advanced).
    last: Option<ProximityReading>,
    received_ns: u64,
    /// Frames used.
    frames: u64,
    counter: CounterWatch,
    index_mismatches: u64,
    last_fault: Option<SensorFrameFault>,
}

/// The controller state machine.
#[derive(Debug, Clone)]
pub struct ControllerCore {
    cfg: Resolved,
    mode: ControllerMode,
    motion: Option<Motion>,
    sensors: [SensorSlot; MAX_SENSORS],
    commanded: Isometry3<f64>,
    measured: Option<Isometry3<f64>>,
    arm_state: Option<ArmState>,
    arm_report_ns: Option<u64>,
    arm_streaming_requested: bool,
    /// Why mode `Fault` was latched for the arm (until a Reset).
    arm_fault_cause: ArmFaultCause,
    /// The arm's error code of its last status frame.
    arm_error_code: u8,
    /// Cell time the current (or last) motion has run.
    motion_elapsed_s: f64,
    heartbeat_ns: Option<u64>,
    active_request_id: u64,
    completed_request_id: u64,
    refused_request_id: u64,
    refusal_code: RefusalCode,
    refusal: Reason,
    aborts: u64,
    /// `None` when no gripper is configured.
    gripper: Option<GripperSlot>,
    /// The setpoints that went onto the bus (the hard loop reports each one).
    setpoints: SetpointLog,
    arm_plausibility: ArmPlausibility,
    /// Frames naming a sensor beyond the configured count (counted, not used).
    unknown_sensor_frames: u64,
    outbox: Outbox,
}

/// A refused request: why, as a code and as text.
struct Refusal {
    code: RefusalCode,
    reason: Reason,
}

fn refused(code: RefusalCode, text: core::fmt::Arguments<'_>) -> Refusal {
    Refusal {
        code,
        reason: refusal(text),
    }
}

fn refusal(text: core::fmt::Arguments<'_>) -> Reason {
    // Formats into a fixed buffer: no allocation.
    let mut buf = heapless::String::<{ shm_schema::REASON_CAPACITY }>::new();
    let _ = core::fmt::write(&mut buf, text);
    Reason::truncated(&buf)
}

impl ControllerCore {
    /// A request the mode does not allow: `Faulted` in `Fault` (reset first), else `Busy`.
    fn mode_refusal_code(&self) -> RefusalCode {
        if self.mode == ControllerMode::Fault {
            RefusalCode::Faulted
        } else {
            RefusalCode::Busy
        }
    }

    /// A controller that comes up stopped: mode `Holding`, a halt queued for the arm, and an
    /// activation queued for the gripper if one is configured.
    pub fn new(cfg: Resolved) -> Self {
        let gripper = cfg.gripper.is_some().then(GripperSlot::new);
        Self {
            cfg,
            mode: ControllerMode::Holding,
            motion: None,
            sensors: [SensorSlot::default(); MAX_SENSORS],
            commanded: Isometry3::identity(),
            measured: None,
            arm_state: None,
            arm_report_ns: None,
            arm_streaming_requested: false,
            arm_fault_cause: ArmFaultCause::None,
            arm_error_code: 0,
            motion_elapsed_s: 0.0,
            heartbeat_ns: None,
            active_request_id: 0,
            completed_request_id: 0,
            refused_request_id: 0,
            refusal_code: RefusalCode::Invalid,
            refusal: Reason::EMPTY,
            aborts: 0,
            gripper,
            setpoints: SetpointLog::new(),
            arm_plausibility: ArmPlausibility::default(),
            unknown_sensor_frames: 0,
            outbox: Outbox {
                control: Some(ControlCommand::Halt),
                gripper: gripper.map(|_| GripperCommand::Activate),
                ..Outbox::default()
            },
        }
    }

    /// Makes `request_id` the one being executed; its motion has not run yet.
    fn begin_request(&mut self, request_id: u64) {
        self.active_request_id = request_id;
        self.motion_elapsed_s = 0.0;
    }

    pub fn config(&self) -> &Resolved {
        &self.cfg
    }

    pub fn mode(&self) -> ControllerMode {
        self.mode
    }

    /// Takes what must be sent now.
    pub fn take_outbox(&mut self) -> Outbox {
        core::mem::take(&mut self.outbox)
    }

    fn is_moving(&self) -> bool {
        self.motion.is_some()
    }

    fn heartbeat_alive(&self, now_ns: u64) -> bool {
        matches!(self.heartbeat_ns, Some(t) if now_ns.saturating_sub(t) <= self.cfg.heartbeat_timeout_ns)
    }

    fn arm_fresh(&self, now_ns: u64) -> bool {
        matches!(self.arm_report_ns, Some(t) if now_ns.saturating_sub(t) <= self.cfg.arm_feedback_timeout_ns)
    }

    // ---- inputs -------------------------------------------------------------------------

    /// A supervisor heartbeat arrived; `sent_ns` is the sender's stamp.
    pub fn on_heartbeat(&mut self, sent_ns: u64) {
        self.heartbeat_ns = Some(self.heartbeat_ns.map_or(sent_ns, |t| t.max(sent_ns)));
    }

    /// An arm status or feedback frame arrived. While moving, a status's `applied_seq` must
    /// name a setpoint sent within the acknowledgement window of the newest one, and the
    /// feedback that follows it must lie within `arm.max_following_error_mm` of the path of
    /// the setpoints sent within the following window up to the applied one
    /// ([`plausibility`]); either failing stops the arm and latches `Fault`.
    pub fn on_arm_report(&mut self, report: ArmReport, now_ns: u64) {
        self.arm_report_ns = Some(now_ns);
        match report {
            ArmReport::Feedback { pose } => {
                let measured = to_isometry(&pose);
                self.measured = Some(measured);
                let Some(m) = self.motion.as_mut() else {
                    return;
                };
                let position = measured.translation.vector.into();
                let bound = self.cfg.arm_max_following_error_m;
                let window = Window::new(self.cfg.arm_following_window_ns, self.cfg.period_ns);
                let judged = m.arm.on_feedback(&self.setpoints, position, bound, window);
                let p = &mut self.arm_plausibility;
                match judged {
                    Ok(None) => {}
                    Ok(Some(error)) => {
                        p.following_checks += 1;
                        p.max_following_error_m = p.max_following_error_m.max(error);
                    }
                    Err(e) => {
                        p.following_checks += 1;
                        p.max_following_error_m = p.max_following_error_m.max(e.0);
                        self.arm_fault(ArmFaultCause::FollowingError, now_ns);
                    }
                }
            }
            ArmReport::Status {
                state,
                error,
                applied_seq,
                ..
            } => {
                self.arm_state = Some(state);
                self.arm_error_code = error;
                if state == ArmState::Fault {
                    if self.is_moving() {
                        self.abort(AbortCause::ArmFault, NO_SENSOR, f64::NAN, now_ns);
                    }
                    if self.arm_streaming_requested || self.mode != ControllerMode::Holding {
                        self.mode = ControllerMode::Fault;
                        self.arm_fault_cause = ArmFaultCause::Device;
                    }
                    self.arm_streaming_requested = false;
                    return;
                }
                let Some(m) = self.motion.as_mut() else {
                    return;
                };
                let window = Window::new(self.cfg.arm_ack_window_ns, self.cfg.period_ns);
                let judged = m.arm.on_status(&self.setpoints, applied_seq, window);
                let p = &mut self.arm_plausibility;
                match judged {
                    Ok(lag) => p.max_ack_lag_ns = p.max_ack_lag_ns.max(lag),
                    Err(lag) => {
                        p.max_ack_lag_ns = p.max_ack_lag_ns.max(lag.0);
                        self.arm_fault(ArmFaultCause::SetpointsNotApplied, now_ns);
                    }
                }
            }
        }
    }

    /// A setpoint went onto the arm bus with wire sequence number `seq` (the hard loop calls
    /// this for every setpoint it transmitted; the plausibility checks of the arm need it).
    pub fn on_setpoint_sent(&mut self, seq: u8, setpoint: &Pose, now_ns: u64) {
        let counter = self.setpoints.record(seq, setpoint.translation_m, now_ns);
        if let Some(m) = self.motion.as_mut() {
            m.arm.on_setpoint_sent(counter, now_ns);
        }
    }

    /// The arm is implausible or silent during a motion: stop it (quick-stop, abort event
    /// `ArmFault`) and latch `Fault` with `cause` until a Reset.
    /// A CAN interface reported a fault of the bus itself (`arm_bus`: the arm's, else the
    /// sensors'): a motion is aborted (`AbortCause::BusFault`) and the controller stays in
    /// `Fault` until a Reset, moving or not; what travels on that bus is not to be trusted.
    pub fn on_bus_fault(&mut self, arm_bus: bool, now_ns: u64) {
        self.abort(AbortCause::BusFault, NO_SENSOR, f64::NAN, now_ns);
        self.arm_streaming_requested = false;
        self.mode = ControllerMode::Fault;
        self.arm_fault_cause = if arm_bus {
            ArmFaultCause::ArmBus
        } else {
            ArmFaultCause::SensorBus
        };
    }

    fn arm_fault(&mut self, cause: ArmFaultCause, now_ns: u64) {
        self.abort(AbortCause::ArmFault, NO_SENSOR, f64::NAN, now_ns);
        self.mode = ControllerMode::Fault;
        self.arm_fault_cause = cause;
    }

    /// A proximity reading arrived; a trip of a watched sensor aborts at once.
    ///
    /// A reading is used only if its sample counter advanced; one that repeats the previous
    /// frame's counter or goes back is counted and dropped, and once
    /// `sensors.max_repeated_counter` such frames came in a row the sensor is frozen: a
    /// watched sensor aborts the approach (`AbortCause::SensorFrozen`). A reading naming a
    /// sensor beyond the configured count (a serial frame's index) is counted and dropped.
    pub fn on_sensor(&mut self, reading: ProximityReading, now_ns: u64) {
        let index = reading.sensor as usize;
        if index >= self.cfg.sensor_count as usize {
            self.unknown_sensor_frames = self.unknown_sensor_frames.saturating_add(1);
            return;
        }
        let max_repeated = self.cfg.sensor_max_repeated_counter;
        let slot = &mut self.sensors[index];
        if !slot.counter.advance(reading.seq) {
            slot.last_fault = Some(SensorFrameFault::CounterNotAdvancing {
                counter: reading.seq,
            });
            if slot.counter.is_frozen(max_repeated)
                && let Some(m) = self.motion
                && m.kind == MotionKind::Approach
                && m.watched & (1 << index) != 0
            {
                self.abort(AbortCause::SensorFrozen, index as u32, f64::NAN, now_ns);
            }
            return;
        }
        slot.last = Some(reading);
        slot.received_ns = now_ns;
        slot.frames += 1;
        if let Some(m) = self.motion
            && m.kind == MotionKind::Approach
            && m.watched & (1 << index) != 0
        {
            if !reading.status.is_trustworthy() {
                self.abort(
                    AbortCause::SensorFault,
                    index as u32,
                    reading.distance_m as f64,
                    now_ns,
                );
            } else if (reading.distance_m as f64) < m.trip_distance_m {
                self.abort(
                    AbortCause::Proximity,
                    index as u32,
                    reading.distance_m as f64,
                    now_ns,
                );
            }
        }
    }

    /// A frame arrived for sensor `sensor` (by its CAN identifier) naming sensor `claimed`
    /// in its payload: a fault of that sensor, counted; the frame is not used.
    pub fn on_sensor_index_mismatch(&mut self, sensor: u8, claimed: u8) {
        if let Some(slot) = self.sensors[..self.cfg.sensor_count as usize].get_mut(sensor as usize)
        {
            slot.index_mismatches = slot.index_mismatches.saturating_add(1);
            slot.last_fault = Some(SensorFrameFault::IndexMismatch { claimed });
        } else {
            self.unknown_sensor_frames = self.unknown_sensor_frames.saturating_add(1);
        }
    }

    /// What the controller judged of sensor `index`'s frames (`None` beyond the count).
    pub fn sensor_health(&self, index: usize) -> Option<SensorHealth> {
        let slot = self.sensors[..self.cfg.sensor_count as usize].get(index)?;
        Some(SensorHealth {
            frozen: slot.counter.is_frozen(self.cfg.sensor_max_repeated_counter),
            not_advancing_run: slot.counter.run(),
            not_advancing_frames: slot.counter.refused(),
            index_mismatches: slot.index_mismatches,
            last_fault: slot.last_fault,
        })
    }

    /// Frames that named a sensor beyond the configured count (not used).
    pub fn unknown_sensor_frames(&self) -> u64 {
        self.unknown_sensor_frames
    }

    /// What the plausibility checks of the arm measured so far.
    pub fn arm_plausibility(&self) -> ArmPlausibility {
        self.arm_plausibility
    }

    /// A motion request arrived; it is started or refused (with the reason in the state).
    pub fn on_request(&mut self, req: &MotionRequest, now_ns: u64) {
        if let Err(r) = self.try_request(req, now_ns) {
            self.refuse(req.request_id, r.code, r.reason);
        }
    }

    /// Refuses request `request_id` without looking at it (request admission, see
    /// [`crate::admission`]): the refusal shows in the state like any other, and nothing
    /// else changes.
    pub fn refuse(&mut self, request_id: u64, code: RefusalCode, reason: Reason) {
        self.refused_request_id = request_id;
        self.refusal_code = code;
        self.refusal = reason;
        self.outbox.request_done = true;
    }

    fn try_request(&mut self, req: &MotionRequest, now_ns: u64) -> Result<(), Refusal> {
        if req.request_id == 0 {
            return Err(refused(
                RefusalCode::Invalid,
                format_args!("request id 0 is reserved"),
            ));
        }
        let Some(kind) = MotionKind::from_raw(req.kind) else {
            return Err(refused(
                RefusalCode::Invalid,
                format_args!("unknown motion kind {}", req.kind),
            ));
        };
        match kind {
            MotionKind::Stop => {
                self.begin_request(req.request_id);
                self.cancel_gripper_move();
                if let Some(m) = self.motion.as_mut() {
                    m.segment.brake(self.cfg.stop_decel_m_s2);
                    self.mode = ControllerMode::Stopping;
                } else {
                    self.completed_request_id = req.request_id;
                    self.outbox.request_done = true;
                }
                Ok(())
            }
            MotionKind::Reset => {
                if !self.heartbeat_alive(now_ns) {
                    return Err(refused(
                        RefusalCode::NoHeartbeat,
                        format_args!("no supervisor heartbeat"),
                    ));
                }
                if self.is_moving() {
                    return Err(refused(
                        RefusalCode::Busy,
                        format_args!("cannot reset while moving"),
                    ));
                }
                if self.arm_state == Some(ArmState::Stopping) {
                    return Err(refused(
                        RefusalCode::Busy,
                        format_args!("arm still decelerating"),
                    ));
                }
                if let Some(g) = self.gripper.as_ref()
                    && let Some(e) = g.executing
                {
                    return Err(refused(
                        RefusalCode::Busy,
                        format_args!("gripper request {} is executing: stop first", e.request_id),
                    ));
                }
                if let Some(g) = self.gripper.as_mut()
                    && g.fault_cause != GripperFaultCause::None
                {
                    // A gripper fault needs the family's reset + activation; the jaws open.
                    g.fault_cause = GripperFaultCause::None;
                    g.driver_ready = false;
                    g.activating = true;
                    g.activation_started_ns = None;
                    self.outbox.gripper = Some(GripperCommand::Activate);
                }
                if self.arm_state == Some(ArmState::Fault) {
                    self.outbox.control = Some(ControlCommand::ResetFault);
                }
                if let Some(m) = self.measured {
                    self.commanded = m;
                }
                self.arm_fault_cause = ArmFaultCause::None;
                self.mode = ControllerMode::Holding;
                self.begin_request(req.request_id);
                self.completed_request_id = req.request_id;
                self.outbox.request_done = true;
                Ok(())
            }
            MotionKind::MoveTo | MotionKind::Approach => self.start_motion(req, kind, now_ns),
            MotionKind::Gripper => self.start_gripper(req, now_ns),
        }
    }

    fn start_motion(
        &mut self,
        req: &MotionRequest,
        kind: MotionKind,
        now_ns: u64,
    ) -> Result<(), Refusal> {
        if self.mode != ControllerMode::Holding {
            return Err(refused(
                self.mode_refusal_code(),
                format_args!("busy in mode {:?}: stop or reset first", self.mode),
            ));
        }
        if !self.heartbeat_alive(now_ns) {
            return Err(refused(
                RefusalCode::NoHeartbeat,
                format_args!("no supervisor heartbeat"),
            ));
        }
        if let Some(g) = self.gripper.as_ref()
            && let Some(e) = g.executing
        {
            return Err(refused(
                RefusalCode::Busy,
                format_args!("gripper request {} is still executing", e.request_id),
            ));
        }
        let Some(measured) = self.measured else {
            return Err(refused(
                RefusalCode::ArmFeedbackStale,
                format_args!("no arm feedback yet"),
            ));
        };
        if !self.arm_fresh(now_ns) {
            return Err(refused(
                RefusalCode::ArmFeedbackStale,
                format_args!("arm feedback is stale"),
            ));
        }
        if matches!(self.arm_state, Some(ArmState::Fault | ArmState::Stopping)) {
            return Err(refused(
                if self.arm_state == Some(ArmState::Fault) {
                    RefusalCode::Faulted
                } else {
                    RefusalCode::Busy
                },
                format_args!("arm is {:?}", self.arm_state),
            ));
        }
        if !req.target.is_valid() {
            return Err(refused(
                RefusalCode::Invalid,
                format_args!("target pose is not finite or not a unit quaternion"),
            ));
        }
        for axis in 0..3 {
            let v = req.target.translation_m[axis];
            if v < self.cfg.workspace_min_m[axis] || v > self.cfg.workspace_max_m[axis] {
                return Err(refused(
                    RefusalCode::OutOfLimits,
                    format_args!(
                        "target {} = {:.1} mm is outside the workspace [{:.0}, {:.0}] mm",
                        ["x", "y", "z"][axis],
                        v * 1e3,
                        self.cfg.workspace_min_m[axis] * 1e3,
                        self.cfg.workspace_max_m[axis] * 1e3
                    ),
                ));
            }
        }
        let limit = match kind {
            MotionKind::Approach => self.cfg.max_approach_speed_m_s,
            _ => self.cfg.max_speed_m_s,
        };
        if !req.speed_m_s.is_finite() || req.speed_m_s < 0.0 {
            return Err(refused(
                RefusalCode::Invalid,
                format_args!("speed {} is not a speed", req.speed_m_s),
            ));
        }
        if req.speed_m_s > limit + 1e-12 {
            return Err(refused(
                RefusalCode::OutOfLimits,
                format_args!(
                    "speed {:.1} mm/s exceeds the limit {:.1} mm/s",
                    req.speed_m_s * 1e3,
                    limit * 1e3
                ),
            ));
        }
        let speed = if req.speed_m_s == 0.0 {
            limit
        } else {
            req.speed_m_s
        };
        if kind == MotionKind::Approach {
            self.check_approach_sensors(req, now_ns)?;
        }
        // Start from where the arm is if it is not streaming: never jump.
        let streaming = self.arm_state == Some(ArmState::Streaming) && self.arm_streaming_requested;
        if !streaming {
            self.commanded = measured;
            self.outbox.control = Some(ControlCommand::EnableStreaming);
            self.arm_streaming_requested = true;
        }
        let segment = Segment::new(
            self.commanded,
            to_isometry(&req.target),
            SegmentLimits {
                cruise_speed_m_s: speed,
                accel_m_s2: self.cfg.max_accel_m_s2,
                max_angular_speed_rad_s: self.cfg.max_angular_speed_rad_s,
            },
        );
        self.motion = Some(Motion {
            request_id: req.request_id,
            kind,
            segment,
            watched: if kind == MotionKind::Approach {
                req.watched_sensors
            } else {
                0
            },
            trip_distance_m: req.trip_distance_m,
            arm: MotionWatch::new(self.commanded.translation.vector.into()),
        });
        self.begin_request(req.request_id);
        self.mode = match kind {
            MotionKind::Approach => ControllerMode::Approaching,
            _ => ControllerMode::Moving,
        };
        Ok(())
    }

    fn check_approach_sensors(&self, req: &MotionRequest, now_ns: u64) -> Result<(), Refusal> {
        let count = self.cfg.sensor_count as u32;
        let all = (1u32 << count) - 1;
        if req.watched_sensors == 0 {
            return Err(refused(
                RefusalCode::Invalid,
                format_args!("an approach must watch at least one sensor"),
            ));
        }
        if req.watched_sensors & !all != 0 {
            return Err(refused(
                RefusalCode::Invalid,
                format_args!(
                    "watched sensor mask {:#x} names sensors beyond the {} configured",
                    req.watched_sensors, count
                ),
            ));
        }
        let trip = req.trip_distance_m;
        if !trip.is_finite() || trip <= 0.0 || trip > self.cfg.max_trip_distance_m {
            return Err(refused(
                RefusalCode::Invalid,
                format_args!(
                    "trip distance {:.1} mm is not in (0, {:.0}] mm",
                    trip * 1e3,
                    self.cfg.max_trip_distance_m * 1e3
                ),
            ));
        }
        for i in 0..count as usize {
            if req.watched_sensors & (1 << i) == 0 {
                continue;
            }
            let slot = &self.sensors[i];
            if slot.counter.is_frozen(self.cfg.sensor_max_repeated_counter) {
                return Err(refused(
                    RefusalCode::SensorFrozen,
                    format_args!(
                        "sensor {i} is frozen: its sample counter has not advanced for {} frames",
                        slot.counter.run()
                    ),
                ));
            }
            let Some(last) = slot.last else {
                return Err(refused(
                    RefusalCode::SensorSilent,
                    format_args!("sensor {i} has sent nothing"),
                ));
            };
            if now_ns.saturating_sub(slot.received_ns) > self.cfg.sensor_timeout_ns {
                return Err(refused(
                    RefusalCode::SensorSilent,
                    format_args!("sensor {i} is silent"),
                ));
            }
            if !last.status.is_trustworthy() {
                return Err(refused(
                    RefusalCode::SensorStatus,
                    format_args!("sensor {i} reports {:?}", last.status),
                ));
            }
            if (last.distance_m as f64) < trip {
                return Err(refused(
                    RefusalCode::SensorUnderTrip,
                    format_args!(
                        "sensor {i} already reads {:.1} mm, under the trip distance",
                        last.distance_m * 1e3
                    ),
                ));
            }
        }
        Ok(())
    }

    // ---- the gripper --------------------------------------------------------------------

    /// Checks every watchdog (wall time), then advances the motion by `dt_s × time_scale` of
    /// cell time (`dt_s` is the wall time since the last tick), queuing the setpoint.
    pub fn tick(&mut self, now_ns: u64, dt_s: f64) {
        self.check_watchdogs(now_ns);
        self.check_gripper_timeouts(now_ns);
        let Some(mut m) = self.motion else {
            // Holding while the arm streams: keep sending the held pose, as external-control
            // interfaces expect a setpoint every cycle (their watchdog faults otherwise).
            if self.arm_streaming_requested && self.mode == ControllerMode::Holding {
                self.outbox.setpoint = Some(from_isometry(&self.commanded));
            }
            return;
        };
        let status = m.segment.step(dt_s * self.cfg.time_scale);
        self.motion_elapsed_s = m.segment.elapsed_s();
        self.commanded = m.segment.pose();
        self.outbox.setpoint = Some(from_isometry(&self.commanded));
        match status {
            SegmentStatus::Moving => self.motion = Some(m),
            SegmentStatus::Done => {
                self.motion = None;
                self.mode = ControllerMode::Holding;
                self.completed_request_id = m.request_id;
                self.outbox.request_done = true;
            }
        }
    }

    fn check_watchdogs(&mut self, now_ns: u64) {
        // Supervisor heartbeat. Before the first one the controller holds and refuses motion
        // (nothing can move); once one was seen, losing it stops any motion and latches
        // `SupervisorLost` until a Reset.
        if self.heartbeat_ns.is_some()
            && !self.heartbeat_alive(now_ns)
            && self.mode != ControllerMode::SupervisorLost
        {
            if self.is_moving() {
                self.abort(AbortCause::SupervisorLost, NO_SENSOR, f64::NAN, now_ns);
            } else if self.arm_streaming_requested {
                // Holding with nobody watching: leave streaming mode.
                self.outbox.control = Some(ControlCommand::Halt);
                self.arm_streaming_requested = false;
            }
            // Nobody watches the jaws either: stop them where they are.
            self.cancel_gripper_move();
            if self.mode != ControllerMode::Fault {
                self.mode = ControllerMode::SupervisorLost;
            }
        }
        if !self.is_moving() {
            return;
        }
        if !self.arm_fresh(now_ns) {
            self.arm_fault(ArmFaultCause::FeedbackLost, now_ns);
            return;
        }
        if let Some(m) = self.motion
            && m.kind == MotionKind::Approach
        {
            for i in 0..self.cfg.sensor_count as usize {
                if m.watched & (1 << i) != 0
                    && now_ns.saturating_sub(self.sensors[i].received_ns)
                        > self.cfg.sensor_timeout_ns
                {
                    self.abort(AbortCause::SensorSilent, i as u32, f64::NAN, now_ns);
                    return;
                }
            }
        }
    }

    /// Stops the arm now (quick-stop queued) and records the abort event.
    fn abort(&mut self, cause: AbortCause, sensor: u32, distance_m: f64, now_ns: u64) {
        let Some(m) = self.motion.take() else {
            return;
        };
        self.outbox.quick_stop = Some(match cause {
            AbortCause::Proximity => StopReason::ProximityTrip,
            AbortCause::SensorFault | AbortCause::SensorSilent | AbortCause::SensorFrozen => {
                StopReason::SensorFault
            }
            AbortCause::SupervisorLost => StopReason::SupervisorLost,
            AbortCause::ArmFault | AbortCause::GripperFault | AbortCause::BusFault => {
                StopReason::Requested
            }
        });
        // A quick-stop overrides any setpoint or control queued in the same call.
        self.outbox.setpoint = None;
        self.outbox.control = None;
        self.arm_streaming_requested = false;
        self.mode = ControllerMode::Aborted;
        self.aborts += 1;
        self.outbox.abort = Some(AbortEvent {
            stamp: Stamp::default(),
            request_id: m.request_id,
            cause: cause as u32,
            sensor,
            distance_m,
            tcp: from_isometry(&self.commanded),
            detected_ns: now_ns,
            stop_sent_ns: 0,
        });
        self.outbox.request_done = true;
    }

    // ---- outputs ----------------------------------------------------------------------

    /// Fills the state message (everything but the stamp and the loop statistics).
    pub fn fill_state(&self, state: &mut shm_schema::ControllerState) {
        state.mode = self.mode as u32;
        state.active_request_id = self.active_request_id;
        state.completed_request_id = self.completed_request_id;
        state.refused_request_id = self.refused_request_id;
        state.refusal = self.refusal;
        state.refusal_code = if self.refused_request_id == 0 {
            0
        } else {
            self.refusal_code as u32
        };
        state.commanded_tcp = from_isometry(&self.commanded);
        state.measured_tcp = self.measured.map(|m| from_isometry(&m)).unwrap_or_default();
        state.commanded_speed_m_s = self.motion.map(|m| m.segment.speed_m_s()).unwrap_or(0.0);
        state.sensor_count = self.cfg.sensor_count as u32;
        for (out, slot) in state.sensors.iter_mut().zip(self.sensors.iter()) {
            *out = match slot.last {
                Some(r) => SensorReading {
                    distance_m: r.distance_m,
                    status: r.status as u32,
                    received_ns: slot.received_ns,
                    frames: slot.frames,
                },
                None => SensorReading {
                    distance_m: f32::NAN,
                    status: SensorStatus::Fault as u32,
                    received_ns: 0,
                    frames: 0,
                },
            };
        }
        state.aborts = self.aborts;
        state.supervisor_heartbeat_ns = self.heartbeat_ns.unwrap_or(0);
        state.arm_report_ns = self.arm_report_ns.unwrap_or(0);
        state.time_scale = self.cfg.time_scale;
        state.arm_fault_cause = self.arm_fault_cause as u32;
        state.arm_error_code = u32::from(self.arm_error_code);
        state.motion_elapsed_s = self.motion_elapsed_s;
        state.gripper = match self.gripper {
            None => GripperState::default(),
            Some(g) => {
                let status = g.status;
                GripperState {
                    present: 1,
                    ready: g.ready() as u32,
                    object_status: status.map_or(0, |s| s.object.raw() as u32),
                    fault_code: status.map_or(0, |s| s.fault.raw() as u32),
                    fault_cause: g.fault_cause as u32,
                    request_state: g.request_state as u32,
                    request_id: g.request_id,
                    opening_m: status.map_or(0.0, |s| s.opening_m as f64),
                    requested_opening_m: status.map_or(0.0, |s| s.requested_opening_m as f64),
                    current_a: status.map_or(0.0, |s| s.current_a as f64),
                    status_ns: status.map_or(0, |s| s.received_ns),
                }
            }
        };
    }
}
