//! Whole-run claims: every shipped scenario validates, runs are deterministic, and the
//! reference law does on the paper's scenarios what the paper describes.

use formation_core::{scenario::builtin, simulate, Scenario, ScenarioSpec};

#[test]
fn every_file_in_envs_parses_and_validates() {
    let names = builtin::names();
    assert!(names.contains(&"paper_fig1_v0") && names.contains(&"paper_fig2_v0"), "{names:?}");
    for name in names {
        let sc = builtin::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(sc.name(), name, "file name and \"name\" field differ");
        // The resolved form round-trips.
        let again = Scenario::from_json(&sc.to_json()).unwrap();
        assert_eq!(again.spec(), sc.spec());
    }
}

#[test]
fn same_scenario_same_trajectory_bit_for_bit() {
    for name in ["paper_fig1_v0", "paper_fig2_v0"] {
        for method in ["rk4", "dopri5"] {
            let mut spec: ScenarioSpec = builtin::load(name).unwrap().spec().clone();
            spec.sim.integrator = serde_json::from_str(&format!("\"{method}\"")).unwrap();
            spec.sim.t_final = 10.0;
            let sc = Scenario::new(spec).unwrap();
            let a = simulate(&sc).unwrap();
            let b = simulate(&sc).unwrap();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.p), bits(&b.p), "{name} {method}: positions differ");
            assert_eq!(bits(&a.zeta), bits(&b.zeta), "{name} {method}: zeta differs");
            assert_eq!(a.metrics, b.metrics, "{name} {method}: metrics differ");
        }
    }
}

#[test]
fn different_initial_state_different_trajectory() {
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    let a = simulate(&Scenario::new(spec.clone()).unwrap()).unwrap();
    spec.agents[0].position[0] += 1e-3;
    let b = simulate(&Scenario::new(spec).unwrap()).unwrap();
    assert_ne!(a.p, b.p);
}

fn entered(m: &formation_core::run::metrics::Metrics, agent: usize, obstacle: usize) -> bool {
    m.annulus_events.iter().any(|e| e.agent == agent && e.obstacle == obstacle && e.kind == "enter")
}

#[test]
fn paper_fig1_only_agent_0_comes_near_and_avoids_both_obstacles() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    let tr = simulate(&sc).unwrap();
    let m = &tr.metrics;
    for k in 0..2 {
        assert!(entered(m, 0, k), "agent_0 never entered the annulus of obstacle {k}");
        assert!(m.min_clearance[0][k] <= sc.r_safe && m.min_clearance[0][k] > 0.0, "{:?}", m.min_clearance);
        for i in 1..3 {
            assert!(m.min_clearance[i][k] > sc.r_safe, "agent_{i} came within r_safe of O{k}: {:?}", m.min_clearance);
        }
    }
    assert!(m.collisions.is_empty(), "{:?}", m.collisions);
    assert!(m.formation_error_final < 1e-3, "formation error {}", m.formation_error_final);
    assert!(m.centroid_distance_final < 1e-3, "centroid distance {}", m.centroid_distance_final);
    assert!(m.time_to_converge.is_some());
    assert_eq!(m.assumption_2_1_violation_time, 0.0);
}

#[test]
fn paper_fig2_agent_0_avoids_o1_agent_1_avoids_o2_centroid_crosses_o1() {
    let sc = builtin::load("paper_fig2_v0").unwrap();
    let tr = simulate(&sc).unwrap();
    let m = &tr.metrics;
    let r = sc.r_safe;
    assert!(entered(m, 0, 0) && m.min_clearance[0][1] > r, "{:?}", m.min_clearance);
    assert!(entered(m, 1, 1) && m.min_clearance[1][0] > r, "{:?}", m.min_clearance);
    assert!(m.min_clearance[2].iter().all(|&d| d > r), "{:?}", m.min_clearance);
    assert!(m.collisions.is_empty(), "{:?}", m.collisions);
    // The centroid passes through O1 (Assumption 2.2).
    let o1 = sc.obstacles[0];
    let n = sc.num_agents();
    let closest = (0..tr.t.len())
        .map(|k| {
            let (mut cx, mut cy) = (0.0, 0.0);
            for i in 0..n {
                cx += tr.p[(k * n + i) * 2] / n as f64;
                cy += tr.p[(k * n + i) * 2 + 1] / n as f64;
            }
            ((cx - o1.center.x).powi(2) + (cy - o1.center.y).powi(2)).sqrt()
        })
        .fold(f64::INFINITY, f64::min);
    assert!(closest < o1.radius, "centroid stays {closest} from O1's centre (radius {})", o1.radius);
    assert!(m.formation_error_final < 1e-3 && m.centroid_distance_final < 1e-3, "{m:?}");
}

#[test]
fn sliding_mode_work_is_bounded_and_counted() {
    // Start the group straight at both obstacles: agents ride the annulus rims.
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    spec.agents = vec![[7.0, 10.0], [7.0, 13.0], [5.0, 10.0]]
        .into_iter()
        .map(|p| formation_core::scenario::AgentSpec { position: p, zeta: [0.0, 0.0] })
        .collect();
    spec.sim.t_final = 10.0;
    // The located-crossing integrator alone (no sliding treatment) falls back after max_events.
    let mut plain = spec.clone();
    plain.sim.exact_free_space = false;
    let sc = Scenario::new(plain).unwrap();
    let tr = simulate(&sc).unwrap();
    let s = tr.metrics.integrator;
    assert!(s.fallback_steps > 0, "expected the sliding-mode fallback to engage: {s:?}");
    assert_eq!(s.sliding_entries, 0, "{s:?}");
    // By construction: at most max_events located crossings per substep, each costing at most
    // 2 + 61 partial RK4 steps of 3 evaluations, plus the step itself (4) and the fallback (4).
    let substeps = sc.steps as f64 * sc.sim().substeps as f64;
    let per_substep = s.rhs_evals as f64 / substeps;
    let bound = (sc.sim().max_events as f64 + 1.0) * (4.0 + 1.0 + 3.0 * 63.0) + 4.0;
    assert!(per_substep < bound, "work per substep {per_substep} above the bound {bound} ({s:?})");
    assert!(s.crossings > 1000, "not a sliding run: {s:?}");
    // The default slides on the rims instead: no fallback, a tenth of the crossings.
    let fast = simulate(&Scenario::new(spec).unwrap()).unwrap().metrics.integrator;
    assert!(fast.sliding_entries >= 1 && fast.fallback_steps == 0, "{fast:?}");
    assert!(fast.crossings * 10 < s.crossings && fast.rhs_evals < s.rhs_evals, "{fast:?} vs {s:?}");
}
