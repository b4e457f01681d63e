//! `cell bench abort`: latency of the sensor-abort path across processes.
//!
//! This process plays the supervisor, a proximity sensor and the arm; `cell-controller` runs
//! as a separate process between them ([`super::rig`]). For each sample it starts an
//! approach, waits until the controller is approaching, writes a trip frame at a random moment
//! (uniform over three loop periods), and measures the time from handing that frame to the
//! sensor transport until the controller's QUICK_STOP frame appears on the arm bus. Both
//! times are `CLOCK_MONOTONIC`. "Appears" is the virtual bus's stamp of the frame, taken as
//! the controller hands it over, so a late reader (this process) does not add its own delay;
//! over SocketCAN, which carries no stamp here, it is the time this process reads it.
//!
//! The floor is the same path with no controller: an echo process, scheduled and waiting like
//! the controller, copies each sensor frame straight to the arm bus. Measured in the same run,
//! it separates the transport's cost from the controller's.

use super::percentiles::{Summary, summarise};
use super::rig::{ChildGuard, Rig, RigOptions, SensorOut};
use anyhow::{Context, bail};
use drivers::can::{AnyCanBus, CanBus, CanBusSpec, CanFrame, CanId};
use drivers::protocol::proximity_serial;
use drivers::serial::{SerialLink, TtySerial};
use rand::{Rng, SeedableRng};
use shm_schema::time::monotonic_ns;
use shm_schema::{CellBus, ControllerMode, MotionKind};
use std::process::{Command, Stdio};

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
    /// Controller spin-poll share of the time on the CPU (default: the controller's: 0.99
    /// with the kernel's RT throttling off, 0.8 with it on).
    #[arg(long)]
    pub spin_fraction: Option<f64>,
    /// Controller nap between spin slices, µs (default: the controller's, 10).
    #[arg(long)]
    pub nap_us: Option<f64>,
    /// Controller SCHED_FIFO priority (default: the controller's, 80; 0 = none).
    #[arg(long)]
    pub realtime_priority: Option<i32>,
    /// Pin the controller's loop (and the echo peer) to this CPU, and this process to the
    /// others, so the two never compete for one CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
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
    /// Approaches the controller aborted before the benchmark tripped them, or refused (a
    /// sensor silent for a moment while this process stalled).
    #[serde(skip)]
    pub spurious_aborts: usize,
    /// Samples after which the cell needed more than one Reset (e.g. an arm fault).
    #[serde(skip)]
    pub recoveries: usize,
    /// The controller's own loop statistics at the end of the run.
    #[serde(skip)]
    pub loop_stats: Option<shm_schema::LoopStats>,
    /// Wall time of the trips, and the steal time the host took from this VM's CPUs
    /// meanwhile (None: not reported by the kernel).
    #[serde(skip)]
    pub trips_wall_s: f64,
    #[serde(skip)]
    pub steal_ms: Option<f64>,
    /// Trips slower than 200 µs and than 1 ms.
    #[serde(skip)]
    pub over_200_us: usize,
    #[serde(skip)]
    pub over_1_ms: usize,
}

const TRIP_DISTANCE_M: f64 = 0.02;
const FAR_M: f32 = 0.25;
const NEAR_M: f32 = 0.005;

fn controller_flags(args: &AbortBenchArgs) -> Vec<String> {
    let mut flags = Vec::new();
    if let Some(v) = args.spin_fraction {
        flags.extend(["--spin-fraction".to_owned(), v.to_string()]);
    }
    if let Some(v) = args.nap_us {
        flags.extend(["--nap-us".to_owned(), v.to_string()]);
    }
    if let Some(v) = args.realtime_priority {
        flags.extend(["--realtime-priority".to_owned(), v.to_string()]);
    }
    if let Some(v) = args.cpu {
        flags.extend(["--cpu".to_owned(), v.to_string()]);
    }
    flags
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
        return Ok(());
    }
    println!("sensor-abort latency: trip frame written → QUICK_STOP on the arm bus");
    println!("transport   {}", report.transport);
    println!(
        "loop        {:.1} Hz (controller's own count)",
        report.loop_hz
    );
    println!(
        "samples     {} ({} timed out, {} approaches aborted before the trip or refused, {} recoveries)",
        report.samples, report.failures, report.spurious_aborts, report.recoveries
    );
    println!(
        "latency     p50 {:.1} µs   p99 {:.1} µs   p99.9 {:.1} µs   max {:.1} µs",
        report.p50_us, report.p99_us, report.p999_us, report.max_us
    );
    println!(
        "tail        {} trips over 200 µs, {} over 1 ms",
        report.over_200_us, report.over_1_ms
    );
    if let Some(st) = report.loop_stats {
        println!(
            "controller  {} overruns in {} iterations, max start jitter {:.1} µs, worst iteration {:.1} µs",
            st.overruns,
            st.iterations,
            st.max_jitter_ns as f64 / 1e3,
            st.worst_iteration_ns as f64 / 1e3
        );
    }
    if let Some(steal) = report.steal_ms {
        println!(
            "host        {steal:.0} ms of {} CPUs × {:.1} s taken by the hypervisor during the trips (steal time, {:.3}%)",
            super::host::cpus(),
            report.trips_wall_s,
            100.0 * steal * 1e-3 / (report.trips_wall_s * super::host::cpus() as f64).max(1e-9)
        );
    }
    println!(
        "kernel      {}",
        rt_throttling_text(crate::rt::rt_throttling_share())
    );
    if let Some(f) = report.floor {
        println!(
            "floor       p50 {:.1} µs   p99 {:.1} µs   p99.9 {:.1} µs   max {:.1} µs  ({} echoes, no controller)",
            f.p50_us, f.p99_us, f.p999_us, f.max_us, f.samples
        );
    }
    Ok(())
}

/// What the kernel's RT throttling means for the figures above.
fn rt_throttling_text(share: Option<f64>) -> String {
    match share {
        None => "RT throttling off (kernel.sched_rt_runtime_us = -1)".into(),
        Some(share) => format!(
            "RT throttling ON ({:.0} % share): the kernel may take the loop's CPU for up to \
             50 ms to run starved tasks, which decides the p99.9; set \
             kernel.sched_rt_runtime_us=-1 for a hard loop",
            share * 100.0
        ),
    }
}

/// Measures the floor and the abort path.
pub fn measure(args: &AbortBenchArgs) -> anyhow::Result<AbortBenchReport> {
    if args.samples == 0 {
        bail!("--samples must be at least 1");
    }
    if !(10.0..=20_000.0).contains(&args.rate_hz) {
        bail!("--rate-hz {} is not in [10, 20000]", args.rate_hz);
    }
    let arm_bus = args.arm_bus.clone().unwrap_or_else(|| args.bus.clone());
    let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
    // The emulated devices run like hardware would: ahead of ordinary processes.
    let rt = crate::rt::apply(70, false, None);
    if let Some(cpu) = args.cpu {
        crate::rt::avoid_cpu(cpu).context("keeping the benchmark off the controller's CPU")?;
    }
    if let (Err(e), false) = (&rt.fifo, args.json) {
        eprintln!(
            "warning: the emulated sensor and arm run without SCHED_FIFO ({e}); expect noisier figures"
        );
    }
    let floor = if args.floor_samples > 0 {
        Some(measure_floor(args, &arm_bus, &mut rng)?)
    } else {
        None
    };

    let mut rig = Rig::start(&RigOptions {
        sensor_bus: args.bus.clone(),
        arm_bus: arm_bus.clone(),
        sensor_serial: args.sensor_serial,
        rate_hz: args.rate_hz,
        wait: args.wait.clone(),
        controller_args: controller_flags(args),
        quiet: args.json,
    })?;
    rig.distance_m = FAR_M;
    let (trips_started_ns, steal_before_ns) = (monotonic_ns(), super::host::steal_ns());
    let period_ns = (1e9 / args.rate_hz) as u64;
    let mut latencies = Vec::with_capacity(args.samples);
    let (mut failures, mut spurious_aborts, mut recoveries) = (0usize, 0usize, 0usize);
    let mut last_refusal = String::new();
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
            bail!(
                "too many failed samples ({failures} timed out, {spurious_aborts} spurious aborts or refusals; last refusal: {last_refusal:?})"
            );
        }
        // 1. An approach from where the arm is, alternating down and up.
        rig.recover(FAR_M, TRIP_DISTANCE_M)?;
        let Some(state) = rig.latest else {
            bail!("no controller state");
        };
        let mut target = state.measured_tcp;
        target.translation_m[2] += direction * 0.05;
        direction = -direction;
        let requested_ns = monotonic_ns();
        let id = rig.request(MotionKind::Approach, target, 0.01, 1, TRIP_DISTANCE_M)?;
        let started = rig.wait_for(1_000_000_000, "the approach to start", |s| {
            (s.active_request_id == id
                && (s.mode == ControllerMode::Approaching as u32
                    || s.mode == ControllerMode::Aborted as u32))
                || s.refused_request_id == id
        })?;
        if started.refused_request_id == id {
            // Refused (e.g. this process stalled and the sensor fell silent for a moment):
            // not a sample; counted like a spurious abort, and the reason kept in case it
            // repeats until the run gives up.
            last_refusal = started.refusal.as_str().to_owned();
            spurious_aborts += 1;
            continue;
        }
        if started.mode == ControllerMode::Aborted as u32 {
            // Aborted before we tripped it (e.g. this process stalled and the sensor fell
            // silent): not a sample; counted and reported.
            spurious_aborts += 1;
        } else {
            // 2. Trip at a random moment within three loop periods.
            let trip_at = monotonic_ns() + rng.random_range(0..3 * period_ns);
            while monotonic_ns() < trip_at {
                rig.step()?;
                std::thread::sleep(std::time::Duration::from_micros(20));
            }
            rig.distance_m = NEAR_M;
            let t0 = rig.send_sensor(NEAR_M)?;
            // 3. Spin on the arm bus until the stop frame is read. With the sensor on a pty,
            //    nap 10 µs every 90 µs like the controller, so this CPU's kernel work (the
            //    pty's flip-buffer worker runs there) is not starved by a SCHED_FIFO spinner;
            //    over CAN pure spinning keeps the nap out of the measurement.
            let deadline = t0 + 200_000_000;
            let mut slice_end = t0 + 90_000;
            loop {
                if args.sensor_serial && monotonic_ns() > slice_end {
                    std::thread::sleep(std::time::Duration::from_micros(10));
                    slice_end = monotonic_ns() + 90_000;
                }
                rig.arm.step(monotonic_ns())?;
                let stop = rig.last_stop_ns();
                if stop >= t0 {
                    latencies.push(stop - t0);
                    break;
                }
                if monotonic_ns() > deadline {
                    // A stop sent after the request but before the trip: the controller
                    // aborted on its own first (this process stalled and the sensor fell
                    // silent) — spurious, not a trip that went unanswered.
                    let stop = rig.last_stop_ns();
                    if stop > requested_ns && stop < t0 {
                        spurious_aborts += 1;
                    } else {
                        failures += 1;
                    }
                    break;
                }
                rig.step()?;
            }
            if let Some(bar) = &progress {
                bar.set_position(latencies.len() as u64);
            }
        }
        // 4. Clear the trip, let the arm stand still, reset; after an unexpected fault the
        //    same recovery applies and the sample counts as failed.
        rig.wait_for(2_000_000_000, "the abort", |s| {
            s.mode != ControllerMode::Approaching as u32
        })?;
        if rig.recover(FAR_M, TRIP_DISTANCE_M)? > 1 {
            recoveries += 1;
        }
    }
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    let s = summarise(latencies);
    Ok(AbortBenchReport {
        transport: transport_name(args, &arm_bus),
        samples: s.samples,
        p50_us: s.p50_us,
        p99_us: s.p99_us,
        p999_us: s.p999_us,
        max_us: s.max_us,
        floor_p50_us: floor.map_or(f64::NAN, |f| f.p50_us),
        loop_hz: rig.loop_hz(),
        floor,
        failures,
        spurious_aborts,
        recoveries,
        loop_stats: rig.latest.map(|s| s.stats),
        over_200_us: s.over_200_us,
        over_1_ms: s.over_1_ms,
        trips_wall_s: (monotonic_ns() - trips_started_ns) as f64 * 1e-9,
        steal_ms: steal_before_ns
            .zip(super::host::steal_ns())
            .map(|(a, b)| b.saturating_sub(a) as f64 * 1e-6),
    })
}

fn measure_floor(
    args: &AbortBenchArgs,
    arm_bus_name: &str,
    rng: &mut rand::rngs::StdRng,
) -> anyhow::Result<Summary> {
    let instance = format!("floor{}", std::process::id());
    let cell = &CellBus::open(&instance, "cell-bench-floor")?;
    let instance = instance.as_str();
    let (mut sensor, slave_path) = SensorOut::open(cell, &args.bus, args.sensor_serial)?;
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
        "--wait",
        &args.wait,
        "--rate-hz",
        &args.rate_hz.to_string(),
    ])
    .args(controller_flags(args))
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
        // Slept, not spun: the peer starts with this process's policy and CPUs (SCHED_FIFO
        // 70, and with --cpu not yet on its own CPU), so a spin here would starve it.
        let until = monotonic_ns() + 2_000_000;
        while monotonic_ns() < until {
            if let Some(f) = arm.receive()?
                && f.id() == echo_id
            {
                break 'ready;
            }
            std::thread::sleep(std::time::Duration::from_micros(100));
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
                // Timed like the abort path: when the echo went onto the arm bus.
                samples.push(super::rig::on_bus_ns(&arm).saturating_sub(t0));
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
    /// Wait like the controller: spin-poll or sleep.
    #[arg(long, default_value = "spin-poll")]
    pub wait: String,
    #[arg(long, default_value_t = 1000.0)]
    pub rate_hz: f64,
    #[arg(long)]
    pub spin_fraction: Option<f64>,
    #[arg(long)]
    pub nap_us: Option<f64>,
    #[arg(long, default_value_t = 80)]
    pub realtime_priority: i32,
    #[arg(long)]
    pub cpu: Option<usize>,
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
    let _ = crate::rt::apply(args.realtime_priority, false, args.cpu);
    let mut file = crate::config::ControllerConfig::default();
    file.loop_.rate_hz = args.rate_hz;
    if let Some(v) = args.spin_fraction {
        file.loop_.spin_fraction = Some(v);
    }
    if let Some(v) = args.nap_us {
        file.loop_.nap_us = v;
    }
    file.loop_.wait = match args.wait.as_str() {
        "sleep" => crate::config::WaitStrategy::Sleep,
        "spin-poll" => crate::config::WaitStrategy::SpinPoll,
        other => bail!("--wait {other:?}: expected spin-poll or sleep"),
    };
    let cfg = file.resolve()?;
    let clock = crate::clock::MonotonicClock;
    let mut spin_nap =
        crate::hard_loop::SpinNap::new(cfg.spin_fraction, cfg.nap_ns, monotonic_ns());
    // Ends when the parent kills it (SIGTERM's default action).
    let mut result = Ok(());
    while result.is_ok() {
        let deadline = monotonic_ns() + cfg.period_ns;
        if cfg.wait == crate::config::WaitStrategy::Sleep {
            result = echo_once(
                &mut from_can,
                &mut serial,
                &mut to,
                &mut decoder,
                &mut buf,
                echo_id,
            );
            crate::clock::Clock::sleep_until(&clock, deadline);
            continue;
        }
        spin_nap.wait_until(&clock, deadline, || {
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
