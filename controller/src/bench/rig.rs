//! The benchmark rig: `cell-controller` as a separate process, with this process playing the
//! supervisor (heartbeats, requests), one proximity sensor (CAN or a pseudo-terminal) and the
//! arm (the drivers' `ArmEmulator`) around it.

use anyhow::{Context, bail};
use drivers::can::{AnyCanBus, CanBus, CanBusSpec, CanError, CanFrame, CanId};
use drivers::emulator::arm::{ArmConfig, ArmEmulator};
use drivers::protocol::arm_can::{self, ArmCanLayout};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use drivers::protocol::proximity_can::ProximityCanLayout;
use drivers::protocol::proximity_serial;
use drivers::serial::{PtyLink, PtyPair, SerialLink};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ipc;
use shm_schema::time::monotonic_ns;
use shm_schema::{
    AbortEvent, CellBus, ControllerMode, ControllerState, Heartbeat, MotionKind, MotionRequest,
    Pose, Stamp, catalogue,
};
use std::cell::Cell;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::rc::Rc;

/// The emulated sensor sends a frame this often.
pub const SENSOR_PERIOD_NS: u64 = 1_000_000;
const HEARTBEAT_PERIOD_NS: u64 = 20_000_000;

/// A CAN endpoint that notes when a QUICK_STOP frame passing through `receive` went onto the
/// bus: the transport's stamp where it has one (the virtual bus), else the time it is read.
pub struct StopTap<B> {
    inner: B,
    stop_id: CanId,
    last_stop_ns: Rc<Cell<u64>>,
}

impl<B: CanBus> CanBus for StopTap<B> {
    fn transmit(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        self.inner.transmit(frame)
    }
    fn receive(&mut self) -> Result<Option<CanFrame>, CanError> {
        let frame = self.inner.receive()?;
        if let Some(f) = &frame
            && f.id() == self.stop_id
        {
            self.last_stop_ns.set(on_bus_ns(&self.inner));
        }
        Ok(frame)
    }
}

/// When the frame `bus` returned last went onto the bus: the transport's stamp where it has
/// one, else now (the time it is read); never later than now.
pub fn on_bus_ns(bus: &impl CanBus) -> u64 {
    let read_ns = monotonic_ns();
    bus.last_frame_bus_time_ns().unwrap_or(read_ns).min(read_ns)
}

/// Where the emulated sensor's frames go.
pub enum SensorOut {
    Can(AnyCanBus, ProximityCanLayout),
    Serial(PtyLink),
}

impl SensorOut {
    /// Opens the sensor side; for serial, also returns the pty slave path for the peer.
    pub fn open(cell: &CellBus, bus: &str, serial: bool) -> anyhow::Result<(Self, Option<String>)> {
        if serial {
            let pty = PtyPair::open()?;
            let path = pty.slave_path().to_owned();
            return Ok((SensorOut::Serial(pty.into_master()), Some(path)));
        }
        let layout = ProximityCanLayout {
            base_id: 0x180,
            count: 1,
        };
        Ok((
            SensorOut::Can(CanBusSpec::parse(bus)?.open(cell)?, layout),
            None,
        ))
    }

    /// Sends one reading of sensor 0.
    pub fn send(&mut self, distance_m: f32, seq: u8) -> anyhow::Result<()> {
        let reading = ProximityReading {
            sensor: 0,
            distance_m,
            status: SensorStatus::Ok,
            seq,
        };
        match self {
            SensorOut::Can(bus, layout) => bus.transmit(&layout.encode(&reading)?)?,
            SensorOut::Serial(link) => {
                let frame = proximity_serial::encode(&reading);
                let mut sent = 0;
                let deadline = monotonic_ns() + 100_000_000;
                while sent < frame.len() {
                    sent += link.write(&frame[sent..])?;
                    if monotonic_ns() > deadline {
                        bail!("the serial line took no bytes for 100 ms");
                    }
                }
            }
        }
        Ok(())
    }
}

/// The binary `name` beside this executable (`target/<profile>/`).
pub fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the cell binary")?;
    let dir = exe.parent().context("cell binary has no directory")?;
    for candidate in [dir.join(name), dir.join("..").join(name)] {
        if candidate.exists() {
            return Ok(candidate);
        }
    }
    bail!(
        "cannot find {name} beside {}: build it (cargo build --release --bins)",
        exe.display()
    )
}

/// Terminates the child on drop, so an error never leaves a process running.
pub struct ChildGuard(pub Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        // SAFETY: SIGTERM to our own child.
        unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = monotonic_ns() + 2_000_000_000;
        while monotonic_ns() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// How to start the rig.
#[derive(Debug, Clone)]
pub struct RigOptions {
    pub sensor_bus: String,
    pub arm_bus: String,
    pub sensor_serial: bool,
    pub rate_hz: f64,
    pub wait: String,
    /// Extra `cell-controller` flags (e.g. `--spin-fraction 0.95`).
    pub controller_args: Vec<String>,
    pub quiet: bool,
}

/// Controller process + emulated supervisor, sensor and arm.
pub struct Rig {
    _controller: ChildGuard,
    pub sensor: SensorOut,
    pub arm: ArmEmulator<StopTap<AnyCanBus>>,
    last_stop_ns: Rc<Cell<u64>>,
    requests: Publisher<ipc::Service, MotionRequest, ()>,
    heartbeats: Publisher<ipc::Service, Heartbeat, ()>,
    states: Subscriber<ipc::Service, ControllerState, ()>,
    aborts: Subscriber<ipc::Service, AbortEvent, ()>,
    sensor_seq: u8,
    next_sensor_ns: u64,
    next_heartbeat_ns: u64,
    heartbeat_seq: u64,
    request_id: u64,
    /// Distance the periodic sensor frames report.
    pub distance_m: f32,
    pub latest: Option<ControllerState>,
    pub first_state: Option<ControllerState>,
    pub last_abort: Option<AbortEvent>,
    _cell: CellBus,
}

impl Rig {
    /// Starts `cell-controller` on a fresh cell instance and waits until it holds, sees the
    /// arm, the sensor and our heartbeat.
    pub fn start(options: &RigOptions) -> anyhow::Result<Self> {
        let instance = format!("bench{}", std::process::id());
        let cell = CellBus::open(&instance, "cell-bench")?;
        let (sensor, slave_path) =
            SensorOut::open(&cell, &options.sensor_bus, options.sensor_serial)?;
        let arm_layout = ArmCanLayout::default();
        let last_stop_ns = Rc::new(Cell::new(0u64));
        let tap = StopTap {
            inner: CanBusSpec::parse(&options.arm_bus)?.open(&cell)?,
            stop_id: CanId::Standard(arm_layout.base_id + arm_can::QUICK_STOP),
            last_stop_ns: last_stop_ns.clone(),
        };
        let arm = ArmEmulator::new(
            tap,
            ArmConfig {
                layout: arm_layout,
                report_period_ns: 2_000_000,
                ..ArmConfig::default()
            },
        )?;
        let requests = cell.publisher::<MotionRequest>(&catalogue::MOTION_REQUESTS)?;
        let heartbeats = cell.publisher::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)?;
        let states = cell.subscriber::<ControllerState>(&catalogue::CONTROLLER_STATE)?;
        let aborts = cell.subscriber::<AbortEvent>(&catalogue::ABORT_EVENTS)?;

        let mut cmd = Command::new(sibling_binary("cell-controller")?);
        cmd.args([
            "--instance",
            &instance,
            "--sensors",
            "1",
            "--wait",
            &options.wait,
        ])
        .args(["--rate-hz", &options.rate_hz.to_string()])
        .args(["--arm-bus", &options.arm_bus])
        .args(&options.controller_args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(if options.quiet {
            Stdio::null()
        } else {
            Stdio::inherit()
        });
        match &slave_path {
            Some(path) => cmd.args(["--sensor-serial", path]),
            None => cmd.args(["--sensor-bus", &options.sensor_bus]),
        };
        let controller = ChildGuard(cmd.spawn().context("starting cell-controller")?);
        let mut rig = Self {
            _controller: controller,
            sensor,
            arm,
            last_stop_ns,
            requests,
            heartbeats,
            states,
            aborts,
            sensor_seq: 0,
            next_sensor_ns: 0,
            next_heartbeat_ns: 0,
            heartbeat_seq: 0,
            request_id: 0,
            distance_m: 0.25,
            latest: None,
            first_state: None,
            last_abort: None,
            _cell: cell,
        };
        // Up = holding, with arm feedback, a sensor frame and our heartbeat seen. A heartbeat
        // that lapsed while the controller started (a slow machine) latches SupervisorLost:
        // acknowledge it the way a supervisor does, with a Reset.
        let deadline = monotonic_ns() + 20_000_000_000;
        loop {
            let s = rig.wait_for(
                deadline.saturating_sub(monotonic_ns()),
                "the controller to come up",
                |s| {
                    s.measured_tcp.is_valid()
                        && s.sensors[0].frames > 0
                        && s.supervisor_heartbeat_ns != 0
                        && (s.mode == ControllerMode::Holding as u32
                            || s.mode == ControllerMode::SupervisorLost as u32)
                },
            )?;
            if s.mode == ControllerMode::Holding as u32 {
                return Ok(rig);
            }
            rig.request(MotionKind::Reset, Pose::IDENTITY, 0.0, 0, 0.0)?;
            let settle = monotonic_ns() + 100_000_000;
            while monotonic_ns() < settle {
                rig.step()?;
                std::thread::sleep(std::time::Duration::from_micros(200));
            }
        }
    }

    /// When the last QUICK_STOP frame the arm read went onto the arm bus (`CLOCK_MONOTONIC`
    /// ns; 0 = never).
    pub fn last_stop_ns(&self) -> u64 {
        self.last_stop_ns.get()
    }

    /// One round of every emulated device: periodic sensor frame, heartbeat, arm, state.
    pub fn step(&mut self) -> anyhow::Result<()> {
        let now = monotonic_ns();
        if now >= self.next_sensor_ns {
            self.send_sensor(self.distance_m)?;
        }
        if now >= self.next_heartbeat_ns {
            self.heartbeat_seq += 1;
            self.heartbeats.send_copy(Heartbeat {
                stamp: Stamp {
                    tov_ns: now,
                    seq: self.heartbeat_seq,
                },
                role: shm_schema::ProcessRole::Supervisor as u32,
                pid: std::process::id(),
                schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
            })?;
            self.next_heartbeat_ns = now + HEARTBEAT_PERIOD_NS;
        }
        self.arm.step(now)?;
        while let Some(a) = self.aborts.receive()? {
            self.last_abort = Some(*a.payload());
        }
        while let Some(s) = self.states.receive()? {
            let s = *s.payload();
            if self.first_state.is_none() {
                self.first_state = Some(s);
            }
            self.latest = Some(s);
        }
        Ok(())
    }

    /// Sends a sensor frame now (and restarts the sensor's period). Returns the send time.
    pub fn send_sensor(&mut self, distance_m: f32) -> anyhow::Result<u64> {
        self.sensor_seq = self.sensor_seq.wrapping_add(1);
        let t = monotonic_ns();
        self.sensor.send(distance_m, self.sensor_seq)?;
        self.next_sensor_ns = t + SENSOR_PERIOD_NS;
        Ok(t)
    }

    /// Publishes a motion request; returns its id.
    pub fn request(
        &mut self,
        kind: MotionKind,
        target: Pose,
        speed_m_s: f64,
        watched: u32,
        trip_m: f64,
    ) -> anyhow::Result<u64> {
        self.request_id += 1;
        self.requests.send_copy(MotionRequest {
            stamp: Stamp {
                tov_ns: monotonic_ns(),
                seq: self.request_id,
            },
            request_id: self.request_id,
            kind: kind as u32,
            sender_pid: std::process::id(),
            target,
            speed_m_s,
            watched_sensors: watched,
            trip_distance_m: trip_m,
            jaw_opening_m: 0.0,
            grip_force_n: 0.0,
        })?;
        Ok(self.request_id)
    }

    /// Steps (with short sleeps, keeping this SCHED_FIFO process under the RT throttling
    /// limit) until `done` holds for the newest state, or fails after `timeout_ns`.
    pub fn wait_for(
        &mut self,
        timeout_ns: u64,
        what: &str,
        done: impl Fn(&ControllerState) -> bool,
    ) -> anyhow::Result<ControllerState> {
        let deadline = monotonic_ns() + timeout_ns;
        loop {
            self.step()?;
            if let Some(s) = self.latest
                && done(&s)
            {
                return Ok(s);
            }
            if monotonic_ns() > deadline {
                let s = self.latest;
                bail!(
                    "timed out waiting for {what} (mode {:?}, last refusal {:?}, arm {:?}, last abort cause {:?})",
                    s.and_then(|s| ControllerMode::from_raw(s.mode)),
                    s.map(|s| s.refusal.as_str().to_owned()),
                    self.arm.state(),
                    self.last_abort
                        .and_then(|a| shm_schema::AbortCause::from_raw(a.cause)),
                );
            }
            std::thread::sleep(std::time::Duration::from_micros(50));
        }
    }

    /// Brings the cell back to Holding after anything: clears the sensor, waits for the arm
    /// to stand still, and sends Reset (which also resets an arm fault) until the controller
    /// holds with a fresh far reading. Returns how many Resets it took.
    pub fn recover(&mut self, far_m: f32, trip_m: f64) -> anyhow::Result<u32> {
        self.distance_m = far_m;
        let deadline = monotonic_ns() + 10_000_000_000;
        let mut resets = 0;
        loop {
            let still = monotonic_ns() + 2_000_000_000;
            while self.arm.state() == drivers::protocol::arm_can::ArmState::Stopping
                && monotonic_ns() < still
            {
                self.step()?;
                std::thread::sleep(std::time::Duration::from_micros(50));
            }
            let ready = |s: &ControllerState| {
                s.mode == ControllerMode::Holding as u32
                    && s.sensors[0].distance_m as f64 > trip_m
                    && s.arm_report_ns != 0
            };
            if self.latest.is_some_and(|s| ready(&s))
                && self.arm.state() != drivers::protocol::arm_can::ArmState::Fault
            {
                return Ok(resets);
            }
            if monotonic_ns() > deadline {
                bail!(
                    "could not bring the cell back to holding (mode {:?}, arm {:?})",
                    self.latest.and_then(|s| ControllerMode::from_raw(s.mode)),
                    self.arm.state()
                );
            }
            let reset = self.request(MotionKind::Reset, Pose::IDENTITY, 0.0, 0, 0.0)?;
            resets += 1;
            let _ = self.wait_for(1_000_000_000, "the reset", |s| {
                (s.completed_request_id == reset && ready(s)) || s.refused_request_id == reset
            });
        }
    }

    /// Loop rate from the controller's own iteration count between the first and the newest
    /// state seen.
    pub fn loop_hz(&self) -> f64 {
        match (self.first_state, self.latest) {
            (Some(a), Some(b)) if b.stamp.tov_ns > a.stamp.tov_ns => {
                (b.stats.iterations - a.stats.iterations) as f64 * 1e9
                    / (b.stamp.tov_ns - a.stamp.tov_ns) as f64
            }
            _ => f64::NAN,
        }
    }
}
