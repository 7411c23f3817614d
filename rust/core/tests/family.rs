//! Scenario families, the reference controllers and the bench runner.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use formation_core::env::batch::MAX_THREADS;
use formation_core::model::avoidance::boundary_distance;
use formation_core::run::bench::{run_episode, run_jobs, Finished, Job};
use formation_core::run::controller::Controller;
use formation_core::scenario::family::{Count, FamilySpec};
use formation_core::{scenario::builtin, simulate_with, Family};

const FAMILIES: [&str; 4] = ["random_sparse_v0", "random_dense_v0", "random_large_v0", "corridor_v0"];

#[test]
fn builtin_families_are_listed_apart_from_scenarios() {
    let fams = builtin::family_names();
    for f in FAMILIES {
        assert!(fams.contains(&f), "{f} missing from {fams:?}");
        assert!(!builtin::names().contains(&f));
        let e = builtin::load(f).unwrap_err().to_string();
        assert!(e.contains("is a scenario family"), "{e}");
    }
    assert!(builtin::family("paper_fig1_v0").unwrap_err().to_string().contains("not a scenario family"));
}

#[test]
fn same_seed_same_scenario_other_seed_other_scenario() {
    for f in FAMILIES {
        let fam = builtin::family(f).unwrap();
        let a = fam.sample(11).unwrap().scenario.to_json();
        let b = builtin::family(f).unwrap().sample(11).unwrap().scenario.to_json();
        assert_eq!(a, b, "{f}");
        let c = fam.sample(12).unwrap().scenario.to_json();
        assert_ne!(a, c, "{f}");
    }
}

#[test]
fn samples_obey_the_spec() {
    for f in FAMILIES {
        let fam = builtin::family(f).unwrap();
        let spec: &FamilySpec = fam.spec();
        let (nlo, nhi) = match spec.agents {
            Count::Fixed(x) => (x, x),
            Count::Uniform([a, b]) => (a, b),
        };
        let mut total_draws = 0;
        for seed in 0..40 {
            let s = fam.sample(seed).unwrap();
            total_draws += s.draws;
            let sc = &s.scenario;
            let n = sc.num_agents() as u32;
            assert!((nlo..=nhi).contains(&n), "{f} seed {seed}: {n} agents");
            assert!(sc.num_obstacles() > 0);
            // Start and goal positions outside every safe annulus.
            let goal_pos: Vec<_> = sc.offsets.iter().map(|o| sc.goal + o).collect();
            for (p, q) in sc.initial_positions().iter().zip(&goal_pos) {
                for o in &sc.obstacles {
                    assert!(boundary_distance(*p, o) > sc.r_safe, "{f} seed {seed}: start too close");
                    assert!(boundary_distance(*q, o) > sc.r_safe, "{f} seed {seed}: goal too close");
                }
            }
            // Offsets centred: the goal is the formation's centroid.
            let mean = sc.offsets.iter().sum::<formation_core::Vec2>() / n as f64;
            assert!(mean.norm() < 1e-9);
            // Degree bound of the random kind (complete graphs exceed it only when n - 1 does).
            let md = sc.graph.max_degree();
            assert!(md <= spec.graph.max_degree.max(n - 1) as usize);
            assert_eq!(sc.gains.c_alpha, 400.0);
            assert_eq!(sc.sim().max_events, 4);
        }
        // The shipped families are not near their rejection limits.
        assert!(total_draws < 40 * 3, "{f}: {total_draws} draws for 40 seeds");
    }
}

fn impossible() -> String {
    // Ten 5 m obstacles, 1 m apart, on the segment itself: they cannot fit between start and goal.
    r#"{
      "family": "impossible_v0",
      "agents": 3,
      "formation": {"shapes": ["polygon"], "spacing": 2},
      "graph": {"kinds": ["complete"]},
      "obstacles": {"kind": "scatter", "count": 10, "radius": 5, "min_gap": 1, "lateral": 0},
      "start": {"center": [0, 14]},
      "gains": {"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10},
      "r_safe": 0.5
    }"#
    .to_string()
}

#[test]
fn an_impossible_spec_is_an_error_within_bounded_draws() {
    let fam = Family::from_json(&impossible()).unwrap();
    let t = Instant::now();
    let e = fam.sample(0).unwrap_err().to_string();
    assert!(t.elapsed().as_secs_f64() < 10.0, "took {:?}", t.elapsed());
    assert!(e.starts_with("family: impossible_v0: no valid layout in max_draws = 1000 draws for seed 0"), "{e}");
    assert!(e.contains("x an obstacle could not be placed (min_gap)"), "{e}");
}

#[test]
fn static_spec_errors_name_the_field() {
    let base = impossible();
    let cases = [
        (r#""agents": 3"#, r#""agents": [5, 3]"#, "agents: lower bound 5 > upper bound 3"),
        (r#""agents": 3"#, r#""agents": 0"#, "agents: must lie in [1, 10000], got [0, 0]"),
        (r#""radius": 5"#, r#""radius": -1"#, "obstacles.radius: must be > 0, got -1"),
        (r#""kind": "scatter""#, r#""kind": "corridor""#, "obstacles.width: is required for kind corridor"),
        (r#""shapes": ["polygon"]"#, r#""shapes": []"#, "formation.shapes: must list at least one shape"),
        (r#""shapes": ["polygon"]"#, r#""shapes": ["hexagon"]"#, "formation.shapes[0]: unknown value `hexagon`"),
        (r#""r_safe": 0.5"#, r#""r_safe": 0.5, "colour": 1"#, "unknown field `colour`"),
        (r#""kinds": ["complete"]"#, r#""kinds": ["random"], "max_degree": 1"#, "graph.max_degree: must be >= 2"),
    ];
    for (from, to, want) in cases {
        let text = base.replacen(from, to, 1);
        assert_ne!(text, base, "{from}");
        let e = Family::from_json(&text).unwrap_err().to_string();
        assert!(e.contains(want), "{to}: got {e:?}, want {want:?}");
    }
}

#[test]
fn baselines_behave_as_named() {
    let fam = builtin::family("random_sparse_v0").unwrap();
    let sc = fam.sample(2).unwrap().scenario;
    let n = sc.num_agents();

    let zero = simulate_with(&sc, Controller::Zero).unwrap();
    assert_eq!(&zero.p[zero.p.len() - 2 * n..], &zero.p[..2 * n], "zero: robots stay");
    assert_eq!(zero.metrics.control_effort, 0.0);

    let nd = simulate_with(&sc, Controller::PaperNoDiffusion).unwrap();
    assert!(nd.zeta.iter().all(|z| *z == 0.0), "no diffusion: zeta stays 0");

    let ni = Controller::PaperNoIntegral.scenario(&sc).unwrap();
    assert_eq!(ni.gains.c_i, 0.0);
    let ni = simulate_with(&sc, Controller::PaperNoIntegral).unwrap();
    assert!(ni.gamma.iter().any(|g| *g != 0.0), "gamma still integrates, with no effect");

    // CBF held over each step keeps h = d - margin >= 0 at every accepted point (convexity).
    for seed in 0..15 {
        let sc = fam.sample(seed).unwrap().scenario;
        let tr = simulate_with(&sc, Controller::NominalCbf).unwrap();
        assert!(
            tr.metrics.min_clearance_overall >= formation_core::run::controller::CBF_MARGIN - 1e-9,
            "seed {seed}: clearance {}",
            tr.metrics.min_clearance_overall
        );
    }
}

#[test]
fn rows_do_not_depend_on_the_thread_count() {
    let fams = vec![builtin::family("random_sparse_v0").unwrap(), builtin::family("corridor_v0").unwrap()];
    let mut jobs = vec![];
    for f in 0..2 {
        for e in 0..3u64 {
            for c in Controller::ALL {
                jobs.push(Job { family: f, episode: e, seed: 100 + e, controller: c });
            }
        }
    }
    let run = |threads| run_jobs(&fams, &jobs, threads, &Finished::default(), &AtomicBool::new(false)).unwrap();
    let one = run(1);
    let two = run(2);
    assert_eq!(one, two);
    assert_eq!(one.len(), jobs.len());
    for (r, j) in one.iter().zip(&jobs) {
        assert_eq!((r.episode, r.seed, r.controller.as_str()), (j.episode, j.seed, j.controller.name()));
    }
    // A row is its episode: the same as running it alone.
    let alone = run_episode(&fams[1], 2, 102, Controller::Paper, &AtomicBool::new(false)).unwrap();
    assert_eq!(
        one.iter().find(|r| r.family == "corridor_v0" && r.episode == 2 && r.controller == "paper").unwrap(),
        &alone
    );
}

#[test]
fn a_cancelled_run_stops_with_an_error() {
    let fams = vec![builtin::family("random_sparse_v0").unwrap()];
    let jobs: Vec<Job> =
        (0..50).map(|e| Job { family: 0, episode: e, seed: e, controller: Controller::Paper }).collect();
    let cancel = AtomicBool::new(true);
    let finished = Finished::default();
    let e = run_jobs(&fams, &jobs, 2, &finished, &cancel).unwrap_err();
    assert!(e.to_string().contains("cancelled"), "{e}");
    assert_eq!(finished.count(), 0);
}

fn paper_jobs(episodes: u64) -> Vec<Job> {
    (0..episodes).map(|e| Job { family: 0, episode: e, seed: 300 + e, controller: Controller::Paper }).collect()
}

#[test]
fn rows_are_handed_over_as_they_finish_and_are_the_rows_returned() {
    let fams = vec![builtin::family("random_sparse_v0").unwrap()];
    let jobs = paper_jobs(12);
    let finished = Finished::default();
    let mut streamed = vec![];
    let rows = std::thread::scope(|s| {
        let run = s.spawn(|| run_jobs(&fams, &jobs, 2, &finished, &AtomicBool::new(false)).unwrap());
        let mut drains = 0;
        while !run.is_finished() {
            let got = finished.drain();
            drains += usize::from(!got.is_empty());
            streamed.extend(got);
            std::thread::sleep(Duration::from_millis(5));
        }
        streamed.extend(finished.drain());
        assert!(drains >= 2, "rows came in {drains} batch(es), not as they finished");
        run.join().unwrap()
    });
    assert_eq!(finished.count(), jobs.len());
    // Each job once, with its index; in job order they are the rows the run returns.
    streamed.sort_by_key(|(i, _)| *i);
    assert_eq!(streamed.iter().map(|(i, _)| *i).collect::<Vec<_>>(), (0..jobs.len()).collect::<Vec<_>>());
    assert_eq!(streamed.into_iter().map(|(_, r)| r).collect::<Vec<_>>(), rows);
}

#[test]
fn a_run_cancelled_midway_keeps_the_rows_that_finished() {
    let fams = vec![builtin::family("random_sparse_v0").unwrap()];
    let jobs = paper_jobs(40);
    let (finished, cancel) = (Finished::default(), AtomicBool::new(false));
    let result = std::thread::scope(|s| {
        let run = s.spawn(|| run_jobs(&fams, &jobs, 1, &finished, &cancel));
        while finished.count() < 3 && !run.is_finished() {
            std::thread::sleep(Duration::from_millis(1));
        }
        cancel.store(true, Ordering::Relaxed);
        run.join().unwrap()
    });
    assert!(result.unwrap_err().to_string().contains("cancelled"));
    let kept = finished.drain();
    assert!((3..jobs.len()).contains(&kept.len()), "{} rows kept", kept.len());
    for (i, row) in kept {
        let j = jobs[i];
        assert_eq!(row, run_episode(&fams[0], j.episode, j.seed, j.controller, &AtomicBool::new(false)).unwrap());
    }
}

#[test]
fn a_thread_count_over_the_limit_is_refused_at_once() {
    let fams = vec![builtin::family("random_sparse_v0").unwrap()];
    let t = Instant::now();
    let e =
        run_jobs(&fams, &paper_jobs(1), MAX_THREADS + 1, &Finished::default(), &AtomicBool::new(false)).unwrap_err();
    assert_eq!(e.to_string(), format!("threads: must be <= {MAX_THREADS} (0 = all cores), got {}", MAX_THREADS + 1));
    assert!(t.elapsed() < Duration::from_secs(1));
}

mod family_envs {
    use std::sync::Arc;

    use formation_core::env::{Env, EnvOptions};
    use formation_core::scenario::builtin;
    use formation_core::{Autoreset, BatchEnv};

    fn opts() -> EnvOptions {
        EnvOptions { max_cycles: Some(30), terminate_on_collision: false, ..EnvOptions::default() }
    }

    #[test]
    fn a_family_env_draws_the_layout_of_its_reset_seed() {
        let fam = Arc::new(builtin::family("random_n4_v0").unwrap());
        let mut env = Env::from_family(fam.clone(), opts()).unwrap();
        // 4 + 7 * 3 neighbour slots (complete graph on 4) + 3 * 2 obstacle slots.
        assert_eq!(env.obs_dim(), 4 + 21 + 6);
        env.reset(Some(17)).unwrap();
        assert_eq!(env.scenario().to_json(), fam.sample(17).unwrap().scenario.to_json());
        assert_eq!(env.layout().0, 17);
        let p0: Vec<f64> = env.scenario().initial_positions().iter().flat_map(|p| [p.x, p.y]).collect();
        assert_eq!(&env.state().y[..8], &p0[..]);
        let first = env.scenario().to_json();
        env.reset(None).unwrap();
        assert_ne!(env.scenario().to_json(), first, "an unseeded reset draws a new layout");
        assert_eq!(env.outputs().obs.len(), 4 * env.obs_dim());
    }

    #[test]
    fn a_family_with_varying_shape_is_refused_by_name() {
        let fam = Arc::new(builtin::family("random_sparse_v0").unwrap());
        let e = Env::from_family(fam, opts()).unwrap_err().to_string();
        assert!(
            e.starts_with(
                "agents: an env that draws its layouts from a family needs a fixed number of robots, got [3, 6]"
            ),
            "{e}"
        );
    }

    #[test]
    fn a_family_batch_equals_single_family_envs_through_autoresets() {
        let fam = builtin::family("random_n4_v0").unwrap();
        let b = 4;
        let mut batch = BatchEnv::from_family(fam.clone(), opts(), b, 2, Autoreset::NextStep).unwrap();
        let mut singles: Vec<Env> = (0..b).map(|_| Env::from_family(Arc::new(fam.clone()), opts()).unwrap()).collect();
        let (k, od) = (batch.num_agents(), batch.obs_dim());
        let mut out = batch.buffers();
        let seeds: Vec<u64> = (40..40 + b as u64).collect();
        batch.reset(&seeds, &[], out.outputs()).unwrap();
        for (e, s) in singles.iter_mut().zip(&seeds) {
            e.reset(Some(*s)).unwrap();
        }
        let mut ended = vec![false; b];
        let mut layouts = std::collections::BTreeSet::new();
        for step in 0..100 {
            let a: Vec<f64> = (0..b * k * 2).map(|j| ((j * 7 + step * 3) % 11) as f64 / 5.0 - 1.0).collect();
            batch.step(&a, out.outputs()).unwrap();
            for (j, e) in singles.iter_mut().enumerate() {
                if ended[j] {
                    e.reset(None).unwrap();
                    ended[j] = false;
                } else {
                    e.step(&a[j * k * 2..(j + 1) * k * 2]).unwrap();
                    ended[j] = e.terminated || e.truncated;
                }
                assert_eq!(&out.obs[j * k * od..(j + 1) * k * od], &e.outputs().obs[..], "step {step} env {j}");
                assert_eq!(batch.env(j).scenario().to_json(), e.scenario().to_json());
                layouts.insert(e.scenario().to_json());
            }
        }
        // 100 steps of 30-step episodes: 4 layouts per env.
        assert!(layouts.len() >= 4 * b, "{} layouts", layouts.len());
    }
}

#[test]
fn a_drawn_layout_reads_back_from_its_json_as_the_same_bits() {
    // Every float of a layout (drawn positions, offsets, radii) must survive to_json and
    // from_json exactly: a run's scenario.json replays the run. serde_json's default float
    // parser was 1 ulp off on some of them.
    use formation_core::Scenario;
    for name in FAMILIES {
        let fam = builtin::family(name).unwrap();
        for seed in 0..30 {
            let sc = fam.sample(seed).unwrap().scenario;
            let back = Scenario::from_json(&sc.to_json()).unwrap();
            assert_eq!(back.spec(), sc.spec(), "{name} seed {seed}");
            assert!(back.spec().sim.exact_amortize, "a drawn layout keeps its exact-step policy");
        }
    }
}
