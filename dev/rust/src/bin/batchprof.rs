//! A Rust-only batch loop for profilers (dev/README.md: where the time of a step goes).
//!
//! ```text
//! python -c "import sys, json; sys.path.insert(0, 'benchmarks'); import throughput as t; \
//!            json.dump(t.scenario(3, 2, 1), open('/tmp/bench_n3_m2.json', 'w'))"
//! cargo build --release -p formation-dev --bin batchprof
//! valgrind --tool=cachegrind --cache-sim=yes --LL=4194304,16,64 \
//!     target/release/batchprof 4096 12 1 [/tmp/bench_n3_m2.json]
//! ```
//! Arguments: B, steps, threads, scenario file, warm-up steps (default 0), policy (default
//! `random`). The actions are `benchmarks/throughput.py`'s random workload, one of 16 fixed
//! uniform draws per step, or with `law` its law workload: mode residual with zero actions (the
//! paper's law). Prints agent-steps/s and a hash of the outputs' bits (equal hashes: the same
//! outputs).

use formation_core::env::{EnvOptions, Mode};
use formation_core::scenario::family::Family;
use formation_core::Scenario;
use formation_core::{Autoreset, BatchEnv};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let b: usize = a[1].parse().unwrap();
    let steps: usize = a[2].parse().unwrap();
    let threads: usize = a[3].parse().unwrap();
    let path = a.get(4).map(String::as_str).unwrap_or("/tmp/bench_n3_m2.json");
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e} (see the header of this file)"));
    let law = a.get(6).is_some_and(|p| p == "law");
    let mode = if law { Mode::Residual } else { Mode::Replace };
    let o = EnvOptions { max_cycles: Some(1000), mode, ..EnvOptions::default() };
    // A family file (with its robot and obstacle counts fixed, as benchmarks/throughput.py
    // writes them) draws a new layout at every reset.
    let mut batch = if text.contains("\"family\"") {
        BatchEnv::from_family(Family::from_json(&text).unwrap(), o, b, threads, Autoreset::NextStep).unwrap()
    } else {
        BatchEnv::new(Scenario::from_json(&text).unwrap(), o, b, threads, Autoreset::NextStep).unwrap()
    };
    let k = batch.num_agents();
    let mut out = batch.buffers();
    let seeds: Vec<u64> = (0..b as u64).collect();
    batch.reset(&seeds, &[], out.outputs()).unwrap();
    let warm: usize = a.get(5).map(|s| s.parse().unwrap()).unwrap_or(0);
    // 16 action draws in [-1, 1] from a fixed 64-bit LCG: reproducible, no rand dependency.
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let pool: Vec<Vec<f64>> = (0..16)
        .map(|_| {
            (0..b * k * 2)
                .map(|_| {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    if law {
                        0.0
                    } else {
                        (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
                    }
                })
                .collect()
        })
        .collect();
    for s in 0..warm {
        batch.step(&pool[s % 16], out.outputs()).unwrap();
    }
    let t = std::time::Instant::now();
    for s in 0..steps {
        batch.step(&pool[(warm + s) % 16], out.outputs()).unwrap();
    }
    let el = t.elapsed().as_secs_f64();
    // FNV-1a over the bits of every output a trainer reads: equal hashes, the same outputs.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bits: u64| {
        h ^= bits;
        h = h.wrapping_mul(0x100_0000_01b3);
    };
    out.obs.iter().for_each(|x| eat(x.to_bits() as u64));
    out.state.iter().for_each(|x| eat(x.to_bits() as u64));
    for v in [&out.reward, &out.reward_terms, &out.cost, &out.clearance, &out.reference_action, &out.positions] {
        v.iter().for_each(|x| eat(x.to_bits()));
    }
    out.terminated.iter().chain(&out.truncated).chain(&out.success).for_each(|&x| eat(x as u64));
    println!(
        "B {b} threads {threads}: {:.3e} agent-steps/s ({:.1} ns/env-step) outputs hash {h:016x}",
        (b * k * steps) as f64 / el,
        el * 1e9 / (b * steps) as f64,
    );
}
