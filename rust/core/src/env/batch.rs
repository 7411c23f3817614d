//! B envs stepped together, in parallel over envs, writing into caller-provided buffers.
//!
//! Each env keeps only its own state (flat `y`, see `dynamics::Layout`, and a few small
//! vectors): the scenario and the spec are shared (`Arc`), the integrator's work vectors are
//! the stepping thread's, and every output is written straight into the caller's contiguous
//! (B, ...) buffers ([`Outputs`], the one output schema). That keeps the memory a step touches
//! per env small, which is what bounds a large batch on a CPU. The batch step splits the envs
//! and their slices of the outputs in halves down to small leaves (`rayon::join`; no
//! allocation, no unsafe), on a rayon pool of a settable size that is
//! started on first use. Envs are independent, so results do not depend on the number of
//! threads.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use crate::env::outputs::{Dims, EnvSizes};
use crate::env::{Env, EnvOptions, EnvSpec, OutputBuffers, Outputs};
use crate::error::{Error, Result};
use crate::scenario::family::Family;
use crate::scenario::Scenario;
use crate::Real;

/// What happens after an env's episode ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Autoreset {
    /// Gymnasium's NEXT_STEP (default): the step that ends an episode returns its final
    /// outputs; the next step resets that env (its actions are ignored) and returns the reset
    /// observation with reward 0 and both flags false.
    NextStep,
    /// Never reset automatically; stepping an ended env is an error.
    Disabled,
}

/// Most robots a batch may hold (num_envs x N): 2^22, about 4 GB of env state and outputs at
/// N = 3. Past it a batch is a [`Error::Limit`] before anything is allocated.
pub const MAX_BATCH_ROBOTS: usize = 1 << 22;
/// Most threads a batch or a bench may start.
pub const MAX_THREADS: usize = 256;

/// Checks a thread count (0 = all cores) against [`MAX_THREADS`].
pub fn check_threads(path: &str, threads: usize) -> Result<()> {
    if threads > MAX_THREADS {
        return Err(Error::limit(path, format!("must be <= {MAX_THREADS} (0 = all cores), got {threads}")));
    }
    Ok(())
}

/// B envs of one scenario (sharing it), or of one family (a layout each).
pub struct BatchEnv {
    envs: Vec<Env>,
    ended: Vec<bool>,
    autoreset: Autoreset,
    threads: usize,
    /// Started on the first parallel step (a batch of one, or one thread, never starts it).
    pool: OnceLock<std::result::Result<rayon::ThreadPool, String>>,
    spec: Arc<EnvSpec>,
    dims: Dims,
    /// Set from another thread to stop a step between envs ([`BatchEnv::cancel_flag`]).
    cancel: Arc<AtomicBool>,
    /// A step was cancelled part way: some envs stepped, others not, until a reset of all.
    interrupted: bool,
    /// The batch is too large for the caches: the step loop prefetches ([`prefetch_above`]).
    prefetch: bool,
}

impl BatchEnv {
    /// `threads = 0` uses all cores.
    pub fn new(sc: Scenario, opts: EnvOptions, num_envs: usize, threads: usize, autoreset: Autoreset) -> Result<Self> {
        check_size(num_envs, sc.num_agents(), threads)?;
        Self::from_proto(Env::new(sc, opts)?, num_envs, threads, autoreset)
    }

    /// B envs that each draw a new layout from `family` at every reset ([`Env::from_family`]);
    /// env b's layout after `reset(seeds)` is `family.sample(seeds[b])`.
    pub fn from_family(
        family: Family,
        opts: EnvOptions,
        num_envs: usize,
        threads: usize,
        autoreset: Autoreset,
    ) -> Result<Self> {
        let (n, _, _) = family.fixed_shape()?;
        check_size(num_envs, n, threads)?;
        Self::from_proto(Env::from_family(Arc::new(family), opts)?, num_envs, threads, autoreset)
    }

    fn from_proto(mut proto: Env, num_envs: usize, threads: usize, autoreset: Autoreset) -> Result<Self> {
        // The envs borrow their thread's integrator work vectors and write their outputs
        // straight into the batch's buffers: each env step touches far less memory.
        let bytes = proto.spec().dims().bytes().saturating_mul(num_envs);
        if bytes > crate::env::outputs::MAX_BATCH_OUTPUT_BYTES {
            return Err(Error::limit(
                "num_envs",
                format!(
                    "{num_envs} envs need {bytes} bytes of outputs, over the limit of {} (8 GiB)",
                    crate::env::outputs::MAX_BATCH_OUTPUT_BYTES
                ),
            ));
        }
        proto.share_scratch();
        proto.drop_own_outputs();
        let spec = proto.spec_arc();
        let prefetch = footprint(&proto, spec.dims()).saturating_mul(num_envs) > prefetch_above();
        Ok(BatchEnv {
            dims: spec.dims(),
            spec,
            envs: vec![proto; num_envs],
            ended: vec![false; num_envs],
            autoreset,
            threads,
            pool: OnceLock::new(),
            cancel: Arc::new(AtomicBool::new(false)),
            interrupted: false,
            prefetch,
        })
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }
    /// Controlled agents per env.
    pub fn num_agents(&self) -> usize {
        self.dims.k
    }
    pub fn obs_dim(&self) -> usize {
        self.dims.obs
    }
    pub fn state_dim(&self) -> usize {
        self.dims.state
    }
    /// Sizes of one env's outputs.
    pub fn dims(&self) -> Dims {
        self.dims
    }
    /// The spec, the same for every env.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    /// Threads a parallel step uses.
    pub fn threads(&self) -> usize {
        if self.threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            self.threads
        }
    }
    /// Whether the step loop asks for each env's cache lines ahead (a batch whose envs and
    /// outputs hold more than [`prefetch_above`] bytes); a hint that changes no result.
    pub fn prefetches(&self) -> bool {
        self.prefetch
    }
    /// Bytes one env and its outputs hold: what the prefetch gate multiplies by B.
    pub fn footprint_per_env(&self) -> usize {
        footprint(&self.envs[0], self.dims)
    }
    /// Env b.
    pub fn env(&self, b: usize) -> &Env {
        &self.envs[b]
    }
    /// A flag that stops the current step or reset between envs when set, with
    /// [`Error::Cancelled`]; for Ctrl-C from a thread that watches for signals. Every call
    /// clears it when it starts. A cancelled step leaves the batch half stepped: the next step
    /// is refused until a reset of every env.
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancel.clone()
    }

    /// Zeroed output buffers for this batch (for Rust callers).
    pub fn buffers(&self) -> OutputBuffers {
        OutputBuffers::new(self.envs.len(), self.dims)
    }
    /// Whether env b's episode has ended (and, under NEXT_STEP, the next step resets it).
    pub fn ended(&self, b: usize) -> bool {
        self.ended[b]
    }

    /// Resets the envs where `mask` is true (all if `mask` is empty); env b gets
    /// `seeds[b]` if `seeds` is non-empty (else its stream continues). The other envs keep
    /// their slices of the outputs as they were.
    pub fn reset(&mut self, seeds: &[u64], mask: &[bool], out: Outputs) -> Result<()> {
        let b = self.envs.len();
        if !seeds.is_empty() && seeds.len() != b {
            return Err(Error::setting("seed", format!("expected {b} seeds, got {}", seeds.len())));
        }
        if !mask.is_empty() && mask.len() != b {
            return Err(Error::setting("mask", format!("expected {b} flags, got {}", mask.len())));
        }
        out.check(b, self.dims)?;
        if mask.is_empty() || mask.iter().all(|&m| m) {
            self.interrupted = false;
        }
        self.run(out, &|b_idx, env, ended, o| {
            if mask.is_empty() || mask[b_idx] {
                env.reset_into(seeds.get(b_idx).copied(), o)?;
                *ended = false;
            }
            Ok(())
        })
    }

    /// Steps every env with `actions` (B, k, 2); ended envs are reset instead (NEXT_STEP).
    pub fn step(&mut self, actions: &[Real], out: Outputs) -> Result<()> {
        let (b, k) = (self.envs.len(), self.dims.k);
        if actions.len() != b * k * 2 {
            return Err(Error::Action {
                path: "actions".into(),
                message: format!("expected {} values (B={b} x {k} agents x 2), got {}", b * k * 2, actions.len()),
            });
        }
        // The vectorised check first; the search for the first bad value only on failure.
        let bad = if crate::all_finite(actions) { None } else { actions.iter().position(|a| !a.is_finite()) };
        if let Some(pos) = bad {
            let (e, rest) = (pos / (2 * k), pos % (2 * k));
            let i = self.spec.controlled[rest / 2];
            return Err(Error::Action {
                path: format!("env {e}, agent_{i}"),
                message: format!("action must be finite, got {}", actions[pos]),
            });
        }
        if self.interrupted {
            return Err(Error::precondition("a step of this batch was cancelled part way: reset every env first"));
        }
        if self.autoreset == Autoreset::Disabled {
            if let Some(e) = self.ended.iter().position(|&x| x) {
                return Err(Error::precondition(if b == 1 {
                    "the episode has ended: call reset()".to_string()
                } else {
                    format!("env {e}: its episode has ended; reset it first (autoreset is disabled)")
                }));
            }
        }
        out.check(b, self.dims)?;
        self.run(out, &|b_idx, env, ended, o| {
            if *ended {
                env.reset_into(None, o)?;
                *ended = false;
            } else {
                // Checked above for the whole batch.
                env.step_checked(&actions[b_idx * 2 * k..(b_idx + 1) * 2 * k], o)?;
                *ended = env.terminated || env.truncated;
            }
            Ok(())
        })
    }

    /// Applies `f` to every env and its slice of the outputs: on the pool, or inline on the
    /// caller's thread for one thread or a small batch (waking pool threads costs tens of
    /// microseconds). The first error in env order is returned.
    fn run(&mut self, out: Outputs, f: &EnvFn<'_>) -> Result<()> {
        let parallel = self.threads != 1 && self.envs.len() >= INLINE_BELOW;
        let job = Job { d: self.dims, f, cancel: &self.cancel, ahead: self.prefetch };
        let (envs, ended) = (&mut self.envs[..], &mut self.ended[..]);
        let r = if !parallel {
            leaf(0, envs, ended, out, job)
        } else {
            let threads = self.threads;
            let pool = self.pool.get_or_init(|| {
                rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| e.to_string())
            });
            match pool {
                Ok(pool) => pool.install(|| split(0, envs, ended, out, job)),
                Err(e) => Err(Error::setting("num_threads", format!("cannot start the thread pool: {e}"))),
            }
        };
        if r == Err(Error::Cancelled) {
            self.interrupted = true;
        }
        r
    }
}

/// What a batch call does to one env: (index, env, its ended flag, its outputs).
type EnvFn<'f> = dyn Fn(usize, &mut Env, &mut bool, &mut Outputs) -> Result<()> + Sync + 'f;

/// Batches smaller than this run inline on the caller's thread.
const INLINE_BELOW: usize = 8;
/// Envs per leaf of the parallel split: small enough to balance envs whose cost differs 100x.
const LEAF: usize = 16;
/// A batch whose envs and outputs hold more bytes than the host's last-level cache asks for
/// each env's lines before its step (`crate::hint`): measured at paper_fig1_v0, B = 4096 (about
/// 10 MB), 2 cores, +7.5% env steps/s with an 8 MiB L3 and -7% with a 32 MiB one; in the cache,
/// -3% to -8% (the requests' instructions).
pub fn prefetch_above() -> usize {
    crate::hint::last_level_cache_bytes()
}

/// An env's bytes and its outputs' (the shared scenario and the thread scratch not counted).
fn footprint(env: &Env, d: Dims) -> usize {
    env.memory_bytes() + d.bytes()
}

fn check_size(num_envs: usize, n: usize, threads: usize) -> Result<()> {
    if num_envs == 0 {
        return Err(Error::setting("num_envs", "must be >= 1, got 0"));
    }
    if num_envs.saturating_mul(n) > MAX_BATCH_ROBOTS {
        return Err(Error::limit(
            "num_envs",
            format!("{num_envs} envs x {n} robots is over the limit of {MAX_BATCH_ROBOTS} robots per batch"),
        ));
    }
    check_threads("num_threads", threads)
}

/// What every leaf of one batch call shares.
#[derive(Clone, Copy)]
struct Job<'a, 'f> {
    d: Dims,
    f: &'a EnvFn<'f>,
    cancel: &'a AtomicBool,
    /// Ask for the next envs' lines ahead ([`prefetch_above`]).
    ahead: bool,
}

/// The envs one after another, each with its slice of the outputs.
fn leaf(first: usize, envs: &mut [Env], ended: &mut [bool], mut out: Outputs, job: Job<'_, '_>) -> Result<()> {
    let mut result = Ok(());
    let sizes = EnvSizes::of(job.d);
    for j in 0..envs.len() {
        if job.ahead {
            // Two envs ahead its fields, one ahead the vectors they point to (`crate::hint`).
            if let Some(x) = envs.get(j + 2) {
                x.prefetch_fields();
            }
            if let Some(x) = envs.get(j + 1) {
                x.prefetch_vectors();
            }
        }
        let (Some(env), Some(e)) = (envs.get_mut(j), ended.get_mut(j)) else { break };
        if job.cancel.load(Ordering::Relaxed) {
            return Err(Error::Cancelled);
        }
        if let Err(err) = (job.f)(first + j, env, e, &mut out.env(j, &sizes)) {
            if result.is_ok() {
                result = Err(err);
            }
        }
    }
    result
}

/// Halves envs and outputs down to leaves of [`LEAF`] envs, in parallel.
fn split(first: usize, envs: &mut [Env], ended: &mut [bool], out: Outputs, job: Job<'_, '_>) -> Result<()> {
    if envs.len() <= LEAF {
        return leaf(first, envs, ended, out, job);
    }
    let mid = envs.len() / 2;
    let (ea, eb) = envs.split_at_mut(mid);
    let (da, db) = ended.split_at_mut(mid);
    let (oa, ob) = out.split_at(mid, job.d);
    let (ra, rb) = rayon::join(|| split(first, ea, da, oa, job), || split(first + mid, eb, db, ob, job));
    // The first error in env order; a cancellation wins over nothing else.
    ra.and(rb)
}
