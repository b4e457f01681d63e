//! `cell-sim`: the virtual cell as a process (see `sim::cell`). Prints
//! `gripper_port=<pty>` on stdout once every device is up (and writes the same line to
//! `--ready-file`), then runs until SIGINT or SIGTERM.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use drivers::protocol::gripper::GripperSpec;
use sim::cell::{CellOptions, VirtualCell};
use sim::world::SceneSpec;

/// The virtual cell: table, objects with marks, arm, gripper, proximity sensors, camera.
#[derive(Debug, Parser)]
#[command(name = "cell-sim", version)]
struct Args {
    /// iceoryx2 cell instance (service name prefix), as the other processes use.
    #[arg(long, default_value = "default")]
    instance: String,
    /// `paper` (the paper's Fig. 8), `random` (seeded by --scene-seed) or a scene file.
    #[arg(long, default_value = "paper")]
    scene: String,
    /// Seed of a random scene.
    #[arg(long, default_value_t = 1)]
    scene_seed: u64,
    /// Seed of sensor noise and image effects.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Cell time per wall time (1–1000); the controller must use the same.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// CAN bus of the proximity sensors.
    #[arg(long, default_value = "virtual:sensors")]
    sensor_bus: String,
    /// CAN bus of the arm.
    #[arg(long, default_value = "virtual:arm")]
    arm_bus: String,
    /// Camera calibration (TOML); default: the shipped hand camera.
    #[arg(long)]
    camera: Option<PathBuf>,
    /// Also write the ready line to this file.
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let scene = match args.scene.as_str() {
        "paper" => SceneSpec::paper(),
        "random" => SceneSpec::random(args.scene_seed),
        path => SceneSpec::from_file(std::path::Path::new(path))
            .with_context(|| format!("scene {path}"))?,
    };
    let camera = match &args.camera {
        Some(p) => {
            perception::Camera::load(p).with_context(|| format!("camera {}", p.display()))?
        }
        None => perception::Camera::from_toml_str(perception::cameras::HAND_CAMERA)?,
    };
    let stop = shm_schema::process::stop_on_signals();
    let mut cell = VirtualCell::open(CellOptions {
        instance: args.instance,
        scene,
        seed: args.seed,
        time_scale: args.time_scale,
        sensor_bus: args.sensor_bus,
        arm_bus: args.arm_bus,
        camera,
        gripper: GripperSpec::TWO_F_140,
    })?;
    let line = format!("gripper_port={}\n", cell.gripper_port());
    if let Some(p) = &args.ready_file {
        std::fs::write(p, &line).with_context(|| format!("ready file {}", p.display()))?;
    }
    let mut out = std::io::stdout();
    out.write_all(line.as_bytes())?;
    out.flush()?;
    cell.run(stop)?;
    tracing::info!("virtual cell stopped: {:?}", cell.stats());
    Ok(())
}
