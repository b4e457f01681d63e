//! The cell's production path across real processes: `cell sim --config` (the virtual
//! cell's devices) and `cell run --config` (the supervisor, which starts cell-controller and
//! cell-perception from the cell file), as a user runs them in two terminals; and the
//! refusals of `cell run` before anything moves. Needs the workspace's binaries built.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use markcell_tests::target_binary;
use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn cell_binary() -> PathBuf {
    target_binary("cell").expect("the cell binary (cargo build --workspace --bins)")
}

/// A private copy of `cells/paper.toml` in its own folder: its own instance and gripper
/// link (tests run in parallel), its paths absolute, `edit` applied to the text.
fn private_cell(tag: &str, edit: impl Fn(String) -> String) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("markcell-run-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("test folder");
    let repo = std::path::absolute(repo()).expect("repo path");
    let text = std::fs::read_to_string(repo.join("cells/paper.toml"))
        .expect("cells/paper.toml")
        .replace(
            "\"../perception/",
            &format!("\"{}/perception/", repo.display()),
        )
        .replace(
            "instance = \"paper\"",
            &format!("instance = \"run-{tag}-{}\"", std::process::id()),
        )
        .replace(
            "/tmp/markcell-paper-gripper",
            &dir.join("gripper").display().to_string(),
        );
    let path = dir.join("cell.toml");
    std::fs::write(&path, edit(text)).expect("cell file");
    (path, dir)
}

/// `cell sim` in the background, killed when dropped.
struct Sim(Child);

impl Sim {
    fn start(config: &Path) -> Sim {
        let mut child = Command::new(cell_binary())
            .args(["sim", "--config"])
            .arg(config)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("cell sim starts");
        let out = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if line.starts_with("gripper_port=") {
                    let _ = tx.send(());
                }
            }
        });
        rx.recv_timeout(Duration::from_secs(60))
            .expect("cell sim says its devices are up");
        Sim(child)
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM);
            // One a test stopped (SIGSTOP) takes the SIGTERM once it runs again.
            libc::kill(self.0.id() as libc::pid_t, libc::SIGCONT);
        }
        let _ = self.0.wait();
    }
}

fn cell_run(config: &Path, report: &Path, extra: &[&str]) -> Output {
    Command::new(cell_binary())
        .args(["run", "--config"])
        .arg(config)
        .arg("--report")
        .arg(report)
        .args(extra)
        .output()
        .expect("cell run runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn cell_sim_and_cell_run_pick_the_papers_three_objects() {
    let (config, dir) = private_cell("pick", |t| t);
    let _sim = Sim::start(&config);
    let out = cell_run(&config, &dir.join("report"), &[]);
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    // Exit 0 with the table certified clear, or 3 with every object conveyed but the
    // table not certified (a mark seen that never read: the run says so).
    let certified = match out.status.code() {
        Some(0) => {
            assert!(
                stdout.contains("the table is clear: 3 objects conveyed"),
                "{stdout}"
            );
            true
        }
        Some(3) => {
            assert!(stdout.contains("not certified clear: "), "{stdout}");
            assert!(stdout.contains("3 objects conveyed"), "{stdout}");
            false
        }
        other => panic!("exit {other:?}\n{stdout}\n{stderr}"),
    };
    let record: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("report/run.json")).expect("run.json"),
    )
    .expect("run.json parses");
    let mut picked: Vec<&str> = record["picked"]
        .as_array()
        .expect("picked")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    picked.sort();
    assert_eq!(picked, ["bottle_500ml", "flashlight", "juice_250ml"]);
    // What the run reports it knew, never the truth: no judged fields.
    for e in record["estimates"].as_array().expect("estimates") {
        assert!(e.get("translation_error_mm").is_none(), "{e}");
        assert!(e["marks_used"].as_u64().expect("marks_used") >= 1, "{e}");
    }
    assert!(record.get("final_state").is_none(), "{record}");
    // And how it judged the table clear, as the exit code said.
    assert_eq!(
        record["end"]["certified_clear"], certified,
        "{}",
        record["end"]
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_dry_run_prints_the_plan_and_approaches_nothing() {
    let (config, dir) = private_cell("dry", |t| t);
    let _sim = Sim::start(&config);
    let out = cell_run(&config, &dir.join("report"), &["--dry-run"]);
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("Pick sequence:"), "{stdout}");
    assert!(stdout.contains("dry run done"), "{stdout}");
    let record: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("report/run.json")).expect("run.json"),
    )
    .expect("run.json parses");
    assert_eq!(record["approaches"].as_array().map(Vec::len), Some(0));
    assert_eq!(record["picked"].as_array().map(Vec::len), Some(0));
    let _ = std::fs::remove_dir_all(dir);
}

/// `cell run` on a bad cell file: exit 2, the field named on stderr, no process started.
fn refused(tag: &str, edit: impl Fn(String) -> String) -> String {
    let (config, dir) = private_cell(tag, edit);
    let out = cell_run(&config, &dir.join("report"), &[]);
    let stderr = text(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{stderr}\n{}",
        text(&out.stdout)
    );
    assert!(
        !dir.join("report/controller.toml").exists(),
        "a process was started"
    );
    let _ = std::fs::remove_dir_all(dir);
    stderr
}

#[test]
fn a_cell_file_with_a_typo_is_refused_before_anything_moves() {
    let e = refused("typo", |t| {
        t.replacen("size_mm = [600, 450]", "sise_mm = [600, 450]", 1)
    });
    assert!(e.contains("sise_mm"), "{e}");
}

#[test]
fn containers_overlapping_the_table_are_refused_before_anything_moves() {
    let e = refused("overlap", |t| {
        t.replacen("[420, -380, 0]", "[420, -250, 0]", 1)
    });
    assert!(e.contains("containers[1]"), "{e}");
    assert!(e.contains("overlaps the table"), "{e}");
}

#[test]
fn an_unknown_device_path_is_refused_before_anything_moves() {
    let e = refused("device", |t| {
        let start = t.find("serial_port = \"").expect("gripper port") + "serial_port = \"".len();
        let end = start + t[start..].find('"').expect("quote");
        format!("{}/dev/ttyUSB97{}", &t[..start], &t[end..])
    });
    assert!(
        e.contains("devices.controller.gripper.serial_port: /dev/ttyUSB97 does not exist"),
        "{e}"
    );
}

#[test]
fn an_unknown_can_interface_is_refused_before_anything_moves() {
    let e = refused("can", |t| {
        t.replacen(
            "sensor_bus = \"virtual:sensors\"",
            "sensor_bus = \"can7\"",
            1,
        )
        .replacen("time_scale = 200", "time_scale = 1", 1)
    });
    assert!(e.contains("no CAN interface \"can7\""), "{e}");
}

#[test]
fn ctrl_c_stops_the_run_cleanly_with_its_own_exit_code() {
    let (config, dir) = private_cell("sigint", |t| t);
    let _sim = Sim::start(&config);
    let mut run = Command::new(cell_binary())
        .args(["run", "--config"])
        .arg(&config)
        .arg("--report")
        .arg(dir.join("report"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cell run starts");
    // Once the arm moves (the first progress line), the user presses Ctrl-C.
    let out = run.stdout.take().expect("stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if line.starts_with('[') {
                let _ = tx.send(None);
            }
            all.push_str(&line);
            all.push('\n');
        }
        let _ = tx.send(Some(all));
    });
    assert_eq!(
        rx.recv_timeout(Duration::from_secs(60)).expect("a step"),
        None
    );
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(run.id() as libc::pid_t, libc::SIGINT);
    }
    let end = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = run.try_wait().expect("wait") {
            break s;
        }
        assert!(Instant::now() < end, "cell run did not end after SIGINT");
        std::thread::sleep(Duration::from_millis(20));
    };
    let stdout = loop {
        match rx.recv_timeout(Duration::from_secs(10)).expect("stdout") {
            Some(all) => break all,
            None => continue,
        }
    };
    assert_eq!(status.code(), Some(130), "{stdout}");
    assert!(stdout.contains("FAILED: stopped by the user"), "{stdout}");
    let _ = std::fs::remove_dir_all(dir);
}

/// A child started by the test itself (as systemd would start the cell's processes),
/// stopped when dropped.
struct Started(Child);

impl Drop for Started {
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM);
            // One a test stopped (SIGSTOP) takes the SIGTERM once it runs again.
            libc::kill(self.0.id() as libc::pid_t, libc::SIGCONT);
        }
        let _ = self.0.wait();
    }
}

fn start(binary: &str, args: &[String]) -> Started {
    Started(
        Command::new(target_binary(binary).expect("the cell's binaries"))
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("starts"),
    )
}

#[test]
fn cell_run_attaches_to_processes_it_did_not_start() {
    let (config, dir) = private_cell("attach", |t| t);
    let _sim = Sim::start(&config);
    // A dry run writes the processes' configurations from the cell file; the test then
    // starts them itself, as a deployment's services would.
    let planned = cell_run(&config, &dir.join("plan"), &["--dry-run"]);
    assert!(planned.status.success(), "{}", text(&planned.stderr));
    let cfg = |name: &str| dir.join("plan").join(name).display().to_string();
    let cell_text = std::fs::read_to_string(&config).expect("cell file");
    let instance = cell_text
        .lines()
        .find_map(|l| l.strip_prefix("instance = "))
        .expect("instance")
        .trim_matches('"')
        .to_owned();
    let camera = repo().join("perception/cameras/hand_camera.toml");
    let _controller = start(
        "cell-controller",
        &["--config".into(), cfg("controller.toml")],
    );
    let _perception = start(
        "cell-perception",
        &[
            "--instance".into(),
            instance,
            "--camera".into(),
            camera.display().to_string(),
            "--config".into(),
            cfg("perception.toml"),
        ],
    );
    let out = cell_run(&config, &dir.join("report"), &["--attach"]);
    let stdout = text(&out.stdout);
    // 0: certified clear; 3: all conveyed, not certified (see the pick test above).
    assert!(
        matches!(out.status.code(), Some(0 | 3)),
        "{stdout}\n{}",
        text(&out.stderr)
    );
    assert!(
        stdout.contains("attached to its running processes"),
        "{stdout}"
    );
    assert!(
        stdout.contains("the table is clear: 3 objects conveyed"),
        "{stdout}"
    );
    assert!(
        !dir.join("report/controller.toml").exists(),
        "an attached run starts nothing"
    );
    let _ = std::fs::remove_dir_all(dir);
}

/// A process of the cell a test signals mid-run.
#[derive(Clone, Copy)]
enum Whom {
    /// `cell run`'s child of this name.
    Child(&'static str),
    /// The virtual cell (`cell sim`, the test's own child).
    Sim,
}

/// Runs the paper cell, sends `signal` to `whom` once the first step is printed, and returns
/// how the run ended, what it printed and its record (`run.json`); a process left stopped is
/// killed afterwards.
fn run_with_signalled(tag: &str, whom: Whom, signal: i32) -> (Option<i32>, String, String) {
    let (config, dir) = private_cell(tag, |t| t);
    let sim = Sim::start(&config);
    let mut run = Command::new(cell_binary())
        .args(["run", "--config"])
        .arg(&config)
        .arg("--report")
        .arg(dir.join("report"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cell run starts");
    let out = run.stdout.take().expect("stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if line.starts_with('[') {
                let _ = tx.send(None);
            }
            all.push_str(&line);
            all.push('\n');
        }
        let _ = tx.send(Some(all));
    });
    assert_eq!(
        rx.recv_timeout(Duration::from_secs(60)).expect("a step"),
        None
    );
    let target = match whom {
        Whom::Sim => sim.0.id() as i32,
        Whom::Child(name) => {
            let children =
                std::fs::read_to_string(format!("/proc/{0}/task/{0}/children", run.id()))
                    .expect("children of cell run");
            children
                .split_whitespace()
                .filter_map(|p| p.parse::<i32>().ok())
                .find(|p| {
                    std::fs::read_to_string(format!("/proc/{p}/comm"))
                        .is_ok_and(|c| c.trim() == name)
                })
                .unwrap_or_else(|| panic!("cell run's {name}"))
        }
    };
    // SAFETY: kill(2) on a process of this test's tree.
    unsafe {
        libc::kill(target, signal);
    }
    let status = run.wait().expect("cell run ends");
    // SAFETY: as above; a stopped process is not left behind (one gone already, or
    // replaced by `cell run`, is not ours to kill: its pid is not reused this soon).
    if !matches!(whom, Whom::Sim) {
        unsafe {
            libc::kill(target, libc::SIGKILL);
        }
    }
    drop(sim);
    let stdout = loop {
        match rx.recv_timeout(Duration::from_secs(10)).expect("stdout") {
            Some(all) => break all,
            None => continue,
        }
    };
    let record = std::fs::read_to_string(dir.join("report").join("run.json")).unwrap_or_default();
    let _ = std::fs::remove_dir_all(dir);
    (status.code(), stdout, record)
}

fn run_with_controller_signalled(tag: &str, signal: i32) -> (Option<i32>, String) {
    let (code, stdout, _) = run_with_signalled(tag, Whom::Child("cell-controller"), signal);
    (code, stdout)
}

/// Perception stopped (SIGSTOP) mid-run: its heartbeat stops, it is told hung, killed and
/// started again, and the run goes on to clear the table.
#[test]
fn a_perception_stopped_mid_run_is_restarted_and_the_run_goes_on() {
    let (code, stdout, record) =
        run_with_signalled("percstop", Whom::Child("cell-perception"), libc::SIGSTOP);
    assert!(matches!(code, Some(0 | 3)), "{stdout}");
    let record: serde_json::Value = serde_json::from_str(&record).expect("run.json");
    assert!(
        record["perception_restarts"].as_u64() >= Some(1),
        "{record}"
    );
    let recoveries = record["recoveries"].to_string();
    assert!(recoveries.contains("cell-perception hung"), "{recoveries}");
}

/// The virtual cell stopped (SIGSTOP) mid-run: the run ends saying so.
#[test]
fn a_virtual_cell_stopped_mid_run_ends_it_told_hung() {
    let (code, stdout, _) = run_with_signalled("simstop", Whom::Sim, libc::SIGSTOP);
    assert_eq!(code, Some(1), "{stdout}");
    assert!(stdout.contains("cell-sim hung"), "{stdout}");
}

#[test]
fn a_controller_killed_mid_run_ends_it_with_that_reason() {
    let (code, stdout) = run_with_controller_signalled("ctlkill", libc::SIGKILL);
    assert_eq!(code, Some(1), "{stdout}");
    assert!(
        stdout.contains("FAILED: cell-controller exited (signal: 9 (SIGKILL))"),
        "{stdout}"
    );
}

#[test]
fn a_controller_stopped_mid_run_is_told_hung_not_dead() {
    let (code, stdout) = run_with_controller_signalled("ctlstop", libc::SIGSTOP);
    assert_eq!(code, Some(1), "{stdout}");
    assert!(stdout.contains("FAILED: cell-controller hung"), "{stdout}");
}
