//! The motion generator: a straight Cartesian segment under speed and acceleration limits.
//!
//! The path from `start` to `goal` is parametrised by an arc length `s ∈ [0, L]`, where `L`
//! is the larger of the translation distance and the rotation angle scaled to an equivalent
//! length (`angle · v_max / ω_max`), so neither the TCP speed nor the angular speed exceeds
//! its limit. `s` follows an online trapezoidal profile: accelerate to the cruise speed,
//! brake so as to arrive at rest. The same generator brakes a motion to a stop on request.
//! No allocation; one `step` per loop iteration with the period passed in.

use crate::geometry::interpolate;
use nalgebra::Isometry3;

/// Limits of one segment (SI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentLimits {
    pub cruise_speed_m_s: f64,
    pub accel_m_s2: f64,
    pub max_angular_speed_rad_s: f64,
}

/// One segment in progress.
#[derive(Debug, Clone, Copy)]
pub struct Segment {
    start: Isometry3<f64>,
    goal: Isometry3<f64>,
    length_m: f64,
    limits: SegmentLimits,
    s_m: f64,
    v_m_s: f64,
    braking: bool,
    brake_decel_m_s2: f64,
    elapsed_s: f64,
}

/// What a step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SegmentStatus {
    /// Still moving.
    Moving,
    /// Reached the goal (or came to rest after braking).
    Done,
}

impl Segment {
    /// A segment from rest at `start` to rest at `goal`.
    pub fn new(start: Isometry3<f64>, goal: Isometry3<f64>, limits: SegmentLimits) -> Self {
        let distance = (goal.translation.vector - start.translation.vector).norm();
        let angle = start.rotation.angle_to(&goal.rotation);
        let angular_as_length = if limits.max_angular_speed_rad_s > 0.0 {
            angle * limits.cruise_speed_m_s / limits.max_angular_speed_rad_s
        } else {
            0.0
        };
        Self {
            start,
            goal,
            length_m: distance.max(angular_as_length),
            limits,
            s_m: 0.0,
            v_m_s: 0.0,
            braking: false,
            brake_decel_m_s2: limits.accel_m_s2,
            elapsed_s: 0.0,
        }
    }

    /// Path length (m or equivalent metres).
    pub fn length_m(&self) -> f64 {
        self.length_m
    }

    /// Time the segment has been stepped for while it moved (the step that arrives counts
    /// whole): the duration of the motion, once done.
    pub fn elapsed_s(&self) -> f64 {
        self.elapsed_s
    }

    pub fn speed_m_s(&self) -> f64 {
        self.v_m_s
    }

    pub fn goal(&self) -> &Isometry3<f64> {
        &self.goal
    }

    /// Current setpoint on the path.
    pub fn pose(&self) -> Isometry3<f64> {
        if self.length_m <= 0.0 {
            return self.goal;
        }
        interpolate(&self.start, &self.goal, self.s_m / self.length_m)
    }

    /// Brake to rest along the path at `decel` (never past the goal).
    pub fn brake(&mut self, decel_m_s2: f64) {
        self.braking = true;
        self.brake_decel_m_s2 = decel_m_s2.max(self.limits.accel_m_s2);
    }

    /// Advances by `dt_s`.
    pub fn step(&mut self, dt_s: f64) -> SegmentStatus {
        let remaining = self.length_m - self.s_m;
        if remaining <= 0.0 {
            self.v_m_s = 0.0;
            self.s_m = self.length_m;
            return SegmentStatus::Done;
        }
        self.elapsed_s += dt_s;
        let a = self.limits.accel_m_s2;
        let v = if self.braking {
            (self.v_m_s - self.brake_decel_m_s2 * dt_s).max(0.0)
        } else {
            // The fastest speed from which braking at `a`, one step of `dt` at a time
            // (position advanced with the new speed), still stops within `remaining`:
            // v²/2a + v·dt/2 = remaining.
            let v_brake = a * (-dt_s / 2.0 + (dt_s * dt_s / 4.0 + 2.0 * remaining / a).sqrt());
            (self.v_m_s + a * dt_s)
                .min(self.limits.cruise_speed_m_s)
                .min(v_brake)
                .max((self.v_m_s - a * dt_s).max(0.0))
        };
        let ds = v * dt_s;
        self.v_m_s = v;
        if ds >= remaining - 1e-12 {
            // Arrives this step, at a speed of at most one step's acceleration.
            self.s_m = self.length_m;
            self.v_m_s = 0.0;
            return SegmentStatus::Done;
        }
        self.s_m += ds;
        if self.braking && self.v_m_s == 0.0 {
            return SegmentStatus::Done;
        }
        SegmentStatus::Moving
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn limits(v: f64, a: f64) -> SegmentLimits {
        SegmentLimits {
            cruise_speed_m_s: v,
            accel_m_s2: a,
            max_angular_speed_rad_s: 1.0,
        }
    }

    /// Runs to the end; returns (steps, max speed, max acceleration before the final step).
    /// The final step comes to rest from at most two steps' worth of acceleration (the path
    /// length is rarely a whole number of braking steps); that is asserted separately.
    fn run(seg: &mut Segment, dt: f64, max_steps: usize) -> (usize, f64, f64) {
        let mut max_v = 0.0f64;
        let mut max_a = 0.0f64;
        let mut last_v = 0.0;
        for i in 0..max_steps {
            let status = seg.step(dt);
            max_v = max_v.max(seg.speed_m_s());
            if status == SegmentStatus::Done {
                assert!(
                    last_v <= 2.0 * seg.limits.accel_m_s2.max(seg.brake_decel_m_s2) * dt + 1e-12,
                    "came to rest from {last_v} m/s in one step"
                );
                return (i + 1, max_v, max_a);
            }
            max_a = max_a.max((seg.speed_m_s() - last_v).abs() / dt);
            last_v = seg.speed_m_s();
        }
        (max_steps, max_v, max_a)
    }

    #[test]
    fn reaches_the_goal_within_limits() {
        let goal = Isometry3::translation(0.3, 0.0, 0.0);
        let mut seg = Segment::new(Isometry3::identity(), goal, limits(0.5, 2.0));
        let (steps, max_v, max_a) = run(&mut seg, 0.001, 10_000);
        assert!(steps < 10_000, "did not arrive");
        assert!((seg.pose().translation.vector - goal.translation.vector).norm() < 1e-9);
        assert!(max_v <= 0.5 + 1e-9);
        assert!(max_a <= 2.0 + 1e-6, "accel {max_a}");
        // Trapezoid time: 0.25 s up, 0.25 s down, 0.35 s cruise = 0.85 s.
        assert!((steps as f64 * 0.001 - 0.85).abs() < 0.01, "{steps}");
    }

    #[test]
    fn elapsed_time_is_the_motions_duration_and_stops_at_the_goal() {
        let goal = Isometry3::translation(0.3, 0.0, 0.0);
        let mut seg = Segment::new(Isometry3::identity(), goal, limits(0.5, 2.0));
        let (steps, _, _) = run(&mut seg, 0.001, 10_000);
        assert!((seg.elapsed_s() - steps as f64 * 0.001).abs() < 1e-9);
        // Stepping a finished segment adds nothing.
        seg.step(0.1);
        assert!((seg.elapsed_s() - steps as f64 * 0.001).abs() < 1e-9);
    }

    #[test]
    fn rotation_only_motion_respects_the_angular_limit() {
        let goal = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5),
        );
        let mut seg = Segment::new(Isometry3::identity(), goal, limits(0.1, 1.0));
        assert!((seg.length_m() - 0.05).abs() < 1e-12);
        run(&mut seg, 0.001, 100_000);
        assert!(seg.pose().rotation.angle_to(&goal.rotation) < 1e-9);
    }

    #[test]
    fn braking_stops_before_the_goal() {
        let goal = Isometry3::translation(1.0, 0.0, 0.0);
        let mut seg = Segment::new(Isometry3::identity(), goal, limits(0.5, 2.0));
        for _ in 0..300 {
            seg.step(0.001);
        }
        let v = seg.speed_m_s();
        let x0 = seg.pose().translation.x;
        seg.brake(5.0);
        let (_, _, _) = run(&mut seg, 0.001, 10_000);
        assert_eq!(seg.speed_m_s(), 0.0);
        let travelled = seg.pose().translation.x - x0;
        // v²/2a plus one step of slack.
        assert!(travelled <= v * v / 10.0 + v * 0.001 + 1e-9, "{travelled}");
        assert!(seg.pose().translation.x < 1.0);
    }

    #[test]
    fn zero_length_segment_is_done_at_once() {
        let mut seg = Segment::new(
            Isometry3::identity(),
            Isometry3::identity(),
            limits(0.5, 2.0),
        );
        assert_eq!(seg.step(0.001), SegmentStatus::Done);
    }
}
