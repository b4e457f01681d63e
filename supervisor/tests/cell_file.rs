//! The cell file: the shipped cells load; a typo, a missing section, an overlap, a bad path
//! or value is refused with the file and the field named.

use std::path::{Path, PathBuf};

use supervisor::cell_file::{CameraSource, Cell, CellFileError, Tuning};

fn cells_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../cells")
}

fn paper_text() -> String {
    std::fs::read_to_string(cells_dir().join("paper.toml")).expect("cells/paper.toml")
}

/// `paper.toml` with `from` replaced by `to` (which must change it), parsed as if it were
/// in `cells/`.
fn edited(from: &str, to: &str) -> Result<Cell, CellFileError> {
    let text = paper_text();
    assert!(text.contains(from), "paper.toml has no {from:?}");
    Cell::parse(
        &text.replacen(from, to, 1),
        &cells_dir().join("edited.toml"),
    )
}

fn refusal(from: &str, to: &str) -> String {
    match edited(from, to) {
        Ok(_) => panic!("{from:?} -> {to:?} was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_paper_cell_loads_as_the_virtual_cell_builds_it() {
    let cell = Cell::load(&cells_dir().join("paper.toml")).expect("paper.toml loads");
    assert_eq!(cell.name, "paper");
    assert_eq!(cell.containers.len(), 2);
    assert_eq!(cell.containers[0].name, "bin_a");
    assert_eq!(cell.table.size_m, [0.6, 0.45]);
    assert_eq!(cell.camera.source, CameraSource::Virtual);
    assert_eq!(cell.camera.intrinsics.width_px, 640);
    assert_eq!(cell.instance(), "paper");
    assert_eq!(cell.time_scale(), 200.0);
    assert_eq!(cell.table_marks_m().len(), 4);
    assert!((cell.tuning.speed_m_s - 0.070).abs() < 1e-12);
    assert!((cell.camera.flange_from_camera.translation.vector.z + 0.12).abs() < 1e-12);
    // The controller's part is handed to cell-controller as it is written.
    let ctl = cell.controller_toml();
    assert!(ctl.contains("virtual:sensors"), "{ctl}");
}

#[test]
fn the_example_real_cell_loads() {
    let cell = Cell::load(&cells_dir().join("example-real.toml")).expect("example-real.toml");
    assert_eq!(cell.camera.source, CameraSource::V4l2("/dev/video0".into()));
    assert_eq!(cell.controller.bus.sensor_bus, "can0");
    assert_eq!(cell.controller.gripper.serial_port, "/dev/ttyUSB0");
    assert_eq!(cell.time_scale(), 1.0);
}

#[test]
fn a_typo_is_refused_naming_the_key_and_the_file() {
    let e = refusal("thickness_mm = 25", "thicknes_mm = 25");
    assert!(e.contains("edited.toml"), "{e}");
    assert!(e.contains("thicknes_mm"), "{e}");
}

#[test]
fn a_typo_in_the_controllers_part_is_refused_too() {
    let e = refusal("timeout_ms = 20.0", "timeout_msec = 20.0");
    assert!(e.contains("devices.controller"), "{e}");
    assert!(e.contains("timeout_msec"), "{e}");
}

#[test]
fn a_cell_without_a_table_is_refused() {
    let text = paper_text();
    let start = text.find("[table]").expect("[table]");
    let end = text.find("[[containers]]").expect("[[containers]]");
    let without = format!("{}{}", &text[..start], &text[end..]);
    let e = Cell::parse(&without, &cells_dir().join("edited.toml"))
        .expect_err("no table")
        .to_string();
    assert!(e.contains("missing field `table`"), "{e}");
}

#[test]
fn a_container_overlapping_the_table_is_refused() {
    let e = refusal(
        "translation_mm = [420, 380, 0]",
        "translation_mm = [420, 300, 0]",
    );
    assert!(e.contains("containers[0]"), "{e}");
    assert!(e.contains("bin_a overlaps the table's top"), "{e}");
}

#[test]
fn a_missing_camera_file_is_refused_naming_the_field() {
    let e = refusal("hand_camera.toml", "no_such_camera.toml");
    assert!(e.contains("camera.intrinsics"), "{e}");
    assert!(e.contains("no_such_camera.toml"), "{e}");
}

#[test]
fn an_unknown_camera_source_is_refused() {
    let e = refusal("source = \"virtual\"", "source = \"usb0\"");
    assert!(e.contains("camera.source"), "{e}");
}

#[test]
fn out_of_range_values_are_refused_with_their_units() {
    let e = refusal("speed_mm_s = 70", "speed_mm_s = 900");
    assert!(e.contains("supervisor.speed_mm_s"), "{e}");
    assert!(e.contains("mm/s"), "{e}");
    let e = refusal("sigma_mm = 0.5", "sigma_mm = -1");
    assert!(e.contains("table.sigma_mm"), "{e}");
    let e = refusal(
        "home = { translation_mm = [350, 0, 450]",
        "home = { translation_mm = [350, 0, 4500]",
    );
    assert!(e.contains("robot.home"), "{e}");
}

#[test]
fn a_container_named_twice_is_refused() {
    let e = refusal("name = \"bin_b\"", "name = \"bin_a\"");
    assert!(e.contains("containers[1].name"), "{e}");
}

#[test]
fn an_object_description_for_the_table_is_refused() {
    let e = refusal("description = \"table\"", "description = \"bottle_500ml\"");
    assert!(e.contains("table.description"), "{e}");
    assert!(e.contains("not a table"), "{e}");
}

#[test]
fn a_file_that_is_not_a_file_is_refused_fast() {
    let e = Cell::load(Path::new("/dev/zero"))
        .expect_err("/dev/zero")
        .to_string();
    assert!(e.contains("/dev/zero"), "{e}");
}

#[test]
fn the_controllers_part_can_be_set_for_a_trial() {
    let mut cell = Cell::load(&cells_dir().join("paper.toml")).expect("paper.toml");
    cell.set_controller("bus", "instance", "demo-7".into())
        .expect("instance");
    assert_eq!(cell.instance(), "demo-7");
    assert!(cell.controller_toml().contains("demo-7"));
}

#[test]
fn the_paper_cell_tunes_the_supervisor_with_the_defaults() {
    let cell = Cell::load(&cells_dir().join("paper.toml")).expect("paper.toml");
    assert_eq!(cell.tuning, Tuning::default());
}

#[test]
fn a_cell_that_tunes_nothing_takes_the_defaults() {
    let text = paper_text();
    let start = text.find("[supervisor]").expect("[supervisor]");
    let end = start + text[start..].find("\n\n").expect("the section's end");
    let without = format!("{}{}", &text[..start], &text[end..]);
    let cell = Cell::parse(&without, &cells_dir().join("edited.toml")).expect("no [supervisor]");
    assert_eq!(cell.tuning, Tuning::default());
}

#[test]
fn a_tunable_is_read_in_si_units() {
    let cell = edited("unknown_top_mm = 215", "unknown_top_mm = 250").expect("250 mm");
    assert!((cell.tuning.unknown_top_m - 0.25).abs() < 1e-12);
    let cell = edited("capture_timeout_s = 3", "capture_timeout_s = 4.5").expect("4.5 s");
    assert!((cell.tuning.capture_timeout_s - 4.5).abs() < 1e-12);
}

#[test]
fn out_of_range_tuning_is_refused_naming_the_field() {
    // Over the safe height: a transit would not clear what may stand on the table.
    let e = refusal("unknown_top_mm = 215", "unknown_top_mm = 400");
    assert!(e.contains("supervisor.unknown_top_mm"), "{e}");
    assert!(e.contains("mm"), "{e}");
    // Faster than the controller lets an approach go.
    let e = refusal(
        "watched_descent_speed_mm_s = 40",
        "watched_descent_speed_mm_s = 80",
    );
    assert!(e.contains("supervisor.watched_descent_speed_mm_s"), "{e}");
    // Slower than the 2F-140's slowest.
    let e = refusal("jaw_speed_mm_s = 100", "jaw_speed_mm_s = 10");
    assert!(e.contains("supervisor.jaw_speed_mm_s"), "{e}");
    // One of a list, by its index.
    let e = refusal(
        "unshown_view_elevations_deg = [35, 45, 55]",
        "unshown_view_elevations_deg = [35, 45, 95]",
    );
    assert!(
        e.contains("supervisor.unshown_view_elevations_deg[2]"),
        "{e}"
    );
    assert!(e.contains("deg"), "{e}");
    // Counts.
    let e = refusal("around_views = 3", "around_views = 7");
    assert!(e.contains("supervisor.around_views"), "{e}");
    let e = refusal(
        "max_perception_restarts = 3",
        "max_perception_restarts = 50",
    );
    assert!(e.contains("supervisor.max_perception_restarts"), "{e}");
    // A range whose far end is not beyond its near one.
    let e = refusal("seen_range_mm = [150, 450]", "seen_range_mm = [450, 150]");
    assert!(e.contains("supervisor.seen_range_mm"), "{e}");
    // Timeouts must be positive.
    let e = refusal("gripper_timeout_s = 10", "gripper_timeout_s = 0");
    assert!(e.contains("supervisor.gripper_timeout_s"), "{e}");
}

#[test]
fn a_typo_in_the_tuning_is_refused() {
    let e = refusal("clearance_mm = 5", "clearence_mm = 5");
    assert!(e.contains("clearence_mm"), "{e}");
}

#[test]
fn a_container_turned_off_the_robots_axes_is_refused() {
    let e = refusal(
        "robot_from_container = { translation_mm = [420, 380, 0], rpy_deg = [0, 0, 0] }",
        "robot_from_container = { translation_mm = [420, 380, 0], rpy_deg = [0, 0, 30] }",
    );
    assert!(
        e.contains("containers[0].robot_from_container.rpy_deg"),
        "{e}"
    );
    assert!(
        edited(
            "robot_from_container = { translation_mm = [420, 380, 0], rpy_deg = [0, 0, 0] }",
            "robot_from_container = { translation_mm = [420, 380, 0], rpy_deg = [0, 0, 90] }",
        )
        .is_ok()
    );
}
