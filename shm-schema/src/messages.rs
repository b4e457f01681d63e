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
    /// Acknowledge an abort or a fault and return to holding (arm stays still).
    Reset = 4,
}

impl MotionKind {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::MoveTo),
            2 => Some(Self::Approach),
            3 => Some(Self::Stop),
            4 => Some(Self::Reset),
            _ => None,
        }
    }
}

/// Supervisor → controller.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.MotionRequest")]
pub struct MotionRequest {
    pub stamp: Stamp,
    /// Chosen by the supervisor, non-zero; echoed in state and abort events.
    pub request_id: u64,
    /// A [`MotionKind`] as `u32`.
    pub kind: u32,
    /// `T_robot_hand` to reach.
    pub target: Pose,
    /// Cruise speed of the TCP; 0 = the controller's limit.
    pub speed_m_s: f64,
    /// Bit i set = watch proximity sensor i during an approach.
    pub watched_sensors: u32,
    /// A watched sensor reading below this distance trips the approach.
    pub trip_distance_m: f64,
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
    /// The arm reported a fault or stopped answering.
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
    /// Bit 0: SCHED_FIFO granted, bit 1: memory locked, bit 2: CPU affinity set.
    pub realtime_flags: u32,
}

/// Controller → everyone, every loop iteration.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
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
}

impl AbortCause {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Proximity),
            2 => Some(Self::SensorFault),
            3 => Some(Self::SensorSilent),
            4 => Some(Self::SupervisorLost),
            5 => Some(Self::ArmFault),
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
        assert_eq!(size_of::<MotionRequest>(), 16 + 8 + 8 + 56 + 8 + 8 + 8);
        assert_eq!(size_of::<Heartbeat>(), 16 + 4 + 4 + 8);
        assert_eq!(size_of::<SensorReading>(), 24);
        assert_eq!(align_of::<ControllerState>(), 8);
        assert_eq!(size_of::<AbortEvent>(), 16 + 8 + 4 + 4 + 8 + 56 + 8 + 8);
    }

    #[test]
    fn enums_reject_unknown_raw_values() {
        assert_eq!(MotionKind::from_raw(0), None);
        assert_eq!(MotionKind::from_raw(2), Some(MotionKind::Approach));
        assert_eq!(ControllerMode::from_raw(99), None);
        assert_eq!(AbortCause::from_raw(3), Some(AbortCause::SensorSilent));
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
