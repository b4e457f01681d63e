//! `cell`: the command line of the markcell robot cell.

mod demo;
mod judge;
mod plan_cmd;
mod report;
mod run_cmd;
mod sim_cmd;

use clap::{Parser, Subcommand};
use controller::bench::abort::{self, AbortBenchArgs, EchoPeerArgs};
use controller::bench::loop_rate::{self, LoopBenchArgs};
use perception::cli::{MarkMakeArgs, MarkReadArgs};
use sim::bench_fusion::BenchFusionArgs;
use sim::bench_perception::BenchPerceptionArgs;
use sim::calibrate_stddev::CalibrateStddevArgs;
use supervisor::planning::cli::{self as plan_cli, BenchPlanArgs};

#[derive(Parser, Debug)]
#[command(
    name = "cell",
    version,
    about = "markcell: a robot cell that picks objects by their printed marks"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The paper's experiment end to end on the virtual cell, as separate processes.
    Demo(crate::demo::DemoArgs),
    /// Run the cell from its cell file until the table is clear.
    Run(crate::run_cmd::RunArgs),
    /// The virtual cell for a cell file: its devices on the buses the file names.
    Sim(crate::sim_cmd::SimArgs),
    /// Plan a scene on a cell: conveyance order, grasp choice, sensor coverage.
    Plan(crate::plan_cmd::PlanArgs),
    /// Printable marks: make them from an object description, read them from an image.
    #[command(subcommand)]
    Mark(Mark),
    /// Calibrations (StdDev maps).
    #[command(subcommand)]
    Calibrate(Calibrate),
    /// Benchmarks (they measure and report; they never fail on a figure).
    #[command(subcommand)]
    Bench(Bench),
}

#[derive(Subcommand, Debug)]
enum Mark {
    /// Write print-ready marks (PNG at a stated DPI, SVG at true size, one sheet) for an object.
    Make(MarkMakeArgs),
    /// Find and measure every mark in an image: pose in the camera frame, payload, rejections.
    Read(MarkReadArgs),
    /// One virtual hand-camera frame of a mark, with its ground truth.
    Render(sim::camera::cli::MarkRenderArgs),
}

#[derive(Subcommand, Debug)]
enum Calibrate {
    /// Build the StdDev maps by measuring a reference mark over the paper's grid.
    Stddev(CalibrateStddevArgs),
}

#[derive(Subcommand, Debug)]
enum Bench {
    /// Latency of the sensor-abort path across processes (trip frame → QUICK_STOP frame).
    Abort(AbortBenchArgs),
    /// Timing of the hard loop over a long run with motion (overruns, jitter).
    Loop(LoopBenchArgs),
    /// Planner speed on seeded random scenes (3 x 6 and 50 x 24 objects x candidates).
    Plan(BenchPlanArgs),
    /// Mark detection, pose and QR decoding over seeded rendered frames.
    Perception(BenchPerceptionArgs),
    /// Fusion of an object's pose from its marks: single mark, mean, WLS (Eq. 1), SE(3).
    Fusion(BenchFusionArgs),
    /// The far end of the abort benchmark's transport floor (started by `bench abort`).
    #[command(hide = true)]
    EchoPeer(EchoPeerArgs),
}

fn main() -> anyhow::Result<std::process::ExitCode> {
    let cli = Cli::parse();
    match &cli.command {
        Command::Demo(args) => return run_demo(args),
        Command::Run(args) => {
            tracing_init(false);
            return crate::run_cmd::run(args);
        }
        _ => {}
    }
    tracing_init(false);
    run(cli.command).map(|()| std::process::ExitCode::SUCCESS)
}

/// `cell demo`: exit code 0 only when every trial succeeded.
fn run_demo(args: &crate::demo::DemoArgs) -> anyhow::Result<std::process::ExitCode> {
    tracing_init(true);
    let summary = crate::demo::run_demo(args)?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        crate::demo::print_summary(&summary, &args.report);
    }
    Ok(if summary.successes == summary.trials {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::FAILURE
    })
}

/// Warnings (or `RUST_LOG`) to stderr; for the demo also the supervisor's debug events to
/// its flight recorder (a failed trial's log in the report).
fn tracing_init(flight_recorder: bool) {
    use tracing_subscriber::Layer as _;
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        );
    let recorder = flight_recorder.then(|| {
        supervisor::flight_log::FlightRecorder.with_filter(
            tracing_subscriber::filter::Targets::new()
                .with_target("supervisor", tracing::Level::DEBUG),
        )
    });
    let _ = tracing_subscriber::registry()
        .with(stderr)
        .with(recorder)
        .try_init();
}

fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Demo(_) | Command::Run(_) => Ok(()),
        Command::Sim(args) => crate::sim_cmd::run_sim(&args),
        Command::Bench(Bench::Abort(args)) => abort::run(&args),
        Command::Bench(Bench::EchoPeer(args)) => abort::echo_peer(&args),
        Command::Bench(Bench::Loop(args)) => loop_rate::run(&args),
        Command::Bench(Bench::Plan(args)) => plan_cli::run_bench_plan(&args),
        Command::Plan(args) => crate::plan_cmd::run_plan(&args),
        Command::Bench(Bench::Perception(args)) => {
            sim::bench_perception::run_bench_perception(args)
        }
        Command::Bench(Bench::Fusion(args)) => sim::bench_fusion::run_bench_fusion(args),
        Command::Mark(Mark::Make(args)) => perception::cli::run_mark_make(args),
        Command::Mark(Mark::Read(args)) => perception::cli::run_mark_read(args),
        Command::Mark(Mark::Render(args)) => sim::camera::cli::run_mark_render(args),
        Command::Calibrate(Calibrate::Stddev(args)) => {
            sim::calibrate_stddev::run_calibrate_stddev(args)
        }
    }
}
