//! Fault injection across real processes on the shared-memory virtual CAN bus.
//!
//! Each test starts `cell-controller` (from the same target dir: run `cargo build --bins`
//! first) in its own cell instance, and plays the supervisor, the proximity sensors and the
//! arm in this process ([`markcell_tests::Rig`]); the supervisor of the first test is a
//! separate process so that it can be SIGKILLed. Each test has a watchdog, every wait a
//! deadline, and no assertion is about time: the tests check what the controller does (and
//! its own clock's account of it), never how fast.

use drivers::can::{CanBus, CanFrame, CanId, VirtualCanBus};
use drivers::emulator::{ProximityCanNode, ProximitySerialConfig, ProximitySerialNode};
use drivers::protocol::arm_can::{
    self, ArmCanLayout, ArmCommand, ArmState, ControlCommand, StopReason,
};
use drivers::protocol::crc::{crc8_j1850, crc16_ccitt};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use drivers::protocol::proximity_can::ProximityCanLayout;
use drivers::protocol::proximity_serial;
use drivers::serial::{PtyLink, PtyPair};
use markcell_tests::*;
use rand::{Rng, SeedableRng};
use shm_schema::time::monotonic_ns;
use shm_schema::{
    AbortCause, CanWireFrame, ControllerMode, ControllerState, MotionKind, MotionRequest, Pose,
    RefusalCode, catalogue,
};
use std::process::{Command, Stdio};
use std::time::Duration;

type VirtualRig = Rig<ProximityCanNode<VirtualCanBus>, VirtualCanBus>;

/// A rig with `sensors` CAN sensors on the virtual bus `sensors` and the arm on `arm` of a
/// fresh instance `faults<pid><tag>`, and the controller's options for it.
fn virtual_rig(tag: &str, sensors: u8, heartbeat: bool) -> (VirtualRig, ControllerOptions) {
    let instance = instance_name("faults", tag);
    let cell = open_cell(&instance, "faults-rig");
    let nodes = can_sensor_nodes(sensors, || {
        VirtualCanBus::open(&cell, "sensors").expect("sensor endpoint")
    });
    let arm = VirtualCanBus::open(&cell, "arm").expect("arm endpoint");
    let opts = ControllerOptions::virtual_buses(&instance, sensors);
    (Rig::new(cell, nodes, arm, heartbeat), opts)
}

/// Asserts the controller's account of an abort: it sent the quick-stop in the same call
/// that noticed the cause (stop_sent_ns is only set then), and the arm got that quick-stop.
fn assert_stop_in_same_iteration(a: &shm_schema::AbortEvent) {
    assert!(
        a.stop_sent_ns != 0 && a.stop_sent_ns >= a.detected_ns,
        "the quick-stop was not handed to the arm bus in the iteration that noticed the abort: {a:?}"
    );
}

/// After a quick-stop: lets `n` iterations go by and asserts that no setpoint reached the arm
/// after the quick-stop frame, and that the arm ignored none (it was sent none).
fn assert_no_setpoint_after_stop<S: SensorEmulator>(rig: &mut Rig<S, VirtualCanBus>, since: u64) {
    let ignored_before = rig.arm.counters().setpoints_ignored;
    rig.wait_iterations(30);
    let log = rig.arm_log_since(since);
    let (stop_at, _) = first_quick_stop(log).expect("a quick-stop in the arm's log");
    let after = setpoints_in(&log[stop_at..]);
    assert_eq!(
        after,
        0,
        "{after} setpoints reached the arm after the quick-stop\n{}",
        rig.describe()
    );
    assert_eq!(
        rig.arm.counters().setpoints_ignored,
        ignored_before,
        "the arm received setpoints while stopped"
    );
}

// ---- (a) supervisor killed mid-approach ------------------------------------------------------

/// Set in the environment of the re-executed test binary: the cell instance the supervisor
/// child serves.
const SUPERVISOR_CHILD_ENV: &str = "MARKCELL_FAULTS_SUPERVISOR_CHILD";
/// The test that turns into the supervisor child when [`SUPERVISOR_CHILD_ENV`] is set.
const SUPERVISOR_CHILD_TEST: &str = "supervisor_child_process";
/// Request id of the child's approach (the rig's own ids count up from 1).
const CHILD_APPROACH_ID: u64 = 1000;

/// Not a test on its own: with `MARKCELL_FAULTS_SUPERVISOR_CHILD=<instance>` in the
/// environment, this test binary (re-executed by
/// `killing_the_supervisor_mid_approach_stops_the_arm`) becomes a supervisor process: it
/// publishes heartbeats, starts one approach once the controller is ready, and heartbeats on
/// until it is killed. Without the variable it returns at once.
#[test]
fn supervisor_child_process() {
    let Ok(instance) = std::env::var(SUPERVISOR_CHILD_ENV) else {
        return;
    };
    let cell = open_cell(&instance, "faults-supervisor");
    let heartbeats = cell
        .publisher::<shm_schema::Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
        .expect("child: heartbeat publisher");
    let requests = cell
        .publisher::<MotionRequest>(&catalogue::MOTION_REQUESTS)
        .expect("child: request publisher");
    let states = cell
        .subscriber::<ControllerState>(&catalogue::CONTROLLER_STATE)
        .expect("child: state subscriber");
    let mut seq = 0;
    let mut sent = false;
    // Bounded even if nobody kills it (the parent's death kills it too: PR_SET_PDEATHSIG).
    let end = monotonic_ns() + 300_000_000_000;
    while monotonic_ns() < end {
        seq += 1;
        heartbeats
            .send_copy(supervisor_heartbeat(seq))
            .expect("child: heartbeat");
        while let Some(s) = states.receive().expect("child: state") {
            let s = *s.payload();
            if !sent && controller_ready(&s, 1, true) {
                let target = offset_z(s.measured_tcp, -0.1);
                requests
                    .send_copy(approach_request(CHILD_APPROACH_ID, target, 1))
                    .expect("child: approach request");
                sent = true;
            }
        }
        std::thread::sleep(Duration::from_nanos(HEARTBEAT_PERIOD_NS));
    }
    std::process::exit(3);
}

#[test]
fn killing_the_supervisor_mid_approach_stops_the_arm() {
    let _wd = Watchdog::arm(
        "killing_the_supervisor_mid_approach_stops_the_arm",
        TEST_LIMIT,
    );
    // This process is sensor and arm only: the heartbeat comes from the child.
    let (mut rig, opts) = virtual_rig("sup", 1, false);
    rig.controller = Some(ControllerProcess::spawn(&opts));

    let exe = std::env::current_exe().expect("test binary path");
    let mut cmd = Command::new(exe);
    cmd.args([
        SUPERVISOR_CHILD_TEST,
        "--exact",
        "--nocapture",
        "--test-threads=1",
    ])
    .env(SUPERVISOR_CHILD_ENV, &opts.instance)
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(Stdio::inherit());
    die_with_parent(&mut cmd);
    let mut child = cmd.spawn().expect("start the supervisor child");
    let child_pid = child.id();

    // The child's approach runs and the arm follows it.
    rig.wait_until("the child's approach to run with the arm following", |r| {
        r.latest.is_some_and(|s| {
            s.active_request_id == CHILD_APPROACH_ID && s.mode == ControllerMode::Approaching as u32
        }) && r.arm.counters().setpoints_applied >= 10
    });
    let before_kill = rig.latest.expect("state");
    assert_ne!(before_kill.supervisor_heartbeat_ns, 0);
    assert!(
        rig.arm.first_quick_stop().is_none(),
        "quick-stop before the kill"
    );

    // SIGKILL: no goodbye, the heartbeat just stops.
    let killed_ns = monotonic_ns();
    child.kill().expect("SIGKILL the supervisor");
    let status = child.wait().expect("reap the supervisor");
    assert!(
        !status.success(),
        "supervisor child exited by itself: {status}"
    );

    let abort = rig.wait_abort("an abort after the supervisor died", |a| {
        a.request_id == CHILD_APPROACH_ID
    });
    assert_eq!(
        AbortCause::from_raw(abort.cause),
        Some(AbortCause::SupervisorLost),
        "abort cause: {abort:?}\n{}",
        rig.describe()
    );
    assert_eq!(abort.sensor, u32::MAX, "no sensor involved: {abort:?}");
    assert_stop_in_same_iteration(&abort);

    // The arm got a quick-stop saying why, and came to rest.
    rig.wait_until("the arm to receive the quick-stop", |r| {
        first_quick_stop(r.arm_log_since(killed_ns)).is_some()
    });
    let (_, reason) = first_quick_stop(rig.arm_log_since(killed_ns)).expect("quick-stop");
    assert_eq!(reason, StopReason::SupervisorLost as u8);
    rig.wait_until("the arm to stop", |r| r.arm.state() == ArmState::Stopped);
    assert_no_setpoint_after_stop(&mut rig, killed_ns);

    // The controller's own clock: it waited the full heartbeat timeout after the last
    // heartbeat it accepted, then stopped. (That time is when the controller read the
    // heartbeat, so it may lie just after the kill: the last one was still in flight.)
    let s = rig.latest.expect("state");
    assert_eq!(
        s.mode,
        ControllerMode::SupervisorLost as u32,
        "{}",
        rig.describe()
    );
    let last_hb = s.supervisor_heartbeat_ns;
    let timeout_ns = (opts.timeouts.heartbeat_ms * 1e6) as u64;
    assert!(
        abort.detected_ns > last_hb + timeout_ns,
        "aborted before the heartbeat timeout ran out: last heartbeat {last_hb}, abort {abort:?}"
    );
    // "Within the heartbeat timeout", by the controller's own clock and independent of
    // scheduling: no state it published while approaching had a heartbeat older than the
    // timeout (the first iteration past it aborted).
    let approaching: Vec<&ControllerState> = rig
        .history
        .iter()
        .filter(|s| s.mode == ControllerMode::Approaching as u32)
        .collect();
    assert!(!approaching.is_empty());
    for st in approaching {
        let age = st.stamp.tov_ns.saturating_sub(st.supervisor_heartbeat_ns);
        assert!(
            age <= timeout_ns,
            "the controller was still approaching with a heartbeat {age} ns old (timeout \
             {timeout_ns} ns): {}",
            describe_state(st)
        );
    }
    println!(
        "supervisor killed (pid {child_pid}); heartbeat age at abort {:.1} ms (timeout {:.0} ms), \
         quick-stop sent {:.1} µs after detection",
        (abort.detected_ns - last_hb) as f64 / 1e6,
        opts.timeouts.heartbeat_ms,
        (abort.stop_sent_ns - abort.detected_ns) as f64 / 1e3
    );

    // Motion stays refused while the supervisor is gone.
    let id = rig.next_id();
    let from = s.measured_tcp;
    let reason = rig.send_refused(request(id, MotionKind::Reset, from));
    assert!(
        reason.contains("heartbeat"),
        "reset refused for: {reason:?}"
    );
}

// ---- (b) restart -----------------------------------------------------------------------------

/// The supervisor's heartbeat comes from its own thread while its task makes progress: a task
/// busy computing for several heartbeat timeouts keeps the controller, a task that makes no
/// progress for the pacer's bound loses it (the controller stops the arm).
#[test]
fn a_busy_supervisor_keeps_its_heartbeat_and_a_hung_one_loses_it() {
    use supervisor::heartbeat::HeartbeatPacer;
    let _wd = Watchdog::arm(
        "a_busy_supervisor_keeps_its_heartbeat_and_a_hung_one_loses_it",
        TEST_LIMIT,
    );
    let (mut rig, opts) = virtual_rig("pacer", 1, false);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    // The test controller's heartbeat timeout is long (slow CI); the bound is twice the
    // time the task stays busy.
    let timeout_ns = (opts.timeouts.heartbeat_ms * 1e6) as u64;
    let bound = Duration::from_nanos(6 * timeout_ns);
    let pacer = HeartbeatPacer::start(&opts.instance, bound).expect("heartbeat pacer");
    rig.wait_until(
        "the controller to come up with the pacer's heartbeat",
        |r| {
            pacer.progress();
            r.latest.is_some_and(|s| controller_ready(&s, 1, true))
        },
    );

    // Busy: no progress for three heartbeat timeouts, well inside the bound.
    pacer.progress();
    let busy_until = monotonic_ns() + 3 * timeout_ns;
    rig.wait_until("three heartbeat timeouts of a busy task", |_| {
        monotonic_ns() > busy_until
    });
    let s = rig.wait_state_after(busy_until);
    assert_eq!(
        s.mode,
        ControllerMode::Holding as u32,
        "a busy supervisor lost the controller\n{}",
        rig.describe()
    );
    assert!(
        rig.history
            .iter()
            .all(|s| s.mode != ControllerMode::SupervisorLost as u32),
        "the controller lost the supervisor while its task was busy\n{}",
        rig.describe()
    );

    // Hung: no progress at all; the beats stop a bound after the last progress.
    pacer.progress();
    let last_progress = monotonic_ns();
    let s = rig.wait_state(
        "the controller to lose a supervisor that makes no progress",
        |s| s.mode == ControllerMode::SupervisorLost as u32,
    );
    assert!(
        s.supervisor_heartbeat_ns <= last_progress + bound.as_nanos() as u64 + timeout_ns,
        "a heartbeat came later than the bound after the last progress\n{}",
        rig.describe()
    );
}

#[test]
fn a_restarted_controller_comes_up_stopped() {
    let _wd = Watchdog::arm("a_restarted_controller_comes_up_stopped", TEST_LIMIT);
    let (mut rig, opts) = virtual_rig("restart", 1, true);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let ready = rig.wait_ready(1);
    let start_pose = ready.measured_tcp;

    // A slow move, killed half-way.
    let id = rig.next_id();
    let mut target = start_pose;
    target.translation_m[0] += 0.1;
    target.translation_m[2] -= 0.05;
    rig.send_accepted(MotionRequest {
        speed_m_s: 0.02,
        ..request(id, MotionKind::MoveTo, target)
    });
    rig.wait_until("the move to run with the arm following", |r| {
        r.latest
            .is_some_and(|s| s.active_request_id == id && s.mode == ControllerMode::Moving as u32)
            && r.arm.counters().setpoints_applied >= 10
    });
    let mut first = rig.controller.take().expect("controller");
    let first_pid = first.pid();
    first.kill_hard();
    // Drain what the dead controller left on the bus.
    for _ in 0..20 {
        rig.pump();
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(
        setpoints_in(rig.arm.bus().log()) > 0,
        "the first controller streamed"
    );
    let stale_before = iceoryx2_node_of(first_pid);
    drop(first);

    // The replacement, same instance.
    let second = ControllerProcess::spawn(&opts);
    let restart_ns = second.started_ns;
    rig.controller = Some(second);
    let mut modes = Vec::new();
    rig.wait_until("the new controller to come up", |r| {
        let Some(s) = r.latest else { return false };
        if s.stamp.tov_ns <= restart_ns {
            return false;
        }
        if !modes.contains(&s.mode) {
            modes.push(s.mode);
        }
        controller_ready(&s, 1, true)
    });
    // It stays put for a while, asked nothing.
    rig.wait_until("the new controller to idle for 50 iterations", |r| {
        let Some(s) = r.latest else { return false };
        if !modes.contains(&s.mode) {
            modes.push(s.mode);
        }
        s.stamp.seq >= 50
    });
    assert_eq!(
        modes,
        vec![ControllerMode::Holding as u32],
        "modes of the restarted controller before any request\n{}",
        rig.describe()
    );
    let log: Vec<ArmCommand> = rig
        .arm_log_since(restart_ns)
        .iter()
        .map(|(_, c)| *c)
        .collect();
    assert!(
        matches!(
            log.first(),
            Some(ArmCommand::Control {
                command: ControlCommand::Halt,
                ..
            })
        ),
        "the restarted controller's first command to the arm must be CONTROL halt, it sent {log:?}"
    );
    assert!(
        log.iter().all(|c| !matches!(
            c,
            ArmCommand::Setpoint { .. }
                | ArmCommand::Control {
                    command: ControlCommand::EnableStreaming,
                    ..
                }
        )),
        "the restarted controller streamed without a request: {log:?}"
    );

    // The killed controller's node was left behind as stale shared memory (or already cleaned
    // by another process's start-up); after the new controller opened the instance it is gone.
    println!(
        "killed controller's iceoryx2 node before the restart: {stale_before:?} (Some(true) = dead, None = already cleaned)"
    );
    assert_ne!(
        stale_before,
        Some(false),
        "the SIGKILLed controller's node is listed as alive"
    );
    assert_eq!(
        iceoryx2_node_of(first_pid),
        None,
        "the killed controller's stale node was not cleaned up"
    );
    let log_text = rig.controller.as_ref().expect("controller").stderr();
    if log_text.contains("removed shared memory left by crashed processes") {
        println!("the new controller reported removing stale shared memory");
    }

    // Only a new request moves the arm: acknowledge (reset), then move back.
    rig.wait_arm_still();
    let t = monotonic_ns();
    rig.wait_state_after(t);
    let reset = rig.next_id();
    rig.send_accepted(request(reset, MotionKind::Reset, start_pose));
    rig.wait_until("the arm to leave its fault", |r| {
        matches!(r.arm.state(), ArmState::Idle | ArmState::Stopped)
    });
    let t = monotonic_ns();
    rig.wait_state_after(t);
    assert_eq!(
        setpoints_in(rig.arm_log_since(restart_ns)),
        0,
        "setpoints before the new request"
    );
    let back = rig.next_id();
    let asked_ns = monotonic_ns();
    rig.send_accepted(MotionRequest {
        speed_m_s: 0.05,
        ..request(back, MotionKind::MoveTo, start_pose)
    });
    rig.wait_state("the new move to complete", |s| {
        s.completed_request_id == back && s.mode == ControllerMode::Holding as u32
    });
    assert!(
        setpoints_in(rig.arm_log_since(asked_ns)) > 0,
        "the new request moved nothing"
    );
}

// ---- (c) garbage and malformed frames -------------------------------------------------------

/// Random bytes without the serial sync byte, so every one of them is skipped as garbage.
fn garbage(seed: u64, n: usize) -> Vec<u8> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            loop {
                let b: u8 = rng.random();
                if b != proximity_serial::SYNC[0] {
                    break b;
                }
            }
        })
        .collect()
}

/// A serial frame with a valid CRC but an unknown status byte.
fn serial_frame_with_status(status: u8) -> [u8; proximity_serial::FRAME_LEN] {
    let mut f = proximity_serial::encode(&ProximityReading {
        sensor: 0,
        distance_m: FAR_M,
        status: SensorStatus::Ok,
        seq: 0,
    });
    f[5] = status;
    let crc = crc16_ccitt(&f[2..8]);
    f[8..10].copy_from_slice(&crc.to_le_bytes());
    f
}

#[test]
fn garbage_on_the_serial_sensor_line_is_counted_and_survived() {
    let _wd = Watchdog::arm(
        "garbage_on_the_serial_sensor_line_is_counted_and_survived",
        TEST_LIMIT,
    );
    let instance = instance_name("faults", "serial");
    let cell = open_cell(&instance, "faults-rig");
    let pty = PtyPair::open().expect("pseudo-terminal");
    let slave = pty.slave_path().to_owned();
    let node: ProximitySerialNode<PtyLink> = ProximitySerialNode::new(
        pty.into_master(),
        ProximitySerialConfig {
            sensor: 0,
            period_ns: SENSOR_PERIOD_NS,
        },
    )
    .expect("serial sensor");
    let arm = VirtualCanBus::open(&cell, "arm").expect("arm endpoint");
    let mut rig = Rig::new(cell, vec![node], arm, true);
    rig.sensors[0].set_distance(FAR_M);
    let mut opts = ControllerOptions::virtual_buses(&instance, 1);
    opts.sensor_serial = Some(slave);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let base = rig.wait_ready(1);

    // Garbage of every kind between good frames.
    let noise = garbage(7, 40);
    let fake_sync = [0xA5, 0x5A, 0x09, 0x01, 0x02];
    let good = proximity_serial::encode(&ProximityReading {
        sensor: 0,
        distance_m: FAR_M,
        status: SensorStatus::Ok,
        seq: 0,
    });
    let truncated = &good[..6];
    let bad_status = serial_frame_with_status(9);
    let mut queued = 0;
    for chunk in [&noise[..], &fake_sync[..], truncated, &bad_status[..]] {
        queued += rig.sensors[0].inject_garbage(chunk);
    }
    assert_eq!(queued, 40 + 5 + 6 + 10, "garbage fits the emulator's FIFO");
    rig.sensors[0].corrupt_next(3);
    // Skipped bytes: all 40 of noise, the 5 of the fake sync, the 6 of the truncated frame;
    // bad frames: 3 corrupt + 1 unknown status (the truncated one almost surely too).
    let want_garbage = base.stats.serial_garbage_bytes + 51;
    let want_malformed = base.stats.malformed_frames + 4;
    let counted = rig.wait_state("the garbage to be counted", |s| {
        s.stats.serial_garbage_bytes >= want_garbage && s.stats.malformed_frames >= want_malformed
    });
    // Good frames after the garbage are read.
    let frames = counted.sensors[0].frames;
    rig.wait_state("good frames after the garbage", |s| {
        s.sensors[0].frames > frames + 5
    });

    // The controller kept running and still works: an approach starts ...
    let id = rig.start_approach(0.1, 0b1);
    // ... survives more garbage mid-approach ...
    let g = rig.latest.expect("state").stats.serial_garbage_bytes;
    rig.sensors[0].inject_garbage(&garbage(8, 30));
    rig.sensors[0].corrupt_next(2);
    rig.wait_state("garbage mid-approach to be counted", |s| {
        s.stats.serial_garbage_bytes >= g + 30
    });
    let s = rig.latest.expect("state");
    assert_eq!(
        s.mode,
        ControllerMode::Approaching as u32,
        "garbage aborted the approach\n{}",
        rig.describe()
    );
    // ... and a real trip still aborts it.
    let (_, tripped_ns, _) = rig.trip_and_expect_abort(0, NEAR_M, id);
    assert_no_setpoint_after_stop(&mut rig, tripped_ns);
}

/// A proximity frame of sensor `sensor` (layout base 0x180, 2 sensors) with its data bytes
/// passed through `edit` and, if `fix_crc`, a recomputed CRC.
fn sensor_frame(
    sensor: u8,
    distance_m: f32,
    edit: impl FnOnce(&mut Vec<u8>),
    fix_crc: bool,
) -> CanFrame {
    let layout = ProximityCanLayout {
        base_id: 0x180,
        count: 2,
    };
    let good = layout
        .encode(&ProximityReading {
            sensor,
            distance_m,
            status: SensorStatus::Ok,
            seq: 1,
        })
        .expect("encode");
    let mut data = good.data().to_vec();
    edit(&mut data);
    if fix_crc && data.len() == 8 {
        let mut buf = [0u8; 9];
        buf[..2].copy_from_slice(&(good.id().raw() as u16).to_le_bytes());
        buf[2..].copy_from_slice(&data[..7]);
        data[7] = crc8_j1850(&buf);
    }
    CanFrame::new(good.id(), &data).expect("frame")
}

/// Sends every kind of malformed frame the controller can meet; returns how many it must count
/// at least.
fn inject_malformed_can(
    sensor_bus: &mut VirtualCanBus,
    arm_bus: &mut VirtualCanBus,
    raw: &iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, CanWireFrame, ()>,
) -> u64 {
    let mut frames = vec![
        // Bad CRC (distance bit flipped), claiming a near object.
        sensor_frame(0, NEAR_M, |d| d[0] ^= 0x01, false),
        sensor_frame(1, NEAR_M, |d| d[7] ^= 0xFF, false),
        // Wrong DLC.
        sensor_frame(0, FAR_M, |d| d.truncate(6), false),
        sensor_frame(1, FAR_M, |d| d.clear(), false),
        // Valid CRC, but the payload names another sensor than the id.
        sensor_frame(0, FAR_M, |d| d[4] = 1, true),
        // Valid CRC, unknown status byte.
        sensor_frame(1, FAR_M, |d| d[2] = 7, true),
    ];
    let mut count = frames.len() as u64;
    for f in frames.drain(..) {
        sensor_bus.transmit(&f).expect("inject sensor frame");
    }
    // Frames no CAN controller could put on a wire, written by a foreign process: DLC 12,
    // a remote frame, an error frame. The transport drops and counts them.
    let id = sensor_id(0).to_socketcan();
    for (can_id, len) in [(id, 12u8), (id | 0x4000_0000, 8), (id | 0x2000_0000, 8)] {
        raw.send_copy(CanWireFrame {
            tx_ns: monotonic_ns(),
            sender: 0x0bad_f00d,
            can_id,
            len,
            reserved: [0; 3],
            data: [0; 8],
        })
        .expect("inject wire frame");
        count += 1;
    }
    // On the arm bus: a STATUS with a bad CRC, a feedback rotation with no position.
    let layout = ArmCanLayout::default();
    let mut status = layout
        .status(ArmState::Streaming, 0, 0, 0)
        .expect("status")
        .data()
        .to_vec();
    status[7] ^= 0x55;
    let status = CanFrame::new(CanId::Standard(0x080 + arm_can::STATUS), &status).expect("frame");
    let rot =
        CanFrame::new(CanId::Standard(0x080 + arm_can::FEEDBACK_ROT), &[0; 8]).expect("frame");
    for f in [status, rot] {
        arm_bus.transmit(&f).expect("inject arm frame");
        count += 1;
    }
    count
}

#[test]
fn malformed_can_frames_are_counted_and_survived() {
    let _wd = Watchdog::arm("malformed_can_frames_are_counted_and_survived", TEST_LIMIT);
    let instance = instance_name("faults", "canbad");
    let cell = open_cell(&instance, "faults-rig");
    let mut bad_sensor = VirtualCanBus::open(&cell, "sensors").expect("injector endpoint");
    let mut bad_arm = VirtualCanBus::open(&cell, "arm").expect("injector endpoint");
    let raw = cell
        .publisher_at::<CanWireFrame>(&catalogue::VIRTUAL_CAN_BUS, Some("sensors"))
        .expect("raw wire publisher");
    let nodes = can_sensor_nodes(2, || {
        VirtualCanBus::open(&cell, "sensors").expect("sensor endpoint")
    });
    let arm = VirtualCanBus::open(&cell, "arm").expect("arm endpoint");
    let mut rig = Rig::new(cell, nodes, arm, true);
    for s in &mut rig.sensors {
        s.set_distance(FAR_M);
    }
    let opts = ControllerOptions::virtual_buses(&instance, 2);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let base = rig.wait_ready(0b11);
    assert_eq!(
        base.stats.malformed_frames, 0,
        "malformed frames counted in normal operation"
    );

    let n = inject_malformed_can(&mut bad_sensor, &mut bad_arm, &raw);
    // A state from an iteration that started after the last frame went out has drained them all.
    let sent_ns = monotonic_ns();
    let after = rig.wait_state_after(sent_ns);
    assert!(
        after.stats.malformed_frames >= n,
        "{n} malformed frames sent, {} counted\n{}",
        after.stats.malformed_frames,
        rig.describe()
    );
    assert_eq!(after.mode, ControllerMode::Holding as u32);
    // Readings are the good frames' (a corrupt frame's "near" never lands).
    for i in 0..2 {
        assert!(
            (after.sensors[i].distance_m - FAR_M).abs() < 1e-3,
            "sensor {i} reads {} after malformed frames",
            after.sensors[i].distance_m
        );
    }
    let frames = after.sensors[0].frames;
    rig.wait_state("good frames after the malformed ones", |s| {
        s.sensors[0].frames > frames + 5 && s.sensors[1].frames > 5
    });

    // An approach still starts, survives another round mid-approach ...
    let id = rig.start_approach(0.1, 0b11);
    let counted = rig.latest.expect("state").stats.malformed_frames;
    let m = inject_malformed_can(&mut bad_sensor, &mut bad_arm, &raw);
    let sent_ns = monotonic_ns();
    let s = rig.wait_state_after(sent_ns);
    assert!(
        s.stats.malformed_frames >= counted + m,
        "{}",
        rig.describe()
    );
    assert_eq!(
        s.mode,
        ControllerMode::Approaching as u32,
        "malformed frames aborted the approach\n{}",
        rig.describe()
    );
    // ... and a real trip of sensor 1 aborts it.
    let (_, tripped_ns, _) = rig.trip_and_expect_abort(1, NEAR_M, id);
    assert_no_setpoint_after_stop(&mut rig, tripped_ns);
}

// ---- (d) silent sensor ----------------------------------------------------------------------

#[test]
fn a_silent_watched_sensor_trips_the_approach() {
    let _wd = Watchdog::arm("a_silent_watched_sensor_trips_the_approach", TEST_LIMIT);
    let (mut rig, opts) = virtual_rig("silent", 2, true);
    for s in &mut rig.sensors {
        s.set_distance(FAR_M);
    }
    rig.controller = Some(ControllerProcess::spawn(&opts));
    rig.wait_ready(0b11);
    let timeout_ns = (opts.timeouts.sensor_ms * 1e6) as u64;

    // Watching sensor 0 only: sensor 1 falling silent does not matter ...
    let id = rig.start_approach(0.1, 0b01);
    rig.sensors[1].set_silent(true);
    let s = rig.wait_state(
        "sensor 1 silent past its timeout (controller's clock)",
        |s| s.stamp.tov_ns > s.sensors[1].received_ns + 2 * timeout_ns,
    );
    assert_eq!(
        s.mode,
        ControllerMode::Approaching as u32,
        "an unwatched silent sensor aborted the approach\n{}",
        rig.describe()
    );
    assert_eq!(s.active_request_id, id);
    assert!(rig.abort_events.is_empty(), "{}", rig.describe());

    // ... sensor 0 falling silent does.
    let silenced_ns = monotonic_ns();
    rig.sensors[0].set_silent(true);
    let abort = rig.wait_abort("the silent sensor to abort the approach", |a| {
        a.request_id == id
    });
    assert_eq!(
        AbortCause::from_raw(abort.cause),
        Some(AbortCause::SensorSilent),
        "{abort:?}\n{}",
        rig.describe()
    );
    assert_eq!(abort.sensor, 0, "{abort:?}");
    assert_stop_in_same_iteration(&abort);
    rig.wait_until("the quick-stop at the arm", |r| {
        first_quick_stop(r.arm_log_since(silenced_ns)).is_some()
    });
    let (_, reason) = first_quick_stop(rig.arm_log_since(silenced_ns)).expect("quick-stop");
    assert_eq!(reason, StopReason::SensorFault as u8);
    assert_no_setpoint_after_stop(&mut rig, silenced_ns);
    let s = rig.latest.expect("state");
    assert!(
        abort.detected_ns > s.sensors[0].received_ns + timeout_ns,
        "tripped before the sensor timeout ran out: {abort:?}, last frame {}",
        s.sensors[0].received_ns
    );
    assert_eq!(s.mode, ControllerMode::Aborted as u32);
    // By the controller's own clock: it never approached with sensor 0 silent past its
    // timeout (the first iteration past it aborted), whatever the scheduling.
    for st in rig
        .history
        .iter()
        .filter(|st| st.mode == ControllerMode::Approaching as u32)
    {
        let age = st.stamp.tov_ns.saturating_sub(st.sensors[0].received_ns);
        assert!(
            age <= timeout_ns,
            "still approaching with watched sensor 0 silent for {age} ns: {}",
            describe_state(st)
        );
    }

    // After the reset, a new approach watching the silent sensor is refused.
    rig.wait_arm_still();
    rig.wait_state_after(monotonic_ns());
    let reset = rig.next_id();
    rig.send_accepted(request(reset, MotionKind::Reset, s.measured_tcp));
    let again = rig.next_id();
    let from = rig.latest.expect("state").measured_tcp;
    let reason = rig.send_refused(approach_request(again, offset_z(from, -0.05), 0b01));
    assert!(reason.contains("sensor 0 is silent"), "{reason:?}");
}

// ---- (e) refused requests -------------------------------------------------------------------

#[test]
fn malformed_and_out_of_workspace_requests_are_refused_and_move_nothing() {
    let _wd = Watchdog::arm(
        "malformed_and_out_of_workspace_requests_are_refused_and_move_nothing",
        TEST_LIMIT,
    );
    let (mut rig, opts) = virtual_rig("refuse", 1, true);
    rig.sensors[0].set_distance(FAR_M);
    rig.set_heartbeats(false);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let ready = rig.wait_ready(1);
    let here = ready.measured_tcp;
    let initial_arm_pose = rig.arm.tcp_pose();
    let near = offset_z(here, -0.05);

    // No supervisor, no motion.
    let id = rig.next_id();
    let reason = rig.send_refused(request(id, MotionKind::MoveTo, near));
    assert!(reason.contains("no supervisor heartbeat"), "{reason:?}");
    rig.set_heartbeats(true);
    rig.wait_state("the heartbeat to be seen", |s| {
        s.supervisor_heartbeat_ns != 0
    });

    // Request id 0 is reserved (the state cannot name it by id: match the reason).
    rig.send(request(0, MotionKind::MoveTo, near));
    let s = rig.wait_state("request id 0 to be refused", |s| {
        s.refusal.as_str().contains("request id 0")
    });
    assert_eq!(s.active_request_id, 0, "request id 0 was taken up");

    let bad = |f: &dyn Fn(&mut MotionRequest)| {
        let mut r = request(0, MotionKind::MoveTo, near);
        f(&mut r);
        r
    };
    let nan = f64::NAN;
    let cases: Vec<(&str, MotionRequest, &str)> = vec![
        (
            "unknown kind",
            bad(&|r| r.kind = 99),
            "unknown motion kind 99",
        ),
        ("kind 0", bad(&|r| r.kind = 0), "unknown motion kind 0"),
        (
            "NaN x",
            bad(&|r| r.target.translation_m[0] = nan),
            "not finite",
        ),
        (
            "infinite y",
            bad(&|r| r.target.translation_m[1] = f64::INFINITY),
            "not finite",
        ),
        (
            "non-unit quaternion",
            bad(&|r| r.target.rotation_xyzw = [0.0, 0.0, 0.0, 2.0]),
            "unit quaternion",
        ),
        (
            "zero quaternion",
            bad(&|r| r.target.rotation_xyzw = [0.0; 4]),
            "unit quaternion",
        ),
        (
            "x beyond the workspace",
            bad(&|r| r.target.translation_m[0] = 1.5),
            "x = 1500.0 mm is outside the workspace",
        ),
        (
            "z under the table",
            bad(&|r| r.target.translation_m[2] = -0.2),
            "z = -200.0 mm is outside the workspace",
        ),
        (
            "too fast",
            bad(&|r| r.speed_m_s = 10.0),
            "exceeds the limit",
        ),
        (
            "negative speed",
            bad(&|r| r.speed_m_s = -0.1),
            "is not a speed",
        ),
        ("NaN speed", bad(&|r| r.speed_m_s = nan), "is not a speed"),
        (
            "approach watching nothing",
            bad(&|r| {
                *r = approach_request(0, near, 0);
            }),
            "at least one sensor",
        ),
        (
            "approach watching an unconfigured sensor",
            bad(&|r| {
                *r = approach_request(0, near, 0b10);
            }),
            "beyond the 1 configured",
        ),
        (
            "approach trip beyond the sensor range",
            bad(&|r| {
                *r = approach_request(0, near, 1);
                r.trip_distance_m = 0.5;
            }),
            "trip distance",
        ),
        (
            "approach with NaN trip distance",
            bad(&|r| {
                *r = approach_request(0, near, 1);
                r.trip_distance_m = nan;
            }),
            "trip distance",
        ),
        (
            "approach faster than the approach limit",
            bad(&|r| {
                *r = approach_request(0, near, 1);
                r.speed_m_s = 0.1;
            }),
            "exceeds the limit",
        ),
        (
            "approach out of the workspace",
            bad(&|r| {
                *r = approach_request(0, near, 1);
                r.target.translation_m[1] = -2.0;
            }),
            "outside the workspace",
        ),
    ];
    for (what, mut req, want) in cases {
        let id = rig.next_id();
        req.request_id = id;
        req.stamp.seq = id;
        // Stamped now: built long before, it would be refused as stale.
        req.stamp.tov_ns = monotonic_ns();
        let reason = rig.send_refused(req);
        assert!(
            reason.contains(want),
            "{what}: refused with {reason:?}, expected it to say {want:?}"
        );
        let s = rig.latest.expect("state");
        assert_eq!(
            s.mode,
            ControllerMode::Holding as u32,
            "{what}: a refusal changed the mode\n{}",
            rig.describe()
        );
    }

    // Nothing moved: the arm got the start-up halt and nothing else.
    rig.wait_iterations(20);
    let log: Vec<ArmCommand> = rig.arm.bus().log().iter().map(|(_, c)| *c).collect();
    assert!(
        log.iter().all(|c| matches!(
            c,
            ArmCommand::Control {
                command: ControlCommand::Halt,
                ..
            }
        )),
        "refused requests reached the arm: {log:?}"
    );
    assert_eq!(rig.arm.counters().setpoints_applied, 0);
    assert_eq!(rig.arm.counters().setpoints_ignored, 0);
    assert_eq!(rig.arm.state(), ArmState::Idle);
    assert_eq!(rig.arm.tcp_pose(), initial_arm_pose, "the arm moved");
    let s = rig.latest.expect("state");
    assert_eq!(s.commanded_speed_m_s, 0.0);

    // Refusals latch nothing: a good request right after is carried out.
    let id = rig.next_id();
    let moved_from = rig.arm.tcp_pose();
    rig.send_accepted(MotionRequest {
        speed_m_s: 0.05,
        ..request(id, MotionKind::MoveTo, near)
    });
    rig.wait_state("the good move to complete", |s| {
        s.completed_request_id == id && s.mode == ControllerMode::Holding as u32
    });
    assert!(rig.arm.counters().setpoints_applied > 0);
    assert_ne!(
        rig.arm.tcp_pose(),
        moved_from,
        "the good move did not move the arm"
    );
}

// ---- regressions ------------------------------------------------------------------------------

/// Regression: `CanId::from_socketcan` (drivers/src/can/frame.rs) used to decode a `can_id` with
/// CAN_ERR_FLAG (bit 29) *and* the extended flag (bit 31) as the extended data frame
/// `id & 0x1FFF_FFFF`, so the virtual bus delivered an error frame written by a foreign process
/// as data, where Linux never delivers it (`an_error_frame_with_the_extended_flag_never_
/// reaches_a_socket` in hil.rs). Found by this suite, fixed in d4d0b16.
#[test]
fn virtual_bus_drops_an_error_frame_with_the_extended_flag() {
    let _wd = Watchdog::arm(
        "virtual_bus_drops_an_error_frame_with_the_extended_flag",
        TEST_LIMIT,
    );
    let instance = instance_name("faults", "errframe");
    let cell = open_cell(&instance, "faults-errframe");
    let mut rx = VirtualCanBus::open(&cell, "bus").expect("endpoint");
    let raw = cell
        .publisher_at::<CanWireFrame>(&catalogue::VIRTUAL_CAN_BUS, Some("bus"))
        .expect("raw wire publisher");
    // Both through one publisher: iceoryx2 keeps one publisher's samples in order, so the
    // marker arriving first proves the error frame was not delivered.
    for (can_id, data) in [(0xA000_0123, [0xEE; 8]), (0x321, [1; 8])] {
        raw.send_copy(CanWireFrame {
            tx_ns: monotonic_ns(),
            sender: 0x0bad_f00d,
            can_id,
            len: 1,
            reserved: [0; 3],
            data,
        })
        .expect("inject");
    }
    let marker = CanFrame::new(CanId::Standard(0x321), &[1]).expect("frame");
    let end = monotonic_ns() + DEADLINE.as_nanos() as u64;
    let got = loop {
        if let Some(f) = rx.receive().expect("receive") {
            break f;
        }
        assert!(monotonic_ns() < end, "nothing received");
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(
        got, marker,
        "an error frame (CAN_ERR_FLAG | CAN_EFF_FLAG) was delivered as data: {got:?}"
    );
    assert_eq!(rx.malformed_frames(), 1, "the error frame was not counted");
}

// ---- (d) one trusted writer, and a Stop is never lost ----------------------------------------

/// The controller's newest state once it has read `n` requests in all.
fn wait_requests_read(rig: &mut VirtualRig, n: u64) -> ControllerState {
    rig.wait_state("the controller to read every request sent", |s| {
        s.stats.requests_received >= n
    })
}

/// Sends `req` and waits for the controller to refuse it (by its id), whatever it did with
/// that id before; returns the refusing state.
fn send_and_wait_refusal(rig: &mut VirtualRig, req: MotionRequest) -> ControllerState {
    let id = req.request_id;
    rig.send(req);
    rig.wait_state("the controller to refuse the request", |s| {
        s.refused_request_id == id
    })
}

/// A full request queue: the sender is told (the send fails) and nothing queued is evicted.
/// The controller is frozen (SIGSTOP) while a slow move runs; a Stop goes in first, then
/// valid moves until the queue is full — the next send fails at the sender. Thawed, the
/// controller acts on the Stop (under the old newest-wins queue the flood evicted it and the
/// move went on). Then the other order: a full queue, a Stop that fails at the sender, is
/// sent again once the controller reads, and is acted on.
#[test]
fn a_flood_of_requests_fails_at_the_sender_and_never_evicts_a_stop() {
    let _wd = Watchdog::arm(
        "a_flood_of_requests_fails_at_the_sender_and_never_evicts_a_stop",
        TEST_LIMIT,
    );
    let (mut rig, opts) = virtual_rig("flood", 1, true);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let ready = rig.wait_ready(1);
    let start = ready.measured_tcp;
    let controller_pid = rig.controller.as_ref().expect("controller").pid();
    let depth = catalogue::MOTION_REQUESTS.subscriber_buffer;
    let flood_move = |id| MotionRequest {
        speed_m_s: 0.01,
        ..request(id, MotionKind::MoveTo, offset_z(start, -0.05))
    };

    // A slow move (0.2 m at 10 mm/s) that the Stop must cut short.
    let slow = rig.next_id();
    let mut far = start;
    far.translation_m[0] += 0.2;
    rig.send_accepted(MotionRequest {
        speed_m_s: 0.01,
        ..request(slow, MotionKind::MoveTo, far)
    });
    rig.wait_state("the slow move to run", |s| {
        s.active_request_id == slow && s.mode == ControllerMode::Moving as u32
    });

    // Phase 1: the Stop first, then a flood.
    let paused = Paused::stop(controller_pid);
    let stop = rig.next_id();
    assert_eq!(
        rig.try_send(request(stop, MotionKind::Stop, Pose::IDENTITY)),
        Ok(1)
    );
    let mut flood = Vec::new();
    let failed = loop {
        let id = rig.next_id();
        match rig.try_send(flood_move(id)) {
            Ok(1) => flood.push(id),
            Err(iceoryx2::port::SendError::UnableToDeliver) => break id,
            other => panic!("flood request {id}: {other:?}"),
        }
        assert!(flood.len() < 4 * depth, "the queue never filled up");
    };
    assert_eq!(
        flood.len() + 1,
        depth,
        "the queue held the Stop and {} moves before a send failed (its depth is {depth})",
        flood.len()
    );
    paused.resume();
    let s = rig.wait_state("the Stop to be acted on", |s| {
        s.active_request_id == stop && s.mode == ControllerMode::Holding as u32
    });
    assert_eq!(
        s.refused_request_id,
        *flood.last().expect("flood"),
        "the flood after the Stop was refused\n{}",
        rig.describe()
    );
    assert_eq!(
        RefusalCode::from_raw(s.refusal_code),
        Some(RefusalCode::Busy)
    );
    assert!(
        rig.history
            .iter()
            .all(|s| !flood.contains(&s.active_request_id)),
        "a flooded move was taken up\n{}",
        rig.describe()
    );
    // Held where it braked (still streaming the held pose).
    rig.wait_until("the arm to stand still", |r| r.arm.tcp_speed_m_s() < 1e-9);
    let x = rig.arm.tcp_pose().translation_m[0];
    assert!(
        x < far.translation_m[0] - 0.1,
        "the slow move was not cut short: the arm is at x = {x:.3} m, its target {:.3} m",
        far.translation_m[0]
    );

    // Phase 2: a full queue, then a Stop that fails at the sender and is sent again.
    let paused = Paused::stop(controller_pid);
    let mut flood2 = Vec::new();
    for _ in 0..depth {
        let id = rig.next_id();
        assert_eq!(rig.try_send(flood_move(id)), Ok(1), "flood request {id}");
        flood2.push(id);
    }
    let stop2 = rig.next_id();
    let stop2_req = request(stop2, MotionKind::Stop, Pose::IDENTITY);
    assert_eq!(
        rig.try_send(stop2_req),
        Err(iceoryx2::port::SendError::UnableToDeliver),
        "a Stop sent to a full queue must fail at the sender, not evict a request"
    );
    paused.resume();
    let mut attempts = 1;
    let end = monotonic_ns() + DEADLINE.as_nanos() as u64;
    while rig.try_send(stop2_req) != Ok(1) {
        attempts += 1;
        assert!(monotonic_ns() < end, "the Stop was never delivered");
        rig.pump();
    }
    let s = rig.wait_state("the second Stop to be acted on", |s| {
        s.active_request_id == stop2 && s.mode == ControllerMode::Holding as u32
    });
    assert_eq!(s.refused_request_id, *flood2.last().expect("flood"));

    // The controller's account: every delivered request read, and the one send that failed
    // (phase 1's, never sent again) is a gap in the numbering it counted as lost. The
    // second Stop, sent again with its own number, is not.
    let delivered = 1 + 1 + flood.len() + flood2.len() + 1;
    let s = wait_requests_read(&mut rig, delivered as u64);
    assert_eq!(s.stats.requests_received, delivered as u64);
    assert_eq!(
        s.stats.requests_lost, 1,
        "request {failed} was the one lost"
    );
    assert_eq!(s.stats.requests_not_admitted, 0);
    println!(
        "queue of {depth}: phase 1 Stop + {} moves queued, request {failed} failed at the \
         sender; phase 2 Stop delivered at attempt {attempts}; controller: {} read, {} lost",
        flood.len(),
        s.stats.requests_received,
        s.stats.requests_lost
    );
}

/// Set in the environment of the re-executed test binary: the instance on which it plays a
/// supervisor that only beats its heartbeat.
const HEARTBEAT_CHILD_ENV: &str = "MARKCELL_FAULTS_HEARTBEAT_CHILD";
const HEARTBEAT_CHILD_TEST: &str = "heartbeat_child_process";
/// Set in the environment of the re-executed test binary: the instance on which it tries
/// to open a second supervisor link.
const SECOND_SUPERVISOR_ENV: &str = "MARKCELL_FAULTS_SECOND_SUPERVISOR";
const SECOND_SUPERVISOR_TEST: &str = "second_supervisor_process";

/// Not a test on its own: with [`HEARTBEAT_CHILD_ENV`] set, publishes supervisor heartbeats
/// (and nothing else) until killed.
#[test]
fn heartbeat_child_process() {
    let Ok(instance) = std::env::var(HEARTBEAT_CHILD_ENV) else {
        return;
    };
    let cell = open_cell(&instance, "faults-heartbeat");
    let heartbeats = cell
        .publisher::<shm_schema::Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
        .expect("child: heartbeat publisher");
    let end = monotonic_ns() + 300_000_000_000;
    let mut seq = 0;
    while monotonic_ns() < end {
        seq += 1;
        heartbeats
            .send_copy(supervisor_heartbeat(seq))
            .expect("child: heartbeat");
        std::thread::sleep(Duration::from_nanos(HEARTBEAT_PERIOD_NS));
    }
    std::process::exit(3);
}

/// Not a test on its own: with [`SECOND_SUPERVISOR_ENV`] set, opens a supervisor link on
/// that instance and prints `REFUSED: <error>` (exit 0) or `OPENED` (exit 1).
#[test]
fn second_supervisor_process() {
    let Ok(instance) = std::env::var(SECOND_SUPERVISOR_ENV) else {
        return;
    };
    match supervisor::link::SupervisorLink::open(&instance) {
        Ok(_) => {
            println!("OPENED");
            std::process::exit(1);
        }
        Err(e) => {
            println!("REFUSED: {e:#}");
            std::process::exit(0);
        }
    }
}

/// Re-executes this test binary as `test` with `env=instance`.
fn child_test(test: &str, env: &str, instance: &str) -> Command {
    let exe = std::env::current_exe().expect("test binary path");
    let mut cmd = Command::new(exe);
    cmd.args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(env, instance)
        .stdin(Stdio::null())
        .stderr(Stdio::inherit());
    die_with_parent(&mut cmd);
    cmd
}

/// A second supervisor on the instance (a real process opening `SupervisorLink`) and a
/// second `cell-controller` are refused at start, each told which process holds the port;
/// the first controller goes on unharmed.
#[test]
fn a_second_supervisor_or_controller_is_refused_naming_the_holder() {
    let _wd = Watchdog::arm(
        "a_second_supervisor_or_controller_is_refused_naming_the_holder",
        TEST_LIMIT,
    );
    let (mut rig, opts) = virtual_rig("second", 1, true);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    rig.wait_ready(1);
    // The rig becomes the writer of requests.
    let id = rig.next_id();
    rig.send_accepted(request(id, MotionKind::Stop, Pose::IDENTITY));
    let rig_pid = std::process::id();

    let out = child_test(
        SECOND_SUPERVISOR_TEST,
        SECOND_SUPERVISOR_ENV,
        &opts.instance,
    )
    .stdout(Stdio::piped())
    .output()
    .expect("run the second supervisor");
    let text = String::from_utf8_lossy(&out.stdout);
    // The test harness prints its own words before the child's on the same line.
    let line = text
        .lines()
        .find_map(|l| {
            l.find("REFUSED")
                .or_else(|| l.find("OPENED"))
                .map(|at| &l[at..])
        })
        .unwrap_or_else(|| panic!("the second supervisor said nothing useful: {text}"));
    assert!(
        out.status.success(),
        "the second supervisor was not refused: {line}"
    );
    for want in [
        "controller/requests",
        &format!("process {rig_pid}"),
        "\"faults-rig\"",
    ] {
        assert!(line.contains(want), "{line:?} does not say {want:?}");
    }
    println!("second supervisor: {line}");

    let first_pid = rig.controller.as_ref().expect("controller").pid();
    let mut second = ControllerProcess::spawn(&opts);
    let end = monotonic_ns() + DEADLINE.as_nanos() as u64;
    let status = loop {
        if let Some(status) = second.exited() {
            break status;
        }
        assert!(monotonic_ns() < end, "the second controller kept running");
        rig.pump();
        std::thread::sleep(Duration::from_millis(5));
    };
    assert!(
        !status.success(),
        "the second controller exited with {status}"
    );
    let log = second.stderr();
    for want in [
        "controller/requests",
        &format!("process {first_pid}"),
        "cell-controller",
    ] {
        assert!(
            log.contains(want),
            "its error does not say {want:?}:\n{log}"
        );
    }
    println!(
        "second controller: {}",
        log.lines()
            .find(|l| l.contains("controller/requests"))
            .unwrap_or_default()
    );

    // The first controller is unharmed and still takes the rig's requests.
    let t = monotonic_ns();
    rig.wait_state_after(t);
    let id = rig.next_id();
    rig.send_accepted(request(id, MotionKind::Reset, Pose::IDENTITY));
}

/// Requests the controller must not take, and that move nothing: one whose stamp is older
/// than `safety.max_request_age_ms`, one stamped in the future, one whose id does not
/// increase; and, across processes, a request from this process while the supervisor
/// heartbeat comes from another one.
#[test]
fn stale_reused_and_untrusted_requests_are_refused_and_move_nothing() {
    let _wd = Watchdog::arm(
        "stale_reused_and_untrusted_requests_are_refused_and_move_nothing",
        TEST_LIMIT,
    );
    let (mut rig, opts) = virtual_rig("trust", 1, true);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let ready = rig.wait_ready(1);
    let near = offset_z(ready.measured_tcp, -0.05);
    let max_age_ns = (opts.timeouts.max_request_age_ms * 1e6) as u64;
    let setpoints = |rig: &VirtualRig| rig.arm.counters().setpoints_applied;

    // Stale: asked long ago.
    let id = rig.next_id();
    let mut old = request(id, MotionKind::MoveTo, near);
    old.stamp.tov_ns = monotonic_ns() - 5 * max_age_ns;
    let s = send_and_wait_refusal(&mut rig, old);
    assert_eq!(
        RefusalCode::from_raw(s.refusal_code),
        Some(RefusalCode::Stale),
        "{}",
        describe_state(&s)
    );
    assert!(s.refusal.as_str().contains("old"), "{:?}", s.refusal);
    // From the future (one clock on the host: nobody honest stamps ahead of it).
    let id = rig.next_id();
    let mut ahead = request(id, MotionKind::MoveTo, near);
    ahead.stamp.tov_ns = monotonic_ns() + 5 * max_age_ns;
    let s = send_and_wait_refusal(&mut rig, ahead);
    assert_eq!(
        RefusalCode::from_raw(s.refusal_code),
        Some(RefusalCode::Stale)
    );

    // Ids must increase: a good request, then its id again, then a smaller one.
    let good = rig.next_id();
    rig.send_accepted(request(good, MotionKind::Reset, Pose::IDENTITY));
    for reused in [good, good - 1] {
        let s = send_and_wait_refusal(&mut rig, request(reused, MotionKind::MoveTo, near));
        assert_eq!(
            RefusalCode::from_raw(s.refusal_code),
            Some(RefusalCode::IdNotIncreasing),
            "id {reused}: {}",
            describe_state(&s)
        );
        // The state reports the refusal under that id; the next request must not reuse it.
        assert!(
            s.refusal.as_str().contains("does not increase"),
            "{:?}",
            s.refusal
        );
    }
    let t = monotonic_ns();
    let s = rig.wait_state_after(t);
    assert_eq!(s.mode, ControllerMode::Holding as u32);
    assert_eq!(setpoints(&rig), 0, "a refused request moved the arm");
    assert_eq!(s.stats.requests_not_admitted, 4, "{}", describe_state(&s));

    // Another process takes over the heartbeat: this one's requests are refused.
    rig.release_heartbeat();
    let mut child = child_test(HEARTBEAT_CHILD_TEST, HEARTBEAT_CHILD_ENV, &opts.instance)
        .stdout(Stdio::null())
        .spawn()
        .expect("start the heartbeat child");
    let child_pid = child.id();
    // Wait for a heartbeat the rig did not send (the child's, newer than the rig's last).
    let rig_last = rig.last_heartbeat_ns;
    rig.wait_state("the child's heartbeat to be followed", |s| {
        s.supervisor_heartbeat_ns > rig_last + 2 * HEARTBEAT_PERIOD_NS
    });
    let id = rig.next_id();
    let s = send_and_wait_refusal(&mut rig, request(id, MotionKind::MoveTo, near));
    assert_eq!(
        RefusalCode::from_raw(s.refusal_code),
        Some(RefusalCode::UntrustedSender),
        "{}",
        describe_state(&s)
    );
    let reason = s.refusal.as_str();
    assert!(
        reason.contains(&format!("process {}", std::process::id()))
            && reason.contains(&format!("process {child_pid}")),
        "the refusal names neither process: {reason:?}"
    );
    // A Reset from the stranger is refused too (only a Stop is taken from anyone).
    let id = rig.next_id();
    let s = send_and_wait_refusal(&mut rig, request(id, MotionKind::Reset, Pose::IDENTITY));
    assert_eq!(
        RefusalCode::from_raw(s.refusal_code),
        Some(RefusalCode::UntrustedSender)
    );
    rig.wait_iterations(20);
    let s = rig.latest.expect("state");
    assert_eq!(s.mode, ControllerMode::Holding as u32, "{}", rig.describe());
    assert_eq!(setpoints(&rig), 0, "an untrusted request moved the arm");
    let log: Vec<ArmCommand> = rig.arm.bus().log().iter().map(|(_, c)| *c).collect();
    assert!(
        log.iter().all(|c| matches!(
            c,
            ArmCommand::Control {
                command: ControlCommand::Halt,
                ..
            }
        )),
        "refused requests reached the arm: {log:?}"
    );
    let _ = child.kill();
    let _ = child.wait();
}

/// The supervisor heartbeat's newest-wins buffer (8 deep) overflows while the controller is
/// frozen: iceoryx2 drops the oldest silently, the controller counts the gap.
#[test]
fn heartbeats_dropped_by_a_full_buffer_are_counted() {
    let _wd = Watchdog::arm(
        "heartbeats_dropped_by_a_full_buffer_are_counted",
        TEST_LIMIT,
    );
    let (mut rig, opts) = virtual_rig("hblost", 1, true);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    rig.wait_ready(1);
    let before = rig.latest.expect("state").stats.heartbeats_lost;
    let pid = rig.controller.as_ref().expect("controller").pid();
    let paused = Paused::stop(pid);
    let from = rig.heartbeats_sent;
    let sent = 20;
    rig.wait_until("20 heartbeats sent to the frozen controller", |r| {
        r.heartbeats_sent >= from + sent
    });
    paused.resume();
    let buffer = catalogue::SUPERVISOR_HEARTBEAT.subscriber_buffer as u64;
    let s = rig.wait_state("the controller to count the heartbeats it lost", |s| {
        s.stats.heartbeats_lost >= before + sent - buffer
    });
    assert_eq!(s.mode, ControllerMode::Holding as u32);
    println!(
        "{sent} heartbeats sent while frozen, buffer {buffer}: {} counted lost",
        s.stats.heartbeats_lost - before
    );
}

/// `SupervisorLink::stop` on a controller that does not read: the Stop is retried, then
/// escalated — the heartbeat is halted and the error says so — and the controller, once it
/// runs again, loses the supervisor (which stops any motion: see the first test).
#[test]
fn a_stop_that_cannot_be_delivered_is_escalated_by_halting_the_heartbeat() {
    use supervisor::link::{SupervisorLink, WaitError};
    let _wd = Watchdog::arm(
        "a_stop_that_cannot_be_delivered_is_escalated_by_halting_the_heartbeat",
        TEST_LIMIT,
    );
    // The link is the supervisor (heartbeat and requests); the rig is sensor and arm.
    let (mut rig, opts) = virtual_rig("escalate", 1, false);
    rig.controller = Some(ControllerProcess::spawn(&opts));
    let mut link = SupervisorLink::open(&opts.instance).expect("supervisor link");
    rig.wait_until("the controller to come up with the link's heartbeat", |r| {
        link.tick().expect("link tick");
        r.latest.is_some_and(|s| controller_ready(&s, 1, true))
    });
    let pid = rig.controller.as_ref().expect("controller").pid();
    let paused = Paused::stop(pid);
    let depth = catalogue::MOTION_REQUESTS.subscriber_buffer;
    for i in 0..depth {
        link.stop()
            .unwrap_or_else(|e| panic!("Stop {i} into a queue with room: {e}"));
    }
    let err = link
        .stop()
        .expect_err("a Stop into a full queue of a frozen controller");
    let WaitError::StopUndelivered(text) = &err else {
        panic!("not a StopUndelivered: {err:?}");
    };
    for want in ["controller/requests", "stayed full", "heartbeat is stopped"] {
        assert!(text.contains(want), "{text:?} does not say {want:?}");
    }
    // Every attempt of the last Stop failed, and the link counted each.
    assert!(link.requests_undelivered >= 1);
    paused.resume();
    let s = rig.wait_state("the controller to lose the halted supervisor", |s| {
        s.mode == ControllerMode::SupervisorLost as u32
    });
    assert_eq!(
        s.stats.requests_received,
        depth as u64,
        "{}",
        describe_state(&s)
    );
    println!("escalated: {text}");
}
