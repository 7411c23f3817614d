//! formation-core: the plant and the control laws of Chan, Jayawardhana & Scherpen,
//! "Distributed Obstacle Avoidance-Formation Control of Mobile Robotic Network with
//! Coordinated Group Stabilization" (MTNS 2018), with event-locating integrators.
//!
//! Pure Rust: no Python, no I/O in the laws. Equation numbers in doc comments are the paper's.

pub mod avoidance;
pub mod baseline;
pub mod batch;
pub mod bench;
pub mod builtin;
pub mod dynamics;
pub mod env;
pub mod error;
pub mod family;
pub mod formation;
pub mod graph;
pub mod group;
pub mod integrator;
pub mod metrics;
pub mod scenario;
pub mod shield;
pub mod sim;

pub use error::Error;
pub use family::{Family, FamilySpec};
pub use scenario::{Scenario, ScenarioSpec};
pub use sim::{simulate, simulate_with, Simulator, Trajectory};

/// Scalar type of the whole core.
pub type Real = f64;
/// A point or a velocity in the plane.
pub type Vec2 = nalgebra::Vector2<Real>;
