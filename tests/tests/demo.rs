//! End to end: `cell demo` across its real processes (cell-sim, cell-controller,
//! cell-perception, the supervisor in `cell`), on the virtual cell, one short trial.
//! Needs the workspace's binaries built (`cargo build --workspace --bins`).

use std::process::Command;

use markcell_tests::{demo_summary, target_binary};
use serde_json::Value;

fn run_demo(tag: &str, extra: &[&str]) -> (Value, std::process::ExitStatus) {
    let cell = target_binary("cell").expect("the cell binary (cargo build --workspace --bins)");
    let dir = std::env::temp_dir().join(format!("markcell-demo-{tag}-{}", std::process::id()));
    let instance = format!("e2e-{tag}-{}", std::process::id());
    let out = Command::new(cell)
        .args([
            "demo",
            "--trials",
            "1",
            "--json",
            "--instance",
            &instance,
            "--report",
        ])
        .arg(&dir)
        .args(extra)
        .output()
        .expect("cell demo runs");
    let summary = demo_summary(&out);
    let on_disk: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("summary.json")).expect("summary.json written"),
    )
    .expect("summary.json parses");
    assert_eq!(on_disk["trials"], summary["trials"]);
    assert!(dir.join("trial-01.svg").is_file(), "the trial's top view");
    let _ = std::fs::remove_dir_all(&dir);
    (summary, out.status)
}

fn trial(summary: &Value) -> &Value {
    &summary["per_trial"][0]
}

/// What every trial must show, whatever else happens in it: measured objects within the
/// issue's error bound, and the juice pack (unhidden, the first it can take) conveyed to
/// the container its payload names, with its marks fused. (Not yet every trial conveys all
/// three objects: see docs/task-sequence.md.)
fn assert_juice_pack_conveyed(summary: &Value) {
    for key in [
        "trials",
        "successes",
        "worst_translation_error_mm",
        "worst_rotation_error_deg",
        "mean_work_time_s",
        "wall_time_s",
        "per_trial",
    ] {
        assert!(summary.get(key).is_some(), "summary lacks {key}: {summary}");
    }
    let t = trial(summary);
    let picked: Vec<&str> = t["picked"]
        .as_array()
        .expect("picked")
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    assert!(picked.contains(&"juice_250ml"), "picked {picked:?}: {t}");
    assert_eq!(t["final_state"]["juice_250ml"], "in bin_b", "{t}");
    // A collision later in the trial fails it (see success), and is reported.
    let collisions = t["collisions"].as_u64().expect("collisions");
    assert_eq!(collisions > 0, t["first_collision"].is_string(), "{t}");
    if collisions > 0 {
        assert_eq!(t["success"], false, "a collision fails the trial: {t}");
    }
    for e in t["estimates"].as_array().expect("estimates") {
        assert!(e["translation_error_mm"].as_f64().unwrap() <= 5.0, "{e}");
        assert!(e["rotation_error_deg"].as_f64().unwrap() <= 1.5, "{e}");
        assert!(e["marks_used"].as_u64().unwrap() >= 1, "{e}");
    }
    assert!(t["time"]["motion_s"].as_f64().unwrap() > 0.0);
    assert!(t["time"]["search_and_measurement_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_short_demo_runs_across_the_real_processes() {
    let (summary, status) = run_demo("run", &[]);
    assert_juice_pack_conveyed(&summary);
    assert_eq!(trial(&summary)["perception_restarts"], 0);
    // Exit code 0 exactly when every trial succeeded.
    assert_eq!(
        status.success(),
        summary["successes"] == summary["trials"],
        "{summary}"
    );
}

#[test]
fn perception_killed_mid_trial_is_restarted_and_the_trial_goes_on() {
    // SIGKILL perception before the third capture of the search.
    let (summary, _) = run_demo("kill", &["--kill-perception-at", "3"]);
    let t = trial(&summary);
    assert!(
        t["perception_restarts"].as_u64().unwrap() >= 1,
        "perception was restarted: {t}"
    );
    // Nothing moved while perception was down: each restart began with the arm holding.
    let modes = t["arm_during_perception_restart"]
        .as_array()
        .expect("arm_during_perception_restart");
    assert_eq!(
        modes.len() as u64,
        t["perception_restarts"].as_u64().unwrap()
    );
    assert!(modes.iter().all(|m| m == "Some(Holding)"), "{modes:?}");
    // The trial went on after the restart: it measured again and conveyed the juice pack.
    assert_juice_pack_conveyed(&summary);
}
