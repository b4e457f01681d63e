//! The controller core's fail-safe behaviour, driven deterministically with mock time.

use controller::config::ControllerConfig;
use controller::core::GripperCommand;
use controller::core::{ControllerCore, Outbox, SensorFrameFault};
use drivers::protocol::arm_can::{ArmReport, ArmState, ControlCommand, StopReason, error_code};
use drivers::protocol::gripper::{
    Activation, GripperError, GripperFault, GripperStatus, ObjectStatus, Operation,
};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use shm_schema::{
    AbortCause, ArmFaultCause, ControllerMode, ControllerState, GripperFaultCause,
    GripperObjectStatus, GripperRequestState, MotionKind, MotionRequest, Pose, RefusalCode, Stamp,
};

const MS: u64 = 1_000_000;

struct Rig {
    core: ControllerCore,
    now: u64,
    last: Outbox,
    /// Each sensor's sample counter (advances with every frame [`Rig::sensor`] sends).
    sensor_seq: [u8; 2],
    /// The setpoint sequence number of the hard loop (wraps at 256, 64 on the wire).
    setpoint_seq: u8,
    /// The last setpoint "sent" (wire number and pose): the rig's arm applies it and is
    /// there at its next report, like an arm that follows without lag.
    applied: Option<(u8, Pose)>,
    /// Every setpoint "sent", oldest first (wire number, pose).
    sent: Vec<(u8, Pose)>,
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
        sender_pid: 0,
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
            sensor_seq: [0; 2],
            setpoint_seq: 0,
            applied: None,
            sent: Vec::new(),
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

    /// One millisecond of a healthy world: heartbeat, an arm report (it applied the last
    /// setpoint sent and is there; before any, it is at (0.4, 0, 0.3)), sensors far away.
    fn feed_world(&mut self, sensor_distance_m: f32) {
        self.core.on_heartbeat(self.now);
        let (seq, at) = self.applied.unwrap_or((0, pose(0.4, 0.0, 0.3)));
        self.arm_reports(seq, at);
        for sensor in 0..2 {
            self.sensor(sensor, sensor_distance_m, SensorStatus::Ok);
        }
    }

    /// An arm report: a streaming STATUS acknowledging wire number `applied_seq`, then the
    /// FEEDBACK of the TCP at `at`.
    fn arm_reports(&mut self, applied_seq: u8, at: Pose) {
        self.core.on_arm_report(
            ArmReport::Status {
                state: ArmState::Streaming,
                error: 0,
                applied_seq,
                quick_stops: 0,
            },
            self.now,
        );
        self.core
            .on_arm_report(ArmReport::Feedback { pose: at }, self.now);
    }

    /// A frame of `sensor`, its counter advanced.
    fn sensor(&mut self, sensor: u8, distance_m: f32, status: SensorStatus) {
        let seq = &mut self.sensor_seq[sensor as usize];
        *seq = seq.wrapping_add(1);
        let seq = *seq;
        self.sensor_frame(sensor, distance_m, status, seq);
    }

    /// A frame of `sensor` with sample counter `seq` (the rig's counter is not changed).
    fn sensor_frame(&mut self, sensor: u8, distance_m: f32, status: SensorStatus, seq: u8) {
        self.core.on_sensor(
            ProximityReading {
                sensor,
                distance_m,
                status,
                seq,
            },
            self.now,
        );
    }

    /// One millisecond of the loop: tick, then "send" what was queued as the hard loop does
    /// (a setpoint goes out unless a quick-stop is pending, and the core hears of it).
    fn tick(&mut self) -> Outbox {
        self.tick_by(1)
    }

    /// A tick after `ms` milliseconds of wall time (a stalled loop: the generator advances
    /// at most four periods, as `HardLoop` clamps it).
    fn tick_by(&mut self, ms: u64) -> Outbox {
        self.now += ms * MS;
        self.core.tick(self.now, (ms.min(4) as f64) * 0.001);
        self.last = self.core.take_outbox();
        if let Some(setpoint) = self.last.setpoint
            && self.last.quick_stop.is_none()
        {
            self.setpoint_seq = self.setpoint_seq.wrapping_add(1);
            let seq = self.setpoint_seq % 64;
            self.core.on_setpoint_sent(seq, &setpoint, self.now);
            self.applied = Some((seq, setpoint));
            self.sent.push((seq, setpoint));
        }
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

// ---- plausibility: frozen sensors, foreign frames, the arm's acknowledgement and following

#[test]
fn a_frozen_sensor_aborts_a_watched_approach_and_refuses_one_until_its_counter_advances() {
    let mut rig = Rig::new();
    rig.start_approach();
    for _ in 0..5 {
        rig.feed_world(0.5);
        assert!(rig.tick().abort.is_none());
    }
    // Sensor 1's frames keep coming, its counter stuck at the last value. Two repeats are
    // tolerated, and never used: the near reading in them trips nothing.
    let frozen = rig.sensor_seq[1];
    for _ in 0..2 {
        rig.sensor_frame(1, 0.001, SensorStatus::Ok, frozen);
        assert!(rig.core.take_outbox().is_empty());
    }
    assert_eq!(rig.core.mode(), ControllerMode::Approaching);
    let h = rig.core.sensor_health(1).unwrap();
    assert_eq!(
        (h.frozen, h.not_advancing_run, h.not_advancing_frames),
        (false, 2, 2)
    );
    assert_eq!(
        h.last_fault,
        Some(SensorFrameFault::CounterNotAdvancing { counter: frozen })
    );
    assert!((rig.state().sensors[1].distance_m - 0.5).abs() < 1e-6);
    // The third in a row (sensors.max_repeated_counter = 3): frozen, aborted in that call.
    rig.sensor_frame(1, 0.5, SensorStatus::Ok, frozen);
    let out = rig.core.take_outbox();
    assert_eq!(out.quick_stop, Some(StopReason::SensorFault));
    assert!(out.setpoint.is_none());
    let abort = out.abort.expect("an abort");
    assert_eq!(abort.cause, AbortCause::SensorFrozen as u32);
    assert_eq!((abort.sensor, abort.request_id), (1, 7));
    assert_eq!(rig.core.mode(), ControllerMode::Aborted);
    assert!(rig.core.sensor_health(1).unwrap().frozen);

    // Recovery is a Reset; while the counter stays frozen, an approach watching the sensor
    // is refused by its own code.
    rig.core
        .on_request(&request(8, MotionKind::Reset, Pose::IDENTITY), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    rig.core.on_heartbeat(rig.now);
    rig.sensor(0, 0.5, SensorStatus::Ok);
    rig.sensor_frame(1, 0.5, SensorStatus::Ok, frozen);
    let reason = rig.refusal_of(approach(9, pose(0.4, 0.0, 0.2)));
    assert!(reason.contains("sensor 1 is frozen"), "{reason}");
    assert_eq!(rig.state().refusal_code, RefusalCode::SensorFrozen as u32);
    // The counter advances: the sensor is trusted again and the approach starts.
    rig.sensor(1, 0.5, SensorStatus::Ok);
    assert!(!rig.core.sensor_health(1).unwrap().frozen);
    rig.core
        .on_request(&approach(10, pose(0.4, 0.0, 0.2)), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Approaching);
}

#[test]
fn a_counter_that_goes_back_is_frozen_too_and_only_watched_sensors_abort() {
    // With max_repeated_counter = 1 the first frame that does not advance freezes.
    let mut rig = Rig::with(|f| f.sensors.max_repeated_counter = 1);
    let mut req = approach(7, pose(0.4, 0.0, 0.2));
    req.watched_sensors = 0b01;
    rig.core.on_request(&req, rig.now);
    rig.tick();
    // Sensor 1 (not watched) goes back: frozen, but nothing aborts.
    let back = rig.sensor_seq[1].wrapping_sub(5);
    rig.sensor_frame(1, 0.5, SensorStatus::Ok, back);
    assert!(rig.core.sensor_health(1).unwrap().frozen);
    assert!(rig.core.take_outbox().abort.is_none());
    assert_eq!(rig.core.mode(), ControllerMode::Approaching);
    // A frame that advances from it is used again (a sensor that restarted its count is
    // followed after one refused frame).
    rig.sensor_frame(1, 0.3, SensorStatus::Ok, back.wrapping_add(1));
    assert!(!rig.core.sensor_health(1).unwrap().frozen);
    assert!((rig.state().sensors[1].distance_m - 0.3).abs() < 1e-6);
    // Sensor 0 (watched) goes back once: aborted.
    let back = rig.sensor_seq[0].wrapping_sub(1);
    rig.sensor_frame(0, 0.5, SensorStatus::Ok, back);
    let abort = rig.core.take_outbox().abort.expect("an abort");
    assert_eq!(abort.cause, AbortCause::SensorFrozen as u32);
    assert_eq!(abort.sensor, 0);
}

#[test]
fn frames_naming_another_sensor_are_counted_against_it_and_never_used() {
    let mut rig = Rig::new();
    rig.start_approach();
    let before = rig.state().sensors;
    // CAN: a frame on sensor 0's identifier whose payload says sensor 1 (the hard loop's
    // decoder refuses it and tells the core whose it was).
    rig.core.on_sensor_index_mismatch(0, 1);
    let h = rig.core.sensor_health(0).unwrap();
    assert_eq!(h.index_mismatches, 1);
    assert_eq!(
        h.last_fault,
        Some(SensorFrameFault::IndexMismatch { claimed: 1 })
    );
    assert_eq!(rig.core.sensor_health(1).unwrap().index_mismatches, 0);
    // Serial: the index is the only name a frame has; one beyond the configured sensors is
    // counted and dropped, whatever it reads.
    rig.sensor_frame(5, 0.001, SensorStatus::Fault, 1);
    rig.core.on_sensor_index_mismatch(7, 0);
    assert_eq!(rig.core.unknown_sensor_frames(), 2);
    assert!(rig.core.sensor_health(5).is_none());
    // Neither is a reading: nothing aborts, nothing changes.
    assert!(rig.core.take_outbox().is_empty());
    assert_eq!(rig.core.mode(), ControllerMode::Approaching);
    let after = rig.state().sensors;
    for i in 0..2 {
        assert_eq!(before[i].frames, after[i].frames);
        assert_eq!(before[i].distance_m, after[i].distance_m);
    }
}

/// Ticks until the motion ends or the arm faults, feeding a healthy world but for the arm's
/// report, which `arm` makes from the rig (it returns the wire number acknowledged and the
/// pose measured); returns the tick that faulted, if one did.
fn run_with_arm(rig: &mut Rig, ticks: u32, mut arm: impl FnMut(&Rig) -> (u8, Pose)) -> Option<u32> {
    for i in 0..ticks {
        rig.core.on_heartbeat(rig.now);
        let (seq, at) = arm(rig);
        rig.arm_reports(seq, at);
        for sensor in 0..2 {
            rig.sensor(sensor, 0.5, SensorStatus::Ok);
        }
        let out = rig.tick();
        if out.quick_stop.is_some() {
            return Some(i);
        }
        if out.request_done {
            return None;
        }
    }
    None
}

fn distance(a: &Pose, b: &Pose) -> f64 {
    let d: Vec<f64> = (0..3)
        .map(|i| a.translation_m[i] - b.translation_m[i])
        .collect();
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

#[test]
fn a_healthy_arm_is_judged_on_every_report_and_never_trips() {
    let mut rig = Rig::new();
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    // 850 reports: the sequence number wraps at 64 thirteen times.
    let faulted = run_with_arm(&mut rig, 2000, |r| {
        r.applied.unwrap_or((0, pose(0.4, 0.0, 0.3)))
    });
    assert_eq!(faulted, None);
    assert_eq!(rig.state().completed_request_id, 3);
    let p = rig.core.arm_plausibility();
    assert!(p.following_checks > 800, "{p:?}");
    assert!(p.max_following_error_m < 1e-9, "{p:?}");
    assert!(p.max_ack_lag_ns <= MS, "{p:?}");
}

#[test]
fn an_arm_that_stops_following_faults_with_its_following_error_until_a_reset() {
    let mut rig = Rig::with(|f| f.arm.max_following_error_mm = 10.0);
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.3, 0.3)),
        rig.now,
    );
    let healthy = |r: &Rig| r.applied.unwrap_or((0, pose(0.4, 0.0, 0.3)));
    assert_eq!(run_with_arm(&mut rig, 100, healthy), None);
    assert!(rig.core.arm_plausibility().max_following_error_m < 1e-9);
    // The arm stops where it is (a collision, a brake) but goes on acknowledging every
    // setpoint and reporting its (unchanging) position.
    let stuck = rig.applied.unwrap().1;
    let faulted = run_with_arm(&mut rig, 500, |r| (r.applied.unwrap().0, stuck));
    assert!(faulted.is_some(), "the stuck arm was never noticed");
    assert_eq!(rig.last.quick_stop, Some(StopReason::Requested));
    assert!(rig.last.setpoint.is_none());
    assert_eq!(rig.last.abort.unwrap().cause, AbortCause::ArmFault as u32);
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    let s = rig.state();
    assert_eq!(s.arm_fault_cause, ArmFaultCause::FollowingError as u32);
    // It tripped on the first report past the bound: the setpoint it had applied then was
    // just over 10 mm from where it stood.
    let error = rig.core.arm_plausibility().max_following_error_m;
    assert!(error > 0.010 && error < 0.0115, "{error}");
    // Nothing moves until a Reset, which clears the cause.
    let reason = rig.refusal_of(request(4, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)));
    assert!(reason.contains("Fault"), "{reason}");
    rig.core
        .on_request(&request(5, MotionKind::Reset, Pose::IDENTITY), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    assert_eq!(rig.state().arm_fault_cause, ArmFaultCause::None as u32);
}

#[test]
fn under_a_time_scale_the_arm_is_judged_against_the_setpoints_it_applied_not_the_newest() {
    // At 200x and 0.5 m/s one 1 ms tick moves the setpoint 100 mm of cell space. An arm
    // whose report is two ticks late, and that has only covered half the way from the
    // setpoint of its previous report to the one it now acknowledges, is on its path: no
    // following error, even with a 1 mm bound, though the newest setpoint leads it by
    // about 200 mm.
    let mut rig = Rig::with(|f| {
        f.motion.time_scale = 200.0;
        f.arm.max_following_error_mm = 1.0;
    });
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(-0.4, 0.0, 0.3)),
        rig.now,
    );
    let mut lead = 0.0f64;
    let faulted = run_with_arm(&mut rig, 100, |r| {
        let n = r.sent.len();
        if n < 3 {
            return (0, pose(0.4, 0.0, 0.3));
        }
        let (seq, applied) = r.sent[n - 3];
        let previous = if n >= 4 {
            r.sent[n - 4].1
        } else {
            pose(0.4, 0.0, 0.3)
        };
        let mut at = applied;
        for i in 0..3 {
            at.translation_m[i] = 0.5 * (applied.translation_m[i] + previous.translation_m[i]);
        }
        (seq, at)
    });
    for (_, p) in &rig.sent {
        lead = lead.max(distance(p, &rig.sent[0].1));
    }
    assert_eq!(faulted, None, "{:?}", rig.state().arm_fault_cause);
    assert_eq!(rig.state().completed_request_id, 3);
    let p = rig.core.arm_plausibility();
    assert!(p.following_checks > 5, "{p:?}");
    assert!(p.max_following_error_m < 1e-9, "{p:?}");
    assert!(lead > 0.7, "the move went {lead} m");
    // The same arm against the newest setpoint would have been over 200 mm off.
    let s = rig.sent.len();
    assert!(distance(&rig.sent[s / 2].1, &rig.sent[s / 2 - 2].1) > 0.19);
}

#[test]
fn an_arm_that_does_not_apply_the_setpoints_faults_but_a_stall_of_either_side_does_not() {
    // Acknowledgement window: arm.feedback_timeout_ms = 50 ms (under 56 periods at 1 kHz).
    let mut rig = Rig::new();
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.5, 0.3)),
        rig.now,
    );
    let healthy = |r: &Rig| r.applied.unwrap_or((0, pose(0.4, 0.0, 0.3)));
    assert_eq!(run_with_arm(&mut rig, 20, healthy), None);
    // The loop stalls for 80 ms: the arm keeps reporting the last setpoint, nothing new was
    // sent meanwhile, so nothing lags.
    let (seq, at) = rig.applied.unwrap();
    let stall_start = rig.now;
    for _ in 0..80 {
        rig.now += MS;
        rig.core.on_heartbeat(rig.now);
        rig.arm_reports(seq, at);
        rig.sensor(0, 0.5, SensorStatus::Ok);
        rig.sensor(1, 0.5, SensorStatus::Ok);
    }
    // The loop's next tick is the one 80 ms after the last.
    rig.now = stall_start;
    let out = rig.tick_by(80);
    assert!(
        out.quick_stop.is_none(),
        "{:?} {:?}",
        out.abort,
        rig.state().arm_fault_cause
    );
    assert_eq!(run_with_arm(&mut rig, 5, healthy), None);
    // The arm stalls for 40 ms (no reports), then reports the newest setpoint.
    for _ in 0..40 {
        rig.core.on_heartbeat(rig.now);
        rig.sensor(0, 0.5, SensorStatus::Ok);
        rig.sensor(1, 0.5, SensorStatus::Ok);
        assert!(rig.tick().quick_stop.is_none());
    }
    assert_eq!(run_with_arm(&mut rig, 5, healthy), None);
    assert_eq!(rig.core.mode(), ControllerMode::Moving);
    // The arm stops applying setpoints: it reports the same number (and stays where that
    // setpoint put it) while the loop streams on. Faulted once the one it applied was sent
    // more than 50 ms before the newest.
    let (seq, at) = rig.applied.unwrap();
    let faulted = run_with_arm(&mut rig, 200, |_| (seq, at));
    let tick = faulted.expect("never faulted");
    assert!((49..=51).contains(&tick), "faulted after {tick} setpoints");
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    assert_eq!(
        rig.state().arm_fault_cause,
        ArmFaultCause::SetpointsNotApplied as u32
    );
    assert_eq!(rig.last.abort.unwrap().cause, AbortCause::ArmFault as u32);
}

#[test]
fn an_arm_that_never_takes_a_setpoint_of_the_motion_faults() {
    // It keeps acknowledging the hold setpoints' number from before the motion began.
    let mut rig = Rig::new();
    for _ in 0..10 {
        rig.feed_world(0.5);
        rig.tick();
    }
    rig.core.on_request(
        &request(3, MotionKind::MoveTo, pose(0.4, 0.5, 0.3)),
        rig.now,
    );
    let before = rig.applied.unwrap_or((0, pose(0.4, 0.0, 0.3)));
    let faulted = run_with_arm(&mut rig, 200, |_| before);
    let tick = faulted.expect("never faulted");
    assert!((50..=53).contains(&tick), "faulted after {tick} setpoints");
    assert_eq!(
        rig.state().arm_fault_cause,
        ArmFaultCause::SetpointsNotApplied as u32
    );
}

#[test]
fn an_arm_catching_up_with_a_setpoint_that_jumped_after_a_stall_is_not_a_following_error() {
    // At 200x and 0.1 m/s a stalled loop's next tick advances four periods (HardLoop's
    // clamp): the setpoint jumps 80 mm of cell space, eight times the bound. An arm that
    // moves at most 0.25 m/s (50 mm a tick) needs several reports to catch up; it is on the
    // path of the setpoints of the following window all along. One that stays put is
    // noticed once the window has moved past it.
    let config = |f: &mut ControllerConfig| {
        f.motion.time_scale = 200.0;
        f.arm.max_following_error_mm = 10.0;
    };
    let start = pose(0.8, -0.8, 0.3);
    let target = pose(-0.8, 0.8, 0.3);
    for stuck_after_stall in [false, true] {
        let mut rig = Rig::with(config);
        rig.applied = None;
        rig.core
            .on_arm_report(ArmReport::Feedback { pose: start }, rig.now);
        let mut req = request(3, MotionKind::MoveTo, target);
        req.speed_m_s = 0.1;
        rig.core.on_request(&req, rig.now);
        assert_eq!(rig.core.mode(), ControllerMode::Moving);
        let mut at = start;
        let mut arm = move |r: &Rig, stuck: bool| -> (u8, Pose) {
            let Some((seq, goal)) = r.applied else {
                return (0, at);
            };
            if !stuck {
                let d = distance(&goal, &at);
                let step = d.min(0.05);
                for i in 0..3 {
                    at.translation_m[i] +=
                        (goal.translation_m[i] - at.translation_m[i]) * step / d.max(1e-12);
                }
            }
            (seq, at)
        };
        assert_eq!(run_with_arm(&mut rig, 3, |r| arm(r, false)), None);
        // The loop stalls 30 ms (the arm has nothing new to report meanwhile).
        rig.core.on_heartbeat(rig.now + 30 * MS);
        let before = rig.applied.unwrap().1;
        rig.tick_by(30);
        let jump = distance(&rig.applied.unwrap().1, &before);
        assert!(jump > 0.079, "the setpoint jumped {jump} m");
        let faulted = run_with_arm(&mut rig, 500, |r| arm(r, stuck_after_stall));
        if stuck_after_stall {
            assert!(faulted.is_some(), "the arm that stayed put was not noticed");
            assert_eq!(
                rig.state().arm_fault_cause,
                ArmFaultCause::FollowingError as u32
            );
        } else {
            assert_eq!(faulted, None, "{:?}", rig.core.arm_plausibility());
            assert_eq!(rig.state().completed_request_id, 3);
            assert!(rig.core.arm_plausibility().max_following_error_m < 1e-6);
        }
    }
}

#[test]
fn a_bus_fault_of_the_sensors_stops_an_approach_in_the_same_call_and_holds_until_a_reset() {
    let mut rig = Rig::new();
    rig.start_approach();
    for _ in 0..3 {
        rig.feed_world(0.5);
        assert!(rig.tick().quick_stop.is_none());
    }
    // The sensors' interface says bus-off: no reading of theirs is to be trusted.
    rig.core.on_bus_fault(false, rig.now);
    let out = rig.core.take_outbox();
    assert_eq!(out.quick_stop, Some(StopReason::Requested));
    assert!(out.setpoint.is_none());
    assert_eq!(out.abort.unwrap().cause, AbortCause::BusFault as u32);
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    assert_eq!(rig.state().arm_fault_cause, ArmFaultCause::SensorBus as u32);
    let reason = rig.refusal_of(request(8, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)));
    assert!(reason.contains("Fault"), "{reason}");
    rig.core
        .on_request(&request(9, MotionKind::Reset, Pose::IDENTITY), rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Holding);
    assert_eq!(rig.state().arm_fault_cause, ArmFaultCause::None as u32);
}

#[test]
fn a_bus_fault_of_the_arm_while_holding_leaves_nothing_to_move_until_a_reset() {
    let mut rig = Rig::new();
    rig.core.on_bus_fault(true, rig.now);
    assert_eq!(rig.core.mode(), ControllerMode::Fault);
    assert_eq!(rig.state().arm_fault_cause, ArmFaultCause::ArmBus as u32);
    // Nothing was moving: no abort event.
    assert!(rig.core.take_outbox().abort.is_none());
    let reason = rig.refusal_of(request(3, MotionKind::MoveTo, pose(0.4, 0.0, 0.3)));
    assert!(reason.contains("Fault"), "{reason}");
}
