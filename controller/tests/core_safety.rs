//! The controller core's fail-safe behaviour, driven deterministically with mock time.

use controller::config::ControllerConfig;
use controller::core::GripperCommand;
use controller::core::{ControllerCore, Outbox};
use drivers::protocol::arm_can::{ArmReport, ArmState, ControlCommand, StopReason, error_code};
use drivers::protocol::gripper::{
    Activation, GripperError, GripperFault, GripperStatus, ObjectStatus, Operation,
};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use shm_schema::{
    AbortCause, ArmFaultCause, ControllerMode, ControllerState, GripperFaultCause,
    GripperObjectStatus, GripperRequestState, MotionKind, MotionRequest, Pose, Stamp,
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
        Self::with(|_| {})
    }

    /// A rig whose configuration (2 sensors) is edited by `edit` first.
    fn with(edit: impl FnOnce(&mut ControllerConfig)) -> Self {
        let mut file = ControllerConfig::default();
        file.sensors.count = 2;
        edit(&mut file);
        let cfg = file.resolve().unwrap();
        let gripper = cfg.gripper.is_some();
        let mut rig = Self {
            core: ControllerCore::new(cfg),
            now: 0,
            last: Outbox::default(),
        };
        // Comes up stopped: the first thing it asks of the arm is a halt, and of a gripper
        // an activation.
        let first = rig.core.take_outbox();
        assert_eq!(first.control, Some(ControlCommand::Halt));
        assert_eq!(
            first.gripper,
            gripper.then_some(GripperCommand::Activate),
            "activation at start"
        );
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
    assert_eq!(
        rig.state().arm_fault_cause,
        ArmFaultCause::FeedbackLost as u32
    );
}

#[test]
fn an_arm_fault_during_motion_stops_and_says_the_arms_error_until_a_reset() {
    let mut rig = Rig::new();
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    rig.tick();
    assert_eq!(rig.state().arm_fault_cause, ArmFaultCause::None as u32);
    rig.core.on_arm_report(
        ArmReport::Status {
            state: ArmState::Fault,
            error: error_code::SETPOINT_JUMP,
            applied_seq: 0,
            quick_stops: 0,
        },
        rig.now,
    );
    let out = rig.core.take_outbox();
    assert_eq!(
        out.abort.expect("an abort").cause,
        AbortCause::ArmFault as u32
    );
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    let s = rig.state();
    assert_eq!(s.arm_fault_cause, ArmFaultCause::Device as u32);
    assert_eq!(s.arm_error_code, u32::from(error_code::SETPOINT_JUMP));
    // Nothing moves until a Reset, which clears the cause (the arm's code is what it
    // reports next).
    let reason = rig.refusal_of(request(4, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)));
    assert!(reason.contains("Fault"), "{reason}");
    rig.core
        .on_request(&request(5, MotionKind::Reset, Pose::IDENTITY), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    assert_eq!(rig.state().arm_fault_cause, ArmFaultCause::None as u32);
    assert_eq!(
        rig.core.take_outbox().control,
        Some(ControlCommand::ResetFault)
    );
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

// ---- the gripper ---------------------------------------------------------------------------

const STROKE_M: f32 = 0.085;

/// A rig with a (2F-85) gripper configured; the core has not heard from it yet.
fn gripper_rig() -> Rig {
    Rig::with(|f| {
        f.gripper.serial_port = "/dev/ttyGRIPPER".into();
        f.gripper.move_timeout_ms = 3000.0;
        f.gripper.activation_timeout_ms = 2000.0;
    })
}

fn gripper_status(
    activation: Activation,
    object: ObjectStatus,
    opening_m: f32,
    requested_m: f32,
) -> GripperStatus {
    GripperStatus {
        activation,
        go_to: true,
        object,
        fault: GripperFault::None,
        requested_opening_m: requested_m,
        opening_m,
        current_a: 0.0,
        received_ns: 0,
    }
}

fn grip(id: u64, opening_m: f64) -> MotionRequest {
    MotionRequest {
        jaw_opening_m: opening_m,
        grip_force_n: 40.0,
        ..request(id, MotionKind::Gripper, Pose::IDENTITY)
    }
}

/// The opening the wire carries for `opening_m` (a count is 85/255 mm).
fn on_wire(opening_m: f32) -> f32 {
    let raw = 255 - ((opening_m / STROKE_M) * 255.0).round() as u8;
    STROKE_M * f32::from(255 - raw) / 255.0
}

impl Rig {
    /// The gripper reports activation complete (the driver says ready).
    fn activate_gripper(&mut self) {
        let s = gripper_status(
            Activation::Complete,
            ObjectStatus::AtPosition,
            STROKE_M,
            STROKE_M,
        );
        self.core.on_gripper_status(&s, true, true, self.now);
        assert_eq!(self.state().gripper.ready, 1, "{:?}", self.state().gripper);
    }

    fn gripper_says(
        &mut self,
        object: ObjectStatus,
        opening_m: f32,
        requested_m: f32,
        settled: bool,
    ) {
        let s = gripper_status(Activation::Complete, object, opening_m, requested_m);
        self.core.on_gripper_status(&s, true, settled, self.now);
    }

    fn refusal_of(&mut self, req: MotionRequest) -> String {
        self.core.on_request(&req, self.now);
        let s = self.state();
        assert_eq!(
            s.refused_request_id, req.request_id,
            "not refused: {:?}",
            s.gripper
        );
        s.refusal.as_str().to_owned()
    }
}

#[test]
fn a_gripper_request_without_a_gripper_is_refused() {
    let mut rig = Rig::new();
    let reason = rig.refusal_of(grip(3, 0.04));
    assert!(reason.contains("no gripper"), "{reason}");
    assert_eq!(rig.state().gripper.present, 0);
    assert!(rig.tick().gripper.is_none());
}

#[test]
fn a_gripper_request_closes_the_jaws_and_completes_when_they_stop_on_an_object() {
    let mut rig = gripper_rig();
    let s = rig.state();
    assert_eq!(s.gripper.present, 1);
    assert_eq!(s.gripper.ready, 0);
    // Not activated yet: refused.
    let reason = rig.refusal_of(grip(1, 0.0));
    assert!(reason.contains("activation"), "{reason}");
    rig.activate_gripper();

    // Close fully at the default speed, 40 N.
    rig.core.on_request(&grip(2, 0.0), rig.now);
    let s = rig.state();
    assert_ne!(s.refused_request_id, 2, "{:?}", s.refusal);
    assert_eq!(s.active_request_id, 2);
    assert_eq!(s.gripper.request_id, 2);
    assert_eq!(
        s.gripper.request_state,
        GripperRequestState::Executing as u32
    );
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    let out = rig.tick();
    match out.gripper {
        Some(GripperCommand::MoveTo {
            opening_m,
            speed_m_s,
            force_n,
        }) => {
            assert_eq!(opening_m, 0.0);
            assert!(
                (speed_m_s - 0.05).abs() < 1e-6,
                "default 50 mm/s: {speed_m_s}"
            );
            assert_eq!(force_n, 40.0);
        }
        other => panic!("expected a move command, got {other:?}"),
    }
    assert!(
        out.setpoint.is_none() && out.control.is_none(),
        "the arm stays put"
    );

    // A status read before the command took effect, and one while moving: not done.
    rig.gripper_says(ObjectStatus::AtPosition, STROKE_M, STROKE_M, false);
    rig.gripper_says(ObjectStatus::Moving, 0.06, 0.0, true);
    assert!(!rig.tick().request_done);
    // While the jaws move the arm may not.
    let reason = rig.refusal_of(request(3, MotionKind::MoveTo, pose(0.4, 0.1, 0.3)));
    assert!(reason.contains("gripper request 2"), "{reason}");
    let reason = rig.refusal_of(grip(4, 0.05));
    assert!(reason.contains("still executing"), "{reason}");

    // Stopped on a 40 mm object.
    rig.gripper_says(ObjectStatus::ContactClosing, 0.04, 0.0, true);
    let out = rig.core.take_outbox();
    assert!(out.request_done, "REQUEST_DONE wake");
    let s = rig.state();
    assert_eq!(s.completed_request_id, 2);
    assert_eq!(
        s.gripper.request_state,
        GripperRequestState::Completed as u32
    );
    assert_eq!(
        s.gripper.object_status,
        GripperObjectStatus::ContactClosing as u32
    );
    assert!((s.gripper.opening_m - 0.04).abs() < 1e-6);

    // Open again to 60 mm: completes at the position.
    rig.core.on_request(&grip(5, 0.06), rig.now);
    assert_eq!(
        rig.state().gripper.request_state,
        GripperRequestState::Executing as u32
    );
    rig.tick();
    // The echo of another request does not complete it.
    rig.gripper_says(ObjectStatus::AtPosition, 0.0, 0.0, true);
    assert_ne!(rig.state().completed_request_id, 5);
    rig.gripper_says(ObjectStatus::AtPosition, on_wire(0.06), on_wire(0.06), true);
    assert_eq!(rig.state().completed_request_id, 5);
    // Now the arm may move again.
    rig.core.on_request(
        &request(6, MotionKind::MoveTo, pose(0.4, 0.1, 0.3)),
        rig.now,
    );
    assert_eq!(rig.core.mode(), ControllerMode::Moving);
}

#[test]
fn gripper_requests_are_refused_while_the_arm_moves_and_out_of_range_values_are_refused() {
    let mut rig = gripper_rig();
    rig.activate_gripper();
    for (req, expected) in [
        (grip(10, 0.09), "opening"),
        (grip(11, -0.001), "opening"),
        (grip(12, f64::NAN), "opening"),
        (
            MotionRequest {
                grip_force_n: 300.0,
                ..grip(13, 0.02)
            },
            "force",
        ),
        (
            MotionRequest {
                speed_m_s: 0.01,
                ..grip(14, 0.02)
            },
            "speed",
        ),
        (
            MotionRequest {
                speed_m_s: f64::INFINITY,
                ..grip(15, 0.02)
            },
            "speed",
        ),
    ] {
        let reason = rig.refusal_of(req);
        assert!(reason.contains(expected), "{}: {reason}", req.request_id);
        assert!(
            rig.tick().gripper.is_none(),
            "a refused request moved the jaws"
        );
    }
    // While moving or approaching: refused, and the motion goes on.
    rig.core.on_request(
        &request(20, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    rig.feed_world(0.5);
    rig.tick();
    let reason = rig.refusal_of(grip(21, 0.02));
    assert!(reason.contains("hold still"), "{reason}");
    assert_eq!(rig.core.mode(), ControllerMode::Moving);
    rig.core
        .on_request(&request(22, MotionKind::Stop, Pose::IDENTITY), rig.now);
    for _ in 0..300 {
        rig.feed_world(0.5);
        rig.tick();
    }
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    rig.core
        .on_request(&approach(7, pose(0.4, 0.0, 0.2)), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Approaching);
    rig.tick();
    let reason = rig.refusal_of(grip(23, 0.02));
    assert!(reason.contains("hold still"), "{reason}");
    assert_eq!(rig.core.mode(), ControllerMode::Approaching);
}

#[test]
fn a_gripper_that_stops_answering_latches_fault_and_stops_the_arm() {
    // Mid-motion: the arm is quick-stopped, the abort says why.
    let mut rig = gripper_rig();
    rig.activate_gripper();
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    rig.feed_world(0.5);
    rig.tick();
    let timeout = GripperError::Timeout {
        unit: 9,
        operation: Operation::ReadStatus,
        timeout_ms: 50,
        attempts: 3,
    };
    rig.core.on_gripper_error(&timeout, rig.now);
    let out = rig.core.take_outbox();
    assert_eq!(out.quick_stop, Some(StopReason::Requested));
    assert!(out.setpoint.is_none());
    let abort = out.abort.expect("an abort event");
    assert_eq!(abort.cause, AbortCause::GripperFault as u32);
    assert_eq!(abort.request_id, 3);
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    let s = rig.state();
    assert_eq!(s.gripper.fault_cause, GripperFaultCause::NoResponse as u32);
    assert_eq!(s.gripper.ready, 0);
    // Nothing moves until a Reset.
    rig.feed_world(0.5);
    assert!(rig.tick().setpoint.is_none());
    let reason = rig.refusal_of(request(4, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)));
    assert!(reason.contains("Fault"), "{reason}");
    let reason = rig.refusal_of(grip(5, 0.0));
    assert!(reason.contains("hold still"), "{reason}");
    // Reset re-activates the gripper; it is not ready until activation completes.
    rig.core
        .on_request(&request(6, MotionKind::Reset, Pose::IDENTITY), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    assert_eq!(
        rig.core.take_outbox().gripper,
        Some(GripperCommand::Activate)
    );
    let s = rig.state();
    assert_eq!(s.gripper.fault_cause, GripperFaultCause::None as u32);
    assert_eq!(s.gripper.ready, 0);
    // A status read before the activation (still showing a major fault) does not re-latch.
    let mut old = gripper_status(
        Activation::Complete,
        ObjectStatus::AtPosition,
        STROKE_M,
        STROKE_M,
    );
    old.fault = GripperFault::Overcurrent;
    rig.core.on_gripper_status(&old, false, true, rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    rig.activate_gripper();
    // A major fault reported later does latch, and fails the request that runs.
    rig.core.on_request(&grip(7, 0.0), rig.now);
    rig.tick();
    let mut faulted = gripper_status(Activation::Complete, ObjectStatus::AtPosition, 0.05, 0.0);
    faulted.fault = GripperFault::Overcurrent;
    rig.core.on_gripper_status(&faulted, false, true, rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    let s = rig.state();
    assert_eq!(s.gripper.fault_cause, GripperFaultCause::Device as u32);
    assert_eq!(s.gripper.fault_code, 0x0E);
    assert_eq!(s.gripper.request_state, GripperRequestState::Failed as u32);
    assert_eq!(s.refused_request_id, 7);
    assert!(
        s.refusal.as_str().contains("overcurrent"),
        "{:?}",
        s.refusal
    );
    assert!(rig.core.take_outbox().request_done);
}

#[test]
fn a_holding_arm_leaves_streaming_on_a_gripper_fault() {
    let mut rig = gripper_rig();
    rig.activate_gripper();
    // A move that finishes leaves the arm streaming the held pose.
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.01, 0.3)),
        rig.now,
    );
    for _ in 0..1000 {
        rig.feed_world(0.5);
        if rig.tick().request_done {
            break;
        }
    }
    assert_eq!(rig.state().completed_request_id, 3);
    let exception = GripperError::Exception {
        unit: 9,
        operation: Operation::ReadStatus,
        code: drivers::protocol::modbus_rtu::ExceptionCode::ServerDeviceFailure,
    };
    rig.core.on_gripper_error(&exception, rig.now);
    let out = rig.core.take_outbox();
    assert_eq!(out.control, Some(ControlCommand::Halt));
    assert!(out.abort.is_none() && out.quick_stop.is_none());
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    assert_eq!(
        rig.state().gripper.fault_cause,
        GripperFaultCause::Exception as u32
    );
    rig.feed_world(0.5);
    assert!(rig.tick().setpoint.is_none(), "no hold setpoints in Fault");
}

#[test]
fn jaws_that_do_not_stop_in_time_or_a_gripper_that_never_activates_fault() {
    let mut rig = gripper_rig();
    // Activation timeout 2 s.
    for _ in 0..1990 {
        rig.feed_world(0.5);
        rig.tick();
    }
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    for _ in 0..20 {
        rig.feed_world(0.5);
        rig.tick();
    }
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    assert_eq!(
        rig.state().gripper.fault_cause,
        GripperFaultCause::ActivationTimeout as u32
    );

    let mut rig = gripper_rig();
    rig.activate_gripper();
    rig.core.on_request(&grip(4, 0.0), rig.now);
    let mut out = Outbox::default();
    for _ in 0..3100 {
        rig.feed_world(0.5);
        rig.gripper_says(ObjectStatus::Moving, 0.05, 0.0, true);
        out = rig.tick();
        if rig.core.mode() == ControllerMode::Fault {
            break;
        }
    }
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    assert_eq!(
        out.gripper,
        Some(GripperCommand::Stop),
        "the jaws told to stop"
    );
    let s = rig.state();
    assert_eq!(s.gripper.fault_cause, GripperFaultCause::MoveTimeout as u32);
    assert_eq!(s.refused_request_id, 4);
    assert!(
        s.refusal.as_str().contains("did not stop"),
        "{:?}",
        s.refusal
    );
}

#[test]
fn a_stop_request_cancels_a_gripper_request() {
    let mut rig = gripper_rig();
    rig.activate_gripper();
    rig.core.on_request(&grip(4, 0.0), rig.now);
    rig.tick();
    rig.core
        .on_request(&request(5, MotionKind::Stop, Pose::IDENTITY), rig.now);
    let out = rig.core.take_outbox();
    assert_eq!(out.gripper, Some(GripperCommand::Stop));
    let s = rig.state();
    assert_eq!(s.completed_request_id, 5);
    assert_eq!(
        s.gripper.request_state,
        GripperRequestState::Cancelled as u32
    );
    // A late status of the cancelled request completes nothing.
    rig.gripper_says(ObjectStatus::ContactClosing, 0.04, 0.0, true);
    assert_eq!(rig.state().completed_request_id, 5);
    // A driver refusal of a command fails the request without a fault.
    rig.core.on_request(&grip(6, 0.02), rig.now);
    rig.core.on_gripper_error(
        &GripperError::NotActivated {
            unit: 9,
            operation: Operation::MoveTo,
        },
        rig.now,
    );
    let s = rig.state();
    assert_eq!(s.refused_request_id, 6);
    assert_eq!(s.gripper.request_state, GripperRequestState::Failed as u32);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
}

// ---- time scale ----------------------------------------------------------------------------

/// Runs a 300 mm move at 1 ms wall ticks; returns (ticks to completion, peak commanded
/// speed in cell time).
fn run_move(time_scale: f64) -> (u32, f64) {
    let mut rig = Rig::with(|f| f.motion.time_scale = time_scale);
    assert_eq!(rig.state().time_scale, time_scale);
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    assert_eq!(rig.core.mode(), ControllerMode::Moving);
    let mut peak = 0.0f64;
    for tick in 1..=100_000 {
        rig.feed_world(0.5);
        let out = rig.tick();
        peak = peak.max(rig.state().commanded_speed_m_s);
        if out.request_done {
            assert_eq!(rig.state().completed_request_id, 3);
            assert!((rig.state().commanded_tcp.translation_m[1] - 0.3).abs() < 1e-9);
            return (tick, peak);
        }
    }
    panic!("the move never finished at time scale {time_scale}");
}

#[test]
fn a_time_scale_speeds_a_motion_up_in_wall_ticks_but_not_in_cell_time() {
    let (ticks_1, peak_1) = run_move(1.0);
    let (ticks_10, peak_10) = run_move(10.0);
    // Trapezoid at 0.5 m/s, 2 m/s²: 0.25 s up, 0.25 s down, 0.35 s cruise = 0.85 s.
    assert!((ticks_1 as f64 - 850.0).abs() <= 10.0, "{ticks_1}");
    // Ten times fewer wall ticks ...
    assert!((ticks_10 as f64 - 85.0).abs() <= 2.0, "{ticks_10}");
    // ... the same profile in cell time: duration and peak speed.
    let cell_s_10 = ticks_10 as f64 * 0.001 * 10.0;
    assert!(
        (cell_s_10 - ticks_1 as f64 * 0.001).abs() <= 0.03,
        "{cell_s_10}"
    );
    assert!(
        (peak_1 - 0.5).abs() < 1e-9 && (peak_10 - 0.5).abs() < 1e-9,
        "{peak_1} {peak_10}"
    );
}

#[test]
fn safety_timeouts_stay_in_wall_time_under_a_time_scale() {
    // The heartbeat timeout is 100 ms of wall time, whatever the scale.
    let mut rig = Rig::with(|f| f.motion.time_scale = 50.0);
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    let mut stop_at = None;
    for i in 0..300 {
        rig.core.on_arm_report(
            ArmReport::Feedback {
                pose: pose(0.4, 0.0, 0.3),
            },
            rig.now,
        );
        let out = rig.tick();
        if out.quick_stop == Some(StopReason::SupervisorLost) {
            stop_at = Some(i);
            break;
        }
        if out.request_done {
            // At 50x the 0.85 s move takes 17 ms of wall time: start another (the last
            // heartbeat, at 0, is still fresh for the first 100 ms).
            let y = if rig.state().commanded_tcp.translation_m[1] > 0.1 {
                0.0
            } else {
                0.3
            };
            rig.core.on_request(
                &request(4 + i as u64, MotionKind::MoveTo, pose(0.4, y, 0.3)),
                rig.now,
            );
        }
    }
    let i = stop_at.expect("heartbeat loss never stopped the arm");
    assert!((99..=101).contains(&i), "stopped after {i} wall ms");
}
