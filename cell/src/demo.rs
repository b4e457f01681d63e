//! `cell demo`: the paper's experiment on the virtual cell, as separate processes over
//! iceoryx2 — `cell-sim` (devices on CAN, serial and shared memory), `cell-controller`
//! (the hard loop), `cell-perception` — sequenced by this supervisor, trial after trial.
//! Prints a table per trial and writes a report folder (an SVG top view per trial and
//! `summary.json`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector3;
use serde::Serialize;
use sim::world::SceneSpec;

use crate::report;
use supervisor::link::{SupervisorLink, Watch};
use supervisor::planning::{PlannerConfig, Table};
use supervisor::processes::{Managed, sibling_binary};
use supervisor::task::{CellProcesses, TaskConfig, TrialRecord, run_trial};

/// Arguments of `cell demo`.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Trials to run.
    #[arg(long, default_value_t = 15)]
    pub trials: usize,
    /// Seed of the trials (image noise, sensor noise; random scenes).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Arm speed in free motion, mm/s (the paper: 70; its estimate: 500). The hand approach
    /// stays at 10 mm/s.
    #[arg(long, default_value_t = 70.0)]
    pub speed: f64,
    /// `paper` (Fig. 8), `random` (2–8 objects per trial, seeded), `random:N` (random
    /// scene N in every trial: trial k of `--scene random --seed S` is scene S·1000 + k) or
    /// a scene file (TOML).
    #[arg(long, default_value = "paper")]
    pub scene: String,
    /// Cell time per wall time of the virtual cell (1–1000).
    #[arg(long, default_value_t = 200.0)]
    pub time_scale: f64,
    /// Frames averaged per mark measurement (paper §3.2).
    #[arg(long, default_value_t = 3)]
    pub frames: u32,
    /// Report folder.
    #[arg(long, default_value = "demo-report")]
    pub report: PathBuf,
    /// Print the summary as JSON instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Pass the processes' warnings through to stderr.
    #[arg(long)]
    pub verbose: bool,
    /// iceoryx2 instance; default: one of this process's own.
    #[arg(long)]
    pub instance: Option<String>,
    /// Fault injection (tests): SIGKILL perception before this capture of every trial.
    #[arg(long, hide = true)]
    pub kill_perception_at: Option<u64>,
}

/// The controller configuration of the virtual cell (written into the report folder).
const DEMO_CONTROLLER_CONFIG: &str = "# cell demo: the controller of the virtual cell\n\
# Three processes share two cores here: a sensor counts as silent after 20 ms, not 5.\n\
[sensors]\n\
timeout_ms = 20.0\n\
[gripper]\n\
model = \"2f-140\"\n\
default_speed_mm_s = 100.0\n\
# An industrial arm's limits, within the emulated arm's (1 m/s, 4 m/s², 172°/s, 15 rad/s²):\n\
# at 500 mm/s a turn accelerates at 2.5 m/s² × 150°/s / 500 mm/s = 13 rad/s².\n\
[limits]\n\
max_accel_mm_s2 = 2500.0\n\
max_angular_speed_deg_s = 150.0\n";

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub trials: usize,
    pub successes: usize,
    pub worst_translation_error_mm: f64,
    pub worst_rotation_error_deg: f64,
    pub mean_work_time_s: f64,
    pub wall_time_s: f64,
    pub scene: String,
    pub speed_mm_s: f64,
    pub time_scale: f64,
    pub per_trial: Vec<TrialRecord>,
}

fn validate(args: &DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        (1..=10_000).contains(&args.trials),
        "--trials {} is outside 1..=10000",
        args.trials
    );
    anyhow::ensure!(
        args.speed.is_finite() && (10.0..=500.0).contains(&args.speed),
        "--speed {} mm/s is outside 10..=500 (the controller's limit is 500)",
        args.speed
    );
    anyhow::ensure!(
        args.time_scale.is_finite() && (1.0..=1000.0).contains(&args.time_scale),
        "--time-scale {} is outside 1..=1000",
        args.time_scale
    );
    anyhow::ensure!(
        (1..=16).contains(&args.frames),
        "--frames {} is outside 1..=16",
        args.frames
    );
    Ok(())
}

/// The scene of trial `k`.
fn scene_of(args: &DemoArgs, k: usize) -> anyhow::Result<(SceneSpec, Vec<String>)> {
    match args.scene.as_str() {
        "paper" => Ok((SceneSpec::paper(), vec!["--scene".into(), "paper".into()])),
        "random" => {
            let s = args.seed.wrapping_mul(1000).wrapping_add(k as u64);
            Ok((
                SceneSpec::random(s),
                vec![
                    "--scene".into(),
                    "random".into(),
                    "--scene-seed".into(),
                    s.to_string(),
                ],
            ))
        }
        random
            if random
                .strip_prefix("random:")
                .is_some_and(|n| n.parse::<u64>().is_ok()) =>
        {
            let s = random.trim_start_matches("random:").to_owned();
            let seed: u64 = s.parse()?;
            Ok((
                SceneSpec::random(seed),
                vec!["--scene".into(), "random".into(), "--scene-seed".into(), s],
            ))
        }
        path => {
            let spec =
                SceneSpec::from_file(Path::new(path)).with_context(|| format!("scene {path}"))?;
            Ok((spec, vec!["--scene".into(), path.to_owned()]))
        }
    }
}

/// The task's view of the cell configuration: table, containers, hand-eye, home.
fn task_config(spec: &SceneSpec, args: &DemoArgs) -> anyhow::Result<TaskConfig> {
    let t = &spec.table;
    let table = Table {
        robot_from_table: t.robot_from_table,
        size_m: t.size_m,
        thickness_m: t.thickness_m,
        sigma_m: 0.0005,
    };
    let containers: BTreeMap<String, Vector3<f64>> = spec
        .containers
        .iter()
        .map(|c| {
            let p = c.robot_from_container * nalgebra::Point3::new(0.0, 0.0, c.height_m);
            (c.name.clone(), p.coords)
        })
        .collect();
    let planner = PlannerConfig {
        approach_speed_m_s: 0.010,
        slow_speed_m_s: 0.005,
        standoff_m: 0.060,
        ..PlannerConfig::default()
    };
    Ok(TaskConfig {
        hand_from_camera: spec.hand_from_camera,
        table,
        containers,
        container_depth_m: spec
            .containers
            .iter()
            .map(|c| c.height_m)
            .fold(f64::INFINITY, f64::min)
            .min(1.0),
        table_marks_m: t
            .description
            .iter()
            .flat_map(|d| d.marks.iter())
            .map(|m| (t.robot_from_table * m.object_from_mark).translation.vector)
            .collect(),
        container_wall_m: spec.containers.iter().map(|c| c.wall_m).fold(0.0, f64::max),
        container_half_m: spec
            .containers
            .iter()
            .map(|c| c.inner_size_m[0].max(c.inner_size_m[1]) / 2.0)
            .fold(0.0, f64::max),
        home: spec.robot_from_hand_home,
        speed_m_s: args.speed / 1000.0,
        planner,
        frames_per_view: args.frames,
        centre_distance_m: 0.30,
        safe_z_m: 0.38,
        camera: perception::Camera::from_toml_str(perception::cameras::HAND_CAMERA)?,
        time_scale: args.time_scale,
        frame_time_s: 0.1,
        max_rounds: spec.objects.len() * 2 + 2,
    })
}

/// The three processes of one trial.
struct TrialCell {
    instance: String,
    verbose: bool,
    perception_bin: PathBuf,
    perception: Option<Managed>,
    controller: Managed,
    sim: Managed,
    kill_at: Option<u64>,
}

impl TrialCell {
    fn start(
        args: &DemoArgs,
        instance: &str,
        scene_args: &[String],
        trial: usize,
        controller_config: &Path,
    ) -> anyhow::Result<Self> {
        let sim_bin = sibling_binary("cell-sim")?;
        let ctl_bin = sibling_binary("cell-controller")?;
        let perception_bin = sibling_binary("cell-perception")?;
        let k = args.time_scale.to_string();
        let mut sim_args = vec![
            "--instance".into(),
            instance.into(),
            "--time-scale".into(),
            k.clone(),
            "--seed".into(),
            (args.seed.wrapping_mul(7919) + trial as u64).to_string(),
        ];
        sim_args.extend_from_slice(scene_args);
        let mut sim = Managed::spawn("cell-sim", &sim_bin, &sim_args, args.verbose)?;
        let port = sim.wait_for_line("gripper_port=", Duration::from_secs(20))?;
        let controller = Managed::spawn(
            "cell-controller",
            &ctl_bin,
            &[
                "--config".into(),
                controller_config.display().to_string(),
                "--instance".into(),
                instance.into(),
                "--gripper-serial".into(),
                port,
                "--time-scale".into(),
                k,
                "--sensors".into(),
                "6".into(),
                "--wait".into(),
                "sleep".into(),
                "--realtime-priority".into(),
                "0".into(),
            ],
            args.verbose,
        )?;
        let mut cell = Self {
            instance: instance.into(),
            verbose: args.verbose,
            perception_bin,
            perception: None,
            controller,
            sim,
            kill_at: args.kill_perception_at,
        };
        cell.restart_perception()?;
        Ok(cell)
    }
}

impl Watch for TrialCell {
    fn check(&mut self) -> Option<String> {
        if let Some(e) = self.sim.exited() {
            return Some(e);
        }
        if let Some(e) = self.controller.exited() {
            return Some(e);
        }
        self.perception.as_mut().and_then(|p| p.exited())
    }
}

impl CellProcesses for TrialCell {
    fn restart_perception(&mut self) -> anyhow::Result<()> {
        if let Some(mut p) = self.perception.take() {
            p.stop(Duration::from_millis(200));
        }
        self.perception = Some(Managed::spawn(
            "cell-perception",
            &self.perception_bin,
            &["--instance".into(), self.instance.clone()],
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
}

/// Runs the demo; returns the summary (the caller prints it and picks the exit code).
pub fn run_demo(args: &DemoArgs) -> anyhow::Result<Summary> {
    validate(args)?;
    // Found (or, run through `cargo run --bin cell`, built) before the clock starts: the
    // wall time is the experiment's, not a build's.
    for name in ["cell-sim", "cell-controller", "cell-perception"] {
        sibling_binary(name)?;
    }
    let wall = Instant::now();
    let instance = args
        .instance
        .clone()
        .unwrap_or_else(|| format!("demo-{}", std::process::id()));
    std::fs::create_dir_all(&args.report)
        .with_context(|| format!("report folder {}", args.report.display()))?;
    // The virtual cell's gripper is the 140 mm model (the hand opens to 100 mm).
    let controller_config = args.report.join("controller.toml");
    std::fs::write(&controller_config, DEMO_CONTROLLER_CONFIG)?;
    let bar = ProgressBar::new(args.trials as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} trial {pos}/{len} [{elapsed_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    if args.json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut per_trial = Vec::new();
    for k in 0..args.trials {
        let (spec, scene_args) = scene_of(args, k)?;
        let cfg = task_config(&spec, args)?;
        let trial_instance = format!("{instance}-{k}");
        supervisor::flight_log::start();
        let record =
            match TrialCell::start(args, &trial_instance, &scene_args, k, &controller_config) {
                Ok(mut cell) => {
                    let mut link = SupervisorLink::open(&trial_instance)?;
                    let rec = run_trial(&mut link, &mut cell, &cfg);
                    drop(cell);
                    rec
                }
                Err(e) => TrialRecord {
                    failure: Some(format!("the cell did not start: {e:#}")),
                    ..TrialRecord::default()
                },
            };
        report::write_trial_svg(&args.report, k + 1, &spec, &record)?;
        let log = supervisor::flight_log::take();
        if record.failure.is_some() && !log.is_empty() {
            let path = args.report.join(format!("trial-{:02}.log", k + 1));
            std::fs::write(&path, log.join("\n") + "\n")
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        bar.set_message(match &record.failure {
            None => format!("trial {} ok", k + 1),
            Some(f) => format!("trial {} failed: {f}", k + 1),
        });
        bar.inc(1);
        per_trial.push(record);
    }
    bar.finish_and_clear();
    let worst = |f: fn(&supervisor::task::EstimateRecord) -> f64| {
        per_trial
            .iter()
            .flat_map(|t| t.estimates.iter().map(f))
            .fold(0.0, f64::max)
    };
    let successes = per_trial.iter().filter(|t| t.success).count();
    let summary = Summary {
        trials: per_trial.len(),
        successes,
        worst_translation_error_mm: worst(|e| e.translation_error_mm),
        worst_rotation_error_deg: worst(|e| e.rotation_error_deg),
        mean_work_time_s: per_trial.iter().map(|t| t.cell_time_s).sum::<f64>()
            / per_trial.len().max(1) as f64,
        wall_time_s: wall.elapsed().as_secs_f64(),
        scene: args.scene.clone(),
        speed_mm_s: args.speed,
        time_scale: args.time_scale,
        per_trial,
    };
    let json = serde_json::to_string_pretty(&summary)?;
    std::fs::write(args.report.join("summary.json"), &json)?;
    Ok(summary)
}

/// The tables a person reads.
pub fn print_summary(summary: &Summary, report_dir: &Path) {
    println!(
        "{:>5}  {:<7}  {:>8}  {:>7}  {:>9}  {:>9}  {:>8}  {:>7}  {:>8}  {:>7}  failure",
        "trial",
        "result",
        "worst mm",
        "worst °",
        "cell s",
        "search s",
        "QR s",
        "motion s",
        "plan s",
        "wall s"
    );
    for (k, t) in summary.per_trial.iter().enumerate() {
        let mm = t
            .estimates
            .iter()
            .map(|e| e.translation_error_mm)
            .fold(0.0, f64::max);
        let deg = t
            .estimates
            .iter()
            .map(|e| e.rotation_error_deg)
            .fold(0.0, f64::max);
        println!(
            "{:>5}  {:<7}  {:>8.2}  {:>7.2}  {:>9.1}  {:>9.1}  {:>8.2}  {:>7.1}  {:>8.3}  {:>7.1}  {}",
            k + 1,
            if t.success { "ok" } else { "FAILED" },
            mm,
            deg,
            t.cell_time_s,
            t.time.search_and_measurement_s,
            t.time.qr_reading_s,
            t.time.motion_s,
            t.time.planning_s,
            t.wall_time_s,
            t.failure.as_deref().unwrap_or("")
        );
    }
    println!();
    for (k, t) in summary.per_trial.iter().enumerate() {
        for e in &t.estimates {
            println!(
                "  trial {:>2}  {:<14} error {:>6.2} mm {:>5.2}°  marks used {} rejected {}",
                k + 1,
                e.object,
                e.translation_error_mm,
                e.rotation_error_deg,
                e.marks_used,
                e.marks_rejected
            );
        }
    }
    println!();
    println!(
        "{}/{} trials succeeded (paper: 13/15); worst errors {:.2} mm and {:.2}° (paper: 20.9 mm, 5.2°); \
         mean work time {:.1} s of cell time at {} mm/s; {:.1} s wall for all trials",
        summary.successes,
        summary.trials,
        summary.worst_translation_error_mm,
        summary.worst_rotation_error_deg,
        summary.mean_work_time_s,
        summary.speed_mm_s,
        summary.wall_time_s
    );
    println!(
        "report: {} (trial-NN.svg top views, trial-NN.log of a failed trial, summary.json)",
        report_dir.display()
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        demo: DemoArgs,
    }

    fn paper_config() -> TaskConfig {
        let args = Cli::try_parse_from(["demo"]).unwrap().demo;
        task_config(&SceneSpec::paper(), &args).unwrap()
    }

    /// A grasp the object's own box forbids (too wide for the jaw, or a finger in the box at
    /// the grasp pose) is refused in every scene: a description shipped with one offers
    /// fewer candidates than it seems to (the bottle's diagonal side grasps did).
    #[test]
    fn every_shipped_grasp_fits_its_own_object_standing_alone_on_the_table() {
        use supervisor::planning::{
            HandModel, KnownObject, ObstacleRef, RefusalReason, Scene, Workspace, plan,
        };
        let cfg = paper_config();
        let t = cfg.table;
        let centre =
            t.robot_from_table * nalgebra::Point3::new(t.size_m[0] / 2.0, t.size_m[1] / 2.0, 0.0);
        let hand = HandModel::paper_like();
        let mut checked = 0;
        for (file, text) in perception::objects::ALL {
            let d = perception::ObjectDescription::from_toml_str(text).unwrap();
            if d.kind != perception::description::Kind::Object {
                continue;
            }
            for yaw_deg in [0.0_f64, 35.0, 90.0] {
                let shape = supervisor::candidates::box_of(&d.shape);
                let object = KnownObject {
                    name: d.name.clone(),
                    storage: d.container.clone(),
                    shape,
                    robot_from_object: nalgebra::Isometry3::from_parts(
                        nalgebra::Translation3::from(centre.coords),
                        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_deg.to_radians()),
                    ),
                    covariance: nalgebra::Matrix6::from_diagonal(&nalgebra::Vector6::new(
                        1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5,
                    )),
                    candidates: supervisor::candidates::grasp_candidates(
                        &shape,
                        &d.grasps,
                        hand.max_opening_m,
                    ),
                };
                let scene = Scene {
                    name: file.into(),
                    table: t,
                    objects: vec![object],
                    unseen: Vec::new(),
                    hand: hand.clone(),
                    workspace: Workspace::default(),
                    config: cfg.planner,
                };
                let p = plan(&scene).unwrap();
                for r in &p.objects[0].refused {
                    let own = match &r.reason {
                        RefusalReason::JawOpening { .. } => true,
                        RefusalReason::Collision { obstacle, .. } => {
                            *obstacle == ObstacleRef::Target
                        }
                        _ => false,
                    };
                    assert!(
                        !own,
                        "{file} at yaw {yaw_deg}°: {} refused: {:?}",
                        r.candidate_name, r.reason
                    );
                }
                checked += d.grasps.len();
            }
        }
        assert!(checked >= 3 * 3 * 4, "{checked} grasps checked");
    }

    #[test]
    fn the_space_over_a_container_is_in_it_but_not_over_the_table_beside_it() {
        let mut cfg = paper_config();
        let t = cfg.table;
        // A container standing close beside the table's +y edge: its margin reaches over it.
        let edge = (t.robot_from_table * nalgebra::Point3::new(0.2, t.size_m[1], 0.0)).coords;
        let rim = edge + Vector3::new(0.0, cfg.container_half_m + 0.01, 0.1);
        cfg.containers = BTreeMap::from([("near".to_owned(), rim)]);
        assert!(cfg.in_container(&rim));
        assert!(cfg.in_container(&(rim + Vector3::new(0.0, 0.0, 0.1))));
        assert!(
            !cfg.in_container(&(rim + Vector3::new(0.0, 0.0, 0.4))),
            "far above"
        );
        let beside = edge + Vector3::new(0.0, 0.005, 0.05);
        assert!(cfg.in_container(&beside), "in the margin, off the table");
        let on_table = edge + Vector3::new(0.0, -0.005, 0.05);
        assert!(
            !cfg.in_container(&on_table),
            "in the margin, but over the table"
        );
    }
}
