//! The integrators under what policies and users do wrong: robots driven into obstacles, stiff
//! gains, oversized runs.

use std::time::Instant;

use formation_core::env::{Env, EnvOptions, Mode, Shield};
use formation_core::error::Error;
use formation_core::scenario::{builtin, Method};
use formation_core::{simulate, Scenario, Vec2};

fn fails(sc: &Scenario) -> Error {
    match simulate(sc) {
        Ok(_) => panic!("{}: expected an error", sc.name()),
        Err(e) => e,
    }
}

fn with_sim(sc: &Scenario, f: impl FnOnce(&mut formation_core::scenario::SimSpec)) -> Scenario {
    let mut spec = sc.spec().clone();
    f(&mut spec.sim);
    Scenario::new(spec).unwrap()
}

fn layouts() -> Vec<(String, Scenario)> {
    let mut v: Vec<(String, Scenario)> =
        ["paper_fig1_v0", "paper_fig2_v0"].iter().map(|n| (n.to_string(), builtin::load(n).unwrap())).collect();
    for f in ["random_sparse_v0", "random_dense_v0", "random_large_v0", "corridor_v0"] {
        let fam = builtin::family(f).unwrap();
        for seed in [1u64, 2] {
            v.push((format!("{f}#{seed}"), fam.sample(seed).unwrap().scenario));
        }
    }
    v
}

/// The adversarial policy: every robot at full speed toward the centre of its nearest obstacle.
fn at_nearest_obstacle(env: &Env) -> Vec<f64> {
    let sc = env.scenario();
    let y = &env.state().y;
    let mut a = vec![];
    for &i in env.controlled() {
        let p = Vec2::new(y[2 * i], y[2 * i + 1]);
        let o = sc
            .obstacles
            .iter()
            .min_by(|a, b| ((a.center - p).norm() - a.radius).total_cmp(&((b.center - p).norm() - b.radius)))
            .unwrap();
        let d = o.center - p;
        let dir = if d.norm() > 0.0 { d / d.norm() } else { Vec2::new(1.0, 0.0) };
        a.extend([dir.x, dir.y]);
    }
    a
}

#[test]
fn a_robot_driven_into_an_obstacle_is_a_collision_not_an_error() {
    let modes = [(Mode::Replace, Shield::None), (Mode::Residual, Shield::None), (Mode::Replace, Shield::Paper)];
    for (name, base) in layouts() {
        for method in [Method::Rk4, Method::Dopri5] {
            let sc = with_sim(&base, |s| s.integrator = method);
            for (mode, shield) in modes {
                let opts = EnvOptions {
                    mode,
                    shield,
                    terminate_on_collision: false,
                    max_cycles: Some(150),
                    ..EnvOptions::default()
                };
                let mut env = Env::new(sc.clone(), opts).unwrap();
                env.reset(Some(0)).unwrap();
                let mut collided = false;
                for t in 0..150 {
                    let a = at_nearest_obstacle(&env);
                    if let Err(e) = env.step(&a) {
                        panic!("{name} {method:?} {mode:?} {shield:?}: step {t}: {e}");
                    }
                    collided |= env.collision;
                    assert!(env.state().y.iter().all(|x| x.is_finite()), "{name}: non-finite state");
                }
                if mode == Mode::Replace && shield == Shield::None {
                    assert!(collided, "{name} {method:?}: the policy should reach an obstacle");
                }
            }
        }
    }
}

#[test]
fn stiff_gains_fail_fast_with_the_work_budget_named() {
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    spec.gains.c_f = 1e9;
    spec.sim.integrator = Method::Dopri5;
    let sc = Scenario::new(spec).unwrap();
    let t0 = Instant::now();
    let e = fails(&sc);
    let secs = t0.elapsed().as_secs_f64();
    assert!(matches!(e, Error::Diverged { .. }), "{e}");
    assert!(e.to_string().contains("sim.max_rhs_evals"), "{e}");
    assert!(secs < 10.0, "took {secs} s");
    // RK4 at its fixed step is unstable there: the state blows up, also a divergence.
    let sc = with_sim(&sc, |s| s.integrator = Method::Rk4);
    let e = fails(&sc);
    assert!(matches!(e, Error::Diverged { .. }), "{e}");
}

#[test]
fn the_work_budget_is_per_env_step_and_configurable() {
    let base = builtin::load("paper_fig1_v0").unwrap();
    for method in [Method::Rk4, Method::Dopri5] {
        let sc = with_sim(&base, |s| s.integrator = method);
        let used = simulate(&sc).unwrap().metrics.integrator.max_step_rhs_evals;
        assert!(used > 0);
        let tight = with_sim(&sc, |s| s.max_rhs_evals = used - 1);
        let e = fails(&tight);
        assert!(e.to_string().contains(&format!("sim.max_rhs_evals = {}", used - 1)), "{e}");
        let exact = with_sim(&sc, |s| s.max_rhs_evals = used);
        simulate(&exact).unwrap();
    }
}

/// A valid scenario of n robots on a ring graph, far from its one obstacle.
fn ring(n: usize, t_final: f64) -> Scenario {
    let agents: Vec<String> = (0..n).map(|i| format!(r#"{{"position": [{}, {}]}}"#, i as f64, 50.0)).collect();
    let offsets: Vec<String> = (0..n).map(|i| format!("[{}, 0]", i as f64)).collect();
    let edges: Vec<String> = (0..n).map(|i| format!("[{i}, {}]", (i + 1) % n)).collect();
    let text = format!(
        r#"{{"name": "ring", "agents": [{}], "formation": {{"offsets": [{}]}},
            "graph": {{"edges": [{}]}}, "obstacles": [{{"center": [-30, -30], "radius": 1}}], "r_safe": 0.5, "goal": [0, 0],
            "gains": {{"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10}},
            "sim": {{"t_final": {t_final}}}}}"#,
        agents.join(", "),
        offsets.join(", "),
        edges.join(", ")
    );
    Scenario::from_json(&text).unwrap()
}

#[test]
fn a_run_over_the_recorded_sample_limit_is_refused_before_allocating() {
    use formation_core::run::sim::{Simulator, MAX_RECORDED_VALUES};
    // 200 robots over 2e5 s: 2e7 samples of 805 values (today: a 64 GB reservation, an abort).
    let sc = ring(200, 2e5);
    let t0 = Instant::now();
    let e = fails(&sc);
    assert!(matches!(e, Error::Limit { ref path, .. } if path == "sim.t_final"), "{e}");
    assert!(e.to_string().contains(&MAX_RECORDED_VALUES.to_string()), "{e}");
    assert!(t0.elapsed().as_secs_f64() < 1.0);
    // The limit counts N: 3 robots may run longer than 200.
    let n3 = with_sim(&builtin::load("paper_fig1_v0").unwrap(), |s| s.t_final = 20_000.0);
    assert!(Simulator::new(n3).is_ok());
    let n200 = ring(200, 20_000.0);
    assert!(Simulator::new(n200).is_err());
    assert!(Simulator::new(ring(200, 30.0)).is_ok());
}
