//! The cell controller: the hard loop, motion and safety, its configuration and benchmarks.
//! Binary: `cell-controller` (the hard-looped process). It depends on `shm-schema` and
//! `drivers` only: no perception, planning, images or simulator (`.ci/run` checks it).
#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)
)]

pub mod admission;
pub mod bench;
pub mod clock;
pub mod config;
pub mod core;
pub mod device_lock;
pub mod fail_stop;
pub mod geometry;
pub mod hard_loop;
pub mod motion;
pub mod rt;
pub mod rt_alloc;
pub mod stats;
