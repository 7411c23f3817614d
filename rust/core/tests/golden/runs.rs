//! The runs whose bits the golden test pins (`tests/golden.rs`) and `dev/rust`'s `trajhash`
//! prints: `simulate` and env rollouts on the paper scenarios and two family layouts, under RK4
//! and dopri5, each as one line with an FNV-1a hash of every state value's bits (and of the
//! metrics without the work counters: a new counter is not a new result).

use formation_core::env::{Env, EnvOptions, Mode};
use formation_core::scenario::{builtin, Method};
use formation_core::{simulate, Scenario};

fn fnv(h: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *h ^= *b as u64;
        *h = h.wrapping_mul(0x100000001b3);
    }
}

/// `sc` integrated by `m`, with the exact free-space step on or off, at relative tolerance
/// `rtol` (dopri5; `atol` a hundredth of it).
pub fn with(sc: &Scenario, m: Method, exact: bool, rtol: f64) -> Scenario {
    let mut spec = sc.spec().clone();
    spec.sim.integrator = m;
    spec.sim.exact_free_space = exact;
    spec.sim.rtol = rtol;
    spec.sim.atol = rtol * 1e-2;
    Scenario::new(spec).expect("a valid scenario with other integrator settings is valid")
}

fn with_method(sc: &Scenario, m: Method, exact: bool) -> Scenario {
    let mut spec = sc.spec().clone();
    spec.sim.integrator = m;
    if !exact {
        spec.sim.exact_free_space = false;
    }
    Scenario::new(spec).expect("a built-in scenario with another integrator is valid")
}

fn layouts() -> Vec<(String, Scenario)> {
    let mut v = vec![];
    for name in ["paper_fig1_v0", "paper_fig2_v0"] {
        v.push((name.to_string(), builtin::load(name).expect("a built-in scenario")));
    }
    for (f, seed) in [("random_sparse_v0", 3u64), ("corridor_v0", 5)] {
        let s = builtin::family(f).expect("a built-in family").sample(seed).expect("a drawable seed").scenario;
        v.push((format!("{f}#{seed}"), s));
    }
    v
}

/// One line per run: `what` is `simulate`, `env` or empty (both); `exact` false turns
/// `sim.exact_free_space` off (the located-crossing integrators alone).
pub fn lines(what: &str, exact: bool) -> Vec<String> {
    let mut out = vec![];
    for (name, base) in layouts() {
        for m in [Method::Rk4, Method::Dopri5] {
            let sc = with_method(&base, m, exact);
            if what.is_empty() || what == "simulate" {
                let mut h = 0xcbf29ce484222325u64;
                match simulate(&sc) {
                    Ok(tr) => {
                        for x in tr.p.iter().chain(&tr.zeta).chain(&tr.gamma) {
                            fnv(&mut h, &x.to_bits().to_le_bytes());
                        }
                        let mut mj = serde_json::to_value(&tr.metrics).expect("metrics serialise");
                        mj.as_object_mut().expect("metrics are an object").remove("integrator");
                        fnv(&mut h, mj.to_string().as_bytes());
                        let w = tr.metrics.integrator;
                        out.push(format!(
                            "simulate {name} {m:?}: {h:016x} rhs {} crossings {} fallback {}",
                            w.rhs_evals, w.crossings, w.fallback_steps
                        ));
                    }
                    Err(e) => out.push(format!("simulate {name} {m:?}: error {e}")),
                }
            }
            if what.is_empty() || what == "env" {
                for mode in [Mode::Replace, Mode::Residual] {
                    let opts = EnvOptions { mode, max_cycles: Some(400), ..EnvOptions::default() };
                    let mut env = Env::new(sc.clone(), opts).expect("default options are valid");
                    let mut h = 0xcbf29ce484222325u64;
                    let k = env.controlled().len();
                    let mut ep = 0u64;
                    env.reset(Some(ep)).expect("a seeded reset");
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
                            env.reset(Some(ep)).expect("a seeded reset");
                        }
                    }
                    out.push(format!("env {name} {m:?} {mode:?}: {h:016x} episodes {ep}{status}"));
                }
            }
        }
    }
    out
}
