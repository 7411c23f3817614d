//! Episodes for baseline comparisons: (family, seed, controller) -> one row of metrics.
//!
//! An episode's row depends only on its family, seed and controller, so a batch of episodes
//! gives the same rows in the same order for any number of threads or machines. Rows are also
//! handed over as they finish ([`Finished`]), so a caller can save them before the run ends.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use rayon::prelude::*;
use serde::Serialize;

use crate::env::batch::check_threads;
use crate::error::{Error, Result};
use crate::run::controller::Controller;
use crate::run::metrics::{Metrics, SafeLimits};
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
    /// Success while avoiding and keeping the formation: every clearance >= the scenario's
    /// `metrics.safe_clearance_ratio` x R_safe and the peak formation error <=
    /// `metrics.safe_formation_ratio` x the formation's shortest edge ([`SafeLimits`]).
    pub safe_success: bool,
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
        let success = m.time_to_converge.is_some() && m.collisions.is_empty();
        EpisodeRow {
            family: family.to_string(),
            controller: controller.to_string(),
            episode,
            seed,
            n_agents: n,
            n_obstacles: sc.num_obstacles(),
            draws,
            success,
            safe_success: SafeLimits::of(sc).admit(success, m.min_clearance_overall, m.formation_error_peak),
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
    pub controller: Controller,
}

/// Steps between checks of the cancel flag.
const CHUNK: usize = 200;

/// Runs one episode of a reference controller on the layout of `seed`.
pub fn run_episode(
    family: &Family,
    episode: u64,
    seed: u64,
    controller: Controller,
    cancel: &AtomicBool,
) -> Result<EpisodeRow> {
    let sample = family.sample(seed)?;
    let mut sim = Simulator::with_controller(&sample.scenario, controller)?;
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
        row.safe_success = false;
        row.time_to_converge = None;
        row.error = error;
    }
    Ok(row)
}

/// Rows as they finish, in finishing order, for a caller that saves or shows them before the
/// run ends (the Python bench streams them to disk). Each row is pushed once, with its job index.
#[derive(Debug, Default)]
pub struct Finished {
    rows: Mutex<Vec<(usize, EpisodeRow)>>,
    count: AtomicUsize,
}

impl Finished {
    /// Episodes finished so far (rows pushed, drained or not).
    pub fn count(&self) -> usize {
        self.count.load(Ordering::Acquire)
    }

    /// The rows finished since the last drain, with their job index, in finishing order.
    pub fn drain(&self) -> Vec<(usize, EpisodeRow)> {
        std::mem::take(&mut *self.lock())
    }

    fn push(&self, job: usize, row: EpisodeRow) {
        self.lock().push((job, row));
        self.count.fetch_add(1, Ordering::Release);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<(usize, EpisodeRow)>> {
        // A poisoned lock means a thread panicked while pushing a whole row: the rows in it are
        // still complete, so keep them.
        self.rows.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Runs `jobs` on `threads` workers (0: all cores; at most [`crate::env::batch::MAX_THREADS`])
/// with dynamic scheduling; rows come back in job order, and each is also pushed to `finished`
/// as soon as its episode ends. Setting `cancel` stops early (episodes in flight are dropped;
/// the finished ones stay in `finished`).
pub fn run_jobs(
    families: &[Family],
    jobs: &[Job],
    threads: usize,
    finished: &Finished,
    cancel: &AtomicBool,
) -> Result<Vec<EpisodeRow>> {
    check_threads("threads", threads)?;
    for j in jobs {
        if j.family >= families.len() {
            return Err(Error::setting(
                "jobs.family",
                format!("index {} out of range ({} families)", j.family, families.len()),
            ));
        }
    }
    let one = |(i, j): (usize, &Job)| {
        let r = run_episode(&families[j.family], j.episode, j.seed, j.controller, cancel);
        match &r {
            Ok(row) => finished.push(i, row.clone()),
            Err(_) => cancel.store(true, Ordering::Relaxed),
        }
        r
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::setting("threads", format!("cannot start the thread pool: {e}")))?;
    // One job per task: episode costs differ by 100x (sliding modes), so work stealing balances.
    let rows: Vec<Result<EpisodeRow>> = pool.install(|| jobs.par_iter().enumerate().with_max_len(1).map(one).collect());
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
