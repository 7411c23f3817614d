//! Golden tests: the bits of a fixed set of runs, and the exact free-space step's agreement with
//! a converged solution.
//!
//! The trajectories are deterministic, so any change to their bits is a change of results and
//! must be deliberate. When it is, rewrite the golden file and commit it with the change:
//!
//! ```text
//! FORMATION_BLESS=1 cargo test -p formation-core --test golden
//! ```
//!
//! The hashes cover every state value, so they also depend on the platform's `exp` (the exact
//! step's matrix exponential calls it): bless again on a platform whose libm rounds differently.

#[path = "golden/runs.rs"]
mod runs;

use formation_core::scenario::{builtin, Method};
use formation_core::{simulate, Scenario};
use runs::with;

const GOLDEN: &str = "tests/golden/trajectories.txt";

fn current() -> String {
    let mut text = String::from("# exact_free_space on\n");
    text += &(runs::lines("", true).join("\n") + "\n");
    text += "# exact_free_space off\n";
    text += &(runs::lines("", false).join("\n") + "\n");
    text
}

#[test]
fn the_golden_runs_give_the_committed_bits() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(GOLDEN);
    let now = current();
    if std::env::var_os("FORMATION_BLESS").is_some() {
        std::fs::write(&path, &now).unwrap();
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    let differ: Vec<String> = committed
        .lines()
        .zip(now.lines())
        .filter(|(a, b)| a != b)
        .map(|(a, b)| format!("  committed: {a}\n  now:       {b}"))
        .collect();
    assert!(
        differ.is_empty() && committed.lines().count() == now.lines().count(),
        "{} of {} golden runs changed bits:\n{}\nIf the change of results is intended, rewrite \
         rust/core/{GOLDEN} with FORMATION_BLESS=1 cargo test -p formation-core --test golden",
        differ.len(),
        now.lines().count(),
        differ.join("\n")
    );
}

/// Max |p - p_ref| and |effort - effort_ref| of `sc` under `m` with the exact step on, against
/// dopri5 at rtol 1e-12 with it off.
fn against_converged(sc: &Scenario, m: Method) -> (f64, f64) {
    let reference = simulate(&with(sc, Method::Dopri5, false, 1e-12)).unwrap();
    let tr = simulate(&with(sc, m, true, 1e-10)).unwrap();
    let dp = tr.p.iter().zip(&reference.p).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    (dp, (tr.metrics.control_effort - reference.metrics.control_effort).abs())
}

#[test]
fn the_exact_step_agrees_with_a_converged_solution_on_the_paper_scenarios() {
    // Measured 2.9e-7 / 7.5e-7 (RK4) and 3.5e-10 / 3.6e-11 (dopri5) in position; 1.4e-5 / 2.7e-5
    // and 8.7e-9 / 1.0e-9 in effort.
    for name in ["paper_fig1_v0", "paper_fig2_v0"] {
        let sc = builtin::load(name).unwrap();
        let (dp, de) = against_converged(&sc, Method::Rk4);
        assert!(dp < 2e-6 && de < 1e-4, "{name} rk4: |dp| {dp:e}, |d effort| {de:e}");
        let (dp, de) = against_converged(&sc, Method::Dopri5);
        assert!(dp < 1e-8 && de < 1e-7, "{name} dopri5: |dp| {dp:e}, |d effort| {de:e}");
    }
}

#[test]
fn every_step_of_a_free_space_run_is_exact_and_agrees_to_rounding() {
    // paper_fig1_v0 with its obstacles 100 m away: no annulus is ever reachable. Measured
    // 2.9e-13 in position and 3.9e-11 in effort.
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    for o in &mut spec.obstacles {
        o.center = [o.center[0] - 100.0, o.center[1] - 100.0];
    }
    let sc = Scenario::new(spec).unwrap();
    for m in [Method::Rk4, Method::Dopri5] {
        let (dp, de) = against_converged(&sc, m);
        assert!(dp < 1e-11 && de < 1e-9, "{m:?}: |dp| {dp:e}, |d effort| {de:e}");
        let tr = simulate(&with(&sc, m, true, 1e-10)).unwrap();
        assert_eq!(tr.metrics.integrator.exact_steps as usize, sc.steps, "{m:?}");
    }
}
