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
fn a_batch_too_large_for_the_caches_prefetches_and_each_env_is_its_single_run() {
    // Leaf edges (16 envs) and the ends: the loop that asks for the next envs' lines must
    // step every env with its own actions and outputs.
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let o = EnvOptions { reset_noise: 0.2, max_cycles: Some(20), ..EnvOptions::default() };
    // Just over the host's threshold (its last-level cache), a multiple of the leaf.
    let probe = BatchEnv::new(sc.clone(), o.clone(), 16, 1, Autoreset::NextStep).unwrap();
    assert!(!probe.prefetches());
    let per_env = probe.footprint_per_env();
    let b = (formation_core::env::batch::prefetch_above() / per_env + 1).next_multiple_of(16);
    let mut batch = BatchEnv::new(sc.clone(), o.clone(), b, 2, Autoreset::NextStep).unwrap();
    assert!(batch.prefetches());
    let smaller = BatchEnv::new(sc.clone(), o.clone(), b - 32, 2, Autoreset::NextStep).unwrap();
    assert!(!smaller.prefetches(), "{} envs of {per_env} bytes", b - 32);
    let k = batch.num_agents();
    let mut out = batch.buffers();
    let seeds: Vec<u64> = (0..b as u64).collect();
    batch.reset(&seeds, &[], out.outputs()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let actions: Vec<Vec<f64>> = (0..30).map(|_| random_actions(&mut rng, b * k * 2)).collect();
    for a in &actions {
        batch.step(a, out.outputs()).unwrap();
    }
    for e in [0, 1, 2, 15, 16, 17, b / 2, b - 2, b - 1] {
        let mut one = BatchEnv::new(sc.clone(), o.clone(), 1, 1, Autoreset::NextStep).unwrap();
        assert!(!one.prefetches());
        let mut o1 = one.buffers();
        one.reset(&[e as u64], &[], o1.outputs()).unwrap();
        for a in &actions {
            one.step(&a[e * k * 2..(e + 1) * k * 2], o1.outputs()).unwrap();
        }
        let w = o1.obs.len();
        assert_eq!(&out.obs[e * w..(e + 1) * w], &o1.obs[..], "env {e}");
        assert_eq!(&out.reward[e * k..(e + 1) * k], &o1.reward[..], "env {e}");
    }
}

#[test]
fn non_finite_action_is_an_error_naming_the_agent_not_a_panic() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let mut env = Env::new(sc, EnvOptions::default()).unwrap();
    let e = env.step(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]).unwrap_err().to_string();
    assert!(e.contains("agent_1") && e.contains("finite"), "{e}");
}

#[test]
fn action_repeat_is_repeating_step_with_rewards_summed_and_flags_ored() {
    let sc = builtin::load("paper_fig2_v0").unwrap();
    let base = EnvOptions { reset_noise: 0.1, max_cycles: Some(100), shield: Shield::Cbf, ..EnvOptions::default() };
    let mut one = Env::new(sc.clone(), base.clone()).unwrap();
    let mut rep = Env::new(sc, EnvOptions { action_repeat: 3, ..base }).unwrap();
    one.reset(Some(5)).unwrap();
    rep.reset(Some(5)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut decisions = 0;
    while !(rep.terminated || rep.truncated) {
        let a = random_actions(&mut rng, 6);
        rep.step(&a).unwrap();
        let mut sum = vec![0.0; 3];
        let mut clear = vec![f64::INFINITY; 3];
        let mut collision = false;
        for _ in 0..3 {
            one.step(&a).unwrap();
            let o = one.outputs();
            for c in 0..3 {
                sum[c] += o.reward[c];
                clear[c] = clear[c].min(o.clearance[c]);
            }
            collision |= one.collision;
            if one.terminated || one.truncated {
                break;
            }
        }
        decisions += 1;
        assert_eq!(rep.state().y, one.state().y, "decision {decisions}");
        assert_eq!(rep.outputs().reward, sum, "decision {decisions}");
        assert_eq!(rep.outputs().clearance, clear, "decision {decisions}");
        assert_eq!(rep.collision, collision);
        assert_eq!(rep.outputs().obs, one.outputs().obs);
        assert_eq!((rep.terminated, rep.truncated), (one.terminated, one.truncated));
    }
    // 100 steps in decisions of 3: the last decision stops at the episode's end (step 100).
    assert_eq!(decisions, 34);
    assert_eq!(one.cycles(), 100);
}

#[test]
fn residual_scale_sets_the_speed_of_a_unit_residual() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let o = |s| EnvOptions { mode: Mode::Residual, residual_scale: s, ..EnvOptions::default() };
    let mut a = Env::new(sc.clone(), o(Some(0.5))).unwrap();
    let mut b = Env::new(sc.clone(), o(None)).unwrap();
    a.step(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    b.step(&[0.05, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    assert_eq!(a.state().y, b.state().y, "0.5 m/s x 1 == 10 m/s x 0.05");
    let e = Env::new(sc, EnvOptions { residual_scale: Some(1.0), ..EnvOptions::default() }).unwrap_err();
    assert!(e.to_string().starts_with("options.residual_scale: applies to mode 'residual' only"), "{e}");
}

#[test]
fn steer_mode_with_zero_actions_is_the_law_and_with_cbf_the_zero_residual() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    for shield in [Shield::None, Shield::Cbf] {
        let mut steer = Env::new(sc.clone(), EnvOptions { mode: Mode::Steer, ..opts(shield) }).unwrap();
        let mut residual = Env::new(sc.clone(), EnvOptions { mode: Mode::Residual, ..opts(shield) }).unwrap();
        for _ in 0..300 {
            steer.step(&[0.0; 6]).unwrap();
            residual.step(&[0.0; 6]).unwrap();
        }
        assert_eq!(steer.state().y, residual.state().y, "{shield:?}");
        assert!(steer.state().y[6..12].iter().any(|z| z.abs() > 1e-3), "zeta was never excited: no test");
    }
}

#[test]
fn steer_mode_adds_the_turned_and_scaled_zeta_minus_zeta() {
    // Same state, then one step: steer (a0, a1) == residual with v = (1 + a1) R(a0 pi/2) zeta - zeta.
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let residual_opts = EnvOptions { mode: Mode::Residual, residual_scale: Some(1e3), ..opts(Shield::None) };
    let mut steer = Env::new(sc.clone(), EnvOptions { mode: Mode::Steer, ..opts(Shield::None) }).unwrap();
    let mut residual = Env::new(sc, residual_opts).unwrap();
    for _ in 0..300 {
        steer.step(&[0.0; 6]).unwrap();
        residual.step(&[0.0; 6]).unwrap();
    }
    let y = steer.state().y.clone();
    let (a0, a1) = (0.5, -1.0);
    let mut v = vec![0.0; 6];
    for i in 0..3 {
        let (zx, zy) = (y[6 + 2 * i], y[6 + 2 * i + 1]);
        let (s, c) = (a0 * std::f64::consts::FRAC_PI_2).sin_cos();
        let k = 1.0 + a1;
        v[2 * i] = (k * (c * zx - s * zy) - zx) / 1e3;
        v[2 * i + 1] = (k * (s * zx + c * zy) - zy) / 1e3;
    }
    steer.step(&[a0, a1, a0, a1, a0, a1]).unwrap();
    residual.step(&v).unwrap();
    let moved = (0..6).map(|j| (steer.state().y[j] - y[j]).abs()).fold(0.0, f64::max);
    let diff = (0..6).map(|j| (steer.state().y[j] - residual.state().y[j]).abs()).fold(0.0, f64::max);
    assert!(moved > 1e-4 && diff < 1e-12 * (1.0 + moved), "moved {moved}, differs by {diff}");
}

#[test]
fn steer_mode_rejects_the_paper_shield_by_name() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let e = Env::new(sc, EnvOptions { mode: Mode::Steer, shield: Shield::Paper, ..EnvOptions::default() }).unwrap_err();
    assert!(
        e.to_string().starts_with("options.shield: 'paper' adds zeta_i") && e.to_string().contains("'steer'"),
        "{e}"
    );
}
