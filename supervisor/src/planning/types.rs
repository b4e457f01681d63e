//! The plan: what the planner hands the supervisor (and prints for a person).
//!
//! Everything is plain data with names copied in, so a plan explains itself without the
//! scene. [`Approach::approach_request`] turns an approach into the
//! [`shm_schema::MotionRequest`] the controller executes.

use serde::Serialize;
use shm_schema::{MotionKind, MotionRequest, Stamp};

use super::frames::PoseRecord;
use super::hand::HandPart;

/// A point along an approach (pre-grasp standoff → grasp pose).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "point", rename_all = "snake_case")]
pub enum PathPoint {
    /// At the pre-grasp standoff pose (start of the approach).
    Standoff,
    /// Strictly between: `fraction` of the way from the standoff to the grasp pose.
    Approach {
        /// 0 < fraction < 1.
        fraction: f64,
    },
    /// At the grasp pose.
    Grasp,
}

impl PathPoint {
    /// The fraction of the approach, 0 at the standoff, 1 at the grasp.
    pub fn fraction(&self) -> f64 {
        match self {
            Self::Standoff => 0.0,
            Self::Approach { fraction } => *fraction,
            Self::Grasp => 1.0,
        }
    }

    pub(crate) fn from_fraction(fraction: f64) -> Self {
        if fraction <= 0.0 {
            Self::Standoff
        } else if fraction >= 1.0 {
            Self::Grasp
        } else {
            Self::Approach { fraction }
        }
    }
}

/// Something the hand (or a sensor's view) can meet.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ObstacleRef {
    /// The table top.
    Table,
    /// The object being grasped.
    Target,
    /// Another known object.
    Object {
        /// Index in the scene's objects.
        index: usize,
        /// Its name.
        name: String,
    },
    /// A region where no mark was seen.
    Unseen {
        /// Index in the scene's unseen regions.
        index: usize,
        /// Its name.
        name: String,
    },
}

impl ObstacleRef {
    /// A short human description.
    pub fn describe(&self) -> String {
        match self {
            Self::Table => "the table".to_string(),
            Self::Target => "the target itself".to_string(),
            Self::Object { name, .. } => format!("'{name}'"),
            Self::Unseen { name, .. } => format!("unseen space '{name}'"),
        }
    }
}

/// A workspace limit of the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WorkspaceLimit {
    /// Too close to the robot origin.
    ReachMin,
    /// Too far from the robot origin.
    ReachMax,
    /// Too low.
    ZMin,
    /// Too high.
    ZMax,
    /// The approach direction is tilted too far from straight down.
    Tilt,
}

/// Why a grasp candidate was refused.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RefusalReason {
    /// The candidate's jaw opening is wider than the hand opens.
    JawOpening {
        /// Asked for (m).
        opening_m: f64,
        /// The hand's maximum (m).
        max_m: f64,
    },
    /// A workspace limit is exceeded.
    Workspace {
        /// Which limit.
        limit: WorkspaceLimit,
        /// Where along the approach.
        at: PathPoint,
        /// The value found (m or rad).
        value: f64,
        /// The limit (m or rad).
        bound: f64,
    },
    /// A hand box meets an obstacle box.
    Collision {
        /// Which hand box.
        hand_part: HandPart,
        /// What it meets.
        obstacle: ObstacleRef,
        /// Where along the approach the first contact is.
        at: PathPoint,
        /// Hand origin (TCP) at that point, robot frame (m).
        hand_origin_m: [f64; 3],
        /// True when the obstacle's nominal box is free and only its uncertainty
        /// inflation is hit.
        only_with_uncertainty: bool,
        /// The inflation of the obstacle box along its axes (m).
        inflation_m: [f64; 3],
    },
}

/// A refused candidate and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Refusal {
    /// Index of the candidate in the object's list.
    pub candidate: usize,
    /// Its name.
    pub candidate_name: String,
    /// Why.
    pub reason: RefusalReason,
}

/// How well the watched sensors cover the approach volume.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Coverage {
    /// Every sampled column of the approach volume is seen in time, but for at most
    /// `max_blind_depth_m` ahead of the fingertips.
    pub fully_covered: bool,
    /// Share of the approach volume (column length) seen in time, 0–1.
    pub covered_fraction: f64,
    /// Deepest unseen stretch of a column, measured ahead of the fingertips (m).
    pub worst_blind_depth_m: f64,
    /// The leading-face point of that column, hand frame (m).
    pub worst_point_hand_m: [f64; 3],
    /// The hand box that point is on.
    pub worst_part: HandPart,
    /// Columns sampled.
    pub samples: usize,
    /// Columns not covered.
    pub uncovered_samples: usize,
}

/// The ranking class of a collision-free candidate by sensor coverage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CoverageClass {
    /// Covered at the normal approach speed.
    Covered,
    /// Covered only at the slow approach speed.
    CoveredWhenSlow,
    /// Not covered at either speed: approached slowly, with a blind spot.
    NotCovered,
}

/// A sensor left out of the watch mask because it would see a known surface within the
/// trip distance (and so trip on it).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnwatchedSensor {
    /// Sensor index (its bit in the mask).
    pub sensor: usize,
    /// Sensor name.
    pub name: String,
    /// What it would see.
    pub sees: ObstacleRef,
}

/// An executable approach: standoff, grasp pose, speed, sensors to watch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Approach {
    /// Index of the candidate in the object's list.
    pub candidate: usize,
    /// Its name.
    pub candidate_name: String,
    /// Jaw opening to set before the approach (m).
    pub jaw_opening_m: f64,
    /// Waypoint 1: the pre-grasp standoff, `T_robot_hand`.
    pub robot_from_hand_standoff: PoseRecord,
    /// Waypoint 2: the grasp pose, `T_robot_hand`.
    pub robot_from_hand_grasp: PoseRecord,
    /// Length of the straight approach (m).
    pub approach_length_m: f64,
    /// Approach speed (m/s).
    pub speed_m_s: f64,
    /// True when the speed is the slow one because coverage is incomplete.
    pub slowed: bool,
    /// Bit i set = watch sensor i.
    pub watched_sensors: u32,
    /// Trip distance of the watched sensors (m).
    pub trip_distance_m: f64,
    /// Sensors left out and why.
    pub unwatched: Vec<UnwatchedSensor>,
    /// Coverage at the chosen speed with the watched sensors.
    pub coverage: Coverage,
    /// Ranking class.
    pub coverage_class: CoverageClass,
}

impl Approach {
    /// The motion that brings the hand to the standoff (free-space move at the
    /// controller's speed limit, no sensors watched). Also the retreat after an abort.
    pub fn standoff_request(&self, request_id: u64, stamp: Stamp) -> MotionRequest {
        MotionRequest {
            stamp,
            request_id,
            kind: MotionKind::MoveTo as u32,
            sender_pid: 0,
            target: self.robot_from_hand_standoff.to_shm(),
            speed_m_s: 0.0,
            watched_sensors: 0,
            trip_distance_m: 0.0,
            jaw_opening_m: 0.0,
            grip_force_n: 0.0,
        }
    }

    /// The guarded approach from the standoff to the grasp pose.
    pub fn approach_request(&self, request_id: u64, stamp: Stamp) -> MotionRequest {
        MotionRequest {
            stamp,
            request_id,
            kind: MotionKind::Approach as u32,
            sender_pid: 0,
            target: self.robot_from_hand_grasp.to_shm(),
            speed_m_s: self.speed_m_s,
            watched_sensors: self.watched_sensors,
            trip_distance_m: self.trip_distance_m,
            jaw_opening_m: 0.0,
            grip_force_n: 0.0,
        }
    }
}

/// Why an object sits where it does in the conveyance order.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "rule", rename_all = "snake_case")]
pub enum OrderRule {
    /// The sweep line met it first among the objects left.
    Nearest,
    /// Nearer objects lie within the overlap threshold, and its top is higher.
    HigherTop {
        /// The nearer objects it goes before.
        over: Vec<String>,
    },
}

/// The plan for one object.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectPlan {
    /// Index in the scene's objects.
    pub object: usize,
    /// Its name.
    pub name: String,
    /// The container it goes to.
    pub storage: String,
    /// Distance from the table's near edge to the object's nearest point, along the sweep (m).
    pub sweep_m: f64,
    /// Height of its top above the table (m).
    pub top_m: f64,
    /// Why it is where it is in the order.
    pub order_rule: OrderRule,
    /// The approach to try first; `None` when no candidate is free.
    pub chosen: Option<Approach>,
    /// The other free candidates, best first: try them, in order, if the chosen approach
    /// is aborted.
    pub fallbacks: Vec<Approach>,
    /// Refused candidates and why.
    pub refused: Vec<Refusal>,
    /// When no candidate is free: every distinct obstacle that refused one.
    pub blocked_by: Vec<ObstacleRef>,
    /// When no candidate is free: objects earlier in the pick sequence among the blockers;
    /// plan again once they are gone.
    pub retry_after: Vec<String>,
}

/// The sweep line of the conveyance order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepInfo {
    /// Table axis the line moves along: "+x", "-x", "+y" or "-y".
    pub table_axis: String,
    /// That direction in the robot frame.
    pub direction_robot: [f64; 3],
    /// Objects whose sweep distances differ by less than this overlap (m).
    pub overlap_threshold_m: f64,
}

/// The whole plan.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    /// Scene name.
    pub scene: String,
    /// The sweep line.
    pub sweep: SweepInfo,
    /// Every known object, in conveyance order.
    pub objects: Vec<ObjectPlan>,
    /// Index into `objects` of the object to take now (the first with a free candidate).
    pub next_pick: Option<usize>,
    /// Indices into `objects` with a free candidate, in the order they are taken.
    pub pick_sequence: Vec<usize>,
    /// Indices into `objects` with no free candidate (skipped for the next object).
    pub deferred: Vec<usize>,
    /// The table must be searched again after these picks (unseen space or deferred objects).
    pub search_again: bool,
    /// Names of the unseen-space regions.
    pub unseen_regions: Vec<String>,
}

impl Plan {
    /// The object plan with this name.
    pub fn object(&self, name: &str) -> Option<&ObjectPlan> {
        self.objects.iter().find(|o| o.name == name)
    }

    /// Names in pick order.
    pub fn pick_names(&self) -> Vec<&str> {
        self.pick_sequence
            .iter()
            .filter_map(|&i| self.objects.get(i))
            .map(|o| o.name.as_str())
            .collect()
    }
}
