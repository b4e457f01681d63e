//! What stops the arm when cell-controller vanishes without a word (SIGKILL: no handler
//! runs, nothing is sent). Specified: an arm streaming setpoints under external control
//! faults with SETPOINT_TIMEOUT and brakes at its quick-stop rate when no setpoint arrives
//! for its watchdog period (KUKA RSI, ABB EGM do; the emulated arm does,
//! `ArmConfig::watchdog_ns`). The crash paths that can send (fatal signals, panics) are
//! tested on SocketCAN in the HIL guest (`hil.rs`: a QUICK_STOP before the process dies).

use std::time::Duration;

use drivers::can::VirtualCanBus;
use drivers::protocol::arm_can::ArmState;
use markcell_tests::*;
use shm_schema::{ControllerMode, MotionKind, MotionRequest};

#[test]
fn a_controller_killed_mid_move_leaves_the_arm_to_its_watchdog_which_stops_it() {
    let _wd = Watchdog::arm(
        "a_controller_killed_mid_move_leaves_the_arm_to_its_watchdog_which_stops_it",
        TEST_LIMIT,
    );
    let instance = instance_name("failstop", "kill");
    let cell = open_cell(&instance, "failstop-rig");
    let nodes = can_sensor_nodes(1, || {
        VirtualCanBus::open(&cell, "sensors").expect("sensor endpoint")
    });
    let arm = VirtualCanBus::open(&cell, "arm").expect("arm endpoint");
    let opts = ControllerOptions::virtual_buses(&instance, 1);
    let mut rig = Rig::new(cell, nodes, arm, true);
    rig.sensors[0].set_distance(FAR_M);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let ready = rig.wait_ready(1);

    // A slow move, the controller killed while the arm follows it.
    let id = rig.next_id();
    let mut target = ready.measured_tcp;
    target.translation_m[0] += 0.1;
    rig.send_accepted(MotionRequest {
        speed_m_s: 0.02,
        ..request(id, MotionKind::MoveTo, target)
    });
    rig.wait_until("the arm to follow the move", |r| {
        r.latest
            .is_some_and(|s| s.active_request_id == id && s.mode == ControllerMode::Moving as u32)
            && r.arm.counters().setpoints_applied >= 10
    });
    assert_eq!(rig.arm.state(), ArmState::Streaming);
    rig.controller.take().expect("controller").kill_hard();

    // Nothing more arrives; the arm's watchdog faults it and it brakes to a stop.
    rig.wait_until("the arm's watchdog to stop it", |r| {
        r.pump();
        r.arm.state() == ArmState::Fault
    });
    let before = rig.arm.tcp_pose();
    for _ in 0..50 {
        rig.pump();
        std::thread::sleep(Duration::from_millis(2));
    }
    let after = rig.arm.tcp_pose();
    let moved: f64 = (0..3)
        .map(|k| (after.translation_m[k] - before.translation_m[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        moved < 1e-6,
        "the arm still moves {moved} m after its watchdog"
    );
    assert!(
        rig.arm.counters().setpoints_applied >= 10,
        "{}",
        rig.describe()
    );
}
