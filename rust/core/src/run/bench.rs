//! Episodes for baseline comparisons: (family, seed, controller) -> one row of metrics.
//!
//! An episode's row depends only on its family, seed and controller, so a batch of episodes
//! gives the same rows in the same order for any number of threads or machines.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::run::controller::Baseline;
use crate::run::metrics::Metrics;
use crate::run::sim::Simulator;
use crate::scenario::family::Family;
use crate::scenario::Scenario;
use crate::Real;

/// Per-episode results (the CSV columns, in order).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeRow {
    pub family: String,
    pub controller: String,
    pub episode: u64,
    pub seed: u64,
    pub n_agents: usize,
    pub n_obstacles: usize,
    /// Draws the family took to produce this layout.
    pub draws: u32,
    /// Converged (formation error and centroid distance below converge_tol for good) with no
    /// collision before the horizon.
    pub success: bool,
    /// Episodes of penetration (agent inside an obstacle).
    pub collisions: usize,
    /// Intervals with two or more agents inside safe annuli (Assumption 2.1), and their time.
    pub assumption_violations: usize,
    pub assumption_violation_time: Real,
    /// Smallest distance of any agent to any obstacle boundary (< 0: penetration).
    pub min_clearance: Real,
    pub formation_error_peak: Real,
    pub formation_error_final: Real,
    pub centroid_error_final: Real,
    /// Null (empty in CSV) when the run does not end converged.
    pub time_to_converge: Option<Real>,
    /// Mean over agents of the distance travelled, metres.
    pub path_length: Real,
    /// Integral of sum_i ||u_i||^2 dt.
    pub control_effort: Real,
    /// Right-hand-side evaluations (integration work).
    pub rhs_evals: u64,
    /// Empty, or why the episode stopped early (e.g. the integration diverged).
    pub error: String,
}

impl EpisodeRow {
    /// A row from the metrics of a finished episode.
    pub fn from_metrics(
        family: &str,
        controller: &str,
        episode: u64,
        seed: u64,
        sc: &Scenario,
        draws: u32,
        m: &Metrics,
    ) -> Self {
        let n = sc.num_agents();
        EpisodeRow {
            family: family.to_string(),
            controller: controller.to_string(),
            episode,
            seed,
            n_agents: n,
            n_obstacles: sc.num_obstacles(),
            draws,
            success: m.time_to_converge.is_some() && m.collisions.is_empty(),
            collisions: m.collisions.len(),
            assumption_violations: m.assumption_2_1_violations.len(),
            assumption_violation_time: m.assumption_2_1_violation_time,
            min_clearance: m.min_clearance_overall,
            formation_error_peak: m.formation_error_peak,
            formation_error_final: m.formation_error_final,
            centroid_error_final: m.centroid_distance_final,
            time_to_converge: m.time_to_converge,
            path_length: m.path_length.iter().sum::<Real>() / n as Real,
            control_effort: m.control_effort,
            rhs_evals: m.integrator.rhs_evals,
            error: String::new(),
        }
    }
}

/// One episode to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Job {
    /// Index into the families slice.
    pub family: usize,
    pub episode: u64,
    pub seed: u64,
    pub controller: Baseline,
}

/// Steps between checks of the cancel flag.
const CHUNK: usize = 200;

/// Runs one episode of a reference controller on the layout of `seed`.
pub fn run_episode(
    family: &Family,
    episode: u64,
    seed: u64,
    controller: Baseline,
    cancel: &AtomicBool,
) -> Result<EpisodeRow> {
    let sample = family.sample(seed)?;
    let mut sim = Simulator::with_baseline(&sample.scenario, controller)?;
    let mut error = String::new();
    while sim.steps_done() < sim.total_steps() {
        if cancel.load(Ordering::Relaxed) {
            return Err(Error::Cancelled);
        }
        if let Err(e) = sim.run(CHUNK) {
            // A diverged episode is a failed episode, not a failed benchmark.
            error = e.to_string();
            break;
        }
    }
    let name = family.name().to_string();
    let (sc, draws) = (sample.scenario, sample.draws);
    let metrics = sim.metrics_so_far();
    let mut row = EpisodeRow::from_metrics(&name, controller.name(), episode, seed, &sc, draws, &metrics);
    if !error.is_empty() {
        row.success = false;
        row.time_to_converge = None;
        row.error = error;
    }
    Ok(row)
}

/// Runs `jobs` on `threads` workers (0: all cores) with dynamic scheduling; rows come back in
/// job order. `done` counts finished episodes (for a progress bar); setting `cancel` stops early.
pub fn run_jobs(
    families: &[Family],
    jobs: &[Job],
    threads: usize,
    done: &AtomicUsize,
    cancel: &AtomicBool,
) -> Result<Vec<EpisodeRow>> {
    for j in jobs {
        if j.family >= families.len() {
            return Err(Error::setting(
                "jobs.family",
                format!("index {} out of range ({} families)", j.family, families.len()),
            ));
        }
    }
    let one = |j: &Job| {
        let r = run_episode(&families[j.family], j.episode, j.seed, j.controller, cancel);
        done.fetch_add(1, Ordering::Relaxed);
        if r.is_err() {
            cancel.store(true, Ordering::Relaxed);
        }
        r
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::setting("threads", format!("cannot start the thread pool: {e}")))?;
    // One job per task: episode costs differ by 100x (sliding modes), so work stealing balances.
    let rows: Vec<Result<EpisodeRow>> = pool.install(|| jobs.par_iter().with_max_len(1).map(one).collect());
    // Report the first real error rather than the cancellations it caused.
    let mut first_cancel = None;
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        match r {
            Ok(row) => out.push(row),
            Err(e @ Error::Cancelled) => {
                first_cancel.get_or_insert(e);
            }
            Err(e) => return Err(e),
        }
    }
    match first_cancel {
        Some(e) => Err(e),
        None => Ok(out),
    }
}
