//! What the two proximity sensor emulators share: the frame schedule, the distance source,
//! the sample counter and the injected faults. The transports differ only in how a reading
//! goes out (a CAN frame, or bytes through a UART FIFO).

use super::{DistanceSource, Schedule};
use crate::protocol::proximity::{ProximityReading, SensorStatus};

/// One emulated sensor's behaviour, transport aside.
#[derive(Debug)]
pub(crate) struct SensorCore<D> {
    pub(crate) distance: D,
    schedule: Schedule,
    sensor: u8,
    seq: u8,
    /// Fault: send nothing.
    pub(crate) silent: bool,
    /// Fault: this status instead of the one the distance implies.
    pub(crate) forced_status: Option<SensorStatus>,
    /// Fault: this many more frames go out corrupt.
    pub(crate) corrupt_remaining: u32,
}

/// A reading that is due, and whether the transport must corrupt its frame.
pub(crate) struct DueReading {
    pub(crate) reading: ProximityReading,
    pub(crate) corrupt: bool,
}

impl<D: DistanceSource> SensorCore<D> {
    pub(crate) fn new(sensor: u8, period_ns: u64, distance: D) -> Self {
        Self {
            distance,
            schedule: Schedule::new(period_ns),
            sensor,
            seq: 0,
            silent: false,
            forced_status: None,
            corrupt_remaining: 0,
        }
    }

    /// The reading due at `now_ns`, if one is and the sensor is not silent; the sample
    /// counter advances with every reading handed out.
    pub(crate) fn due(&mut self, now_ns: u64) -> Option<DueReading> {
        if !self.schedule.due(now_ns) || self.silent {
            return None;
        }
        let distance_m = self.distance.distance_m(now_ns);
        let status = self.forced_status.unwrap_or(if distance_m.is_finite() {
            SensorStatus::Ok
        } else {
            SensorStatus::NoTarget
        });
        let reading = ProximityReading {
            sensor: self.sensor,
            distance_m,
            status,
            seq: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let corrupt = self.corrupt_remaining > 0;
        self.corrupt_remaining = self.corrupt_remaining.saturating_sub(1);
        Some(DueReading { reading, corrupt })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::FixedDistance;

    #[test]
    fn readings_follow_the_schedule_and_the_faults() {
        let mut core = SensorCore::new(3, 10, FixedDistance(0.1));
        let r = core.due(0).expect("due at the first step");
        assert_eq!((r.reading.sensor, r.reading.seq, r.corrupt), (3, 0, false));
        assert_eq!(r.reading.status, SensorStatus::Ok);
        assert!(core.due(5).is_none(), "not due within the period");
        core.corrupt_remaining = 1;
        core.forced_status = Some(SensorStatus::Fault);
        let r = core.due(10).unwrap();
        assert_eq!((r.reading.seq, r.corrupt), (1, true));
        assert_eq!(r.reading.status, SensorStatus::Fault);
        core.forced_status = None;
        core.distance = FixedDistance(f32::INFINITY);
        let r = core.due(20).unwrap();
        assert_eq!((r.reading.seq, r.corrupt), (2, false));
        assert_eq!(r.reading.status, SensorStatus::NoTarget);
        core.silent = true;
        assert!(core.due(30).is_none());
        core.silent = false;
        assert_eq!(
            core.due(40).unwrap().reading.seq,
            3,
            "silence skips no number"
        );
    }
}
