//! Bit-identity guard for integrator refactors: prints a hash of the state, the switch and the
//! metrics of a few `simulate` runs and env rollouts, one line each (the runs of the core's
//! golden test, `rust/core/tests/golden/runs.rs`).
//!
//! ```text
//! cargo run --release -q -p formation-dev --bin trajhash > /tmp/before.txt
//! # ... refactor ...
//! cargo run --release -q -p formation-dev --bin trajhash | diff /tmp/before.txt -
//! ```
//! Arguments (optional): `simulate`, `env` or `all` (default); a second argument `no-exact` turns
//! `sim.exact_free_space` off (the located-crossing integrators alone).

#[allow(dead_code)] // `with` is exact_check's
#[path = "../../../../rust/core/tests/golden/runs.rs"]
mod runs;

fn main() {
    let what = std::env::args().nth(1).filter(|w| w != "all").unwrap_or_default();
    let exact = std::env::args().nth(2).as_deref() != Some("no-exact");
    for line in runs::lines(&what, exact) {
        println!("{line}");
    }
}
