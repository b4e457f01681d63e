//! The arm's external streaming interface on CAN.
//!
//! Shaped like an industrial arm's external Cartesian streaming mode (KUKA RSI, ABB EGM,
//! Stäubli/DENSO slave mode): the host enables streaming, then sends one TCP setpoint per
//! cycle; the arm interpolates, answers with status and measured TCP feedback, and faults if
//! setpoints stop arriving. Standard ids, offsets from `base_id` (default 0x080); the
//! quick-stop has the lowest id so it wins arbitration over every other frame of the cell.
//!
//! | id | dir | name | payload (DLC 8 for all) |
//! | --- | --- | --- | --- |
//! | base+0x00 | host→arm | QUICK_STOP | 0: reason, 1: seq, 2..7: 0, 7: CRC-8 over id + 0..7 |
//! | base+0x01 | host→arm | CONTROL | 0: command (1 enable streaming, 2 halt, 3 reset fault), 1: seq, 7: CRC |
//! | base+0x10 | host→arm | SETPOINT_POS | position, see [`super::pack`] |
//! | base+0x11 | host→arm | SETPOINT_ROT | rotation + seq + pair CRC, see [`super::pack`] |
//! | base+0x20 | arm→host | STATUS | 0: state, 1: error code, 2: last applied setpoint seq, 3: quick-stops seen (wraps), 7: CRC |
//! | base+0x21 | arm→host | FEEDBACK_POS | measured TCP position |
//! | base+0x22 | arm→host | FEEDBACK_ROT | measured TCP rotation |
//!
//! QUICK_STOP stops at the arm's maximum deceleration (category 1 stop); CONTROL/halt stops
//! along the path at normal deceleration and leaves streaming mode.

use super::crc::crc8_j1850;
use super::pack::{self, PackError};
use crate::can::{CanFrame, CanId};
use shm_schema::Pose;

pub const QUICK_STOP: u16 = 0x00;
pub const CONTROL: u16 = 0x01;
pub const SETPOINT_POS: u16 = 0x10;
pub const SETPOINT_ROT: u16 = 0x11;
pub const STATUS: u16 = 0x20;
pub const FEEDBACK_POS: u16 = 0x21;
pub const FEEDBACK_ROT: u16 = 0x22;

/// Highest offset in use.
const LAST_OFFSET: u16 = FEEDBACK_ROT;

/// CONTROL commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ControlCommand {
    EnableStreaming = 1,
    Halt = 2,
    ResetFault = 3,
}

impl ControlCommand {
    pub fn from_raw(raw: u8) -> Option<Self> {
        match raw {
            1 => Some(Self::EnableStreaming),
            2 => Some(Self::Halt),
            3 => Some(Self::ResetFault),
            _ => None,
        }
    }
}

/// Why the host asked for a quick-stop (logged by the arm).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum StopReason {
    Requested = 1,
    ProximityTrip = 2,
    SensorFault = 3,
    SupervisorLost = 4,
    InvalidCommand = 5,
    /// The controller is going down on a fault it cannot handle (a panic, a fatal signal).
    ControllerFailure = 6,
}

/// The arm's state as it reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ArmState {
    /// Powered, holding, not streaming.
    Idle = 0,
    /// Following streamed setpoints.
    Streaming = 1,
    /// Decelerating after a quick-stop or halt.
    Stopping = 2,
    /// At standstill after a stop; needs CONTROL/enable to stream again.
    Stopped = 3,
    /// Faulted (e.g. setpoint watchdog); needs CONTROL/reset.
    Fault = 4,
}

impl ArmState {
    pub fn from_raw(raw: u8) -> Option<Self> {
        match raw {
            0 => Some(Self::Idle),
            1 => Some(Self::Streaming),
            2 => Some(Self::Stopping),
            3 => Some(Self::Stopped),
            4 => Some(Self::Fault),
            _ => None,
        }
    }
}

/// Arm error codes carried in STATUS.
pub mod error_code {
    pub const NONE: u8 = 0;
    /// Setpoints stopped arriving while streaming.
    pub const SETPOINT_TIMEOUT: u8 = 1;
    /// A setpoint jumped further than the arm can follow in one cycle.
    pub const SETPOINT_JUMP: u8 = 2;
    /// A setpoint outside the arm's reach.
    pub const UNREACHABLE: u8 = 3;

    /// What an error code means, for messages ("unknown" for a code this layout lacks).
    pub fn describe(code: u8) -> &'static str {
        match code {
            NONE => "no error",
            SETPOINT_TIMEOUT => "setpoints stopped arriving",
            SETPOINT_JUMP => "a setpoint jumped too far from the arm",
            UNREACHABLE => "a setpoint out of reach",
            _ => "unknown error code",
        }
    }
}

/// Host → arm messages.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArmCommand {
    QuickStop { reason: u8, seq: u8 },
    Control { command: ControlCommand, seq: u8 },
    Setpoint { pose: Pose, seq: u8 },
}

/// Arm → host messages.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArmReport {
    Status {
        state: ArmState,
        error: u8,
        applied_seq: u8,
        quick_stops: u8,
    },
    Feedback {
        pose: Pose,
    },
}

/// Why an arm frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ArmCanError {
    #[error("arm frame {offset:#x}: DLC {len}, expected 8")]
    Length { offset: u16, len: usize },
    #[error("arm frame {offset:#x}: CRC mismatch")]
    Checksum { offset: u16 },
    #[error("arm frame {offset:#x}: unknown value {value} in byte {byte}")]
    UnknownValue { offset: u16, byte: u8, value: u8 },
    #[error("arm frame {offset:#x}: {source}")]
    Pose { offset: u16, source: PackError },
    #[error("arm frame {offset:#x}: rotation without a matching position frame")]
    Unpaired { offset: u16 },
    #[error("arm id layout: base {0:#x} leaves the 11-bit id range")]
    Layout(u16),
}

/// The arm's ids on the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArmCanLayout {
    pub base_id: u16,
}

impl Default for ArmCanLayout {
    fn default() -> Self {
        Self { base_id: 0x080 }
    }
}

fn short_crc(id: u16, data: &[u8; 8]) -> u8 {
    let mut buf = [0u8; 9];
    buf[..2].copy_from_slice(&id.to_le_bytes());
    buf[2..].copy_from_slice(&data[..7]);
    crc8_j1850(&buf)
}

fn payload(frame: &CanFrame, offset: u16) -> Result<[u8; 8], ArmCanError> {
    let data = frame.data();
    if data.len() != 8 {
        return Err(ArmCanError::Length {
            offset,
            len: data.len(),
        });
    }
    let mut bytes = [0u8; 8];
    bytes.copy_from_slice(data);
    Ok(bytes)
}

impl ArmCanLayout {
    pub fn validate(&self) -> Result<(), ArmCanError> {
        if self.base_id as u32 + LAST_OFFSET as u32 > CanId::STANDARD_MAX as u32 {
            return Err(ArmCanError::Layout(self.base_id));
        }
        Ok(())
    }

    fn frame(&self, offset: u16, data: &[u8; 8]) -> Result<CanFrame, ArmCanError> {
        self.validate()?;
        CanFrame::new(CanId::Standard(self.base_id + offset), data)
            .map_err(|_| ArmCanError::Layout(self.base_id))
    }

    fn short(&self, offset: u16, b0: u8, b1: u8, b2: u8, b3: u8) -> Result<CanFrame, ArmCanError> {
        let mut data = [b0, b1, b2, b3, 0, 0, 0, 0];
        data[7] = short_crc(self.base_id + offset, &data);
        self.frame(offset, &data)
    }

    /// The offset of a frame of this arm, if it is one.
    pub fn offset_of(&self, frame: &CanFrame) -> Option<u16> {
        match frame.id() {
            CanId::Standard(id) if id >= self.base_id && id <= self.base_id + LAST_OFFSET => {
                Some(id - self.base_id)
            }
            _ => None,
        }
    }

    /// The quick-stop frame (one frame).
    pub fn quick_stop(&self, reason: u8, seq: u8) -> Result<CanFrame, ArmCanError> {
        self.short(QUICK_STOP, reason, seq, 0, 0)
    }

    pub fn control(&self, command: ControlCommand, seq: u8) -> Result<CanFrame, ArmCanError> {
        self.short(CONTROL, command as u8, seq, 0, 0)
    }

    /// A setpoint: position frame first, then rotation frame.
    pub fn setpoint(&self, pose: &Pose, seq: u8) -> Result<[CanFrame; 2], ArmCanError> {
        let (p, r) = pack::pack_pose(pose, seq).map_err(|source| ArmCanError::Pose {
            offset: SETPOINT_POS,
            source,
        })?;
        Ok([self.frame(SETPOINT_POS, &p)?, self.frame(SETPOINT_ROT, &r)?])
    }

    pub fn status(
        &self,
        state: ArmState,
        error: u8,
        applied_seq: u8,
        quick_stops: u8,
    ) -> Result<CanFrame, ArmCanError> {
        self.short(STATUS, state as u8, error, applied_seq, quick_stops)
    }

    /// Measured TCP pose: position frame then rotation frame.
    pub fn feedback(&self, pose: &Pose, seq: u8) -> Result<[CanFrame; 2], ArmCanError> {
        let (p, r) = pack::pack_pose(pose, seq).map_err(|source| ArmCanError::Pose {
            offset: FEEDBACK_POS,
            source,
        })?;
        Ok([self.frame(FEEDBACK_POS, &p)?, self.frame(FEEDBACK_ROT, &r)?])
    }

    fn check_short(&self, frame: &CanFrame, offset: u16) -> Result<[u8; 8], ArmCanError> {
        let bytes = payload(frame, offset)?;
        if short_crc(self.base_id + offset, &bytes) != bytes[7] {
            return Err(ArmCanError::Checksum { offset });
        }
        Ok(bytes)
    }
}

/// Pairs a position frame with the rotation frame that follows it.
#[derive(Debug, Clone, Copy, Default)]
struct PosePairer {
    position: Option<[u8; 8]>,
}

impl PosePairer {
    fn position(&mut self, bytes: [u8; 8]) {
        self.position = Some(bytes);
    }

    fn rotation(&mut self, bytes: [u8; 8], offset: u16) -> Result<(Pose, u8), ArmCanError> {
        let position = self
            .position
            .take()
            .ok_or(ArmCanError::Unpaired { offset })?;
        let seq = pack::rotation_seq(&bytes);
        if pack::position_seq_nibble(&position) != seq & 0x0F {
            return Err(ArmCanError::Unpaired { offset });
        }
        let pose = pack::unpack_pose(&position, &bytes)
            .map_err(|source| ArmCanError::Pose { offset, source })?;
        Ok((pose, seq))
    }
}

/// Arm-side decoder of host commands (stateful: setpoints span two frames).
#[derive(Debug, Clone, Copy, Default)]
pub struct ArmCommandDecoder {
    layout: ArmCanLayout,
    pairer: PosePairer,
}

impl ArmCommandDecoder {
    pub fn new(layout: ArmCanLayout) -> Self {
        Self {
            layout,
            pairer: PosePairer::default(),
        }
    }

    /// `Ok(None)`: not a command frame of this arm, or the first half of a setpoint.
    pub fn decode(&mut self, frame: &CanFrame) -> Result<Option<ArmCommand>, ArmCanError> {
        let Some(offset) = self.layout.offset_of(frame) else {
            return Ok(None);
        };
        match offset {
            QUICK_STOP => {
                let b = self.layout.check_short(frame, offset)?;
                Ok(Some(ArmCommand::QuickStop {
                    reason: b[0],
                    seq: b[1],
                }))
            }
            CONTROL => {
                let b = self.layout.check_short(frame, offset)?;
                let command = ControlCommand::from_raw(b[0]).ok_or(ArmCanError::UnknownValue {
                    offset,
                    byte: 0,
                    value: b[0],
                })?;
                Ok(Some(ArmCommand::Control { command, seq: b[1] }))
            }
            SETPOINT_POS => {
                self.pairer.position(payload(frame, offset)?);
                Ok(None)
            }
            SETPOINT_ROT => {
                let (pose, seq) = self.pairer.rotation(payload(frame, offset)?, offset)?;
                Ok(Some(ArmCommand::Setpoint { pose, seq }))
            }
            _ => Ok(None),
        }
    }
}

/// Host-side decoder of arm reports.
#[derive(Debug, Clone, Copy, Default)]
pub struct ArmReportDecoder {
    layout: ArmCanLayout,
    pairer: PosePairer,
}

impl ArmReportDecoder {
    pub fn new(layout: ArmCanLayout) -> Self {
        Self {
            layout,
            pairer: PosePairer::default(),
        }
    }

    /// `Ok(None)`: not a report frame of this arm, or the first half of a feedback pose.
    pub fn decode(&mut self, frame: &CanFrame) -> Result<Option<ArmReport>, ArmCanError> {
        let Some(offset) = self.layout.offset_of(frame) else {
            return Ok(None);
        };
        match offset {
            STATUS => {
                let b = self.layout.check_short(frame, offset)?;
                let state = ArmState::from_raw(b[0]).ok_or(ArmCanError::UnknownValue {
                    offset,
                    byte: 0,
                    value: b[0],
                })?;
                Ok(Some(ArmReport::Status {
                    state,
                    error: b[1],
                    applied_seq: b[2],
                    quick_stops: b[3],
                }))
            }
            FEEDBACK_POS => {
                self.pairer.position(payload(frame, offset)?);
                Ok(None)
            }
            FEEDBACK_ROT => {
                let (pose, _) = self.pairer.rotation(payload(frame, offset)?, offset)?;
                Ok(Some(ArmReport::Feedback { pose }))
            }
            _ => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn pose() -> Pose {
        Pose {
            translation_m: [0.4, -0.1, 0.25],
            rotation_xyzw: [1.0, 0.0, 0.0, 0.0],
        }
    }

    #[test]
    fn commands_round_trip() {
        let layout = ArmCanLayout::default();
        let mut dec = ArmCommandDecoder::new(layout);
        let stop = layout
            .quick_stop(StopReason::ProximityTrip as u8, 9)
            .unwrap();
        assert_eq!(stop.id(), CanId::Standard(0x080));
        assert_eq!(
            dec.decode(&stop).unwrap(),
            Some(ArmCommand::QuickStop { reason: 2, seq: 9 })
        );
        let ctl = layout.control(ControlCommand::EnableStreaming, 3).unwrap();
        assert_eq!(
            dec.decode(&ctl).unwrap(),
            Some(ArmCommand::Control {
                command: ControlCommand::EnableStreaming,
                seq: 3
            })
        );
        let [p, r] = layout.setpoint(&pose(), 45).unwrap();
        assert_eq!(dec.decode(&p).unwrap(), None);
        match dec.decode(&r).unwrap() {
            Some(ArmCommand::Setpoint { pose: got, seq }) => {
                assert_eq!(seq, 45);
                assert!((got.translation_m[0] - 0.4).abs() < 1e-5);
            }
            other => panic!("expected a setpoint, got {other:?}"),
        }
    }

    #[test]
    fn reports_round_trip() {
        let layout = ArmCanLayout::default();
        let mut dec = ArmReportDecoder::new(layout);
        let s = layout.status(ArmState::Stopping, 0, 12, 1).unwrap();
        assert_eq!(
            dec.decode(&s).unwrap(),
            Some(ArmReport::Status {
                state: ArmState::Stopping,
                error: 0,
                applied_seq: 12,
                quick_stops: 1
            })
        );
        let [p, r] = layout.feedback(&pose(), 5).unwrap();
        assert_eq!(dec.decode(&p).unwrap(), None);
        assert!(matches!(
            dec.decode(&r).unwrap(),
            Some(ArmReport::Feedback { .. })
        ));
    }

    #[test]
    fn rotation_without_position_and_bad_crc_are_refused() {
        let layout = ArmCanLayout::default();
        let mut dec = ArmCommandDecoder::new(layout);
        let [_, r] = layout.setpoint(&pose(), 1).unwrap();
        assert!(matches!(dec.decode(&r), Err(ArmCanError::Unpaired { .. })));
        let stop = layout.quick_stop(1, 1).unwrap();
        let mut bytes = [0u8; 8];
        bytes.copy_from_slice(stop.data());
        bytes[1] ^= 0xFF;
        let bad = CanFrame::new(stop.id(), &bytes).unwrap();
        assert!(matches!(
            dec.decode(&bad),
            Err(ArmCanError::Checksum { .. })
        ));
    }

    proptest! {
        #[test]
        fn arbitrary_frames_never_panic(id in 0x080u16..0x0A3, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let layout = ArmCanLayout::default();
            let frame = CanFrame::new(CanId::Standard(id), &data).unwrap();
            let _ = ArmCommandDecoder::new(layout).decode(&frame);
            let _ = ArmReportDecoder::new(layout).decode(&frame);
        }
    }
}
