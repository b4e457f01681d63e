//! `cell sim --config CELL.toml [--scene paper|random:N|FILE]`: the virtual cell for a cell
//! file — its layout, camera and devices on the buses the file names — with the scene's
//! objects on its table. `cell run` against it in another terminal is the whole cell on a
//! laptop.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use sim::cell::{CellOptions, VirtualCell};
use sim::world::{ContainerSpec, SceneSpec, TableSpec};
use supervisor::cell_file::Cell;

/// Arguments of `cell sim`.
#[derive(Debug, Clone, Args)]
pub struct SimArgs {
    /// The cell file whose virtual cell to run.
    #[arg(long)]
    pub config: PathBuf,
    /// What stands on the table: `paper` (the paper's Fig. 8), `random:N` (random scene N)
    /// or a scene file.
    #[arg(long, default_value = "paper")]
    pub scene: String,
    /// Seed of sensor noise and image effects.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// The virtual cell's truth for the scene named on the command line: `paper`, `random:N`
/// (both drawn for the paper cell's table) or a scene file, its objects on `cell`'s layout
/// (and checked there: none inside the table, a container or another object).
pub fn scene_named(name: &str, cell: &Cell) -> anyhow::Result<SceneSpec> {
    if name == "paper" {
        return Ok(truth_of(cell, &SceneSpec::paper()));
    }
    if let Some(n) = name.strip_prefix("random:") {
        let seed: u64 = n
            .parse()
            .with_context(|| format!("--scene {name}: {n:?} is not a scene number"))?;
        return Ok(truth_of(cell, &SceneSpec::random(seed)));
    }
    let layout = truth_of(cell, &SceneSpec::empty(&cell.name));
    sim::world::file::SceneFile::load(Path::new(name))
        .and_then(|f| f.on(&layout))
        .with_context(|| format!("scene {name}"))
}

/// The virtual cell's truth: the cell file's layout, the scene's objects. (A virtual cell
/// without calibration errors: what the cell file states is what stands there.)
pub fn truth_of(cell: &Cell, scene: &SceneSpec) -> SceneSpec {
    let mut truth = scene.clone();
    truth.table = TableSpec {
        robot_from_table: cell.table.robot_from_table,
        size_m: cell.table.size_m,
        thickness_m: cell.table.thickness_m,
        description: Some(cell.table_description.clone()),
    };
    truth.containers = cell
        .containers
        .iter()
        .map(|c| ContainerSpec {
            name: c.name.clone(),
            robot_from_container: c.robot_from_container,
            inner_size_m: c.inner_size_m,
            height_m: c.height_m,
            wall_m: c.wall_m,
        })
        .collect();
    truth.hand_from_camera = cell.camera.flange_from_camera;
    truth.robot_from_hand_home = cell.home;
    truth
}

/// Links the virtual gripper's pseudo-terminal where the cell file names the gripper's
/// port (replacing only a link left by an earlier run, never a file or a device).
fn link_gripper_port(cell: &Cell, pty: &str) -> anyhow::Result<Option<PathBuf>> {
    let port = &cell.controller.gripper.serial_port;
    if port.is_empty() {
        return Ok(None);
    }
    let path = PathBuf::from(port);
    match std::fs::symlink_metadata(&path) {
        Ok(m) if m.file_type().is_symlink() => std::fs::remove_file(&path)
            .with_context(|| format!("cannot replace the old link {port}"))?,
        Ok(_) => anyhow::bail!(
            "{}: devices.controller.gripper.serial_port {port} exists and is not a link: \
             the virtual cell links its gripper there",
            cell.path.display()
        ),
        Err(_) => {}
    }
    std::os::unix::fs::symlink(pty, &path)
        .with_context(|| format!("cannot link the virtual gripper at {port}"))?;
    Ok(Some(path))
}

/// Runs the virtual cell until SIGINT or SIGTERM.
pub fn run_sim(args: &SimArgs) -> anyhow::Result<()> {
    let cell = Cell::load(&args.config)?;
    let truth = scene_named(&args.scene, &cell)?;
    let stop = shm_schema::process::stop_on_signals();
    let objects = truth.objects.len();
    let mut vcell = VirtualCell::open(CellOptions {
        instance: cell.instance().to_owned(),
        scene: truth,
        seed: args.seed,
        time_scale: cell.time_scale(),
        sensor_bus: cell.controller.bus.sensor_bus.clone(),
        arm_bus: cell.controller.bus.arm_bus.clone(),
        camera: cell.camera.intrinsics,
        gripper: cell.controller.gripper.model.spec(),
    })?;
    let link = link_gripper_port(&cell, vcell.gripper_port())?;
    let mut out = std::io::stdout();
    writeln!(
        out,
        "virtual cell {:?} on instance {:?}: {} objects ({}), gripper on {}",
        cell.name,
        cell.instance(),
        objects,
        args.scene,
        link.as_ref()
            .map_or(vcell.gripper_port().to_owned(), |l| l.display().to_string())
    )?;
    writeln!(out, "gripper_port={}", vcell.gripper_port())?;
    out.flush()?;
    let result = vcell.run(stop);
    if let Some(l) = link {
        let _ = std::fs::remove_file(l);
    }
    result
}
