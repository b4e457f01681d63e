//! `cell bench loop`: the hard loop's timing over a long run with motion in progress.
//!
//! Starts `cell-controller` in the benchmark rig, keeps it moving the arm back and forth
//! between two poses for `--seconds`, and reports the controller's own loop statistics:
//! iterations, overruns (iterations that ended after the next deadline), period jitter and
//! the longest iteration.

use super::rig::{Rig, RigOptions};
use anyhow::bail;
use shm_schema::time::monotonic_ns;
use shm_schema::{ControllerMode, MotionKind};

/// Command-line options of `cell bench loop`.
#[derive(clap::Args, Debug, Clone)]
pub struct LoopBenchArgs {
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    #[arg(long, default_value_t = 1000.0)]
    pub rate_hz: f64,
    /// Controller wait strategy: spin-poll or sleep.
    #[arg(long, default_value = "spin-poll")]
    pub wait: String,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct LoopBenchReport {
    pub seconds: f64,
    pub loop_hz: f64,
    pub iterations: u64,
    pub overruns: u64,
    pub overrun_percent: f64,
    pub mean_jitter_us: f64,
    pub max_jitter_us: f64,
    pub worst_iteration_us: f64,
    pub motions: u64,
    /// Moves that ended in an abort (arm fault, lost heartbeat) instead of arriving.
    pub aborted_motions: u64,
    pub realtime_flags: u32,
}

pub fn run(args: &LoopBenchArgs) -> anyhow::Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        bail!("--seconds {} is not in (0, 3600]", args.seconds);
    }
    let _ = crate::rt::apply(70, false, None);
    let mut rig = Rig::start(&RigOptions {
        sensor_bus: "virtual:bench-loop".into(),
        arm_bus: "virtual:bench-loop".into(),
        sensor_serial: false,
        rate_hz: args.rate_hz,
        wait: args.wait.clone(),
        controller_args: Vec::new(),
        quiet: args.json,
    })?;
    let Some(first) = rig.latest else {
        bail!("no controller state");
    };
    let home = first.measured_tcp;
    let mut away = home;
    away.translation_m[1] += 0.1;
    let end = monotonic_ns() + (args.seconds * 1e9) as u64;
    let mut motions = 0u64;
    let mut aborted_motions = 0u64;
    let mut to_away = true;
    while monotonic_ns() < end {
        let target = if to_away { away } else { home };
        to_away = !to_away;
        let id = rig.request(MotionKind::MoveTo, target, 0.2, 0, 0.0)?;
        let s = rig.wait_for(5_000_000_000, "a move to finish", |s| {
            s.completed_request_id == id
                || s.refused_request_id == id
                || (s.active_request_id == id
                    && s.mode != ControllerMode::Moving as u32
                    && s.mode != ControllerMode::Holding as u32)
        })?;
        if s.refused_request_id == id {
            bail!("move refused: {}", s.refusal.as_str());
        }
        if s.completed_request_id == id {
            motions += 1;
        } else {
            // Aborted (e.g. the emulated arm faulted): counted, and the cell recovers.
            aborted_motions += 1;
            rig.recover(0.25, 0.02)?;
        }
    }
    let Some(last) = rig.latest else {
        bail!("no controller state");
    };
    let iterations = last.stats.iterations - first.stats.iterations;
    let overruns = last.stats.overruns - first.stats.overruns;
    let report = LoopBenchReport {
        seconds: (last.stamp.tov_ns - first.stamp.tov_ns) as f64 * 1e-9,
        loop_hz: rig.loop_hz(),
        iterations,
        overruns,
        overrun_percent: 100.0 * overruns as f64 / iterations.max(1) as f64,
        mean_jitter_us: last.stats.mean_jitter_ns as f64 / 1e3,
        max_jitter_us: last.stats.max_jitter_ns as f64 / 1e3,
        worst_iteration_us: last.stats.worst_iteration_ns as f64 / 1e3,
        motions,
        aborted_motions,
        realtime_flags: last.stats.realtime_flags,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "hard loop over {:.1} s with {} moves",
            report.seconds, report.motions
        );
        println!("rate        {:.1} Hz", report.loop_hz);
        println!(
            "overruns    {} of {} iterations ({:.4}%)",
            report.overruns, report.iterations, report.overrun_percent
        );
        println!(
            "jitter      mean {:.1} µs, max {:.1} µs (since start)",
            report.mean_jitter_us, report.max_jitter_us
        );
        println!("worst iteration {:.1} µs", report.worst_iteration_us);
        println!(
            "real-time   SCHED_FIFO {}, memory locked {}",
            report.realtime_flags & 1 != 0,
            report.realtime_flags & 2 != 0
        );
    }
    Ok(())
}
