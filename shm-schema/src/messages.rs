//! Messages exchanged through iceoryx2 shared memory.
//!
//! Rules every type here follows (checked by the tests at the bottom and by
//! [`crate::fingerprint`]):
//! * `#[repr(C)]`, no pointers, fixed capacity: a message is the same bytes in every process.
//! * An explicit, versioned `#[type_name]` so the name does not depend on the crate path.
//! * A [`Stamp`]: time of validity on `CLOCK_MONOTONIC` and a per-publisher sequence number.
//! * SI units (metres, radians, seconds); times in nanoseconds where they are stamps.
//! * Enumerations travel as plain integers (`u8`/`u32`) with `from_raw` decoders, because
//!   a foreign process could write any bit pattern into a Rust enum field.
//!
//! Editing this file changes [`crate::SCHEMA_FINGERPRINT`]: processes built before and after
//! the edit refuse to talk to each other.

use iceoryx2::prelude::ZeroCopySend;

/// Maximum number of proximity sensors one controller watches.
pub const MAX_SENSORS: usize = 8;
/// Maximum bytes of a QR payload carried in a mark observation.
pub const MAX_PAYLOAD_BYTES: usize = 512;
/// Maximum marks per object that an estimate lists as used or rejected.
pub const MAX_MARKS_PER_OBJECT: usize = 16;
/// Capacity of short names (object names, reasons).
pub const NAME_CAPACITY: usize = 32;
/// Capacity of human-readable reasons.
pub const REASON_CAPACITY: usize = 96;

/// Time of validity and sequence number, as in copper's `tov`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.Stamp")]
pub struct Stamp {
    /// `CLOCK_MONOTONIC` nanoseconds at which the content was true.
    pub tov_ns: u64,
    /// Per-publisher counter, starting at 1; 0 means "never published".
    pub seq: u64,
}

/// A rigid transform `T_a_b` (maps b-coordinates into a): translation in metres and a unit
/// quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.Pose")]
pub struct Pose {
    pub translation_m: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        translation_m: [0.0; 3],
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };

    /// True when every number is finite and the quaternion has unit norm (±1e-6).
    pub fn is_valid(&self) -> bool {
        let finite = self
            .translation_m
            .iter()
            .chain(self.rotation_xyzw.iter())
            .all(|v| v.is_finite());
        let norm2: f64 = self.rotation_xyzw.iter().map(|v| v * v).sum();
        finite && (norm2 - 1.0).abs() < 2e-6
    }
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// A bounded UTF-8 string in shared memory.
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.FixedStr")]
pub struct FixedStr<const N: usize> {
    len: u32,
    bytes: [u8; N],
}

impl<const N: usize> FixedStr<N> {
    pub const EMPTY: Self = Self {
        len: 0,
        bytes: [0; N],
    };

    /// Copies `s`, cut at the last character boundary that fits.
    pub fn truncated(s: &str) -> Self {
        let mut end = s.len().min(N);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let mut out = Self::EMPTY;
        out.bytes[..end].copy_from_slice(&s.as_bytes()[..end]);
        out.len = end as u32;
        out
    }

    /// The text; a foreign writer's invalid length or bytes give the valid prefix.
    pub fn as_str(&self) -> &str {
        let len = (self.len as usize).min(N);
        match core::str::from_utf8(&self.bytes[..len]) {
            Ok(s) => s,
            Err(e) => core::str::from_utf8(&self.bytes[..e.valid_up_to()]).unwrap_or_default(),
        }
    }
}

impl<const N: usize> Default for FixedStr<N> {
    fn default() -> Self {
        Self::EMPTY
    }
}

impl<const N: usize> core::fmt::Debug for FixedStr<N> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

/// Short name of an object or a device.
pub type Name = FixedStr<NAME_CAPACITY>;
/// Human-readable reason (a refusal, a rejection).
pub type Reason = FixedStr<REASON_CAPACITY>;

/// Header of one camera frame; the pixels follow as the `[u8]` payload of the
/// `camera/frames` slice service (row-major, `stride_bytes` per row).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.CameraFrameHeader")]
pub struct CameraFrameHeader {
    /// `tov_ns` is the middle of the exposure.
    pub stamp: Stamp,
    pub exposure_s: f64,
    pub width_px: u32,
    pub height_px: u32,
    pub stride_bytes: u32,
    /// See [`PixelFormat`].
    pub pixel_format: u32,
    /// Which calibration (camera TOML) the frame was taken with.
    pub intrinsics_id: u32,
    /// Zoom setting at exposure, 1.0 = none.
    pub zoom: f64,
    /// `T_robot_camera` at the middle of the exposure (arm pose × hand-eye calibration).
    pub robot_from_camera: Pose,
    /// The capture request this frame answers (`CaptureRequest::capture_id`), 0 = free-running.
    pub capture_id: u64,
    /// Index of this frame within its capture, 0-based.
    pub frame_index: u32,
    /// Frames the capture holds (repeated measurement at one view).
    pub frames_in_capture: u32,
}

/// Pixel layouts a frame can carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    Rgb8 = 1,
    Gray8 = 2,
}

impl PixelFormat {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Rgb8),
            2 => Some(Self::Gray8),
            _ => None,
        }
    }

    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            Self::Rgb8 => 3,
            Self::Gray8 => 1,
        }
    }
}

/// One mark measured in one frame (or the average of repeated frames at one view).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.MarkObservation")]
pub struct MarkObservation {
    pub stamp: Stamp,
    /// Sequence number of the (last) frame the observation came from.
    pub frame_seq: u64,
    pub object_name: Name,
    pub mark_index: u32,
    /// How many frames were averaged.
    pub samples: u32,
    /// `T_camera_mark`.
    pub camera_from_mark: Pose,
    /// `T_robot_mark` (camera pose at exposure applied).
    pub robot_from_mark: Pose,
    /// 6x6 row-major covariance of `robot_from_mark` in (x, y, z, rx, ry, rz): m², rad².
    pub covariance: [f64; 36],
    pub reprojection_error_px: f64,
    pub payload_len: u32,
    pub payload: [u8; MAX_PAYLOAD_BYTES],
}

/// Why a mark did not contribute to an object estimate.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.RejectedMark")]
pub struct RejectedMark {
    pub mark_index: u32,
    pub reason: Reason,
}

/// A fused object pose.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.ObjectEstimate")]
pub struct ObjectEstimate {
    pub stamp: Stamp,
    pub object_name: Name,
    /// `T_robot_object`.
    pub robot_from_object: Pose,
    /// 6x6 row-major covariance in (x, y, z, rx, ry, rz): m², rad².
    pub covariance: [f64; 36],
    pub marks_used_len: u32,
    pub marks_used: [u32; MAX_MARKS_PER_OBJECT],
    pub marks_rejected_len: u32,
    pub marks_rejected: [RejectedMark; MAX_MARKS_PER_OBJECT],
}

/// What a motion request asks for (the `kind` field of [`MotionRequest`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum MotionKind {
    /// Move the TCP to `target` within the speed and acceleration limits.
    MoveTo = 1,
    /// Straight line to `target` at `speed_m_s`, watching `watched_sensors`; a trip aborts.
    Approach = 2,
    /// Decelerate to standstill and hold.
    Stop = 3,
    /// Acknowledge an abort or a fault and return to holding (arm stays still). After a
    /// gripper fault it also re-activates the gripper (which opens its jaws).
    Reset = 4,
    /// Move the gripper's jaws to `jaw_opening_m` at `speed_m_s` (0 = the configured
    /// default), squeezing with `grip_force_n` (0 = the configured default) if they meet an
    /// object. Accepted only while the arm holds still (mode `Holding`) and the gripper is
    /// ready; completes when the jaws stop, at the requested opening or on an object (see
    /// [`GripperState::object_status`]). `target` and the sensor fields are ignored.
    Gripper = 5,
}

impl MotionKind {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::MoveTo),
            2 => Some(Self::Approach),
            3 => Some(Self::Stop),
            4 => Some(Self::Reset),
            5 => Some(Self::Gripper),
            _ => None,
        }
    }
}

/// Supervisor → controller.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.MotionRequest")]
pub struct MotionRequest {
    pub stamp: Stamp,
    /// Chosen by the supervisor, non-zero; echoed in state and abort events.
    pub request_id: u64,
    /// A [`MotionKind`] as `u32`.
    pub kind: u32,
    /// Process id of the sender. The controller takes requests only from the process whose
    /// supervisor heartbeat it follows ([`Heartbeat::pid`] on `heartbeat/supervisor`); 0 is
    /// no process. (It fills what was padding after `kind`: the size is unchanged.)
    pub sender_pid: u32,
    /// `T_robot_hand` to reach.
    pub target: Pose,
    /// Cruise speed of the TCP; 0 = the controller's limit. For a `Gripper` request: the
    /// jaw speed, 0 = the gripper's configured default.
    pub speed_m_s: f64,
    /// Bit i set = watch proximity sensor i during an approach.
    pub watched_sensors: u32,
    /// A watched sensor reading below this distance trips the approach.
    pub trip_distance_m: f64,
    /// `Gripper` request: the jaw opening to go to (0 = fully closed), metres.
    pub jaw_opening_m: f64,
    /// `Gripper` request: the force to squeeze with when the jaws meet an object, newtons;
    /// 0 = the gripper's configured default.
    pub grip_force_n: f64,
}

/// The controller's mode (the `mode` field of [`ControllerState`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControllerMode {
    /// Holding still, arm halted; accepts motion requests.
    Holding = 1,
    Moving = 2,
    Approaching = 3,
    /// Decelerating after a stop request or an abort.
    Stopping = 4,
    /// An approach was aborted; waits for a Reset before it accepts motion.
    Aborted = 5,
    /// The supervisor heartbeat was lost: motion stopped, waits for heartbeat and Reset.
    SupervisorLost = 6,
    /// The arm reported a fault or stopped answering, or the gripper did (see
    /// [`GripperState::fault_cause`]); waits for a Reset.
    Fault = 7,
}

impl ControllerMode {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Holding),
            2 => Some(Self::Moving),
            3 => Some(Self::Approaching),
            4 => Some(Self::Stopping),
            5 => Some(Self::Aborted),
            6 => Some(Self::SupervisorLost),
            7 => Some(Self::Fault),
            _ => None,
        }
    }
}

/// Last-seen reading of one proximity sensor.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.SensorReading")]
pub struct SensorReading {
    pub distance_m: f32,
    /// Raw status byte of the sensor protocol (0 = ok).
    pub status: u32,
    /// `CLOCK_MONOTONIC` ns at which the controller read the frame; 0 = never.
    pub received_ns: u64,
    pub frames: u64,
}

/// Statistics of the hard loop since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.LoopStats")]
pub struct LoopStats {
    pub period_ns: u64,
    pub iterations: u64,
    /// Iterations that ended after the next deadline (a missed cycle).
    pub overruns: u64,
    /// Largest |actual start − deadline| seen.
    pub max_jitter_ns: u64,
    /// Mean |actual start − deadline|.
    pub mean_jitter_ns: u64,
    /// Longest time spent inside one iteration's work.
    pub worst_iteration_ns: u64,
    /// Frames that failed to decode (CAN and serial), all sensors.
    pub malformed_frames: u64,
    /// Bytes skipped while resynchronising serial lines.
    pub serial_garbage_bytes: u64,
    /// Motion requests read from `controller/requests`.
    pub requests_received: u64,
    /// Requests refused before they were looked at (`RefusalCode::UntrustedSender`,
    /// `Stale`, `IdNotIncreasing`, or no supervisor heartbeat yet).
    pub requests_not_admitted: u64,
    /// Requests missing from their sender's numbering (gaps in `Stamp::seq`): sent but never
    /// read. `controller/requests` never overwrites, so a gap is a send that failed at the
    /// sender (which was told), never a silent overflow.
    pub requests_lost: u64,
    /// Supervisor heartbeats missing from their numbering: the newest-wins buffer of
    /// `heartbeat/supervisor` overflowed while the loop did not read it (iceoryx2 drops the
    /// oldest silently; the gap is the only trace).
    pub heartbeats_lost: u64,
    /// Sends of the controller that failed (state, aborts, wake-ups, its heartbeat).
    pub publish_errors: u64,
    /// Bit 0: SCHED_FIFO granted, bit 1: memory locked, bit 2: CPU affinity set.
    pub realtime_flags: u32,
}

/// Object detection of the gripper (the `object_status` field of [`GripperState`]): the raw
/// `gOBJ` bits of the Robotiq-style status register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum GripperObjectStatus {
    /// 0: jaws moving towards the requested opening.
    Moving = 0,
    /// 1: jaws stopped by contact while opening (an object inside the grip).
    ContactOpening = 1,
    /// 2: jaws stopped by contact while closing (an object grasped).
    ContactClosing = 2,
    /// 3: jaws at the requested opening, no object met (or the object was lost).
    AtPosition = 3,
}

impl GripperObjectStatus {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            0 => Some(Self::Moving),
            1 => Some(Self::ContactOpening),
            2 => Some(Self::ContactClosing),
            3 => Some(Self::AtPosition),
            _ => None,
        }
    }
}

/// Where the last `Gripper` request stands (the `request_state` field of [`GripperState`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum GripperRequestState {
    /// No `Gripper` request accepted since start.
    None = 0,
    /// `request_id` is executing: jaws commanded, not yet stopped.
    Executing = 1,
    /// `request_id` completed: the jaws stopped (see `object_status` for where).
    Completed = 2,
    /// `request_id` failed after it was accepted (gripper fault, timeout, command ignored);
    /// the controller's `refused_request_id` / `refusal` name it and why.
    Failed = 3,
    /// `request_id` was cut short by a Stop request or a lost supervisor heartbeat (the jaws
    /// were told to stop where they are).
    Cancelled = 4,
}

impl GripperRequestState {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            0 => Some(Self::None),
            1 => Some(Self::Executing),
            2 => Some(Self::Completed),
            3 => Some(Self::Failed),
            4 => Some(Self::Cancelled),
            _ => None,
        }
    }
}

/// Why the controller latched a gripper fault (the `fault_cause` field of [`GripperState`]).
/// Any cause but `None` puts the controller in mode `Fault` (arm stopped) until a Reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum GripperFaultCause {
    None = 0,
    /// The gripper reported a major fault (`fault_code` ≥ 0x08).
    Device = 1,
    /// A transaction got no valid response after every retry.
    NoResponse = 2,
    /// The gripper answered with a Modbus exception.
    Exception = 3,
    /// The serial port failed.
    Serial = 4,
    /// A `Gripper` request's jaws did not stop within `gripper.move_timeout_ms`.
    MoveTimeout = 5,
    /// Activation did not complete within `gripper.activation_timeout_ms`.
    ActivationTimeout = 6,
}

impl GripperFaultCause {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            0 => Some(Self::None),
            1 => Some(Self::Device),
            2 => Some(Self::NoResponse),
            3 => Some(Self::Exception),
            4 => Some(Self::Serial),
            5 => Some(Self::MoveTimeout),
            6 => Some(Self::ActivationTimeout),
            _ => None,
        }
    }
}

/// The gripper as the controller sees it (part of [`ControllerState`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.GripperState")]
pub struct GripperState {
    /// 1 = a gripper is configured; 0 = none (every other field is then 0).
    pub present: u32,
    /// 1 = activated, no fault: `Gripper` requests are accepted (while the arm holds still).
    pub ready: u32,
    /// A [`GripperObjectStatus`] as `u32` (the raw `gOBJ` bits of the last status read).
    pub object_status: u32,
    /// The gripper's own fault code (`gFLT`) of the last status read; 0 = none.
    pub fault_code: u32,
    /// A [`GripperFaultCause`] as `u32`: why the controller latched a gripper fault.
    pub fault_cause: u32,
    /// A [`GripperRequestState`] as `u32`, of `request_id`.
    pub request_state: u32,
    /// The last `Gripper` request accepted; 0 = none.
    pub request_id: u64,
    /// The jaw opening of the last status read, metres.
    pub opening_m: f64,
    /// The opening the gripper was last asked for (its echo of the request), metres.
    pub requested_opening_m: f64,
    /// Motor current of the last status read, amperes.
    pub current_a: f64,
    /// When the last status read was answered; 0 = never.
    pub status_ns: u64,
}

/// Controller → everyone, every loop iteration.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.ControllerState")]
pub struct ControllerState {
    pub stamp: Stamp,
    /// A [`ControllerMode`] as `u32`.
    pub mode: u32,
    /// Request being executed (or last finished); 0 = none.
    pub active_request_id: u64,
    /// Last request that finished its motion normally.
    pub completed_request_id: u64,
    /// Last refused request and why (empty reason = none refused).
    pub refused_request_id: u64,
    /// A [`RefusalCode`] as `u32` (0 = none refused).
    pub refusal_code: u32,
    pub refusal: Reason,
    /// The setpoint last sent to the arm, `T_robot_hand`.
    pub commanded_tcp: Pose,
    /// The arm's feedback, `T_robot_hand`.
    pub measured_tcp: Pose,
    pub commanded_speed_m_s: f64,
    pub sensors: [SensorReading; MAX_SENSORS],
    pub sensor_count: u32,
    pub aborts: u64,
    /// Time of the last supervisor heartbeat the controller accepted; 0 = none yet.
    pub supervisor_heartbeat_ns: u64,
    /// When the last arm status or feedback frame arrived; 0 = never (then `measured_tcp`
    /// is meaningless).
    pub arm_report_ns: u64,
    pub stats: LoopStats,
    /// The gripper (all zero when none is configured).
    pub gripper: GripperState,
    /// Cell time per wall time of the motion generator (`motion.time_scale`); 1 on a real
    /// cell, > 1 only on a virtual one.
    pub time_scale: f64,
    /// An [`ArmFaultCause`] as `u32`: why the controller last latched mode `Fault` for the
    /// arm (cleared by a Reset).
    pub arm_fault_cause: u32,
    /// The arm's own error code of its last status frame (`arm_can::error_code`); 0 = none.
    pub arm_error_code: u32,
    /// Cell time the motion generator has run the current motion for, or the last one once
    /// it ended (done or aborted): the motion's duration as the arm moves it, free of the
    /// latency of whoever waits for it (which a time scale > 1 would stretch); 0 = none.
    pub motion_elapsed_s: f64,
}

/// Why the controller latched a fault for the arm (the `arm_fault_cause` field of
/// [`ControllerState`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ArmFaultCause {
    None = 0,
    /// The arm reported state Fault (see [`ControllerState::arm_error_code`]).
    Device = 1,
    /// The arm's status and feedback frames stopped arriving during a motion.
    FeedbackLost = 2,
    /// During a motion the arm's status kept arriving but the setpoint it says it applied
    /// (`applied_seq`) was sent longer before the newest one than the acknowledgement window
    /// allows: it is not taking the setpoints (stuck, not streaming, or reporting a stale
    /// sequence number).
    SetpointsNotApplied = 3,
    /// During a motion the arm's measured TCP was farther than `arm.max_following_error_mm`
    /// from the path of the setpoints sent shortly (`arm.following_window_ms`) before the one
    /// it says it applied.
    FollowingError = 4,
    /// The arm's CAN interface reported bus-off or error-passive (an error frame): what
    /// travels on that bus can no longer be trusted.
    ArmBus = 5,
    /// The sensors' CAN interface reported bus-off or error-passive.
    SensorBus = 6,
}

impl ArmFaultCause {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            0 => Some(Self::None),
            1 => Some(Self::Device),
            2 => Some(Self::FeedbackLost),
            3 => Some(Self::SetpointsNotApplied),
            4 => Some(Self::FollowingError),
            5 => Some(Self::ArmBus),
            6 => Some(Self::SensorBus),
            _ => None,
        }
    }
}

/// Why the controller refused a request (the `refusal_code` of [`ControllerState`]), so that
/// the supervisor tells refusals apart without reading their text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum RefusalCode {
    /// Malformed: id 0, unknown kind, a pose that is not one, a speed, mask or trip
    /// distance out of range.
    Invalid = 1,
    /// No supervisor heartbeat.
    NoHeartbeat = 2,
    /// Another motion or gripper request is running, or the mode does not allow it.
    Busy = 3,
    /// The controller is in `Fault` (or the arm is faulted or still stopping): reset first.
    Faulted = 4,
    /// No arm feedback yet, or it is older than its timeout.
    ArmFeedbackStale = 5,
    /// The target is outside the workspace or the speed over the limit.
    OutOfLimits = 6,
    /// A watched sensor has sent nothing for longer than its timeout.
    SensorSilent = 7,
    /// A watched sensor reports a bad status.
    SensorStatus = 8,
    /// A watched sensor already reads under the trip distance.
    SensorUnderTrip = 9,
    /// No gripper, or it is not ready (not activated, activating, faulted).
    GripperNotReady = 10,
    /// The gripper failed the running request.
    GripperFailed = 11,
    /// The request's `sender_pid` is not the process whose supervisor heartbeat the
    /// controller follows.
    UntrustedSender = 12,
    /// The request's stamp is older than `safety.max_request_age_ms` (or lies in the future).
    Stale = 13,
    /// The request id is not greater than the last one taken from this sender.
    IdNotIncreasing = 14,
    /// A watched sensor is frozen: its frames keep coming but their sample counter has not
    /// advanced for `sensors.max_repeated_counter` frames in a row (it clears when the
    /// counter advances again).
    SensorFrozen = 15,
}

impl RefusalCode {
    pub fn from_raw(raw: u32) -> Option<Self> {
        use RefusalCode::*;
        [
            Invalid,
            NoHeartbeat,
            Busy,
            Faulted,
            ArmFeedbackStale,
            OutOfLimits,
            SensorSilent,
            SensorStatus,
            SensorUnderTrip,
            GripperNotReady,
            GripperFailed,
            UntrustedSender,
            Stale,
            IdNotIncreasing,
            SensorFrozen,
        ]
        .into_iter()
        .find(|c| *c as u32 == raw)
    }
}

/// Why an approach was aborted (the `cause` field of [`AbortEvent`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum AbortCause {
    /// A watched sensor read closer than the trip distance.
    Proximity = 1,
    /// A watched sensor reported a bad status.
    SensorFault = 2,
    /// A watched sensor sent nothing for longer than its timeout.
    SensorSilent = 3,
    /// The supervisor's heartbeat stopped.
    SupervisorLost = 4,
    /// The arm reported a fault or stopped sending feedback.
    ArmFault = 5,
    /// The gripper faulted or stopped answering (see [`GripperState::fault_cause`]).
    GripperFault = 6,
    /// A watched sensor is frozen: its frames keep coming but their sample counter has not
    /// advanced for `sensors.max_repeated_counter` frames in a row.
    SensorFrozen = 7,
    /// A CAN interface of the cell reported bus-off or error-passive (see
    /// [`ControllerState::arm_fault_cause`] for which).
    BusFault = 8,
}

impl AbortCause {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Proximity),
            2 => Some(Self::SensorFault),
            3 => Some(Self::SensorSilent),
            4 => Some(Self::SupervisorLost),
            5 => Some(Self::ArmFault),
            6 => Some(Self::GripperFault),
            7 => Some(Self::SensorFrozen),
            8 => Some(Self::BusFault),
            _ => None,
        }
    }
}

/// Controller → supervisor when a motion is aborted (followed by a wake-up event).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.AbortEvent")]
pub struct AbortEvent {
    pub stamp: Stamp,
    pub request_id: u64,
    /// An [`AbortCause`] as `u32`.
    pub cause: u32,
    /// Sensor index, or `u32::MAX` when no sensor is involved.
    pub sensor: u32,
    pub distance_m: f64,
    /// `T_robot_hand` commanded when the trip was seen.
    pub tcp: Pose,
    /// When the tripping frame was read (or the timeout noticed).
    pub detected_ns: u64,
    /// When the quick-stop frame was handed to the arm bus.
    pub stop_sent_ns: u64,
}

/// Which process a heartbeat comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ProcessRole {
    Supervisor = 1,
    Controller = 2,
    Perception = 3,
    Sim = 4,
}

/// Every process → every process that depends on it.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.Heartbeat")]
pub struct Heartbeat {
    pub stamp: Stamp,
    /// A [`ProcessRole`] as `u32`.
    pub role: u32,
    /// The sender's process id. On `heartbeat/supervisor` it names the one trusted writer:
    /// the controller takes motion requests only with this [`MotionRequest::sender_pid`].
    pub pid: u32,
    /// The sender's [`crate::SCHEMA_FINGERPRINT`]; a mismatch is refused.
    pub schema_fingerprint: u64,
}

/// Event ids on the `controller/wake` event service.
pub mod wake {
    /// An [`super::AbortEvent`] was published.
    pub const ABORT: usize = 1;
    /// A motion request finished or was refused.
    pub const REQUEST_DONE: usize = 2;
}

/// One classic CAN frame on a virtual CAN bus, laid out like Linux `struct can_frame`
/// plus the sender's port id (so a node does not read its own frames back) and a stamp.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.CanWireFrame")]
pub struct CanWireFrame {
    /// `CLOCK_MONOTONIC` ns at transmit.
    pub tx_ns: u64,
    /// Random id of the transmitting endpoint.
    pub sender: u64,
    /// SocketCAN `can_id`: 11 or 29 bit id, bit 31 = extended frame, bit 30 = RTR.
    pub can_id: u32,
    /// Data length 0..=8 (a foreign writer may put anything here: validate).
    pub len: u8,
    pub reserved: [u8; 3],
    pub data: [u8; 8],
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, size_of};

    // Layout guards: an accidental field change breaks these before it breaks a peer.
    #[test]
    fn message_sizes_are_stable() {
        assert_eq!(size_of::<Stamp>(), 16);
        assert_eq!(size_of::<Pose>(), 56);
        assert_eq!(size_of::<Name>(), 36);
        // kind and sender_pid share one 8-byte slot.
        assert_eq!(
            size_of::<MotionRequest>(),
            16 + 8 + (4 + 4) + 56 + 8 + 8 + 8 + 8 + 8
        );
        assert_eq!(size_of::<LoopStats>(), 13 * 8 + 8);
        assert_eq!(size_of::<GripperState>(), 6 * 4 + 5 * 8);
        assert_eq!(size_of::<Heartbeat>(), 16 + 4 + 4 + 8);
        assert_eq!(size_of::<SensorReading>(), 24);
        assert_eq!(align_of::<ControllerState>(), 8);
        assert_eq!(size_of::<AbortEvent>(), 16 + 8 + 4 + 4 + 8 + 56 + 8 + 8);
    }

    #[test]
    fn enums_reject_unknown_raw_values() {
        assert_eq!(MotionKind::from_raw(0), None);
        assert_eq!(MotionKind::from_raw(2), Some(MotionKind::Approach));
        assert_eq!(MotionKind::from_raw(5), Some(MotionKind::Gripper));
        assert_eq!(MotionKind::from_raw(6), None);
        assert_eq!(AbortCause::from_raw(6), Some(AbortCause::GripperFault));
        assert_eq!(
            GripperObjectStatus::from_raw(2),
            Some(GripperObjectStatus::ContactClosing)
        );
        assert_eq!(GripperObjectStatus::from_raw(4), None);
        assert_eq!(GripperRequestState::from_raw(5), None);
        assert_eq!(
            GripperFaultCause::from_raw(2),
            Some(GripperFaultCause::NoResponse)
        );
        assert_eq!(ControllerMode::from_raw(99), None);
        assert_eq!(
            ArmFaultCause::from_raw(2),
            Some(ArmFaultCause::FeedbackLost)
        );
        assert_eq!(
            ArmFaultCause::from_raw(3),
            Some(ArmFaultCause::SetpointsNotApplied)
        );
        assert_eq!(
            ArmFaultCause::from_raw(4),
            Some(ArmFaultCause::FollowingError)
        );
        assert_eq!(ArmFaultCause::from_raw(5), Some(ArmFaultCause::ArmBus));
        assert_eq!(ArmFaultCause::from_raw(6), Some(ArmFaultCause::SensorBus));
        assert_eq!(ArmFaultCause::from_raw(7), None);
        assert_eq!(AbortCause::from_raw(7), Some(AbortCause::SensorFrozen));
        assert_eq!(AbortCause::from_raw(8), Some(AbortCause::BusFault));
        assert_eq!(AbortCause::from_raw(9), None);
        assert_eq!(RefusalCode::from_raw(15), Some(RefusalCode::SensorFrozen));
        assert_eq!(RefusalCode::from_raw(16), None);
        assert_eq!(AbortCause::from_raw(3), Some(AbortCause::SensorSilent));
        assert_eq!(
            RefusalCode::from_raw(14),
            Some(RefusalCode::IdNotIncreasing)
        );
        assert_eq!(PixelFormat::from_raw(7), None);
    }

    #[test]
    fn fixed_str_truncates_on_char_boundary_and_survives_garbage() {
        let s = FixedStr::<4>::truncated("aéé");
        assert_eq!(s.as_str(), "aé");
        let mut garbage = FixedStr::<4>::truncated("ab");
        garbage.len = 1000;
        garbage.bytes = [b'o', b'k', 0xff, 0xfe];
        assert_eq!(garbage.as_str(), "ok");
    }

    #[test]
    fn pose_validity() {
        assert!(Pose::IDENTITY.is_valid());
        let mut p = Pose::IDENTITY;
        p.rotation_xyzw = [0.0, 0.0, 0.0, 2.0];
        assert!(!p.is_valid());
        p = Pose::IDENTITY;
        p.translation_m[1] = f64::NAN;
        assert!(!p.is_valid());
    }
}
