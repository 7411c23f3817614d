//! formation-core: the plant and the control laws of Chan, Jayawardhana & Scherpen,
//! "Distributed Obstacle Avoidance-Formation Control of Mobile Robotic Network with
//! Coordinated Group Stabilization" (MTNS 2018), with event-locating integrators.
//!
//! Pure Rust: no Python, no I/O in the laws. Equation numbers in doc comments are the paper's.
//!
//! | folder | what |
//! |---|---|
//! | `model/` | the paper's laws (3)-(11), the closed loop (1), (2), the graph, the CBF filter |
//! | `integrate/` | RK4 and Dormand-Prince with annulus crossings located |
//! | `scenario/` | scenario files, families of random layouts, the built-in files |
//! | `env/` | the RL environment and its batch |
//! | `run/` | whole runs: simulator, metrics, reference controllers, bench |

#![forbid(unsafe_code)]

pub mod env;
pub mod error;
mod hint;
pub mod integrate;
pub mod model;
pub mod run;
pub mod scenario;

pub use env::batch::{Autoreset, BatchEnv};
pub use env::{Env, EnvOptions, EnvSpec, Mode, ObsPreset, OutputBuffers, Outputs, Shield, Term};
pub use error::{Error, Kind};
pub use run::sim::{simulate, simulate_with, Simulator, Trajectory};
pub use scenario::family::{Family, FamilySpec};
pub use scenario::{Scenario, ScenarioSpec};

/// Scalar type of the whole core.
pub type Real = f64;
/// A point or a velocity in the plane.
pub type Vec2 = nalgebra::Vector2<Real>;
