//! The `cell bench plan` arguments wire into a clap tree the way the `cell` binary does it
//! (`cell plan` is the `cell` package's: cell/src/plan_cmd.rs, tested there).

use clap::{Parser, Subcommand};
use supervisor::planning::cli::BenchPlanArgs;

#[derive(Parser, Debug)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    #[command(subcommand)]
    Bench(Bench),
}

#[derive(Subcommand, Debug)]
enum Bench {
    Plan(BenchPlanArgs),
}

#[test]
fn arguments_parse_like_the_cell_binary() {
    let cli = Cli::try_parse_from(["cell", "bench", "plan", "--json"]).unwrap();
    let Command::Bench(Bench::Plan(a)) = cli.command;
    assert!(a.json && !a.scaling && a.svg.is_none());
    assert_eq!(a.seed, 2003);
    let cli =
        Cli::try_parse_from(["cell", "bench", "plan", "--svg", "x.svg", "--seed", "7"]).unwrap();
    let Command::Bench(Bench::Plan(a)) = cli.command;
    assert!(!a.json && a.svg.is_some());
    assert_eq!(a.seed, 7);
    assert!(Cli::try_parse_from(["cell", "bench", "plan", "--seed", "x"]).is_err());
}
