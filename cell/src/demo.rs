//! `cell demo`: the paper's experiment on the virtual cell, trial after trial. Each trial is
//! a cell file (the base cell, `cells/paper.toml`, with the scene's layout and the trial's
//! instance), `cell sim` for it, and `cell run`'s own code path ([`run_cell`]); the
//! virtual cell's truth judges the result here alone ([`crate::judge`]). Prints a table per
//! trial and writes a report folder (the trials' cell files, an SVG top view per trial,
//! `summary.json`).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use sim::world::SceneSpec;
use supervisor::cell_file::{Cell, CellFileText};
use supervisor::processes::{Managed, sibling_binary};
use supervisor::run::{RunOptions, run_cell};

use crate::judge::{DemoTrial, Judge, failure_of};
use crate::report;

/// Arguments of `cell demo`.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Trials to run.
    #[arg(long, default_value_t = 15)]
    pub trials: usize,
    /// Number of the first trial (1-based): `--first-trial 142 --trials 1` replays trial 142
    /// of a series alone, with its scene and its noise.
    #[arg(long, default_value_t = 1)]
    pub first_trial: usize,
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
    /// The base cell file (devices, calibrations, tuning); default: `cells/paper.toml`.
    #[arg(long)]
    pub cell: Option<PathBuf>,
    /// Fault injection (tests): SIGKILL perception before this capture of every trial.
    #[arg(long, hide = true)]
    pub kill_perception_at: Option<u64>,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub trials: usize,
    pub successes: usize,
    /// Trials whose task certified the table clear at its end.
    pub certified_clear: usize,
    /// Trials that certified the table clear with an object left on it (the truth's word):
    /// must be none.
    pub left_on_certified_table: usize,
    pub worst_translation_error_mm: f64,
    pub worst_rotation_error_deg: f64,
    pub mean_work_time_s: f64,
    pub wall_time_s: f64,
    pub scene: String,
    pub speed_mm_s: f64,
    pub time_scale: f64,
    /// The base cell file the trials' cell files were made from.
    pub cell: String,
    pub per_trial: Vec<DemoTrial>,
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
        (1..=100_000).contains(&args.first_trial),
        "--first-trial {} is outside 1..=100000",
        args.first_trial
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

/// How `cell sim --scene` names the scene of trial `k`.
fn scene_name(args: &DemoArgs, k: usize) -> anyhow::Result<String> {
    Ok(match args.scene.as_str() {
        "random" => format!(
            "random:{}",
            args.seed.wrapping_mul(1000).wrapping_add(k as u64)
        ),
        "paper" => "paper".to_owned(),
        random if random.starts_with("random:") => random.to_owned(),
        path => std::path::absolute(path)
            .with_context(|| format!("scene {path}"))?
            .display()
            .to_string(),
    })
}

/// The base cell file: `--cell`, else `cells/paper.toml` here or in the source tree.
fn base_cell_path(args: &DemoArgs) -> PathBuf {
    if let Some(p) = &args.cell {
        return p.clone();
    }
    let here = PathBuf::from("cells/paper.toml");
    if here.is_file() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../cells/paper.toml")
}

/// Trial `k`'s cell file: the base cell (the virtual cell has no calibration error: the
/// cell states what stands there) with the trial's own instance and gripper link, and the
/// demo's speed, frames and time scale. Written into the report.
fn trial_cell(base: &Cell, args: &DemoArgs, instance: &str, k: usize) -> anyhow::Result<Cell> {
    let mut text: CellFileText = base.text_with_absolute_paths();
    text.name = format!("{}-trial-{:02}", base.name, k + 1);
    text.supervisor.speed_mm_s = args.speed;
    text.perception.frames_per_view = args.frames;
    let dir = args.report.join("cells");
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    let path = dir.join(format!("trial-{:02}.toml", k + 1));
    let mut cell = Cell::with_text(text, &path)?;
    let gripper = std::path::absolute(args.report.join(format!("trial-{:02}.gripper", k + 1)))?;
    cell.set_controller("bus", "instance", instance.into())?;
    cell.set_controller(
        "gripper",
        "serial_port",
        gripper.display().to_string().into(),
    )?;
    cell.set_controller("motion", "time_scale", args.time_scale.into())?;
    let cell = Cell::with_text(cell.text.clone(), &path)?;
    supervisor::files::write_atomic(&path, cell.to_toml().as_bytes())?;
    Ok(cell)
}

/// `cell sim` for a trial's cell file; returns once its devices are up.
fn start_sim(cell: &Cell, scene: &str, seed: u64, verbose: bool) -> anyhow::Result<Managed> {
    let exe = std::env::current_exe().context("where is this executable")?;
    let mut sim = Managed::spawn(
        "cell sim",
        &exe,
        &[
            "sim".into(),
            "--config".into(),
            cell.path.display().to_string(),
            "--scene".into(),
            scene.to_owned(),
            "--seed".into(),
            seed.to_string(),
        ],
        verbose,
    )?;
    sim.wait_for_line("gripper_port=", Duration::from_secs(20))?;
    Ok(sim)
}

/// One trial: its cell file, `cell sim`, `cell run`'s path, the judgement.
fn run_one(
    base: &Cell,
    args: &DemoArgs,
    instance: &str,
    k: usize,
    stop: &'static std::sync::atomic::AtomicBool,
) -> anyhow::Result<(SceneSpec, DemoTrial)> {
    let scene_name = scene_name(args, k)?;
    let spec = crate::sim_cmd::scene_named(&scene_name, base)?;
    let cell = trial_cell(base, args, instance, k)?;
    let noise_seed = args.seed.wrapping_mul(7919) + k as u64;
    let trial = match start_sim(&cell, &scene_name, noise_seed, args.verbose) {
        Ok(sim) => {
            let mut judge = Judge::open(instance)?;
            let opts = RunOptions {
                attach: false,
                dry_run: false,
                folder: args.report.join("run"),
                verbose: args.verbose,
                kill_perception_at: args.kill_perception_at,
            };
            match run_cell(&cell, &opts, stop, &mut judge, vec![sim]) {
                Ok(run) => {
                    let judged = judge.judge(&run);
                    DemoTrial {
                        number: k + 1,
                        run,
                        judged,
                    }
                }
                Err(e) => failed(format!("the cell did not start: {e:#}")),
            }
        }
        Err(e) => failed(format!("the virtual cell did not start: {e:#}")),
    };
    Ok((spec, trial))
}

fn failed(why: String) -> DemoTrial {
    DemoTrial {
        run: supervisor::task::TrialRecord {
            failure: Some(why),
            ..Default::default()
        },
        ..Default::default()
    }
}

/// Runs the demo; returns the summary (the caller prints it and picks the exit code).
pub fn run_demo(args: &DemoArgs) -> anyhow::Result<Summary> {
    validate(args)?;
    let base_path = base_cell_path(args);
    let base = Cell::load(&base_path)?;
    // Found (or, run through `cargo run --bin cell`, built) before the clock starts: the
    // wall time is the experiment's, not a build's.
    for name in ["cell-controller", "cell-perception"] {
        sibling_binary(name)?;
    }
    let stop = shm_schema::process::stop_on_signals();
    let wall = Instant::now();
    let instance = args
        .instance
        .clone()
        .unwrap_or_else(|| format!("demo-{}", std::process::id()));
    std::fs::create_dir_all(&args.report)
        .with_context(|| format!("report folder {}", args.report.display()))?;
    let bar = ProgressBar::new(args.trials as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} trial {pos}/{len} [{elapsed_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    if args.json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut per_trial = Vec::new();
    let first = args.first_trial - 1;
    for k in first..first + args.trials {
        let trial_instance = format!("{instance}-{k}");
        supervisor::flight_log::start();
        let (spec, mut trial) = run_one(&base, args, &trial_instance, k, stop)?;
        trial.number = k + 1;
        report::write_trial_svg(&args.report, k + 1, &spec, &trial)?;
        let log = supervisor::flight_log::take();
        let failure = failure_of(&trial);
        if failure.is_some() && !log.is_empty() {
            let path = args.report.join(format!("trial-{:02}.log", k + 1));
            supervisor::files::write_atomic(&path, (log.join("\n") + "\n").as_bytes())?;
        }
        bar.set_message(match &failure {
            None => format!("trial {} ok", k + 1),
            Some(f) => format!("trial {} failed: {f}", k + 1),
        });
        bar.inc(1);
        per_trial.push(trial);
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            break;
        }
    }
    bar.finish_and_clear();
    let worst = |f: fn(&supervisor::task::EstimateJudgement) -> f64| {
        per_trial
            .iter()
            .flat_map(|t| {
                t.run
                    .estimates
                    .iter()
                    .filter_map(|e| e.judged.as_ref().map(f))
            })
            .fold(0.0, f64::max)
    };
    let successes = per_trial.iter().filter(|t| t.judged.success).count();
    let summary = Summary {
        trials: per_trial.len(),
        successes,
        certified_clear: (per_trial.iter())
            .filter(|t| t.run.end.as_ref().is_some_and(|e| e.certified_clear))
            .count(),
        left_on_certified_table: (per_trial.iter())
            .filter(|t| t.judged.left_on_certified_table)
            .count(),
        worst_translation_error_mm: worst(|e| e.translation_error_mm),
        worst_rotation_error_deg: worst(|e| e.rotation_error_deg),
        mean_work_time_s: per_trial.iter().map(|t| t.run.cell_time_s).sum::<f64>()
            / per_trial.len().max(1) as f64,
        wall_time_s: wall.elapsed().as_secs_f64(),
        scene: args.scene.clone(),
        speed_mm_s: args.speed,
        time_scale: args.time_scale,
        cell: base_path.display().to_string(),
        per_trial,
    };
    let json = serde_json::to_string_pretty(&summary)?;
    supervisor::files::write_atomic(&args.report.join("summary.json"), json.as_bytes())?;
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
    for trial in &summary.per_trial {
        let t = &trial.run;
        let judged = || t.estimates.iter().filter_map(|e| e.judged);
        let mm = judged().map(|e| e.translation_error_mm).fold(0.0, f64::max);
        let deg = judged().map(|e| e.rotation_error_deg).fold(0.0, f64::max);
        println!(
            "{:>5}  {:<7}  {:>8.2}  {:>7.2}  {:>9.1}  {:>9.1}  {:>8.2}  {:>7.1}  {:>8.3}  {:>7.1}  {}",
            trial.number,
            if trial.judged.success { "ok" } else { "FAILED" },
            mm,
            deg,
            t.cell_time_s,
            t.time.search_and_measurement_s,
            t.time.qr_reading_s,
            t.time.motion_s,
            t.time.planning_s,
            t.wall_time_s,
            failure_of(trial).unwrap_or_default()
        );
    }
    println!();
    for t in &summary.per_trial {
        for e in &t.run.estimates {
            let Some(j) = e.judged else { continue };
            println!(
                "  trial {:>2}  {:<14} error {:>6.2} mm {:>5.2}°  marks used {} rejected {}",
                t.number,
                e.object,
                j.translation_error_mm,
                j.rotation_error_deg,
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
        "{}/{} tables certified clear at the end; {} certified clear with an object left on them",
        summary.certified_clear, summary.trials, summary.left_on_certified_table
    );
    println!(
        "report: {} (trial-NN.svg top views, trial-NN.log of a failed trial, summary.json)",
        report_dir.display()
    );
}
