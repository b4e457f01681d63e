//! The cell controller: the hard loop, motion and safety, planning, and the supervisor side
//! of the bus. Binaries: `cell-controller` (the hard-looped process) and `cell` (the command
//! line: supervisor, benchmarks).
#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)
)]

pub mod bench;
pub mod clock;
pub mod config;
pub mod core;
pub mod geometry;
pub mod hard_loop;
pub mod motion;
pub mod planning;
pub mod rt;
pub mod rt_alloc;
pub mod stats;
pub mod supervisor;
