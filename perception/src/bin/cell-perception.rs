//! `cell-perception`: reads the hand camera's frames, measures and fuses marks, publishes
//! mark observations, object estimates and a report per frame (see `perception::service`).
//! Runs until SIGINT or SIGTERM.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use perception::reliability::ReliabilityConfig;
use perception::service::{PerceptionNode, PerceptionSetup};
use perception::{Camera, ReaderConfig};

/// The perception process of the cell.
#[derive(Debug, Parser)]
#[command(name = "cell-perception", version)]
struct Args {
    /// iceoryx2 cell instance (service name prefix), as the other processes use.
    #[arg(long, default_value = "default")]
    instance: String,
    /// Camera calibration (TOML); default: the shipped virtual hand camera.
    #[arg(long)]
    camera: Option<PathBuf>,
    /// Perception config (TOML with a `[reliability]` table); default: built-in defaults.
    #[arg(long)]
    config: Option<PathBuf>,
}

/// The config file: `[reliability]` (see `perception::reliability::ReliabilityConfig`).
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
struct ConfigFile {
    reliability: ReliabilityConfig,
}

/// Largest config file read.
const MAX_CONFIG_BYTES: u64 = 64 * 1024;

fn load_config(path: &std::path::Path) -> anyhow::Result<ConfigFile> {
    let len = std::fs::metadata(path)
        .with_context(|| format!("cannot read {}", path.display()))?
        .len();
    anyhow::ensure!(
        len <= MAX_CONFIG_BYTES,
        "{}: {len} bytes, at most {MAX_CONFIG_BYTES}",
        path.display()
    );
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}", path.display()))
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber_init();
    let args = Args::parse();
    let camera = match &args.camera {
        Some(p) => Camera::load(p).with_context(|| format!("camera {}", p.display()))?,
        None => Camera::from_toml_str(perception::cameras::HAND_CAMERA)?,
    };
    let config = match &args.config {
        Some(p) => load_config(p)?,
        None => ConfigFile::default(),
    };
    let maps = config.reliability.load_maps().context("StdDev maps")?;
    let stop = shm_schema::process::stop_on_signals();
    let mut node = PerceptionNode::open(PerceptionSetup {
        instance: args.instance,
        camera,
        reader: ReaderConfig::default(),
        reliability: config.reliability,
        maps,
    })?;
    tracing::info!("perception running");
    node.run(stop)?;
    tracing::info!("perception stopped: {:?}", node.stats());
    Ok(())
}

fn tracing_subscriber_init() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
}
