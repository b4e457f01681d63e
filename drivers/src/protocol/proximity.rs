//! What a fingertip proximity sensor reports, whatever the transport.

/// The sensor's own judgement of its reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum SensorStatus {
    /// Distance valid.
    Ok = 0,
    /// Nothing within range; the distance field is meaningless (reads as "far").
    NoTarget = 1,
    /// The sensor detected an internal fault (emitter, receiver, supply).
    Fault = 2,
    /// The window is contaminated; readings cannot be trusted.
    Contaminated = 3,
}

impl SensorStatus {
    pub fn from_raw(raw: u8) -> Option<Self> {
        match raw {
            0 => Some(Self::Ok),
            1 => Some(Self::NoTarget),
            2 => Some(Self::Fault),
            3 => Some(Self::Contaminated),
            _ => None,
        }
    }

    /// Whether the reading may be used to decide that the way ahead is clear.
    pub fn is_trustworthy(self) -> bool {
        matches!(self, Self::Ok | Self::NoTarget)
    }
}

/// One decoded reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProximityReading {
    /// Index of the sensor on the hand (0-based).
    pub sensor: u8,
    /// Distance to the nearest surface; `f32::INFINITY` when the status is `NoTarget`.
    pub distance_m: f32,
    pub status: SensorStatus,
    /// The sensor's wrapping sample counter.
    pub seq: u8,
}

/// Wire distance unit: 0.1 mm in a u16; 0xFFFF is reserved for "no target".
pub const DISTANCE_STEP_M: f32 = 1e-4;
/// Largest encodable distance (6.5534 m).
pub const DISTANCE_MAX_M: f32 = 65534.0 * DISTANCE_STEP_M;
pub(crate) const NO_TARGET_RAW: u16 = 0xFFFF;

/// Distance to wire units, saturating; infinity and NaN become "no target".
pub(crate) fn distance_to_raw(distance_m: f32, status: SensorStatus) -> u16 {
    if status == SensorStatus::NoTarget || !distance_m.is_finite() {
        return NO_TARGET_RAW;
    }
    (distance_m.max(0.0) / DISTANCE_STEP_M).round().min(65534.0) as u16
}

pub(crate) fn distance_from_raw(raw: u16, status: SensorStatus) -> f32 {
    if raw == NO_TARGET_RAW || status == SensorStatus::NoTarget {
        f32::INFINITY
    } else {
        raw as f32 * DISTANCE_STEP_M
    }
}
