//! B envs stepped together, in parallel over envs, writing into caller-provided buffers.
//!
//! Each env keeps only its own state (flat `y`, see `dynamics::Layout`, and a few small
//! vectors): the scenario is shared (`Arc`), the integrator's work vectors are the stepping
//! thread's, and every output is written straight into the caller's contiguous (B, ...)
//! buffers. That keeps the memory a step touches per env small (1975 bytes for N = 3, was
//! about 5 KB with a scenario copy each), which is what bounds a large batch on a CPU (see README). The
//! batch step fans the envs out over a rayon pool of a settable size, with no allocation per
//! step. Envs are independent, so results do not depend on the number of threads.

use rayon::prelude::*;

use std::sync::Arc;

use crate::env::{AgentOutputs, Env, EnvOptions};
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

/// Caller-owned output buffers of one batch step (row-major, B first).
pub struct Outputs<'a> {
    /// (B, k, obs_dim)
    pub obs: &'a mut [f32],
    /// (B, k)
    pub rewards: &'a mut [Real],
    /// (B, k)
    pub costs: &'a mut [Real],
    /// (B, k)
    pub clearance: &'a mut [Real],
    /// (B, k, 2)
    pub reference_action: &'a mut [Real],
    /// (B,)
    pub terminated: &'a mut [bool],
    /// (B,)
    pub truncated: &'a mut [bool],
    /// (B, state_dim)
    pub state: &'a mut [f32],
}

/// Output buffers sized for a batch, for Rust callers (the Python binding owns NumPy arrays
/// instead); `outputs()` lends them to `reset` and `step`.
#[derive(Clone, Debug, Default)]
pub struct OutputBuffers {
    pub obs: Vec<f32>,
    pub rewards: Vec<Real>,
    pub costs: Vec<Real>,
    pub clearance: Vec<Real>,
    pub reference_action: Vec<Real>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub state: Vec<f32>,
}

impl OutputBuffers {
    pub fn for_batch(batch: &BatchEnv) -> Self {
        let (b, k) = (batch.num_envs(), batch.num_agents());
        OutputBuffers {
            obs: vec![0.0; b * k * batch.obs_dim()],
            rewards: vec![0.0; b * k],
            costs: vec![0.0; b * k],
            clearance: vec![0.0; b * k],
            reference_action: vec![0.0; b * k * 2],
            terminated: vec![false; b],
            truncated: vec![false; b],
            state: vec![0.0; b * batch.state_dim()],
        }
    }

    pub fn outputs(&mut self) -> Outputs<'_> {
        Outputs {
            obs: &mut self.obs,
            rewards: &mut self.rewards,
            costs: &mut self.costs,
            clearance: &mut self.clearance,
            reference_action: &mut self.reference_action,
            terminated: &mut self.terminated,
            truncated: &mut self.truncated,
            state: &mut self.state,
        }
    }
}

/// B envs of one scenario (sharing it), or of one family (a layout each).
pub struct BatchEnv {
    envs: Vec<Env>,
    ended: Vec<bool>,
    autoreset: Autoreset,
    pool: rayon::ThreadPool,
    k: usize,
    obs_dim: usize,
    state_dim: usize,
}

impl BatchEnv {
    /// `threads = 0` uses all cores.
    pub fn new(sc: Scenario, opts: EnvOptions, num_envs: usize, threads: usize, autoreset: Autoreset) -> Result<Self> {
        check_num_envs(num_envs)?;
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
        check_num_envs(num_envs)?;
        Self::from_proto(Env::from_family(Arc::new(family), opts)?, num_envs, threads, autoreset)
    }

    fn from_proto(mut proto: Env, num_envs: usize, threads: usize, autoreset: Autoreset) -> Result<Self> {
        // The envs borrow their thread's integrator work vectors and write their outputs
        // straight into the batch's buffers: each env step touches far less memory.
        proto.share_scratch();
        proto.drop_own_outputs();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| Error::invalid("num_threads", e.to_string()))?;
        Ok(BatchEnv {
            k: proto.controlled().len(),
            obs_dim: proto.obs_dim(),
            state_dim: proto.state_dim(),
            envs: vec![proto; num_envs],
            ended: vec![false; num_envs],
            autoreset,
            pool,
        })
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }
    pub fn num_agents(&self) -> usize {
        self.k
    }
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }
    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }
    /// Env b.
    pub fn env(&self, b: usize) -> &Env {
        &self.envs[b]
    }

    fn check(&self, out: &Outputs) -> Result<()> {
        let (b, k) = (self.envs.len(), self.k);
        let want = [
            ("obs", out.obs.len(), b * k * self.obs_dim),
            ("rewards", out.rewards.len(), b * k),
            ("costs", out.costs.len(), b * k),
            ("clearance", out.clearance.len(), b * k),
            ("reference_action", out.reference_action.len(), b * k * 2),
            ("terminated", out.terminated.len(), b),
            ("truncated", out.truncated.len(), b),
            ("state", out.state.len(), b * self.state_dim),
        ];
        for (name, got, exp) in want {
            if got != exp {
                return Err(Error::invalid(format!("outputs.{name}"), format!("expected {exp} values, got {got}")));
            }
        }
        Ok(())
    }

    /// Resets the envs where `mask` is true (all if `mask` is empty); env b gets
    /// `seeds[b]` if `seeds` is non-empty (else its stream continues). The other envs keep
    /// their slices of the per-agent outputs; flags and states are written for all.
    pub fn reset(&mut self, seeds: &[u64], mask: &[bool], out: Outputs) -> Result<()> {
        let b = self.envs.len();
        if !seeds.is_empty() && seeds.len() != b {
            return Err(Error::invalid("seed", format!("expected {b} seeds, got {}", seeds.len())));
        }
        if !mask.is_empty() && mask.len() != b {
            return Err(Error::invalid("mask", format!("expected {b} flags, got {}", mask.len())));
        }
        self.check(&out)?;
        let f = |(b_idx, env, ended, mut o): (usize, &mut Env, &mut bool, EnvOut)| -> Result<()> {
            // Envs outside the mask keep their slices of the per-agent outputs as they are.
            if mask.is_empty() || mask[b_idx] {
                env.reset_into(seeds.get(b_idx).copied(), &mut o.agents())?;
                *ended = false;
            }
            write(env, o);
            Ok(())
        };
        self.run(out, f)
    }

    /// Steps every env with `actions` (B, k, 2); ended envs are reset instead (NEXT_STEP).
    pub fn step(&mut self, actions: &[Real], out: Outputs) -> Result<()> {
        let (b, k) = (self.envs.len(), self.k);
        if actions.len() != b * k * 2 {
            return Err(Error::Action {
                path: "actions".into(),
                message: format!("expected {} values (B={b} x {k} agents x 2), got {}", b * k * 2, actions.len()),
            });
        }
        if let Some(pos) = actions.iter().position(|a| !a.is_finite()) {
            let (e, rest) = (pos / (2 * k), pos % (2 * k));
            let i = self.envs[e].controlled()[rest / 2];
            return Err(Error::Action {
                path: format!("env {e}, agent_{i}"),
                message: format!("action must be finite, got {}", actions[pos]),
            });
        }
        if self.autoreset == Autoreset::Disabled {
            if let Some(e) = self.ended.iter().position(|&x| x) {
                return Err(Error::Action {
                    path: format!("env {e}"),
                    message: "episode has ended; reset it first".into(),
                });
            }
        }
        self.check(&out)?;
        let f = |(b_idx, env, ended, mut o): (usize, &mut Env, &mut bool, EnvOut)| -> Result<()> {
            if *ended {
                env.reset_into(None, &mut o.agents())?;
                *ended = false;
            } else {
                env.step_into(&actions[b_idx * 2 * k..(b_idx + 1) * 2 * k], &mut o.agents())?;
                *ended = env.terminated || env.truncated;
            }
            write(env, o);
            Ok(())
        };
        self.run(out, f)
    }

    /// Applies `f` to every env and its outputs: on the pool, or inline on the caller's thread
    /// for one thread or a small batch (waking pool threads costs tens of microseconds).
    fn run<F>(&mut self, out: Outputs, f: F) -> Result<()>
    where
        F: Fn((usize, &mut Env, &mut bool, EnvOut)) -> Result<()> + Sync + Send,
    {
        let (k, od, sd) = (self.k, self.obs_dim, self.state_dim);
        let envs = &mut self.envs;
        let ended = &mut self.ended;
        if self.pool.current_num_threads() == 1 || envs.len() < INLINE_BELOW {
            seq_outputs(envs, ended, out, k, od, sd).try_for_each(f)
        } else {
            self.pool.install(|| par_outputs(envs, ended, out, k, od, sd).try_for_each(f))
        }
    }
}

fn check_num_envs(num_envs: usize) -> Result<()> {
    if num_envs == 0 {
        return Err(Error::invalid("num_envs", "must be >= 1, got 0"));
    }
    Ok(())
}

/// Batches smaller than this run inline on the caller's thread.
const INLINE_BELOW: usize = 8;

/// Zips every env with its slices of the outputs; `$iter` / `$chunks` pick sequential or
/// rayon iterators, so that both paths share one definition.
macro_rules! zip_outputs {
    ($envs:expr, $ended:expr, $out:expr, $k:expr, $od:expr, $sd:expr, $iter:ident, $chunks:ident) => {
        $envs
            .$iter()
            .zip($ended.$iter())
            .zip($out.obs.$chunks($k * $od))
            .zip($out.rewards.$chunks($k))
            .zip($out.costs.$chunks($k))
            .zip($out.clearance.$chunks($k))
            .zip($out.reference_action.$chunks(2 * $k))
            .zip($out.terminated.$iter())
            .zip($out.truncated.$iter())
            .zip($out.state.$chunks($sd))
            .enumerate()
            .map(
                |(
                    i,
                    (
                        (
                            (((((((env, ended), obs), rewards), costs), clearance), reference_action), terminated),
                            truncated,
                        ),
                        state,
                    ),
                )| {
                    (
                        i,
                        env,
                        ended,
                        EnvOut { obs, rewards, costs, clearance, reference_action, terminated, truncated, state },
                    )
                },
            )
    };
}

fn seq_outputs<'a>(
    envs: &'a mut [Env],
    ended: &'a mut [bool],
    out: Outputs<'a>,
    k: usize,
    od: usize,
    sd: usize,
) -> impl Iterator<Item = (usize, &'a mut Env, &'a mut bool, EnvOut<'a>)> {
    zip_outputs!(envs, ended, out, k, od, sd, iter_mut, chunks_mut)
}

/// One env's slices of the outputs.
struct EnvOut<'a> {
    obs: &'a mut [f32],
    rewards: &'a mut [Real],
    costs: &'a mut [Real],
    clearance: &'a mut [Real],
    reference_action: &'a mut [Real],
    terminated: &'a mut bool,
    truncated: &'a mut bool,
    state: &'a mut [f32],
}

impl EnvOut<'_> {
    fn agents(&mut self) -> AgentOutputs<'_> {
        AgentOutputs {
            obs: self.obs,
            rewards: self.rewards,
            costs: self.costs,
            clearance: self.clearance,
            reference_action: self.reference_action,
        }
    }
}

/// The flags and the global state (the per-agent outputs are written in place by the env).
fn write(env: &Env, o: EnvOut) {
    *o.terminated = env.terminated;
    *o.truncated = env.truncated;
    env.write_state(o.state);
}

fn par_outputs<'a>(
    envs: &'a mut [Env],
    ended: &'a mut [bool],
    out: Outputs<'a>,
    k: usize,
    od: usize,
    sd: usize,
) -> impl IndexedParallelIterator<Item = (usize, &'a mut Env, &'a mut bool, EnvOut<'a>)> {
    zip_outputs!(envs, ended, out, k, od, sd, par_iter_mut, par_chunks_mut)
}
