//! The cell's electric parallel-jaw gripper on Modbus RTU ([`super::modbus_rtu`]), and its
//! host-side driver [`Gripper`].
//!
//! The register map is laid out like the Robotiq 2F-85 / 2F-140 family's Modbus RTU
//! interface (same register addresses, byte positions, bit assignments, status and fault
//! codes, and default unit 9 at 115200 baud 8N1). It is written from that family's public
//! description and meant to be shaped like it, not a certified implementation of it.
//! Registers are big-endian; "high"/"low" are the register's bytes.
//!
//! **Command registers** (holding registers, written with `0x10` as one 3-register block,
//! readable with `0x03`):
//!
//! | register | high byte | low byte |
//! | --- | --- | --- |
//! | 1000 (`0x03E8`) | action request: bit 0 `rACT` activate (0 = reset), bit 3 `rGTO` go to the requested position (0 = stop), bit 4 `rATR` automatic release, bit 5 `rARD` release direction (bits 4, 5 are carried but not emulated) | reserved, 0 |
//! | 1001 (`0x03E9`) | reserved, 0 | `rPR` position request: 0 = fully open, 255 = fully closed |
//! | 1002 (`0x03EA`) | `rSP` speed: 0 = slowest, 255 = fastest | `rFR` force: 0 = weakest, 255 = strongest |
//!
//! **Status registers** (input registers, read with `0x04` as one 3-register block):
//!
//! | register | high byte | low byte |
//! | --- | --- | --- |
//! | 2000 (`0x07D0`) | gripper status: bit 0 `gACT` (echo of `rACT`), bit 3 `gGTO` (echo of `rGTO`), bits 4–5 `gSTA` activation (0 reset, 1 in progress, 3 complete), bits 6–7 `gOBJ` object detection (0 moving, 1 stopped by contact while opening, 2 stopped by contact while closing, 3 at the requested position, no object) | reserved, 0 |
//! | 2001 (`0x07D1`) | `gFLT` fault code (see [`GripperFault`]) | `gPR` echo of the position request |
//! | 2002 (`0x07D2`) | `gPO` actual position, 0 = open, 255 = closed | `gCU` motor current, 10 mA per count |
//!
//! **Units.** The API is in SI; the wire carries bytes, scaled linearly over the ranges of
//! a [`GripperSpec`] (for [`GripperSpec::TWO_F_85`]: opening 0.085 m at 0 to 0 m at 255,
//! speed 0.020–0.150 m/s, force 20–235 N; current 0.01 A per count). Commands outside the
//! spec's ranges, or not finite, are refused with the quantity, value and range; they are
//! never clamped.
//!
//! **Driver.** [`Gripper`] is the Modbus client (one transaction at a time, as RTU allows):
//! `activate`, `move_to` and `stop` queue a register write and return at once; `poll(now_ns)`
//! moves bytes, matches the response, retries a request that went unanswered, reads the
//! status registers at a fixed period, keeps the t3.5 silence between frames, and returns a
//! status when one arrived. Commands go before status reads, but a status read that is due
//! goes before a second command in a row, so a caller commanding every cycle still sees the
//! status. A transaction that gets no valid response (or cannot be written) within the
//! timeout is resent up to `retries` times, then reported as a timeout naming the gripper.
//! Lifecycle: motion commands are refused (nothing is sent) until a status read issued
//! after the activation was acknowledged shows activation complete and no major fault
//! ([`Gripper::is_ready`]). `poll` does not allocate; errors carry no heap data
//! except the transport's own.

use super::modbus_rtu::{
    Adu, DecoderStats, EncodeError, ExceptionCode, FC_READ_INPUT, FC_WRITE_MULTIPLE, Registers,
    Request, Response, ResponseDecoder, encode_request, silent_interval_ns,
};
use crate::serial::{SerialError, SerialLink};
use core::fmt;

/// First command (holding) register.
pub const COMMAND_BASE: u16 = 0x03E8;
/// First status (input) register.
pub const STATUS_BASE: u16 = 0x07D0;
/// Registers in each block.
pub const BLOCK_LEN: u16 = 3;
/// The family's default unit address.
pub const DEFAULT_UNIT: u8 = 9;
/// The family's default baud rate.
pub const DEFAULT_BAUD: u32 = 115_200;

/// Action request bit: activate (0 = reset).
pub const R_ACT: u8 = 1 << 0;
/// Action request bit: go to the requested position (0 = stop).
pub const R_GTO: u8 = 1 << 3;
/// Action request bit: automatic release (carried, not emulated).
pub const R_ATR: u8 = 1 << 4;
/// Action request bit: automatic release direction (carried, not emulated).
pub const R_ARD: u8 = 1 << 5;

/// Amperes per current count.
pub const CURRENT_A_PER_COUNT: f32 = 0.010;

/// The physical ranges of one gripper model, mapping SI to the wire's 0–255.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperSpec {
    /// Jaw opening at position 0 (fully open), metres; position 255 is 0 m.
    pub stroke_m: f32,
    /// Speed at raw 0, m/s.
    pub min_speed_m_s: f32,
    /// Speed at raw 255, m/s.
    pub max_speed_m_s: f32,
    /// Grip force at raw 0, N.
    pub min_force_n: f32,
    /// Grip force at raw 255, N.
    pub max_force_n: f32,
}

impl GripperSpec {
    /// A 2F-85-like gripper: 85 mm stroke, 20–150 mm/s, 20–235 N.
    pub const TWO_F_85: Self = Self {
        stroke_m: 0.085,
        min_speed_m_s: 0.020,
        max_speed_m_s: 0.150,
        min_force_n: 20.0,
        max_force_n: 235.0,
    };
    /// A 2F-140-like gripper: 140 mm stroke, 30–250 mm/s, 10–125 N.
    pub const TWO_F_140: Self = Self {
        stroke_m: 0.140,
        min_speed_m_s: 0.030,
        max_speed_m_s: 0.250,
        min_force_n: 10.0,
        max_force_n: 125.0,
    };

    /// Whether every range is finite, positive and non-empty.
    pub fn is_valid(&self) -> bool {
        let ok = |lo: f32, hi: f32| lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi > lo;
        ok(0.0, self.stroke_m)
            && ok(self.min_speed_m_s, self.max_speed_m_s)
            && ok(self.min_force_n, self.max_force_n)
    }

    /// Opening (m) of a raw position.
    pub fn opening_from_raw(&self, raw: u8) -> f32 {
        self.stroke_m * f32::from(255 - raw) / 255.0
    }

    /// Raw position of an opening, or the refusal.
    pub fn opening_to_raw(&self, opening_m: f32) -> Result<u8, OutOfRange> {
        let fraction = check(Quantity::Opening, opening_m, 0.0, self.stroke_m)? / self.stroke_m;
        Ok(255 - to_byte(fraction))
    }

    /// Speed (m/s) of a raw speed.
    pub fn speed_from_raw(&self, raw: u8) -> f32 {
        lerp(self.min_speed_m_s, self.max_speed_m_s, raw)
    }

    /// Raw speed of a speed, or the refusal.
    pub fn speed_to_raw(&self, speed_m_s: f32) -> Result<u8, OutOfRange> {
        let (lo, hi) = (self.min_speed_m_s, self.max_speed_m_s);
        let v = check(Quantity::Speed, speed_m_s, lo, hi)?;
        Ok(to_byte((v - lo) / (hi - lo)))
    }

    /// Force (N) of a raw force.
    pub fn force_from_raw(&self, raw: u8) -> f32 {
        lerp(self.min_force_n, self.max_force_n, raw)
    }

    /// Raw force of a force, or the refusal.
    pub fn force_to_raw(&self, force_n: f32) -> Result<u8, OutOfRange> {
        let (lo, hi) = (self.min_force_n, self.max_force_n);
        let v = check(Quantity::Force, force_n, lo, hi)?;
        Ok(to_byte((v - lo) / (hi - lo)))
    }
}

impl Default for GripperSpec {
    /// [`GripperSpec::TWO_F_85`].
    fn default() -> Self {
        Self::TWO_F_85
    }
}

fn lerp(lo: f32, hi: f32, raw: u8) -> f32 {
    lo + (hi - lo) * f32::from(raw) / 255.0
}

fn to_byte(fraction: f32) -> u8 {
    // fraction is checked to lie in [0, 1].
    (fraction * 255.0).round().clamp(0.0, 255.0) as u8
}

fn check(quantity: Quantity, value: f32, min: f32, max: f32) -> Result<f32, OutOfRange> {
    if value.is_finite() && value >= min && value <= max {
        Ok(value)
    } else {
        Err(OutOfRange {
            quantity,
            value,
            min,
            max,
        })
    }
}

/// A commanded quantity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    /// Jaw opening, m.
    Opening,
    /// Jaw speed, m/s.
    Speed,
    /// Grip force, N.
    Force,
}

impl Quantity {
    fn name(self) -> &'static str {
        match self {
            Self::Opening => "opening",
            Self::Speed => "speed",
            Self::Force => "force",
        }
    }

    fn unit(self) -> &'static str {
        match self {
            Self::Opening => "m",
            Self::Speed => "m/s",
            Self::Force => "N",
        }
    }
}

/// A command value outside the gripper's range (or not finite).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutOfRange {
    /// Which quantity.
    pub quantity: Quantity,
    /// The value given.
    pub value: f32,
    /// Smallest allowed.
    pub min: f32,
    /// Largest allowed.
    pub max: f32,
}

impl fmt::Display for OutOfRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let u = self.quantity.unit();
        write!(
            f,
            "{} {} {u} is outside {} to {} {u}",
            self.quantity.name(),
            self.value,
            self.min,
            self.max
        )
    }
}

/// The command block (registers 1000–1002) in wire units.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CommandRegisters {
    /// Action request bits ([`R_ACT`], [`R_GTO`], [`R_ATR`], [`R_ARD`]).
    pub action: u8,
    /// Position request, 0 = open, 255 = closed.
    pub position: u8,
    /// Speed, 0–255.
    pub speed: u8,
    /// Force, 0–255.
    pub force: u8,
}

impl CommandRegisters {
    /// The three register values.
    pub fn to_registers(self) -> [u16; 3] {
        [
            u16::from(self.action) << 8,
            u16::from(self.position),
            u16::from_be_bytes([self.speed, self.force]),
        ]
    }

    /// From the three register values (reserved bytes ignored).
    pub fn from_registers(r: [u16; 3]) -> Self {
        let [action, _] = r[0].to_be_bytes();
        let [_, position] = r[1].to_be_bytes();
        let [speed, force] = r[2].to_be_bytes();
        Self {
            action,
            position,
            speed,
            force,
        }
    }
}

/// Activation status (`gSTA`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// 0: in reset (or automatic release).
    Reset,
    /// 1: activation in progress.
    InProgress,
    /// 2: not used by the family; reported as is.
    Reserved,
    /// 3: activation complete, commands accepted.
    Complete,
}

impl Activation {
    /// From the two `gSTA` bits.
    pub fn from_raw(raw: u8) -> Self {
        match raw & 0x3 {
            0 => Self::Reset,
            1 => Self::InProgress,
            2 => Self::Reserved,
            _ => Self::Complete,
        }
    }

    /// The two `gSTA` bits.
    pub fn raw(self) -> u8 {
        match self {
            Self::Reset => 0,
            Self::InProgress => 1,
            Self::Reserved => 2,
            Self::Complete => 3,
        }
    }
}

/// Object detection (`gOBJ`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectStatus {
    /// 0: jaws moving towards the requested position, no object detected.
    Moving,
    /// 1: jaws stopped by contact while opening: object detected (inside grip).
    ContactOpening,
    /// 2: jaws stopped by contact while closing: object detected (grasped).
    ContactClosing,
    /// 3: jaws at the requested position: no object, or the object was lost.
    AtPosition,
}

impl ObjectStatus {
    /// From the two `gOBJ` bits.
    pub fn from_raw(raw: u8) -> Self {
        match raw & 0x3 {
            0 => Self::Moving,
            1 => Self::ContactOpening,
            2 => Self::ContactClosing,
            _ => Self::AtPosition,
        }
    }

    /// The two `gOBJ` bits.
    pub fn raw(self) -> u8 {
        match self {
            Self::Moving => 0,
            Self::ContactOpening => 1,
            Self::ContactClosing => 2,
            Self::AtPosition => 3,
        }
    }

    /// Whether the jaws stopped on an object.
    pub fn object_detected(self) -> bool {
        matches!(self, Self::ContactOpening | Self::ContactClosing)
    }
}

/// Fault code (`gFLT`), as the family numbers them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GripperFault {
    /// 0x00: no fault.
    None,
    /// 0x05: action delayed: activation must complete first (command ignored).
    ActivationIncomplete,
    /// 0x07: the activation bit must be set before an action (command ignored).
    NotActivated,
    /// 0x08: maximum operating temperature exceeded.
    OverTemperature,
    /// 0x09: no communication for at least 1 s.
    NoCommunication,
    /// 0x0A: under minimum operating voltage.
    UnderVoltage,
    /// 0x0B: automatic release in progress.
    AutoReleaseInProgress,
    /// 0x0C: internal fault.
    InternalFault,
    /// 0x0D: activation fault.
    ActivationFault,
    /// 0x0E: overcurrent triggered.
    Overcurrent,
    /// 0x0F: automatic release completed.
    AutoReleaseCompleted,
    /// Any other code.
    Other(u8),
}

impl GripperFault {
    /// From the `gFLT` byte (low nibble; the high nibble is the controller's own code).
    pub fn from_raw(raw: u8) -> Self {
        match raw {
            0x00 => Self::None,
            0x05 => Self::ActivationIncomplete,
            0x07 => Self::NotActivated,
            0x08 => Self::OverTemperature,
            0x09 => Self::NoCommunication,
            0x0A => Self::UnderVoltage,
            0x0B => Self::AutoReleaseInProgress,
            0x0C => Self::InternalFault,
            0x0D => Self::ActivationFault,
            0x0E => Self::Overcurrent,
            0x0F => Self::AutoReleaseCompleted,
            other => Self::Other(other),
        }
    }

    /// The `gFLT` byte.
    pub fn raw(self) -> u8 {
        match self {
            Self::None => 0x00,
            Self::ActivationIncomplete => 0x05,
            Self::NotActivated => 0x07,
            Self::OverTemperature => 0x08,
            Self::NoCommunication => 0x09,
            Self::UnderVoltage => 0x0A,
            Self::AutoReleaseInProgress => 0x0B,
            Self::InternalFault => 0x0C,
            Self::ActivationFault => 0x0D,
            Self::Overcurrent => 0x0E,
            Self::AutoReleaseCompleted => 0x0F,
            Self::Other(raw) => raw,
        }
    }

    /// Whether the fault stops the jaws and needs a reset and a new activation (every code
    /// from 0x08 on; 0x05 and 0x07 only mean a command was ignored).
    pub fn is_major(self) -> bool {
        self.raw() >= 0x08
    }
}

impl fmt::Display for GripperFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let what = match self {
            Self::None => "no fault",
            Self::ActivationIncomplete => "action delayed, activation must complete first",
            Self::NotActivated => "activation bit must be set before an action",
            Self::OverTemperature => "maximum operating temperature exceeded",
            Self::NoCommunication => "no communication for at least 1 s",
            Self::UnderVoltage => "under minimum operating voltage",
            Self::AutoReleaseInProgress => "automatic release in progress",
            Self::InternalFault => "internal fault",
            Self::ActivationFault => "activation fault",
            Self::Overcurrent => "overcurrent",
            Self::AutoReleaseCompleted => "automatic release completed",
            Self::Other(_) => "unknown fault",
        };
        write!(f, "fault 0x{:02X} ({what})", self.raw())
    }
}

/// The status block (registers 2000–2002) in wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StatusRegisters {
    /// `gACT`: echo of the activate bit.
    pub activated: bool,
    /// `gGTO`: echo of the go-to bit.
    pub go_to: bool,
    /// `gSTA`.
    pub activation: Activation,
    /// `gOBJ`.
    pub object: ObjectStatus,
    /// `gFLT`.
    pub fault: u8,
    /// `gPR`: echo of the position request.
    pub position_request: u8,
    /// `gPO`: actual position.
    pub position: u8,
    /// `gCU`: current, 10 mA per count.
    pub current: u8,
}

impl StatusRegisters {
    /// The three register values.
    pub fn to_registers(self) -> [u16; 3] {
        let status = u8::from(self.activated)
            | (u8::from(self.go_to) << 3)
            | (self.activation.raw() << 4)
            | (self.object.raw() << 6);
        [
            u16::from(status) << 8,
            u16::from_be_bytes([self.fault, self.position_request]),
            u16::from_be_bytes([self.position, self.current]),
        ]
    }

    /// From the three register values (reserved bits ignored).
    pub fn from_registers(r: [u16; 3]) -> Self {
        let [status, _] = r[0].to_be_bytes();
        let [fault, position_request] = r[1].to_be_bytes();
        let [position, current] = r[2].to_be_bytes();
        Self {
            activated: status & 1 != 0,
            go_to: status & (1 << 3) != 0,
            activation: Activation::from_raw(status >> 4),
            object: ObjectStatus::from_raw(status >> 6),
            fault,
            position_request,
            position,
            current,
        }
    }
}

/// A status reading in SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperStatus {
    /// Activation state.
    pub activation: Activation,
    /// Whether a go-to is in force (false after stop).
    pub go_to: bool,
    /// Object detection.
    pub object: ObjectStatus,
    /// Fault.
    pub fault: GripperFault,
    /// The opening last requested, m.
    pub requested_opening_m: f32,
    /// The actual opening, m.
    pub opening_m: f32,
    /// Motor current, A.
    pub current_a: f32,
    /// `now_ns` of the poll that received it.
    pub received_ns: u64,
}

impl GripperStatus {
    /// Converts a status block with `spec`.
    pub fn from_registers(regs: StatusRegisters, spec: &GripperSpec, received_ns: u64) -> Self {
        Self {
            activation: regs.activation,
            go_to: regs.go_to,
            object: regs.object,
            fault: GripperFault::from_raw(regs.fault),
            requested_opening_m: spec.opening_from_raw(regs.position_request),
            opening_m: spec.opening_from_raw(regs.position),
            current_a: f32::from(regs.current) * CURRENT_A_PER_COUNT,
            received_ns,
        }
    }

    /// Whether commands are accepted: activation complete and no major fault.
    pub fn is_ready(&self) -> bool {
        self.activation == Activation::Complete && !self.fault.is_major()
    }

    /// Whether the jaws stopped on an object.
    pub fn object_detected(&self) -> bool {
        self.object.object_detected()
    }
}

/// Settings of a [`Gripper`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperConfig {
    /// Unit address, 1–247.
    pub unit: u8,
    /// Line speed (sets t3.5).
    pub baud: u32,
    /// The model's ranges.
    pub spec: GripperSpec,
    /// How long to wait for a response after the request's last byte.
    pub response_timeout_ns: u64,
    /// How many times to resend an unanswered request before reporting a timeout.
    pub retries: u8,
    /// Period of the status reads.
    pub status_period_ns: u64,
}

impl Default for GripperConfig {
    /// Unit 9 at 115200 baud, 2F-85 ranges, 50 ms timeout, 2 retries, status at 100 Hz.
    fn default() -> Self {
        Self {
            unit: DEFAULT_UNIT,
            baud: DEFAULT_BAUD,
            spec: GripperSpec::TWO_F_85,
            response_timeout_ns: 50_000_000,
            retries: 2,
            status_period_ns: 10_000_000,
        }
    }
}

/// What a transaction was for, in error messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Operation {
    /// Reset (action request 0).
    Reset,
    /// Activate.
    Activate,
    /// Move to a position.
    MoveTo,
    /// Stop.
    Stop,
    /// Read the status registers.
    ReadStatus,
}

impl fmt::Display for Operation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Reset => "reset",
            Self::Activate => "activate",
            Self::MoveTo => "move",
            Self::Stop => "stop",
            Self::ReadStatus => "status read",
        })
    }
}

/// What went wrong with the gripper; every message names it by its unit address.
#[derive(Debug, thiserror::Error)]
pub enum GripperError {
    /// The configuration is unusable.
    #[error("gripper: invalid configuration: {0}")]
    Config(&'static str),
    /// A command value out of range; nothing was sent.
    #[error("gripper (Modbus unit {unit}): {operation} refused: {reason}")]
    OutOfRange {
        /// The unit.
        unit: u8,
        /// The refused command.
        operation: Operation,
        /// Which value, and its range.
        reason: OutOfRange,
    },
    /// A motion command before activation completed (or after a major fault); nothing was
    /// sent.
    #[error(
        "gripper (Modbus unit {unit}): {operation} refused: not activated (activate first and wait for activation complete)"
    )]
    NotActivated {
        /// The unit.
        unit: u8,
        /// The refused command.
        operation: Operation,
    },
    /// The command queue is full; nothing was queued.
    #[error("gripper (Modbus unit {unit}): {operation} refused: {queued} commands already waiting")]
    Busy {
        /// The unit.
        unit: u8,
        /// The refused command.
        operation: Operation,
        /// Commands waiting.
        queued: usize,
    },
    /// No valid response after every attempt.
    #[error(
        "gripper (Modbus unit {unit}): {operation}: no valid response within {timeout_ms} ms, {attempts} attempts"
    )]
    Timeout {
        /// The unit.
        unit: u8,
        /// The transaction.
        operation: Operation,
        /// The response timeout per attempt, ms.
        timeout_ms: u64,
        /// Attempts made.
        attempts: u32,
    },
    /// The gripper answered with a Modbus exception.
    #[error("gripper (Modbus unit {unit}): {operation}: the gripper answered {code}")]
    Exception {
        /// The unit.
        unit: u8,
        /// The transaction.
        operation: Operation,
        /// The exception.
        code: ExceptionCode,
    },
    /// The serial transport failed (the error names the port).
    #[error("gripper (Modbus unit {unit}): {source}")]
    Serial {
        /// The unit.
        unit: u8,
        /// The transport's error.
        #[source]
        source: SerialError,
    },
    /// A request could not be encoded (not expected with a valid configuration).
    #[error("gripper (Modbus unit {unit}): {source}")]
    Encode {
        /// The unit.
        unit: u8,
        /// The encoder's error.
        #[source]
        source: EncodeError,
    },
}

/// Counters of a [`Gripper`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GripperStats {
    /// Requests whose last byte went out (resends included).
    pub requests: u64,
    /// Valid, matching responses.
    pub responses: u64,
    /// Resends after a missing or bad response.
    pub retries: u64,
    /// Transactions given up.
    pub timeouts: u64,
    /// Exception responses.
    pub exceptions: u64,
    /// Frames that decoded but did not answer the request in flight (wrong unit, function
    /// or content), ignored.
    pub unexpected: u64,
    /// The response decoder's counters (bad CRCs, garbage bytes, truncated frames).
    pub decoder: DecoderStats,
}

/// A queued register write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Command {
    operation: Operation,
    regs: CommandRegisters,
}

/// The transaction on the line.
#[derive(Debug, Clone)]
struct InFlight {
    operation: Operation,
    command: Option<CommandRegisters>,
    adu: Adu,
    written: usize,
    /// When this attempt began (the deadline runs from here while the line does not take
    /// the bytes).
    started_ns: u64,
    /// When the last byte went out.
    sent_ns: Option<u64>,
    attempts: u32,
    /// A status read issued after every queued activation step was acknowledged: its answer
    /// says whether the gripper is ready.
    counts_for_readiness: bool,
}

const QUEUE_LEN: usize = 4;

/// The host side of the gripper: a Modbus RTU client over any [`SerialLink`].
#[derive(Debug)]
pub struct Gripper<L: SerialLink> {
    link: L,
    config: GripperConfig,
    decoder: ResponseDecoder,
    gap_ns: u64,
    queue: heapless::Deque<Command, QUEUE_LEN>,
    in_flight: Option<InFlight>,
    /// When the line last carried a frame end (ours or a response), for the t3.5 gap.
    line_busy_until_ns: u64,
    next_status_ns: Option<u64>,
    last_status: Option<GripperStatus>,
    /// Whether a current status shows the gripper ready for motion commands.
    ready: bool,
    /// An activation (reset + activate) is queued or on the line.
    activation_outstanding: bool,
    /// The last transaction started was a command (status reads then go first).
    last_was_command: bool,
    /// The last command block sent, to stop without changing position, speed and force.
    last_command: CommandRegisters,
    stats: GripperStats,
}

impl<L: SerialLink> Gripper<L> {
    /// A driver for the gripper at `config.unit` on `link`. Nothing is sent until `poll`.
    pub fn new(link: L, config: GripperConfig) -> Result<Self, GripperError> {
        if config.unit == 0 || config.unit > super::modbus_rtu::MAX_UNIT {
            return Err(GripperError::Config("unit address must be 1-247"));
        }
        if config.baud == 0 {
            return Err(GripperError::Config("baud rate must be greater than zero"));
        }
        if config.response_timeout_ns == 0 || config.status_period_ns == 0 {
            return Err(GripperError::Config(
                "response timeout and status period must be greater than zero",
            ));
        }
        if !config.spec.is_valid() {
            return Err(GripperError::Config(
                "gripper spec ranges must be finite, non-negative and non-empty",
            ));
        }
        Ok(Self {
            link,
            config,
            decoder: ResponseDecoder::new(config.baud),
            gap_ns: silent_interval_ns(config.baud),
            queue: heapless::Deque::new(),
            in_flight: None,
            line_busy_until_ns: 0,
            next_status_ns: None,
            last_status: None,
            ready: false,
            activation_outstanding: false,
            last_was_command: false,
            last_command: CommandRegisters::default(),
            stats: GripperStats::default(),
        })
    }

    /// Queues a reset followed by an activation (the family activates on a rising edge of
    /// `rACT`). Watch the status for [`Activation::Complete`].
    pub fn activate(&mut self) -> Result<(), GripperError> {
        if self.queue.capacity() - self.queue.len() < 2 {
            return Err(self.busy(Operation::Activate));
        }
        self.enqueue(Operation::Reset, CommandRegisters::default())?;
        self.ready = false;
        self.activation_outstanding = true;
        self.enqueue(
            Operation::Activate,
            CommandRegisters {
                action: R_ACT,
                ..CommandRegisters::default()
            },
        )
    }

    /// Queues a move to `opening_m` at `speed_m_s`, squeezing with `force_n` if an object is
    /// met. Refused (nothing queued) when a value is out of range or the gripper is not
    /// ready. A motion command waiting to be sent is replaced.
    pub fn move_to(
        &mut self,
        opening_m: f32,
        speed_m_s: f32,
        force_n: f32,
    ) -> Result<(), GripperError> {
        let op = Operation::MoveTo;
        let spec = self.config.spec;
        let out_of_range = |reason| GripperError::OutOfRange {
            unit: self.config.unit,
            operation: op,
            reason,
        };
        let position = spec.opening_to_raw(opening_m).map_err(out_of_range)?;
        let speed = spec.speed_to_raw(speed_m_s).map_err(out_of_range)?;
        let force = spec.force_to_raw(force_n).map_err(out_of_range)?;
        self.require_ready(op)?;
        self.enqueue_motion(
            op,
            CommandRegisters {
                action: R_ACT | R_GTO,
                position,
                speed,
                force,
            },
        )
    }

    /// Queues a stop (go-to bit cleared, activation kept). A no-op when the gripper is not
    /// activated, since it cannot be moving then; a motion command waiting is replaced.
    pub fn stop(&mut self) -> Result<(), GripperError> {
        if !self.ready {
            return Ok(());
        }
        let regs = CommandRegisters {
            action: R_ACT,
            ..self.last_command
        };
        self.enqueue_motion(Operation::Stop, regs)
    }

    /// Moves bytes, handles a response or a timeout, and starts the next transaction when
    /// the line allows. Returns the status when a status read was answered in this call.
    pub fn poll(&mut self, now_ns: u64) -> Result<Option<GripperStatus>, GripperError> {
        self.flush(now_ns)?;
        let result = self.receive(now_ns)?;
        if result.is_some() {
            return Ok(result);
        }
        self.check_timeout(now_ns)?;
        self.start_next(now_ns)?;
        Ok(None)
    }

    /// The last status received.
    pub fn status(&self) -> Option<&GripperStatus> {
        self.last_status.as_ref()
    }

    /// Whether motion commands are accepted: a status read issued after the last
    /// activation was acknowledged shows activation complete and no major fault.
    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// Whether no command is queued or on the line.
    pub fn is_idle(&self) -> bool {
        self.queue.is_empty()
            && self
                .in_flight
                .as_ref()
                .is_none_or(|f| f.operation == Operation::ReadStatus)
    }

    /// Counters.
    pub fn stats(&self) -> GripperStats {
        GripperStats {
            decoder: self.decoder.stats(),
            ..self.stats
        }
    }

    /// The configuration.
    pub fn config(&self) -> &GripperConfig {
        &self.config
    }

    /// The transport.
    pub fn link(&self) -> &L {
        &self.link
    }

    /// Gives the transport back.
    pub fn into_link(self) -> L {
        self.link
    }

    fn busy(&self, operation: Operation) -> GripperError {
        GripperError::Busy {
            unit: self.config.unit,
            operation,
            queued: self.queue.len(),
        }
    }

    fn require_ready(&self, operation: Operation) -> Result<(), GripperError> {
        if self.ready {
            Ok(())
        } else {
            Err(GripperError::NotActivated {
                unit: self.config.unit,
                operation,
            })
        }
    }

    fn enqueue(
        &mut self,
        operation: Operation,
        regs: CommandRegisters,
    ) -> Result<(), GripperError> {
        self.queue
            .push_back(Command { operation, regs })
            .map_err(|_| self.busy(operation))
    }

    fn enqueue_motion(
        &mut self,
        operation: Operation,
        regs: CommandRegisters,
    ) -> Result<(), GripperError> {
        if let Some(back) = self.queue.back_mut()
            && matches!(back.operation, Operation::MoveTo | Operation::Stop)
        {
            *back = Command { operation, regs };
            return Ok(());
        }
        self.enqueue(operation, regs)
    }

    fn serial(&self, source: SerialError) -> GripperError {
        GripperError::Serial {
            unit: self.config.unit,
            source,
        }
    }

    fn flush(&mut self, now_ns: u64) -> Result<(), GripperError> {
        if now_ns < self.line_busy_until_ns {
            // Keep the t3.5 silence between frames.
            return Ok(());
        }
        let Some(f) = self.in_flight.as_mut() else {
            return Ok(());
        };
        while f.written < f.adu.len() {
            let n = match self.link.write(&f.adu.as_bytes()[f.written..]) {
                Ok(n) => n,
                Err(source) => {
                    return Err(GripperError::Serial {
                        unit: self.config.unit,
                        source,
                    });
                }
            };
            if n == 0 {
                return Ok(());
            }
            f.written = (f.written + n).min(f.adu.len());
        }
        if f.sent_ns.is_none() {
            f.sent_ns = Some(now_ns);
            self.stats.requests += 1;
        }
        Ok(())
    }

    fn receive(&mut self, now_ns: u64) -> Result<Option<GripperStatus>, GripperError> {
        let mut buf = [0u8; 64];
        // Bounded: at most a few buffers' worth per poll.
        for _ in 0..16 {
            let room = self.decoder.space().min(buf.len());
            let n = if room == 0 {
                0
            } else {
                self.link
                    .read(&mut buf[..room])
                    .map_err(|e| self.serial(e))?
            };
            self.decoder.push(&buf[..n], now_ns);
            while let Some(frame) = self.decoder.next_response(now_ns) {
                // Bad frames are counted by the decoder; the request is resent on timeout.
                let Ok(frame) = frame else { continue };
                if let Some(outcome) = self.handle(frame, now_ns)? {
                    return Ok(Some(outcome));
                }
            }
            if n == 0 {
                break;
            }
        }
        Ok(None)
    }

    /// Matches a response against the transaction in flight.
    fn handle(
        &mut self,
        frame: super::modbus_rtu::ResponseFrame,
        now_ns: u64,
    ) -> Result<Option<GripperStatus>, GripperError> {
        let unit = self.config.unit;
        let Some(f) = self.in_flight.as_ref() else {
            self.stats.unexpected += 1;
            return Ok(None);
        };
        let expected_fc = if f.operation == Operation::ReadStatus {
            FC_READ_INPUT
        } else {
            FC_WRITE_MULTIPLE
        };
        if frame.unit != unit || frame.response.function() != expected_fc || f.sent_ns.is_none() {
            self.stats.unexpected += 1;
            return Ok(None);
        }
        let operation = f.operation;
        let command = f.command;
        let counts_for_readiness = f.counts_for_readiness;
        let outcome = match frame.response {
            Response::Exception { code, .. } => Err(code),
            Response::ReadInputRegisters { values } if values.len() == 3 => {
                Ok(Some([values[0], values[1], values[2]]))
            }
            Response::WriteMultipleRegisters { address, count }
                if address == COMMAND_BASE && count == BLOCK_LEN =>
            {
                Ok(None)
            }
            _ => {
                self.stats.unexpected += 1;
                return Ok(None);
            }
        };
        // The transaction is over.
        self.in_flight = None;
        self.line_busy_until_ns = now_ns.saturating_add(self.gap_ns);
        if operation == Operation::Activate {
            self.activation_outstanding = false;
        }
        match outcome {
            Err(code) => {
                self.stats.exceptions += 1;
                Err(GripperError::Exception {
                    unit,
                    operation,
                    code,
                })
            }
            Ok(Some(regs)) => {
                self.stats.responses += 1;
                let status = GripperStatus::from_registers(
                    StatusRegisters::from_registers(regs),
                    &self.config.spec,
                    now_ns,
                );
                self.last_status = Some(status);
                if counts_for_readiness && !self.activation_outstanding {
                    self.ready = status.is_ready();
                }
                Ok(Some(status))
            }
            Ok(None) => {
                self.stats.responses += 1;
                if let Some(c) = command {
                    self.last_command = c;
                }
                // A command changes the status: read it soon.
                self.next_status_ns = Some(now_ns);
                Ok(None)
            }
        }
    }

    fn check_timeout(&mut self, now_ns: u64) -> Result<(), GripperError> {
        let timeout = self.config.response_timeout_ns;
        let Some(f) = self.in_flight.as_mut() else {
            return Ok(());
        };
        let since = f.sent_ns.unwrap_or(f.started_ns);
        if now_ns.saturating_sub(since) < timeout {
            return Ok(());
        }
        // Whatever partial response is buffered belongs to the abandoned attempt.
        self.decoder.clear();
        self.line_busy_until_ns = now_ns.saturating_add(self.gap_ns);
        if f.attempts <= u32::from(self.config.retries) {
            f.attempts += 1;
            f.written = 0;
            f.started_ns = now_ns;
            f.sent_ns = None;
            self.stats.retries += 1;
            return Ok(());
        }
        let (operation, attempts) = (f.operation, f.attempts);
        self.in_flight = None;
        self.stats.timeouts += 1;
        if operation == Operation::ReadStatus {
            self.next_status_ns = Some(now_ns);
        }
        if operation == Operation::Activate {
            self.activation_outstanding = false;
        }
        Err(GripperError::Timeout {
            unit: self.config.unit,
            operation,
            timeout_ms: timeout / 1_000_000,
            attempts,
        })
    }

    fn start_next(&mut self, now_ns: u64) -> Result<(), GripperError> {
        if self.in_flight.is_some() {
            // A resend after a timeout goes out once the gap has passed.
            return self.flush(now_ns);
        }
        if now_ns < self.line_busy_until_ns {
            return Ok(());
        }
        let unit = self.config.unit;
        let status_due = self.next_status_ns.is_none_or(|t| now_ns >= t);
        // Commands go first, but never starve the status reads.
        let command_first = !(status_due && self.last_was_command);
        let next_command = if command_first {
            self.queue.pop_front()
        } else {
            None
        };
        let (operation, command, request) = if let Some(c) = next_command {
            let mut values = Registers::new();
            for v in c.regs.to_registers() {
                // 3 < capacity.
                let _ = values.push(v);
            }
            (
                c.operation,
                Some(c.regs),
                Request::WriteMultipleRegisters {
                    address: COMMAND_BASE,
                    values,
                },
            )
        } else if status_due {
            self.next_status_ns = Some(now_ns.saturating_add(self.config.status_period_ns));
            (
                Operation::ReadStatus,
                None,
                Request::ReadInputRegisters {
                    address: STATUS_BASE,
                    count: BLOCK_LEN,
                },
            )
        } else {
            return Ok(());
        };
        let adu = encode_request(unit, &request)
            .map_err(|source| GripperError::Encode { unit, source })?;
        self.in_flight = Some(InFlight {
            operation,
            command,
            adu,
            started_ns: now_ns,
            written: 0,
            sent_ns: None,
            attempts: 1,
            counts_for_readiness: !self.activation_outstanding,
        });
        self.last_was_command = command.is_some();
        self.flush(now_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn command_block_layout() {
        let c = CommandRegisters {
            action: R_ACT | R_GTO,
            position: 0xAB,
            speed: 0x12,
            force: 0x34,
        };
        assert_eq!(c.to_registers(), [0x0900, 0x00AB, 0x1234]);
        assert_eq!(CommandRegisters::from_registers(c.to_registers()), c);
    }

    #[test]
    fn status_block_layout() {
        let s = StatusRegisters {
            activated: true,
            go_to: true,
            activation: Activation::Complete,
            object: ObjectStatus::ContactClosing,
            fault: 0x0E,
            position_request: 0xFF,
            position: 0x80,
            current: 0x20,
        };
        // gACT | gGTO | gSTA=3 | gOBJ=2 = 0b1011_1001.
        assert_eq!(s.to_registers(), [0xB900, 0x0EFF, 0x8020]);
        assert_eq!(StatusRegisters::from_registers(s.to_registers()), s);
    }

    #[test]
    fn si_conversions_and_refusals() {
        let spec = GripperSpec::TWO_F_85;
        assert_eq!(spec.opening_to_raw(0.085), Ok(0));
        assert_eq!(spec.opening_to_raw(0.0), Ok(255));
        assert!((spec.opening_from_raw(spec.opening_to_raw(0.05).unwrap()) - 0.05).abs() < 2e-4);
        assert_eq!(spec.speed_to_raw(0.150), Ok(255));
        assert_eq!(spec.force_to_raw(20.0), Ok(0));
        let e = spec.opening_to_raw(0.09).unwrap_err();
        assert_eq!(e.quantity, Quantity::Opening);
        assert_eq!(e.to_string(), "opening 0.09 m is outside 0 to 0.085 m");
        assert!(spec.speed_to_raw(f32::NAN).is_err());
        assert!(spec.force_to_raw(300.0).is_err());
        assert!(spec.speed_to_raw(0.01).is_err());
        assert!(GripperSpec::TWO_F_140.is_valid());
    }

    #[test]
    fn fault_codes() {
        for raw in 0..=255u8 {
            assert_eq!(GripperFault::from_raw(raw).raw(), raw);
        }
        assert!(GripperFault::Overcurrent.is_major());
        assert!(!GripperFault::NotActivated.is_major());
        assert!(
            GripperFault::from_raw(0x0E)
                .to_string()
                .contains("overcurrent")
        );
    }

    /// A line that answers every read with the next bytes of a script.
    #[derive(Debug, Default)]
    struct Script {
        rx: std::collections::VecDeque<u8>,
        written: usize,
    }

    impl SerialLink for Script {
        fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError> {
            self.written += bytes.len();
            Ok(bytes.len())
        }
        fn read(&mut self, buf: &mut [u8]) -> Result<usize, SerialError> {
            let n = buf.len().min(self.rx.len()).min(7);
            for (slot, b) in buf.iter_mut().zip(self.rx.drain(..n)) {
                *slot = b;
            }
            Ok(n)
        }
    }

    proptest! {
        #[test]
        fn arbitrary_responses_never_panic_the_driver(
            noise in proptest::collection::vec(any::<u8>(), 0..2000),
        ) {
            let mut g = Gripper::new(Script::default(), GripperConfig::default()).unwrap();
            g.link.rx.extend(noise.iter().copied());
            let mut now = 0;
            for _ in 0..400 {
                match g.poll(now) {
                    Ok(_) => {}
                    Err(GripperError::Timeout { .. } | GripperError::Exception { .. }) => {}
                    Err(e) => prop_assert!(false, "{}", e),
                }
                now += 1_000_000;
            }
            prop_assert!(g.link.written > 0);
        }
    }

    proptest! {
        #[test]
        fn status_decoding_is_total(r in any::<[u16; 3]>()) {
            let s = StatusRegisters::from_registers(r);
            let g = GripperStatus::from_registers(s, &GripperSpec::TWO_F_85, 0);
            prop_assert!(g.opening_m >= 0.0 && g.opening_m <= 0.085);
            // Round trip of the meaningful bits.
            prop_assert_eq!(StatusRegisters::from_registers(s.to_registers()), s);
        }

        #[test]
        fn in_range_values_round_trip_within_a_count(o in 0.0f32..=0.085, v in 0.02f32..=0.15, f in 20.0f32..=235.0) {
            let spec = GripperSpec::TWO_F_85;
            let o2 = spec.opening_from_raw(spec.opening_to_raw(o).unwrap());
            prop_assert!((o2 - o).abs() <= 0.085 / 255.0);
            let v2 = spec.speed_from_raw(spec.speed_to_raw(v).unwrap());
            prop_assert!((v2 - v).abs() <= 0.13 / 255.0);
            let f2 = spec.force_from_raw(spec.force_to_raw(f).unwrap());
            prop_assert!((f2 - f).abs() <= 215.0 / 255.0);
        }
    }
}
