//! Tunables of the planner and the arm's workspace limits, with defaults.

use super::error::{SceneError, check_positive, check_range};

/// The arm's reachable workspace for the hand origin (TCP), in the robot frame. The robot
/// frame's origin is taken as the arm's shoulder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    /// Closest the TCP may come to the robot origin (m).
    pub reach_min_m: f64,
    /// Farthest the TCP may be from the robot origin (m).
    pub reach_max_m: f64,
    /// Lowest TCP height (m).
    pub z_min_m: f64,
    /// Highest TCP height (m).
    pub z_max_m: f64,
    /// Largest angle between the approach direction and straight down (rad): 0 = from
    /// above, π/2 = horizontal.
    pub max_tilt_rad: f64,
}

impl Default for Workspace {
    fn default() -> Self {
        Self {
            reach_min_m: 0.20,
            reach_max_m: 1.30,
            z_min_m: -0.10,
            z_max_m: 1.00,
            max_tilt_rad: 100f64.to_radians(),
        }
    }
}

impl Workspace {
    /// Checks ranges and order of the limits.
    pub fn validate(&self) -> Result<(), SceneError> {
        check_range(
            || "workspace.reach_min_m".into(),
            self.reach_min_m,
            0.0,
            5.0,
            "m",
        )?;
        check_positive(
            || "workspace.reach_max_m".into(),
            self.reach_max_m,
            5.0,
            "m",
        )?;
        if self.reach_max_m <= self.reach_min_m {
            return Err(SceneError::invalid(
                "workspace.reach_max_m",
                "must be larger than workspace.reach_min_m",
            ));
        }
        check_range(|| "workspace.z_min_m".into(), self.z_min_m, -5.0, 5.0, "m")?;
        check_range(|| "workspace.z_max_m".into(), self.z_max_m, -5.0, 5.0, "m")?;
        if self.z_max_m <= self.z_min_m {
            return Err(SceneError::invalid(
                "workspace.z_max_m",
                "must be larger than workspace.z_min_m",
            ));
        }
        check_range(
            || "workspace.max_tilt_rad".into(),
            self.max_tilt_rad,
            0.0,
            std::f64::consts::PI,
            "rad",
        )
    }
}

/// Planner tunables.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannerConfig {
    /// Pose-uncertainty inflation of the other objects, in standard deviations (3 = 3σ).
    pub sigma_multiplier: f64,
    /// Inflation of the object being grasped, in standard deviations. Smaller than for
    /// neighbours: a larger error of the target puts its top in front of the fingertips,
    /// where the sensors see it and abort the approach.
    pub target_sigma_multiplier: f64,
    /// Distance of the pre-grasp standoff behind the grasp pose, along the approach (m).
    pub standoff_m: f64,
    /// Approach speed when the sensors cover the approach (m/s).
    pub approach_speed_m_s: f64,
    /// Approach speed when they do not (m/s).
    pub slow_speed_m_s: f64,
    /// Trip distance asked of the watched sensors when nothing known is in view (m).
    pub trip_distance_m: f64,
    /// Smallest trip distance worth watching with (m).
    pub min_trip_distance_m: f64,
    /// Gap kept between a known surface a sensor will see and the trip distance (m).
    pub sensor_margin_m: f64,
    /// Time from an obstacle entering a sensor's view to the stop command (m).
    pub stop_latency_s: f64,
    /// Deceleration of the quick stop (m/s²).
    pub stop_decel_m_s2: f64,
    /// Depth ahead of the fingertips, at the start of the approach, within which an
    /// obstacle may go unseen and the approach still counts as covered (m).
    pub max_blind_depth_m: f64,
    /// Sweep distance within which two objects count as overlapping (m); `None` = the
    /// hand's width.
    pub overlap_threshold_m: Option<f64>,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            sigma_multiplier: 3.0,
            target_sigma_multiplier: 1.0,
            standoff_m: 0.100,
            approach_speed_m_s: 0.100,
            slow_speed_m_s: 0.030,
            trip_distance_m: 0.040,
            min_trip_distance_m: 0.010,
            sensor_margin_m: 0.005,
            stop_latency_s: 0.005,
            stop_decel_m_s2: 1.0,
            max_blind_depth_m: 0.040,
            overlap_threshold_m: None,
        }
    }
}

impl PlannerConfig {
    /// Stopping distance at `speed_m_s`: latency travel plus braking.
    pub fn stopping_distance_m(&self, speed_m_s: f64) -> f64 {
        speed_m_s * self.stop_latency_s + speed_m_s * speed_m_s / (2.0 * self.stop_decel_m_s2)
    }

    /// Checks every tunable.
    pub fn validate(&self) -> Result<(), SceneError> {
        check_range(
            || "planner.sigma_multiplier".into(),
            self.sigma_multiplier,
            0.0,
            10.0,
            "",
        )?;
        check_positive(|| "planner.standoff_m".into(), self.standoff_m, 1.0, "m")?;
        check_positive(
            || "planner.approach_speed_m_s".into(),
            self.approach_speed_m_s,
            2.0,
            "m/s",
        )?;
        check_positive(
            || "planner.slow_speed_m_s".into(),
            self.slow_speed_m_s,
            self.approach_speed_m_s,
            "m/s",
        )?;
        check_positive(
            || "planner.trip_distance_m".into(),
            self.trip_distance_m,
            2.0,
            "m",
        )?;
        check_positive(
            || "planner.min_trip_distance_m".into(),
            self.min_trip_distance_m,
            self.trip_distance_m,
            "m",
        )?;
        check_range(
            || "planner.sensor_margin_m".into(),
            self.sensor_margin_m,
            0.0,
            0.1,
            "m",
        )?;
        check_range(
            || "planner.stop_latency_s".into(),
            self.stop_latency_s,
            0.0,
            1.0,
            "s",
        )?;
        check_positive(
            || "planner.stop_decel_m_s2".into(),
            self.stop_decel_m_s2,
            100.0,
            "m/s²",
        )?;
        check_range(
            || "planner.max_blind_depth_m".into(),
            self.max_blind_depth_m,
            0.0,
            1.0,
            "m",
        )?;
        if let Some(t) = self.overlap_threshold_m {
            check_range(|| "planner.overlap_threshold_m".into(), t, 0.0, 2.0, "m")?;
        }
        Ok(())
    }
}
