use formation_core::batch::{Autoreset, BatchEnv, Outputs};
use formation_core::env::EnvOptions;
use formation_core::Scenario;
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let b: usize = a[1].parse().unwrap();
    let steps: usize = a[2].parse().unwrap();
    let threads: usize = a[3].parse().unwrap();
    let sc = Scenario::from_json(&std::fs::read_to_string("/tmp/bench_n3_m2.json").unwrap()).unwrap();
    let o = EnvOptions { max_cycles: Some(1000), ..EnvOptions::default() };
    let mut batch = BatchEnv::new(sc, o, b, threads, Autoreset::NextStep).unwrap();
    let (k, od, sd) = (batch.num_agents(), batch.obs_dim(), batch.state_dim());
    let mut obs = vec![0f32; b * k * od];
    let (mut rew, mut cost, mut clr) = (vec![0.0; b * k], vec![0.0; b * k], vec![0.0; b * k]);
    let mut refa = vec![0.0; b * k * 2];
    let (mut te, mut tr) = (vec![false; b], vec![false; b]);
    let mut st = vec![0f32; b * sd];
    let seeds: Vec<u64> = (0..b as u64).collect();
    batch.reset(&seeds, &[], Outputs { obs: &mut obs, rewards: &mut rew, costs: &mut cost, clearance: &mut clr, reference_action: &mut refa, terminated: &mut te, truncated: &mut tr, state: &mut st }).unwrap();
    let act: Vec<f64> = (0..b * k * 2).map(|j| ((j * 7919) % 200) as f64 / 100.0 - 1.0).collect();
    let t = std::time::Instant::now();
    for _ in 0..steps {
        batch.step(&act, Outputs { obs: &mut obs, rewards: &mut rew, costs: &mut cost, clearance: &mut clr, reference_action: &mut refa, terminated: &mut te, truncated: &mut tr, state: &mut st }).unwrap();
    }
    let el = t.elapsed().as_secs_f64();
    println!("B {b} threads {threads}: {:.3e} agent-steps/s ({:.1} ns/env-step) checksum {}", (b * k * steps) as f64 / el, el * 1e9 / (b * steps) as f64, obs.iter().map(|x| *x as f64).sum::<f64>());
}
