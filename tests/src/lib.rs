//! Shared helpers of the whole-system tests (fault injection on the virtual bus in
//! `tests/faults.rs`, hardware-in-loop on vcan in `tests/hil.rs`).
//!
//! * [`cell_controller_path`]: the `cell-controller` binary of the same target dir.
//! * [`ControllerProcess`]: a running `cell-controller`, killed when dropped (and, through
//!   `PR_SET_PDEATHSIG`, when the test thread that started it dies), its stderr kept in a file.
//! * [`Rig`]: this process playing supervisor (heartbeat + motion requests), proximity sensors
//!   and the arm around the controller, over any [`CanBus`] (shared-memory virtual bus or
//!   SocketCAN) or a pseudo-terminal for serial sensors; optionally the gripper too
//!   ([`Rig::gripper`], the Modbus RTU emulator on a pseudo-terminal: [`gripper_on_pty`]).
//! * [`Watchdog`]: aborts the test binary when one test runs far too long, so nothing hangs.
//!
//! Rules the tests follow: every wait has a deadline ([`DEADLINE`]) and fails with a
//! description of what it waited for and what it saw; no test asserts on time; each test
//! uses its own cell instance (`faults<pid><tag>`), so tests of one binary (and of several
//! binaries) never see each other's services.
//!
//! Timeouts: the controller runs with a test configuration ([`TestTimeouts`]) whose
//! sensor, heartbeat and arm-feedback timeouts are hundreds of milliseconds instead of the
//! production 5 / 100 / 50 ms. The emulated devices live in the test process, which shares two
//! cores with other tests and builds: a stall of a few milliseconds must not turn into a
//! spurious "silent sensor" abort. The fail-safe logic is the same at any timeout.

use drivers::can::{CanBus, CanError, CanFrame, CanId};
use drivers::emulator::gripper::{GripperEmulator, GripperEmulatorConfig};
use drivers::emulator::{
    ArmConfig, ArmEmulator, EmulatorError, ProximityCanConfig, ProximityCanNode,
    ProximitySerialNode,
};
use drivers::protocol::arm_can::{ArmCanLayout, ArmCommand, ArmCommandDecoder, ArmState};
use drivers::protocol::proximity_can::ProximityCanLayout;
use drivers::serial::{PtyLink, PtyPair, SerialLink};
use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shm_schema::time::monotonic_ns;
use shm_schema::{
    AbortCause, AbortEvent, CellBus, ControllerMode, ControllerState, Heartbeat, MotionKind,
    MotionRequest, Pose, Stamp, catalogue,
};
use std::fmt::Write as _;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

/// The longest any single wait of a test may take before the test fails. Generous: the
/// machine may be loaded, and HIL tests run under emulation.
pub const DEADLINE: Duration = Duration::from_secs(40);

/// Default limit of a whole test for [`Watchdog::arm`].
pub const TEST_LIMIT: Duration = Duration::from_secs(240);

/// Sensor emulator frame period.
pub const SENSOR_PERIOD_NS: u64 = 2_000_000;

/// Controller loop rate used by the tests (sleep wait: cheap on a shared machine).
pub const TEST_RATE_HZ: f64 = 250.0;

// ---- locating binaries ---------------------------------------------------------------------

/// The target-dir binary `name` (e.g. `cell-controller`), found beside the running test
/// executable: tests live in `target/<profile>/deps/`, binaries in `target/<profile>/`.
pub fn target_binary(name: &str) -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("cannot locate the test binary: {e}"))?;
    let deps = exe
        .parent()
        .ok_or_else(|| format!("test binary {} has no directory", exe.display()))?;
    let mut candidates = vec![deps.join(name)];
    if let Some(profile_dir) = deps.parent() {
        candidates.insert(0, profile_dir.join(name));
    }
    for c in &candidates {
        if c.is_file() {
            return Ok(c.clone());
        }
    }
    Err(format!(
        "cannot find the `{name}` binary (looked at {}). Integration tests of markcell-tests do \
         not build other packages' binaries: run `cargo build --bins` (with the same \
         CARGO_TARGET_DIR and profile) first, as the README's test command does",
        candidates
            .iter()
            .map(|c| c.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    ))
}

/// The summary `cell demo --json` printed (its whole stdout); panics with what it printed,
/// stderr too, when that is no summary.
pub fn demo_summary(out: &std::process::Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.trim()).unwrap_or_else(|e| {
        panic!(
            "cell demo --json printed no summary ({e}): {stdout}\nstderr: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// Path of `cell-controller`; panics with the fix when it was not built.
pub fn cell_controller_path() -> PathBuf {
    target_binary("cell-controller").unwrap_or_else(|e| panic!("{e}"))
}

/// A cell instance name unique to this process and `tag`: `faults<pid><tag>`.
pub fn instance_name(prefix: &str, tag: &str) -> String {
    format!("{prefix}{}{tag}", std::process::id())
}

/// Makes a child die when the thread that spawned it dies (a test that panics or a test
/// binary that is killed never leaves a controller running).
pub fn die_with_parent(cmd: &mut Command) -> &mut Command {
    // SAFETY: prctl and getppid are async-signal-safe; the closure touches nothing else.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        })
    }
}

// ---- watchdog ------------------------------------------------------------------------------

/// Aborts the whole test process if the test holding it is still running after its limit:
/// a hang becomes a loud failure instead of a CI timeout. Children started with
/// [`die_with_parent`] die with it. Dropping the watchdog disarms it.
pub struct Watchdog {
    disarm: Option<mpsc::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl Watchdog {
    pub fn arm(test: &str, limit: Duration) -> Self {
        let (tx, rx) = mpsc::channel::<()>();
        let test = test.to_owned();
        let thread = std::thread::spawn(move || {
            if let Err(mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(limit) {
                eprintln!(
                    "WATCHDOG: test {test} still running after {limit:?}: a wait has no \
                     deadline or a call blocks; aborting the test process"
                );
                std::process::abort();
            }
        });
        Self {
            disarm: Some(tx),
            thread: Some(thread),
        }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        drop(self.disarm.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

// ---- the controller process ----------------------------------------------------------------

/// Timeouts of the controller's test configuration (see the module docs for why they are long).
#[derive(Debug, Clone, Copy)]
pub struct TestTimeouts {
    pub sensor_ms: f64,
    pub heartbeat_ms: f64,
    pub arm_feedback_ms: f64,
    /// `gripper.response_timeout_ms` (2 retries: the gripper counts as not answering after
    /// three times this).
    pub gripper_response_ms: f64,
    /// `safety.max_request_age_ms`: a request waits at most this long between the test's
    /// send and the controller's read (a stall of the loaded machine must not refuse it).
    pub max_request_age_ms: f64,
}

impl Default for TestTimeouts {
    fn default() -> Self {
        Self {
            sensor_ms: 400.0,
            heartbeat_ms: 400.0,
            arm_feedback_ms: 1000.0,
            gripper_response_ms: 200.0,
            max_request_age_ms: 2000.0,
        }
    }
}

/// How to start `cell-controller`.
#[derive(Debug, Clone)]
pub struct ControllerOptions {
    pub instance: String,
    /// `--sensor-bus` (ignored when `sensor_serial` is set).
    pub sensor_bus: String,
    pub arm_bus: String,
    /// `--sensor-serial PATH`.
    pub sensor_serial: Option<String>,
    pub sensors: u8,
    pub rate_hz: f64,
    pub timeouts: TestTimeouts,
    /// `--gripper-serial PATH` (the controller drives a gripper there).
    pub gripper_serial: Option<String>,
    /// `--time-scale K`.
    pub time_scale: Option<f64>,
}

impl ControllerOptions {
    /// Virtual sensor bus `sensors` and arm bus `arm` of `instance`.
    pub fn virtual_buses(instance: &str, sensors: u8) -> Self {
        Self {
            instance: instance.to_owned(),
            sensor_bus: "virtual:sensors".to_owned(),
            arm_bus: "virtual:arm".to_owned(),
            sensor_serial: None,
            sensors,
            rate_hz: TEST_RATE_HZ,
            timeouts: TestTimeouts::default(),
            gripper_serial: None,
            time_scale: None,
        }
    }

    fn config_toml(&self) -> String {
        let t = self.timeouts;
        format!(
            "# written by markcell-tests\n\
             [loop]\nrealtime_priority = 0\nlock_memory = false\n\
             [sensors]\ntimeout_ms = {:.1}\n\
             [arm]\nfeedback_timeout_ms = {:.1}\n\
             [safety]\nsupervisor_heartbeat_timeout_ms = {:.1}\nmax_request_age_ms = {:.1}\n\
             [gripper]\nresponse_timeout_ms = {:.1}\n",
            t.sensor_ms,
            t.arm_feedback_ms,
            t.heartbeat_ms,
            t.max_request_age_ms,
            t.gripper_response_ms
        )
    }
}

/// A scratch directory removed on drop.
#[derive(Debug)]
pub struct ScratchDir(PathBuf);

impl ScratchDir {
    pub fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!(
            "markcell-tests-{tag}-{}-{}",
            std::process::id(),
            monotonic_ns()
        ));
        std::fs::create_dir_all(&dir)
            .unwrap_or_else(|e| panic!("cannot create scratch dir {}: {e}", dir.display()));
        Self(dir)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A running `cell-controller`, stopped (SIGTERM, then SIGKILL) when dropped.
pub struct ControllerProcess {
    child: Option<Child>,
    pid: u32,
    stderr_path: PathBuf,
    /// `CLOCK_MONOTONIC` just before the spawn.
    pub started_ns: u64,
    _dir: ScratchDir,
}

impl ControllerProcess {
    /// Starts `cell-controller` with `--wait sleep` and the test configuration.
    pub fn spawn(opts: &ControllerOptions) -> Self {
        let bin = cell_controller_path();
        let dir = ScratchDir::new(&opts.instance);
        let config = dir.path().join("controller.toml");
        std::fs::write(&config, opts.config_toml())
            .unwrap_or_else(|e| panic!("cannot write {}: {e}", config.display()));
        let stderr_path = dir.path().join("stderr.log");
        let stderr = std::fs::File::create(&stderr_path)
            .unwrap_or_else(|e| panic!("cannot create {}: {e}", stderr_path.display()));
        let mut cmd = Command::new(&bin);
        cmd.arg("--config")
            .arg(&config)
            .args(["--instance", &opts.instance])
            .args(["--arm-bus", &opts.arm_bus])
            .args(["--sensors", &opts.sensors.to_string()])
            .args(["--rate-hz", &opts.rate_hz.to_string()])
            .args(["--wait", "sleep"]);
        match &opts.sensor_serial {
            Some(path) => cmd.args(["--sensor-serial", path]),
            None => cmd.args(["--sensor-bus", &opts.sensor_bus]),
        };
        if let Some(path) = &opts.gripper_serial {
            cmd.args(["--gripper-serial", path]);
        }
        if let Some(k) = opts.time_scale {
            cmd.args(["--time-scale", &k.to_string()]);
        }
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(stderr))
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1");
        die_with_parent(&mut cmd);
        let started_ns = monotonic_ns();
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", bin.display()));
        Self {
            pid: child.id(),
            child: Some(child),
            stderr_path,
            started_ns,
            _dir: dir,
        }
    }

    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// What the controller wrote to stderr so far (its log).
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }

    /// `Some(status)` once the process has exited.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        self.child
            .as_mut()
            .and_then(|c| c.try_wait().ok().flatten())
    }

    /// SIGKILL, as a crash would: no shutdown path runs. Waits for the process to be gone.
    pub fn kill_hard(&mut self) -> ExitStatus {
        let mut child = self.child.take().expect("controller already killed");
        let _ = child.kill();
        child.wait().expect("waiting for the killed controller")
    }
}

impl Drop for ControllerProcess {
    fn drop(&mut self) {
        if let Some(child) = self.child.take() {
            stop_child(child);
        }
    }
}

/// SIGTERM, up to 3 s to exit, then SIGKILL; always reaps.
pub fn stop_child(mut child: Child) {
    if let Ok(Some(_)) = child.try_wait() {
        return;
    }
    // SAFETY: signalling our own, not yet reaped child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    let end = monotonic_ns() + 3_000_000_000;
    while monotonic_ns() < end {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// A process of the test frozen with SIGSTOP (a controller that stops reading its inputs,
/// as a hung one would), thawed with SIGCONT when dropped or [`Paused::resume`]d.
pub struct Paused {
    pid: u32,
    resumed: bool,
}

impl Paused {
    /// Sends SIGSTOP to `pid` (a child of this test) and waits until the kernel reports it
    /// stopped (`T` in `/proc/<pid>/stat`), so nothing it does afterwards races the test.
    pub fn stop(pid: u32) -> Self {
        // SAFETY: signalling a child process of this test.
        let rc = unsafe { libc::kill(pid as libc::pid_t, libc::SIGSTOP) };
        assert_eq!(rc, 0, "SIGSTOP {pid}: {}", std::io::Error::last_os_error());
        let paused = Self {
            pid,
            resumed: false,
        };
        let end = monotonic_ns() + DEADLINE.as_nanos() as u64;
        loop {
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
            // The state follows the parenthesised command name.
            let state = stat
                .rsplit_once(')')
                .and_then(|(_, rest)| rest.split_whitespace().next());
            if matches!(state, Some("T" | "t")) {
                return paused;
            }
            assert!(monotonic_ns() < end, "process {pid} did not stop: {stat:?}");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// SIGCONT.
    pub fn resume(mut self) {
        self.cont();
    }

    fn cont(&mut self) {
        if !self.resumed {
            self.resumed = true;
            // SAFETY: signalling a child process of this test.
            unsafe { libc::kill(self.pid as libc::pid_t, libc::SIGCONT) };
        }
    }
}

impl Drop for Paused {
    fn drop(&mut self) {
        self.cont();
    }
}

/// Whether any iceoryx2 node (alive or dead) was created by process `pid`; `Some(true)` when
/// one is listed as dead.
pub fn iceoryx2_node_of(pid: u32) -> Option<bool> {
    let mut found = None;
    let Ok(config) = shm_schema::bus::cell_config() else {
        return None;
    };
    let _ = Node::<ipc::Service>::list(&config, |state| {
        let (dead, details) = match &state {
            NodeState::Alive(v) => (false, v.details().clone()),
            NodeState::Dead(v) => (true, v.details().clone()),
            _ => return CallbackProgression::Continue,
        };
        if let Some(d) = details
            && d.process_id().value() as u32 == pid
        {
            found = Some(found.unwrap_or(false) || dead);
        }
        CallbackProgression::Continue
    });
    found
}

// ---- the arm tap ---------------------------------------------------------------------------

/// A CAN endpoint that logs every arm command passing through `receive` (what the arm
/// emulator reads), decoded, with `CLOCK_MONOTONIC` at reception.
pub struct ArmTap<B> {
    inner: B,
    decoder: ArmCommandDecoder,
    log: Vec<(u64, ArmCommand)>,
    bad_frames: u64,
}

impl<B: CanBus> ArmTap<B> {
    pub fn new(inner: B, layout: ArmCanLayout) -> Self {
        Self {
            inner,
            decoder: ArmCommandDecoder::new(layout),
            log: Vec::new(),
            bad_frames: 0,
        }
    }

    /// Every command received so far, in order.
    pub fn log(&self) -> &[(u64, ArmCommand)] {
        &self.log
    }

    /// Arm-command frames that failed to decode.
    pub fn bad_frames(&self) -> u64 {
        self.bad_frames
    }

    pub fn inner_mut(&mut self) -> &mut B {
        &mut self.inner
    }
}

impl<B: CanBus> CanBus for ArmTap<B> {
    fn transmit(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        self.inner.transmit(frame)
    }

    fn receive(&mut self) -> Result<Option<CanFrame>, CanError> {
        let frame = self.inner.receive()?;
        if let Some(f) = &frame {
            match self.decoder.decode(f) {
                Ok(Some(cmd)) => self.log.push((monotonic_ns(), cmd)),
                Ok(None) => {}
                Err(_) => self.bad_frames += 1,
            }
        }
        Ok(frame)
    }

    fn malformed_frames(&self) -> u64 {
        self.inner.malformed_frames()
    }
}

/// The arm emulator configuration of the tests: the default arm, with a setpoint watchdog
/// long enough that a loaded machine does not fault it.
pub fn test_arm_config() -> ArmConfig {
    ArmConfig {
        watchdog_ns: 1_000_000_000,
        ..ArmConfig::default()
    }
}

// ---- sensors -------------------------------------------------------------------------------

/// What the rig needs of an emulated proximity sensor, whatever its transport.
pub trait SensorEmulator {
    fn step(&mut self, now_ns: u64) -> Result<bool, EmulatorError>;
    fn set_distance(&mut self, distance_m: f32);
    fn set_silent(&mut self, silent: bool);
}

impl<B: CanBus> SensorEmulator for ProximityCanNode<B> {
    fn step(&mut self, now_ns: u64) -> Result<bool, EmulatorError> {
        ProximityCanNode::step(self, now_ns)
    }
    fn set_distance(&mut self, distance_m: f32) {
        ProximityCanNode::set_distance(self, distance_m)
    }
    fn set_silent(&mut self, silent: bool) {
        ProximityCanNode::set_silent(self, silent)
    }
}

impl<L: SerialLink> SensorEmulator for ProximitySerialNode<L> {
    fn step(&mut self, now_ns: u64) -> Result<bool, EmulatorError> {
        ProximitySerialNode::step(self, now_ns)
    }
    fn set_distance(&mut self, distance_m: f32) {
        ProximitySerialNode::set_distance(self, distance_m)
    }
    fn set_silent(&mut self, silent: bool) {
        ProximitySerialNode::set_silent(self, silent)
    }
}

/// `count` CAN sensor nodes (sensors `0..count` of the default layout base 0x180), each on its
/// own endpoint opened by `open`.
pub fn can_sensor_nodes<B: CanBus>(
    count: u8,
    mut open: impl FnMut() -> B,
) -> Vec<ProximityCanNode<B>> {
    (0..count)
        .map(|sensor| {
            ProximityCanNode::new(
                open(),
                ProximityCanConfig {
                    layout: ProximityCanLayout {
                        base_id: 0x180,
                        count,
                    },
                    sensor,
                    period_ns: SENSOR_PERIOD_NS,
                },
            )
            .expect("sensor node configuration")
        })
        .collect()
}

/// Distance the sensors read while nothing is near: far beyond any trip distance.
pub const FAR_M: f32 = 0.25;
/// A distance that trips an approach with [`TRIP_DISTANCE_M`].
pub const NEAR_M: f32 = 0.005;
pub const TRIP_DISTANCE_M: f64 = 0.02;
/// Approach speed: slow, so an approach lasts long enough for a fault to land in it.
pub const APPROACH_SPEED_M_S: f64 = 0.01;

// ---- the gripper ---------------------------------------------------------------------------

/// The gripper emulator on the master end of a fresh pseudo-terminal, and the slave path to
/// give the controller (`--gripper-serial`).
pub fn gripper_on_pty(config: GripperEmulatorConfig) -> (GripperEmulator<PtyLink>, String) {
    let pty = PtyPair::open().expect("pseudo-terminal for the gripper");
    let path = pty.slave_path().to_owned();
    let emulator =
        GripperEmulator::new(pty.into_master(), config).expect("gripper emulator configuration");
    (emulator, path)
}

/// A Gripper request: jaws to `opening_m`, squeezing with `force_n`, at the default speed.
pub fn gripper_request(id: u64, opening_m: f64, force_n: f64) -> MotionRequest {
    MotionRequest {
        jaw_opening_m: opening_m,
        grip_force_n: force_n,
        ..request(id, MotionKind::Gripper, Pose::IDENTITY)
    }
}

// ---- the supervisor side -------------------------------------------------------------------

/// A motion request with the defaults of the tests.
pub fn request(id: u64, kind: MotionKind, target: Pose) -> MotionRequest {
    MotionRequest {
        stamp: Stamp {
            tov_ns: monotonic_ns(),
            seq: id,
        },
        request_id: id,
        kind: kind as u32,
        sender_pid: std::process::id(),
        target,
        speed_m_s: 0.0,
        watched_sensors: 0,
        trip_distance_m: 0.0,
        jaw_opening_m: 0.0,
        grip_force_n: 0.0,
    }
}

/// An approach to `target` at [`APPROACH_SPEED_M_S`] watching `watched`.
pub fn approach_request(id: u64, target: Pose, watched: u32) -> MotionRequest {
    MotionRequest {
        speed_m_s: APPROACH_SPEED_M_S,
        watched_sensors: watched,
        trip_distance_m: TRIP_DISTANCE_M,
        ..request(id, MotionKind::Approach, target)
    }
}

/// `pose` moved by `dz` metres along the robot z axis.
pub fn offset_z(pose: Pose, dz: f64) -> Pose {
    let mut p = pose;
    p.translation_m[2] += dz;
    p
}

/// A supervisor heartbeat from this process.
pub fn supervisor_heartbeat(seq: u64) -> Heartbeat {
    Heartbeat {
        stamp: Stamp {
            tov_ns: monotonic_ns(),
            seq,
        },
        role: shm_schema::ProcessRole::Supervisor as u32,
        pid: std::process::id(),
        schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
    }
}

/// Heartbeat period of the test supervisors (the controller's test timeout is 400 ms).
pub const HEARTBEAT_PERIOD_NS: u64 = 10_000_000;

/// Whether the controller reports itself ready for an approach on `sensors`: holding, arm
/// feedback seen, each sensor heard from, and (if `need_heartbeat`) the supervisor too.
pub fn controller_ready(s: &ControllerState, sensors: u32, need_heartbeat: bool) -> bool {
    s.mode == ControllerMode::Holding as u32
        && s.measured_tcp.translation_m != [0.0; 3]
        && (0..8).all(|i| sensors & (1 << i) == 0 || s.sensors[i].frames > 0)
        && (!need_heartbeat || s.supervisor_heartbeat_ns != 0)
}

/// A one-line summary of a state for failure messages.
pub fn describe_state(s: &ControllerState) -> String {
    let mut out = format!(
        "seq {} mode {:?} active {} completed {} refused {} ({:?} {:?}) aborts {} hb {} malformed {} garbage {} requests {} (not admitted {}, lost {}) heartbeats lost {} publish errors {} sensors [",
        s.stamp.seq,
        ControllerMode::from_raw(s.mode),
        s.active_request_id,
        s.completed_request_id,
        s.refused_request_id,
        shm_schema::RefusalCode::from_raw(s.refusal_code),
        s.refusal.as_str(),
        s.aborts,
        s.supervisor_heartbeat_ns,
        s.stats.malformed_frames,
        s.stats.serial_garbage_bytes,
        s.stats.requests_received,
        s.stats.requests_not_admitted,
        s.stats.requests_lost,
        s.stats.heartbeats_lost,
        s.stats.publish_errors,
    );
    for r in s.sensors.iter().take(s.sensor_count.min(8) as usize) {
        let _ = write!(out, "{:.4} m/{} frames, ", r.distance_m, r.frames);
    }
    out.push(']');
    let g = &s.gripper;
    if g.present != 0 {
        let _ = write!(
            out,
            " gripper [ready {} opening {:.4} m object {:?} fault 0x{:02X} cause {:?} request {} {:?}]",
            g.ready,
            g.opening_m,
            shm_schema::GripperObjectStatus::from_raw(g.object_status),
            g.fault_code,
            shm_schema::GripperFaultCause::from_raw(g.fault_cause),
            g.request_id,
            shm_schema::GripperRequestState::from_raw(g.request_state),
        );
    }
    out
}

// ---- the rig -------------------------------------------------------------------------------

/// This process around a controller: supervisor (optional heartbeats, requests), proximity
/// sensors `S`, and the arm on bus `A` (through an [`ArmTap`]). Call [`Rig::pump`] (or the
/// `wait_*` helpers, which pump) often: the emulated devices only act when stepped.
pub struct Rig<S: SensorEmulator, A: CanBus> {
    pub cell: CellBus,
    pub sensors: Vec<S>,
    pub arm: ArmEmulator<ArmTap<A>>,
    /// The controller under test, checked for an unexpected exit on every pump.
    pub controller: Option<ControllerProcess>,
    /// The gripper, if the test has one ([`gripper_on_pty`]); stepped on every pump.
    pub gripper: Option<GripperEmulator<PtyLink>>,
    heartbeats: Option<Publisher<ipc::Service, Heartbeat, ()>>,
    heartbeat_on: bool,
    heartbeat_seq: u64,
    next_heartbeat_ns: u64,
    /// `CLOCK_MONOTONIC` of the last heartbeat sent.
    pub last_heartbeat_ns: u64,
    /// Heartbeats sent so far (their `Stamp::seq` counts the same).
    pub heartbeats_sent: u64,
    /// Opened at the first send: `controller/requests` allows one writer, which may be
    /// another process of the test (a supervisor child).
    requests: Option<Publisher<ipc::Service, MotionRequest, ()>>,
    states: Subscriber<ipc::Service, ControllerState, ()>,
    aborts: Subscriber<ipc::Service, AbortEvent, ()>,
    /// Newest controller state received.
    pub latest: Option<ControllerState>,
    /// How many states were received (the subscriber keeps only the newest few, so some
    /// iterations may be missed).
    pub states_seen: u64,
    /// Every state received, oldest first (see `states_seen` for the gaps).
    pub history: Vec<ControllerState>,
    /// Every abort event received, oldest first.
    pub abort_events: Vec<AbortEvent>,
    next_request_id: u64,
}

impl<S: SensorEmulator, A: CanBus> Rig<S, A> {
    /// A rig on `cell`. With `supervisor_heartbeat`, this process publishes the supervisor
    /// heartbeat (only one process may: the service allows one publisher).
    pub fn new(cell: CellBus, sensors: Vec<S>, arm_bus: A, supervisor_heartbeat: bool) -> Self {
        let config = test_arm_config();
        let arm = ArmEmulator::new(ArmTap::new(arm_bus, config.layout), config)
            .expect("arm emulator configuration");
        let heartbeats = supervisor_heartbeat.then(|| {
            cell.publisher::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
                .expect("supervisor heartbeat publisher")
        });
        let states = cell
            .subscriber::<ControllerState>(&catalogue::CONTROLLER_STATE)
            .expect("controller state subscriber");
        let aborts = cell
            .subscriber::<AbortEvent>(&catalogue::ABORT_EVENTS)
            .expect("abort event subscriber");
        Self {
            cell,
            sensors,
            arm,
            controller: None,
            gripper: None,
            heartbeat_on: heartbeats.is_some(),
            heartbeats,
            heartbeat_seq: 0,
            next_heartbeat_ns: 0,
            last_heartbeat_ns: 0,
            heartbeats_sent: 0,
            requests: None,
            states,
            aborts,
            latest: None,
            states_seen: 0,
            history: Vec::new(),
            abort_events: Vec::new(),
            next_request_id: 0,
        }
    }

    /// Starts or stops sending supervisor heartbeats (a rig built without them cannot start).
    pub fn set_heartbeats(&mut self, on: bool) {
        assert!(
            !on || self.heartbeats.is_some(),
            "this rig has no heartbeat publisher"
        );
        self.heartbeat_on = on;
    }

    /// Stops sending supervisor heartbeats and closes the publisher, so that another process
    /// can take the service over (it allows one publisher).
    pub fn release_heartbeat(&mut self) {
        self.heartbeat_on = false;
        self.heartbeats = None;
    }

    /// Steps every emulated device once, publishes a heartbeat when due, and takes in the
    /// controller's states and abort events. Panics if the controller died.
    pub fn pump(&mut self) {
        let now = monotonic_ns();
        for (i, s) in self.sensors.iter_mut().enumerate() {
            if let Err(e) = s.step(now) {
                panic!("sensor {i} emulator: {e}");
            }
        }
        if let Err(e) = self.arm.step(now) {
            panic!("arm emulator: {e}");
        }
        if let Some(g) = self.gripper.as_mut()
            && let Err(e) = g.step(now)
        {
            panic!("gripper emulator: {e}");
        }
        if self.heartbeat_on
            && now >= self.next_heartbeat_ns
            && let Some(p) = &self.heartbeats
        {
            self.heartbeat_seq += 1;
            p.send_copy(supervisor_heartbeat(self.heartbeat_seq))
                .expect("send supervisor heartbeat");
            self.heartbeats_sent = self.heartbeat_seq;
            self.last_heartbeat_ns = now;
            self.next_heartbeat_ns = now + HEARTBEAT_PERIOD_NS;
        }
        while let Some(a) = self.aborts.receive().expect("receive abort event") {
            self.abort_events.push(*a.payload());
        }
        while let Some(s) = self.states.receive().expect("receive controller state") {
            self.latest = Some(*s.payload());
            self.history.push(*s.payload());
            self.states_seen += 1;
        }
        if let Some(c) = self.controller.as_mut()
            && let Some(status) = c.exited()
        {
            panic!(
                "cell-controller (pid {}) exited unexpectedly with {status}; its log:\n{}",
                c.pid(),
                c.stderr()
            );
        }
    }

    /// A description of everything the rig knows, for failure messages.
    pub fn describe(&self) -> String {
        let mut out = String::new();
        match &self.latest {
            Some(s) => {
                let _ = writeln!(out, "last state: {}", describe_state(s));
            }
            None => out.push_str("no controller state received\n"),
        }
        let _ = writeln!(
            out,
            "arm: {:?} (error {}), tcp {:?}, counters {:?}",
            self.arm.state(),
            self.arm.error(),
            self.arm.tcp_pose().translation_m,
            self.arm.counters()
        );
        if let Some(g) = &self.gripper {
            let _ = writeln!(
                out,
                "gripper emulator: {:?}, opening {:.4} m, moving {}, object {:?}, fault {}, {:?}",
                g.activation(),
                g.opening_m(),
                g.is_moving(),
                g.object_status(),
                g.fault(),
                g.stats()
            );
        }
        let _ = writeln!(
            out,
            "abort events: {:?}",
            self.abort_events
                .iter()
                .map(|a| (a.request_id, AbortCause::from_raw(a.cause), a.sensor))
                .collect::<Vec<_>>()
        );
        if let Some(c) = &self.controller {
            let log = c.stderr();
            let tail: Vec<&str> = log.lines().rev().take(15).collect();
            let _ = writeln!(out, "controller log (last lines, newest first):");
            for l in tail {
                let _ = writeln!(out, "  {l}");
            }
        }
        out
    }

    /// Pumps until `done` holds, for at most [`DEADLINE`]; panics naming `what` otherwise.
    pub fn wait_until(&mut self, what: &str, mut done: impl FnMut(&mut Self) -> bool) {
        let end = monotonic_ns() + DEADLINE.as_nanos() as u64;
        loop {
            self.pump();
            if done(self) {
                return;
            }
            if monotonic_ns() > end {
                panic!(
                    "timed out after {DEADLINE:?} waiting for: {what}\n{}",
                    self.describe()
                );
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Waits for a state satisfying `pred` and returns it.
    pub fn wait_state(
        &mut self,
        what: &str,
        pred: impl Fn(&ControllerState) -> bool,
    ) -> ControllerState {
        self.wait_until(what, |r| r.latest.as_ref().is_some_and(&pred));
        self.latest.expect("state present after wait")
    }

    /// Waits for a state computed by the controller after `t_ns` (its iteration started
    /// later, so it drained everything that was on the buses at `t_ns`).
    pub fn wait_state_after(&mut self, t_ns: u64) -> ControllerState {
        self.wait_state("a controller state newer than a reference time", |s| {
            s.stamp.tov_ns > t_ns
        })
    }

    /// Waits until the controller is ready for an approach watching `sensors`.
    pub fn wait_ready(&mut self, sensors: u32) -> ControllerState {
        let hb = self.heartbeat_on;
        self.wait_state(
            "the controller to come up: holding, arm feedback, sensors and heartbeat seen",
            |s| controller_ready(s, sensors, hb),
        )
    }

    /// A fresh request id.
    pub fn next_id(&mut self) -> u64 {
        self.next_request_id += 1;
        self.next_request_id
    }

    /// Publishes `req` (its id should come from [`Rig::next_id`]); panics unless the
    /// controller got it.
    pub fn send(&mut self, req: MotionRequest) {
        match self.try_send(req) {
            Ok(1) => {}
            other => panic!(
                "motion request {} not delivered: {other:?}\n{}",
                req.request_id,
                self.describe()
            ),
        }
    }

    /// Publishes `req` and returns what iceoryx2 said: `Ok(n)` subscribers got it, or
    /// `Err(UnableToDeliver)` when the controller's queue stayed full (nothing delivered).
    pub fn try_send(&mut self, req: MotionRequest) -> Result<usize, iceoryx2::port::SendError> {
        let requests = self.requests.get_or_insert_with(|| {
            self.cell
                .publisher::<MotionRequest>(&catalogue::MOTION_REQUESTS)
                .unwrap_or_else(|e| panic!("motion request publisher: {e}"))
        });
        requests.send_copy(req)
    }

    /// Sends `req` and waits until the controller took it up (executing it, or finished with
    /// it) or refused it; panics on a refusal.
    pub fn send_accepted(&mut self, req: MotionRequest) -> ControllerState {
        let id = req.request_id;
        self.send(req);
        let s = self.wait_state("the controller to take up or refuse a request", |s| {
            s.active_request_id == id || s.refused_request_id == id
        });
        if s.refused_request_id == id {
            panic!(
                "request {id} was refused: {:?}\n{}",
                s.refusal.as_str(),
                self.describe()
            );
        }
        s
    }

    /// Sends `req` and waits for its refusal; returns the reason. Panics if it was accepted.
    pub fn send_refused(&mut self, req: MotionRequest) -> String {
        let id = req.request_id;
        self.send(req);
        let s = self.wait_state("the controller to take up or refuse a request", |s| {
            s.active_request_id == id || s.refused_request_id == id || s.completed_request_id == id
        });
        if s.refused_request_id != id {
            panic!(
                "request {id} ({req:?}) was accepted, expected a refusal\n{}",
                self.describe()
            );
        }
        s.refusal.as_str().to_owned()
    }

    /// Starts an approach from the measured TCP `depth_m` down, watching `watched`; waits
    /// until the controller is approaching. Returns the request id.
    pub fn start_approach(&mut self, depth_m: f64, watched: u32) -> u64 {
        let from = self
            .latest
            .expect("a state before an approach")
            .measured_tcp;
        let id = self.next_id();
        self.send_accepted(approach_request(id, offset_z(from, -depth_m), watched));
        self.wait_state("the approach to run", |s| {
            s.active_request_id == id && s.mode == ControllerMode::Approaching as u32
        });
        id
    }

    /// Waits for an abort event matching `pred` and returns it.
    pub fn wait_abort(&mut self, what: &str, pred: impl Fn(&AbortEvent) -> bool) -> AbortEvent {
        self.wait_until(what, |r| r.abort_events.iter().any(&pred));
        *self
            .abort_events
            .iter()
            .find(|a| pred(a))
            .expect("abort present after wait")
    }

    /// Trips sensor `sensor` (reads `near_m`) during approach `id` and checks the abort
    /// path: a proximity abort of that sensor and distance, the quick-stop handed to the arm
    /// bus in the iteration that saw the trip, and a proximity quick-stop at the arm.
    /// Returns the abort, when the trip began and where the quick-stop is in the arm's log
    /// since then.
    pub fn trip_and_expect_abort(
        &mut self,
        sensor: usize,
        near_m: f32,
        id: u64,
    ) -> (AbortEvent, u64, usize) {
        let tripped_ns = monotonic_ns();
        self.sensors[sensor].set_distance(near_m);
        let abort = self.wait_abort("the trip to abort the approach", |a| a.request_id == id);
        assert_eq!(
            AbortCause::from_raw(abort.cause),
            Some(AbortCause::Proximity),
            "{abort:?}"
        );
        assert_eq!(abort.sensor as usize, sensor, "{abort:?}");
        assert!(
            (abort.distance_m - f64::from(near_m)).abs() < 1e-3,
            "{abort:?}"
        );
        assert!(
            abort.stop_sent_ns != 0 && abort.stop_sent_ns >= abort.detected_ns,
            "the quick-stop was not handed to the arm bus in the iteration that noticed the \
             abort: {abort:?}"
        );
        self.wait_until("the quick-stop at the arm", |r| {
            first_quick_stop(r.arm_log_since(tripped_ns)).is_some()
        });
        let (at, reason) = first_quick_stop(self.arm_log_since(tripped_ns)).expect("quick-stop");
        assert_eq!(
            reason,
            drivers::protocol::arm_can::StopReason::ProximityTrip as u8
        );
        (abort, tripped_ns, at)
    }

    /// Pumps until the controller has published `n` more states (iterations went by).
    pub fn wait_iterations(&mut self, n: u64) {
        let from = self.latest.map(|s| s.stamp.seq).unwrap_or(0);
        self.wait_state("controller iterations to go by", |s| {
            s.stamp.seq >= from + n
        });
    }

    /// Index into the arm tap's log from which commands are newer than `t_ns`.
    pub fn arm_log_since(&self, t_ns: u64) -> &[(u64, ArmCommand)] {
        let log = self.arm.bus().log();
        let start = log.partition_point(|(t, _)| *t <= t_ns);
        &log[start..]
    }

    /// Waits for the arm to come to a stop after a quick-stop (Stopped, or a fault at rest).
    pub fn wait_arm_still(&mut self) {
        self.wait_until("the arm to stand still", |r| match r.arm.state() {
            ArmState::Stopped | ArmState::Idle => true,
            ArmState::Fault => r.arm.tcp_speed_m_s() < 1e-9,
            _ => false,
        });
    }
}

/// Position of the first QUICK_STOP in `log`, with its reason byte.
pub fn first_quick_stop(log: &[(u64, ArmCommand)]) -> Option<(usize, u8)> {
    log.iter().enumerate().find_map(|(i, (_, c))| match c {
        ArmCommand::QuickStop { reason, .. } => Some((i, *reason)),
        _ => None,
    })
}

/// Number of setpoints in `log`.
pub fn setpoints_in(log: &[(u64, ArmCommand)]) -> usize {
    log.iter()
        .filter(|(_, c)| matches!(c, ArmCommand::Setpoint { .. }))
        .count()
}

/// Opens a cell bus node, panicking with the instance in the message.
pub fn open_cell(instance: &str, node: &str) -> CellBus {
    CellBus::open(instance, node)
        .unwrap_or_else(|e| panic!("cannot open cell instance {instance:?} as {node:?}: {e}"))
}

/// The standard CAN id of sensor `sensor` in the tests' layout (base 0x180).
pub fn sensor_id(sensor: u8) -> CanId {
    CanId::Standard(0x180 + sensor as u16)
}
