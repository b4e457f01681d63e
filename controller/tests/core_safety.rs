//! The controller core's fail-safe behaviour, driven deterministically with mock time.

use controller::config::ControllerConfig;
use controller::core::{ControllerCore, Outbox};
use drivers::protocol::arm_can::{ArmReport, ArmState, ControlCommand, StopReason};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use shm_schema::{
    AbortCause, ControllerMode, ControllerState, MotionKind, MotionRequest, Pose, Stamp,
};

const MS: u64 = 1_000_000;

struct Rig {
    core: ControllerCore,
    now: u64,
    last: Outbox,
}

fn pose(x: f64, y: f64, z: f64) -> Pose {
    Pose {
        translation_m: [x, y, z],
        rotation_xyzw: [1.0, 0.0, 0.0, 0.0],
    }
}

fn request(id: u64, kind: MotionKind, target: Pose) -> MotionRequest {
    MotionRequest {
        stamp: Stamp::default(),
        request_id: id,
        kind: kind as u32,
        target,
        speed_m_s: 0.0,
        watched_sensors: 0,
        trip_distance_m: 0.0,
        jaw_opening_m: 0.0,
        grip_force_n: 0.0,
    }
}

fn approach(id: u64, target: Pose) -> MotionRequest {
    MotionRequest {
        speed_m_s: 0.01,
        watched_sensors: 0b11,
        trip_distance_m: 0.02,
        ..request(id, MotionKind::Approach, target)
    }
}

impl Rig {
    fn new() -> Self {
        let mut file = ControllerConfig::default();
        file.sensors.count = 2;
        let cfg = file.resolve().unwrap();
        let mut rig = Self {
            core: ControllerCore::new(cfg),
            now: 0,
            last: Outbox::default(),
        };
        // Comes up stopped: the first thing it asks of the arm is a halt.
        let first = rig.core.take_outbox();
        assert_eq!(first.control, Some(ControlCommand::Halt));
        rig.feed_world(0.5);
        rig
    }

    /// One millisecond of a healthy world: heartbeat, arm feedback, sensors far away.
    fn feed_world(&mut self, sensor_distance_m: f32) {
        self.core.on_heartbeat(self.now);
        self.core.on_arm_report(
            ArmReport::Status {
                state: ArmState::Streaming,
                error: 0,
                applied_seq: 0,
                quick_stops: 0,
            },
            self.now,
        );
        self.core.on_arm_report(
            ArmReport::Feedback {
                pose: pose(0.4, 0.0, 0.3),
            },
            self.now,
        );
        for sensor in 0..2 {
            self.sensor(sensor, sensor_distance_m, SensorStatus::Ok);
        }
    }

    fn sensor(&mut self, sensor: u8, distance_m: f32, status: SensorStatus) {
        self.core.on_sensor(
            ProximityReading {
                sensor,
                distance_m,
                status,
                seq: 0,
            },
            self.now,
        );
    }

    fn tick(&mut self) -> Outbox {
        self.now += MS;
        self.core.tick(self.now, 0.001);
        self.last = self.core.take_outbox();
        self.last
    }

    fn state(&self) -> ControllerState {
        let mut s = ControllerState::default();
        self.core.fill_state(&mut s);
        s
    }

    fn start_approach(&mut self) {
        self.core
            .on_request(&approach(7, pose(0.4, 0.0, 0.2)), self.now);
        assert_eq!(
            self.core.mode(),
            ControllerMode::Approaching,
            "{:?}",
            self.state().refusal
        );
        let out = self.tick();
        assert_eq!(out.control, Some(ControlCommand::EnableStreaming));
        assert!(out.setpoint.is_some());
    }
}

#[test]
fn a_proximity_trip_stops_the_arm_in_the_same_call() {
    let mut rig = Rig::new();
    rig.start_approach();
    for _ in 0..5 {
        rig.feed_world(0.5);
        assert!(rig.tick().quick_stop.is_none());
    }
    rig.sensor(1, 0.015, SensorStatus::Ok);
    // No tick in between: the reading itself produced the stop.
    let out = rig.core.take_outbox();
    assert_eq!(out.quick_stop, Some(StopReason::ProximityTrip));
    assert!(
        out.setpoint.is_none(),
        "no setpoint may follow a quick-stop"
    );
    let abort = out.abort.unwrap();
    assert_eq!(abort.cause, AbortCause::Proximity as u32);
    assert_eq!(abort.sensor, 1);
    assert_eq!(abort.request_id, 7);
    assert!((abort.distance_m - 0.015).abs() < 1e-6);
    assert_eq!(rig.core.mode(), ControllerMode::Aborted);
    // Aborted refuses motion until reset.
    rig.feed_world(0.5);
    rig.core.on_request(
        &request(8, MotionKind::MoveTo, pose(0.4, 0.1, 0.3)),
        rig.now,
    );
    assert_eq!(rig.state().refused_request_id, 8);
    rig.core
        .on_request(&request(9, MotionKind::Reset, Pose::IDENTITY), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
}

#[test]
fn unwatched_sensors_do_not_trip() {
    let mut rig = Rig::new();
    let mut req = approach(7, pose(0.4, 0.0, 0.2));
    req.watched_sensors = 0b01;
    rig.core.on_request(&req, rig.now);
    rig.tick();
    rig.sensor(1, 0.001, SensorStatus::Ok);
    assert!(rig.core.take_outbox().quick_stop.is_none());
    assert_eq!(rig.core.mode(), ControllerMode::Approaching);
}

#[test]
fn a_bad_sensor_status_trips() {
    let mut rig = Rig::new();
    rig.start_approach();
    rig.sensor(0, 0.5, SensorStatus::Contaminated);
    let out = rig.core.take_outbox();
    assert_eq!(out.quick_stop, Some(StopReason::SensorFault));
    assert_eq!(out.abort.unwrap().cause, AbortCause::SensorFault as u32);
}

#[test]
fn a_silent_sensor_trips_after_its_timeout() {
    let mut rig = Rig::new();
    rig.start_approach();
    // Sensor 0 keeps talking, sensor 1 falls silent (timeout 5 ms by default).
    let mut stopped_after = None;
    for i in 0..20 {
        rig.core.on_heartbeat(rig.now);
        rig.core.on_arm_report(
            ArmReport::Feedback {
                pose: pose(0.4, 0.0, 0.3),
            },
            rig.now,
        );
        rig.sensor(0, 0.5, SensorStatus::Ok);
        let out = rig.tick();
        if out.quick_stop.is_some() {
            let abort = out.abort.unwrap();
            assert_eq!(abort.cause, AbortCause::SensorSilent as u32);
            assert_eq!(abort.sensor, 1);
            stopped_after = Some(i);
            break;
        }
    }
    let i = stopped_after.expect("silent sensor never tripped");
    assert!((4..=6).contains(&i), "tripped after {i} ms");
}

#[test]
fn a_lost_heartbeat_stops_motion() {
    let mut rig = Rig::new();
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    assert_eq!(rig.core.mode(), ControllerMode::Moving);
    let mut stop_at = None;
    for i in 0..300 {
        // Everything but the heartbeat keeps arriving.
        rig.core.on_arm_report(
            ArmReport::Feedback {
                pose: pose(0.4, 0.0, 0.3),
            },
            rig.now,
        );
        if rig.tick().quick_stop == Some(StopReason::SupervisorLost) {
            stop_at = Some(i);
            break;
        }
    }
    let i = stop_at.expect("heartbeat loss never stopped the arm");
    assert!(
        (99..=101).contains(&i),
        "stopped after {i} ms, timeout is 100 ms"
    );
    assert_eq!(
        rig.last.abort.unwrap().cause,
        AbortCause::SupervisorLost as u32
    );
    assert_eq!(rig.core.mode(), ControllerMode::SupervisorLost);
    // Without a heartbeat nothing moves.
    rig.core.on_request(
        &request(4, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)),
        rig.now,
    );
    assert_eq!(rig.state().refused_request_id, 4);
    assert!(
        rig.state().refusal.as_str().contains("busy")
            || rig.state().refusal.as_str().contains("heartbeat")
    );
}

#[test]
fn missing_arm_feedback_during_motion_faults_and_stops() {
    let mut rig = Rig::new();
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    let mut stopped = false;
    for _ in 0..100 {
        rig.core.on_heartbeat(rig.now);
        if rig.tick().quick_stop.is_some() {
            stopped = true;
            break;
        }
    }
    assert!(stopped);
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    assert_eq!(rig.last.abort.unwrap().cause, AbortCause::ArmFault as u32);
}

#[test]
fn malformed_and_out_of_workspace_requests_are_refused_with_a_reason() {
    let cases: Vec<(MotionRequest, &str)> = vec![
        (request(0, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)), "id 0"),
        (
            MotionRequest {
                kind: 99,
                ..request(1, MotionKind::MoveTo, pose(0.4, 0.0, 0.3))
            },
            "unknown motion kind",
        ),
        (
            request(2, MotionKind::MoveTo, pose(5.0, 0.0, 0.3)),
            "outside the workspace",
        ),
        (
            request(
                3,
                MotionKind::MoveTo,
                Pose {
                    translation_m: [0.4, f64::NAN, 0.3],
                    rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
                },
            ),
            "not finite",
        ),
        (
            request(
                4,
                MotionKind::MoveTo,
                Pose {
                    translation_m: [0.4, 0.0, 0.3],
                    rotation_xyzw: [0.0, 0.0, 0.0, 3.0],
                },
            ),
            "unit quaternion",
        ),
        (
            MotionRequest {
                speed_m_s: 9.0,
                ..request(5, MotionKind::MoveTo, pose(0.4, 0.0, 0.3))
            },
            "exceeds the limit",
        ),
        (
            MotionRequest {
                watched_sensors: 0,
                ..approach(6, pose(0.4, 0.0, 0.2))
            },
            "at least one sensor",
        ),
        (
            MotionRequest {
                watched_sensors: 0b100,
                ..approach(7, pose(0.4, 0.0, 0.2))
            },
            "beyond",
        ),
        (
            MotionRequest {
                trip_distance_m: -1.0,
                ..approach(8, pose(0.4, 0.0, 0.2))
            },
            "trip distance",
        ),
    ];
    for (req, expected) in cases {
        let mut rig = Rig::new();
        rig.core.on_request(&req, rig.now);
        let state = rig.state();
        assert_eq!(state.refused_request_id, req.request_id);
        assert!(
            state.refusal.as_str().contains(expected),
            "request {}: refusal {:?} does not mention {expected:?}",
            req.request_id,
            state.refusal.as_str()
        );
        assert_eq!(rig.core.mode(), ControllerMode::Holding);
        let out = rig.tick();
        assert!(
            out.setpoint.is_none() && out.control.is_none(),
            "a refused request moved the arm"
        );
    }
}

#[test]
fn an_approach_is_refused_when_a_watched_sensor_is_already_close_or_silent() {
    let mut rig = Rig::new();
    rig.sensor(0, 0.01, SensorStatus::Ok);
    rig.core
        .on_request(&approach(5, pose(0.4, 0.0, 0.2)), rig.now);
    assert!(rig.state().refusal.as_str().contains("already reads"));
    let mut rig = Rig::new();
    rig.now += 10 * MS;
    rig.core.on_heartbeat(rig.now);
    rig.core.on_arm_report(
        ArmReport::Feedback {
            pose: pose(0.4, 0.0, 0.3),
        },
        rig.now,
    );
    rig.core
        .on_request(&approach(5, pose(0.4, 0.0, 0.2)), rig.now);
    assert!(rig.state().refusal.as_str().contains("silent"));
}

#[test]
fn a_move_reaches_its_target_and_then_streams_the_held_pose() {
    let mut rig = Rig::new();
    let target = pose(0.4, 0.05, 0.3);
    rig.core
        .on_request(&request(11, MotionKind::MoveTo, target), rig.now);
    let mut done = false;
    for _ in 0..2000 {
        rig.feed_world(0.5);
        let out = rig.tick();
        if out.request_done {
            done = true;
            break;
        }
    }
    assert!(done);
    let state = rig.state();
    assert_eq!(state.completed_request_id, 11);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    assert!((state.commanded_tcp.translation_m[1] - 0.05).abs() < 1e-9);
    // The arm keeps streaming: the held pose goes out every cycle, unchanged.
    for _ in 0..10 {
        rig.feed_world(0.5);
        let out = rig.tick();
        let held = out.setpoint.expect("a hold setpoint every cycle");
        assert!((held.translation_m[1] - 0.05).abs() < 1e-9);
        assert!(out.control.is_none());
    }
    // A second move starts at once from the held pose, without re-enabling streaming.
    rig.core.on_request(
        &request(12, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)),
        rig.now,
    );
    assert_eq!(rig.core.mode(), ControllerMode::Moving);
    assert!(rig.tick().control.is_none());
}

#[test]
fn a_stop_request_brakes_to_rest() {
    let mut rig = Rig::new();
    rig.core.on_request(
        &request(11, MotionKind::MoveTo, pose(0.4, 0.5, 0.3)),
        rig.now,
    );
    for _ in 0..100 {
        rig.feed_world(0.5);
        rig.tick();
    }
    rig.core
        .on_request(&request(12, MotionKind::Stop, Pose::IDENTITY), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Stopping);
    for _ in 0..200 {
        rig.feed_world(0.5);
        rig.tick();
    }
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    assert!(rig.state().commanded_tcp.translation_m[1] < 0.5);
}

#[test]
fn a_heartbeat_stamped_long_ago_does_not_count() {
    // A restarted controller reads the dead supervisor's last heartbeat from the service's
    // history: its stamp, not the time it was read, decides.
    let mut rig = Rig::new();
    rig.now = 1_000 * MS;
    let mut file = ControllerConfig::default();
    file.sensors.count = 2;
    rig.core = ControllerCore::new(file.resolve().unwrap());
    rig.core.on_heartbeat(rig.now - 300 * MS);
    rig.core.on_arm_report(
        ArmReport::Feedback {
            pose: pose(0.4, 0.0, 0.3),
        },
        rig.now,
    );
    rig.core.on_request(
        &request(5, MotionKind::MoveTo, pose(0.4, 0.1, 0.3)),
        rig.now,
    );
    assert_eq!(rig.state().refused_request_id, 5);
    assert!(rig.state().refusal.as_str().contains("heartbeat"));
}
