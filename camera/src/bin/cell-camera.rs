//! `cell-camera`: the cell's camera as a process (see the `camera` crate). Prints
//! `camera_ready=<source description>` on stdout once the source streams and its ports are
//! open (and writes the same line to `--ready-file`), then answers capture requests until
//! SIGINT or SIGTERM.
//!
//! ```text
//! cell-camera --instance default --source v4l2:/dev/video0 --camera hand_camera.yaml \
//!     --flange-from-camera-mm 60,0,-120 --flange-from-camera-rpy-deg 0,0,0
//! cell-camera --instance offline --source folder:runs/table-1 --camera hand_camera.toml
//! ```

#![deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use camera::pose::{parse_triple, pose_from_mm_deg};
use camera::v4l2::{FormatChoice, V4l2Options};
use camera::{CameraService, FolderSource, FrameSource, ServiceConfig, SourceSpec, V4l2Source};
use clap::Parser;

/// The cell's camera: frames from a V4L2 device or a folder, on camera/frames.
#[derive(Debug, Parser)]
#[command(name = "cell-camera", version)]
struct Args {
    /// iceoryx2 cell instance (service name prefix), as the other processes use.
    #[arg(long, default_value = "default")]
    instance: String,
    /// `v4l2:/dev/videoN` or `folder:DIR` (DIR holds the images and poses.toml).
    #[arg(long)]
    source: SourceSpec,
    /// Camera calibration: camera TOML or ROS camera_info YAML; frames must have its size.
    #[arg(long)]
    camera: PathBuf,
    /// Hand-eye translation `T_flange_camera`, mm: X,Y,Z.
    #[arg(long, value_name = "X,Y,Z", allow_hyphen_values = true)]
    flange_from_camera_mm: Option<String>,
    /// Hand-eye rotation `T_flange_camera`, degrees roll,pitch,yaw (R = Rz Ry Rx).
    #[arg(long, value_name = "R,P,Y", allow_hyphen_values = true)]
    flange_from_camera_rpy_deg: Option<String>,
    /// V4L2 pixel format: auto (YUYV, else MJPEG, else GREY), yuyv, mjpeg or grey.
    #[arg(long, default_value = "auto")]
    pixel_format: FormatChoice,
    /// V4L2 buffers to stream into.
    #[arg(long, default_value_t = 4)]
    buffers: u32,
    /// Exposure when the device does not report one (V4L2_CID_EXPOSURE_ABSOLUTE), ms.
    #[arg(long, default_value_t = 10.0)]
    exposure_ms: f64,
    /// End of exposure to the end-of-frame stamp, ms; default one frame interval.
    #[arg(long)]
    readout_ms: Option<f64>,
    /// The arm's pose is taken only from feedback this close to the exposure, ms.
    #[arg(long, default_value_t = 20.0)]
    max_pose_age_ms: f64,
    /// A capture not filled within this ends short, ms.
    #[arg(long, default_value_t = 3000.0)]
    capture_timeout_ms: f64,
    /// Folder source: start over after the last frame instead of ending.
    #[arg(long)]
    repeat: bool,
    /// Also write the ready line to this file.
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

/// A duration from milliseconds, refused when not finite, negative or absurd.
fn millis(name: &str, ms: f64, max_ms: f64) -> anyhow::Result<Duration> {
    if !ms.is_finite() || !(0.0..=max_ms).contains(&ms) {
        anyhow::bail!("--{name} {ms}: must be 0..={max_ms} ms");
    }
    Ok(Duration::from_secs_f64(ms * 1e-3))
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
    let camera = perception::Camera::load(&args.camera)
        .with_context(|| format!("--camera {}", args.camera.display()))?;
    let hand_eye = match (
        &args.flange_from_camera_mm,
        &args.flange_from_camera_rpy_deg,
    ) {
        (Some(t), r) => {
            let t = parse_triple(t).map_err(|e| anyhow::anyhow!("--flange-from-camera-mm {e}"))?;
            let r = match r {
                Some(r) => parse_triple(r)
                    .map_err(|e| anyhow::anyhow!("--flange-from-camera-rpy-deg {e}"))?,
                None => anyhow::bail!(
                    "--flange-from-camera-mm needs --flange-from-camera-rpy-deg too (0,0,0 for none)"
                ),
            };
            Some(pose_from_mm_deg(t, r).map_err(|e| anyhow::anyhow!("hand-eye transform: {e}"))?)
        }
        (None, Some(_)) => {
            anyhow::bail!("--flange-from-camera-rpy-deg needs --flange-from-camera-mm too")
        }
        (None, None) => None,
    };
    let mut config = ServiceConfig::new(&args.instance);
    config.flange_from_camera = hand_eye;
    config.max_pose_age = millis("max-pose-age-ms", args.max_pose_age_ms, 10_000.0)?;
    config.capture_timeout = millis("capture-timeout-ms", args.capture_timeout_ms, 600_000.0)?;
    let stop = shm_schema::process::stop_on_signals();
    match &args.source {
        SourceSpec::V4l2(device) => {
            // Refused before the device is opened (the service checks it too).
            if hand_eye.is_none() {
                anyhow::bail!(
                    "--source {}: a live camera needs the hand-eye transform: give \
                     --flange-from-camera-mm and --flange-from-camera-rpy-deg",
                    args.source
                );
            }
            let options = V4l2Options {
                buffers: args.buffers,
                format: args.pixel_format,
                exposure_s: millis("exposure-ms", args.exposure_ms, 10_000.0)?.as_secs_f64(),
                readout_s: args
                    .readout_ms
                    .map(|ms| millis("readout-ms", ms, 10_000.0).map(|d| d.as_secs_f64()))
                    .transpose()?,
            };
            let source = V4l2Source::open(device, &camera, options)?;
            serve(source, config, &args, stop)
        }
        SourceSpec::Folder(dir) => {
            let source = FolderSource::open(dir, &camera, hand_eye.as_ref(), args.repeat)?;
            serve(source, config, &args, stop)
        }
    }
}

fn serve<S: FrameSource>(
    source: S,
    config: ServiceConfig,
    args: &Args,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<()> {
    let description = source.describe();
    let mut service = CameraService::open(source, config)?;
    let line = format!("camera_ready={description}\n");
    if let Some(p) = &args.ready_file {
        std::fs::write(p, &line).with_context(|| format!("ready file {}", p.display()))?;
    }
    let mut out = std::io::stdout();
    out.write_all(line.as_bytes())?;
    out.flush()?;
    let result = service.run(stop);
    tracing::info!("camera stopped: {:?}", service.stats());
    Ok(result?)
}
