//! `cell-controller`: the hard-looped motion and proximity-sensor controller process.
//!
//! Opens the buses named in its configuration, applies SCHED_FIFO / mlockall / affinity
//! (warning clearly when refused), and runs the loop until SIGINT or SIGTERM, when it stops
//! the arm and exits. It always starts stopped: the arm is told to halt and no motion
//! happens until the supervisor asks for one.

use anyhow::Context;
use clap::Parser;
use controller::clock::{Clock, MonotonicClock};
use controller::config::{ControllerConfig, SensorTransport, WaitStrategy};
use controller::device_lock::DeviceLock;
use controller::hard_loop::{ControllerPorts, HardLoop, SensorInputs};
use drivers::can::{AnyCanBus, CanBusSpec};
use drivers::serial::TtySerial;
use shm_schema::CellBus;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Parser, Debug)]
#[command(
    name = "cell-controller",
    version,
    about = "markcell hard-looped controller"
)]
struct Args {
    /// Controller configuration (TOML); defaults apply when omitted.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override bus.instance.
    #[arg(long)]
    instance: Option<String>,
    /// Override bus.sensor_bus (e.g. virtual:sensors, vcan0).
    #[arg(long)]
    sensor_bus: Option<String>,
    /// Override bus.arm_bus.
    #[arg(long)]
    arm_bus: Option<String>,
    /// Read the proximity sensors from this serial port instead of CAN.
    #[arg(long)]
    sensor_serial: Option<String>,
    /// Override loop.rate_hz.
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Override loop.wait (spin-poll or sleep).
    #[arg(long)]
    wait: Option<String>,
    /// Override sensors.count.
    #[arg(long)]
    sensors: Option<u8>,
    /// Override loop.spin_fraction.
    #[arg(long)]
    spin_fraction: Option<f64>,
    /// Override loop.nap_us.
    #[arg(long)]
    nap_us: Option<f64>,
    /// Override loop.realtime_priority (0 = no SCHED_FIFO).
    #[arg(long)]
    realtime_priority: Option<i32>,
    /// Override loop.cpu: pin the loop thread to this CPU.
    #[arg(long)]
    cpu: Option<usize>,
    /// Override gripper.serial_port: drive the Modbus RTU gripper on this serial port
    /// ("" = no gripper).
    #[arg(long, value_name = "PATH")]
    gripper_serial: Option<String>,
    /// Override motion.time_scale: cell time per wall time of the motion generator (1–1000;
    /// above 1 only with virtual: sensor and arm buses).
    #[arg(long, value_name = "K")]
    time_scale: Option<f64>,
}

#[global_allocator]
static ALLOC: controller::rt_alloc::RtAllocator = controller::rt_alloc::RtAllocator;

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

fn install_signal_handlers() {
    // SIGHUP (the terminal or the session went away) stops cleanly, as SIGTERM does; the
    // fatal signals quick-stop the arm from their handler (controller::fail_stop).
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe {
            libc::signal(
                sig,
                on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t,
            );
        }
    }
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = Args::parse();
    let mut file = match &args.config {
        Some(path) => ControllerConfig::load(path)?,
        None => ControllerConfig::default(),
    };
    if let Some(v) = args.instance {
        file.bus.instance = v;
    }
    if let Some(v) = args.sensor_bus {
        file.bus.sensor_bus = v;
    }
    if let Some(v) = args.arm_bus {
        file.bus.arm_bus = v;
    }
    if let Some(v) = args.sensor_serial {
        file.sensors.transport = SensorTransport::Serial;
        file.sensors.serial_port = v;
    }
    if let Some(v) = args.rate_hz {
        file.loop_.rate_hz = v;
    }
    if let Some(v) = args.sensors {
        file.sensors.count = v;
    }
    if let Some(v) = args.spin_fraction {
        file.loop_.spin_fraction = Some(v);
    }
    if let Some(v) = args.nap_us {
        file.loop_.nap_us = v;
    }
    if let Some(v) = args.realtime_priority {
        file.loop_.realtime_priority = v;
    }
    if let Some(v) = args.cpu {
        file.loop_.cpu = Some(v);
    }
    if let Some(v) = args.gripper_serial {
        file.gripper.serial_port = v;
    }
    if let Some(v) = args.time_scale {
        file.motion.time_scale = v;
    }
    if let Some(v) = args.wait {
        file.loop_.wait = match v.as_str() {
            "spin-poll" => WaitStrategy::SpinPoll,
            "sleep" => WaitStrategy::Sleep,
            other => anyhow::bail!("--wait {other:?}: expected spin-poll or sleep"),
        };
    }
    let cfg = file.resolve()?;
    install_signal_handlers();
    controller::fail_stop::install();

    let bus = CellBus::open(&cfg.instance, "cell-controller")
        .with_context(|| format!("opening cell instance {:?}", cfg.instance))?;
    if bus.stale_nodes_removed() > 0 {
        tracing::warn!(
            removed = bus.stale_nodes_removed(),
            "removed shared memory left by crashed processes"
        );
    }
    let ports = ControllerPorts::open(&bus)?;
    let _devices = lock_devices(&cfg)?;
    let sensor_can = match cfg.sensor_transport {
        SensorTransport::Can => Some(
            CanBusSpec::parse(&cfg.sensor_bus)
                .context("bus.sensor_bus")?
                .open(&bus)?,
        ),
        SensorTransport::Serial => None,
    };
    let serial = match cfg.sensor_transport {
        SensorTransport::Serial => Some(TtySerial::open(&cfg.serial_port, cfg.serial_baud)?),
        SensorTransport::Can => None,
    };
    let arm_bus: Option<AnyCanBus> = if sensor_can.is_some() && cfg.arm_bus == cfg.sensor_bus {
        None
    } else {
        Some(
            CanBusSpec::parse(&cfg.arm_bus)
                .context("bus.arm_bus")?
                .open(&bus)?,
        )
    };

    arm_fail_stop(
        cfg.arm_can_base_id,
        arm_bus.as_ref().or(sensor_can.as_ref()),
    );

    let gripper_link = match &cfg.gripper {
        Some(g) => {
            Some(TtySerial::open(&g.serial_port, g.driver.baud).context("gripper.serial_port")?)
        }
        None => None,
    };

    // Real-time settings last, after every allocation of start-up.
    let rt = controller::rt::apply(cfg.realtime_priority, cfg.lock_memory, cfg.cpu);
    match &rt.fifo {
        Ok(p) => tracing::info!(priority = p, "SCHED_FIFO granted"),
        Err(e) => tracing::warn!(
            "NOT real-time: {e}. Loop timing will suffer from other load (run as root or grant CAP_SYS_NICE / rtprio)."
        ),
    }
    if rt.fifo.is_ok()
        && cfg.wait == WaitStrategy::SpinPoll
        && let Some(share) = cfg.rt_throttling_share
    {
        let spin = if cfg.nap_ns == 0 {
            1.0
        } else {
            cfg.spin_fraction
        };
        if spin >= share {
            tracing::warn!(
                "spin fraction {spin:.2} ≥ the kernel's RT share {share:.2}: the kernel will \
                 throttle the loop (lower loop.spin_fraction or set kernel.sched_rt_runtime_us=-1)"
            );
        } else {
            tracing::warn!(
                "the kernel's RT throttling is on ({:.0} %): it may take the loop's CPU for up \
                 to 50 ms at a time to run starved tasks; set kernel.sched_rt_runtime_us=-1 for \
                 a hard loop",
                share * 100.0
            );
        }
    }
    if let Err(e) = &rt.memory_locked {
        tracing::warn!(
            "memory NOT locked: {e}. Page faults may delay the loop (grant CAP_IPC_LOCK / memlock)."
        );
    }
    match &rt.affinity {
        Ok(Some(cpu)) => tracing::info!(cpu, "loop pinned"),
        Ok(None) => {}
        Err(e) => tracing::warn!("CPU affinity NOT set: {e}"),
    }
    tracing::info!(
        instance = %cfg.instance,
        rate_hz = 1e9 / cfg.period_ns as f64,
        wait = ?cfg.wait,
        spin_fraction = cfg.spin_fraction,
        sensors = cfg.sensor_count,
        gripper = cfg.gripper.as_ref().map_or("none", |g| g.serial_port.as_str()),
        time_scale = cfg.time_scale,
        "controller up, arm halted"
    );
    if cfg.time_scale > 1.0 {
        tracing::warn!(
            time_scale = cfg.time_scale,
            "virtual cell: motions run {}x faster than real time (safety timeouts stay in wall time)",
            cfg.time_scale
        );
    }

    inject_panic_for_tests();
    let clock = MonotonicClock;
    let mut hard_loop = HardLoop::new(
        cfg,
        SensorInputs {
            can: sensor_can,
            serial,
        },
        arm_bus,
        gripper_link,
        ports,
        rt.flags(),
        clock.now_ns(),
    )?;
    hard_loop.run(&clock, &STOP);
    let stats = hard_loop.statistics();
    tracing::info!(
        iterations = stats.iterations,
        overruns = stats.overruns,
        max_jitter_us = stats.max_jitter_ns as f64 / 1e3,
        worst_iteration_us = stats.worst_iteration_ns as f64 / 1e3,
        "controller stopped, arm halted"
    );
    let heap = controller::rt_alloc::stats();
    if heap.system_allocations_in_cyclic > 0 {
        tracing::warn!(
            count = heap.system_allocations_in_cyclic,
            "the loop reached the system allocator (a peer joined or left mid-run?)"
        );
    }
    Ok(())
}

/// Arms the fail-stop with the arm's QUICK_STOP frame and its socket, when the arm is on
/// SocketCAN (on a virtual bus the arm's watchdog is the stop; see controller::fail_stop).
/// Locks every SocketCAN interface and serial port of `cfg` for this process
/// ([`DeviceLock`]): a second controller on one of them is refused, naming the first.
fn lock_devices(cfg: &controller::config::Resolved) -> anyhow::Result<Vec<DeviceLock>> {
    let mut names: Vec<(&'static str, String)> = Vec::new();
    let mut can = |spec: &str| -> anyhow::Result<()> {
        if let CanBusSpec::SocketCan(name) = CanBusSpec::parse(spec)? {
            names.push(("CAN interface", name));
        }
        Ok(())
    };
    match cfg.sensor_transport {
        SensorTransport::Can => can(&cfg.sensor_bus).context("bus.sensor_bus")?,
        SensorTransport::Serial => {}
    }
    can(&cfg.arm_bus).context("bus.arm_bus")?;
    if cfg.sensor_transport == SensorTransport::Serial {
        names.push(("serial port", cfg.serial_port.clone()));
    }
    if let Some(g) = &cfg.gripper {
        names.push(("serial port", g.serial_port.clone()));
    }
    names.sort();
    names.dedup();
    names
        .iter()
        .map(|(kind, name)| DeviceLock::acquire(kind, name).map_err(anyhow::Error::from))
        .collect()
}

fn arm_fail_stop(base_id: u16, arm: Option<&AnyCanBus>) {
    let Some(AnyCanBus::SocketCan(bus)) = arm else {
        tracing::info!("arm on a virtual bus: a crash leaves the stop to the arm's watchdog");
        return;
    };
    let layout = drivers::protocol::arm_can::ArmCanLayout { base_id };
    match layout.quick_stop(
        drivers::protocol::arm_can::StopReason::ControllerFailure as u8,
        0,
    ) {
        Ok(frame) => controller::fail_stop::arm(
            bus.raw_fd(),
            drivers::can::socketcan_bus::frame_bytes(&frame),
        ),
        Err(e) => tracing::warn!("fail-stop NOT armed: {e}"),
    }
}

/// Tests only (debug builds): `MARKCELL_TEST_PANIC_AFTER_MS=N` panics a thread after N ms
/// and then aborts, as a release build (`panic = "abort"`) does on any panic. Release
/// binaries have no such hook.
fn inject_panic_for_tests() {
    #[cfg(debug_assertions)]
    if let Some(ms) = std::env::var("MARKCELL_TEST_PANIC_AFTER_MS")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
    {
        std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(ms));
            let _ = std::panic::catch_unwind(|| {
                #[allow(clippy::panic)]
                {
                    panic!("injected panic (MARKCELL_TEST_PANIC_AFTER_MS)")
                }
            });
            std::process::abort();
        });
    }
}
