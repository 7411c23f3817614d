//! Whole runs: the simulator, its metrics, the reference controllers and the bench runner.

pub mod bench;
pub mod controller;
pub mod metrics;
pub mod sim;
