//! The arm's external streaming interface, device side ([`crate::protocol::arm_can`]).
//!
//! Behaves like an industrial arm in external Cartesian streaming mode:
//!
//! * **Idle** → CONTROL/enable → **Streaming**: the TCP follows the latest setpoint, limited
//!   by [`ArmConfig::max_speed_m_s`] / [`ArmConfig::max_accel_m_s2`] (and the angular
//!   equivalents), braking so that it arrives at a still setpoint without overshoot.
//!   Setpoints received in any other state are ignored (and counted).
//! * While streaming, if no setpoint arrives for [`ArmConfig::watchdog_ns`], the arm
//!   **faults** with `SETPOINT_TIMEOUT` and brakes at the quick-stop rate, as real arms do
//!   (KUKA RSI, ABB EGM). A setpoint out of reach (`UNREACHABLE`) or further than
//!   [`ArmConfig::max_setpoint_jump_m`] from the TCP (`SETPOINT_JUMP`) faults the same way.
//!   CONTROL/reset at standstill returns from **Fault** to Idle.
//! * QUICK_STOP (any state): brakes at [`ArmConfig::quick_stop_decel_m_s2`] (a category-1
//!   stop) → **Stopping** → at standstill **Stopped**. CONTROL/halt brakes at the normal
//!   acceleration limit the same way. From Stopped, CONTROL/enable streams again.
//! * Reports STATUS and FEEDBACK (measured TCP pose) every [`ArmConfig::report_period_ns`],
//!   and an extra STATUS on every state change.
//! * Records when it received the first QUICK_STOP frame ([`ArmEmulator::first_quick_stop`]):
//!   both the `now_ns` of the step that read it and `CLOCK_MONOTONIC` at the moment it was
//!   read, for the abort benchmark. The latter is the only non-deterministic value and does
//!   not influence behaviour.
//!
//! Frames are processed in `step(now_ns)`, at `now_ns`; motion is integrated from the
//! previous step's time to `now_ns` after the frames are applied.

use super::motion::{Limits, Tcp, norm};
use super::{EmulatorError, Schedule};
use crate::can::{CanBus, CanFrame};
use crate::protocol::arm_can::{
    ArmCanLayout, ArmCommand, ArmCommandDecoder, ArmState, ControlCommand, error_code,
};
use crate::protocol::pack::SEQ_MODULO;
use shm_schema::Pose;

const DEVICE: &str = "arm";

/// Static configuration of the emulated arm. SI units, robot frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmConfig {
    /// The arm's ids on the bus.
    pub layout: ArmCanLayout,
    /// STATUS + FEEDBACK period (RSI and EGM use 4 ms).
    pub report_period_ns: u64,
    /// Longest gap between setpoints while streaming before the arm faults.
    pub watchdog_ns: u64,
    /// TCP speed limit while streaming.
    pub max_speed_m_s: f64,
    /// TCP acceleration limit while streaming, and the braking rate of a halt.
    pub max_accel_m_s2: f64,
    /// Braking rate of a quick-stop or a fault (category-1 stop).
    pub quick_stop_decel_m_s2: f64,
    /// TCP angular speed limit while streaming.
    pub max_angular_speed_rad_s: f64,
    /// TCP angular acceleration limit while streaming, and the angular braking of a halt.
    pub max_angular_accel_rad_s2: f64,
    /// Angular braking rate of a quick-stop or a fault.
    pub quick_stop_angular_decel_rad_s2: f64,
    /// Setpoints further than this from the robot origin fault with `UNREACHABLE`.
    pub reach_m: f64,
    /// Setpoints further than this from the current TCP fault with `SETPOINT_JUMP`.
    pub max_setpoint_jump_m: f64,
    /// The TCP pose at power-on.
    pub initial_pose: Pose,
    /// At most this many received frames are processed per step (the rest wait), so a step
    /// is bounded.
    pub max_frames_per_step: usize,
}

impl Default for ArmConfig {
    fn default() -> Self {
        Self {
            layout: ArmCanLayout::default(),
            report_period_ns: 4_000_000,
            watchdog_ns: 20_000_000,
            max_speed_m_s: 1.0,
            max_accel_m_s2: 4.0,
            quick_stop_decel_m_s2: 10.0,
            max_angular_speed_rad_s: 3.0,
            max_angular_accel_rad_s2: 15.0,
            quick_stop_angular_decel_rad_s2: 30.0,
            reach_m: 1.3,
            max_setpoint_jump_m: 0.25,
            initial_pose: Pose {
                translation_m: [0.4, 0.0, 0.4],
                rotation_xyzw: [1.0, 0.0, 0.0, 0.0],
            },
            max_frames_per_step: 256,
        }
    }
}

impl ArmConfig {
    fn validate(&self) -> Result<(), EmulatorError> {
        let bad = |detail: String| EmulatorError::Config {
            device: DEVICE,
            detail,
        };
        self.layout.validate().map_err(|e| bad(e.to_string()))?;
        let positive = [
            ("max_speed_m_s", self.max_speed_m_s),
            ("max_accel_m_s2", self.max_accel_m_s2),
            ("quick_stop_decel_m_s2", self.quick_stop_decel_m_s2),
            ("max_angular_speed_rad_s", self.max_angular_speed_rad_s),
            ("max_angular_accel_rad_s2", self.max_angular_accel_rad_s2),
            (
                "quick_stop_angular_decel_rad_s2",
                self.quick_stop_angular_decel_rad_s2,
            ),
            ("reach_m", self.reach_m),
            ("max_setpoint_jump_m", self.max_setpoint_jump_m),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(bad(format!("{name} must be finite and > 0, is {value}")));
            }
        }
        if self.reach_m > 2.6 {
            return Err(bad(format!(
                "reach_m {} exceeds the ±2.62 m range of the wire format",
                self.reach_m
            )));
        }
        if self.report_period_ns == 0 || self.watchdog_ns == 0 || self.max_frames_per_step == 0 {
            return Err(bad(
                "report_period_ns, watchdog_ns and max_frames_per_step must be > 0".to_owned(),
            ));
        }
        if !self.initial_pose.is_valid() || norm(self.initial_pose.translation_m) > self.reach_m {
            return Err(bad("initial_pose is invalid or out of reach".to_owned()));
        }
        Ok(())
    }
}

/// The first quick-stop the arm received.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QuickStopRecord {
    /// `now_ns` of the step that read the frame (deterministic).
    pub step_now_ns: u64,
    /// `CLOCK_MONOTONIC` when the frame was read from the bus (for latency benchmarks).
    pub rx_monotonic_ns: u64,
    /// The frame's reason byte ([`crate::protocol::arm_can::StopReason`] values).
    pub reason: u8,
    /// The frame's sequence byte.
    pub seq: u8,
    /// The state the arm was in.
    pub state_before: ArmState,
}

/// Counters of what the arm received.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ArmCounters {
    /// Setpoints applied while streaming.
    pub setpoints_applied: u64,
    /// Setpoints received in a state that does not stream (ignored).
    pub setpoints_ignored: u64,
    /// QUICK_STOP frames received.
    pub quick_stops: u64,
    /// Frames of this arm that failed to decode (bad CRC, length, unpaired halves, ...).
    pub bad_frames: u64,
    /// CONTROL commands that the current state does not allow (ignored).
    pub commands_refused: u64,
}

/// An emulated arm on a CAN bus (see the [module docs](self)).
#[derive(Debug)]
pub struct ArmEmulator<B: CanBus> {
    bus: B,
    config: ArmConfig,
    decoder: ArmCommandDecoder,
    tcp: Tcp,
    target: Pose,
    state: ArmState,
    /// Braking rates while Stopping or faulted (m/s², rad/s²).
    brake: (f64, f64),
    error: u8,
    applied_seq: u8,
    feedback_seq: u8,
    last_step_ns: Option<u64>,
    last_setpoint_ns: u64,
    reports: Schedule,
    status_pending: bool,
    first_quick_stop: Option<QuickStopRecord>,
    counters: ArmCounters,
    /// The frames read in one step (capacity `max_frames_per_step`, reused).
    batch: Vec<CanFrame>,
}

impl<B: CanBus> ArmEmulator<B> {
    /// An arm at rest at `config.initial_pose`, Idle.
    pub fn new(bus: B, config: ArmConfig) -> Result<Self, EmulatorError> {
        config.validate()?;
        Ok(Self {
            bus,
            decoder: ArmCommandDecoder::new(config.layout),
            tcp: Tcp::at_rest(config.initial_pose),
            target: config.initial_pose,
            state: ArmState::Idle,
            brake: (
                config.quick_stop_decel_m_s2,
                config.quick_stop_angular_decel_rad_s2,
            ),
            error: error_code::NONE,
            applied_seq: 0,
            feedback_seq: 0,
            last_step_ns: None,
            last_setpoint_ns: 0,
            reports: Schedule::new(config.report_period_ns),
            status_pending: false,
            first_quick_stop: None,
            counters: ArmCounters::default(),
            batch: Vec::with_capacity(config.max_frames_per_step),
            config,
        })
    }

    /// Does everything the arm does up to `now_ns`: reads and applies the pending frames,
    /// checks the setpoint watchdog, moves the TCP, and sends the reports that are due.
    pub fn step(&mut self, now_ns: u64) -> Result<(), EmulatorError> {
        let mut batch = std::mem::take(&mut self.batch);
        batch.clear();
        for _ in 0..self.config.max_frames_per_step {
            let frame = self.bus.receive().map_err(|source| EmulatorError::Can {
                device: DEVICE,
                source,
            })?;
            let Some(frame) = frame else { break };
            batch.push(frame);
        }
        let dt = self
            .last_step_ns
            .map_or(0.0, |last| now_ns.saturating_sub(last) as f64 * 1e-9);
        self.last_step_ns = Some(now_ns);
        // Frames that queued up while the arm was not stepped (its process stalled) came
        // spread over that time: each governs an equal share of it, as a real arm reading
        // them one cycle at a time would have it. Jumping to the newest setpoint instead cuts
        // the corner between two legs of a route.
        if batch.is_empty() {
            self.check_watchdog(now_ns);
            self.integrate(dt);
        } else {
            let share = dt / batch.len() as f64;
            for frame in &batch {
                self.handle_frame(frame, now_ns);
                self.integrate(share);
            }
            // Their arrival times are known only as this step's: the gap since the last
            // setpoint is judged once all are read.
            self.check_watchdog(now_ns);
        }
        self.batch = batch;
        if self.reports.due(now_ns) {
            self.send_status()?;
            self.send_feedback()?;
        } else if self.status_pending {
            self.send_status()?;
        }
        Ok(())
    }

    fn check_watchdog(&mut self, now_ns: u64) {
        if self.state == ArmState::Streaming
            && now_ns.saturating_sub(self.last_setpoint_ns) > self.config.watchdog_ns
        {
            self.fault(error_code::SETPOINT_TIMEOUT);
        }
    }

    fn integrate(&mut self, dt: f64) {
        match self.state {
            ArmState::Streaming => {
                let limits = Limits {
                    speed: self.config.max_speed_m_s,
                    accel: self.config.max_accel_m_s2,
                    angular_speed: self.config.max_angular_speed_rad_s,
                    angular_accel: self.config.max_angular_accel_rad_s2,
                };
                self.tcp.follow(&self.target, &limits, dt);
            }
            ArmState::Stopping | ArmState::Fault => {
                self.tcp.brake(self.brake.0, self.brake.1, dt);
                if self.state == ArmState::Stopping && self.tcp.is_at_standstill() {
                    self.set_state(ArmState::Stopped);
                }
            }
            ArmState::Idle | ArmState::Stopped => {}
        }
    }

    fn handle_frame(&mut self, frame: &CanFrame, now_ns: u64) {
        let command = match self.decoder.decode(frame) {
            Ok(Some(command)) => command,
            Ok(None) => return,
            Err(_) => {
                self.counters.bad_frames += 1;
                return;
            }
        };
        match command {
            ArmCommand::QuickStop { reason, seq } => self.quick_stop(reason, seq, now_ns),
            ArmCommand::Control { command, .. } => self.control(command, now_ns),
            ArmCommand::Setpoint { pose, seq } => self.setpoint(pose, seq, now_ns),
        }
    }

    fn quick_stop(&mut self, reason: u8, seq: u8, now_ns: u64) {
        self.counters.quick_stops += 1;
        if self.first_quick_stop.is_none() {
            self.first_quick_stop = Some(QuickStopRecord {
                step_now_ns: now_ns,
                rx_monotonic_ns: shm_schema::time::monotonic_ns(),
                reason,
                seq,
                state_before: self.state,
            });
        }
        self.brake = (
            self.config.quick_stop_decel_m_s2,
            self.config.quick_stop_angular_decel_rad_s2,
        );
        match self.state {
            ArmState::Streaming | ArmState::Stopping => self.set_state(ArmState::Stopping),
            ArmState::Idle => self.set_state(ArmState::Stopped),
            // Already still, or faulted (a fault brakes at this rate already).
            ArmState::Stopped | ArmState::Fault => {}
        }
    }

    fn control(&mut self, command: ControlCommand, now_ns: u64) {
        match (command, self.state) {
            (ControlCommand::EnableStreaming, ArmState::Idle | ArmState::Stopped) => {
                self.target = self.tcp.pose;
                self.last_setpoint_ns = now_ns;
                self.set_state(ArmState::Streaming);
            }
            (ControlCommand::EnableStreaming, ArmState::Streaming) => {}
            (ControlCommand::Halt, ArmState::Streaming) => {
                self.brake = (
                    self.config.max_accel_m_s2,
                    self.config.max_angular_accel_rad_s2,
                );
                self.set_state(ArmState::Stopping);
            }
            (ControlCommand::Halt, ArmState::Idle | ArmState::Stopped | ArmState::Stopping) => {}
            (ControlCommand::ResetFault, ArmState::Fault) if self.tcp.is_at_standstill() => {
                self.error = error_code::NONE;
                self.set_state(ArmState::Idle);
            }
            (ControlCommand::ResetFault, ArmState::Idle) => {}
            _ => self.counters.commands_refused += 1,
        }
    }

    fn setpoint(&mut self, pose: Pose, seq: u8, now_ns: u64) {
        if self.state != ArmState::Streaming {
            self.counters.setpoints_ignored += 1;
            return;
        }
        if !pose.is_valid() || norm(pose.translation_m) > self.config.reach_m {
            self.fault(error_code::UNREACHABLE);
            return;
        }
        let jump = norm([
            pose.translation_m[0] - self.tcp.pose.translation_m[0],
            pose.translation_m[1] - self.tcp.pose.translation_m[1],
            pose.translation_m[2] - self.tcp.pose.translation_m[2],
        ]);
        if jump > self.config.max_setpoint_jump_m {
            self.fault(error_code::SETPOINT_JUMP);
            return;
        }
        self.target = pose;
        self.applied_seq = seq;
        self.last_setpoint_ns = now_ns;
        self.counters.setpoints_applied += 1;
    }

    fn fault(&mut self, code: u8) {
        self.error = code;
        self.brake = (
            self.config.quick_stop_decel_m_s2,
            self.config.quick_stop_angular_decel_rad_s2,
        );
        self.set_state(ArmState::Fault);
    }

    fn set_state(&mut self, state: ArmState) {
        if state != self.state {
            self.state = state;
            self.status_pending = true;
        }
    }

    fn send(&mut self, frame: &CanFrame) -> Result<(), EmulatorError> {
        self.bus
            .transmit(frame)
            .map_err(|source| EmulatorError::Can {
                device: DEVICE,
                source,
            })
    }

    fn send_status(&mut self) -> Result<(), EmulatorError> {
        let quick_stops = (self.counters.quick_stops % 256) as u8;
        let frame = self
            .config
            .layout
            .status(self.state, self.error, self.applied_seq, quick_stops)
            .map_err(|e| EmulatorError::Encode {
                device: DEVICE,
                detail: e.to_string(),
            })?;
        self.status_pending = false;
        self.send(&frame)
    }

    fn send_feedback(&mut self) -> Result<(), EmulatorError> {
        let frames = self
            .config
            .layout
            .feedback(&self.tcp.pose, self.feedback_seq)
            .map_err(|e| EmulatorError::Encode {
                device: DEVICE,
                detail: e.to_string(),
            })?;
        self.feedback_seq = (self.feedback_seq + 1) % SEQ_MODULO;
        for frame in &frames {
            self.send(frame)?;
        }
        Ok(())
    }

    /// The state the arm is in (as it reports it).
    pub fn state(&self) -> ArmState {
        self.state
    }

    /// The error code it reports (`error_code::NONE` unless faulted).
    pub fn error(&self) -> u8 {
        self.error
    }

    /// The measured TCP pose, robot frame.
    pub fn tcp_pose(&self) -> Pose {
        self.tcp.pose
    }

    /// TCP linear speed, m/s.
    pub fn tcp_speed_m_s(&self) -> f64 {
        norm(self.tcp.velocity)
    }

    /// The setpoint the arm is following.
    pub fn target(&self) -> Pose {
        self.target
    }

    /// The first QUICK_STOP received, if any.
    pub fn first_quick_stop(&self) -> Option<QuickStopRecord> {
        self.first_quick_stop
    }

    /// What the arm received so far.
    pub fn counters(&self) -> ArmCounters {
        self.counters
    }

    /// The configuration.
    pub fn config(&self) -> &ArmConfig {
        &self.config
    }

    /// The transport, e.g. to read its counters.
    pub fn bus(&self) -> &B {
        &self.bus
    }

    /// Gives the transport back.
    pub fn into_bus(self) -> B {
        self.bus
    }
}
