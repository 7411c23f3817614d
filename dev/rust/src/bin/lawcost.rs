//! The work of law-driven env steps: right-hand-side evaluations, located crossings and
//! fallback steps per env step, and wall time, for env rollouts under the paper's law (mode
//! residual, zero actions: what the bench's `paper` controller, `simulate` and a residual policy
//! with small actions run), on both paper scenarios and layouts of every family, exact
//! free-space steps on and off. Counts repeat exactly on a loaded machine; wall times do not.
//!
//! ```text
//! cargo build --release -p formation-dev --bin lawcost
//! target/release/lawcost [SEEDS] [STEPS] [NAME] [on|off]   # default 8 layouts, 300 steps, all
//! valgrind --tool=callgrind target/release/lawcost 4 300 random_large_v0 on   # instructions
//! ```
//! One line per scenario or family and exact setting: env steps, evals / step, crossings /
//! step, fallback steps, ns / env step and an FNV-1a hash of the final positions' bits.

use formation_core::env::{Env, EnvOptions, Mode};
use formation_core::scenario::builtin;
use formation_core::Scenario;

fn exact(sc: &Scenario, on: bool) -> Scenario {
    let mut spec = sc.spec().clone();
    spec.sim.exact_free_space = on;
    Scenario::new(spec).unwrap()
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let seeds: u64 = a.get(1).map(|s| s.parse().unwrap()).unwrap_or(8);
    let steps: usize = a.get(2).map(|s| s.parse().unwrap()).unwrap_or(300);
    let only = a.get(3).filter(|s| s.as_str() != "all");
    let exact_only = a.get(4).map(|s| s == "on");
    let mut sets: Vec<(String, Vec<Scenario>)> =
        ["paper_fig1_v0", "paper_fig2_v0"].iter().map(|n| (n.to_string(), vec![builtin::load(n).unwrap()])).collect();
    for f in builtin::family_names() {
        let fam = builtin::family(f).unwrap();
        sets.push((f.to_string(), (0..seeds).map(|s| fam.sample(s).unwrap().scenario).collect()));
    }
    sets.retain(|(name, _)| only.is_none_or(|o| o == name));
    for (name, layouts) in &sets {
        for on in [true, false] {
            if exact_only.is_some_and(|e| e != on) {
                continue;
            }
            let (mut n, mut evals, mut cross, mut fb) = (0u64, 0u64, 0u64, 0u64);
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            let t = std::time::Instant::now();
            for base in layouts {
                let opts = EnvOptions {
                    mode: Mode::Residual,
                    record_metrics: true,
                    max_cycles: Some(steps),
                    ..EnvOptions::default()
                };
                let mut env = Env::new(exact(base, on), opts).unwrap();
                env.reset(Some(1)).unwrap();
                let zero = vec![0.0; 2 * env.controlled().len()];
                for _ in 0..steps {
                    env.step(&zero).unwrap();
                    n += 1;
                    if env.terminated || env.truncated {
                        break;
                    }
                }
                let m = env.episode_metrics().unwrap();
                evals += m.integrator.rhs_evals;
                cross += m.integrator.crossings;
                fb += m.integrator.fallback_steps;
                for x in &env.state().y {
                    h ^= x.to_bits();
                    h = h.wrapping_mul(0x100_0000_01b3);
                }
            }
            let ns = t.elapsed().as_secs_f64() * 1e9 / n as f64;
            println!(
                "{name:<16} exact {:<5} steps {n:>6} evals/step {:>9.2} crossings/step {:>7.3} fallback {fb:>4} \
                 ns/step {ns:>9.0} hash {h:016x}",
                on,
                evals as f64 / n as f64,
                cross as f64 / n as f64,
            );
        }
    }
}
