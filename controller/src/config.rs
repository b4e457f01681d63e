//! The controller's configuration: a typed, defaulted struct tree loaded from TOML.
//!
//! Files say their units in field names (`_mm`, `_ms`, `_deg`); [`ControllerConfig::resolve`]
//! validates every field and converts to SI in [`Resolved`], which is all the loop sees.
//! Unknown fields are errors, so a typo never silently falls back to a default.

use drivers::protocol::gripper::{GripperConfig, GripperSpec};
use serde::Deserialize;
use std::path::Path;

/// Why a configuration was refused; names the field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("invalid value for {field}: {reason}")]
    Invalid { field: &'static str, reason: String },
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

/// How the loop spends the time between iterations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum WaitStrategy {
    /// Busy-poll the sensor buses until the next deadline, so a trip is acted on within
    /// microseconds instead of at the next iteration. Costs one core (pin it with `cpu`).
    #[default]
    SpinPoll,
    /// Sleep to the absolute deadline (`clock_nanosleep`); a trip waits for the next iteration.
    Sleep,
}

/// How the proximity sensors are connected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SensorTransport {
    #[default]
    Can,
    Serial,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopSection {
    pub rate_hz: f64,
    pub wait: WaitStrategy,
    /// Pin the loop thread to this CPU.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (1–99); 0 leaves the default scheduler.
    pub realtime_priority: i32,
    pub lock_memory: bool,
    /// With `wait = "spin-poll"`: the fraction of the time the loop stays on its CPU. The
    /// wait alternates busy-polling with naps of `nap_us`; the share counts the time a nap
    /// really took, which is longer than asked. A trip that lands in a nap waits for it to
    /// end. Unset (the default): [`auto_spin_fraction`] of the kernel's RT throttling.
    pub spin_fraction: Option<f64>,
    /// Length of one nap between spin slices.
    pub nap_us: f64,
}

/// The spin-poll share of the CPU when the configuration leaves it unset, given the kernel's
/// RT throttling share (`None`: throttling off).
///
/// - Throttling on (`kernel.sched_rt_runtime_us` ≥ 0, 95 % by default): 0.8, well under the
///   limit. The kernel still lends the CPU to starved normal tasks for up to 50 ms at a time
///   (its fair server), which is what decides this setting's tail; a hard loop wants
///   throttling off.
/// - Throttling off: 0.99. The 1 % left lets the kernel's per-CPU threads on the loop's CPU
///   run. Not more: on a kernel without preemption (`preempt=none`, as on the VM the figures
///   come from) every nap hands the CPU to a task that may sit in a kernel path for
///   milliseconds before the loop can have it back, so fewer naps mean a shorter tail.
pub fn auto_spin_fraction(rt_throttling_share: Option<f64>) -> f64 {
    match rt_throttling_share {
        Some(_) => 0.8,
        None => 0.99,
    }
}

impl Default for LoopSection {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            wait: WaitStrategy::SpinPoll,
            cpu: None,
            realtime_priority: 80,
            lock_memory: true,
            spin_fraction: None,
            nap_us: 10.0,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BusSection {
    /// iceoryx2 cell instance (service name prefix).
    pub instance: String,
    /// CAN bus of the proximity sensors: `virtual:<name>` or a SocketCAN interface.
    pub sensor_bus: String,
    /// CAN bus of the arm (may equal `sensor_bus`).
    pub arm_bus: String,
}

impl Default for BusSection {
    fn default() -> Self {
        Self {
            instance: "default".into(),
            sensor_bus: "virtual:sensors".into(),
            arm_bus: "virtual:arm".into(),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorSection {
    pub transport: SensorTransport,
    pub count: u8,
    pub can_base_id: u16,
    pub serial_port: String,
    pub serial_baud: u32,
    /// A sensor silent for longer than this counts as tripped.
    pub timeout_ms: f64,
    /// Frames in a row whose sample counter did not advance (the previous frame's value
    /// again, or an older one) after which the sensor counts as frozen: a watched sensor
    /// aborts an approach (`AbortCause::SensorFrozen`) and an approach watching it is refused
    /// until its counter advances again. Such frames are never used as readings. 1–100.
    pub max_repeated_counter: u8,
}

impl Default for SensorSection {
    fn default() -> Self {
        Self {
            transport: SensorTransport::Can,
            count: 4,
            can_base_id: 0x180,
            serial_port: String::new(),
            serial_baud: 921_600,
            timeout_ms: 5.0,
            max_repeated_counter: 3,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmSection {
    pub can_base_id: u16,
    /// No status or feedback for this long while moving: fault and stop. It also bounds,
    /// capped at [`MAX_ACK_WINDOW_PERIODS`] loop periods, how far behind the newest setpoint
    /// the one the arm reports applied (`applied_seq`) may be, in send time and in as many
    /// periods' worth of setpoints (a lag counts only beyond both): past it, fault and stop
    /// (`ArmFaultCause::SetpointsNotApplied`).
    pub feedback_timeout_ms: f64,
    /// While moving, the arm's measured TCP farther than this from the path of the
    /// setpoints sent in the `following_window_ms` up to the one it reports applied: fault
    /// and stop (`ArmFaultCause::FollowingError`). Cell-space millimetres; the time scale
    /// does not enter (the path ends at the arm's own acknowledgement, not at the newest
    /// setpoint). 0.1–2600. The default, 100 mm, is about five times what the virtual arm
    /// lags at 500 mm/s (21 mm in real time, its braking-limited tracking; 2 mm in the demo
    /// at 200x): a gross fault (stuck, collided, lying feedback), not a tracking tolerance.
    pub max_following_error_mm: f64,
    /// How far back (send time, wall) from the setpoint the arm reports applied the path it
    /// may be on reaches: the time it may take to catch up with a setpoint that jumped (the
    /// loop's generator advances up to four periods at once after a stall). As for the
    /// acknowledgement, a setpoint is out of the window only when it is both older and more
    /// periods' worth of setpoints back. Capped at [`MAX_ACK_WINDOW_PERIODS`] loop periods.
    pub following_window_ms: f64,
}

impl Default for ArmSection {
    fn default() -> Self {
        Self {
            can_base_id: 0x080,
            feedback_timeout_ms: 50.0,
            max_following_error_mm: 100.0,
            following_window_ms: 20.0,
        }
    }
}

/// The acknowledgement window is at most this many loop periods: the setpoint sequence
/// number on the wire wraps at 64 (`drivers::protocol::pack::SEQ_MODULO`), and an arm whose
/// `applied_seq` froze shows a lag of up to 64 periods only.
pub const MAX_ACK_WINDOW_PERIODS: u64 = 56;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsSection {
    pub max_speed_mm_s: f64,
    pub max_accel_mm_s2: f64,
    pub max_approach_speed_mm_s: f64,
    pub max_angular_speed_deg_s: f64,
    /// Deceleration the controller plans with when it stops a motion itself.
    pub stop_decel_mm_s2: f64,
    pub workspace_min_mm: [f64; 3],
    pub workspace_max_mm: [f64; 3],
    /// Largest trip distance an approach may ask for (the sensors' range).
    pub max_trip_distance_mm: f64,
}

impl Default for LimitsSection {
    fn default() -> Self {
        Self {
            max_speed_mm_s: 500.0,
            max_accel_mm_s2: 2000.0,
            max_approach_speed_mm_s: 50.0,
            max_angular_speed_deg_s: 90.0,
            stop_decel_mm_s2: 5000.0,
            workspace_min_mm: [-900.0, -900.0, -50.0],
            workspace_max_mm: [900.0, 900.0, 1000.0],
            max_trip_distance_mm: 100.0,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetySection {
    pub supervisor_heartbeat_timeout_ms: f64,
    /// A motion request whose stamp is older than this when the loop reads it is refused
    /// (`RefusalCode::Stale`): the supervisor asked too long ago. Stop requests are exempt.
    pub max_request_age_ms: f64,
}

impl Default for SafetySection {
    fn default() -> Self {
        Self {
            supervisor_heartbeat_timeout_ms: 100.0,
            max_request_age_ms: 100.0,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionSection {
    /// Cell time per wall time of the motion generator: each iteration advances the motion
    /// by `period × time_scale` of cell time, so a virtual cell runs this many times faster
    /// than real time while every motion keeps its profile in cell time. Safety timeouts stay
    /// in wall time. 1 to 1000; above 1 only when both CAN buses are `virtual:` buses.
    pub time_scale: f64,
}

impl Default for MotionSection {
    fn default() -> Self {
        Self { time_scale: 1.0 }
    }
}

/// Gripper model: the ranges that map SI to the wire's bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum GripperModel {
    /// 85 mm stroke, 20–150 mm/s, 20–235 N.
    #[default]
    #[serde(rename = "2f-85")]
    TwoF85,
    /// 140 mm stroke, 30–250 mm/s, 10–125 N.
    #[serde(rename = "2f-140")]
    TwoF140,
}

impl GripperModel {
    pub fn spec(self) -> GripperSpec {
        match self {
            Self::TwoF85 => GripperSpec::TWO_F_85,
            Self::TwoF140 => GripperSpec::TWO_F_140,
        }
    }
}

/// The Robotiq-style Modbus RTU gripper on a serial line (`serial_port = ""`: none).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GripperSection {
    /// Serial device of the gripper, e.g. `/dev/ttyUSB1`; empty = no gripper.
    pub serial_port: String,
    pub baud: u32,
    /// Modbus unit address, 1–247.
    pub unit: u8,
    pub model: GripperModel,
    /// How long to wait for a response before resending a request.
    pub response_timeout_ms: f64,
    /// Resends of an unanswered request before the gripper counts as not answering.
    pub retries: u8,
    /// Period of the status reads.
    pub status_period_ms: f64,
    /// Activation (at start, and after a Reset of a gripper fault) must complete within this.
    pub activation_timeout_ms: f64,
    /// A Gripper request's jaws must stop within this.
    pub move_timeout_ms: f64,
    /// Jaw speed of a Gripper request that asks for 0.
    pub default_speed_mm_s: f64,
    /// Grip force of a Gripper request that asks for 0.
    pub default_force_n: f64,
}

impl Default for GripperSection {
    fn default() -> Self {
        let d = GripperConfig::default();
        Self {
            serial_port: String::new(),
            baud: d.baud,
            unit: d.unit,
            model: GripperModel::TwoF85,
            response_timeout_ms: d.response_timeout_ns as f64 / 1e6,
            retries: d.retries,
            status_period_ms: d.status_period_ns as f64 / 1e6,
            activation_timeout_ms: 10_000.0,
            move_timeout_ms: 10_000.0,
            default_speed_mm_s: 50.0,
            default_force_n: 50.0,
        }
    }
}

/// The file as written.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    #[serde(rename = "loop")]
    pub loop_: LoopSection,
    pub bus: BusSection,
    pub sensors: SensorSection,
    pub arm: ArmSection,
    pub limits: LimitsSection,
    pub safety: SafetySection,
    pub motion: MotionSection,
    pub gripper: GripperSection,
}

/// Validated gripper settings (SI).
#[derive(Debug, Clone)]
pub struct GripperResolved {
    pub serial_port: String,
    /// What the driver needs: unit, baud, ranges, response timeout, retries, status period.
    pub driver: GripperConfig,
    pub activation_timeout_ns: u64,
    pub move_timeout_ns: u64,
    pub default_speed_m_s: f64,
    pub default_force_n: f64,
}

/// Validated, SI configuration.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub period_ns: u64,
    pub wait: WaitStrategy,
    pub cpu: Option<usize>,
    pub realtime_priority: i32,
    pub lock_memory: bool,
    /// Spin-poll wait: the share of the time on the CPU (1.0: spin only) and the nap asked
    /// for between spin stretches (0 with `spin_fraction = 1.0`); see
    /// [`crate::hard_loop::SpinNap`].
    pub spin_fraction: f64,
    pub nap_ns: u64,
    /// The kernel's RT throttling share when the configuration was resolved (`None`: off).
    pub rt_throttling_share: Option<f64>,
    pub instance: String,
    pub sensor_bus: String,
    pub arm_bus: String,
    pub sensor_transport: SensorTransport,
    pub sensor_count: u8,
    pub sensor_can_base_id: u16,
    pub serial_port: String,
    pub serial_baud: u32,
    pub sensor_timeout_ns: u64,
    /// `sensors.max_repeated_counter`.
    pub sensor_max_repeated_counter: u8,
    pub arm_can_base_id: u16,
    pub arm_feedback_timeout_ns: u64,
    /// `arm.max_following_error_mm` in metres.
    pub arm_max_following_error_m: f64,
    /// `arm.following_window_ms`, capped at [`MAX_ACK_WINDOW_PERIODS`] periods.
    pub arm_following_window_ns: u64,
    /// How long before the newest setpoint the one the arm reports applied may have been
    /// sent: `arm.feedback_timeout_ms`, capped at [`MAX_ACK_WINDOW_PERIODS`] periods.
    pub arm_ack_window_ns: u64,
    pub max_speed_m_s: f64,
    pub max_accel_m_s2: f64,
    pub max_approach_speed_m_s: f64,
    pub max_angular_speed_rad_s: f64,
    pub stop_decel_m_s2: f64,
    pub workspace_min_m: [f64; 3],
    pub workspace_max_m: [f64; 3],
    pub max_trip_distance_m: f64,
    pub heartbeat_timeout_ns: u64,
    /// `safety.max_request_age_ms`.
    pub max_request_age_ns: u64,
    /// Cell time per wall time of the motion generator (1 on a real cell).
    pub time_scale: f64,
    /// `None`: no gripper configured.
    pub gripper: Option<GripperResolved>,
}

/// Whether a bus name is a shared-memory virtual bus (`virtual:<name>`).
pub fn is_virtual_bus(name: &str) -> bool {
    name.starts_with("virtual:")
}

fn positive(field: &'static str, v: f64, max: f64) -> Result<f64, ConfigError> {
    if !v.is_finite() || v <= 0.0 || v > max {
        return Err(invalid(field, format!("{v} is not in (0, {max}]")));
    }
    Ok(v)
}

fn ms_to_ns(field: &'static str, ms: f64) -> Result<u64, ConfigError> {
    Ok((positive(field, ms, 60_000.0)? * 1e6).round() as u64)
}

impl ControllerConfig {
    /// Reads and parses a TOML file (not yet validated: see [`Self::resolve`]).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        if text.len() > 1 << 20 {
            return Err(ConfigError::Parse {
                path: origin.into(),
                message: "file larger than 1 MiB".into(),
            });
        }
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.into(),
            message: e.to_string(),
        })
    }

    /// Validates every field and converts to SI.
    pub fn resolve(&self) -> Result<Resolved, ConfigError> {
        let rate = positive("loop.rate_hz", self.loop_.rate_hz, 20_000.0)?;
        if rate < 10.0 {
            return Err(invalid(
                "loop.rate_hz",
                "below 10 Hz the sensor-abort path is too slow",
            ));
        }
        let rt_throttling_share = crate::rt::rt_throttling_share();
        let spin_fraction = self
            .loop_
            .spin_fraction
            .unwrap_or_else(|| auto_spin_fraction(rt_throttling_share));
        if !(0.0..=1.0).contains(&spin_fraction) {
            return Err(invalid(
                "loop.spin_fraction",
                format!("{spin_fraction} is not in [0, 1]"),
            ));
        }
        let nap_us = self.loop_.nap_us;
        if !nap_us.is_finite() || !(1.0..=1000.0).contains(&nap_us) {
            return Err(invalid(
                "loop.nap_us",
                format!("{nap_us} is not in [1, 1000] µs"),
            ));
        }
        let nap_ns = (nap_us * 1e3).round() as u64;
        if !(0..=99).contains(&self.loop_.realtime_priority) {
            return Err(invalid("loop.realtime_priority", "must be 0 (off) or 1–99"));
        }
        if let Some(cpu) = self.loop_.cpu
            && cpu >= 1024
        {
            return Err(invalid("loop.cpu", format!("{cpu} is not a CPU index")));
        }
        let s = &self.sensors;
        if s.count == 0 || s.count as usize > shm_schema::MAX_SENSORS {
            return Err(invalid(
                "sensors.count",
                format!("{} is not in 1..={}", s.count, shm_schema::MAX_SENSORS),
            ));
        }
        if s.can_base_id as u32 + s.count as u32 > 0x800 {
            return Err(invalid(
                "sensors.can_base_id",
                "sensor ids leave the 11-bit range",
            ));
        }
        if s.transport == SensorTransport::Serial && s.serial_port.is_empty() {
            return Err(invalid(
                "sensors.serial_port",
                "required when transport = \"serial\"",
            ));
        }
        if !(1..=100).contains(&s.max_repeated_counter) {
            return Err(invalid(
                "sensors.max_repeated_counter",
                format!("{} is not in 1..=100 frames", s.max_repeated_counter),
            ));
        }
        if self.arm.can_base_id > 0x7DD {
            return Err(invalid("arm.can_base_id", "arm ids leave the 11-bit range"));
        }
        let l = &self.limits;
        let mm = 1e-3;
        let mut workspace_min_m = [0.0; 3];
        let mut workspace_max_m = [0.0; 3];
        for i in 0..3 {
            let (lo, hi) = (l.workspace_min_mm[i], l.workspace_max_mm[i]);
            if !lo.is_finite()
                || !hi.is_finite()
                || lo >= hi
                || lo.abs() > 2600.0
                || hi.abs() > 2600.0
            {
                return Err(invalid(
                    "limits.workspace_min_mm/workspace_max_mm",
                    format!("axis {i}: [{lo}, {hi}] is not a finite interval within ±2600 mm"),
                ));
            }
            workspace_min_m[i] = lo * mm;
            workspace_max_m[i] = hi * mm;
        }
        let max_speed = positive("limits.max_speed_mm_s", l.max_speed_mm_s, 5000.0)?;
        let approach = positive(
            "limits.max_approach_speed_mm_s",
            l.max_approach_speed_mm_s,
            max_speed,
        )?;
        let accel = positive("limits.max_accel_mm_s2", l.max_accel_mm_s2, 50_000.0)?;
        let stop = positive("limits.stop_decel_mm_s2", l.stop_decel_mm_s2, 100_000.0)?;
        if stop < accel {
            return Err(invalid(
                "limits.stop_decel_mm_s2",
                "must be at least limits.max_accel_mm_s2 (a stop may not brake softer than a move)",
            ));
        }
        for name in [&self.bus.sensor_bus, &self.bus.arm_bus] {
            if name.is_empty() || name.len() > 64 {
                return Err(invalid(
                    "bus.sensor_bus/arm_bus",
                    format!("{name:?} is not a bus name"),
                ));
            }
        }
        let time_scale = self.motion.time_scale;
        if !time_scale.is_finite() || !(1.0..=1000.0).contains(&time_scale) {
            return Err(invalid(
                "motion.time_scale",
                format!("{time_scale} is not in [1, 1000]"),
            ));
        }
        if time_scale > 1.0 {
            let virtual_sensors =
                s.transport == SensorTransport::Can && is_virtual_bus(&self.bus.sensor_bus);
            if !virtual_sensors || !is_virtual_bus(&self.bus.arm_bus) {
                return Err(invalid(
                    "motion.time_scale",
                    format!(
                        "{time_scale} > 1 runs motions faster than real time: allowed only on a \
                         virtual cell (bus.sensor_bus and bus.arm_bus both `virtual:...`, CAN \
                         sensors); sensor bus {:?} ({:?}), arm bus {:?}",
                        self.bus.sensor_bus, s.transport, self.bus.arm_bus
                    ),
                ));
            }
        }
        let gripper = self.gripper.resolve()?;
        let period_ns = (1e9 / rate).round() as u64;
        let arm_feedback_timeout_ns =
            ms_to_ns("arm.feedback_timeout_ms", self.arm.feedback_timeout_ms)?;
        let following_error_mm = self.arm.max_following_error_mm;
        if !following_error_mm.is_finite() || !(0.1..=2600.0).contains(&following_error_mm) {
            return Err(invalid(
                "arm.max_following_error_mm",
                format!("{following_error_mm} is not in [0.1, 2600] mm"),
            ));
        }
        Ok(Resolved {
            period_ns,
            wait: self.loop_.wait,
            cpu: self.loop_.cpu,
            realtime_priority: self.loop_.realtime_priority,
            lock_memory: self.loop_.lock_memory,
            nap_ns: if spin_fraction >= 1.0 { 0 } else { nap_ns },
            spin_fraction,
            rt_throttling_share,
            instance: self.bus.instance.clone(),
            sensor_bus: self.bus.sensor_bus.clone(),
            arm_bus: self.bus.arm_bus.clone(),
            sensor_transport: s.transport,
            sensor_count: s.count,
            sensor_can_base_id: s.can_base_id,
            serial_port: s.serial_port.clone(),
            serial_baud: s.serial_baud,
            sensor_timeout_ns: ms_to_ns("sensors.timeout_ms", s.timeout_ms)?,
            sensor_max_repeated_counter: s.max_repeated_counter,
            arm_can_base_id: self.arm.can_base_id,
            arm_feedback_timeout_ns,
            arm_max_following_error_m: following_error_mm * mm,
            arm_following_window_ns: ms_to_ns(
                "arm.following_window_ms",
                self.arm.following_window_ms,
            )?
            .min(MAX_ACK_WINDOW_PERIODS * period_ns),
            arm_ack_window_ns: arm_feedback_timeout_ns.min(MAX_ACK_WINDOW_PERIODS * period_ns),
            max_speed_m_s: max_speed * mm,
            max_accel_m_s2: accel * mm,
            max_approach_speed_m_s: approach * mm,
            max_angular_speed_rad_s: positive(
                "limits.max_angular_speed_deg_s",
                l.max_angular_speed_deg_s,
                720.0,
            )?
            .to_radians(),
            stop_decel_m_s2: stop * mm,
            workspace_min_m,
            workspace_max_m,
            max_trip_distance_m: positive(
                "limits.max_trip_distance_mm",
                l.max_trip_distance_mm,
                6000.0,
            )? * mm,
            heartbeat_timeout_ns: ms_to_ns(
                "safety.supervisor_heartbeat_timeout_ms",
                self.safety.supervisor_heartbeat_timeout_ms,
            )?,
            max_request_age_ns: ms_to_ns(
                "safety.max_request_age_ms",
                self.safety.max_request_age_ms,
            )?,
            time_scale,
            gripper,
        })
    }
}

impl GripperSection {
    /// `None` when no serial port is configured.
    pub fn resolve(&self) -> Result<Option<GripperResolved>, ConfigError> {
        if self.serial_port.is_empty() {
            return Ok(None);
        }
        if self.serial_port.len() > 256 || self.serial_port.contains('\0') {
            return Err(invalid(
                "gripper.serial_port",
                format!("{:?} is not a device path", self.serial_port),
            ));
        }
        if !(1_200..=4_000_000).contains(&self.baud) {
            return Err(invalid(
                "gripper.baud",
                format!("{} is not in 1200..=4000000", self.baud),
            ));
        }
        if !(1..=247).contains(&self.unit) {
            return Err(invalid(
                "gripper.unit",
                format!("{} is not a Modbus unit address (1..=247)", self.unit),
            ));
        }
        if self.retries > 10 {
            return Err(invalid(
                "gripper.retries",
                format!("{} is not in 0..=10", self.retries),
            ));
        }
        let spec = self.model.spec();
        let response_timeout_ns =
            ms_to_ns("gripper.response_timeout_ms", self.response_timeout_ms)?;
        let status_period_ns = ms_to_ns("gripper.status_period_ms", self.status_period_ms)?;
        let speed = self.default_speed_mm_s;
        let (lo, hi) = (
            f64::from(spec.min_speed_m_s) * 1e3,
            f64::from(spec.max_speed_m_s) * 1e3,
        );
        if !speed.is_finite() || speed < lo - 1e-9 || speed > hi + 1e-9 {
            return Err(invalid(
                "gripper.default_speed_mm_s",
                format!("{speed} is outside the model's {lo:.0}–{hi:.0} mm/s"),
            ));
        }
        let force = self.default_force_n;
        let (lo, hi) = (f64::from(spec.min_force_n), f64::from(spec.max_force_n));
        if !force.is_finite() || force < lo || force > hi {
            return Err(invalid(
                "gripper.default_force_n",
                format!("{force} is outside the model's {lo:.0}–{hi:.0} N"),
            ));
        }
        Ok(Some(GripperResolved {
            serial_port: self.serial_port.clone(),
            driver: GripperConfig {
                unit: self.unit,
                baud: self.baud,
                spec,
                response_timeout_ns,
                retries: self.retries,
                status_period_ns,
            },
            activation_timeout_ns: ms_to_ns(
                "gripper.activation_timeout_ms",
                self.activation_timeout_ms,
            )?,
            move_timeout_ns: ms_to_ns("gripper.move_timeout_ms", self.move_timeout_ms)?,
            default_speed_m_s: (speed * 1e-3)
                .clamp(f64::from(spec.min_speed_m_s), f64::from(spec.max_speed_m_s)),
            default_force_n: force,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unset_spin_fraction_follows_rt_throttling() {
        assert!(auto_spin_fraction(Some(0.95)) < 0.95);
        assert!(auto_spin_fraction(None) > auto_spin_fraction(Some(0.95)));
        let r = ControllerConfig::default().resolve().unwrap();
        assert_eq!(r.spin_fraction, auto_spin_fraction(r.rt_throttling_share));
        let c = ControllerConfig::parse("[loop]\nspin_fraction = 0.5\n", "t").unwrap();
        assert_eq!(c.resolve().unwrap().spin_fraction, 0.5);
        assert!(resolve_err("[loop]\nspin_fraction = 1.5\n").contains("loop.spin_fraction"));
    }

    #[test]
    fn defaults_resolve() {
        let r = ControllerConfig::default().resolve().unwrap();
        assert_eq!(r.period_ns, 1_000_000);
        assert!((r.max_speed_m_s - 0.5).abs() < 1e-12);
    }

    #[test]
    fn unknown_fields_are_errors() {
        let err = ControllerConfig::parse("[loop]\nrate_hzz = 500\n", "t.toml").unwrap_err();
        assert!(err.to_string().contains("rate_hzz"), "{err}");
    }

    #[test]
    fn bad_values_name_their_field() {
        let c = ControllerConfig::parse("[loop]\nrate_hz = -3\n", "t").unwrap();
        assert!(
            c.resolve()
                .unwrap_err()
                .to_string()
                .contains("loop.rate_hz")
        );
        let c = ControllerConfig::parse("[sensors]\ncount = 9\n", "t").unwrap();
        assert!(
            c.resolve()
                .unwrap_err()
                .to_string()
                .contains("sensors.count")
        );
        let c = ControllerConfig::parse(
            "[limits]\nworkspace_min_mm = [0, 0, 0]\nworkspace_max_mm = [0, 1, 1]\n",
            "t",
        )
        .unwrap();
        assert!(c.resolve().unwrap_err().to_string().contains("workspace"));
        let c = ControllerConfig::parse("[sensors]\ntransport = \"serial\"\n", "t").unwrap();
        assert!(c.resolve().unwrap_err().to_string().contains("serial_port"));
        let c = ControllerConfig::parse("[limits]\nmax_speed_mm_s = nan\n", "t").unwrap();
        assert!(c.resolve().is_err());
    }

    fn resolve_err(text: &str) -> String {
        ControllerConfig::parse(text, "t")
            .unwrap()
            .resolve()
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn plausibility_settings_resolve_and_errors_name_the_field() {
        let r = ControllerConfig::default().resolve().unwrap();
        assert_eq!(r.sensor_max_repeated_counter, 3);
        assert!((r.arm_max_following_error_m - 0.1).abs() < 1e-12);
        // 50 ms of feedback timeout at 1 kHz: under the 56-period cap.
        assert_eq!(r.arm_ack_window_ns, 50_000_000);
        assert_eq!(r.arm_following_window_ns, 20_000_000);
        let c = ControllerConfig::parse(
            "[loop]\nrate_hz = 2000\n[arm]\nfeedback_timeout_ms = 1000\nmax_following_error_mm = 12.5\n",
            "t",
        )
        .unwrap();
        let r = c.resolve().unwrap();
        assert_eq!(r.arm_ack_window_ns, MAX_ACK_WINDOW_PERIODS * 500_000);
        assert_eq!(r.arm_following_window_ns, 20_000_000);
        assert!((r.arm_max_following_error_m - 0.0125).abs() < 1e-12);
        for (text, field) in [
            (
                "[sensors]\nmax_repeated_counter = 0\n",
                "sensors.max_repeated_counter",
            ),
            (
                "[sensors]\nmax_repeated_counter = 101\n",
                "sensors.max_repeated_counter",
            ),
            (
                "[arm]\nmax_following_error_mm = 0\n",
                "arm.max_following_error_mm",
            ),
            (
                "[arm]\nmax_following_error_mm = nan\n",
                "arm.max_following_error_mm",
            ),
            (
                "[arm]\nmax_following_error_mm = 3000\n",
                "arm.max_following_error_mm",
            ),
            (
                "[arm]\nfollowing_window_ms = 0\n",
                "arm.following_window_ms",
            ),
        ] {
            let err = resolve_err(text);
            assert!(err.contains(field), "{text}: {err}");
        }
    }

    #[test]
    fn time_scale_is_bounded_and_refused_on_a_real_bus() {
        let r = ControllerConfig::default().resolve().unwrap();
        assert_eq!(r.time_scale, 1.0);
        // The defaults are virtual buses: a scaled virtual cell is fine.
        let c = ControllerConfig::parse("[motion]\ntime_scale = 20\n", "t").unwrap();
        assert_eq!(c.resolve().unwrap().time_scale, 20.0);
        for bad in ["0.5", "1001", "nan", "inf", "-3"] {
            let err = resolve_err(&format!("[motion]\ntime_scale = {bad}\n"));
            assert!(err.contains("motion.time_scale"), "{bad}: {err}");
        }
        // A real arm, a real sensor bus, or serial sensors: never scaled.
        for bus in [
            "[bus]\narm_bus = \"can0\"\n",
            "[bus]\nsensor_bus = \"vcan0\"\n",
            "[sensors]\ntransport = \"serial\"\nserial_port = \"/dev/ttyUSB0\"\n",
        ] {
            let err = resolve_err(&format!("{bus}[motion]\ntime_scale = 2\n"));
            assert!(
                err.contains("motion.time_scale") && err.contains("virtual"),
                "{bus}: {err}"
            );
            // Unscaled, the same buses are fine.
            assert!(ControllerConfig::parse(bus, "t").unwrap().resolve().is_ok());
        }
        let err = ControllerConfig::parse("[motion]\ntime_scal = 2\n", "t").unwrap_err();
        assert!(err.to_string().contains("time_scal"), "{err}");
    }

    #[test]
    fn gripper_section_resolves_and_errors_name_the_field() {
        assert!(
            ControllerConfig::default()
                .resolve()
                .unwrap()
                .gripper
                .is_none()
        );
        let c = ControllerConfig::parse(
            "[gripper]\nserial_port = \"/dev/ttyUSB1\"\nunit = 3\nmodel = \"2f-140\"\nmove_timeout_ms = 4000\n",
            "t",
        )
        .unwrap();
        let g = c.resolve().unwrap().gripper.unwrap();
        assert_eq!(g.serial_port, "/dev/ttyUSB1");
        assert_eq!(g.driver.unit, 3);
        assert_eq!(g.driver.spec, GripperSpec::TWO_F_140);
        assert_eq!(g.move_timeout_ns, 4_000_000_000);
        assert_eq!(g.driver.response_timeout_ns, 50_000_000);
        // Errors only count with a port: an empty port is "no gripper".
        assert!(
            ControllerConfig::parse("[gripper]\nunit = 0\n", "t")
                .unwrap()
                .resolve()
                .unwrap()
                .gripper
                .is_none()
        );
        let port = "[gripper]\nserial_port = \"/dev/ttyUSB1\"\n";
        for (line, field) in [
            ("unit = 0", "gripper.unit"),
            ("unit = 248", "gripper.unit"),
            ("baud = 0", "gripper.baud"),
            ("retries = 11", "gripper.retries"),
            ("response_timeout_ms = 0", "gripper.response_timeout_ms"),
            ("status_period_ms = -1", "gripper.status_period_ms"),
            (
                "activation_timeout_ms = nan",
                "gripper.activation_timeout_ms",
            ),
            ("move_timeout_ms = 0", "gripper.move_timeout_ms"),
            ("default_speed_mm_s = 5", "gripper.default_speed_mm_s"),
            ("default_speed_mm_s = 151", "gripper.default_speed_mm_s"),
            ("default_force_n = 300", "gripper.default_force_n"),
        ] {
            let err = resolve_err(&format!("{port}{line}\n"));
            assert!(err.contains(field), "{line}: {err}");
        }
        for bad in ["model = \"2f-99\"", "speed = 3", "unit = \"nine\""] {
            let err = ControllerConfig::parse(&format!("{port}{bad}\n"), "t").unwrap_err();
            assert!(matches!(err, ConfigError::Parse { .. }), "{bad}: {err}");
        }
        let err = ControllerConfig::parse(&format!("{port}speed = 3\n"), "t").unwrap_err();
        assert!(err.to_string().contains("speed"), "{err}");
    }
}
