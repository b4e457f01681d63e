//! `cell plan --config CELL.toml --scene FILE [--json]`: the plan the supervisor's planner
//! makes for a scene on a cell — the conveyance order and why, each object's grasp and its
//! fallbacks, the refused candidates with their reasons, sensor coverage, and whether to
//! search again.
//!
//! The planning [`Scene`] is built here, in memory, from the cell file (the table, the
//! controller's workspace, the planner's tuning; the paper-like hand) and the scene file
//! ([`sim::world::file`]: the objects that stand on the table). A known object is what the
//! supervisor would build from its fused estimate: its description's box and grasps
//! ([`supervisor::candidates`]) at its pose, uncertain by the file's `sigma_mm` /
//! `sigma_deg`; an object not known (`known = false`) is its box as unseen space. The
//! scene's objects are checked on the cell's layout as the virtual cell checks them (none in
//! the table, a container or another object). The containers are not obstacles of this plan
//! (they stand beside the table; the task adds their walls when it plans).

use std::path::{Path, PathBuf};

use anyhow::Context;
use sim::world::SceneSpec;
use sim::world::file::SceneFile;
use supervisor::candidates::{box_of, grasp_candidates};
use supervisor::cell_file::Cell;
use supervisor::planning::uncertainty::diagonal_covariance;
use supervisor::planning::{
    HandModel, KnownObject, Plan, Scene, UnseenRegion, Workspace, explain, plan,
};
use supervisor::task_config::TaskConfig;

/// Arguments of `cell plan`.
#[derive(clap::Args, Debug, Clone)]
pub struct PlanArgs {
    /// The cell file: its table, its controller's workspace and its tuning (default:
    /// `cells/paper.toml`, here or in the source tree).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// What stands on the table: a scene file (`scenes/*.toml`; format:
    /// sim/src/world/file.rs).
    #[arg(long)]
    pub scene: PathBuf,
    /// Print the plan as JSON (with the explanation as a list of lines) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `cells/paper.toml` in the working folder, else in the source tree.
pub fn default_cell_path() -> PathBuf {
    let here = PathBuf::from("cells/paper.toml");
    if here.is_file() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../cells/paper.toml")
}

/// The planner's workspace from the controller's (`devices.controller.limits`): its floor
/// and ceiling, and as the reach the largest circle about the robot's base that the box's
/// sides leave (the planner's reach is a sphere; the controller refuses a move outside its
/// box). The nearest reach and the largest tilt are the planner's defaults.
///
/// # Errors
/// The box does not hold the base with room to reach past the nearest reach.
pub fn workspace_of(cell: &Cell) -> anyhow::Result<Workspace> {
    let l = &cell.controller.limits;
    let (lo, hi) = (
        l.workspace_min_mm.map(|v| v * 1e-3),
        l.workspace_max_mm.map(|v| v * 1e-3),
    );
    let d = Workspace::default();
    let reach = [-lo[0], hi[0], -lo[1], hi[1]]
        .into_iter()
        .fold(d.reach_max_m, f64::min);
    anyhow::ensure!(
        reach > d.reach_min_m,
        "{}: devices.controller.limits: the workspace {:?}..{:?} mm leaves the arm no reach \
         beyond {:.0} mm round its base",
        cell.path.display(),
        l.workspace_min_mm,
        l.workspace_max_mm,
        d.reach_min_m * 1e3
    );
    Ok(Workspace {
        reach_max_m: reach,
        z_min_m: lo[2],
        z_max_m: hi[2],
        ..d
    })
}

/// The planning scene of `scene` on `cell`.
///
/// # Errors
/// The cell's workspace leaves no reach, or the scene does not plan (the error names the
/// field).
pub fn planning_scene(cell: &Cell, scene: &SceneFile) -> anyhow::Result<Scene> {
    let hand = HandModel::paper_like();
    let mut objects = Vec::new();
    let mut unseen = Vec::new();
    for o in &scene.objects {
        let d = &o.object.description;
        let shape = box_of(&d.shape);
        if o.knowledge.known {
            objects.push(KnownObject {
                name: d.name.clone(),
                storage: d.container.clone(),
                shape,
                robot_from_object: o.object.robot_from_object,
                covariance: diagonal_covariance(o.knowledge.sigma_m, o.knowledge.sigma_rad),
                candidates: grasp_candidates(&shape, &d.grasps, hand.max_opening_m),
            });
        } else {
            unseen.push(UnseenRegion {
                name: d.name.clone(),
                robot_from_region: o.object.robot_from_object,
                shape,
            });
        }
    }
    let s = Scene {
        name: scene.name.clone(),
        table: cell.table,
        objects,
        unseen,
        hand,
        workspace: workspace_of(cell)?,
        config: TaskConfig::from_cell(cell).planner,
    };
    s.validate()?;
    Ok(s)
}

/// Reads the cell file and the scene file, checks the scene on the cell's layout, plans.
///
/// # Errors
/// A file cannot be read or is invalid (the error names the file and the field), or the
/// scene's objects do not stand on the cell's layout.
pub fn plan_files(cell_path: &Path, scene_path: &Path) -> anyhow::Result<Plan> {
    let cell = Cell::load(cell_path)?;
    let file = SceneFile::load(scene_path).with_context(|| {
        format!(
            "scene {}: format: sim/src/world/file.rs",
            scene_path.display()
        )
    })?;
    let layout = crate::sim_cmd::truth_of(&cell, &SceneSpec::empty(&file.name));
    file.on(&layout).with_context(|| {
        format!(
            "scene {} on the cell {}",
            scene_path.display(),
            cell_path.display()
        )
    })?;
    let scene =
        planning_scene(&cell, &file).with_context(|| format!("scene {}", scene_path.display()))?;
    plan(&scene).with_context(|| format!("planning {}", scene_path.display()))
}

/// What `cell plan` prints: the explanation, or the plan as JSON with the explanation as a
/// list of lines.
///
/// # Errors
/// As [`plan_files`]; JSON serialisation.
pub fn plan_output(args: &PlanArgs) -> anyhow::Result<String> {
    let cell = args.config.clone().unwrap_or_else(default_cell_path);
    let plan = plan_files(&cell, &args.scene)?;
    let text = explain(&plan);
    if !args.json {
        return Ok(text);
    }
    let mut value = serde_json::to_value(&plan)?;
    if let Some(map) = value.as_object_mut() {
        map.insert(
            "explanation".to_string(),
            serde_json::Value::Array(
                text.lines()
                    .map(|l| serde_json::Value::String(l.to_string()))
                    .collect(),
            ),
        );
    }
    Ok(format!("{}\n", serde_json::to_string_pretty(&value)?))
}

/// Runs `cell plan`.
///
/// # Errors
/// As [`plan_output`].
pub fn run_plan(args: &PlanArgs) -> anyhow::Result<()> {
    print!("{}", plan_output(args)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    //! The shipped scenes planned as `cell plan` plans them, with what each shows: the
    //! paper's Fig. 8 (order, the grasp refused through unseen space, search again), the
    //! flashlight found after it, the blind spot of the fingertip sensors; and `cell plan`'s
    //! refusals, naming the file and the field.

    use super::*;
    use clap::Parser;
    use supervisor::planning::{CoverageClass, ObstacleRef, OrderRule, RefusalReason};

    fn root() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
    }

    fn paper_cell() -> Cell {
        Cell::load(&root().join("cells/paper.toml")).expect("cells/paper.toml")
    }

    fn scene_file(name: &str) -> SceneFile {
        SceneFile::load(&root().join("scenes").join(name)).expect("shipped scene")
    }

    /// A shipped scene's planning scene on the paper cell.
    fn scene(name: &str) -> Scene {
        planning_scene(&paper_cell(), &scene_file(name)).expect("shipped scene plans")
    }

    fn plan_of(name: &str) -> Plan {
        plan_files(
            &root().join("cells/paper.toml"),
            &root().join("scenes").join(name),
        )
        .expect("shipped scene plans")
    }

    #[derive(clap::Parser, Debug)]
    struct Cli {
        #[command(subcommand)]
        command: Command,
    }

    #[derive(clap::Subcommand, Debug)]
    enum Command {
        Plan(PlanArgs),
    }

    #[test]
    fn arguments_parse_like_the_cell_binary() {
        let cli = Cli::try_parse_from([
            "cell",
            "plan",
            "--config",
            "cells/paper.toml",
            "--scene",
            "scenes/paper.toml",
            "--json",
        ])
        .unwrap();
        let Command::Plan(a) = cli.command;
        assert!(a.json);
        assert_eq!(a.config.as_deref(), Some(Path::new("cells/paper.toml")));
        assert_eq!(a.scene, Path::new("scenes/paper.toml"));
        let Command::Plan(a) = Cli::try_parse_from(["cell", "plan", "--scene", "s.toml"])
            .unwrap()
            .command;
        assert!(a.config.is_none() && !a.json);
        assert!(Cli::try_parse_from(["cell", "plan"]).is_err());
        assert!(Cli::try_parse_from(["cell", "plan", "scenes/paper.toml"]).is_err());
        assert!(default_cell_path().is_file());
    }

    #[test]
    fn cell_plan_prints_the_plan_of_the_paper_scene() {
        let args = PlanArgs {
            config: Some(root().join("cells/paper.toml")),
            scene: root().join("scenes/paper.toml"),
            json: false,
        };
        let text = plan_output(&args).unwrap();
        assert!(text.starts_with("Plan for scene 'paper'"), "{text}");
        assert!(text.contains("Next pick: 'bottle_500ml'"), "{text}");
        assert!(text.contains("unseen space 'flashlight'"), "{text}");
        let json = plan_output(&PlanArgs { json: true, ..args }).unwrap();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["pick_sequence"], serde_json::json!([0, 1]));
        assert!(v["explanation"][0].as_str().unwrap().contains("'paper'"));
        run_plan(&PlanArgs {
            config: None,
            scene: root().join("scenes/paper.toml"),
            json: false,
        })
        .unwrap();
    }

    /// One file, both readers: every shipped scene stands in the virtual cell of the paper
    /// cell (as `cell sim --config cells/paper.toml --scene FILE` builds it) and plans.
    #[test]
    fn every_shipped_scene_loads_in_the_virtual_cell_and_in_cell_plan() {
        let cell = paper_cell();
        let mut count = 0;
        for entry in std::fs::read_dir(root().join("scenes")).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "toml") {
                continue;
            }
            let truth = crate::sim_cmd::scene_named(&path.display().to_string(), &cell)
                .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            sim::world::World::new(&truth, 1).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let plan = plan_files(&cell.path, &path)
                .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert!(!plan.objects.is_empty(), "{}", path.display());
            count += 1;
        }
        assert!(count >= 5, "{count} scenes");
    }

    /// The defaults the virtual cell stands a scene in without a cell file (`cell-sim
    /// --scene FILE`) are the paper cell's layout.
    #[test]
    fn the_default_layout_is_the_paper_cells() {
        let defaults = SceneSpec::empty("x");
        let truth = crate::sim_cmd::truth_of(&paper_cell(), &defaults);
        assert_eq!(truth.table, defaults.table);
        assert_eq!(truth.containers, defaults.containers);
        let (dt, dr) = perception::geometry::pose_error(
            &truth.robot_from_hand_home,
            &defaults.robot_from_hand_home,
        );
        assert!(dt < 1e-9 && dr < 1e-9);
        let (dt, dr) =
            perception::geometry::pose_error(&truth.hand_from_camera, &defaults.hand_from_camera);
        assert!(dt < 1e-9 && dr < 1e-9);
    }

    #[test]
    fn the_planning_scene_is_the_cells_and_the_files() {
        let cell = paper_cell();
        let s = scene("paper.toml");
        assert_eq!(s.table, cell.table);
        assert_eq!(s.hand, HandModel::paper_like());
        assert_eq!(s.config, TaskConfig::from_cell(&cell).planner);
        assert!((s.config.standoff_m - 0.060).abs() < 1e-12);
        // The controller's box ±900 mm, -50..1000 mm.
        assert!((s.workspace.reach_max_m - 0.9).abs() < 1e-12);
        assert!((s.workspace.z_min_m + 0.05).abs() < 1e-12);
        assert!((s.workspace.z_max_m - 1.0).abs() < 1e-12);
        let names: Vec<&str> = s.objects.iter().map(|o| o.name.as_str()).collect();
        assert_eq!(names, ["bottle_500ml", "juice_250ml"]);
        let bottle = &s.objects[0];
        assert_eq!(bottle.storage, "bin_a");
        assert!((bottle.shape.half_extents_m.z - 0.1025).abs() < 1e-12);
        // Each of its six grasps roomy, then narrow.
        assert_eq!(bottle.candidates.len(), 12);
        assert!((bottle.covariance[(0, 0)] - 1e-6).abs() < 1e-15);
        assert!((bottle.covariance[(5, 5)] - 1f64.to_radians().powi(2)).abs() < 1e-15);
        // The flashlight, not known: its box is unseen space where it lies.
        assert_eq!(s.unseen.len(), 1);
        assert_eq!(s.unseen[0].name, "flashlight");
        assert!((s.unseen[0].shape.half_extents_m.x - 0.09).abs() < 1e-12);
    }

    #[test]
    fn paper_bottle_then_juice_pack_then_search_again() {
        let plan = plan_of("paper.toml");
        assert_eq!(plan.pick_names(), vec!["bottle_500ml", "juice_250ml"]);
        assert!(plan.search_again);
        assert_eq!(plan.unseen_regions, vec!["flashlight".to_string()]);
        // The juice pack's grasps from the far side reach into where the flashlight lies.
        let juice = plan.object("juice_250ml").unwrap();
        for g in ["grasp 2", "grasp 3"] {
            let r = juice
                .refused
                .iter()
                .find(|r| r.candidate_name == g)
                .unwrap();
            assert!(
                matches!(
                    &r.reason,
                    RefusalReason::Collision { obstacle: ObstacleRef::Unseen { name, .. }, .. } if name == "flashlight"
                ),
                "{g}: {:?}",
                r.reason
            );
        }
    }

    #[test]
    fn fig8_bottle_first_then_juice_pack_then_search_again() {
        let plan = plan_of("paper-fig8.toml");
        assert_eq!(plan.pick_names(), vec!["bottle", "juice_pack"]);
        assert_eq!(plan.next_pick, Some(0));

        // The juice pack's line is met first, but the bottle overlaps it and is higher.
        let bottle = plan.object("bottle").unwrap();
        let juice = plan.object("juice_pack").unwrap();
        assert!(juice.sweep_m < bottle.sweep_m);
        assert!(bottle.sweep_m - juice.sweep_m < plan.sweep.overlap_threshold_m);
        assert!(bottle.top_m > juice.top_m);
        assert_eq!(
            bottle.order_rule,
            OrderRule::HigherTop {
                over: vec!["juice_pack".to_string()]
            }
        );
        assert_eq!(plan.sweep.table_axis, "+x");

        // The flashlight is not known: not planned; the unseen space asks for a new search.
        assert!(plan.object("flashlight").is_none());
        assert!(plan.search_again);
        assert_eq!(plan.unseen_regions, vec!["flashlight".to_string()]);

        // The juice pack's grasp from behind (its 4th: from azimuth 0, moving towards the
        // robot) would reach into that unseen space.
        let from_behind = juice
            .refused
            .iter()
            .find(|r| r.candidate_name == "grasp 4")
            .expect("grasp 4 refused");
        assert!(matches!(
            &from_behind.reason,
            RefusalReason::Collision { obstacle: ObstacleRef::Unseen { name, .. }, .. } if name == "flashlight"
        ));
        assert!(juice.chosen.is_some() && bottle.chosen.is_some());
        assert_eq!(juice.storage, "bin_b");
    }

    #[test]
    fn fig8_after_the_bottle_the_juice_pack_is_next() {
        let mut s = scene("paper-fig8.toml");
        s.objects.retain(|o| o.name != "bottle");
        let plan = plan(&s).unwrap();
        assert_eq!(plan.pick_names(), vec!["juice_pack"]);
        assert!(plan.search_again);
    }

    #[test]
    fn fig8_flashlight_is_planned_after_the_new_search() {
        let plan = plan_of("paper-fig8-flashlight.toml");
        assert_eq!(plan.pick_names(), vec!["flashlight"]);
        let flashlight = plan.object("flashlight").unwrap();
        assert_eq!(flashlight.storage, "bin_a");
        assert!(flashlight.chosen.is_some());
        assert!(!plan.search_again);
    }

    #[test]
    fn fig8_explanation_names_order_rule_and_refusals() {
        let text = explain(&plan_of("paper-fig8.toml"));
        assert!(text.contains("'bottle'"), "{text}");
        assert!(text.contains("its top is higher"), "{text}");
        assert!(text.contains("unseen space 'flashlight'"), "{text}");
        assert!(text.contains("Search the table again"), "{text}");
        assert!(text.contains("Next pick: 'bottle'"), "{text}");
    }

    #[test]
    fn fig8_plan_serialises_for_cell_plan_json() {
        let v = serde_json::to_value(plan_of("paper-fig8.toml")).unwrap();
        assert_eq!(v["objects"][0]["name"], "bottle");
        assert_eq!(v["objects"][0]["order_rule"]["rule"], "higher_top");
        assert_eq!(v["pick_sequence"], serde_json::json!([0, 1]));
        let juice = &v["objects"][1];
        let refused: Vec<&str> = juice["refused"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["reason"]["kind"].as_str().unwrap())
            .collect();
        assert!(refused.contains(&"collision"), "{refused:?}");
        let chosen = &v["objects"][0]["chosen"];
        assert!(chosen["robot_from_hand_grasp"]["rotation_xyzw"].is_array());
        assert!(chosen["watched_sensors"].is_u64());
        assert!(chosen["trip_distance_m"].is_f64());
    }

    #[test]
    fn shipped_blind_spot_scene() {
        let plan = plan_of("blind-spot.toml");
        let coaster = plan.object("coaster").unwrap().chosen.as_ref().unwrap();
        assert_eq!(coaster.coverage_class, CoverageClass::NotCovered);
        assert_eq!(coaster.watched_sensors, 0);
        assert_eq!(coaster.coverage.covered_fraction, 0.0);
        assert!(coaster.slowed);
        assert!(
            coaster
                .unwatched
                .iter()
                .all(|u| u.sees == ObstacleRef::Table)
        );
        // The mug's high grasp (its second) is covered and taken before the low one.
        let mug = plan.object("mug").unwrap();
        let chosen = mug.chosen.as_ref().unwrap();
        assert_eq!(chosen.candidate_name, "grasp 1");
        assert_eq!(chosen.coverage_class, CoverageClass::Covered);
        let low = mug
            .fallbacks
            .iter()
            .find(|f| f.candidate_name == "grasp 0")
            .expect("the low grasp is a fallback");
        assert_eq!(low.coverage_class, CoverageClass::NotCovered);
        let text = explain(&plan);
        assert!(text.contains("NOT fully covered"), "{text}");
        assert!(text.contains("would see the table"), "{text}");
    }

    /// `scenes/example-files.toml` stands on its own cell, `cells/example-files.toml`.
    #[test]
    fn the_example_files_scene_plans_on_its_own_cell() {
        let cell = Cell::load(&root().join("cells/example-files.toml")).unwrap();
        assert_eq!(cell.containers.len(), 2);
        assert_eq!(cell.table.size_m, [0.5, 0.6]);
        assert_eq!(cell.table_description.marks.len(), 4);
        let plan = plan_files(&cell.path, &root().join("scenes/example-files.toml")).unwrap();
        let mut names = plan.pick_names();
        names.sort_unstable();
        assert_eq!(names, ["bottle_500ml", "my_juice"]);
        let spec = scene_file("example-files.toml")
            .on(&crate::sim_cmd::truth_of(&cell, &SceneSpec::empty("x")))
            .unwrap();
        sim::world::World::new(&spec, 1).unwrap();
    }

    #[test]
    fn errors_name_the_file_and_the_field() {
        let dir = std::env::temp_dir().join(format!("cell-plan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cell = root().join("cells/paper.toml");
        let e = format!(
            "{:#}",
            plan_files(&cell, Path::new("/nonexistent/scene.toml")).unwrap_err()
        );
        assert!(e.contains("/nonexistent/scene.toml"), "{e}");
        let e = format!(
            "{:#}",
            plan_files(
                Path::new("/nonexistent/cell.toml"),
                &root().join("scenes/paper.toml")
            )
            .unwrap_err()
        );
        assert!(e.contains("/nonexistent/cell.toml"), "{e}");

        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let object = |pose: &str, extra: &str| {
            format!(
                "name = \"t\"\n[[objects]]\ndescription = \"juice_250ml\"\nrobot_from_object = {{ translation_mm = {pose} }}\n{extra}"
            )
        };
        let cases = [
            (
                "sigma.toml",
                object("[500, 0, 0]", "sigma_mm = [1, -1, 1]\n"),
                "objects[0].sigma_mm[1]",
            ),
            (
                "unknown.toml",
                object("[500, 0, 0]", "storage = \"bin_b\"\n"),
                "storage",
            ),
            (
                "far.toml",
                object("[5000, 0, 0]", ""),
                "objects[0].robot_from_object.translation_mm",
            ),
            // On the paper cell's table this stands in bin_a's wall.
            (
                "in-bin.toml",
                object("[420, 260, 0]", ""),
                "objects[0].robot_from_object",
            ),
            (
                "old.toml",
                "name = \"t\"\n[table]\nrobot_from_table = { translation_mm = [300, -300, 0] }\n"
                    .to_string(),
                "--config",
            ),
        ];
        for (name, text, field) in cases {
            let path = write(name, &text);
            let e = format!("{:#}", plan_files(&cell, &path).unwrap_err());
            assert!(e.contains(name) && e.contains(field), "{name}: {e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
