//! The arm's plausibility checks (acknowledgement and following error) against the real arm
//! emulator, `drivers::emulator::ArmEmulator`, configured as the virtual cell configures it:
//! a healthy arm must never trip them, at time scale 1 and 200, at the demo's speeds, with
//! the controller and the arm each stalling now and then (seeded, so every run is the same).
//!
//! A deterministic co-simulation in one thread: mock time, an in-memory CAN pair between the
//! controller's core (fed as `HardLoop` feeds it) and the emulator. No timing assertions.

use controller::config::ControllerConfig;
use controller::core::ControllerCore;
use drivers::can::{CanBus, CanError, CanFrame};
use drivers::emulator::{ArmConfig, ArmEmulator};
use drivers::protocol::arm_can::{ArmCanLayout, ArmReportDecoder};
use drivers::protocol::pack::SEQ_MODULO;
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use shm_schema::{ControllerMode, ControllerState, MotionKind, MotionRequest, Pose, Stamp};
use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;

const MS: u64 = 1_000_000;

type Queue = Rc<RefCell<VecDeque<CanFrame>>>;

/// One end of an in-memory CAN link: what one end transmits the other receives.
struct MemBus {
    rx: Queue,
    tx: Queue,
}

impl CanBus for MemBus {
    fn transmit(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        self.tx.borrow_mut().push_back(*frame);
        Ok(())
    }
    fn receive(&mut self) -> Result<Option<CanFrame>, CanError> {
        Ok(self.rx.borrow_mut().pop_front())
    }
}

fn link() -> (MemBus, MemBus) {
    let a: Queue = Rc::default();
    let b: Queue = Rc::default();
    (
        MemBus {
            rx: a.clone(),
            tx: b.clone(),
        },
        MemBus { rx: b, tx: a },
    )
}

/// A small seeded generator (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// `true` with probability `p`.
    fn chance(&mut self, p: f64) -> bool {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

fn pose(x: f64, y: f64, z: f64) -> Pose {
    Pose {
        translation_m: [x, y, z],
        rotation_xyzw: [1.0, 0.0, 0.0, 0.0],
    }
}

/// The emulated arm as `cell sim` builds it for `scale` (sim/src/cell: reports every wall
/// millisecond, its timing checks tolerating a 60 ms wall stall).
fn virtual_arm_config(scale: f64) -> ArmConfig {
    let defaults = ArmConfig::default();
    ArmConfig {
        report_period_ns: (1e6 * scale) as u64,
        watchdog_ns: (60e6 * scale) as u64,
        max_setpoint_jump_m: defaults
            .max_setpoint_jump_m
            .max(defaults.max_speed_m_s * 0.06 * scale),
        ..defaults
    }
}

struct Cosim {
    core: ControllerCore,
    arm: ArmEmulator<MemBus>,
    host: MemBus,
    decoder: ArmReportDecoder,
    layout: ArmCanLayout,
    scale: f64,
    period_ns: u64,
    now: u64,
    last_tick: u64,
    control_seq: u8,
    setpoint_seq: u8,
    sensor_seq: u8,
}

impl Cosim {
    fn new(scale: f64) -> Self {
        let mut file = ControllerConfig::default();
        file.sensors.count = 2;
        file.motion.time_scale = scale;
        // cells/paper.toml's limits.
        file.limits.max_accel_mm_s2 = 2500.0;
        file.limits.max_angular_speed_deg_s = 150.0;
        let cfg = file.resolve().unwrap();
        let period_ns = cfg.period_ns;
        let (host, device) = link();
        let layout = ArmCanLayout::default();
        Self {
            core: ControllerCore::new(cfg),
            arm: ArmEmulator::new(device, virtual_arm_config(scale)).unwrap(),
            host,
            decoder: ArmReportDecoder::new(layout),
            layout,
            scale,
            period_ns,
            now: 1_000 * MS,
            last_tick: 1_000 * MS,
            control_seq: 0,
            setpoint_seq: 0,
            sensor_seq: 0,
        }
    }

    /// One iteration of the loop at `self.now`, as `HardLoop::iterate` does it.
    fn iterate(&mut self) {
        while let Some(frame) = self.host.receive().unwrap() {
            if let Ok(Some(report)) = self.decoder.decode(&frame) {
                self.core.on_arm_report(report, self.now);
            }
        }
        self.core.on_heartbeat(self.now);
        self.sensor_seq = self.sensor_seq.wrapping_add(1);
        for sensor in 0..2 {
            self.core.on_sensor(
                ProximityReading {
                    sensor,
                    distance_m: f32::INFINITY,
                    status: SensorStatus::NoTarget,
                    seq: self.sensor_seq,
                },
                self.now,
            );
        }
        let dt = (self.now - self.last_tick).min(4 * self.period_ns);
        self.last_tick = self.now;
        self.core.tick(self.now, dt as f64 * 1e-9);
        let out = self.core.take_outbox();
        if let Some(reason) = out.quick_stop {
            let frame = self.layout.quick_stop(reason as u8, 1).unwrap();
            self.host.transmit(&frame).unwrap();
        }
        if let Some(command) = out.control {
            self.control_seq = self.control_seq.wrapping_add(1);
            let frame = self.layout.control(command, self.control_seq).unwrap();
            self.host.transmit(&frame).unwrap();
        }
        if let Some(setpoint) = out.setpoint
            && out.quick_stop.is_none()
        {
            self.setpoint_seq = self.setpoint_seq.wrapping_add(1);
            for f in &self.layout.setpoint(&setpoint, self.setpoint_seq).unwrap() {
                self.host.transmit(f).unwrap();
            }
            self.core
                .on_setpoint_sent(self.setpoint_seq % SEQ_MODULO, &setpoint, self.now);
        }
    }

    /// 20 ms of both running: the core hears the arm and the supervisor.
    fn warm_up(&mut self) {
        for _ in 0..20 {
            self.now += MS;
            self.step_arm();
            self.iterate();
        }
    }

    fn step_arm(&mut self) {
        self.arm
            .step((self.now as f64 * self.scale) as u64)
            .unwrap();
    }

    fn state(&self) -> ControllerState {
        let mut s = ControllerState::default();
        self.core.fill_state(&mut s);
        s
    }

    /// Runs the loop and the arm on their own schedules (the loop every period, the arm
    /// every `arm_step_ns`), each stalling for up to `max_stall_ms` with probability
    /// `stall_p` per step, until `request` completes; panics if the controller leaves
    /// Moving for anything but Holding.
    fn run(
        &mut self,
        request: &MotionRequest,
        rng: &mut Rng,
        arm_step_ns: u64,
        stall_p: f64,
        max_stall_ms: u64,
    ) {
        self.core.on_request(request, self.now);
        let s = self.state();
        assert_ne!(s.refused_request_id, request.request_id, "{:?}", s.refusal);
        let mut next_loop = self.now;
        let mut next_arm = self.now;
        for _ in 0..2_000_000 {
            self.now = next_loop.min(next_arm);
            if self.now == next_arm {
                self.step_arm();
                next_arm += arm_step_ns;
                if rng.chance(stall_p) {
                    next_arm += rng.below(max_stall_ms * MS + 1);
                }
            }
            if self.now == next_loop {
                self.iterate();
                next_loop += self.period_ns;
                if rng.chance(stall_p) {
                    next_loop += rng.below(max_stall_ms * MS + 1);
                }
                let s = self.state();
                if s.completed_request_id == request.request_id {
                    return;
                }
                assert_eq!(
                    self.core.mode(),
                    ControllerMode::Moving,
                    "request {}: arm fault cause {}, {:?}",
                    request.request_id,
                    s.arm_fault_cause,
                    self.core.arm_plausibility()
                );
            }
        }
        panic!("request {} never completed", request.request_id);
    }
}

fn move_to(id: u64, target: Pose, speed_m_s: f64) -> MotionRequest {
    MotionRequest {
        stamp: Stamp::default(),
        request_id: id,
        kind: MotionKind::MoveTo as u32,
        sender_pid: 0,
        target,
        speed_m_s,
        watched_sensors: 0,
        trip_distance_m: 0.0,
        jaw_opening_m: 0.0,
        grip_force_n: 0.0,
    }
}

#[test]
fn a_healthy_emulated_arm_never_trips_the_plausibility_checks() {
    let tour = [
        pose(0.4, 0.3, 0.3),
        pose(-0.3, 0.3, 0.5),
        pose(-0.3, -0.4, 0.1),
        pose(0.5, -0.2, 0.6),
        pose(0.4, 0.0, 0.4),
    ];
    let bound_m = ControllerConfig::default().arm.max_following_error_mm * 1e-3;
    // (time scale, speed, arm step, stall probability, longest stall)
    for (scale, speed, arm_step_ns, stall_p, max_stall_ms) in [
        (1.0, 0.07, MS, 0.0, 0),
        (1.0, 0.5, MS, 0.0, 0),
        (1.0, 0.5, 4 * MS, 0.01, 30),
        (200.0, 0.07, MS, 0.01, 30),
        (200.0, 0.5, MS, 0.0, 0),
        (200.0, 0.5, MS / 3, 0.01, 30),
        (200.0, 0.5, 3 * MS, 0.02, 40),
    ] {
        let mut sim = Cosim::new(scale);
        sim.warm_up();
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15 ^ (scale as u64) ^ (arm_step_ns << 3));
        for (i, target) in tour.iter().enumerate() {
            sim.run(
                &move_to(i as u64 + 1, *target, speed),
                &mut rng,
                arm_step_ns,
                stall_p,
                max_stall_ms,
            );
        }
        let p = sim.core.arm_plausibility();
        println!(
            "scale {scale:>5}, {:>3.0} mm/s, arm step {:.2} ms, stalls {stall_p} up to {max_stall_ms} ms: \
             following error up to {:.2} mm over {} reports, acknowledgement lag up to {:.1} ms",
            speed * 1e3,
            arm_step_ns as f64 * 1e-6,
            p.max_following_error_m * 1e3,
            p.following_checks,
            p.max_ack_lag_ns as f64 * 1e-6
        );
        assert!(p.following_checks > 20, "{p:?}");
        assert!(p.max_following_error_m < bound_m, "{p:?}");
    }
}
