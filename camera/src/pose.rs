//! Where the camera was at an exposure: a short ring of the arm's feedback poses from the
//! controller's state, looked up by time, and the hand-eye transform on top.
//!
//! Each `ControllerState` carries the arm's feedback `measured_tcp` (`T_robot_flange`: the
//! frame the arm reports and is commanded in) and `arm_report_ns`, when that feedback
//! arrived, on the bus clock (`CLOCK_MONOTONIC`). The controller publishes every loop
//! iteration, so one report appears in many states: the ring keeps each report once.
//!
//! A pose is given for an exposure at `t` only when the feedback brackets `t` within a bound
//! (interpolated: linear in translation, slerp in rotation) or, failing that, when the
//! nearest report is within the bound. A frame whose pose is unknown is refused, never
//! stamped with a guess: perception would fuse it as if it were exact.

use std::collections::VecDeque;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use perception::reliability::fuser::from_shm_pose;
use shm_schema::ControllerState;

/// Feedback reports kept: half a second at a 1 kHz controller, four at 250 Hz.
pub const RING_CAPACITY: usize = 1024;

/// One arm report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// When the report arrived at the controller (bus clock, ns).
    pub t_ns: u64,
    pub robot_from_flange: Isometry3<f64>,
}

/// Why the arm's pose at an exposure is not known.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseUnknown {
    #[error(
        "no arm pose has come from the controller (is cell-controller running on this instance?)"
    )]
    NoState,
    #[error(
        "the nearest arm pose is {off_ms:.1} ms from the exposure (at most {bound_ms:.1} ms \
         allowed: the arm's feedback stopped or the frame is older than the pose ring)"
    )]
    TooFar { off_ms: f64, bound_ms: f64 },
}

/// The answer of [`PoseRing::at`].
#[derive(Debug, Clone, PartialEq)]
pub enum PoseAt {
    Pose(Isometry3<f64>),
    /// No report after the exposure yet, and one may still come within the bound: ask again.
    NotYet,
    Unknown(PoseUnknown),
}

/// The recent arm poses.
#[derive(Debug, Clone)]
pub struct PoseRing {
    samples: VecDeque<PoseSample>,
    bound_ns: u64,
    /// States whose pose was not a finite unit pose (a foreign writer's garbage).
    invalid: u64,
}

impl PoseRing {
    /// A ring that answers within `bound_ns` of a report.
    pub fn new(bound_ns: u64) -> Self {
        Self {
            samples: VecDeque::with_capacity(RING_CAPACITY),
            bound_ns,
            invalid: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// States refused for an invalid pose.
    pub fn invalid(&self) -> u64 {
        self.invalid
    }

    /// Takes a controller state; returns whether it held a new report.
    pub fn push_state(&mut self, state: &ControllerState) -> bool {
        if state.arm_report_ns == 0 {
            return false; // no feedback yet: measured_tcp is meaningless
        }
        if self
            .samples
            .back()
            .is_some_and(|s| s.t_ns >= state.arm_report_ns)
        {
            return false; // the same report again (or an older one)
        }
        let Some(pose) = from_shm_pose(&state.measured_tcp) else {
            self.invalid += 1;
            return false;
        };
        self.push(PoseSample {
            t_ns: state.arm_report_ns,
            robot_from_flange: pose,
        });
        true
    }

    /// Appends a report; older ones than the newest are ignored.
    pub fn push(&mut self, sample: PoseSample) {
        if self.samples.back().is_some_and(|s| s.t_ns >= sample.t_ns) {
            return;
        }
        if self.samples.len() == RING_CAPACITY {
            self.samples.pop_front();
        }
        self.samples.push_back(sample);
    }

    /// `T_robot_flange` at `t_ns`, the clock now reading `now_ns`.
    pub fn at(&self, t_ns: u64, now_ns: u64) -> PoseAt {
        let bound = self.bound_ns;
        // Reports at or after t may still come until t + bound.
        let may_come = now_ns < t_ns.saturating_add(bound);
        let after = self.samples.partition_point(|s| s.t_ns < t_ns);
        let a = after
            .checked_sub(1)
            .and_then(|i| self.samples.get(i))
            .copied();
        let b = self.samples.get(after).copied();
        let far = |off_ns: u64| {
            PoseAt::Unknown(PoseUnknown::TooFar {
                off_ms: off_ns as f64 * 1e-6,
                bound_ms: bound as f64 * 1e-6,
            })
        };
        match (a, b) {
            (None, None) if may_come => PoseAt::NotYet,
            (None, None) => PoseAt::Unknown(PoseUnknown::NoState),
            (Some(a), Some(b)) => {
                let (da, db) = (t_ns - a.t_ns, b.t_ns - t_ns);
                match (da <= bound, db <= bound) {
                    (true, true) => PoseAt::Pose(interpolate(&a, &b, t_ns)),
                    (true, false) => PoseAt::Pose(a.robot_from_flange),
                    (false, true) => PoseAt::Pose(b.robot_from_flange),
                    (false, false) => far(da.min(db)),
                }
            }
            (Some(_), None) if may_come => PoseAt::NotYet,
            (Some(a), None) if t_ns - a.t_ns <= bound => PoseAt::Pose(a.robot_from_flange),
            (Some(a), None) => far(t_ns - a.t_ns),
            (None, Some(b)) if b.t_ns - t_ns <= bound => PoseAt::Pose(b.robot_from_flange),
            (None, Some(b)) => far(b.t_ns - t_ns),
        }
    }
}

/// The pose between two reports at `t_ns` (`a.t_ns <= t_ns <= b.t_ns`).
fn interpolate(a: &PoseSample, b: &PoseSample, t_ns: u64) -> Isometry3<f64> {
    let span = b.t_ns.saturating_sub(a.t_ns);
    if span == 0 || t_ns <= a.t_ns {
        return a.robot_from_flange;
    }
    if t_ns >= b.t_ns {
        return b.robot_from_flange;
    }
    let s = (t_ns.saturating_sub(a.t_ns)) as f64 / span as f64;
    let (pa, pb) = (&a.robot_from_flange, &b.robot_from_flange);
    let t = pa.translation.vector.lerp(&pb.translation.vector, s);
    // Half a turn apart (no unique slerp) cannot happen within milliseconds: take the nearer.
    let r = pa
        .rotation
        .try_slerp(&pb.rotation, s, 1e-9)
        .unwrap_or(if s < 0.5 { pa.rotation } else { pb.rotation });
    Isometry3::from_parts(Translation3::from(t), r)
}

/// Bounds of a pose given on the command line or in a sidecar.
pub const MAX_TRANSLATION_MM: f64 = 10_000.0;
pub const MAX_ANGLE_DEG: f64 = 360.0;

/// `T_a_b` from a translation in mm and roll-pitch-yaw in degrees, `R = Rz(yaw) Ry(pitch)
/// Rx(roll)` (the cell file's convention); refused when not finite or out of bounds.
pub fn pose_from_mm_deg(
    translation_mm: [f64; 3],
    rpy_deg: [f64; 3],
) -> Result<Isometry3<f64>, String> {
    if let Some(v) = translation_mm
        .iter()
        .find(|v| !v.is_finite() || v.abs() > MAX_TRANSLATION_MM)
    {
        return Err(format!(
            "translation {v} mm: must be finite with |value| <= {MAX_TRANSLATION_MM} mm"
        ));
    }
    if let Some(v) = rpy_deg
        .iter()
        .find(|v| !v.is_finite() || v.abs() > MAX_ANGLE_DEG)
    {
        return Err(format!(
            "angle {v} deg: must be finite with |value| <= {MAX_ANGLE_DEG} deg"
        ));
    }
    let [x, y, z] = translation_mm.map(|v| v * 1e-3);
    let [r, p, w] = rpy_deg.map(f64::to_radians);
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(r, p, w),
    ))
}

/// Three comma-separated numbers (`X,Y,Z`), for the command line.
pub fn parse_triple(text: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [a, b, c] = parts.as_slice() else {
        return Err(format!("{text:?}: expected three comma-separated numbers"));
    };
    let num = |s: &str| {
        s.parse::<f64>()
            .map_err(|e| format!("{text:?}: {s:?} is not a number ({e})"))
    };
    Ok([num(a)?, num(b)?, num(c)?])
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use perception::reliability::fuser::to_shm_pose;

    const MS: u64 = 1_000_000;

    fn at_x(t_ns: u64, x_m: f64, yaw_deg: f64) -> PoseSample {
        PoseSample {
            t_ns,
            robot_from_flange: Isometry3::from_parts(
                Translation3::new(x_m, 0.0, 0.5),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_deg.to_radians()),
            ),
        }
    }

    fn ring(samples: &[PoseSample]) -> PoseRing {
        let mut r = PoseRing::new(20 * MS);
        for s in samples {
            r.push(*s);
        }
        r
    }

    fn pose(answer: PoseAt) -> Isometry3<f64> {
        match answer {
            PoseAt::Pose(p) => p,
            other => panic!("no pose: {other:?}"),
        }
    }

    #[test]
    fn a_pose_between_two_reports_is_interpolated_in_translation_and_rotation() {
        let r = ring(&[at_x(100 * MS, 0.0, 0.0), at_x(110 * MS, 0.010, 10.0)]);
        let p = pose(r.at(104 * MS, 200 * MS));
        assert!((p.translation.x - 0.004).abs() < 1e-12, "{p}");
        let yaw = p.rotation.euler_angles().2.to_degrees();
        assert!((yaw - 4.0).abs() < 1e-9, "{yaw}");
        // Exactly on a report: that report.
        assert_eq!(
            pose(r.at(110 * MS, 200 * MS)),
            at_x(110 * MS, 0.010, 10.0).robot_from_flange
        );
    }

    #[test]
    fn after_the_newest_report_it_waits_then_takes_the_nearest_within_the_bound() {
        let r = ring(&[at_x(100 * MS, 0.0, 0.0), at_x(110 * MS, 0.010, 0.0)]);
        // A newer report may still come: wait.
        assert_eq!(r.at(115 * MS, 120 * MS), PoseAt::NotYet);
        // None came within the bound: the newest, 5 ms old, is near enough.
        let p = pose(r.at(115 * MS, 136 * MS));
        assert!((p.translation.x - 0.010).abs() < 1e-12);
        // 25 ms after the newest report: too far, with the reason.
        match r.at(135 * MS, 200 * MS) {
            PoseAt::Unknown(PoseUnknown::TooFar { off_ms, bound_ms }) => {
                assert!((off_ms - 25.0).abs() < 1e-9 && (bound_ms - 20.0).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_gap_in_the_feedback_gives_the_nearer_report_or_none() {
        let r = ring(&[at_x(100 * MS, 0.0, 0.0), at_x(200 * MS, 0.1, 0.0)]);
        assert!((pose(r.at(110 * MS, 300 * MS)).translation.x).abs() < 1e-12);
        assert!((pose(r.at(185 * MS, 300 * MS)).translation.x - 0.1).abs() < 1e-12);
        assert!(matches!(
            r.at(150 * MS, 300 * MS),
            PoseAt::Unknown(PoseUnknown::TooFar { .. })
        ));
        // Before the oldest report kept.
        assert!(matches!(
            r.at(50 * MS, 300 * MS),
            PoseAt::Unknown(PoseUnknown::TooFar { .. })
        ));
        assert!((pose(r.at(90 * MS, 300 * MS)).translation.x).abs() < 1e-12);
    }

    #[test]
    fn without_any_report_the_pose_is_unknown_once_none_can_come() {
        let r = PoseRing::new(20 * MS);
        assert_eq!(r.at(100 * MS, 110 * MS), PoseAt::NotYet);
        assert_eq!(
            r.at(100 * MS, 121 * MS),
            PoseAt::Unknown(PoseUnknown::NoState)
        );
    }

    #[test]
    fn states_are_kept_once_per_report_and_garbage_is_refused() {
        let mut r = PoseRing::new(20 * MS);
        let mut s = ControllerState::default();
        assert!(!r.push_state(&s), "no feedback yet");
        s.arm_report_ns = 5 * MS;
        s.measured_tcp = to_shm_pose(&at_x(0, 0.3, 0.0).robot_from_flange);
        assert!(r.push_state(&s));
        assert!(!r.push_state(&s), "the same report twice");
        s.arm_report_ns = 6 * MS;
        s.measured_tcp.rotation_xyzw = [0.0, 0.0, 0.0, 3.0];
        assert!(!r.push_state(&s));
        s.measured_tcp.translation_m[0] = f64::NAN;
        s.measured_tcp.rotation_xyzw = [0.0, 0.0, 0.0, 1.0];
        assert!(!r.push_state(&s));
        assert_eq!((r.len(), r.invalid()), (1, 2));
    }

    #[test]
    fn the_ring_keeps_the_newest_reports() {
        let mut r = PoseRing::new(20 * MS);
        for i in 0..(RING_CAPACITY as u64 + 100) {
            r.push(at_x(i * MS, i as f64 * 1e-3, 0.0));
        }
        assert_eq!(r.len(), RING_CAPACITY);
        // The oldest kept is from 100 ms.
        assert!(matches!(r.at(5 * MS, u64::MAX), PoseAt::Unknown(_)));
        assert!(matches!(r.at(85 * MS, u64::MAX), PoseAt::Pose(_)));
        let newest = (RING_CAPACITY as u64 + 99) * MS;
        assert!(matches!(r.at(newest, newest), PoseAt::Pose(_)));
    }

    #[test]
    fn poses_from_mm_and_degrees_follow_the_cell_files_convention() {
        let p = pose_from_mm_deg([60.0, 0.0, -120.0], [0.0, 0.0, 90.0]).unwrap();
        assert!((p.translation.vector - Vector3::new(0.06, 0.0, -0.12)).norm() < 1e-12);
        // yaw 90: x goes to y.
        assert!((p.rotation * Vector3::x() - Vector3::y()).norm() < 1e-12);
        let rz_ry_rx = pose_from_mm_deg([0.0; 3], [10.0, 20.0, 30.0])
            .unwrap()
            .rotation;
        let by_hand = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians())
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 20f64.to_radians())
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 10f64.to_radians());
        assert!(rz_ry_rx.angle_to(&by_hand) < 1e-12);
        assert!(pose_from_mm_deg([f64::NAN, 0.0, 0.0], [0.0; 3]).is_err());
        assert!(pose_from_mm_deg([0.0; 3], [0.0, 400.0, 0.0]).is_err());
        assert_eq!(parse_triple(" 1, -2.5,3 ").unwrap(), [1.0, -2.5, 3.0]);
        assert!(parse_triple("1,2").unwrap_err().contains("three"));
        assert!(parse_triple("1,x,3").unwrap_err().contains("\"x\""));
    }
}
