//! A rate- and acceleration-limited Cartesian TCP, for the arm emulator.
//!
//! Translation and rotation are each tracked as a vector (position error in metres, rotation
//! error as a rotation vector in radians) with a velocity vector limited in magnitude and
//! rate of change, and a braking profile (`v ≈ sqrt(2·a·distance)`, exact for the step
//! size) so the TCP arrives at a still target without overshoot or an acceleration jump. All in the robot frame, SI units.

use shm_schema::Pose;

pub(crate) type Vec3 = [f64; 3];

fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// Quaternion product `a * b`, `[x, y, z, w]`.
fn qmul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

fn qconj(q: [f64; 4]) -> [f64; 4] {
    [-q[0], -q[1], -q[2], q[3]]
}

fn qnormalize(q: [f64; 4]) -> [f64; 4] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 0.0 && n.is_finite() {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        [0.0, 0.0, 0.0, 1.0]
    }
}

/// The quaternion of rotation vector `r` (axis · angle).
fn quat_from_rotvec(r: Vec3) -> [f64; 4] {
    let angle = norm(r);
    if angle < 1e-15 {
        return [0.0, 0.0, 0.0, 1.0];
    }
    let s = (angle / 2.0).sin() / angle;
    [r[0] * s, r[1] * s, r[2] * s, (angle / 2.0).cos()]
}

/// The rotation vector taking `from` to `to` (world frame: `to = q(r) * from`), shortest way.
pub(crate) fn rotvec_between(from: [f64; 4], to: [f64; 4]) -> Vec3 {
    let mut e = qmul(to, qconj(from));
    if e[3] < 0.0 {
        e = [-e[0], -e[1], -e[2], -e[3]];
    }
    let s = norm([e[0], e[1], e[2]]);
    if s < 1e-15 {
        return [0.0; 3];
    }
    let angle = 2.0 * s.atan2(e[3]);
    scale([e[0], e[1], e[2]], angle / s)
}

/// The highest speed from which braking at `a` in steps of `dt` (speed first reduced by
/// `a·dt`, then moved for `dt`) stops within `d`: `v = a·dt·n` with `a·dt²·n(n+1)/2 = d`.
/// Tends to `sqrt(2·a·d)` as `dt` → 0.
fn braking_speed(d: f64, a: f64, dt: f64) -> f64 {
    if dt <= 0.0 {
        return (2.0 * a * d).sqrt();
    }
    let step = a * dt * dt;
    a * dt * ((0.25 + 2.0 * d / step).sqrt() - 0.5)
}

/// One tracking step of a vector quantity: updates `v` toward the braking-limited velocity
/// that closes `error`, and returns the displacement to apply (exactly `error` when the
/// target is reached within this step).
fn track(error: Vec3, v: &mut Vec3, v_max: f64, a_max: f64, dt: f64) -> Vec3 {
    let d = norm(error);
    let desired = if d > 1e-12 {
        scale(error, v_max.min(braking_speed(d, a_max, dt)) / d)
    } else {
        [0.0; 3]
    };
    let dv = sub(desired, *v);
    let dv_n = norm(dv);
    let dv_max = a_max * dt;
    *v = add(
        *v,
        if dv_n > dv_max {
            scale(dv, dv_max / dv_n)
        } else {
            dv
        },
    );
    let speed = norm(*v);
    if speed > v_max {
        *v = scale(*v, v_max / speed);
    }
    let step = scale(*v, dt);
    if d > 0.0 && norm(step) >= d && dot(*v, error) > 0.0 {
        // Arrives within this step: stop exactly on the target, at the speed it took.
        *v = if dt > 0.0 {
            scale(error, 1.0 / dt)
        } else {
            [0.0; 3]
        };
        return error;
    }
    step
}

/// One braking step: reduces the speed of `v` by `decel·dt` (not below zero) and returns the
/// displacement. A step longer than the time to stop moves only the braking distance
/// `speed²/(2·decel)` (a starved process's long step must not carry the TCP on).
fn brake(v: &mut Vec3, decel: f64, dt: f64) -> Vec3 {
    let speed = norm(*v);
    if speed <= decel * dt || speed < 1e-12 {
        let to_stop = if decel > 0.0 { speed / decel } else { dt };
        let step = scale(*v, dt.min(to_stop) / 2.0);
        *v = [0.0; 3];
        return step;
    }
    let new_speed = speed - decel * dt;
    let step = scale(*v, dt * (speed + new_speed) / (2.0 * speed));
    *v = scale(*v, new_speed / speed);
    step
}

/// Motion limits of the TCP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Limits {
    pub speed: f64,
    pub accel: f64,
    pub angular_speed: f64,
    pub angular_accel: f64,
}

/// The TCP: pose and velocities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Tcp {
    pub pose: Pose,
    /// Linear velocity, m/s, robot frame.
    pub velocity: Vec3,
    /// Angular velocity, rad/s, robot frame.
    pub angular_velocity: Vec3,
}

impl Tcp {
    pub(crate) fn at_rest(pose: Pose) -> Self {
        Self {
            pose,
            velocity: [0.0; 3],
            angular_velocity: [0.0; 3],
        }
    }

    pub(crate) fn is_at_standstill(&self) -> bool {
        norm(self.velocity) < 1e-9 && norm(self.angular_velocity) < 1e-9
    }

    /// Moves toward `target` for `dt` seconds within `limits`.
    pub(crate) fn follow(&mut self, target: &Pose, limits: &Limits, dt: f64) {
        let error = sub(target.translation_m, self.pose.translation_m);
        let step = track(error, &mut self.velocity, limits.speed, limits.accel, dt);
        self.pose.translation_m = add(self.pose.translation_m, step);
        let rot_error = rotvec_between(self.pose.rotation_xyzw, target.rotation_xyzw);
        let rot_step = track(
            rot_error,
            &mut self.angular_velocity,
            limits.angular_speed,
            limits.angular_accel,
            dt,
        );
        self.rotate(rot_step);
    }

    /// Brakes along the current direction of motion for `dt` seconds.
    pub(crate) fn brake(&mut self, decel: f64, angular_decel: f64, dt: f64) {
        let step = brake(&mut self.velocity, decel, dt);
        self.pose.translation_m = add(self.pose.translation_m, step);
        let rot_step = brake(&mut self.angular_velocity, angular_decel, dt);
        self.rotate(rot_step);
    }

    fn rotate(&mut self, rotvec: Vec3) {
        if norm(rotvec) > 0.0 {
            self.pose.rotation_xyzw =
                qnormalize(qmul(quat_from_rotvec(rotvec), self.pose.rotation_xyzw));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: Limits = Limits {
        speed: 1.0,
        accel: 4.0,
        angular_speed: 2.0,
        angular_accel: 10.0,
    };

    fn pose(x: f64, q: [f64; 4]) -> Pose {
        Pose {
            translation_m: [x, 0.2, 0.3],
            rotation_xyzw: q,
        }
    }

    #[test]
    fn reaches_a_still_target_within_limits_and_without_overshoot() {
        let half = core::f64::consts::FRAC_1_SQRT_2;
        let target = pose(0.5, [0.0, 0.0, half, half]);
        let mut tcp = Tcp::at_rest(pose(0.0, [0.0, 0.0, 0.0, 1.0]));
        let dt = 1e-3;
        let mut last_speed = 0.0;
        for _ in 0..3000 {
            let before = tcp.pose.translation_m[0];
            tcp.follow(&target, &LIMITS, dt);
            let speed = norm(tcp.velocity);
            assert!(speed <= LIMITS.speed + 1e-9);
            assert!((speed - last_speed).abs() <= LIMITS.accel * dt + 1e-9);
            assert!(tcp.pose.translation_m[0] <= 0.5 + 1e-12);
            assert!(tcp.pose.translation_m[0] >= before - 1e-12);
            last_speed = speed;
        }
        assert!((tcp.pose.translation_m[0] - 0.5).abs() < 1e-9);
        assert!(norm(rotvec_between(tcp.pose.rotation_xyzw, target.rotation_xyzw)) < 1e-9);
        assert!(tcp.is_at_standstill());
        assert!(tcp.pose.is_valid());
    }

    #[test]
    fn braking_from_speed_takes_v_squared_over_two_a() {
        let mut tcp = Tcp::at_rest(pose(0.0, [0.0, 0.0, 0.0, 1.0]));
        tcp.velocity = [1.0, 0.0, 0.0];
        let dt = 1e-4;
        let mut steps = 0;
        while !tcp.is_at_standstill() && steps < 1_000_000 {
            tcp.brake(10.0, 10.0, dt);
            steps += 1;
        }
        assert!((tcp.pose.translation_m[0] - 0.05).abs() < 1e-3);
        assert!((steps as f64 * dt - 0.1).abs() < 2e-3);
    }

    #[test]
    fn a_step_longer_than_the_stop_moves_only_the_braking_distance() {
        // A starved emulator steps a long time at once: at time scale 200, a 0.5 s stall
        // is 100 s of cell time. The TCP stops where braking stops it, not 50 m on.
        for dt in [0.25, 1.0, 100.0] {
            let mut tcp = Tcp::at_rest(pose(0.0, [0.0, 0.0, 0.0, 1.0]));
            tcp.velocity = [1.0, 0.0, 0.0];
            tcp.angular_velocity = [0.0, 0.0, 2.0];
            tcp.brake(10.0, 10.0, dt);
            assert!(tcp.is_at_standstill());
            assert!((tcp.pose.translation_m[0] - 0.05).abs() < 1e-12, "{dt}");
            // 2 rad/s braked at 10 rad/s²: 0.2 rad.
            let turned = rotvec_between([0.0, 0.0, 0.0, 1.0], tcp.pose.rotation_xyzw);
            assert!((turned[2] - 0.2).abs() < 1e-12, "{dt}: {turned:?}");
        }
    }

    #[test]
    fn rotation_vectors_take_the_short_way() {
        let q = [0.0, 0.0, 0.0, 1.0];
        let minus_identity = [0.0, 0.0, 0.0, -1.0];
        assert!(norm(rotvec_between(q, minus_identity)) < 1e-12);
        let half = core::f64::consts::FRAC_1_SQRT_2;
        let r = rotvec_between(q, [half, 0.0, 0.0, half]);
        assert!((r[0] - core::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }
}
