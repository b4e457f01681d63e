//! `cell run --config CELL.toml`: the cell's pick task on the devices the cell file names,
//! until the table is clear. Exit codes: 0 the table is clear, 1 the task failed, 2 the
//! cell file or the host was refused before anything moved, 130 stopped by the user.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use supervisor::cell_file::Cell;
use supervisor::run::{ProgressLines, RunOptions, run_cell};
use supervisor::task::TrialRecord;

/// Arguments of `cell run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// The cell file.
    #[arg(long)]
    pub config: PathBuf,
    /// The cell's processes run already (systemd, or by hand): start none of them.
    #[arg(long)]
    pub attach: bool,
    /// Search and plan, print the plan, move nothing but the search views.
    #[arg(long)]
    pub dry_run: bool,
    /// Folder for the processes' configurations and the run's report (`run.json`).
    #[arg(long, default_value = "run-report")]
    pub report: PathBuf,
    /// Print the run's record as JSON at the end instead of the summary.
    #[arg(long)]
    pub json: bool,
    /// Pass the processes' warnings through to stderr.
    #[arg(long)]
    pub verbose: bool,
}

/// The exit code of a run that conveyed everything it knew of but could not certify the
/// table clear (marks seen that never read, places not looked at).
pub const NOT_CERTIFIED_CLEAR: u8 = 3;

/// Runs the cell; the exit code says how it ended.
pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let cell = match Cell::load(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("cell run: refused: {e}");
            return Ok(ExitCode::from(2));
        }
    };
    let missing = supervisor::run::missing_devices(&cell);
    if !missing.is_empty() {
        eprintln!(
            "cell run: {}: refused before anything moves:\n  {}",
            args.config.display(),
            missing.join("\n  ")
        );
        return Ok(ExitCode::from(2));
    }
    let stop = shm_schema::process::stop_on_signals();
    let opts = RunOptions {
        attach: args.attach,
        dry_run: args.dry_run,
        folder: args.report.clone(),
        verbose: args.verbose,
        kill_perception_at: None,
    };
    println!(
        "cell {:?} from {}: {}{}",
        cell.name,
        args.config.display(),
        if args.attach {
            "attached to its running processes"
        } else {
            "starting cell-controller, cell-perception and the camera source"
        },
        if args.dry_run {
            "; dry run: search and plan only"
        } else {
            ""
        }
    );
    let mut progress = ProgressLines::default();
    let record = run_cell(&cell, &opts, stop, &mut progress, Vec::new())?;
    progress.flush();
    let json = serde_json::to_string_pretty(&record)?;
    supervisor::files::write_atomic(&args.report.join("run.json"), json.as_bytes())?;
    if args.json {
        println!("{}", serde_json::to_string(&record)?);
    } else {
        print_record(&record, args);
    }
    let stopped = stop.load(std::sync::atomic::Ordering::Relaxed);
    Ok(match &record.failure {
        None if record.end.as_ref().is_some_and(|e| !e.certified_clear) => {
            ExitCode::from(NOT_CERTIFIED_CLEAR)
        }
        None => ExitCode::SUCCESS,
        Some(_) if stopped => ExitCode::from(130),
        Some(_) => ExitCode::FAILURE,
    })
}

fn print_record(r: &TrialRecord, args: &RunArgs) {
    println!();
    if let Some(plan) = &r.plan {
        println!("{plan}");
    }
    for e in &r.estimates {
        println!(
            "  {:<14} at ({:7.1}, {:7.1}, {:6.1}) mm, yaw {:6.1}°, σxy {:.2} mm, marks used {} rejected {}{}",
            e.object,
            e.estimated_m[0] * 1e3,
            e.estimated_m[1] * 1e3,
            e.estimated_m[2] * 1e3,
            e.estimated_yaw_deg,
            (e.covariance_xy_m2[0][0].max(e.covariance_xy_m2[1][1])).sqrt() * 1e3,
            e.marks_used,
            e.marks_rejected,
            if r.picked.contains(&e.object) {
                ", conveyed"
            } else {
                ""
            }
        );
    }
    for a in &r.approaches {
        println!("  approach {} {}: {}", a.object, a.candidate, a.outcome);
    }
    let end = match (&r.failure, &r.plan, &r.end) {
        (None, Some(_), _) => "dry run done: nothing moved but the search views".to_owned(),
        (None, None, Some(end)) if !end.certified_clear => format!(
            "nothing known is left, but the table is {}: {} objects conveyed ({}); unread marks at {:?} mm, places not looked at {:?} mm",
            end.how,
            r.picked.len(),
            r.picked.join(", "),
            r.unread_marks_at_end,
            end.unseen_places_mm
        ),
        (None, None, end) => format!(
            "the table is clear: {} objects conveyed ({}){}",
            r.picked.len(),
            r.picked.join(", "),
            end.as_ref()
                .map(|e| format!("; {}", e.how))
                .unwrap_or_default()
        ),
        (Some(f), _, _) => format!("FAILED: {f}"),
    };
    println!(
        "{end}\n{} rounds, {} frames, {:.1} s of cell time, {:.1} s wall; report: {}",
        r.rounds,
        r.frames,
        r.cell_time_s,
        r.wall_time_s,
        args.report.join("run.json").display()
    );
}
