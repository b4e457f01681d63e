//! The `cell-sim` process: the virtual cell's devices around the [`crate::world::World`].
//!
//! | device | protocol | transport |
//! | --- | --- | --- |
//! | arm | `drivers::protocol::arm_can` (streamed setpoints, quick-stop) | CAN (virtual bus or SocketCAN) |
//! | six fingertip proximity sensors | `drivers::protocol::proximity_can` | CAN |
//! | gripper | Modbus RTU, Robotiq-style registers | a pseudo-terminal (serial) |
//! | hand camera | `camera/frames` (`[u8]` + `CameraFrameHeader`) | iceoryx2 shared memory |
//!
//! Each loop tick reads the cell clock, steps the arm emulator (it absorbs the controller's
//! setpoints and reports its pose), moves the world's hand to the arm's pose and the
//! gripper's opening (collisions recorded), closes the jaws on whatever is between the
//! fingers, updates the sensors from the world, and answers capture requests.
//!
//! **Cell time.** The virtual cell may run `time_scale` times faster than the wall clock:
//! the arm and the gripper move in cell time (`cell_ns = wall elapsed × time_scale`), and
//! the controller, started with the same `--time-scale`, plans its motions in cell time
//! too. The protocols' own timing (sensor frame period, Modbus silences, report periods)
//! stays in wall time, so the controller's safety timeouts mean what they say.

mod camera_worker;

use std::time::{Duration, Instant};

use anyhow::Context;
use drivers::can::{AnyCanBus, CanBusSpec};
use drivers::emulator::gripper::{GripperEmulator, GripperEmulatorConfig};
use drivers::emulator::{ArmConfig, ArmEmulator, ProximityCanConfig, ProximityCanNode};
use drivers::protocol::gripper::{GripperSpec, ObjectStatus};
use drivers::protocol::proximity_can::ProximityCanLayout;
use drivers::serial::{PtyLink, PtyPair};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shm_schema::{
    CameraFrameHeader, CaptureRequest, CellBus, Heartbeat, MAX_TRUTH_OBJECTS, Name, ProcessRole,
    Reason, SimTruth, Stamp, TruthObject, TruthState, catalogue,
};

pub use camera_worker::{CameraWorker, FrameJob};

use crate::world::{ObjectState, SceneSpec, World};
use perception::reliability::fuser::{from_shm_pose, to_shm_pose};

/// Heartbeat and truth period (wall).
const PUBLISH_PERIOD: Duration = Duration::from_millis(10);
/// Sensor frame period (wall): the controller counts a sensor silent after 5 ms.
const SENSOR_PERIOD_NS: u64 = 1_000_000;
/// Arm report period (wall).
const ARM_REPORT_PERIOD_WALL_NS: u64 = 1_000_000;
/// The longest stall of a process (wall) the virtual arm's timing checks tolerate.
const TOLERATED_STALL_WALL_NS: u64 = 60_000_000;
/// Jaw opening beyond the grasped width at which the object counts as let go.
const RELEASE_MARGIN_M: f64 = 0.002;

/// How to build the cell.
#[derive(Debug, Clone)]
pub struct CellOptions {
    pub instance: String,
    pub scene: SceneSpec,
    /// Seeds sensor noise and image effects.
    pub seed: u64,
    /// Cell time per wall time, 1–1000.
    pub time_scale: f64,
    pub sensor_bus: String,
    pub arm_bus: String,
    pub camera: perception::Camera,
    /// Gripper model (its stroke must cover the hand's opening).
    pub gripper: GripperSpec,
}

/// The cell clock: wall time since start, scaled.
#[derive(Debug, Clone, Copy)]
struct CellClock {
    start: Instant,
    scale: f64,
}

impl CellClock {
    fn wall_ns(&self) -> u64 {
        self.start.elapsed().as_nanos() as u64
    }

    fn cell_ns(&self) -> u64 {
        (self.start.elapsed().as_nanos() as f64 * self.scale) as u64
    }
}

/// What the cell has done, for logs and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CellStats {
    pub ticks: u64,
    pub captures: u64,
    pub frames_queued: u64,
    pub frames_dropped: u64,
    pub grasps: u64,
    pub releases: u64,
}

/// The running virtual cell.
pub struct VirtualCell {
    world: World,
    clock: CellClock,
    arm: ArmEmulator<AnyCanBus>,
    sensors: Vec<ProximityCanNode<AnyCanBus>>,
    gripper: GripperEmulator<PtyLink>,
    gripper_port: String,
    camera: CameraWorker,
    captures: Subscriber<ipc::Service, CaptureRequest, ()>,
    truth: Publisher<ipc::Service, SimTruth, ()>,
    heartbeat: Publisher<ipc::Service, Heartbeat, ()>,
    _bus: CellBus,
    readings: Vec<f32>,
    grasp_width_m: f64,
    seq: u64,
    last_publish: Option<Instant>,
    frame_seq: u64,
    render_seed: u64,
    stats: CellStats,
}

impl std::fmt::Debug for VirtualCell {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VirtualCell")
            .field("gripper_port", &self.gripper_port)
            .field("stats", &self.stats)
            .finish()
    }
}

fn validate_options(o: &CellOptions) -> anyhow::Result<()> {
    anyhow::ensure!(
        o.time_scale.is_finite() && (1.0..=1000.0).contains(&o.time_scale),
        "time scale {} is outside 1..=1000",
        o.time_scale
    );
    anyhow::ensure!(
        f64::from(o.gripper.stroke_m) + 1e-9 >= o.scene.hand.max_opening_m,
        "the gripper's stroke ({} m) does not cover the hand's opening ({} m)",
        o.gripper.stroke_m,
        o.scene.hand.max_opening_m
    );
    Ok(())
}

/// The emulated arm of a cell whose time runs `scale` times faster than the wall.
///
/// Both of its timing checks tolerate a scheduling stall of [`TOLERATED_STALL_WALL_NS`]
/// (four processes share two cores here), a stall that the time scale stretches: the
/// setpoint watchdog (the controller streams every wall millisecond), and the setpoint jump
/// check, which compares a setpoint with the TCP: after a stall of the controller its
/// generator advances up to four cycles at once (`HardLoop`'s clamp), and the arm's own
/// stalls are followed frame by frame ([`ArmEmulator::step`]) but may end with frames left
/// for the next step. At scale 1 (a real-time cell) the jump check keeps the arm's own
/// 0.25 m; at the demo's 200 a 2.5 ms stall at 500 mm/s already leads by 0.25 m, and faulted
/// the arm several times a run.
fn virtual_arm_config(scale: f64, initial_pose: shm_schema::Pose) -> ArmConfig {
    let defaults = ArmConfig::default();
    let stall_s = TOLERATED_STALL_WALL_NS as f64 * 1e-9 * scale;
    ArmConfig {
        report_period_ns: (ARM_REPORT_PERIOD_WALL_NS as f64 * scale) as u64,
        watchdog_ns: (TOLERATED_STALL_WALL_NS as f64 * scale) as u64,
        max_setpoint_jump_m: defaults
            .max_setpoint_jump_m
            .max(defaults.max_speed_m_s * stall_s),
        initial_pose,
        ..defaults
    }
}

impl VirtualCell {
    /// Builds the world and opens every device on its transport.
    pub fn open(options: CellOptions) -> anyhow::Result<Self> {
        validate_options(&options)?;
        let mut world = World::new(&options.scene, options.seed).context("scene")?;
        world.prepare_textures();
        let bus = CellBus::open(&options.instance, "sim")?;
        let open_can = |spec: &str| -> anyhow::Result<AnyCanBus> {
            let spec = CanBusSpec::parse(spec)?;
            Ok(AnyCanBus::open(&spec, &bus)?)
        };
        let scale = options.time_scale;
        let home = world.hand_pose();
        let arm = ArmEmulator::new(
            open_can(&options.arm_bus)?,
            virtual_arm_config(scale, to_shm_pose(&home)),
        )?;
        let sensor_count = world.hand().sensors.len();
        let layout = ProximityCanLayout {
            count: u8::try_from(sensor_count).context("sensor count")?,
            ..ProximityCanLayout::default()
        };
        let mut sensors = Vec::with_capacity(sensor_count);
        for i in 0..sensor_count {
            sensors.push(ProximityCanNode::new(
                open_can(&options.sensor_bus)?,
                ProximityCanConfig {
                    layout,
                    sensor: i as u8,
                    period_ns: SENSOR_PERIOD_NS,
                },
            )?);
        }
        let pty = PtyPair::open()?;
        let gripper_port = pty.slave_path().to_owned();
        let gripper = GripperEmulator::new(
            pty.into_master(),
            GripperEmulatorConfig {
                spec: options.gripper,
                time_scale: scale,
                ..GripperEmulatorConfig::default()
            },
        )?;
        let camera = CameraWorker::start(&options.instance, options.camera)?;
        Ok(Self {
            readings: vec![f32::INFINITY; sensor_count],
            captures: bus.subscriber(&catalogue::CAPTURE_REQUESTS)?,
            truth: bus.publisher(&catalogue::SIM_TRUTH)?,
            heartbeat: bus.publisher(&catalogue::SIM_HEARTBEAT)?,
            _bus: bus,
            clock: CellClock {
                start: Instant::now(),
                scale,
            },
            arm,
            sensors,
            gripper,
            gripper_port,
            camera,
            grasp_width_m: 0.0,
            seq: 0,
            last_publish: None,
            frame_seq: 0,
            render_seed: options.seed ^ 0x5EED_CA3E,
            stats: CellStats::default(),
            world,
        })
    }

    /// The gripper's serial port (a pty slave) for the controller to open.
    pub fn gripper_port(&self) -> &str {
        &self.gripper_port
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn stats(&self) -> CellStats {
        self.stats
    }

    fn stamp(&mut self) -> Stamp {
        self.seq += 1;
        Stamp {
            tov_ns: shm_schema::time::monotonic_ns(),
            seq: self.seq,
        }
    }

    /// One tick of every device.
    pub fn step(&mut self) -> anyhow::Result<()> {
        self.stats.ticks += 1;
        let cell_ns = self.clock.cell_ns();
        let wall_ns = self.clock.wall_ns();
        self.arm.step(cell_ns)?;
        self.gripper.step(wall_ns)?;
        let hand = from_shm_pose(&self.arm.tcp_pose()).unwrap_or_else(|| self.world.hand_pose());
        let opening = f64::from(self.gripper.opening_m());
        if let Some(c) = self.world.move_hand(&hand, opening) {
            tracing::warn!(
                "collision: {} (hand at {:?} rpy {:?}, opening {:.3} m, depth {:.4} m)",
                c.what,
                c.robot_from_hand.translation.vector.as_slice(),
                c.robot_from_hand.rotation.euler_angles(),
                c.opening_m,
                c.depth_m
            );
        }
        self.update_grasp(opening);
        self.world.sense(&mut self.readings);
        for (node, d) in self.sensors.iter_mut().zip(&self.readings) {
            node.set_distance(*d);
            node.step(wall_ns)?;
        }
        while let Some(req) = self.captures.receive()? {
            let req = *req;
            self.capture(&req);
        }
        if self
            .last_publish
            .is_none_or(|t| t.elapsed() >= PUBLISH_PERIOD)
        {
            self.last_publish = Some(Instant::now());
            self.publish(cell_ns)?;
        }
        Ok(())
    }

    /// Runs until `stop` is set, ticking about every 200 µs.
    pub fn run(&mut self, stop: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            self.step()?;
            std::thread::sleep(Duration::from_micros(200));
        }
        Ok(())
    }

    /// Jaws and world: the gripper stops on what is between the fingers; stopped on it
    /// while closing, it holds it; opened past it, it lets go.
    fn update_grasp(&mut self, opening: f64) {
        match self.world.grasped() {
            None => {
                let between = self.world.object_between_fingers();
                self.gripper
                    .set_object_width(between.map(|(_, w)| w as f32));
                if let Some((object, width)) = between
                    && self.gripper.object_status() == ObjectStatus::ContactClosing
                    && self.world.grasp(object).is_ok()
                {
                    self.grasp_width_m = width;
                    self.stats.grasps += 1;
                }
            }
            Some(_) => {
                if opening > self.grasp_width_m + RELEASE_MARGIN_M {
                    self.gripper.set_object_width(None);
                    if let Some(r) = self.world.release() {
                        self.stats.releases += 1;
                        tracing::info!(
                            "{} released: {:?} on {:?} at {:?} after a {:.3} m drop",
                            r.name,
                            r.state,
                            r.support,
                            r.robot_from_object.translation.vector.as_slice(),
                            r.drop_m
                        );
                    }
                }
            }
        }
    }

    fn capture(&mut self, req: &CaptureRequest) {
        self.stats.captures += 1;
        let frames = req.frames.clamp(1, CaptureRequest::MAX_FRAMES);
        let zoom = if req.zoom.is_finite() {
            req.zoom.clamp(1.0, 4.0)
        } else {
            1.0
        };
        let robot_from_camera = self.world.robot_from_camera();
        for index in 0..frames {
            let mut scene = self.world.camera_scene(&robot_from_camera);
            self.render_seed = self
                .render_seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            scene.seed = self.render_seed;
            self.frame_seq += 1;
            let header = CameraFrameHeader {
                stamp: Stamp {
                    tov_ns: shm_schema::time::monotonic_ns(),
                    seq: self.frame_seq,
                },
                exposure_s: 0.01,
                zoom,
                robot_from_camera: to_shm_pose(&robot_from_camera),
                capture_id: req.capture_id,
                frame_index: index,
                frames_in_capture: frames,
                ..CameraFrameHeader::default()
            };
            if self.camera.submit(FrameJob { scene, header }) {
                self.stats.frames_queued += 1;
            } else {
                self.stats.frames_dropped += 1;
            }
        }
    }

    fn publish(&mut self, cell_ns: u64) -> anyhow::Result<()> {
        let stamp = self.stamp();
        self.heartbeat.send_copy(Heartbeat {
            stamp,
            role: ProcessRole::Sim as u32,
            pid: std::process::id(),
            schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
        })?;
        let mut truth = SimTruth {
            stamp,
            cell_time_ns: cell_ns,
            time_scale: self.clock.scale,
            robot_from_hand: to_shm_pose(&self.world.hand_pose()),
            jaw_opening_m: self.world.opening_m(),
            collisions: self.world.collisions().len() as u32,
            ..SimTruth::default()
        };
        if let Some(c) = self.world.collisions().first() {
            truth.first_collision = Reason::truncated(&c.what);
        }
        let objects = self.world.objects();
        truth.objects_len = objects.len().min(MAX_TRUTH_OBJECTS) as u32;
        for (slot, o) in truth.objects.iter_mut().zip(objects) {
            let (state, container) = match &o.state {
                ObjectState::OnTable => (TruthState::OnTable, ""),
                ObjectState::Elsewhere => (TruthState::Elsewhere, ""),
                ObjectState::Grasped => (TruthState::Grasped, ""),
                ObjectState::InContainer(c) => (TruthState::InContainer, c.as_str()),
            };
            *slot = TruthObject {
                name: Name::truncated(&o.name),
                state: state as u32,
                reserved: 0,
                container: Name::truncated(container),
                robot_from_object: to_shm_pose(&o.robot_from_object),
            };
        }
        self.truth.send_copy(truth)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_virtual_arm_tolerates_the_same_wall_stall_at_every_time_scale() {
        let real_time = virtual_arm_config(1.0, shm_schema::Pose::IDENTITY);
        assert_eq!(
            real_time.max_setpoint_jump_m,
            ArmConfig::default().max_setpoint_jump_m
        );
        assert_eq!(real_time.watchdog_ns, TOLERATED_STALL_WALL_NS);
        let demo = virtual_arm_config(200.0, shm_schema::Pose::IDENTITY);
        assert_eq!(demo.watchdog_ns, 200 * TOLERATED_STALL_WALL_NS);
        // A stall of the tolerated length at 500 mm/s leads the TCP by this much.
        let lead_m = 0.5 * TOLERATED_STALL_WALL_NS as f64 * 1e-9 * 200.0;
        assert!(
            demo.max_setpoint_jump_m >= lead_m,
            "{}",
            demo.max_setpoint_jump_m
        );
    }
}
