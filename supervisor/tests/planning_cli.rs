//! The `cell plan` / `cell bench plan` arguments wire into a clap tree the way the `cell`
//! binary does it, and `run_plan` reports bad files with the path and the field.

use clap::{Parser, Subcommand};
use supervisor::planning::cli::{BenchPlanArgs, PlanArgs, run_plan};

#[derive(Parser, Debug)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    Plan(PlanArgs),
    #[command(subcommand)]
    Bench(Bench),
}

#[derive(Subcommand, Debug)]
enum Bench {
    Plan(BenchPlanArgs),
}

#[test]
fn arguments_parse_like_the_cell_binary() {
    let cli = Cli::try_parse_from(["cell", "plan", "scenes/paper-fig8.toml", "--json"]).unwrap();
    match cli.command {
        Command::Plan(a) => {
            assert!(a.json);
            assert_eq!(a.scene.to_str(), Some("scenes/paper-fig8.toml"));
        }
        other => panic!("{other:?}"),
    }
    let cli = Cli::try_parse_from(["cell", "bench", "plan", "--json"]).unwrap();
    match cli.command {
        Command::Bench(Bench::Plan(a)) => {
            assert!(a.json && !a.scaling && a.svg.is_none());
            assert_eq!(a.seed, 2003);
        }
        other => panic!("{other:?}"),
    }
    assert!(Cli::try_parse_from(["cell", "plan"]).is_err());
}

#[test]
fn run_plan_prints_a_shipped_scene() {
    let scene = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/paper-fig8.toml").into();
    run_plan(&PlanArgs { scene, json: false }).unwrap();
    let scene = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/paper-fig8.toml").into();
    run_plan(&PlanArgs { scene, json: true }).unwrap();
}

#[test]
fn run_plan_names_the_file_and_the_field() {
    let missing = PlanArgs {
        scene: "/nonexistent/scene.toml".into(),
        json: false,
    };
    let e = format!("{:#}", run_plan(&missing).unwrap_err());
    assert!(e.contains("/nonexistent/scene.toml"), "{e}");

    let dir = std::env::temp_dir().join(format!("planning-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[table]\nrobot_from_table = { translation_mm = [0, 0, 0] }\nsize_mm = [600, -1]\nthickness_mm = 30\n",
    )
    .unwrap();
    let e = format!(
        "{:#}",
        run_plan(&PlanArgs {
            scene: bad.clone(),
            json: false
        })
        .unwrap_err()
    );
    assert!(
        e.contains("bad.toml") && e.contains("table.size_mm[1]"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
