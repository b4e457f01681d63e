//! `cell`: the command line of the markcell robot cell.

use clap::{Parser, Subcommand};
use controller::bench::abort::{self, AbortBenchArgs, EchoPeerArgs};
use controller::bench::loop_rate::{self, LoopBenchArgs};
use controller::planning::cli::{self as plan_cli, BenchPlanArgs, PlanArgs};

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
    /// Plan a scene file: conveyance order, grasp choice, sensor coverage.
    Plan(PlanArgs),
    /// Benchmarks (they measure and report; they never fail on a figure).
    #[command(subcommand)]
    Bench(Bench),
}

#[derive(Subcommand, Debug)]
enum Bench {
    /// Latency of the sensor-abort path across processes (trip frame → QUICK_STOP frame).
    Abort(AbortBenchArgs),
    /// Timing of the hard loop over a long run with motion (overruns, jitter).
    Loop(LoopBenchArgs),
    /// Planner speed on seeded random scenes (3 x 6 and 50 x 24 objects x candidates).
    Plan(BenchPlanArgs),
    /// The far end of the abort benchmark's transport floor (started by `bench abort`).
    #[command(hide = true)]
    EchoPeer(EchoPeerArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Bench(Bench::Abort(args)) => abort::run(&args),
        Command::Bench(Bench::EchoPeer(args)) => abort::echo_peer(&args),
        Command::Bench(Bench::Loop(args)) => loop_rate::run(&args),
        Command::Bench(Bench::Plan(args)) => plan_cli::run_bench_plan(&args),
        Command::Plan(args) => plan_cli::run_plan(&args),
    }
}
