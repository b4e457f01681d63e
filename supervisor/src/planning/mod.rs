//! Planning: conveyance order, grasp choice with collision checks, and proximity-sensor
//! coverage (the paper's §4.2–4.4). Pure functions, no I/O.
//!
//! ```text
//! Scene (table, known objects, unseen space, hand, workspace, tunables)
//!   └─ plan() ─► World (obstacle boxes, inflated by kσ of each pose covariance)
//!                ├─ order      sweep line away from the robot; overlap → higher top first
//!                ├─ grasp      per candidate: jaw, workspace, hand boxes vs every box along
//!                │             the approach (AABB broad phase, parry3d narrow phase)
//!                ├─ sensing    watch mask, trip distance, speed from sensor coverage
//!                └─ Plan       order, chosen + ranked fallbacks, refusals with reasons
//! ```
//!
//! Frames: `robot`, `table`, `object`, `hand` (see [`hand`]); a transform `a_from_b` maps
//! b-coordinates into a. SI units throughout: a [`Scene`] is built in memory — by the task
//! from its fused estimates, by `cell plan` from a cell file and a scene file.
//! [`Approach::approach_request`] turns a planned approach into a
//! [`shm_schema::MotionRequest`].

pub mod bench_scenes;
pub mod cli;
pub mod config;
mod coverage;
pub mod error;
pub mod explain;
pub mod frames;
mod grasp;
pub mod hand;
mod order;
mod planner;
pub mod scene;
mod sensing;
pub mod types;
pub mod uncertainty;
mod world;

pub use config::{PlannerConfig, Workspace};
pub use error::SceneError;
pub use explain::explain;
pub use hand::{HandModel, HandPart, ProximitySensor, SensorMount};
pub use planner::plan;
pub use scene::{BoxShape, GraspCandidate, KnownObject, Scene, Table, UnseenRegion};
pub use types::{
    Approach, Coverage, CoverageClass, ObjectPlan, ObstacleRef, OrderRule, PathPoint, Plan,
    Refusal, RefusalReason, SweepInfo, UnwatchedSensor, WorkspaceLimit,
};
