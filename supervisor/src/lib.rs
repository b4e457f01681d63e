//! The supervisor: the task level of the cell. It knows what a real cell knows (its cell
//! file and what it measures) and never the simulator's truth; `cell run` and `cell demo`
//! drive it.
//!
//! | module | what |
//! | --- | --- |
//! | [`cell_file`] | the cell file: everything the cell knows (layout, calibrations, devices, tuning) |
//! | [`planning`] | conveyance order, grasp choice with collision checks, sensor coverage (pure) |
//! | [`flight_log`] | the supervisor's debug events of a trial, kept in memory for a failed trial's log |
//! | [`heartbeat`] | the heartbeat, from its own thread while the task makes progress |
//! | [`link`] | its ports on the bus and the blocking steps (move, approach, grip, capture) |
//! | [`processes`] | starting, watching and restarting the cell's processes |
//! | [`run`] | `cell run`: devices checked, processes started, the task run until the table is clear |
//! | [`camera_source`] | the camera source process a cell file names |
//! | [`files`] | files written whole or not at all |
//! | [`task`] | the task sequence of one run: search, centre, measure, fuse, plan, approach, grasp, convey, release (a module per job: routing, belief, sightings, search, looking, picking, steps, record, tour) |
//! | [`task_config`] | the task's settings, from the cell file (its layout, calibrations and `[supervisor]` tuning) |
//! | [`views`] | where the camera looks from: search, edge and place views, turned over the unseen |
//! | [`clearance`] | is a hand pose, or a straight move, clear of the boxes the cell knows |
//! | `candidates` | the planner's view of a described object: its box, its grasp candidates and their jaw openings |
//! | `shown` | what the images of a trial showed of the table: the marks no image showed |
//! | [`next_view`] | views sampled around the marks no image showed, chosen by marks shown per second of motion |
//! | `drops` | where a held object can go in its container, clear of the walls and of what is there |
#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)
)]

pub mod camera_source;
pub mod candidates;
pub mod cell_file;
pub mod clearance;
pub mod drops;
pub mod files;
pub mod flight_log;
pub mod heartbeat;
pub mod link;
pub mod next_view;
pub mod planning;
pub mod processes;
pub mod run;
pub mod shown;
pub mod silence;
pub mod task;
pub mod task_config;
pub mod views;
