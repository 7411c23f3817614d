//! The RL env and the batch, from Rust: shields, autoreset, batch = singles, thread count.

use formation_core::env::{Env, EnvOptions, Mode, Shield};
use formation_core::scenario::builtin;
use formation_core::{Autoreset, BatchEnv};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn opts(shield: Shield) -> EnvOptions {
    EnvOptions { shield, max_cycles: Some(400), terminate_on_collision: false, ..EnvOptions::default() }
}

fn random_actions(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect()
}

#[test]
fn cbf_shield_keeps_a_random_policy_outside_every_obstacle_margin() {
    for name in ["paper_fig1_v0", "paper_fig2_v0"] {
        let sc = builtin::load(name).unwrap();
        let mut env = Env::new(sc, opts(Shield::Cbf)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut min_clear = f64::INFINITY;
        for _ in 0..400 {
            env.step(&random_actions(&mut rng, 6)).unwrap();
            min_clear = env.outputs().clearance.iter().copied().fold(min_clear, f64::min);
        }
        // h = clearance - cbf_margin >= 0, up to rounding.
        assert!(min_clear >= env.options().cbf_margin - 1e-9, "{name}: clearance {min_clear}");
    }
}

#[test]
fn residual_mode_with_zero_actions_is_the_paper_law() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let mut env = Env::new(sc.clone(), EnvOptions { mode: Mode::Residual, ..opts(Shield::None) }).unwrap();
    for _ in 0..200 {
        env.step(&[0.0; 6]).unwrap();
    }
    let mut spec = sc.spec().clone();
    spec.sim.t_final = 2.0;
    let tr = formation_core::simulate(&formation_core::Scenario::new(spec).unwrap()).unwrap();
    assert_eq!(&env.state().y[..6], &tr.p[tr.p.len() - 6..]);
}

fn run_batch(threads: usize, steps: usize) -> (Vec<f32>, Vec<f64>, usize) {
    let sc = builtin::load("paper_fig2_v0").unwrap();
    let o = EnvOptions { reset_noise: 0.2, max_cycles: Some(25), ..EnvOptions::default() };
    let b = 5;
    let mut batch = BatchEnv::new(sc, o, b, threads, Autoreset::NextStep).unwrap();
    let k = batch.num_agents();
    let mut out = batch.buffers();
    let seeds: Vec<u64> = (0..b as u64).collect();
    batch.reset(&seeds, &[], out.outputs()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut ends = 0;
    let mut trace_obs = vec![];
    let mut trace_rew = vec![];
    for _ in 0..steps {
        let a = random_actions(&mut rng, b * k * 2);
        batch.step(&a, out.outputs()).unwrap();
        ends += out.truncated.iter().filter(|&&x| x).count();
        trace_obs.extend_from_slice(&out.obs);
        trace_rew.extend_from_slice(&out.reward);
    }
    (trace_obs, trace_rew, ends)
}

#[test]
fn batch_results_do_not_depend_on_threads_and_autoreset_happens() {
    let (o1, r1, e1) = run_batch(1, 120);
    let (o2, r2, e2) = run_batch(2, 120);
    assert_eq!(o1, o2);
    assert_eq!(r1, r2);
    assert_eq!(e1, e2);
    assert!(e1 >= 5 * 4, "expected autoresets, saw {e1} episode ends");
}

#[test]
fn non_finite_action_is_an_error_naming_the_agent_not_a_panic() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let mut env = Env::new(sc, EnvOptions::default()).unwrap();
    let e = env.step(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]).unwrap_err().to_string();
    assert!(e.contains("agent_1") && e.contains("finite"), "{e}");
}
