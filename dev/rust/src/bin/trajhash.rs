//! Bit-identity guard for integrator refactors: prints a hash of the final state, the switch,
//! the work counters and the metrics of a few `simulate` runs and env rollouts.
//!
//! ```text
//! cargo run --release -q -p formation-dev --bin trajhash > /tmp/before.txt
//! # ... refactor ...
//! cargo run --release -q -p formation-dev --bin trajhash | diff /tmp/before.txt -
//! ```
//! Arguments (optional): `simulate`, `env` or `all` (default); a second argument `no-exact` turns
//! `sim.exact_free_space` off (the located-crossing integrators alone).

use formation_core::env::Env;
use formation_core::env::{EnvOptions, Mode};
use formation_core::scenario::{builtin, Method};
use formation_core::{simulate, Scenario};

fn fnv(h: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *h ^= *b as u64;
        *h = h.wrapping_mul(0x100000001b3);
    }
}

fn with_method(sc: &Scenario, m: Method) -> Scenario {
    let mut spec = sc.spec().clone();
    spec.sim.integrator = m;
    if std::env::args().nth(2).as_deref() == Some("no-exact") {
        spec.sim.exact_free_space = false;
    }
    Scenario::new(spec).expect("a built-in scenario with another integrator is valid")
}

fn layouts() -> Vec<(String, Scenario)> {
    let mut v = vec![];
    for name in ["paper_fig1_v0", "paper_fig2_v0"] {
        v.push((name.to_string(), builtin::load(name).unwrap()));
    }
    for (f, seed) in [("random_sparse_v0", 3u64), ("corridor_v0", 5)] {
        let s = builtin::family(f).unwrap().sample(seed).unwrap().scenario;
        v.push((format!("{f}#{seed}"), s));
    }
    v
}

fn main() {
    let what = std::env::args().nth(1).filter(|w| w != "all").unwrap_or_default();
    for (name, base) in layouts() {
        for m in [Method::Rk4, Method::Dopri5] {
            let sc = with_method(&base, m);
            if what.is_empty() || what == "simulate" {
                let mut h = 0xcbf29ce484222325u64;
                match simulate(&sc) {
                    Ok(tr) => {
                        for x in tr.p.iter().chain(&tr.zeta).chain(&tr.gamma) {
                            fnv(&mut h, &x.to_bits().to_le_bytes());
                        }
                        // The metrics without the work counters (a new counter is not a new result).
                        let mut mj = serde_json::to_value(&tr.metrics).unwrap();
                        mj.as_object_mut().unwrap().remove("integrator");
                        fnv(&mut h, mj.to_string().as_bytes());
                        println!(
                            "simulate {name} {m:?}: {h:016x} rhs {} crossings {} fallback {}",
                            tr.metrics.integrator.rhs_evals,
                            tr.metrics.integrator.crossings,
                            tr.metrics.integrator.fallback_steps
                        );
                    }
                    Err(e) => println!("simulate {name} {m:?}: error {e}"),
                }
            }
            if what.is_empty() || what == "env" {
                for mode in [Mode::Replace, Mode::Residual] {
                    let opts = EnvOptions { mode, max_cycles: Some(400), ..EnvOptions::default() };
                    let mut env = Env::new(sc.clone(), opts).unwrap();
                    let mut h = 0xcbf29ce484222325u64;
                    let k = env.controlled().len();
                    let mut ep = 0u64;
                    env.reset(Some(ep)).unwrap();
                    let mut status = String::new();
                    for t in 0..600usize {
                        let act: Vec<f64> =
                            (0..2 * k).map(|j| (((t * 31 + j * 7919) % 200) as f64 / 100.0 - 1.0) * 0.7).collect();
                        if let Err(e) = env.step(&act) {
                            status = format!(" error at {t}: {e}");
                            break;
                        }
                        for x in &env.state().y {
                            fnv(&mut h, &x.to_bits().to_le_bytes());
                        }
                        fnv(&mut h, &[env.terminated as u8, env.truncated as u8, env.collision as u8]);
                        if env.terminated || env.truncated {
                            ep += 1;
                            env.reset(Some(ep)).unwrap();
                        }
                    }
                    println!("env {name} {m:?} {mode:?}: {h:016x} episodes {ep}{status}");
                }
            }
        }
    }
}
