//! The most right-hand-side evaluations one env step uses (`sim.max_rhs_evals` is set well
//! above it): `simulate` under the paper's law, and env rollouts with random actions and with a
//! policy driving every robot at its nearest obstacle, on both paper scenarios and 20 layouts
//! of each family, under rk4 and dopri5.
//!
//! ```text
//! cargo run --release -q -p formation-dev --bin work_per_step
//! ```

use formation_core::env::{Env, EnvOptions};
use formation_core::scenario::{builtin, Method};
use formation_core::{simulate, Scenario, Vec2};

fn with_method(sc: &Scenario, m: Method) -> Scenario {
    let mut spec = sc.spec().clone();
    spec.sim.integrator = m;
    Scenario::new(spec).unwrap()
}

fn main() {
    let mut layouts: Vec<(String, Scenario)> =
        ["paper_fig1_v0", "paper_fig2_v0"].iter().map(|n| (n.to_string(), builtin::load(n).unwrap())).collect();
    for f in builtin::family_names() {
        let fam = builtin::family(f).unwrap();
        for seed in 0..20u64 {
            layouts.push((format!("{f}#{seed}"), fam.sample(seed).unwrap().scenario));
        }
    }
    for m in [Method::Rk4, Method::Dopri5] {
        let (mut sim_max, mut rand_max, mut adv_max) = ((0, String::new()), (0, String::new()), (0, String::new()));
        for (name, base) in &layouts {
            let sc = with_method(base, m);
            let used = simulate(&sc).map(|t| t.metrics.integrator.max_step_rhs_evals).unwrap_or(u64::MAX);
            if used > sim_max.0 {
                sim_max = (used, name.clone());
            }
            for adversarial in [false, true] {
                let opts = EnvOptions {
                    terminate_on_collision: false,
                    record_metrics: true,
                    max_cycles: Some(500),
                    ..EnvOptions::default()
                };
                let mut env = Env::new(sc.clone(), opts).unwrap();
                env.reset(Some(1)).unwrap();
                let mut state = 0x9e3779b97f4a7c15u64;
                for _ in 0..500 {
                    let y = env.state().y.clone();
                    let a: Vec<f64> = env
                        .controlled()
                        .to_vec()
                        .iter()
                        .flat_map(|&i| {
                            if adversarial {
                                let p = Vec2::new(y[2 * i], y[2 * i + 1]);
                                let o = env
                                    .scenario()
                                    .obstacles
                                    .iter()
                                    .min_by(|a, b| {
                                        ((a.center - p).norm() - a.radius)
                                            .total_cmp(&((b.center - p).norm() - b.radius))
                                    })
                                    .unwrap();
                                let d = (o.center - p) / (o.center - p).norm();
                                [d.x, d.y]
                            } else {
                                let mut r = || {
                                    state ^= state << 13;
                                    state ^= state >> 7;
                                    state ^= state << 17;
                                    (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
                                };
                                [r(), r()]
                            }
                        })
                        .collect();
                    if env.step(&a).is_err() {
                        println!("{name} {m:?} adversarial={adversarial}: error");
                        break;
                    }
                }
                let used = env.episode_metrics().unwrap().integrator.max_step_rhs_evals;
                let slot = if adversarial { &mut adv_max } else { &mut rand_max };
                if used > slot.0 {
                    *slot = (used, name.clone());
                }
            }
        }
        println!(
            "{m:?}: max rhs evals per env step: simulate {} ({}), random actions {} ({}), at the nearest obstacle {} ({})",
            sim_max.0, sim_max.1, rand_max.0, rand_max.1, adv_max.0, adv_max.1
        );
    }
}
