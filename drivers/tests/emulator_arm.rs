//! The arm emulator against the host-side encoders and report decoder, through a virtual CAN
//! bus, on a simulated 1 kHz clock: every figure is exact, nothing depends on wall time.

mod common;

use common::{unique_instance, with_watchdog};
use drivers::can::{CanBus, CanFrame, VirtualCanBus};
use drivers::emulator::{ArmConfig, ArmEmulator};
use drivers::protocol::arm_can::{
    ArmCanLayout, ArmReport, ArmReportDecoder, ArmState, ControlCommand, StopReason, error_code,
};
use shm_schema::{CellBus, Pose};

const MS: u64 = 1_000_000;

/// The controller's side of the bus, reduced to what the tests need.
struct Host {
    bus: VirtualCanBus,
    layout: ArmCanLayout,
    decoder: ArmReportDecoder,
    seq: u8,
    statuses: Vec<(ArmState, u8, u8, u8)>,
    feedback: Vec<Pose>,
}

impl Host {
    fn send(&mut self, frame: &CanFrame) {
        self.bus.transmit(frame).unwrap();
    }
    fn control(&mut self, command: ControlCommand) {
        self.seq = self.seq.wrapping_add(1);
        let f = self.layout.control(command, self.seq).unwrap();
        self.send(&f);
    }
    fn quick_stop(&mut self) {
        self.seq = self.seq.wrapping_add(1);
        let f = self
            .layout
            .quick_stop(StopReason::ProximityTrip as u8, self.seq)
            .unwrap();
        self.send(&f);
    }
    fn setpoint(&mut self, pose: &Pose, seq: u8) {
        for f in self.layout.setpoint(pose, seq).unwrap() {
            self.send(&f);
        }
    }
    fn drain(&mut self) {
        while let Some(frame) = self.bus.receive().unwrap() {
            match self.decoder.decode(&frame).unwrap() {
                Some(ArmReport::Status {
                    state,
                    error,
                    applied_seq,
                    quick_stops,
                }) => self.statuses.push((state, error, applied_seq, quick_stops)),
                Some(ArmReport::Feedback { pose }) => self.feedback.push(pose),
                None => {}
            }
        }
    }
    fn state(&self) -> ArmState {
        self.statuses.last().unwrap().0
    }
}

fn setup(tag: &str, config: ArmConfig) -> (CellBus, Host, ArmEmulator<VirtualCanBus>) {
    let cell = CellBus::open(&unique_instance(tag), "arm").unwrap();
    let host = Host {
        bus: VirtualCanBus::open(&cell, "arm").unwrap(),
        layout: config.layout,
        decoder: ArmReportDecoder::new(config.layout),
        seq: 0,
        statuses: Vec::new(),
        feedback: Vec::new(),
    };
    let arm = ArmEmulator::new(VirtualCanBus::open(&cell, "arm").unwrap(), config).unwrap();
    (cell, host, arm)
}

fn offset(pose: &Pose, dx: f64) -> Pose {
    let mut p = *pose;
    p.translation_m[0] += dx;
    p
}

fn x(pose: &Pose) -> f64 {
    pose.translation_m[0]
}

#[test]
fn reports_status_and_feedback_at_the_configured_rate() {
    with_watchdog("arm_rate", || {
        let (_cell, mut host, mut arm) = setup("armrate", ArmConfig::default());
        for t in 0..=40 {
            arm.step(t * MS).unwrap();
        }
        host.drain();
        // Every 4 ms from 0 to 40 ms.
        assert_eq!(host.statuses.len(), 11);
        assert_eq!(host.feedback.len(), 11);
        assert!(
            host.statuses
                .iter()
                .all(|s| *s == (ArmState::Idle, 0, 0, 0))
        );
        let initial = ArmConfig::default().initial_pose;
        for p in &host.feedback {
            assert!((0..3).all(|i| (p.translation_m[i] - initial.translation_m[i]).abs() < 1e-5));
        }
    });
}

#[test]
fn follows_streamed_setpoints_within_its_speed_and_acceleration_limits() {
    with_watchdog("arm_follow", || {
        let config = ArmConfig::default();
        let (_cell, mut host, mut arm) = setup("armfollow", config);
        let start = config.initial_pose;
        host.control(ControlCommand::EnableStreaming);
        arm.step(0).unwrap();
        // The host streams a ramp at 1.5 m/s for 200 ms (faster than the arm's 1 m/s): the
        // arm lags behind, limited, then catches up with the final setpoint.
        let mut last_speed = 0.0;
        let mut max_speed: f64 = 0.0;
        for t in 1..=600u64 {
            let progress = (t.min(200) as f64) * 1e-3 * 1.5;
            let target = offset(&start, progress.min(0.3));
            // Keep within the jump limit: the host streams from where the arm is.
            host.setpoint(&target, (t % 64) as u8);
            arm.step(t * MS).unwrap();
            let speed = arm.tcp_speed_m_s();
            assert!(
                speed <= config.max_speed_m_s + 1e-9,
                "speed {speed} at {t} ms"
            );
            assert!(
                (speed - last_speed).abs() <= config.max_accel_m_s2 * 1e-3 + 1e-9,
                "acceleration limit broken at {t} ms"
            );
            last_speed = speed;
            max_speed = max_speed.max(speed);
        }
        host.drain();
        assert_eq!(arm.state(), ArmState::Streaming);
        assert!(
            (max_speed - config.max_speed_m_s).abs() < 1e-9,
            "reached full speed"
        );
        assert!((x(&arm.tcp_pose()) - x(&start) - 0.3).abs() < 1e-9);
        // The host sees it through the feedback (5 µm wire resolution).
        let last = host.feedback.last().unwrap();
        assert!((x(last) - x(&start) - 0.3).abs() < 1e-5);
        assert!(
            host.feedback
                .windows(2)
                .all(|w| x(&w[1]) - x(&w[0]) <= config.max_speed_m_s * 4e-3 + 1e-5)
        );
        let (state, error, applied, _) = *host.statuses.last().unwrap();
        assert_eq!(
            (state, error, applied),
            (ArmState::Streaming, 0, (600 % 64) as u8)
        );
        assert_eq!(arm.counters().setpoints_applied, 600);
        assert_eq!(arm.counters().bad_frames, 0);
    });
}

#[test]
fn quick_stop_brakes_at_the_stop_rate_reports_stopped_and_records_its_arrival() {
    with_watchdog("arm_quick_stop", || {
        let config = ArmConfig::default();
        let (_cell, mut host, mut arm) = setup("armqs", config);
        let start = config.initial_pose;
        host.control(ControlCommand::EnableStreaming);
        arm.step(0).unwrap();
        // A setpoint ramp at 0.8 m/s; the arm settles at that speed, lagging behind.
        let mut t = 0u64;
        while t < 600 {
            t += 1;
            host.setpoint(&offset(&start, 0.8 * t as f64 * 1e-3), (t % 64) as u8);
            arm.step(t * MS).unwrap();
        }
        let speed = arm.tcp_speed_m_s();
        assert!((speed - 0.8).abs() < 0.01, "cruising at {speed}");
        let x_at_stop = x(&arm.tcp_pose());
        host.drain();
        host.statuses.clear();

        host.quick_stop();
        t += 1;
        let stop_step = t * MS;
        arm.step(stop_step).unwrap();
        host.drain();
        assert_eq!(
            host.state(),
            ArmState::Stopping,
            "reported at once, not at the period"
        );
        let record = arm.first_quick_stop().unwrap();
        assert_eq!(record.step_now_ns, stop_step);
        assert_eq!(record.state_before, ArmState::Streaming);
        assert_eq!(record.reason, StopReason::ProximityTrip as u8);
        assert!(record.rx_monotonic_ns > 0);

        // Setpoints keep coming (a late host) and are ignored; the arm brakes.
        let mut last_speed = arm.tcp_speed_m_s();
        while arm.state() == ArmState::Stopping && t < 1000 {
            t += 1;
            host.setpoint(&offset(&arm.tcp_pose(), 0.05), (t % 64) as u8);
            arm.step(t * MS).unwrap();
            let speed = arm.tcp_speed_m_s();
            assert!(speed <= last_speed);
            assert!(last_speed - speed <= config.quick_stop_decel_m_s2 * 1e-3 + 1e-9);
            last_speed = speed;
        }
        host.drain();
        assert_eq!(arm.state(), ArmState::Stopped);
        assert_eq!(host.state(), ArmState::Stopped);
        // v²/2a = 0.64 / 20 = 32 mm, and v/a = 80 ms (simulated time).
        let travel = x(&arm.tcp_pose()) - x_at_stop;
        let expected = speed * speed / (2.0 * config.quick_stop_decel_m_s2);
        assert!(
            (travel - expected).abs() < 0.002,
            "stopping distance {travel}"
        );
        let stop_ms = (t * MS - stop_step) as f64 * 1e-6;
        assert!((stop_ms - speed / config.quick_stop_decel_m_s2 * 1e3).abs() <= 2.0);
        assert!(arm.counters().setpoints_ignored > 0);

        // A second quick-stop is counted but does not replace the first record.
        host.quick_stop();
        t += 1;
        arm.step(t * MS).unwrap();
        t += 4;
        arm.step(t * MS).unwrap();
        host.drain();
        assert_eq!(arm.first_quick_stop(), Some(record));
        assert_eq!(arm.counters().quick_stops, 2);
        assert_eq!(host.statuses.last().unwrap().3, 2);

        // Enable again: streaming from where it stopped.
        host.control(ControlCommand::EnableStreaming);
        t += 1;
        arm.step(t * MS).unwrap();
        assert_eq!(arm.state(), ArmState::Streaming);
    });
}

#[test]
fn the_setpoint_watchdog_faults_a_streaming_arm_and_reset_recovers_it() {
    with_watchdog("arm_watchdog", || {
        let config = ArmConfig::default();
        let (_cell, mut host, mut arm) = setup("armwd", config);
        host.control(ControlCommand::EnableStreaming);
        arm.step(0).unwrap();
        for t in 1..=5 {
            host.setpoint(&offset(&config.initial_pose, 0.001 * t as f64), t as u8);
            arm.step(t * MS).unwrap();
        }
        // Silence: the last setpoint came at 5 ms, the watchdog is 20 ms.
        for t in 6..=25 {
            arm.step(t * MS).unwrap();
        }
        assert_eq!(arm.state(), ArmState::Streaming);
        arm.step(26 * MS).unwrap();
        host.drain();
        assert_eq!(arm.state(), ArmState::Fault);
        assert_eq!(
            *host.statuses.last().unwrap(),
            (ArmState::Fault, error_code::SETPOINT_TIMEOUT, 5, 0)
        );
        // Enabling does not clear a fault; reset does, once at standstill.
        host.control(ControlCommand::EnableStreaming);
        for t in 27..=100 {
            arm.step(t * MS).unwrap();
        }
        assert_eq!(arm.state(), ArmState::Fault);
        assert_eq!(arm.counters().commands_refused, 1);
        host.control(ControlCommand::ResetFault);
        arm.step(101 * MS).unwrap();
        host.drain();
        assert_eq!(host.statuses.last().unwrap().0, ArmState::Idle);
        assert_eq!(arm.error(), error_code::NONE);
    });
}

#[test]
fn halt_stops_along_the_path_and_leaves_streaming() {
    with_watchdog("arm_halt", || {
        let config = ArmConfig::default();
        let (_cell, mut host, mut arm) = setup("armhalt", config);
        host.control(ControlCommand::EnableStreaming);
        arm.step(0).unwrap();
        for t in 1..=100 {
            host.setpoint(&offset(&arm.tcp_pose(), 0.02), (t % 64) as u8);
            arm.step(t * MS).unwrap();
        }
        assert!(arm.tcp_speed_m_s() > 0.1);
        host.control(ControlCommand::Halt);
        let mut t = 100;
        while arm.state() != ArmState::Stopped && t < 1000 {
            t += 1;
            arm.step(t * MS).unwrap();
        }
        host.drain();
        assert_eq!(host.state(), ArmState::Stopped);
        assert!(host.statuses.iter().any(|s| s.0 == ArmState::Stopping));
        assert!(
            arm.first_quick_stop().is_none(),
            "a halt is not a quick-stop"
        );
    });
}

#[test]
fn setpoints_are_ignored_unless_streaming() {
    with_watchdog("arm_idle", || {
        let config = ArmConfig::default();
        let (_cell, mut host, mut arm) = setup("armidle", config);
        for t in 0..50 {
            host.setpoint(&offset(&config.initial_pose, 0.01), t as u8);
            arm.step(t * MS).unwrap();
        }
        assert_eq!(arm.state(), ArmState::Idle);
        assert_eq!(arm.tcp_pose(), config.initial_pose);
        assert_eq!(arm.counters().setpoints_ignored, 50);
    });
}

/// An L-shaped route, 0.1 m along x then 0.1 m along y at 0.5 m/s, one setpoint a
/// millisecond.
fn l_route(start: &Pose) -> Vec<Pose> {
    (1..=400u32)
        .map(|t| {
            let d = f64::from(t) * 0.5e-3;
            let mut p = *start;
            p.translation_m[0] += d.min(0.1);
            p.translation_m[1] += (d - 0.1).clamp(0.0, 0.1);
            p
        })
        .collect()
}

#[test]
fn setpoints_queued_while_the_arm_was_not_stepped_are_followed_in_order() {
    with_watchdog("arm_batch", || {
        // All 800 frames of the route read in one step; a jump limit the end of the route
        // is past, seen from its start.
        let config = ArmConfig {
            max_frames_per_step: 1024,
            max_setpoint_jump_m: 0.1,
            ..ArmConfig::default()
        };
        let route = l_route(&config.initial_pose);
        let end = *route.last().unwrap();
        // Stepped every millisecond, one setpoint each.
        let (_c1, mut host, mut live) = setup("armbatchlive", config);
        host.control(ControlCommand::EnableStreaming);
        live.step(0).unwrap();
        for (k, p) in route.iter().enumerate() {
            host.setpoint(p, (k % 64) as u8);
            live.step((k as u64 + 1) * MS).unwrap();
        }
        // Stalled: the same setpoints, read in one step 400 ms later. The newest setpoint is
        // 0.14 m from where the arm stood (past the jump limit): jumping to it would fault;
        // following the queue takes the corner the way the live arm did.
        let (_c2, mut host2, mut stalled) = setup("armbatchstall", config);
        host2.control(ControlCommand::EnableStreaming);
        stalled.step(0).unwrap();
        for (k, p) in route.iter().enumerate() {
            host2.setpoint(p, (k % 64) as u8);
        }
        stalled.step(400 * MS).unwrap();
        host2.drain();
        assert_eq!(stalled.state(), ArmState::Streaming);
        assert_eq!(stalled.counters().setpoints_applied, 400);
        let (a, b) = (live.tcp_pose(), stalled.tcp_pose());
        for i in 0..3 {
            assert!(
                (a.translation_m[i] - b.translation_m[i]).abs() < 0.01,
                "live {a:?} stalled {b:?}"
            );
        }
        // Both are still rounding the corner (0.5 m/s into a right angle at 4 m/s² runs
        // past it along x), short of the end.
        assert!(b.translation_m[0] > end.translation_m[0], "{b:?}");
    });
}

#[test]
fn unreachable_and_jumping_setpoints_fault_the_arm() {
    with_watchdog("arm_limits", || {
        let config = ArmConfig::default();
        for (tag, target, code) in [
            (
                "armjump",
                offset(&config.initial_pose, 0.3),
                error_code::SETPOINT_JUMP,
            ),
            (
                "armreach",
                Pose {
                    translation_m: [1.2, 0.6, 0.4],
                    ..config.initial_pose
                },
                error_code::UNREACHABLE,
            ),
        ] {
            let (_cell, mut host, mut arm) = setup(tag, config);
            host.control(ControlCommand::EnableStreaming);
            arm.step(0).unwrap();
            host.setpoint(&target, 1);
            arm.step(MS).unwrap();
            host.drain();
            assert_eq!(arm.state(), ArmState::Fault, "{tag}");
            assert_eq!(host.statuses.last().unwrap().1, code, "{tag}");
            assert_eq!(arm.tcp_pose(), config.initial_pose);
        }
    });
}

#[test]
fn corrupt_and_foreign_frames_are_counted_and_change_nothing() {
    with_watchdog("arm_corrupt", || {
        let config = ArmConfig::default();
        let (_cell, mut host, mut arm) = setup("armbad", config);
        let stop = config.layout.quick_stop(1, 1).unwrap();
        let mut bytes = [0u8; 8];
        bytes.copy_from_slice(stop.data());
        bytes[0] ^= 0x40;
        host.send(&CanFrame::new(stop.id(), &bytes).unwrap());
        host.send(&CanFrame::new(stop.id(), &bytes[..3]).unwrap());
        // A rotation half without its position half.
        let [_, rot] = config.layout.setpoint(&config.initial_pose, 3).unwrap();
        host.send(&rot);
        // Someone else's frame.
        host.send(&CanFrame::new(drivers::can::CanId::Standard(0x700), &[1, 2, 3]).unwrap());
        arm.step(0).unwrap();
        assert_eq!(arm.counters().bad_frames, 3);
        assert_eq!(arm.counters().quick_stops, 0);
        assert!(arm.first_quick_stop().is_none());
        assert_eq!(arm.state(), ArmState::Idle);
    });
}

#[test]
fn a_run_is_deterministic() {
    with_watchdog("arm_determinism", || {
        let run = |tag: &str| {
            let config = ArmConfig::default();
            let (_cell, mut host, mut arm) = setup(tag, config);
            host.control(ControlCommand::EnableStreaming);
            arm.step(0).unwrap();
            for t in 1..=300u64 {
                let wobble = ((t as f64) * 0.05).sin() * 0.02;
                host.setpoint(&offset(&arm.tcp_pose(), 0.01 + wobble), (t % 64) as u8);
                if t == 250 {
                    host.quick_stop();
                }
                arm.step(t * MS).unwrap();
            }
            host.drain();
            (host.statuses, host.feedback, arm.tcp_pose())
        };
        assert_eq!(run("armdet1"), run("armdet2"));
    });
}
