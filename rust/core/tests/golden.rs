//! Golden trajectories of the core, and the exact free-space step against a converged solution.
//!
//! `golden/trajectories.txt` holds one line per run: a hash (FNV-1a over the bits) of the
//! states of a `simulate` run (p, zeta, gamma at every sample) and of an env rollout (the state
//! after each step, the episode flags), on the paper scenarios and
//! two family layouts, under rk4 and dopri5, with the exact free-space step on and off. A change
//! of any bit of a trajectory fails `golden_trajectories_are_unchanged`, which names the runs.
//! If the change is meant (and the shipped files' versions are bumped, see
//! `tests/test_golden.py`), regenerate with the explicit command (never automatic):
//!
//! ```text
//! FORMATION_GOLDEN=update cargo test -p formation-core --test golden
//! ```
//!
//! Float bits depend on the platform's libm (`exp`, `ln`, `sin`, `cos` are not correctly
//! rounded everywhere): the hashes are those of x86-64 Linux with glibc, and the comparison is
//! skipped on other targets.

use formation_core::env::Env;
use formation_core::env::{EnvOptions, Mode};
use formation_core::scenario::{builtin, Method};
use formation_core::{simulate, Scenario};

const STORE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/trajectories.txt");
const REGENERATE: &str = "FORMATION_GOLDEN=update cargo test -p formation-core --test golden";

fn fnv(h: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *h ^= *b as u64;
        *h = h.wrapping_mul(0x100000001b3);
    }
}

fn with(sc: &Scenario, m: Method, exact: bool) -> Scenario {
    let mut spec = sc.spec().clone();
    spec.sim.integrator = m;
    spec.sim.exact_free_space = exact;
    Scenario::new(spec).expect("a built-in scenario with another integrator is valid")
}

fn layouts() -> Vec<(String, Scenario)> {
    let mut v = vec![];
    for name in ["paper_fig1_v0", "paper_fig2_v0"] {
        v.push((name.to_string(), builtin::load(name).unwrap()));
    }
    for (f, seed) in [("random_sparse_v0", 3u64), ("corridor_v0", 5)] {
        v.push((format!("{f}#{seed}"), builtin::family(f).unwrap().sample(seed).unwrap().scenario));
    }
    v
}

/// One line per run: `<run> <hash> <counts>`.
fn lines() -> Vec<String> {
    let mut out = vec![];
    for (name, base) in layouts() {
        for m in [Method::Rk4, Method::Dopri5] {
            for exact in [true, false] {
                let sc = with(&base, m, exact);
                let tag = format!("{name} {m:?}{}", if exact { "" } else { " no-exact" });
                let mut h = 0xcbf29ce484222325u64;
                match simulate(&sc) {
                    Ok(tr) => {
                        // The states alone: a metric added to the run's report is not a new
                        // trajectory (the outputs are pinned by tests/test_golden.py).
                        for x in tr.p.iter().chain(&tr.zeta).chain(&tr.gamma) {
                            fnv(&mut h, &x.to_bits().to_le_bytes());
                        }
                        let st = tr.metrics.integrator;
                        out.push(format!(
                            "simulate {tag}: {h:016x} crossings {} sliding {}",
                            st.crossings, st.sliding_entries
                        ));
                    }
                    Err(e) => out.push(format!("simulate {tag}: error {e}")),
                }
                for mode in [Mode::Replace, Mode::Residual] {
                    let opts = EnvOptions { mode, max_cycles: Some(400), ..EnvOptions::default() };
                    let mut env = Env::new(sc.clone(), opts).unwrap();
                    let mut h = 0xcbf29ce484222325u64;
                    let k = env.controlled().len();
                    let mut ep = 0u64;
                    env.reset(Some(ep)).unwrap();
                    let mut status = String::new();
                    for t in 0..600usize {
                        // Integer arithmetic only: the same actions everywhere.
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
                    out.push(format!("env {tag} {mode:?}: {h:016x} episodes {ep}{status}"));
                }
            }
        }
    }
    out
}

#[test]
fn golden_trajectories_are_unchanged() {
    let now = lines();
    if std::env::var("FORMATION_GOLDEN").as_deref() == Ok("update") {
        std::fs::write(STORE, now.join("\n") + "\n").unwrap();
        eprintln!("wrote {STORE}");
        return;
    }
    if !(cfg!(target_os = "linux") && cfg!(target_arch = "x86_64") && cfg!(target_env = "gnu")) {
        eprintln!("golden trajectories are stored for x86-64 Linux with glibc; not compared here");
        return;
    }
    let text = std::fs::read_to_string(STORE).unwrap_or_else(|e| panic!("{STORE}: {e}; run {REGENERATE}"));
    let stored: Vec<&str> = text.lines().collect();
    let key = |l: &str| l.split(':').next().unwrap_or("").to_string();
    let mut diffs = vec![];
    for l in &now {
        match stored.iter().find(|s| key(s) == key(l)) {
            Some(s) if s == l => {}
            Some(s) => diffs.push(format!(
                "  {}\n    stored: {}\n    now:    {}",
                key(l),
                &s[key(s).len() + 1..],
                &l[key(l).len() + 1..]
            )),
            None => diffs.push(format!("  {}: not stored", key(l))),
        }
    }
    for s in &stored {
        if !now.iter().any(|l| key(l) == key(s)) {
            diffs.push(format!("  {}: stored, no longer run", key(s)));
        }
    }
    assert!(diffs.is_empty(), "trajectories changed:\n{}\nIf meant, regenerate: {REGENERATE}", diffs.join("\n"));
}

/// Max |p - p_ref| over the samples and |effort - effort_ref| against dopri5 at rtol 1e-12
/// with the exact step off, and the share of exact steps.
fn against_converged(sc: &Scenario, m: Method, exact: bool) -> (f64, f64, f64) {
    let conv = {
        let mut spec = with(sc, Method::Dopri5, false).spec().clone();
        spec.sim.rtol = 1e-12;
        spec.sim.atol = 1e-14;
        simulate(&Scenario::new(spec).unwrap()).unwrap()
    };
    let tr = simulate(&with(sc, m, exact)).unwrap();
    let dp = tr.p.iter().zip(&conv.p).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    let de = (tr.metrics.control_effort - conv.metrics.control_effort).abs() / conv.metrics.control_effort;
    (dp, de, tr.metrics.integrator.exact_steps as f64 / sc.steps as f64)
}

#[test]
fn the_exact_step_keeps_each_method_at_its_accuracy_on_the_paper_scenarios() {
    // Measured against the converged solution, exact step on / off: fig1 rk4 2.9e-7 / 2.8e-7,
    // dopri5 3.5e-10 / 5.1e-11; fig2 rk4 7.5e-7 / 7.5e-7, dopri5 3.6e-11 / 5.8e-11; 99% of the
    // steps exact, effort within 5e-8 relative.
    for name in ["paper_fig1_v0", "paper_fig2_v0"] {
        let sc = builtin::load(name).unwrap();
        for (m, tol) in [(Method::Rk4, 1e-5), (Method::Dopri5, 1e-6)] {
            let (dp, de, share) = against_converged(&sc, m, true);
            let (dp_off, _, _) = against_converged(&sc, m, false);
            eprintln!(
                "{name} {m:?}: exact on {dp:.2e} (effort {de:.1e}, {:.0}% exact), off {dp_off:.2e}",
                share * 100.0
            );
            assert!(share > 0.5, "{name} {m:?}: only {:.0}% exact steps", share * 100.0);
            assert!(dp <= tol && de <= 1e-6, "{name} {m:?}: {dp:.2e} from the converged solution, effort {de:.1e}");
        }
    }
}

#[test]
fn in_free_space_every_step_is_exact_and_matches_the_converged_solution_to_1e_12() {
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    for o in &mut spec.obstacles {
        o.center = [o.center[0] - 100.0, o.center[1] - 100.0];
    }
    let sc = Scenario::new(spec).unwrap();
    for m in [Method::Rk4, Method::Dopri5] {
        let (dp, de, share) = against_converged(&sc, m, true);
        assert_eq!(share, 1.0, "{m:?}");
        assert!(dp < 1e-12 && de < 1e-10, "{m:?}: {dp:.2e}, effort {de:.1e}");
    }
}
