//! sim: the virtual cell. This crate so far holds the virtual hand camera
//! ([`camera`]) and the perception benchmark ([`bench_perception`]).

pub mod bench_fusion;
pub mod bench_perception;
pub mod calibrate_stddev;
pub mod camera;
pub mod cell;
pub mod world;
