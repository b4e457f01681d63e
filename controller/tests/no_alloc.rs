//! The hard loop never reaches the system allocator once it runs.
//!
//! The real loop, over the real transports (shared-memory virtual CAN for sensors and arm,
//! iceoryx2 ports for the supervisor), runs thousands of iterations with traffic on every
//! input — sensor frames, arm feedback, heartbeats, motion requests, a refused request, an
//! approach aborted by a proximity trip, a reset, and Gripper requests executed by the
//! Modbus RTU gripper (the emulator on a pseudo-terminal, stepped in the same thread) —
//! inside a `CyclicSection`, with `RtAllocator` installed. Any allocation that reaches the system heap is counted, and the
//! count must be zero. (iceoryx2's per-sample handle is served from the allocator's
//! pre-allocated pool: see `controller::rt_alloc`.)

use controller::clock::{Clock, MonotonicClock};
use controller::config::{ControllerConfig, WaitStrategy};
use controller::hard_loop::{ControllerPorts, HardLoop, SensorInputs};
use controller::rt_alloc::{self, CyclicSection, RtAllocator};
use drivers::can::{CanBus, VirtualCanBus};
use drivers::emulator::gripper::{GripperEmulator, GripperEmulatorConfig};
use drivers::protocol::arm_can::{ArmCanLayout, ArmState};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use drivers::protocol::proximity_can::ProximityCanLayout;
use drivers::serial::{PtyLink, PtyPair};
use shm_schema::{
    CellBus, ControllerMode, ControllerState, GripperRequestState, Heartbeat, MotionKind,
    MotionRequest, Pose, Stamp, catalogue,
};

#[global_allocator]
static ALLOC: RtAllocator = RtAllocator;

fn pose(z: f64) -> Pose {
    Pose {
        translation_m: [0.4, 0.0, z],
        rotation_xyzw: [1.0, 0.0, 0.0, 0.0],
    }
}

#[test]
fn the_loop_allocates_nothing_from_the_system_heap() {
    let instance = format!("noalloc{}", std::process::id());
    let cell = CellBus::open(&instance, "noalloc").unwrap();
    let mut file = ControllerConfig::default();
    file.bus.instance = instance.clone();
    file.sensors.count = 2;
    file.loop_.wait = WaitStrategy::Sleep;
    let pty = PtyPair::open().unwrap();
    file.gripper.serial_port = pty.slave_path().to_owned();
    let cfg = file.resolve().unwrap();
    let clock = MonotonicClock;
    let (gripper_device_end, gripper_line) = pty.into_links();
    // Jaws and activation 100x faster than real: a Gripper request takes milliseconds.
    let mut gripper = GripperEmulator::new(
        gripper_device_end,
        GripperEmulatorConfig {
            time_scale: 100.0,
            ..GripperEmulatorConfig::default()
        },
    )
    .unwrap();

    let sensors_bus = VirtualCanBus::open(&cell, "sens").unwrap();
    let arm_bus = VirtualCanBus::open(&cell, "arm").unwrap();
    let mut sensor_node = VirtualCanBus::open(&cell, "sens").unwrap();
    let mut arm_node = VirtualCanBus::open(&cell, "arm").unwrap();
    let ports = ControllerPorts::open(&cell).unwrap();
    let requests = cell
        .publisher::<MotionRequest>(&catalogue::MOTION_REQUESTS)
        .unwrap();
    let heartbeats = cell
        .publisher::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
        .unwrap();
    let state = cell
        .subscriber::<ControllerState>(&catalogue::CONTROLLER_STATE)
        .unwrap();
    let aborts = cell
        .subscriber::<shm_schema::AbortEvent>(&catalogue::ABORT_EVENTS)
        .unwrap();

    let mut hard_loop: HardLoop<VirtualCanBus, PtyLink> = HardLoop::new(
        cfg,
        SensorInputs {
            can: Some(sensors_bus),
            serial: None,
        },
        Some(arm_bus),
        Some(gripper_line),
        ports,
        0,
        clock.now_ns(),
    )
    .unwrap();

    let proximity = ProximityCanLayout {
        base_id: 0x180,
        count: 2,
    };
    let arm = ArmCanLayout::default();
    let object_width = std::cell::Cell::new(None::<f32>);
    let mut seq = 0u8;
    let mut distance = 0.5f32;
    let mut request_id = 0u64;
    let mut send_request = |kind: MotionKind, target: Pose, watched: u32, jaw_m: f64| {
        request_id += 1;
        requests
            .send_copy(MotionRequest {
                stamp: Stamp {
                    tov_ns: shm_schema::time::monotonic_ns(),
                    seq: request_id,
                },
                request_id,
                kind: kind as u32,
                sender_pid: std::process::id(),
                target,
                speed_m_s: if kind == MotionKind::Gripper {
                    0.0
                } else {
                    0.01
                },
                watched_sensors: watched,
                trip_distance_m: 0.02,
                jaw_opening_m: jaw_m,
                grip_force_n: 0.0,
            })
            .unwrap();
        request_id
    };
    let mut world =
        |hard_loop: &mut HardLoop<VirtualCanBus, PtyLink>, distance: f32, arm_state: ArmState| {
            seq = seq.wrapping_add(1);
            for sensor in 0..2 {
                let frame = proximity
                    .encode(&ProximityReading {
                        sensor,
                        distance_m: distance,
                        status: SensorStatus::Ok,
                        seq,
                    })
                    .unwrap();
                sensor_node.transmit(&frame).unwrap();
            }
            arm_node
                .transmit(&arm.status(arm_state, 0, 0, 0).unwrap())
                .unwrap();
            for f in arm.feedback(&pose(0.3), seq).unwrap() {
                arm_node.transmit(&f).unwrap();
            }
            while arm_node.receive().unwrap().is_some() {}
            gripper.set_object_width(object_width.get());
            gripper.step(clock.now_ns()).unwrap();
            heartbeats
                .send_copy(Heartbeat {
                    stamp: Stamp {
                        tov_ns: clock.now_ns(),
                        seq: 1,
                    },
                    schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
                    pid: std::process::id(),
                    ..Heartbeat::default()
                })
                .unwrap();
            let now = clock.now_ns();
            hard_loop.iterate(now, &clock);
            hard_loop.poll_sensors(&clock);
            while state.receive().unwrap().is_some() {}
            while aborts.receive().unwrap().is_some() {}
        };

    let gripper_state = |hard_loop: &HardLoop<VirtualCanBus, PtyLink>| {
        let mut s = ControllerState::default();
        hard_loop.core().fill_state(&mut s);
        s.gripper
    };
    // Warm-up outside the cyclic section: ports connect (iceoryx2 allocates for that), and
    // the gripper activates.
    for _ in 0..50 {
        world(&mut hard_loop, distance, ArmState::Idle);
    }
    for _ in 0..20_000 {
        if gripper_state(&hard_loop).ready == 1 {
            break;
        }
        world(&mut hard_loop, distance, ArmState::Idle);
        std::thread::sleep(std::time::Duration::from_micros(200));
    }
    assert_eq!(
        gripper_state(&hard_loop).ready,
        1,
        "the gripper never got ready"
    );
    let before = rt_alloc::stats();
    let mut saw_abort = false;
    let mut grips_completed = 0;
    {
        let _cyclic = CyclicSection::enter();
        for round in 0..4 {
            // Close on a 40 mm object (odd rounds: open to 70 mm), the arm holding still.
            object_width.set((round % 2 == 0).then_some(0.04));
            let jaw_m = if round % 2 == 0 { 0.0 } else { 0.07 };
            let id = send_request(MotionKind::Gripper, Pose::IDENTITY, 0, jaw_m);
            for _ in 0..20_000 {
                world(&mut hard_loop, distance, ArmState::Streaming);
                let g = gripper_state(&hard_loop);
                if g.request_id == id && g.request_state != GripperRequestState::Executing as u32 {
                    if g.request_state == GripperRequestState::Completed as u32 {
                        grips_completed += 1;
                    }
                    break;
                }
            }
            send_request(MotionKind::MoveTo, pose(9.0), 0, 0.0); // refused: outside the workspace
            send_request(MotionKind::Approach, pose(0.2), 0b11, 0.0);
            for i in 0..500 {
                if i == 200 + round * 10 {
                    distance = 0.01; // trip
                }
                world(&mut hard_loop, distance, ArmState::Streaming);
                if hard_loop.core().mode() == ControllerMode::Aborted {
                    saw_abort = true;
                    distance = 0.5;
                    send_request(MotionKind::Reset, Pose::IDENTITY, 0, 0.0);
                }
            }
        }
    }
    let after = rt_alloc::stats();
    hard_loop.iterate(clock.now_ns(), &clock);
    let mut last = None;
    while let Some(s) = state.receive().unwrap() {
        last = Some(*s.payload());
    }
    assert!(
        saw_abort,
        "the scenario never tripped (mode {:?}, refusal {:?})",
        hard_loop.core().mode(),
        last.map(|s| s.refusal.as_str().to_owned())
    );
    assert_eq!(
        grips_completed,
        4,
        "Gripper requests did not complete: {:?}",
        gripper_state(&hard_loop)
    );
    assert!(
        hard_loop.core().mode() == ControllerMode::Holding
            || hard_loop.core().mode() == ControllerMode::Approaching
    );
    assert_eq!(
        after.system_allocations_in_cyclic - before.system_allocations_in_cyclic,
        0,
        "the hard loop reached the system allocator"
    );
    assert_eq!(
        after.pool_exhausted, before.pool_exhausted,
        "the pool ran dry"
    );
    println!(
        "pool allocations served in the cyclic section: {}",
        after.pool_allocations - before.pool_allocations
    );
}
