//! The gripper across real processes: `cell-controller` (from the same target dir: run
//! `cargo build --bins` first) drives the Modbus RTU gripper emulator on a pseudo-terminal
//! in this process, which also plays the supervisor, one CAN proximity sensor and the arm
//! ([`markcell_tests::Rig`]). Each test has a watchdog, every wait a deadline, and no
//! assertion is about time.

use drivers::can::VirtualCanBus;
use drivers::emulator::ProximityCanNode;
use drivers::emulator::gripper::GripperEmulatorConfig;
use drivers::protocol::arm_can::{ArmState, StopReason};
use drivers::protocol::gripper::ObjectStatus;
use markcell_tests::*;
use shm_schema::time::monotonic_ns;
use shm_schema::{
    AbortCause, ControllerMode, ControllerState, GripperFaultCause, GripperObjectStatus,
    GripperRequestState, MotionKind, Pose,
};
use std::process::{Command, Stdio};

type GripperRig = Rig<ProximityCanNode<VirtualCanBus>, VirtualCanBus>;

/// One jaw count of the 2F-85 (85 mm over 255 counts), metres.
const COUNT_M: f64 = 0.085 / 255.0;

/// A rig with one CAN sensor, the arm, and the gripper emulator on a pty, around a running
/// controller driving that gripper; waits until the controller holds with the gripper ready.
fn gripper_rig(tag: &str) -> GripperRig {
    let instance = instance_name("gripper", tag);
    let cell = open_cell(&instance, "gripper-rig");
    let nodes = can_sensor_nodes(1, || {
        VirtualCanBus::open(&cell, "sensors").expect("sensor endpoint")
    });
    let arm = VirtualCanBus::open(&cell, "arm").expect("arm endpoint");
    let mut rig = Rig::new(cell, nodes, arm, true);
    rig.sensors[0].set_distance(FAR_M);
    let (gripper, path) = gripper_on_pty(GripperEmulatorConfig::default());
    rig.gripper = Some(gripper);
    let mut opts = ControllerOptions::virtual_buses(&instance, 1);
    opts.gripper_serial = Some(path);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    rig.wait_ready(1);
    rig.wait_state("the gripper to activate", |s| {
        s.gripper.present == 1 && s.gripper.ready == 1
    });
    rig
}

fn emulator(
    rig: &mut GripperRig,
) -> &mut drivers::emulator::gripper::GripperEmulator<drivers::serial::PtyLink> {
    rig.gripper.as_mut().expect("the rig has a gripper")
}

/// Sends `req` and waits until it completed or was refused; returns the state then.
fn until_finished(rig: &mut GripperRig, id: u64) -> ControllerState {
    rig.wait_state("the Gripper request to finish", |s| {
        s.completed_request_id == id || s.refused_request_id == id
    })
}

#[test]
fn a_gripper_request_closes_the_jaws_on_an_object_and_completes() {
    let _wd = Watchdog::arm(
        "a_gripper_request_closes_the_jaws_on_an_object_and_completes",
        TEST_LIMIT,
    );
    let mut rig = gripper_rig("close");
    let start = rig.latest.expect("state");
    assert!(
        (start.gripper.opening_m - 0.085).abs() < COUNT_M,
        "activation opens the jaws fully: {}",
        describe_state(&start)
    );

    // Out of range: refused, the jaws stay put.
    let id = rig.next_id();
    let reason = rig.send_refused(gripper_request(id, 0.2, 40.0));
    assert!(reason.contains("opening"), "{reason}");

    // A 40 mm object between the jaws; close fully at 40 N.
    emulator(&mut rig).set_object_width(Some(0.04));
    let id = rig.next_id();
    rig.send_accepted(gripper_request(id, 0.0, 40.0));
    let s = until_finished(&mut rig, id);
    assert_eq!(
        s.completed_request_id,
        id,
        "refused: {:?}\n{}",
        s.refusal.as_str(),
        rig.describe()
    );
    assert_eq!(
        s.gripper.request_state,
        GripperRequestState::Completed as u32
    );
    assert_eq!(
        s.gripper.object_status,
        GripperObjectStatus::ContactClosing as u32,
        "{}",
        describe_state(&s)
    );
    assert!(
        (s.gripper.opening_m - 0.04).abs() <= COUNT_M,
        "{}",
        describe_state(&s)
    );
    assert_eq!(s.mode, ControllerMode::Holding as u32);
    let g = emulator(&mut rig);
    assert_eq!(g.object_status(), ObjectStatus::ContactClosing);
    assert!((g.opening_m() - 0.04).abs() < 1e-6);
    assert!(g.status_registers().current > 0, "squeezing");

    // Open to 70 mm: completes at the position.
    let id = rig.next_id();
    rig.send_accepted(gripper_request(id, 0.07, 0.0));
    let s = until_finished(&mut rig, id);
    assert_eq!(s.completed_request_id, id, "{}", rig.describe());
    assert_eq!(
        s.gripper.object_status,
        GripperObjectStatus::AtPosition as u32
    );
    assert!((s.gripper.opening_m - 0.07).abs() <= COUNT_M);

    // Not while the arm moves.
    rig.start_approach(0.1, 0b1);
    let id = rig.next_id();
    let reason = rig.send_refused(gripper_request(id, 0.0, 40.0));
    assert!(reason.contains("hold still"), "{reason}");
    let stop = rig.next_id();
    rig.send_accepted(request(stop, MotionKind::Stop, Pose::IDENTITY));
    rig.wait_state("the stop to finish", |s| {
        s.mode == ControllerMode::Holding as u32
    });
}

#[test]
fn a_gripper_that_stops_answering_faults_the_controller_and_stops_the_arm() {
    let _wd = Watchdog::arm(
        "a_gripper_that_stops_answering_faults_the_controller_and_stops_the_arm",
        TEST_LIMIT,
    );
    let mut rig = gripper_rig("silent");
    let approach = rig.start_approach(0.1, 0b1);
    rig.wait_until("the arm to follow the approach", |r| {
        r.arm.counters().setpoints_applied >= 10
    });

    // The gripper goes on serving requests but no answer reaches the controller.
    let silenced_ns = monotonic_ns();
    emulator(&mut rig).drop_responses(u32::MAX);
    let abort = rig.wait_abort("an abort after the gripper fell silent", |a| {
        a.request_id == approach
    });
    assert_eq!(
        AbortCause::from_raw(abort.cause),
        Some(AbortCause::GripperFault),
        "{abort:?}\n{}",
        rig.describe()
    );
    assert!(
        abort.stop_sent_ns != 0,
        "quick-stop in the same call: {abort:?}"
    );
    rig.wait_until("the quick-stop at the arm", |r| {
        first_quick_stop(r.arm_log_since(silenced_ns)).is_some()
    });
    let (stop_at, reason) = first_quick_stop(rig.arm_log_since(silenced_ns)).expect("quick-stop");
    assert_eq!(reason, StopReason::Requested as u8);
    rig.wait_until("the arm to stop", |r| r.arm.state() == ArmState::Stopped);
    let s = rig.wait_state("mode Fault with the gripper's cause", |s| {
        s.mode == ControllerMode::Fault as u32
    });
    assert_eq!(
        s.gripper.fault_cause,
        GripperFaultCause::NoResponse as u32,
        "{}",
        describe_state(&s)
    );
    assert_eq!(s.gripper.ready, 0);
    rig.wait_iterations(30);
    let log = rig.arm_log_since(silenced_ns);
    assert_eq!(
        setpoints_in(&log[stop_at..]),
        0,
        "setpoints after the quick-stop\n{}",
        rig.describe()
    );

    // Latched: nothing moves, not even the jaws, until a Reset.
    let id = rig.next_id();
    let reason = rig.send_refused(gripper_request(id, 0.0, 40.0));
    assert!(reason.contains("hold still"), "{reason}");
    let from = rig.latest.expect("state").measured_tcp;
    let id = rig.next_id();
    let reason = rig.send_refused(request(id, MotionKind::MoveTo, offset_z(from, 0.05)));
    assert!(reason.contains("Fault"), "{reason}");

    // The gripper answers again; a Reset re-activates it and the cell is usable again.
    emulator(&mut rig).drop_responses(0);
    let reset = rig.next_id();
    rig.send_accepted(request(reset, MotionKind::Reset, Pose::IDENTITY));
    let s = rig.wait_state("holding with the gripper re-activated", |s| {
        s.mode == ControllerMode::Holding as u32 && s.gripper.ready == 1
    });
    assert_eq!(s.gripper.fault_cause, GripperFaultCause::None as u32);
    let id = rig.next_id();
    rig.send_accepted(gripper_request(id, 0.03, 0.0));
    let s = until_finished(&mut rig, id);
    assert_eq!(s.completed_request_id, id, "{}", rig.describe());
}

#[test]
fn a_time_scale_is_refused_on_a_real_arm_bus() {
    let _wd = Watchdog::arm("a_time_scale_is_refused_on_a_real_arm_bus", TEST_LIMIT);
    let out = Command::new(cell_controller_path())
        .args(["--instance", &instance_name("gripper", "scale")])
        .args(["--arm-bus", "can0", "--time-scale", "10"])
        .args(["--realtime-priority", "0"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .expect("run cell-controller");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "started scaled on a real bus: {stderr}"
    );
    assert!(
        stderr.contains("motion.time_scale") && stderr.contains("virtual"),
        "{stderr}"
    );
}
