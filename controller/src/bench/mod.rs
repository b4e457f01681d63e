//! Benchmarks run by `cell bench ...`. They measure; they never assert.

pub mod abort;
pub mod host;
pub mod loop_rate;
pub mod percentiles;
pub mod rig;
