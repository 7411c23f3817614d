//! Exact free-space steps against dopri5 at rtol 1e-12 (exact steps off), on the paper scenarios
//! and family layouts: max |p - p_ref| over the samples, |effort - effort_ref| and the share of
//! exact steps.
//!
//! ```text
//! cargo run --release -q -p formation-dev --bin exact_check
//! ```

#[allow(dead_code)] // the golden runs themselves are trajhash's
#[path = "../../../../rust/core/tests/golden/runs.rs"]
mod runs;

use formation_core::scenario::{builtin, Method};
use formation_core::{simulate, Scenario};
use runs::with;

fn main() {
    let mut layouts: Vec<(String, Scenario)> =
        ["paper_fig1_v0", "paper_fig2_v0"].iter().map(|n| (n.to_string(), builtin::load(n).unwrap())).collect();
    for f in ["random_sparse_v0", "random_dense_v0", "random_large_v0", "corridor_v0"] {
        for seed in 0..3u64 {
            layouts.push((format!("{f}#{seed}"), builtin::family(f).unwrap().sample(seed).unwrap().scenario));
        }
    }
    // A free-space layout: the obstacle far from every path.
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    for o in &mut spec.obstacles {
        o.center = [o.center[0] - 100.0, o.center[1] - 100.0];
    }
    layouts.push(("paper_fig1_free_space".into(), Scenario::new(spec).unwrap()));
    println!(
        "{:<24} {:>6} {:>10} {:>10} {:>10} {:>10}",
        "layout", "method", "exact%", "max|dp|", "|d effort|", "fallback"
    );
    for (name, sc) in &layouts {
        let reference = simulate(&with(sc, Method::Dopri5, false, 1e-12)).unwrap();
        for m in [Method::Rk4, Method::Dopri5] {
            for exact in [false, true] {
                let tr = simulate(&with(sc, m, exact, 1e-10)).unwrap();
                let dp = tr.p.iter().zip(&reference.p).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                let de = (tr.metrics.control_effort - reference.metrics.control_effort).abs();
                let s = tr.metrics.integrator;
                println!(
                    "{:<24} {:>6} {:>9.1}% {:>10.2e} {:>10.2e} {:>10}",
                    name,
                    format!("{m:?}{}", if exact { "+x" } else { "" }),
                    100.0 * s.exact_steps as f64 / sc.steps as f64,
                    dp,
                    de,
                    s.fallback_steps
                );
            }
        }
    }
}
