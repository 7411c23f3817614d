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
pub use error::{Error, GrpcCode, Kind};
pub use run::sim::{simulate, simulate_with, Simulator, Trajectory};
pub use scenario::family::{Family, FamilySpec};
pub use scenario::{Scenario, ScenarioSpec};

/// Scalar type of the whole core.
pub type Real = f64;
/// A point or a velocity in the plane.
pub type Vec2 = nalgebra::Vector2<Real>;

/// Whether every value is finite: `xs.iter().all(|x| x.is_finite())`, as one pass of integer
/// operations with no early exit, which the compiler vectorises (the short-circuiting form
/// compares and branches per value). A value is inf or NaN iff its exponent field is all ones;
/// adding one to that field then carries into the sign bit, which no finite value's sum sets.
#[inline]
pub(crate) fn all_finite(xs: &[Real]) -> bool {
    const EXPONENT: u64 = 0x7ff0_0000_0000_0000;
    const EXPONENT_ONE: u64 = 1 << 52;
    xs.iter().fold(0u64, |acc, x| acc | ((x.to_bits() & EXPONENT) + EXPONENT_ONE)) >> 63 == 0
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A xorshift64 stream for the bit-identity tests: uniform in [-half, half), with 0.0 and
    /// -0.0 each one draw in `zero_one_in` (signed zeros are where reordered sums differ).
    pub(crate) fn draws(seed: u64, zero_one_in: u64, half: Real) -> impl FnMut() -> Real {
        let mut x = seed;
        move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            match x % zero_one_in {
                0 => 0.0,
                1 => -0.0,
                _ => (x >> 11) as Real / (1u64 << 53) as Real * (2.0 * half) - half,
            }
        }
    }

    #[test]
    fn all_finite_is_the_short_circuiting_checks_answer() {
        // The edges of the exponent field: the largest finite values and the smallest
        // subnormals, the infinities and NaNs of every sign and payload kind.
        let specials = [
            0.0,
            -0.0,
            1.0,
            Real::MAX,
            Real::MIN,
            Real::MIN_POSITIVE,
            Real::from_bits(1),
            Real::from_bits(0x800f_ffff_ffff_ffff),
            Real::INFINITY,
            Real::NEG_INFINITY,
            Real::NAN,
            -Real::NAN,
            Real::from_bits(0x7ff0_0000_0000_0001),
            Real::from_bits(0xfff8_0000_0000_0000),
            Real::from_bits(0x7fef_ffff_ffff_ffff),
        ];
        for len in 0..6 {
            // Every placement of the specials in slices of each length up to 5.
            let count = specials.len().pow(len as u32);
            for code in 0..count {
                let mut c = code;
                let xs: Vec<Real> = (0..len)
                    .map(|_| {
                        let x = specials[c % specials.len()];
                        c /= specials.len();
                        x
                    })
                    .collect();
                assert_eq!(all_finite(&xs), xs.iter().all(|x| x.is_finite()), "{xs:?}");
            }
        }
    }
}
