//! `cell`: the command line of the markcell robot cell.

use clap::{Parser, Subcommand};
use controller::bench::abort::{self, AbortBenchArgs, EchoPeerArgs};
use controller::bench::loop_rate::{self, LoopBenchArgs};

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
    }
}
