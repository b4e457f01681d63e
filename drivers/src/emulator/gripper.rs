//! The parallel-jaw gripper, device side: a Modbus RTU server of the register map in
//! [`crate::protocol::gripper`] over any [`SerialLink`].
//!
//! `step(now_ns)` first advances the jaws to `now_ns`, then serves every request that has
//! arrived (answering in the same step, as a device with a short turnaround would), then
//! writes what the line accepts of its 256-byte transmit FIFO. A response that does not fit
//! in the FIFO is dropped whole and counted.
//!
//! Behaviour, as the family describes it:
//!
//! * A rising edge of `rACT` starts activation (`gSTA` 1) that completes after
//!   [`GripperEmulatorConfig::activation_time_ns`] with the jaws fully open (`gSTA` 3,
//!   `gOBJ` 3). `rACT` 0 resets: motion stops, faults clear, `gSTA` 0.
//! * With activation complete, a write with `rGTO` 1 moves the jaws towards `rPR` at the
//!   speed `rSP` (a constant-speed profile, the limit the device enforces); `rGTO` 0 stops
//!   them where they are (`gOBJ` then reads 3 unless an object is held).
//! * An object set with [`GripperEmulator::set_object_width`] stands between the jaws (if
//!   it is no wider than their opening; a wider one is not between them): a
//!   closing move whose target is narrower stops at its width with `gOBJ` 2 (contact while
//!   closing) and the motor current of the requested force. Removing the object while it is
//!   held lets the jaws close on to their target (`gOBJ` 3: object lost). Contact while
//!   opening (`gOBJ` 1, an inside grip) is decoded by the host but not produced here.
//! * A motion request before activation completes sets fault 0x05 (or 0x07 without
//!   `rACT`) and is ignored; the next accepted command clears it.
//!
//! | fault injection | effect |
//! | --- | --- |
//! | [`GripperEmulator::inject_fault`] | reports the fault code; from 0x08 on the jaws stop and commands are ignored until a reset |
//! | [`GripperEmulator::answer_with_exception`] | the next requests get this Modbus exception instead of being served |
//! | [`GripperEmulator::drop_responses`] | the next requests are served but not answered |
//! | [`GripperEmulator::corrupt_responses`] | the next responses go out with a wrong CRC |
//! | [`GripperEmulator::inject_garbage`] | bytes go out before the next response |
//!
//! Requests for other units are ignored; broadcasts (unit 0) are served and not answered.
//! `step` does not allocate.
//!
//! **Time scale.** A virtual cell that runs faster than real time steps the emulator with
//! wall time and sets [`GripperEmulatorConfig::time_scale`] `K`: the jaws move, and
//! activation completes, `K` times faster (the elapsed wall time is multiplied by `K` for
//! them), while the Modbus framing (t3.5 silences) keeps wall time.

use super::EmulatorError;
use super::tx_fifo::TxFifo;
use crate::protocol::gripper::{
    Activation, BLOCK_LEN, COMMAND_BASE, CURRENT_A_PER_COUNT, CommandRegisters, DEFAULT_BAUD,
    DEFAULT_UNIT, GripperFault, GripperSpec, ObjectStatus, R_ACT, R_GTO, STATUS_BASE,
    StatusRegisters,
};
use crate::protocol::modbus_rtu::{
    BROADCAST, DecodeError, DecoderStats, ExceptionCode, MAX_UNIT, Registers, Request,
    RequestDecoder, Response, encode_response,
};
use crate::serial::SerialLink;

const DEVICE: &str = "gripper (Modbus RTU)";
/// Size of the emulated transmit FIFO.
pub const TX_FIFO_LEN: usize = 256;

/// Current while the jaws move freely, A.
const MOVING_CURRENT_A: f32 = 0.15;
/// Current while squeezing at the weakest force, A.
const GRIP_CURRENT_MIN_A: f32 = 0.05;
/// Extra current at the strongest force, A.
const GRIP_CURRENT_SPAN_A: f32 = 0.55;

/// Static configuration of the emulated gripper.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperEmulatorConfig {
    /// Unit address, 1–247.
    pub unit: u8,
    /// Line speed (sets the decoder's t3.5).
    pub baud: u32,
    /// The model's ranges.
    pub spec: GripperSpec,
    /// How long activation takes (in cell time: divided by `time_scale` in wall time).
    pub activation_time_ns: u64,
    /// Cell time per wall time of the jaws' motion and of activation (not of the Modbus
    /// framing): 1 = real time. Finite, in (0, 1000].
    pub time_scale: f64,
}

impl Default for GripperEmulatorConfig {
    /// Unit 9 at 115200 baud, 2F-85 ranges, activation in 0.5 s, real time.
    fn default() -> Self {
        Self {
            unit: DEFAULT_UNIT,
            baud: DEFAULT_BAUD,
            spec: GripperSpec::TWO_F_85,
            activation_time_ns: 500_000_000,
            time_scale: 1.0,
        }
    }
}

/// Counters of the emulator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GripperEmulatorStats {
    /// Requests addressed to this unit (or broadcast) that decoded.
    pub requests: u64,
    /// Responses queued (exceptions and corrupt ones included).
    pub responses: u64,
    /// Exception responses queued (injected or earned).
    pub exceptions: u64,
    /// Responses withheld by [`GripperEmulator::drop_responses`].
    pub dropped: u64,
    /// Responses dropped because the FIFO was full.
    pub overflowed: u64,
    /// The request decoder's counters.
    pub decoder: DecoderStats,
}

/// An emulated electric parallel-jaw gripper on a serial line.
#[derive(Debug)]
pub struct GripperEmulator<L: SerialLink> {
    link: L,
    config: GripperEmulatorConfig,
    decoder: RequestDecoder,
    fifo: TxFifo<TX_FIFO_LEN>,
    command: CommandRegisters,
    activation: Activation,
    activation_done_ns: u64,
    opening_m: f32,
    target_m: f32,
    speed_m_s: f32,
    moving: bool,
    object: ObjectStatus,
    fault: GripperFault,
    object_width_m: Option<f32>,
    last_step_ns: Option<u64>,
    exception: Option<(ExceptionCode, u32)>,
    drop_remaining: u32,
    corrupt_remaining: u32,
    stats: GripperEmulatorStats,
}

impl<L: SerialLink> GripperEmulator<L> {
    /// A gripper in reset, jaws fully open, serving `link`.
    pub fn new(link: L, config: GripperEmulatorConfig) -> Result<Self, EmulatorError> {
        let invalid = |detail: &str| EmulatorError::Config {
            device: DEVICE,
            detail: detail.to_owned(),
        };
        if config.unit == BROADCAST || config.unit > MAX_UNIT {
            return Err(invalid("unit address must be 1-247"));
        }
        if config.baud == 0 {
            return Err(invalid("baud rate must be greater than zero"));
        }
        if !config.spec.is_valid() {
            return Err(invalid(
                "gripper spec ranges must be finite, non-negative and non-empty",
            ));
        }
        if !(config.time_scale.is_finite()
            && config.time_scale > 0.0
            && config.time_scale <= 1000.0)
        {
            return Err(invalid("time_scale must be finite and in (0, 1000]"));
        }
        Ok(Self {
            link,
            config,
            decoder: RequestDecoder::new(config.baud),
            fifo: TxFifo::new(),
            command: CommandRegisters::default(),
            activation: Activation::Reset,
            activation_done_ns: 0,
            opening_m: config.spec.stroke_m,
            target_m: config.spec.stroke_m,
            speed_m_s: config.spec.min_speed_m_s,
            moving: false,
            object: ObjectStatus::Moving,
            fault: GripperFault::None,
            object_width_m: None,
            last_step_ns: None,
            exception: None,
            drop_remaining: 0,
            corrupt_remaining: 0,
            stats: GripperEmulatorStats::default(),
        })
    }

    /// Advances the jaws to `now_ns`, serves the requests that arrived, and writes what the
    /// line accepts. Returns how many requests were served.
    pub fn step(&mut self, now_ns: u64) -> Result<usize, EmulatorError> {
        self.advance(now_ns);
        let mut served = 0;
        let mut buf = [0u8; 64];
        // Bounded: a few buffers' worth per step.
        for _ in 0..16 {
            let room = self.decoder.space().min(buf.len());
            let n = if room == 0 {
                0
            } else {
                self.link
                    .read(&mut buf[..room])
                    .map_err(|source| EmulatorError::Serial {
                        device: DEVICE,
                        source,
                    })?
            };
            self.decoder.push(&buf[..n], now_ns);
            while let Some(request) = self.decoder.next_request(now_ns) {
                if self.serve(request, now_ns) {
                    served += 1;
                }
            }
            if n == 0 {
                break;
            }
        }
        self.flush()?;
        Ok(served)
    }

    /// Places an object of width `width_m` between the jaws (`None`: nothing).
    pub fn set_object_width(&mut self, width_m: Option<f32>) {
        self.object_width_m = width_m.filter(|w| w.is_finite() && *w >= 0.0);
    }

    /// Fault: reports `fault`; from 0x08 on the jaws stop and commands are ignored until a
    /// reset (`rACT` 0).
    pub fn inject_fault(&mut self, fault: GripperFault) {
        self.fault = fault;
        if fault.is_major() {
            self.moving = false;
        }
    }

    /// Fault: the next `requests` requests for this unit are answered with `code` and not
    /// served.
    pub fn answer_with_exception(&mut self, code: ExceptionCode, requests: u32) {
        self.exception = (requests > 0).then_some((code, requests));
    }

    /// Fault: the next `responses` requests are served but not answered.
    pub fn drop_responses(&mut self, responses: u32) {
        self.drop_remaining = responses;
    }

    /// Fault: the next `responses` responses go out with a wrong CRC.
    pub fn corrupt_responses(&mut self, responses: u32) {
        self.corrupt_remaining = responses;
    }

    /// Fault: queues garbage to go out before the next response; returns how many bytes
    /// fitted in the FIFO.
    pub fn inject_garbage(&mut self, bytes: &[u8]) -> usize {
        self.fifo.push_some(bytes)
    }

    /// The jaw opening now, m.
    pub fn opening_m(&self) -> f32 {
        self.opening_m
    }

    /// Whether the jaws are moving.
    pub fn is_moving(&self) -> bool {
        self.moving
    }

    /// Activation state.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// Object detection state.
    pub fn object_status(&self) -> ObjectStatus {
        self.object
    }

    /// The fault reported.
    pub fn fault(&self) -> GripperFault {
        self.fault
    }

    /// The command registers as last written.
    pub fn command(&self) -> CommandRegisters {
        self.command
    }

    /// The status registers as a read would return them now.
    pub fn status_registers(&self) -> StatusRegisters {
        let spec = &self.config.spec;
        let current_a = if self.moving {
            MOVING_CURRENT_A
        } else if self.object.object_detected() && self.command.action & R_GTO != 0 {
            GRIP_CURRENT_MIN_A + GRIP_CURRENT_SPAN_A * f32::from(self.command.force) / 255.0
        } else {
            0.0
        };
        StatusRegisters {
            activated: self.command.action & R_ACT != 0,
            go_to: self.command.action & R_GTO != 0,
            activation: self.activation,
            object: self.object,
            fault: self.fault.raw(),
            position_request: self.command.position,
            position: spec
                .opening_to_raw(self.opening_m.clamp(0.0, spec.stroke_m))
                .unwrap_or(0),
            current: (current_a / CURRENT_A_PER_COUNT).round().clamp(0.0, 255.0) as u8,
        }
    }

    /// Counters.
    pub fn stats(&self) -> GripperEmulatorStats {
        GripperEmulatorStats {
            decoder: self.decoder.stats(),
            ..self.stats
        }
    }

    /// Bytes waiting in the FIFO.
    pub fn pending_bytes(&self) -> usize {
        self.fifo.len()
    }

    /// The transport.
    pub fn link(&self) -> &L {
        &self.link
    }

    /// Gives the transport back.
    pub fn into_link(self) -> L {
        self.link
    }

    /// The jaw motion from the last step to `now_ns` (wall time; the jaws move `time_scale`
    /// times that).
    fn advance(&mut self, now_ns: u64) {
        let dt_s = match self.last_step_ns {
            Some(last) => now_ns.saturating_sub(last) as f64 * 1e-9 * self.config.time_scale,
            None => 0.0,
        };
        self.last_step_ns = Some(self.last_step_ns.map_or(now_ns, |l| l.max(now_ns)));
        if self.activation == Activation::InProgress && now_ns >= self.activation_done_ns {
            self.activation = Activation::Complete;
            self.opening_m = self.config.spec.stroke_m;
            self.target_m = self.opening_m;
            self.object = ObjectStatus::AtPosition;
        }
        // A held object that went away: the jaws close on to their target.
        if self.object == ObjectStatus::ContactClosing
            && self.command.action & R_GTO != 0
            && !self.fault.is_major()
            && !self.blocked_closing()
        {
            self.moving = true;
            self.object = ObjectStatus::Moving;
        }
        if !self.moving {
            return;
        }
        let step = (f64::from(self.speed_m_s) * dt_s) as f32;
        let closing = self.target_m < self.opening_m;
        let mut next = if closing {
            (self.opening_m - step).max(self.target_m)
        } else {
            (self.opening_m + step).min(self.target_m)
        };
        if closing
            && let Some(w) = self.object_width_m
            && w <= self.opening_m
            && next <= w
            && self.target_m < w
        {
            next = w;
            self.moving = false;
            self.object = ObjectStatus::ContactClosing;
        }
        self.opening_m = next;
        if self.moving && next == self.target_m {
            self.moving = false;
            self.object = ObjectStatus::AtPosition;
        }
    }

    /// Whether the jaws rest on the object (if any) and their target is narrower than it.
    fn blocked_closing(&self) -> bool {
        self.object_width_m
            .is_some_and(|w| self.target_m < w && (self.opening_m - w).abs() <= 1e-6)
    }

    /// Serves one decoded request; returns whether it was for this unit.
    fn serve(
        &mut self,
        request: Result<crate::protocol::modbus_rtu::RequestFrame, DecodeError>,
        now_ns: u64,
    ) -> bool {
        let (unit, outcome) = match request {
            Ok(frame) => (frame.unit, Ok(frame.request)),
            Err(DecodeError::UnsupportedFunction { unit, function }) => {
                (unit, Err((function, ExceptionCode::IllegalFunction)))
            }
            Err(DecodeError::InvalidRequest {
                unit,
                function,
                exception,
                ..
            }) => (unit, Err((function, exception))),
            // Bad frames are counted by the decoder and never answered.
            Err(_) => return false,
        };
        if unit != self.config.unit && unit != BROADCAST {
            return false;
        }
        self.stats.requests += 1;
        let function = match &outcome {
            Ok(r) => r.function(),
            Err((f, _)) => *f,
        };
        let response = if let Some((code, left)) = self.exception {
            self.exception = (left > 1).then_some((code, left - 1));
            Response::Exception { function, code }
        } else {
            match outcome {
                Ok(request) => self.execute(request, now_ns),
                Err((function, code)) => Response::Exception { function, code },
            }
        };
        if unit == BROADCAST {
            return true;
        }
        if self.drop_remaining > 0 {
            self.drop_remaining -= 1;
            self.stats.dropped += 1;
            return true;
        }
        if matches!(response, Response::Exception { .. }) {
            self.stats.exceptions += 1;
        }
        let Ok(mut adu) = encode_response(self.config.unit, &response) else {
            // Not expected: every response built here is encodable.
            return true;
        };
        if self.corrupt_remaining > 0 {
            self.corrupt_remaining -= 1;
            if let Some(last) = adu.as_bytes_mut().last_mut() {
                *last ^= 0xFF;
            }
        }
        if self.fifo.push_whole(adu.as_bytes()) {
            self.stats.responses += 1;
        } else {
            self.stats.overflowed += 1;
        }
        true
    }

    /// Carries out a request on the register map.
    fn execute(&mut self, request: Request, now_ns: u64) -> Response {
        let function = request.function();
        let illegal = |code| Response::Exception { function, code };
        let in_block = |base: u16, address: u16, count: usize| {
            address >= base && usize::from(address - base) + count <= usize::from(BLOCK_LEN)
        };
        match request {
            Request::ReadHoldingRegisters { address, count } => {
                if !in_block(COMMAND_BASE, address, usize::from(count)) {
                    return illegal(ExceptionCode::IllegalDataAddress);
                }
                Response::ReadHoldingRegisters {
                    values: slice(self.command.to_registers(), address - COMMAND_BASE, count),
                }
            }
            Request::ReadInputRegisters { address, count } => {
                if !in_block(STATUS_BASE, address, usize::from(count)) {
                    return illegal(ExceptionCode::IllegalDataAddress);
                }
                Response::ReadInputRegisters {
                    values: slice(
                        self.status_registers().to_registers(),
                        address - STATUS_BASE,
                        count,
                    ),
                }
            }
            Request::WriteSingleRegister { address, value } => {
                if !in_block(COMMAND_BASE, address, 1) {
                    return illegal(ExceptionCode::IllegalDataAddress);
                }
                let mut regs = self.command.to_registers();
                regs[usize::from(address - COMMAND_BASE)] = value;
                self.apply(CommandRegisters::from_registers(regs), now_ns);
                Response::WriteSingleRegister { address, value }
            }
            Request::WriteMultipleRegisters { address, values } => {
                if !in_block(COMMAND_BASE, address, values.len()) {
                    return illegal(ExceptionCode::IllegalDataAddress);
                }
                let mut regs = self.command.to_registers();
                let start = usize::from(address - COMMAND_BASE);
                for (slot, v) in regs.iter_mut().skip(start).zip(&values) {
                    *slot = *v;
                }
                self.apply(CommandRegisters::from_registers(regs), now_ns);
                Response::WriteMultipleRegisters {
                    address,
                    // At most 3 (checked above).
                    count: values.len() as u16,
                }
            }
        }
    }

    /// A new command block.
    fn apply(&mut self, new: CommandRegisters, now_ns: u64) {
        let was_active = self.command.action & R_ACT != 0;
        self.command = new;
        let act = new.action & R_ACT != 0;
        let go_to = new.action & R_GTO != 0;
        if !act {
            // Reset.
            self.activation = Activation::Reset;
            self.fault = if go_to {
                GripperFault::NotActivated
            } else {
                GripperFault::None
            };
            self.moving = false;
            self.object = ObjectStatus::Moving;
            return;
        }
        if !was_active {
            self.activation = Activation::InProgress;
            let wall_ns = self.config.activation_time_ns as f64 / self.config.time_scale;
            self.activation_done_ns = now_ns.saturating_add(wall_ns.round() as u64);
            self.fault = GripperFault::None;
            self.moving = false;
            self.object = ObjectStatus::Moving;
            if self.config.activation_time_ns == 0 {
                self.advance(now_ns);
            }
        }
        if self.fault.is_major() {
            return;
        }
        if self.activation != Activation::Complete {
            if go_to {
                self.fault = GripperFault::ActivationIncomplete;
            }
            return;
        }
        self.fault = GripperFault::None;
        let spec = self.config.spec;
        if go_to {
            self.target_m = spec.opening_from_raw(new.position);
            self.speed_m_s = spec.speed_from_raw(new.speed);
            self.moving = self.target_m != self.opening_m && !self.blocked_closing();
            self.object = if self.moving {
                ObjectStatus::Moving
            } else if self.blocked_closing() {
                ObjectStatus::ContactClosing
            } else {
                ObjectStatus::AtPosition
            };
        } else {
            self.moving = false;
            if self.object == ObjectStatus::Moving {
                self.object = ObjectStatus::AtPosition;
            }
        }
    }

    fn flush(&mut self) -> Result<(), EmulatorError> {
        self.fifo.flush(&mut self.link, DEVICE)
    }
}

/// `count` registers of a block from `offset` (bounds checked by the caller).
fn slice(block: [u16; 3], offset: u16, count: u16) -> Registers {
    block
        .iter()
        .skip(usize::from(offset))
        .take(usize::from(count))
        .copied()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serial::SerialError;

    /// A line that takes everything and delivers nothing.
    #[derive(Debug)]
    struct Sink;

    impl SerialLink for Sink {
        fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError> {
            Ok(bytes.len())
        }
        fn read(&mut self, _buf: &mut [u8]) -> Result<usize, SerialError> {
            Ok(0)
        }
    }

    const MS: u64 = 1_000_000;

    fn activated() -> GripperEmulator<Sink> {
        let mut g = GripperEmulator::new(Sink, GripperEmulatorConfig::default()).unwrap();
        g.apply(
            CommandRegisters {
                action: R_ACT,
                ..Default::default()
            },
            0,
        );
        assert_eq!(g.activation(), Activation::InProgress);
        g.advance(500 * MS);
        assert_eq!(g.activation(), Activation::Complete);
        g
    }

    fn go(g: &mut GripperEmulator<Sink>, position: u8, speed: u8, now: u64) {
        g.apply(
            CommandRegisters {
                action: R_ACT | R_GTO,
                position,
                speed,
                force: 128,
            },
            now,
        );
    }

    #[test]
    fn jaws_move_at_the_commanded_speed_and_stop_at_the_target() {
        let mut g = activated();
        // Close fully at 20 mm/s (raw speed 0): 85 mm takes 4.25 s.
        go(&mut g, 255, 0, 500 * MS);
        g.advance(1500 * MS);
        assert!((g.opening_m() - 0.065).abs() < 1e-5, "{}", g.opening_m());
        assert_eq!(g.object_status(), ObjectStatus::Moving);
        g.advance(5000 * MS);
        assert_eq!(g.opening_m(), 0.0);
        assert_eq!(g.object_status(), ObjectStatus::AtPosition);
        assert!(!g.is_moving());
    }

    #[test]
    fn time_scale_speeds_up_the_jaws_and_activation_in_wall_time() {
        let config = GripperEmulatorConfig {
            time_scale: 10.0,
            ..Default::default()
        };
        let mut g = GripperEmulator::new(Sink, config).unwrap();
        g.apply(
            CommandRegisters {
                action: R_ACT,
                ..Default::default()
            },
            0,
        );
        // 0.5 s of cell time is 50 ms of wall time.
        g.advance(49 * MS);
        assert_eq!(g.activation(), Activation::InProgress);
        g.advance(50 * MS);
        assert_eq!(g.activation(), Activation::Complete);
        // Close fully at 20 mm/s (raw speed 0): 85 mm in 4.25 s of cell time, 425 ms of wall.
        go(&mut g, 255, 0, 50 * MS);
        g.advance(150 * MS);
        assert!((g.opening_m() - 0.065).abs() < 1e-5, "{}", g.opening_m());
        g.advance(474 * MS);
        assert!(g.is_moving());
        g.advance(476 * MS);
        assert_eq!(g.opening_m(), 0.0);
        assert_eq!(g.object_status(), ObjectStatus::AtPosition);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 1001.0] {
            let config = GripperEmulatorConfig {
                time_scale: bad,
                ..Default::default()
            };
            let err = GripperEmulator::new(Sink, config).unwrap_err().to_string();
            assert!(err.contains("time_scale"), "{bad}: {err}");
        }
    }

    #[test]
    fn closing_on_an_object_stops_at_its_width_and_losing_it_closes() {
        let mut g = activated();
        g.set_object_width(Some(0.04));
        go(&mut g, 255, 255, 500 * MS);
        g.advance(2000 * MS);
        assert_eq!(g.opening_m(), 0.04);
        assert_eq!(g.object_status(), ObjectStatus::ContactClosing);
        assert!(g.status_registers().current > 0);
        g.set_object_width(None);
        g.advance(2001 * MS);
        g.advance(3000 * MS);
        assert_eq!(g.opening_m(), 0.0);
        assert_eq!(g.object_status(), ObjectStatus::AtPosition);
    }

    #[test]
    fn motion_before_activation_is_a_fault_and_ignored() {
        let mut g = GripperEmulator::new(Sink, GripperEmulatorConfig::default()).unwrap();
        g.apply(
            CommandRegisters {
                action: R_GTO,
                position: 255,
                ..Default::default()
            },
            0,
        );
        assert_eq!(g.fault(), GripperFault::NotActivated);
        g.apply(
            CommandRegisters {
                action: R_ACT,
                ..Default::default()
            },
            0,
        );
        go(&mut g, 255, 255, 10 * MS);
        assert_eq!(g.fault(), GripperFault::ActivationIncomplete);
        g.advance(100 * MS);
        assert!(!g.is_moving());
    }

    #[test]
    fn a_major_fault_stops_the_jaws_until_a_reset() {
        let mut g = activated();
        go(&mut g, 255, 0, 500 * MS);
        g.advance(600 * MS);
        g.inject_fault(GripperFault::Overcurrent);
        let held = g.opening_m();
        g.advance(900 * MS);
        assert_eq!(g.opening_m(), held);
        go(&mut g, 0, 0, 900 * MS);
        g.advance(1200 * MS);
        assert_eq!(g.opening_m(), held, "commands ignored");
        g.apply(CommandRegisters::default(), 1200 * MS);
        assert_eq!(g.fault(), GripperFault::None);
        assert_eq!(g.activation(), Activation::Reset);
    }

    /// An in-memory line: bytes to deliver, bytes written.
    #[derive(Debug, Default)]
    struct Script {
        rx: std::collections::VecDeque<u8>,
        tx: Vec<u8>,
    }

    impl SerialLink for Script {
        fn write(&mut self, bytes: &[u8]) -> Result<usize, SerialError> {
            self.tx.extend_from_slice(bytes);
            Ok(bytes.len())
        }
        fn read(&mut self, buf: &mut [u8]) -> Result<usize, SerialError> {
            let n = buf.len().min(self.rx.len());
            for (slot, b) in buf.iter_mut().zip(self.rx.drain(..n)) {
                *slot = b;
            }
            Ok(n)
        }
    }

    proptest::proptest! {
        #[test]
        fn arbitrary_bytes_never_panic_and_a_request_after_a_silence_is_answered(
            noise in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..600),
        ) {
            use crate::protocol::modbus_rtu::{ResponseDecoder, encode_request};
            let mut g = GripperEmulator::new(Script::default(), GripperEmulatorConfig::default()).unwrap();
            g.link.rx.extend(noise.iter().copied());
            g.step(0).unwrap();
            g.step(MS).unwrap();
            g.step(10 * MS).unwrap();
            g.link.tx.clear();
            let request = encode_request(9, &Request::ReadInputRegisters { address: STATUS_BASE, count: 3 }).unwrap();
            g.link.rx.extend(request.as_bytes().iter().copied());
            g.step(10 * MS).unwrap();
            let mut d = ResponseDecoder::new(DEFAULT_BAUD);
            d.push(&g.link.tx, 10 * MS);
            let got = d.next_response(10 * MS);
            proptest::prop_assert!(
                matches!(&got, Some(Ok(f)) if matches!(f.response, Response::ReadInputRegisters { .. })),
                "{:?}", got
            );
        }
    }

    /// Sends one request frame to a scripted emulator and decodes what came back.
    fn exchange(g: &mut GripperEmulator<Script>, frame: &[u8], now: u64) -> Option<Response> {
        use crate::protocol::modbus_rtu::ResponseDecoder;
        g.link.tx.clear();
        g.link.rx.extend(frame.iter().copied());
        g.step(now).unwrap();
        let mut d = ResponseDecoder::new(DEFAULT_BAUD);
        d.push(&g.link.tx, now);
        d.next_response(now).map(|r| r.unwrap().response)
    }

    #[test]
    fn the_register_map_is_served_with_modbus_exceptions_for_the_rest() {
        use crate::protocol::modbus_rtu::{crc16_modbus, encode_request};
        let mut g =
            GripperEmulator::new(Script::default(), GripperEmulatorConfig::default()).unwrap();
        let req = |unit, r: Request| encode_request(unit, &r).unwrap().as_bytes().to_vec();
        // Write single register 1000: activate.
        let got = exchange(
            &mut g,
            &req(
                9,
                Request::WriteSingleRegister {
                    address: 1000,
                    value: 0x0100,
                },
            ),
            0,
        );
        assert_eq!(
            got,
            Some(Response::WriteSingleRegister {
                address: 1000,
                value: 0x0100
            })
        );
        assert_eq!(g.activation(), Activation::InProgress);
        // Read back the command block.
        let got = exchange(
            &mut g,
            &req(
                9,
                Request::ReadHoldingRegisters {
                    address: 1000,
                    count: 3,
                },
            ),
            10 * MS,
        );
        assert_eq!(
            got,
            Some(Response::ReadHoldingRegisters {
                values: [0x0100, 0, 0].into_iter().collect()
            })
        );
        // Part of the status block: gSTA 1 (in progress), gACT.
        let got = exchange(
            &mut g,
            &req(
                9,
                Request::ReadInputRegisters {
                    address: 2000,
                    count: 1,
                },
            ),
            20 * MS,
        );
        assert_eq!(
            got,
            Some(Response::ReadInputRegisters {
                values: [0x1100].into_iter().collect()
            })
        );
        // Outside the map: illegal data address.
        for r in [
            Request::ReadInputRegisters {
                address: 2001,
                count: 3,
            },
            Request::ReadHoldingRegisters {
                address: 2000,
                count: 1,
            },
            Request::WriteSingleRegister {
                address: 1003,
                value: 0,
            },
        ] {
            let function = r.function();
            assert_eq!(
                exchange(&mut g, &req(9, r), 30 * MS),
                Some(Response::Exception {
                    function,
                    code: ExceptionCode::IllegalDataAddress
                })
            );
        }
        // An unsupported function (0x01 read coils): illegal function.
        let mut coils = vec![9, 0x01, 0, 0, 0, 8];
        coils.extend_from_slice(&crc16_modbus(&coils).to_le_bytes());
        assert_eq!(
            exchange(&mut g, &coils, 40 * MS),
            Some(Response::Exception {
                function: 1,
                code: ExceptionCode::IllegalFunction
            })
        );
        // Another unit, and a broadcast write: served silently or not at all.
        assert_eq!(
            exchange(
                &mut g,
                &req(
                    5,
                    Request::WriteSingleRegister {
                        address: 1000,
                        value: 0
                    }
                ),
                50 * MS
            ),
            None
        );
        assert_eq!(g.activation(), Activation::InProgress);
        assert_eq!(
            exchange(
                &mut g,
                &req(
                    0,
                    Request::WriteSingleRegister {
                        address: 1000,
                        value: 0
                    }
                ),
                60 * MS
            ),
            None
        );
        assert_eq!(
            g.activation(),
            Activation::Reset,
            "the broadcast reset was carried out"
        );
        assert_eq!(g.stats().exceptions, 4);
    }

    #[test]
    fn config_is_checked() {
        let bad = GripperEmulatorConfig {
            unit: 0,
            ..Default::default()
        };
        let err = GripperEmulator::new(Sink, bad).unwrap_err().to_string();
        assert!(err.contains("gripper") && err.contains("1-247"), "{err}");
    }
}
