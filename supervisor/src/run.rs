//! `cell run`: the cell's one production path. From a cell file it checks the devices the
//! file names, starts (or attaches to) `cell-controller`, `cell-perception` and the camera
//! source, and runs the pick task until the table is clear. `cell demo` runs the same code
//! on the virtual cell and judges the result against its truth in the demo layer alone.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::cell_file::{CameraSource, Cell};
use crate::link::{SupervisorLink, Watch};
use crate::processes::{Managed, sibling_binary};
use crate::task::{CellProcesses, TaskObserver, TrialRecord, run_trial};
use crate::task_config::TaskConfig;

/// How a run is started.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// The processes run already (started by systemd or by hand): start none.
    pub attach: bool,
    /// Search and plan, print the plan, move nothing but the search views.
    pub dry_run: bool,
    /// Where the run writes the processes' configurations.
    pub folder: PathBuf,
    /// Pass the processes' warnings through to stderr.
    pub verbose: bool,
    /// Fault injection (tests): SIGKILL perception before this capture.
    pub kill_perception_at: Option<u64>,
}

/// The devices the cell file names that this host does not have, each as
/// "field: what is wrong". Checked before anything is started or moves.
pub fn missing_devices(cell: &Cell) -> Vec<String> {
    let mut missing = Vec::new();
    let c = &cell.controller;
    for (field, bus) in [
        ("devices.controller.bus.sensor_bus", &c.bus.sensor_bus),
        ("devices.controller.bus.arm_bus", &c.bus.arm_bus),
    ] {
        if controller::config::is_virtual_bus(bus) {
            continue;
        }
        let uses_can = field.ends_with("arm_bus")
            || c.sensors.transport == controller::config::SensorTransport::Can;
        if uses_can && !Path::new("/sys/class/net").join(bus).exists() {
            missing.push(format!(
                "{field}: no CAN interface {bus:?} on this host (ip link show {bus})"
            ));
        }
    }
    if c.sensors.transport == controller::config::SensorTransport::Serial {
        missing.extend(missing_path(
            "devices.controller.sensors.serial_port",
            &c.sensors.serial_port,
        ));
    }
    if !c.gripper.serial_port.is_empty() {
        missing.extend(missing_path(
            "devices.controller.gripper.serial_port",
            &c.gripper.serial_port,
        ));
    }
    match &cell.camera.source {
        CameraSource::Virtual => {}
        CameraSource::V4l2(dev) => {
            missing.extend(missing_path("camera.source", &dev.display().to_string()))
        }
        CameraSource::Folder(dir) => {
            if !dir.is_dir() {
                missing.push(format!("camera.source: {} is not a folder", dir.display()));
            }
        }
    }
    missing
}

fn missing_path(field: &str, path: &str) -> Option<String> {
    if Path::new(path).exists() {
        return None;
    }
    let hint = if path.contains("markcell-") {
        " (is `cell sim` running for this cell file?)"
    } else {
        ""
    };
    Some(format!("{field}: {path} does not exist{hint}"))
}

/// The processes of a run, as the task sees them.
pub struct RunProcesses {
    instance: String,
    verbose: bool,
    attach: bool,
    perception_bin: PathBuf,
    perception_args: Vec<String>,
    perception: Option<Managed>,
    controller: Option<Managed>,
    camera: Option<Managed>,
    stop: &'static AtomicBool,
    kill_at: Option<u64>,
    /// Processes started by the caller whose death ends the run (the demo's `cell sim`).
    also: Vec<Managed>,
}

impl RunProcesses {
    /// Starts what the cell needs (nothing with `attach`); returns once each is up.
    pub fn start(
        cell: &Cell,
        opts: &RunOptions,
        stop: &'static AtomicBool,
    ) -> anyhow::Result<Self> {
        let instance = cell.instance().to_owned();
        let perception_bin = sibling_binary("cell-perception")?;
        std::fs::create_dir_all(&opts.folder)
            .with_context(|| format!("run folder {}", opts.folder.display()))?;
        let perception_config = opts.folder.join("perception.toml");
        if !opts.attach {
            crate::files::write_atomic(&perception_config, perception_toml(cell).as_bytes())?;
        }
        let perception_args = vec![
            "--instance".into(),
            instance.clone(),
            "--camera".into(),
            cell.camera.intrinsics_path.display().to_string(),
            "--config".into(),
            perception_config.display().to_string(),
        ];
        let mut procs = Self {
            instance,
            verbose: opts.verbose,
            attach: opts.attach,
            perception_bin,
            perception_args,
            perception: None,
            controller: None,
            camera: None,
            stop,
            kill_at: opts.kill_perception_at,
            also: Vec::new(),
        };
        if opts.attach {
            return Ok(procs);
        }
        let controller_config = opts.folder.join("controller.toml");
        crate::files::write_atomic(&controller_config, cell.controller_toml().as_bytes())?;
        procs.controller = Some(Managed::spawn(
            "cell-controller",
            &sibling_binary("cell-controller")?,
            &["--config".into(), controller_config.display().to_string()],
            opts.verbose,
        )?);
        procs.camera = match &cell.camera.source {
            CameraSource::Virtual => None,
            source => Some(crate::camera_source::start(cell, source, opts.verbose)?),
        };
        procs.restart_perception()?;
        Ok(procs)
    }
}

/// `cell-perception`'s configuration from the cell file.
fn perception_toml(cell: &Cell) -> String {
    let mut reliability = toml::Table::new();
    reliability.insert(
        "stddev_maps".into(),
        cell.perception.stddev_maps.display().to_string().into(),
    );
    reliability.insert(
        "frames_per_view".into(),
        i64::from(cell.perception.frames_per_view).into(),
    );
    let mut file = toml::Table::new();
    file.insert("reliability".into(), reliability.into());
    toml::to_string(&file).unwrap_or_default()
}

impl Watch for RunProcesses {
    fn check(&mut self) -> Option<String> {
        if let Some(why) = self.fatal() {
            return Some(why);
        }
        self.perception.as_mut().and_then(|p| p.exited())
    }
}

impl CellProcesses for RunProcesses {
    fn restart_perception(&mut self) -> anyhow::Result<()> {
        if self.attach {
            anyhow::bail!("attached to a running cell: restart cell-perception yourself");
        }
        if let Some(mut p) = self.perception.take() {
            p.stop(Duration::from_millis(200));
        }
        self.perception = Some(Managed::spawn(
            "cell-perception",
            &self.perception_bin,
            &self.perception_args,
            self.verbose,
        )?);
        Ok(())
    }

    fn maybe_kill_perception(&mut self, capture_index: u64) {
        if self.kill_at == Some(capture_index)
            && let Some(p) = self.perception.as_mut()
        {
            p.kill();
            self.kill_at = None;
        }
    }

    fn fatal(&mut self) -> Option<String> {
        if self.stop.load(Ordering::Relaxed) {
            return Some("stopped by the user (SIGINT or SIGTERM)".into());
        }
        for p in [&mut self.controller, &mut self.camera]
            .into_iter()
            .flatten()
        {
            if let Some(e) = p.exited() {
                return Some(e);
            }
        }
        self.also.iter_mut().find_map(|p| p.exited())
    }
}

impl std::fmt::Debug for RunProcesses {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunProcesses")
            .field("instance", &self.instance)
            .field("attach", &self.attach)
            .finish()
    }
}

/// Runs the pick task once on `cell`: checks its devices, starts its processes (unless
/// attached), runs until the table is clear, the task gives up, a process fails or `stop`
/// is set (the arm is stopped first). The processes it started are stopped on return;
/// `also` (started by the caller) are watched like them, and stopped last.
pub fn run_cell(
    cell: &Cell,
    opts: &RunOptions,
    stop: &'static AtomicBool,
    observer: &mut dyn TaskObserver,
    also: Vec<Managed>,
) -> anyhow::Result<TrialRecord> {
    let missing = missing_devices(cell);
    anyhow::ensure!(
        missing.is_empty(),
        "{}: refused before anything moves:\n  {}",
        cell.path.display(),
        missing.join("\n  ")
    );
    let mut cfg = TaskConfig::from_cell(cell);
    cfg.dry_run = opts.dry_run;
    let mut procs = RunProcesses::start(cell, opts, stop)?;
    procs.also = also;
    let mut link = SupervisorLink::open(cell.instance())?;
    let record = run_trial(&mut link, &mut procs, observer, &cfg);
    drop(link);
    drop(procs);
    Ok(record)
}

/// Progress lines for a person: one per step, with the wall time since the start; a step
/// repeated (the camera moved through several views) is one line with its count.
#[derive(Debug)]
pub struct ProgressLines {
    start: Instant,
    last: Option<(String, usize)>,
}

impl Default for ProgressLines {
    fn default() -> Self {
        Self {
            start: Instant::now(),
            last: None,
        }
    }
}

impl ProgressLines {
    fn line(&self, text: &str) {
        println!("[{:>7.1} s] {text}", self.start.elapsed().as_secs_f64());
    }

    /// Prints the step held back to count its repeats.
    pub fn flush(&mut self) {
        if let Some((what, n)) = self.last.take()
            && n > 1
        {
            self.line(&format!("{what} (x{n})"));
        }
    }
}

impl TaskObserver for ProgressLines {
    fn step(&mut self, what: &str) {
        match &mut self.last {
            Some((last, n)) if last == what => *n += 1,
            _ => {
                self.flush();
                self.line(what);
                self.last = Some((what.to_owned(), 1));
            }
        }
    }

    fn estimate(&mut self, r: &mut crate::task::EstimateRecord) {
        self.flush();
        self.line(&format!(
            "{} at ({:.1}, {:.1}, {:.1}) mm, yaw {:.1}°, from {} marks ({} rejected)",
            r.object,
            r.estimated_m[0] * 1e3,
            r.estimated_m[1] * 1e3,
            r.estimated_m[2] * 1e3,
            r.estimated_yaw_deg,
            r.marks_used,
            r.marks_rejected
        ));
    }
}
