//! `cell bench abort`: latency of the sensor-abort path across processes.
//!
//! This process plays the supervisor, a proximity sensor and the arm; `cell-controller` runs
//! as a separate process between them. For each sample it starts an approach, waits until the
//! controller is approaching, writes a trip frame at a random moment (uniform over three loop
//! periods), and measures the time from handing that frame to the sensor transport until the
//! controller's QUICK_STOP frame is read from the arm bus. Both times are `CLOCK_MONOTONIC`.
//!
//! The floor is the same path with no controller: an echo process copies each sensor frame
//! straight to the arm bus. Measured in the same run, it separates the transport's cost from
//! the controller's.

use super::percentiles::{Summary, summarise};
use anyhow::{Context, bail};
use drivers::can::{AnyCanBus, CanBus, CanBusSpec, CanError, CanFrame, CanId};
use drivers::emulator::arm::{ArmConfig, ArmEmulator};
use drivers::protocol::arm_can::{self, ArmCanLayout, ArmState};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use drivers::protocol::proximity_can::ProximityCanLayout;
use drivers::protocol::proximity_serial;
use drivers::serial::{PtyLink, PtyPair, SerialLink, TtySerial};
use rand::{Rng, SeedableRng};
use shm_schema::time::monotonic_ns;
use shm_schema::{
    CellBus, ControllerMode, ControllerState, Heartbeat, MotionKind, MotionRequest, Pose, Stamp,
    catalogue,
};
use std::cell::Cell;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::rc::Rc;

/// Command-line options of `cell bench abort`.
#[derive(clap::Args, Debug, Clone)]
pub struct AbortBenchArgs {
    /// Trips to measure.
    #[arg(long, default_value_t = 10_000)]
    pub samples: usize,
    /// Samples of the transport floor (echo, no controller).
    #[arg(long, default_value_t = 2_000)]
    pub floor_samples: usize,
    /// Sensor CAN bus: `virtual:<name>` (shared memory) or a SocketCAN interface (vcan0, can0).
    #[arg(long, default_value = "virtual:bench-sensors")]
    pub bus: String,
    /// Arm CAN bus; defaults to the sensor bus.
    #[arg(long)]
    pub arm_bus: Option<String>,
    /// Put the proximity sensor on a serial line (a pseudo-terminal) instead of CAN.
    #[arg(long)]
    pub sensor_serial: bool,
    /// Controller loop rate.
    #[arg(long, default_value_t = 1000.0)]
    pub rate_hz: f64,
    /// Controller wait strategy: spin-poll or sleep.
    #[arg(long, default_value = "spin-poll")]
    pub wait: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The figures `--json` prints.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AbortBenchReport {
    pub transport: String,
    pub samples: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub floor_p50_us: f64,
    pub loop_hz: f64,
    #[serde(skip)]
    pub floor: Option<Summary>,
    /// Trips whose stop frame never came (200 ms timeout).
    #[serde(skip)]
    pub failures: usize,
    /// Approaches the controller aborted before the benchmark tripped them.
    #[serde(skip)]
    pub spurious_aborts: usize,
}

const SENSOR_PERIOD_NS: u64 = 1_000_000;
const HEARTBEAT_PERIOD_NS: u64 = 20_000_000;
const TRIP_DISTANCE_M: f64 = 0.02;
const FAR_M: f32 = 0.25;
const NEAR_M: f32 = 0.005;

/// A CAN endpoint that notes when a QUICK_STOP frame passes through `receive`.
struct StopTap<B> {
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
            self.last_stop_ns.set(monotonic_ns());
        }
        Ok(frame)
    }
}

/// Where the sensor's frames go.
enum SensorOut {
    Can(AnyCanBus, ProximityCanLayout),
    Serial(PtyLink),
}

impl SensorOut {
    fn send(&mut self, distance_m: f32, seq: u8) -> anyhow::Result<()> {
        let reading = ProximityReading {
            sensor: 0,
            distance_m,
            status: SensorStatus::Ok,
            seq,
        };
        match self {
            SensorOut::Can(bus, layout) => {
                bus.transmit(&layout.encode(&reading)?)?;
            }
            SensorOut::Serial(link) => {
                let frame = proximity_serial::encode(&reading);
                let mut sent = 0;
                while sent < frame.len() {
                    sent += link.write(&frame[sent..])?;
                }
            }
        }
        Ok(())
    }
}

fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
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

/// Kills the child on drop, so an error never leaves a controller running.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        // SAFETY: sending SIGTERM to our own child's pid.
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

fn transport_name(args: &AbortBenchArgs, arm_bus: &str) -> String {
    let sensor = if args.sensor_serial {
        "serial (pty)".to_owned()
    } else {
        args.bus.clone()
    };
    format!("sensor {sensor}, arm {arm_bus}")
}

/// Runs the benchmark and prints its figures.
pub fn run(args: &AbortBenchArgs) -> anyhow::Result<()> {
    let report = measure(args)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("sensor-abort latency: trip frame written → QUICK_STOP read on the arm bus");
        println!("transport   {}", report.transport);
        println!(
            "loop        {:.1} Hz (controller's own count)",
            report.loop_hz
        );
        println!(
            "samples     {} ({} timed out, {} approaches aborted before the trip)",
            report.samples, report.failures, report.spurious_aborts
        );
        println!(
            "latency     p50 {:.1} µs   p99 {:.1} µs   p99.9 {:.1} µs   max {:.1} µs",
            report.p50_us, report.p99_us, report.p999_us, report.max_us
        );
        if let Some(f) = report.floor {
            println!(
                "floor       p50 {:.1} µs   p99 {:.1} µs   p99.9 {:.1} µs   max {:.1} µs  ({} echoes, no controller)",
                f.p50_us, f.p99_us, f.p999_us, f.max_us, f.samples
            );
        }
    }
    Ok(())
}

/// Measures the floor and the abort path.
pub fn measure(args: &AbortBenchArgs) -> anyhow::Result<AbortBenchReport> {
    if args.samples == 0 {
        bail!("--samples must be at least 1");
    }
    if !(10.0..=20_000.0).contains(&args.rate_hz) {
        bail!("--rate-hz {} is not in [10, 20000]", args.rate_hz);
    }
    let instance = format!("bench{}", std::process::id());
    let arm_bus_name = args.arm_bus.clone().unwrap_or_else(|| args.bus.clone());
    let cell = CellBus::open(&instance, "cell-bench")?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
    // The emulated devices run like hardware would: ahead of ordinary processes.
    let rt = crate::rt::apply(70, false, None);
    if let (Err(e), false) = (&rt.fifo, args.json) {
        eprintln!(
            "warning: the emulated sensor and arm run without SCHED_FIFO ({e}); expect noisier figures"
        );
    }

    let floor = if args.floor_samples > 0 {
        Some(measure_floor(
            args,
            &instance,
            &arm_bus_name,
            &cell,
            &mut rng,
        )?)
    } else {
        None
    };

    // The sensor side.
    let pty = if args.sensor_serial {
        Some(PtyPair::open()?)
    } else {
        None
    };
    let slave_path = pty.as_ref().map(|p| p.slave_path().to_owned());
    let mut sensor = match pty {
        Some(p) => SensorOut::Serial(p.into_master()),
        None => SensorOut::Can(
            CanBusSpec::parse(&args.bus)?.open(&cell)?,
            ProximityCanLayout {
                base_id: 0x180,
                count: 1,
            },
        ),
    };
    // The arm side, with a tap that timestamps the stop frame.
    let arm_layout = ArmCanLayout::default();
    let last_stop_ns = Rc::new(Cell::new(0u64));
    let tap = StopTap {
        inner: CanBusSpec::parse(&arm_bus_name)?.open(&cell)?,
        stop_id: CanId::Standard(arm_layout.base_id + arm_can::QUICK_STOP),
        last_stop_ns: last_stop_ns.clone(),
    };
    let mut arm = ArmEmulator::new(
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
    let aborts = cell.subscriber::<shm_schema::AbortEvent>(&catalogue::ABORT_EVENTS)?;

    let controller_bin = sibling_binary("cell-controller")?;
    let mut cmd = Command::new(controller_bin);
    cmd.args([
        "--instance",
        &instance,
        "--sensors",
        "1",
        "--wait",
        &args.wait,
    ])
    .args(["--rate-hz", &args.rate_hz.to_string()])
    .args(["--arm-bus", &arm_bus_name])
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(if args.json {
        Stdio::null()
    } else {
        Stdio::inherit()
    });
    match &slave_path {
        Some(path) => cmd.args(["--sensor-serial", path]),
        None => cmd.args(["--sensor-bus", &args.bus]),
    };
    let _controller = ChildGuard(cmd.spawn().context("starting cell-controller")?);

    let mut pump = Pump {
        sensor_seq: 0,
        next_sensor_ns: 0,
        next_heartbeat_ns: 0,
        heartbeat_seq: 0,
        distance_m: FAR_M,
        latest: None,
        first_state: None,
        last_abort: None,
    };
    let mut step = |pump: &mut Pump,
                    sensor: &mut SensorOut,
                    arm: &mut ArmEmulator<StopTap<AnyCanBus>>|
     -> anyhow::Result<()> {
        let now = monotonic_ns();
        if now >= pump.next_sensor_ns {
            pump.sensor_seq = pump.sensor_seq.wrapping_add(1);
            sensor.send(pump.distance_m, pump.sensor_seq)?;
            pump.next_sensor_ns = now + SENSOR_PERIOD_NS;
        }
        if now >= pump.next_heartbeat_ns {
            pump.heartbeat_seq += 1;
            heartbeats.send_copy(Heartbeat {
                stamp: Stamp {
                    tov_ns: now,
                    seq: pump.heartbeat_seq,
                },
                role: shm_schema::ProcessRole::Supervisor as u32,
                pid: std::process::id(),
                schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
            })?;
            pump.next_heartbeat_ns = now + HEARTBEAT_PERIOD_NS;
        }
        arm.step(now)?;
        while let Some(a) = aborts.receive()? {
            pump.last_abort = Some(*a.payload());
        }
        while let Some(s) = states.receive()? {
            let s = *s.payload();
            if pump.first_state.is_none() {
                pump.first_state = Some(s);
            }
            pump.latest = Some(s);
        }
        Ok(())
    };

    // Wait for the controller: it reports state once it runs and has seen the arm.
    let start = monotonic_ns();
    loop {
        step(&mut pump, &mut sensor, &mut arm)?;
        if let Some(s) = pump.latest
            && s.measured_tcp.is_valid()
            && s.sensors[0].frames > 0
            && s.supervisor_heartbeat_ns != 0
            && s.mode == ControllerMode::Holding as u32
        {
            break;
        }
        if monotonic_ns() - start > 10_000_000_000 {
            bail!(
                "cell-controller did not come up within 10 s (last state: mode {:?}, measured tcp valid {}, sensor frames {}, arm {:?})",
                pump.latest.map(|s| ControllerMode::from_raw(s.mode)),
                pump.latest
                    .map(|s| s.measured_tcp.is_valid())
                    .unwrap_or(false),
                pump.latest.map(|s| s.sensors[0].frames).unwrap_or(0),
                arm.state()
            );
        }
    }

    let mut latencies = Vec::with_capacity(args.samples);
    let mut failures = 0usize;
    let mut spurious_aborts = 0usize;
    let mut request_id = 0u64;
    let mut direction = -1.0;
    let progress = (!args.json).then(|| {
        let bar = indicatif::ProgressBar::new(args.samples as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} trips {eta}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar
    });
    while latencies.len() < args.samples {
        if failures + spurious_aborts > args.samples / 10 + 10 {
            bail!("too many timeouts ({failures}): is the controller running?");
        }
        let Some(state) = pump.latest else { continue };
        // 1. Start an approach from where the arm is, alternating down and up.
        request_id += 1;
        let mut target = state.measured_tcp;
        target.translation_m[2] += direction * 0.05;
        direction = -direction;
        requests.send_copy(MotionRequest {
            stamp: Stamp {
                tov_ns: monotonic_ns(),
                seq: request_id,
            },
            request_id,
            kind: MotionKind::Approach as u32,
            target,
            speed_m_s: 0.01,
            watched_sensors: 1,
            trip_distance_m: TRIP_DISTANCE_M,
        })?;
        let approaching = wait_for(
            &mut pump,
            &mut sensor,
            &mut arm,
            &mut step,
            1_000_000_000,
            "approach started",
            |s| {
                (s.active_request_id == request_id
                    && (s.mode == ControllerMode::Approaching as u32
                        || s.mode == ControllerMode::Aborted as u32))
                    || s.refused_request_id == request_id
            },
        )?;
        if approaching.refused_request_id == request_id {
            bail!(
                "the controller refused the approach: {}",
                approaching.refusal.as_str()
            );
        }
        let spurious = approaching.mode == ControllerMode::Aborted as u32;
        if spurious {
            // Aborted before we tripped it (e.g. this process stalled and the sensor fell
            // silent): not a sample; counted and reported.
            spurious_aborts += 1;
        }
        if !spurious {
            // 2. Trip at a random moment within three loop periods.
            let period_ns = (1e9 / args.rate_hz) as u64;
            let trip_at = monotonic_ns() + rng.random_range(0..3 * period_ns);
            while monotonic_ns() < trip_at {
                step(&mut pump, &mut sensor, &mut arm)?;
            }
            pump.distance_m = NEAR_M;
            pump.sensor_seq = pump.sensor_seq.wrapping_add(1);
            let t0 = monotonic_ns();
            sensor.send(NEAR_M, pump.sensor_seq)?;
            pump.next_sensor_ns = t0 + SENSOR_PERIOD_NS;
            // 3. Spin on the arm bus until the stop frame is read.
            let deadline = t0 + 200_000_000;
            loop {
                arm.step(monotonic_ns())?;
                let stop = last_stop_ns.get();
                if stop >= t0 {
                    latencies.push(stop - t0);
                    break;
                }
                if monotonic_ns() > deadline {
                    failures += 1;
                    break;
                }
                step(&mut pump, &mut sensor, &mut arm)?;
            }
            if let Some(bar) = &progress {
                bar.set_position(latencies.len() as u64);
            }
        }
        // 4. Clear the trip, wait for the arm to stand still, reset.
        pump.distance_m = FAR_M;
        wait_for(
            &mut pump,
            &mut sensor,
            &mut arm,
            &mut step,
            2_000_000_000,
            "abort seen",
            |s| {
                s.mode == ControllerMode::Aborted as u32 || s.mode == ControllerMode::Holding as u32
            },
        )?;
        let still = monotonic_ns() + 2_000_000_000;
        while arm.state() == ArmState::Stopping && monotonic_ns() < still {
            step(&mut pump, &mut sensor, &mut arm)?;
        }
        request_id += 1;
        let reset_id = request_id;
        requests.send_copy(MotionRequest {
            stamp: Stamp {
                tov_ns: monotonic_ns(),
                seq: reset_id,
            },
            request_id: reset_id,
            kind: MotionKind::Reset as u32,
            target: Pose::IDENTITY,
            speed_m_s: 0.0,
            watched_sensors: 0,
            trip_distance_m: 0.0,
        })?;
        wait_for(
            &mut pump,
            &mut sensor,
            &mut arm,
            &mut step,
            2_000_000_000,
            "reset done",
            |s| {
                (s.completed_request_id == reset_id && s.mode == ControllerMode::Holding as u32)
                    || s.refused_request_id == reset_id
            },
        )?;
    }
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    let loop_hz = match (pump.first_state, pump.latest) {
        (Some(a), Some(b)) if b.stamp.tov_ns > a.stamp.tov_ns => {
            (b.stats.iterations - a.stats.iterations) as f64 * 1e9
                / (b.stamp.tov_ns - a.stamp.tov_ns) as f64
        }
        _ => f64::NAN,
    };
    let s = summarise(latencies);
    Ok(AbortBenchReport {
        transport: transport_name(args, &arm_bus_name),
        samples: s.samples,
        p50_us: s.p50_us,
        p99_us: s.p99_us,
        p999_us: s.p999_us,
        max_us: s.max_us,
        floor_p50_us: floor.map_or(f64::NAN, |f| f.p50_us),
        loop_hz,
        floor,
        failures,
        spurious_aborts,
    })
}

struct Pump {
    sensor_seq: u8,
    next_sensor_ns: u64,
    next_heartbeat_ns: u64,
    heartbeat_seq: u64,
    distance_m: f32,
    latest: Option<ControllerState>,
    first_state: Option<ControllerState>,
    last_abort: Option<shm_schema::AbortEvent>,
}

type StepFn<'a> = dyn FnMut(&mut Pump, &mut SensorOut, &mut ArmEmulator<StopTap<AnyCanBus>>) -> anyhow::Result<()>
    + 'a;

fn wait_for(
    pump: &mut Pump,
    sensor: &mut SensorOut,
    arm: &mut ArmEmulator<StopTap<AnyCanBus>>,
    step: &mut StepFn<'_>,
    timeout_ns: u64,
    what: &str,
    done: impl Fn(&ControllerState) -> bool,
) -> anyhow::Result<ControllerState> {
    let deadline = monotonic_ns() + timeout_ns;
    loop {
        step(pump, sensor, arm)?;
        // Outside the measured windows the emulators need not spin; sleeping keeps this
        // SCHED_FIFO process under the kernel's RT throttling limit.
        std::thread::sleep(std::time::Duration::from_micros(50));
        if let Some(s) = pump.latest
            && done(&s)
        {
            return Ok(s);
        }
        if monotonic_ns() > deadline {
            let mode = pump.latest.map(|s| s.mode).unwrap_or(0);
            bail!(
                "timed out waiting for the controller: {what} (mode {:?}, last refusal {:?}, arm {:?}, last abort (cause, detected_ns, request) {:?}, sensor last received {:?}, now {})",
                ControllerMode::from_raw(mode),
                pump.latest.map(|s| s.refusal.as_str().to_owned()),
                arm.state(),
                pump.last_abort.map(|a| (
                    shm_schema::AbortCause::from_raw(a.cause),
                    a.detected_ns,
                    a.request_id
                )),
                pump.latest.map(|s| s.sensors[0].received_ns),
                monotonic_ns()
            );
        }
    }
}

fn measure_floor(
    args: &AbortBenchArgs,
    instance: &str,
    arm_bus_name: &str,
    cell: &CellBus,
    rng: &mut rand::rngs::StdRng,
) -> anyhow::Result<Summary> {
    let pty = if args.sensor_serial {
        Some(PtyPair::open()?)
    } else {
        None
    };
    let slave_path = pty.as_ref().map(|p| p.slave_path().to_owned());
    let mut sensor = match pty {
        Some(p) => SensorOut::Serial(p.into_master()),
        None => SensorOut::Can(
            CanBusSpec::parse(&args.bus)?.open(cell)?,
            ProximityCanLayout {
                base_id: 0x180,
                count: 1,
            },
        ),
    };
    let mut arm = CanBusSpec::parse(arm_bus_name)?.open(cell)?;
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.args([
        "bench",
        "echo-peer",
        "--instance",
        instance,
        "--to",
        arm_bus_name,
    ])
    .stdin(Stdio::null())
    .stdout(Stdio::null());
    match &slave_path {
        Some(p) => cmd.args(["--serial", p]),
        None => cmd.args(["--from", &args.bus]),
    };
    let _peer = ChildGuard(cmd.spawn().context("starting the echo peer")?);
    let echo_id = CanId::Standard(0x7F0);
    let mut samples = Vec::with_capacity(args.floor_samples);
    // Wait until the peer echoes.
    let start = monotonic_ns();
    'ready: loop {
        sensor.send(FAR_M, 0)?;
        let until = monotonic_ns() + 2_000_000;
        while monotonic_ns() < until {
            if let Some(f) = arm.receive()?
                && f.id() == echo_id
            {
                break 'ready;
            }
        }
        if monotonic_ns() - start > 10_000_000_000 {
            bail!("the echo peer did not answer within 10 s");
        }
    }
    while arm.receive()?.is_some() {}
    for i in 0..args.floor_samples {
        // A random pause (slept: only the echo below is timed).
        std::thread::sleep(std::time::Duration::from_nanos(
            rng.random_range(200_000..1_200_000),
        ));
        while arm.receive()?.is_some() {}
        let t0 = monotonic_ns();
        sensor.send(NEAR_M, i as u8)?;
        let deadline = t0 + 100_000_000;
        loop {
            if let Some(f) = arm.receive()?
                && f.id() == echo_id
            {
                samples.push(monotonic_ns() - t0);
                break;
            }
            if monotonic_ns() > deadline {
                break;
            }
        }
    }
    Ok(summarise(samples))
}

/// Options of the hidden `cell bench echo-peer` (the floor's far end).
#[derive(clap::Args, Debug, Clone)]
pub struct EchoPeerArgs {
    #[arg(long)]
    pub instance: String,
    /// Sensor CAN bus to read.
    #[arg(long)]
    pub from: Option<String>,
    /// Serial port to read instead.
    #[arg(long)]
    pub serial: Option<String>,
    /// Arm CAN bus to write.
    #[arg(long)]
    pub to: String,
}

/// Copies every sensor frame to the arm bus as id 0x7F0, as fast as it can, until killed.
pub fn echo_peer(args: &EchoPeerArgs) -> anyhow::Result<()> {
    let cell = CellBus::open(&args.instance, "cell-bench-echo")?;
    let mut to = CanBusSpec::parse(&args.to)?.open(&cell)?;
    let echo_id = CanId::Standard(0x7F0);
    let mut from_can = match &args.from {
        Some(spec) => Some(CanBusSpec::parse(spec)?.open(&cell)?),
        None => None,
    };
    let mut serial = match &args.serial {
        Some(path) => Some(TtySerial::open(path, 921_600)?),
        None => None,
    };
    if from_can.is_none() && serial.is_none() {
        bail!("echo-peer needs --from or --serial");
    }
    let mut decoder = proximity_serial::SerialFrameDecoder::new();
    let mut buf = [0u8; 64];
    // Scheduled and waiting exactly like the controller's default loop, so the floor differs
    // from the abort path only by the controller's own work.
    let _ = crate::rt::apply(80, false, None);
    let cfg = crate::config::ControllerConfig::default().resolve()?;
    let (slice, nap) = (cfg.spin_slice_ns, cfg.nap_ns);
    let clock = crate::clock::MonotonicClock;
    // Ends when the parent kills it (SIGTERM's default action).
    let mut result = Ok(());
    while result.is_ok() {
        let deadline = monotonic_ns() + 1_000_000;
        crate::hard_loop::spin_nap_until(&clock, deadline, slice, nap, || {
            if result.is_ok() {
                result = echo_once(
                    &mut from_can,
                    &mut serial,
                    &mut to,
                    &mut decoder,
                    &mut buf,
                    echo_id,
                );
            }
        });
    }
    result
}

fn echo_once(
    from_can: &mut Option<AnyCanBus>,
    serial: &mut Option<TtySerial>,
    to: &mut AnyCanBus,
    decoder: &mut proximity_serial::SerialFrameDecoder,
    buf: &mut [u8; 64],
    echo_id: CanId,
) -> anyhow::Result<()> {
    {
        if let Some(bus) = from_can.as_mut() {
            while let Some(f) = bus.receive()? {
                if f.id() != echo_id {
                    to.transmit(&CanFrame::new(echo_id, f.data())?)?;
                }
            }
        }
        if let Some(link) = serial.as_mut() {
            let n = link.read(&mut buf[..decoder.space().min(64)])?;
            decoder.push(&buf[..n]);
            while let Some(r) = decoder.next_frame() {
                if r.is_ok() {
                    to.transmit(&CanFrame::new(echo_id, &[0; 8])?)?;
                }
            }
        }
    }
    Ok(())
}
