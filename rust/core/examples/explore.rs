use formation_core::baseline::Baseline;
use formation_core::bench::run_jobs;
use formation_core::bench::Job;
use formation_core::builtin;
use std::sync::atomic::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let fam = builtin::family(&args[1]).unwrap();
    let eps: u64 = args[2].parse().unwrap();
    let mut draws = vec![];
    for s in 0..eps { draws.push(fam.sample(s).unwrap().draws); }
    println!("draws {:?}", draws);
    let mut jobs = vec![];
    for e in 0..eps { for c in Baseline::ALL { jobs.push(Job{family:0, episode:e, seed:e, controller:c}); } }
    let t = std::time::Instant::now();
    let rows = run_jobs(&[fam], &jobs, 2, &AtomicUsize::new(0), &AtomicBool::new(false)).unwrap();
    println!("{:.1}s", t.elapsed().as_secs_f64());
    if std::env::var("DETAIL").is_ok() { for r in rows.iter().filter(|r| r.controller == "paper") { println!("seed {} n {} m {} succ {} clr {:.3} cfin {:.3} ffin {:.3} ttc {:?} rhs {} viol {}", r.seed, r.n_agents, r.n_obstacles, r.success, r.min_clearance, r.centroid_error_final, r.formation_error_final, r.time_to_converge, r.rhs_evals, r.assumption_violations); } }
    for c in Baseline::ALL {
        let r: Vec<_> = rows.iter().filter(|r| r.controller == c.name()).collect();
        let k = r.len() as f64;
        let mean = |f: &dyn Fn(&&formation_core::bench::EpisodeRow)->f64| r.iter().map(f).sum::<f64>()/k;
        println!("{:20} succ {:.2} coll {:.2} viol {:.2} minclr {:.3} fpeak {:.3} ffin {:.2e} cfin {:.2e} path {:.1} eff {:.0} rhs {:.0} err {}", c.name(),
          mean(&|r| r.success as u8 as f64), mean(&|r| (r.collisions>0) as u8 as f64), mean(&|r| r.assumption_violations as f64), mean(&|r| r.min_clearance), mean(&|r| r.formation_error_peak), mean(&|r| r.formation_error_final), mean(&|r| r.centroid_error_final), mean(&|r| r.path_length), mean(&|r| r.control_effort), mean(&|r| r.rhs_evals as f64), r.iter().filter(|r| !r.error.is_empty()).count());
    }
}
#[allow(dead_code)]
fn unused() {}
