//! Bad scenarios give errors that name the field and the value.

use formation_core::{scenario::builtin, Autoreset, BatchEnv, Env, EnvOptions, Error, Family, Scenario};
use serde_json::{json, Value};

fn base() -> Value {
    serde_json::from_str(builtin::text("paper_fig1_v0").unwrap()).unwrap()
}

fn err(v: Value) -> String {
    match Scenario::from_json(&v.to_string()) {
        Ok(_) => panic!("accepted: {v}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn malformed_json_names_the_place() {
    let e = Scenario::from_json("{\"name\": \"x\",").unwrap_err();
    assert!(matches!(e, Error::Parse { .. }), "{e:?}");
}

#[test]
fn unknown_field_is_an_error_with_its_path() {
    let mut v = base();
    v["gains"]["c_q"] = json!(1.0);
    let e = err(v);
    assert!(e.starts_with("gains") && e.contains("c_q"), "{e}");
}

#[test]
fn wrong_array_length_names_the_field() {
    let mut v = base();
    v["agents"][1]["position"] = json!([1.0, 2.0, 3.0]);
    let e = err(v);
    assert!(e.contains("agents[1].position"), "{e}");
    let mut v = base();
    v["formation"]["offsets"] = json!([[0, 0], [0, 3]]);
    let e = err(v);
    assert!(e.contains("formation.offsets") && e.contains("expected 3") && e.contains("got 2"), "{e}");
}

#[test]
fn non_positive_radius_and_gain() {
    let mut v = base();
    v["obstacles"][1]["radius"] = json!(-0.5);
    assert!(err(v).contains("obstacles[1].radius: must be > 0, got -0.5"));
    let mut v = base();
    v["gains"]["c_zeta"] = json!(0);
    assert!(err(v).contains("gains.c_zeta: must be > 0, got 0"));
}

#[test]
fn agent_inside_obstacle_names_both() {
    let mut v = base();
    v["agents"][2]["position"] = json!([1.2, 4.1]);
    let e = err(v);
    assert!(e.contains("agents[2].position") && e.contains("agent 2") && e.contains("obstacles[1]"), "{e}");
}

#[test]
fn t_final_must_be_a_multiple_of_dt() {
    let mut v = base();
    v["sim"]["t_final"] = json!(1.005);
    v["sim"]["dt"] = json!(0.01);
    assert!(err(v).contains("sim.t_final"));
}

#[test]
fn coordinates_beyond_the_documented_bound_are_refused_not_overflowed() {
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    spec.agents[0].position = [1e308, 0.0];
    let e = Scenario::new(spec).unwrap_err().to_string();
    assert_eq!(e, "agents[0].position[0]: must be within +-1e6, got 1e308");
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    spec.obstacles[0].radius = 1e300;
    let e = Scenario::new(spec).unwrap_err().to_string();
    assert!(e.starts_with("obstacles[0].radius: must be <= 1e6"), "{e}");
}

/// The error of a scenario that differs from paper_fig1_v0 in `sim.<key>` alone.
fn sim_err(key: &str, value: Value) -> Error {
    let mut v = base();
    v["sim"][key] = value;
    Scenario::from_json(&v.to_string()).unwrap_err()
}

#[test]
fn every_count_of_the_sim_section_that_must_be_positive_is_refused_at_load() {
    // Each was accepted (or, for max_rhs_evals, failed only at the first step that was not
    // exact: a Diverged error at t = 0.17 s on paper_fig1_v0) before it was checked here.
    for (key, want) in [
        ("max_rhs_evals", "sim.max_rhs_evals: must be >= 1, got 0"),
        ("substeps", "sim.substeps: must be in 1..=10000, got 0"),
        ("max_events", "sim.max_events: must be >= 1, got 0"),
    ] {
        let e = sim_err(key, json!(0));
        assert!(matches!(e, Error::Invalid { .. }), "{key}: {e:?}");
        assert_eq!(e.to_string(), want);
    }
}

#[test]
fn a_work_budget_below_one_rk4_step_and_a_substep_count_beyond_the_bound_are_refused() {
    // rk4 at 8 substeps needs 32 evaluations per env step: a budget of 31 could never be met.
    let e = sim_err("max_rhs_evals", json!(31)).to_string();
    assert!(e.starts_with("sim.max_rhs_evals: must be >= 32") && e.ends_with("got 31"), "{e}");
    let mut v = base();
    v["sim"]["max_rhs_evals"] = json!(32);
    Scenario::from_json(&v.to_string()).unwrap();
    // dopri5 has no fixed count per step; 1 is accepted (and fails at its first step, naming it).
    let mut v = base();
    v["sim"]["integrator"] = json!("dopri5");
    v["sim"]["max_rhs_evals"] = json!(1);
    Scenario::from_json(&v.to_string()).unwrap();
    let e = sim_err("substeps", json!(4_000_000_000u32)).to_string();
    assert_eq!(e, "sim.substeps: must be in 1..=10000, got 4000000000");
}

fn family_base() -> Value {
    serde_json::from_str(builtin::text("random_sparse_v0").unwrap()).unwrap()
}

fn family_err(v: Value) -> Error {
    match Family::from_json(&v.to_string()) {
        Ok(_) => panic!("accepted: {v}"),
        Err(e) => e,
    }
}

#[test]
fn a_family_refuses_a_bad_sim_metrics_or_reward_section_at_load_not_at_a_draw() {
    for (key, value, want) in [
        ("max_rhs_evals", json!(0), "sim.max_rhs_evals: must be >= 1, got 0"),
        ("substeps", json!(0), "sim.substeps: must be in 1..=10000, got 0"),
        ("max_events", json!(0), "sim.max_events: must be >= 1, got 0"),
        ("dt", json!(0), "sim.dt: must be > 0, got 0"),
    ] {
        let mut v = family_base();
        v["sim"][key] = value;
        let e = family_err(v);
        assert!(matches!(e, Error::Invalid { .. }), "{key}: {e:?}");
        assert_eq!(e.to_string(), want);
    }
    let mut v = family_base();
    v["metrics"] = json!({"converge_tol": 0});
    assert_eq!(family_err(v).to_string(), "metrics.converge_tol: must be > 0, got 0");
    let mut v = family_base();
    v["reward"] = json!({"success": 1e7});
    assert_eq!(family_err(v).to_string(), "reward.success: must be within +-1e6, got 1e7");
}

#[test]
fn a_family_refuses_zero_robots_and_zero_draws() {
    let mut v = family_base();
    v["agents"] = json!(0);
    assert_eq!(family_err(v).to_string(), "agents: must lie in [1, 10000], got [0, 0]");
    let mut v = family_base();
    v["max_draws"] = json!(0);
    assert_eq!(family_err(v).to_string(), "max_draws: must be in 1..=100000, got 0");
    let mut v = family_base();
    v["graph"] = json!({"kinds": ["random"], "max_degree": 0});
    assert!(family_err(v).to_string().starts_with("graph.max_degree: must be >= 2"));
}

#[test]
fn env_options_and_batch_sizes_that_must_be_positive_are_refused_when_read() {
    let sc = || builtin::load("paper_fig1_v0").unwrap();
    let opts = |f: fn(&mut EnvOptions)| {
        let mut o = EnvOptions::default();
        f(&mut o);
        o
    };
    for (o, want) in [
        (opts(|o| o.action_repeat = 0), "options.action_repeat: must be in 1..=10000, got 0"),
        (opts(|o| o.max_cycles = Some(0)), "options.max_cycles: must be >= 1, got 0"),
        (opts(|o| o.controlled = Some(vec![])), "options.controlled: must name at least one agent"),
    ] {
        let Err(e) = Env::new(sc(), o) else { panic!("accepted: {want}") };
        assert!(matches!(e, Error::Options { .. }), "{e:?}");
        assert_eq!(e.to_string(), want);
    }
    let Err(e) = BatchEnv::new(sc(), EnvOptions::default(), 0, 1, Autoreset::NextStep) else { panic!("accepted") };
    assert!(matches!(e, Error::Options { .. }), "{e:?}");
    assert_eq!(e.to_string(), "num_envs: must be >= 1, got 0");
    // 0 threads means all cores.
    let b = BatchEnv::new(sc(), EnvOptions::default(), 2, 0, Autoreset::NextStep).unwrap();
    assert!(b.threads() >= 1);
}
