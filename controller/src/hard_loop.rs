//! The hard loop: read → update → write at a fixed period on absolute deadlines.
//!
//! Each iteration drains every frame from the buses and the serial line, every heartbeat and
//! motion request, runs [`ControllerCore::tick`], sends what the core queued, and publishes
//! the state. The gripper (optional, Modbus RTU on its own serial line) is polled once per
//! iteration: its driver moves bytes, matches responses and reports statuses and errors to
//! the core, and takes the commands the core queued. Between iterations, with
//! [`WaitStrategy::SpinPoll`], it keeps draining the
//! sensor inputs, so a trip is turned into a quick-stop within microseconds: that is the
//! sensor-abort path ([`HardLoop::poll_sensors`]). Every setpoint that went onto the arm bus
//! is reported to the core with its wire sequence number
//! ([`ControllerCore::on_setpoint_sent`]): the arm's `applied_seq` and following error are
//! judged against it.
//!
//! Real-time budget: everything here is allocated and opened in [`HardLoop::new`]; the
//! cyclic calls do bounded work (at most [`MAX_FRAMES_PER_DRAIN`] frames per bus per call),
//! never allocate, never lock, and never log (tests/no_alloc.rs proves the first).

use crate::admission::RequestAdmission;
use crate::clock::Clock;
use crate::config::{Resolved, WaitStrategy};
use crate::core::{ControllerCore, GripperCommand, Outbox};
use crate::stats::LoopStatistics;
use drivers::can::{CanBus, CanFrame};
use drivers::protocol::arm_can::{ArmCanLayout, ArmReportDecoder, StopReason};
use drivers::protocol::gripper::Gripper;
use drivers::protocol::pack::SEQ_MODULO;
use drivers::protocol::proximity_can::{ProximityCanError, ProximityCanLayout};
use drivers::protocol::proximity_serial::SerialFrameDecoder;
use drivers::serial::SerialLink;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use shm_schema::{
    AbortEvent, CellBus, ControllerState, Heartbeat, MotionRequest, Stamp, catalogue, wake,
};
use std::sync::atomic::{AtomicBool, Ordering};

/// Bound on frames taken from one bus in one call, so a babbling node cannot stall the loop.
pub const MAX_FRAMES_PER_DRAIN: usize = 256;
/// Iterations before the loop enters its allocation-free cyclic section.
pub const WARM_UP_ITERATIONS: u32 = 100;
/// Bound on requests and heartbeats taken per iteration.
const MAX_MESSAGES_PER_DRAIN: usize = 32;

/// Why the loop could not be built.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    #[error(transparent)]
    Bus(#[from] shm_schema::BusError),
    #[error(transparent)]
    Can(#[from] drivers::can::CanError),
    #[error(transparent)]
    Serial(#[from] drivers::serial::SerialError),
    #[error(transparent)]
    Gripper(#[from] drivers::protocol::gripper::GripperError),
    #[error("configuration: {0}")]
    Config(String),
}

/// The iceoryx2 ports of the controller.
pub struct ControllerPorts {
    requests: Subscriber<ipc::Service, MotionRequest, ()>,
    heartbeats: Subscriber<ipc::Service, Heartbeat, ()>,
    state: Publisher<ipc::Service, ControllerState, ()>,
    aborts: Publisher<ipc::Service, AbortEvent, ()>,
    wake: Notifier<ipc::Service>,
    heartbeat_out: Publisher<ipc::Service, Heartbeat, ()>,
}

impl ControllerPorts {
    pub fn open(bus: &CellBus) -> Result<Self, LoopError> {
        Ok(Self {
            requests: bus.subscriber(&catalogue::MOTION_REQUESTS)?,
            heartbeats: bus.subscriber(&catalogue::SUPERVISOR_HEARTBEAT)?,
            state: bus.publisher(&catalogue::CONTROLLER_STATE)?,
            aborts: bus.publisher(&catalogue::ABORT_EVENTS)?,
            wake: bus.notifier(&catalogue::CONTROLLER_WAKE)?,
            heartbeat_out: bus.publisher(&catalogue::CONTROLLER_HEARTBEAT)?,
        })
    }
}

/// Counters of the I/O layer (the core counts the rest).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IoCounters {
    pub malformed_frames: u64,
    pub transmit_errors: u64,
    pub receive_errors: u64,
    pub publish_errors: u64,
    /// Bus-off and error-passive reports of the CAN interfaces.
    pub bus_faults: u64,
}

/// The sensor inputs: CAN, serial, or both.
pub struct SensorInputs<B, S> {
    pub can: Option<B>,
    pub serial: Option<S>,
}

/// The controller with its transports and ports.
pub struct HardLoop<B: CanBus, S: SerialLink> {
    core: ControllerCore,
    sensors: SensorInputs<B, S>,
    /// `None` when the arm shares the sensor bus.
    arm_bus: Option<B>,
    ports: ControllerPorts,
    proximity: ProximityCanLayout,
    arm_layout: ArmCanLayout,
    arm_decoder: ArmReportDecoder,
    serial_decoder: SerialFrameDecoder,
    serial_buf: [u8; 64],
    /// The gripper's driver, on its own serial line.
    gripper: Option<Gripper<S>>,
    /// A gripper command was handed to the driver and not yet acknowledged (or failed).
    gripper_command_outstanding: bool,
    pending_quick_stop: Option<StopReason>,
    quick_stop_seq: u8,
    control_seq: u8,
    setpoint_seq: u8,
    state_seq: u64,
    abort_seq: u64,
    heartbeat_seq: u64,
    io: IoCounters,
    stats: LoopStatistics,
    last_tick_ns: u64,
    /// Request admission: the one trusted writer, request age and id order.
    admission: RequestAdmission,
}

impl<B: CanBus, S: SerialLink> HardLoop<B, S> {
    /// Builds the loop; `arm_bus = None` means the arm is on the sensor CAN bus.
    /// `gripper_link` is the gripper's serial line: required when `cfg.gripper` is set,
    /// refused otherwise.
    pub fn new(
        cfg: Resolved,
        sensors: SensorInputs<B, S>,
        arm_bus: Option<B>,
        gripper_link: Option<S>,
        ports: ControllerPorts,
        realtime_flags: u32,
        now_ns: u64,
    ) -> Result<Self, LoopError> {
        if arm_bus.is_none() && sensors.can.is_none() {
            return Err(LoopError::Config("no CAN bus for the arm".into()));
        }
        let gripper = match (cfg.gripper.as_ref(), gripper_link) {
            (Some(g), Some(link)) => Some(Gripper::new(link, g.driver)?),
            (None, None) => None,
            (Some(g), None) => {
                return Err(LoopError::Config(format!(
                    "gripper configured on {:?} but no serial line given",
                    g.serial_port
                )));
            }
            (None, Some(_)) => {
                return Err(LoopError::Config(
                    "a gripper serial line given but no [gripper] configured".into(),
                ));
            }
        };
        let proximity = ProximityCanLayout {
            base_id: cfg.sensor_can_base_id,
            count: cfg.sensor_count,
        };
        proximity
            .validate()
            .map_err(|e| LoopError::Config(e.to_string()))?;
        let arm_layout = ArmCanLayout {
            base_id: cfg.arm_can_base_id,
        };
        arm_layout
            .validate()
            .map_err(|e| LoopError::Config(e.to_string()))?;
        let period = cfg.period_ns;
        let admission = RequestAdmission::new(cfg.max_request_age_ns);
        Ok(Self {
            core: ControllerCore::new(cfg),
            sensors,
            arm_bus,
            ports,
            proximity,
            arm_layout,
            arm_decoder: ArmReportDecoder::new(arm_layout),
            serial_decoder: SerialFrameDecoder::new(),
            serial_buf: [0; 64],
            gripper,
            gripper_command_outstanding: false,
            pending_quick_stop: None,
            quick_stop_seq: 0,
            control_seq: 0,
            setpoint_seq: 0,
            state_seq: 0,
            abort_seq: 0,
            heartbeat_seq: 0,
            io: IoCounters::default(),
            stats: LoopStatistics::new(period, realtime_flags),
            last_tick_ns: now_ns,
            admission,
        })
    }

    pub fn core(&self) -> &ControllerCore {
        &self.core
    }

    pub fn io_counters(&self) -> IoCounters {
        self.io
    }

    pub fn statistics(&self) -> shm_schema::LoopStats {
        self.stats.snapshot()
    }

    /// Routes one CAN frame to the sensor or arm decoder.
    fn route(&mut self, frame: &CanFrame, now_ns: u64) {
        match self.proximity.decode(frame) {
            Ok(Some(reading)) => return self.core.on_sensor(reading, now_ns),
            Ok(None) => {}
            Err(e) => {
                if let ProximityCanError::IndexMismatch { sensor, claimed } = e {
                    // A fault of that sensor (its id says one sensor, its payload another).
                    self.core.on_sensor_index_mismatch(sensor, claimed);
                }
                self.io.malformed_frames += 1;
                return;
            }
        }
        match self.arm_decoder.decode(frame) {
            Ok(Some(report)) => self.core.on_arm_report(report, now_ns),
            Ok(None) => {}
            Err(_) => self.io.malformed_frames += 1,
        }
    }

    fn drain_can(&mut self, arm: bool, clock: &impl Clock) {
        for _ in 0..MAX_FRAMES_PER_DRAIN {
            let bus = if arm {
                self.arm_bus.as_mut()
            } else {
                self.sensors.can.as_mut()
            };
            let Some(bus) = bus else { return };
            let got = bus.receive();
            if bus.take_bus_fault().is_some() {
                self.io.bus_faults += 1;
                self.core.on_bus_fault(arm, clock.now_ns());
            }
            match got {
                Ok(Some(frame)) => {
                    let now = clock.now_ns();
                    self.route(&frame, now);
                }
                Ok(None) => return,
                Err(_) => {
                    self.io.receive_errors += 1;
                    return;
                }
            }
        }
    }

    fn drain_serial(&mut self, clock: &impl Clock) {
        let Some(link) = self.sensors.serial.as_mut() else {
            return;
        };
        for _ in 0..8 {
            let space = self.serial_decoder.space().min(self.serial_buf.len());
            let n = match link.read(&mut self.serial_buf[..space]) {
                Ok(n) => n,
                Err(_) => {
                    self.io.receive_errors += 1;
                    return;
                }
            };
            self.serial_decoder.push(&self.serial_buf[..n]);
            let now = clock.now_ns();
            while let Some(result) = self.serial_decoder.next_frame() {
                match result {
                    Ok(reading) => self.core.on_sensor(reading, now),
                    Err(_) => self.io.malformed_frames += 1,
                }
            }
            if n < space {
                return;
            }
        }
    }

    /// The sensor-abort path: drain the sensor inputs and send a quick-stop at once if a
    /// watched sensor tripped. Called continuously between iterations in spin-poll mode.
    pub fn poll_sensors(&mut self, clock: &impl Clock) {
        self.drain_can(false, clock);
        self.drain_serial(clock);
        let out = self.core.take_outbox();
        if !out.is_empty() {
            self.send(out, clock);
        }
        if self.pending_quick_stop.is_some() {
            self.send_quick_stop(clock);
        }
    }

    /// One iteration of the loop at time `now_ns`.
    pub fn iterate(&mut self, now_ns: u64, clock: &impl Clock) {
        self.drain_can(false, clock);
        self.drain_can(true, clock);
        self.drain_serial(clock);
        self.drain_supervisor(clock);
        self.poll_gripper(clock);
        let dt_s = (now_ns.saturating_sub(self.last_tick_ns)) as f64 * 1e-9;
        self.last_tick_ns = now_ns;
        let dt_s = dt_s.clamp(0.0, 4.0 * self.core.config().period_ns as f64 * 1e-9);
        self.core.tick(now_ns, dt_s);
        let out = self.core.take_outbox();
        self.send(out, clock);
        // The sensor-abort path (which also retries a quick-stop the bus refused) also runs between the costlier steps of an iteration, so a
        // trip that arrives mid-iteration waits for one step, not for the whole iteration.
        self.poll_sensors(clock);
        self.publish_state(now_ns);
        self.poll_sensors(clock);
        // Connect late-joining abort subscribers now, not on the abort path (iceoryx2 would
        // otherwise set the connection up inside the first abort's send). Cheap when nothing
        // changed.
        if self.ports.aborts.update_connections().is_err() {
            self.io.publish_errors += 1;
        }
        self.poll_sensors(clock);
    }

    /// One poll of the gripper driver: bytes in and out, a status or an error to the core.
    fn poll_gripper(&mut self, clock: &impl Clock) {
        let Some(g) = self.gripper.as_mut() else {
            return;
        };
        let now = clock.now_ns();
        // A status that arrives while a command is outstanding was read before the command
        // took effect; only later ones show its outcome.
        let settled = !self.gripper_command_outstanding;
        match g.poll(now) {
            Ok(Some(status)) => {
                let ready = g.is_ready();
                self.core.on_gripper_status(&status, ready, settled, now);
            }
            Ok(None) => {}
            Err(e) => self.core.on_gripper_error(&e, now),
        }
        if self.gripper.as_ref().is_some_and(|g| g.is_idle()) {
            self.gripper_command_outstanding = false;
        }
    }

    fn send_gripper(&mut self, command: GripperCommand, clock: &impl Clock) {
        let Some(g) = self.gripper.as_mut() else {
            return;
        };
        let result = match command {
            GripperCommand::Activate => g.activate(),
            GripperCommand::MoveTo {
                opening_m,
                speed_m_s,
                force_n,
            } => g.move_to(opening_m, speed_m_s, force_n),
            GripperCommand::Stop => g.stop(),
        };
        match result {
            Ok(()) => self.gripper_command_outstanding = true,
            Err(e) => {
                let now = clock.now_ns();
                self.core.on_gripper_error(&e, now);
            }
        }
    }

    fn drain_supervisor(&mut self, clock: &impl Clock) {
        for _ in 0..MAX_MESSAGES_PER_DRAIN {
            match self.ports.heartbeats.receive() {
                Ok(Some(hb)) => {
                    // The sender's stamp counts, not the time we read it: the service keeps
                    // its last sample for late joiners, so a restarted controller would
                    // otherwise take a dead supervisor's last heartbeat for a fresh one.
                    // (CLOCK_MONOTONIC is one clock for every process on the host.)
                    let now = clock.now_ns();
                    if hb.schema_fingerprint == shm_schema::SCHEMA_FINGERPRINT
                        && hb.stamp.tov_ns != 0
                    {
                        self.core.on_heartbeat(hb.stamp.tov_ns.min(now));
                        // Its process is the one trusted writer of requests.
                        self.admission.on_heartbeat(hb.payload());
                    }
                }
                Ok(None) => break,
                Err(_) => {
                    self.io.receive_errors += 1;
                    break;
                }
            }
        }
        for _ in 0..MAX_MESSAGES_PER_DRAIN {
            match self.ports.requests.receive() {
                Ok(Some(req)) => {
                    let req = *req.payload();
                    let now = clock.now_ns();
                    // Admission first (sender, age, id order), then the core's judgement.
                    match self.admission.admit(&req, now) {
                        Ok(()) => self.core.on_request(&req, now),
                        Err(n) => self.core.refuse(req.request_id, n.code, n.reason),
                    }
                }
                Ok(None) => break,
                Err(_) => {
                    self.io.receive_errors += 1;
                    break;
                }
            }
        }
    }

    fn arm_bus_mut(&mut self) -> Option<&mut B> {
        match self.arm_bus.as_mut() {
            Some(b) => Some(b),
            None => self.sensors.can.as_mut(),
        }
    }

    fn transmit_arm(&mut self, frame: &CanFrame) -> bool {
        let ok = match self.arm_bus_mut() {
            Some(bus) => bus.transmit(frame).is_ok(),
            None => false,
        };
        if !ok {
            self.io.transmit_errors += 1;
        }
        ok
    }

    fn send_quick_stop(&mut self, clock: &impl Clock) -> Option<u64> {
        let reason = self.pending_quick_stop?;
        self.quick_stop_seq = self.quick_stop_seq.wrapping_add(1);
        let Ok(frame) = self
            .arm_layout
            .quick_stop(reason as u8, self.quick_stop_seq)
        else {
            return None;
        };
        if self.transmit_arm(&frame) {
            self.pending_quick_stop = None;
            Some(clock.now_ns())
        } else {
            None
        }
    }

    fn send(&mut self, out: Outbox, clock: &impl Clock) {
        let mut stop_sent_ns = 0;
        if let Some(reason) = out.quick_stop {
            // Kept pending until the bus takes it: a failed transmit is retried every poll.
            self.pending_quick_stop = Some(reason);
            stop_sent_ns = self.send_quick_stop(clock).unwrap_or(0);
        }
        if let Some(command) = out.control {
            self.control_seq = self.control_seq.wrapping_add(1);
            if let Ok(frame) = self.arm_layout.control(command, self.control_seq) {
                self.transmit_arm(&frame);
            }
        }
        if let Some(pose) = out.setpoint
            && self.pending_quick_stop.is_none()
        {
            self.setpoint_seq = self.setpoint_seq.wrapping_add(1);
            if let Ok(frames) = self.arm_layout.setpoint(&pose, self.setpoint_seq) {
                let mut sent = true;
                for f in &frames {
                    sent &= self.transmit_arm(f);
                }
                if sent {
                    // The core checks the arm's `applied_seq` and following error against
                    // what went out (the wire carries the number modulo 64).
                    let now = clock.now_ns();
                    self.core
                        .on_setpoint_sent(self.setpoint_seq % SEQ_MODULO, &pose, now);
                }
            }
        }
        if let Some(command) = out.gripper {
            // What the core queued in reply (a failed request) goes out with the next send.
            self.send_gripper(command, clock);
        }
        if let Some(mut event) = out.abort {
            event.stop_sent_ns = stop_sent_ns;
            self.abort_seq += 1;
            event.stamp = Stamp {
                tov_ns: event.detected_ns,
                seq: self.abort_seq,
            };
            if self.ports.aborts.send_copy(event).is_err() {
                self.io.publish_errors += 1;
            }
            if self
                .ports
                .wake
                .notify_with_custom_event_id(EventId::new(wake::ABORT))
                .is_err()
            {
                self.io.publish_errors += 1;
            }
        }
        if out.request_done
            && self
                .ports
                .wake
                .notify_with_custom_event_id(EventId::new(wake::REQUEST_DONE))
                .is_err()
        {
            self.io.publish_errors += 1;
        }
    }

    fn publish_state(&mut self, now_ns: u64) {
        let malformed = self.io.malformed_frames
            + self
                .sensors
                .can
                .as_ref()
                .map_or(0, |b| b.malformed_frames())
            + self.arm_bus.as_ref().map_or(0, |b| b.malformed_frames());
        self.stats
            .set_frame_counters(malformed, self.serial_decoder.garbage_bytes());
        self.stats
            .set_delivery_counters(self.admission.counters(), self.io.publish_errors);
        self.state_seq += 1;
        let Ok(sample) = self.ports.state.loan_uninit() else {
            self.io.publish_errors += 1;
            return;
        };
        let mut state = ControllerState {
            stamp: Stamp {
                tov_ns: now_ns,
                seq: self.state_seq,
            },
            mode: 0,
            active_request_id: 0,
            completed_request_id: 0,
            refused_request_id: 0,
            refusal_code: 0,
            refusal: Default::default(),
            commanded_tcp: Default::default(),
            measured_tcp: Default::default(),
            commanded_speed_m_s: 0.0,
            sensors: Default::default(),
            sensor_count: 0,
            aborts: 0,
            supervisor_heartbeat_ns: 0,
            arm_report_ns: 0,
            stats: self.stats.snapshot(),
            gripper: Default::default(),
            time_scale: 1.0,
            arm_fault_cause: 0,
            arm_error_code: 0,
            motion_elapsed_s: 0.0,
        };
        self.core.fill_state(&mut state);
        if sample.write_payload(state).send().is_err() {
            self.io.publish_errors += 1;
        }
        // The controller's own heartbeat rides on the state cadence, at 1/10 of it.
        if self.state_seq % 10 == 1 {
            self.heartbeat_seq += 1;
            let hb = Heartbeat {
                stamp: Stamp {
                    tov_ns: now_ns,
                    seq: self.heartbeat_seq,
                },
                role: shm_schema::ProcessRole::Controller as u32,
                pid: std::process::id(),
                schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
            };
            if self.ports.heartbeat_out.send_copy(hb).is_err() {
                self.io.publish_errors += 1;
            }
        }
    }

    /// Runs until `stop` is set: iterations on absolute deadlines, sensor polling (or sleep)
    /// in between. On exit the arm is told to halt.
    pub fn run(&mut self, clock: &impl Clock, stop: &AtomicBool) {
        let period = self.core.config().period_ns;
        let wait = self.core.config().wait;
        let mut deadline = clock.now_ns();
        // The first iterations connect every port (iceoryx2 allocates for that); from then
        // on the loop runs in a cyclic section (see `rt_alloc`).
        let mut cyclic = None;
        let mut iterations = 0u32;
        let mut spin_nap = SpinNap::new(
            self.core.config().spin_fraction,
            self.core.config().nap_ns,
            clock.now_ns(),
        );
        while !stop.load(Ordering::Relaxed) {
            iterations = iterations.saturating_add(1);
            if iterations == WARM_UP_ITERATIONS {
                cyclic = Some(crate::rt_alloc::CyclicSection::enter());
            }
            let start = clock.now_ns();
            self.iterate(start, clock);
            let end = clock.now_ns();
            let next = deadline + period;
            let missed = end > next;
            self.stats.record(deadline, start, end - start, missed);
            deadline = next;
            if missed {
                // Skip the cycles we lost instead of bursting to catch up.
                let behind = (end - deadline) / period + 1;
                deadline += behind * period;
            }
            match wait {
                WaitStrategy::SpinPoll => {
                    spin_nap.wait_until(clock, deadline, || self.poll_sensors(clock));
                }
                WaitStrategy::Sleep => clock.sleep_until(deadline),
            }
        }
        drop(cyclic);
        self.shutdown(clock);
    }

    /// Stops any motion and halts the arm (used on exit); jaws in motion are told to stop
    /// (best effort: one poll).
    pub fn shutdown(&mut self, clock: &impl Clock) {
        self.pending_quick_stop = Some(StopReason::Requested);
        self.send_quick_stop(clock);
        if let Some(g) = self.gripper.as_mut() {
            let now = clock.now_ns();
            if g.stop().is_ok() {
                let _ = g.poll(now);
            }
        }
        let now = clock.now_ns();
        self.publish_state(now);
    }
}

/// The spin-poll wait: busy-polls between iterations and naps now and then, so that a
/// SCHED_FIFO loop keeps to `spin_fraction` of its CPU.
///
/// The share is kept over the time a nap *really* took, measured on the clock, and carried
/// across iterations (an iteration's own work is time on the CPU too). A nap lasts longer
/// than asked: on this project's VM a 10 µs nap takes 27 µs at the median (timer exits). A
/// slice computed from the asked length would keep the CPU idle about three times longer
/// than `spin_fraction` says, and every trip that lands in a nap waits for it to end.
#[derive(Debug, Clone)]
pub struct SpinNap {
    /// Nap asked for; 0 = spin only.
    nap_ns: u64,
    /// Time to spin per unit of time napped: `f / (1 − f)`.
    spin_per_nap: f64,
    /// When the next nap is due.
    next_nap_ns: u64,
    /// How long a nap really takes: a running mean of the last few, each clamped to
    /// [`nap_ns`, `MAX_NAP_OVERSHOOT` × `nap_ns`] so that one nap that was preempted for
    /// milliseconds neither earns a long stretch of spinning (the kernel would throttle
    /// it) nor stops every later nap near a deadline.
    typical_nap_ns: u64,
}

/// A nap counts as at most this many times its asked length.
const MAX_NAP_OVERSHOOT: u64 = 10;

impl SpinNap {
    /// A wait that stays on the CPU `spin_fraction` of the time (≥ 1.0, or `nap_ns = 0`:
    /// always), napping `nap_ns` at a time; the first nap is due one spin stretch after
    /// `now_ns`.
    pub fn new(spin_fraction: f64, nap_ns: u64, now_ns: u64) -> Self {
        let spin_only = nap_ns == 0 || spin_fraction.is_nan() || spin_fraction >= 1.0;
        let f = spin_fraction.clamp(0.0, 0.999);
        let mut wait = Self {
            nap_ns: if spin_only { 0 } else { nap_ns },
            spin_per_nap: f / (1.0 - f),
            next_nap_ns: 0,
            typical_nap_ns: nap_ns,
        };
        wait.next_nap_ns = now_ns.saturating_add(wait.spin_after(nap_ns));
        wait
    }

    fn spin_after(&self, napped_ns: u64) -> u64 {
        (napped_ns as f64 * self.spin_per_nap) as u64
    }

    /// Busy-polls `poll` until `deadline_ns`, napping when a nap is due. Never naps within
    /// two typical naps of the deadline: the last stretch is spun, so the caller starts its
    /// next iteration on time.
    pub fn wait_until(&mut self, clock: &impl Clock, deadline_ns: u64, mut poll: impl FnMut()) {
        loop {
            let now = clock.now_ns();
            if now >= deadline_ns {
                return;
            }
            if self.nap_ns > 0
                && now >= self.next_nap_ns
                && now.saturating_add(2 * self.typical_nap_ns) < deadline_ns
            {
                clock.sleep_until(now + self.nap_ns);
                let woke = clock.now_ns();
                let napped = woke
                    .saturating_sub(now)
                    .clamp(self.nap_ns, MAX_NAP_OVERSHOOT * self.nap_ns);
                self.typical_nap_ns = (7 * self.typical_nap_ns + napped) / 8;
                self.next_nap_ns = woke.saturating_add(self.spin_after(napped));
            }
            poll();
            core::hint::spin_loop();
        }
    }
}

#[cfg(test)]
mod spin_nap_tests {
    use super::SpinNap;
    use crate::clock::Clock;
    use std::cell::Cell;

    /// A clock on which reading the time costs `poll_ns` and every nap lasts `overshoot`
    /// times what was asked, as on a VM.
    struct SlowNapClock {
        now: Cell<u64>,
        poll_ns: u64,
        overshoot: u64,
        napped: Cell<u64>,
        naps: Cell<u64>,
    }

    impl Clock for SlowNapClock {
        fn now_ns(&self) -> u64 {
            self.now.set(self.now.get() + self.poll_ns);
            self.now.get()
        }
        fn sleep_until(&self, deadline_ns: u64) {
            let asked = deadline_ns.saturating_sub(self.now.get());
            self.now.set(self.now.get() + asked * self.overshoot);
            self.napped.set(self.napped.get() + asked * self.overshoot);
            self.naps.set(self.naps.get() + 1);
        }
    }

    fn clock(overshoot: u64) -> SlowNapClock {
        SlowNapClock {
            now: Cell::new(1_000_000),
            poll_ns: 100,
            overshoot,
            napped: Cell::new(0),
            naps: Cell::new(0),
        }
    }

    /// Runs 1 s of 1 ms periods with 30 µs of work each; returns the share of time on the
    /// CPU and the latest return past a deadline.
    fn run(c: &SlowNapClock, spin_fraction: f64, nap_ns: u64) -> (f64, u64) {
        let start = c.now.get();
        let mut wait = SpinNap::new(spin_fraction, nap_ns, start);
        let mut deadline = start;
        let mut late = 0;
        for _ in 0..1000 {
            deadline += 1_000_000;
            c.now.set(c.now.get() + 30_000);
            wait.wait_until(c, deadline, || {});
            late = late.max(c.now.get() - deadline);
        }
        let total = (c.now.get() - start) as f64;
        (1.0 - c.napped.get() as f64 / total, late)
    }

    #[test]
    fn the_share_on_the_cpu_counts_what_naps_really_took() {
        for overshoot in [1, 3, 10] {
            let c = clock(overshoot);
            let (on_cpu, _) = run(&c, 0.9, 10_000);
            assert!(
                (on_cpu - 0.9).abs() < 0.01,
                "naps {overshoot}x as long as asked: on the CPU {on_cpu:.3}, not 0.9"
            );
        }
    }

    #[test]
    fn it_never_naps_into_the_next_deadline() {
        let c = clock(3);
        let (_, late) = run(&c, 0.9, 10_000);
        assert!(late <= 200, "returned {late} ns after a deadline");
        assert!(c.naps.get() > 1000, "it napped ({} naps)", c.naps.get());
    }

    #[test]
    fn one_long_nap_does_not_stop_the_naps() {
        // The first nap is preempted for 50 ms; the wait must go on napping afterwards.
        let c = clock(1);
        let start = c.now.get();
        let mut wait = SpinNap::new(0.9, 10_000, start);
        c.now.set(start + 100_000);
        let long = std::cell::Cell::new(true);
        struct Once<'a>(&'a SlowNapClock, &'a std::cell::Cell<bool>);
        impl Clock for Once<'_> {
            fn now_ns(&self) -> u64 {
                self.0.now_ns()
            }
            fn sleep_until(&self, deadline_ns: u64) {
                if self.1.replace(false) {
                    self.0.now.set(self.0.now.get() + 50_000_000);
                } else {
                    self.0.sleep_until(deadline_ns);
                }
            }
        }
        let once = Once(&c, &long);
        let mut deadline = c.now.get() + 1_000_000;
        wait.wait_until(&once, deadline, || {});
        let naps_after_the_long_one = c.naps.get();
        for _ in 0..1000 {
            deadline = c.now.get() + 1_000_000;
            wait.wait_until(&once, deadline, || {});
        }
        assert!(!long.get(), "the long nap happened");
        let naps = c.naps.get() - naps_after_the_long_one;
        assert!(naps > 5000, "only {naps} naps in the 1 s after a long one");
    }

    #[test]
    fn spin_only_never_naps() {
        for (f, nap) in [(1.0, 10_000), (0.9, 0), (f64::NAN, 10_000)] {
            let c = clock(3);
            let (on_cpu, _) = run(&c, f, nap);
            assert_eq!(c.naps.get(), 0, "spin_fraction {f}, nap {nap}");
            assert_eq!(on_cpu, 1.0);
        }
    }
}
