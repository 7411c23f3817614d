//! The server's only door to formation-core: a world built from CreateWorld settings, its
//! specs (from the core's `EnvSpec` and its one output schema), its steps and resets, and its
//! outputs as tensors. Every world is a core `BatchEnv`: a batch of B (a leading B axis on every
//! tensor, NEXT_STEP autoreset), or a single env, a batch of one without the B axis on the wire
//! and without autoreset (its episodes end with TERMINATED / INTERRUPTED), as the binding's `Env`.
//!
//! Settings: `scenario` (a built-in scenario or family name, or JSON text; never a path),
//! `seed` (the first reset's), `num_envs`, `num_threads`, `autoreset`, and every env option by
//! name, deserialised into the core's `EnvOptions` so that the core validates them.
//!
//! Observations are the core's output fields under their schema names (`obs`, `reward`,
//! `cost`, `reward_terms`, `positions`, ...); `reward` is also the name dm_env_rpc's adaptor
//! reads the reward from.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;

use formation_core::env::batch::{Autoreset, BatchEnv};
use formation_core::env::{EnvOptions, EnvSpec, OutputBuffers};
use formation_core::error::{plain_message, plain_path};
use formation_core::scenario::builtin;
use formation_core::{Error, Family, Scenario};
use serde_json::Value as Json;

use crate::error::{Failure, Reply};
use crate::gen::dm_env_rpc::v1::Tensor;
use crate::tensor::{self, DType, Spec};

/// Limits a world must fit in.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Largest num_envs x robots of one world.
    pub max_env_agents: usize,
    /// Largest step response (all observations), bytes.
    pub max_response_bytes: usize,
}

/// What an env runs on.
enum Source {
    Scenario(Scenario),
    Family(Family),
}

/// A built-in scenario or family name, or JSON text; anything else is the core's
/// unknown-scenario error (the server never reads a file named by a client).
fn source(text: &str) -> Reply<Source> {
    let t = text.trim_start();
    let r = if t.starts_with('{') {
        let is_family = serde_json::from_str::<Json>(t).is_ok_and(|v| v.get("family").is_some());
        if is_family {
            Family::from_json(t).map(Source::Family)
        } else {
            Scenario::from_json(t).map(Source::Scenario)
        }
    } else if builtin::is_family(text) {
        builtin::family(text).map(Source::Family)
    } else {
        builtin::load(text).map(Source::Scenario)
    };
    r.map_err(|e| Failure::core(&e))
}

/// Settings of CreateWorld that are not env options.
const WORLD_KEYS: [&str; 5] = ["scenario", "seed", "num_envs", "num_threads", "autoreset"];

fn setting_error(path: &str, message: String) -> Failure {
    Failure::core(&Error::setting(path, message))
}

fn as_u64(name: &str, v: &Json) -> Reply<u64> {
    v.as_u64().ok_or_else(|| setting_error(name, format!("expected a non-negative integer, got {v}")))
}

/// The observation name of an output field.
fn observation_name(field: &str) -> &str {
    match field {
        "rewards" => "reward",
        f => f,
    }
}

fn dtype(numpy: &str) -> DType {
    match numpy {
        "float32" => DType::Float,
        "float64" => DType::Double,
        "bool" => DType::Bool,
        "uint32" => DType::Uint32,
        // The schema's types are the four above (a test checks every field).
        _ => DType::Double,
    }
}

/// A step reply with every observation of `b` envs must fit in `max_response_bytes`.
fn check_reply_size(spec: &EnvSpec, b: usize, limits: &Limits) -> Reply<()> {
    let per_env = spec
        .outputs
        .iter()
        .map(|a| a.shape.iter().product::<usize>().saturating_mul(dtype(a.dtype).size()))
        .fold(0usize, usize::saturating_add);
    let bytes = per_env.saturating_mul(b);
    if bytes > limits.max_response_bytes {
        return Err(Failure::core(&Error::limit(
            "num_envs",
            format!(
                "a step reply of {b} envs would hold {bytes} bytes, over this server's limit of {} bytes",
                limits.max_response_bytes
            ),
        )));
    }
    Ok(())
}

/// A world: the core batch, its outputs, its specs and its scratch.
pub struct World {
    env: BatchEnv,
    out: Box<OutputBuffers>,
    /// B for a batched world; None for a single env (a batch of one, no B axis on the wire).
    num_envs: Option<usize>,
    spec: Arc<EnvSpec>,
    scenario_json: String,
    action: Spec,
    /// (output field name, observation spec); uid = index + 1.
    outputs: Vec<(&'static str, Spec)>,
    actions: Vec<f64>,
    scratch: Vec<f32>,
}

/// How a step ended, for a single env.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ended {
    No,
    Terminated,
    Truncated,
}

/// A field's values as a tensor of `shape`.
trait ToTensor: Sized {
    fn tensor(shape: &[usize], v: &[Self]) -> Tensor;
}
impl ToTensor for f32 {
    fn tensor(shape: &[usize], v: &[f32]) -> Tensor {
        tensor::floats(shape, v.to_vec())
    }
}
impl ToTensor for f64 {
    fn tensor(shape: &[usize], v: &[f64]) -> Tensor {
        tensor::doubles(shape, v.to_vec())
    }
}
impl ToTensor for bool {
    fn tensor(shape: &[usize], v: &[bool]) -> Tensor {
        tensor::bools(shape, v.to_vec())
    }
}
impl ToTensor for u32 {
    fn tensor(shape: &[usize], v: &[u32]) -> Tensor {
        tensor::uint32s(shape, v.to_vec())
    }
}

/// `encode(buffers, field, shape)`: one match arm per field of the core's output schema.
macro_rules! encoder {
    ($($name:ident: $ty:ident [$($dim:ident),*] $doc:literal;)*) => {
        fn encode(buf: &OutputBuffers, field: &str, shape: &[usize]) -> Option<Tensor> {
            match field {
                $(stringify!($name) => Some(<$ty as ToTensor>::tensor(shape, &buf.$name)),)*
                _ => None,
            }
        }
    };
}
formation_core::for_each_output!(encoder);

/// `encode_wire(buffers, field, uid, shape, out)`: the same fields as wire bytes.
macro_rules! wire_encoder {
    ($($name:ident: $ty:ident [$($dim:ident),*] $doc:literal;)*) => {
        fn encode_wire(buf: &OutputBuffers, field: &str, uid: u64, shape: &[usize], out: &mut Vec<u8>) -> bool {
            match field {
                $(stringify!($name) => { tensor::wire::observation::<$ty>(uid, shape, &buf.$name, out); true })*
                _ => false,
            }
        }
    };
}
formation_core::for_each_output!(wire_encoder);

impl World {
    /// Builds a world from CreateWorld's settings (as JSON values, by name).
    pub fn create(settings: &[(String, Json)], limits: &Limits) -> Reply<World> {
        let get = |k: &str| settings.iter().find(|(n, _)| n == k).map(|(_, v)| v);
        let scenario = match get("scenario") {
            Some(Json::String(s)) => s.clone(),
            Some(v) => {
                return Err(setting_error("scenario", format!("expected a string (a name or JSON text), got {v}")))
            }
            None => {
                return Err(setting_error(
                    "scenario",
                    "required setting missing (a built-in scenario or family name, or JSON text)".into(),
                ))
            }
        };
        let seed = get("seed").map(|v| as_u64("seed", v)).transpose()?;
        let num_envs = get("num_envs").map(|v| as_u64("num_envs", v)).transpose()?;
        let num_threads = get("num_threads").map(|v| as_u64("num_threads", v)).transpose()?.unwrap_or(0);
        let autoreset = match get("autoreset") {
            None => Autoreset::NextStep,
            Some(Json::String(s)) if s == "next_step" => Autoreset::NextStep,
            Some(Json::String(s)) if s == "disabled" => Autoreset::Disabled,
            Some(v) => return Err(setting_error("autoreset", format!("must be 'next_step' or 'disabled', got {v}"))),
        };
        if num_envs.is_none() {
            for key in ["num_threads", "autoreset"] {
                if get(key).is_some() {
                    return Err(setting_error(key, "only a batched world (num_envs set) takes it".into()));
                }
            }
        }
        let options: serde_json::Map<String, Json> =
            settings.iter().filter(|(k, _)| !WORLD_KEYS.contains(&k.as_str())).cloned().collect();
        let opts: EnvOptions = serde_path_to_error::deserialize(Json::Object(options)).map_err(|e| {
            // The binding's wording (`options.<name>: ...`), so remote errors read as local ones.
            let path = plain_path(&e.path().to_string(), "");
            let path = if path.is_empty() { "options".to_string() } else { format!("options.{path}") };
            Failure::core(&Error::Options { path, message: plain_message(&e.into_inner().to_string()) })
        })?;
        let src = source(&scenario)?;
        let (resolved, spec) = match &src {
            Source::Scenario(sc) => (sc.to_json(), EnvSpec::of_scenario(sc, &opts)),
            Source::Family(f) => (f.to_json(), EnvSpec::of_family(f, &opts)),
        };
        // Sizes checked from the spec, before any env is allocated.
        let spec = Arc::new(spec.map_err(|e| Failure::core(&e))?);
        let b = match num_envs {
            None => 1,
            Some(0) => return Err(setting_error("num_envs", "must be >= 1, got 0".into())),
            Some(b) => usize::try_from(b).unwrap_or(usize::MAX),
        };
        let n = spec.num_robots;
        if b.checked_mul(n).is_none_or(|x| x > limits.max_env_agents) {
            return Err(Failure::core(&Error::limit(
                "num_envs",
                format!(
                    "{b} envs x {n} robots is over this server's limit of {} robots per world",
                    limits.max_env_agents
                ),
            )));
        }
        check_reply_size(&spec, b, limits)?;
        let (threads, autoreset) = match num_envs {
            None => (1, Autoreset::Disabled),
            Some(_) => {
                let mut threads = usize::try_from(num_threads).unwrap_or(usize::MAX);
                // A small batch steps on the thread that answers it (see `LIGHT_ROBOTS`): between
                // a client's steps the pool's threads fall asleep, and waking them costs more
                // than they save. Results do not depend on the thread count.
                if get("num_threads").is_none() && b.saturating_mul(spec.agents.len()) <= crate::session::LIGHT_ROBOTS {
                    threads = 1;
                }
                (threads, autoreset)
            }
        };
        let env = match src {
            Source::Scenario(sc) => BatchEnv::new(sc, opts, b, threads, autoreset),
            Source::Family(f) => BatchEnv::from_family(f, opts, b, threads, autoreset),
        }
        .map_err(|e| Failure::core(&e))?;
        let num_envs = num_envs.map(|_| b);
        let lead = |rest: &[usize]| -> Vec<usize> { num_envs.into_iter().chain(rest.iter().copied()).collect() };
        let mut outputs = Vec::with_capacity(spec.outputs.len());
        for a in &spec.outputs {
            let field = formation_core::env::outputs::field(&a.name).map(|f| f.name).unwrap_or("");
            let mut s = Spec::new(observation_name(field), dtype(a.dtype), &lead(&a.shape));
            if let (Some(lo), Some(hi)) = (a.low, a.high) {
                s = s.bounded(lo, hi);
            }
            outputs.push((field, s));
        }
        let k = spec.agents.len();
        let (lo, hi) = (spec.action.low.unwrap_or(-1.0), spec.action.high.unwrap_or(1.0));
        let action = Spec::new("action", DType::Float, &lead(&[k, 2])).bounded(lo, hi);
        let out = Box::new(env.buffers());
        let mut world = World {
            actions: vec![0.0; action.count()],
            action,
            env,
            out,
            num_envs,
            spec,
            scenario_json: resolved,
            outputs,
            scratch: vec![],
        };
        // As the binding's envs: a reset right away (env b seeded seed + b, or streams continue).
        let seeds: Vec<u64> = match seed {
            Some(s) => (0..b as u64).map(|i| s.wrapping_add(i)).collect(),
            None => vec![],
        };
        world.reset(&seeds, &[])?;
        Ok(world)
    }

    /// The action spec (uid 1).
    pub fn action_spec(&self) -> &Spec {
        &self.action
    }
    /// The observation specs; uid = index + 1.
    pub fn observation_specs(&self) -> impl Iterator<Item = &Spec> {
        self.outputs.iter().map(|(_, s)| s)
    }
    pub fn num_observations(&self) -> usize {
        self.outputs.len()
    }
    pub fn num_envs(&self) -> Option<usize> {
        self.num_envs
    }
    pub fn agents(&self) -> &[String] {
        &self.spec.agents
    }
    pub fn reward_terms(&self) -> &[&'static str] {
        &self.spec.reward_terms
    }
    pub fn scenario_json(&self) -> &str {
        &self.scenario_json
    }
    /// The core's EnvSpec as JSON (observation blocks, bounds, docs).
    pub fn spec_json(&self) -> String {
        self.spec.to_json()
    }
    pub fn dt(&self) -> f64 {
        self.spec.dt
    }
    pub fn max_cycles(&self) -> usize {
        self.spec.max_cycles
    }

    /// Checks an action tensor (dtype, shape, finite, within bounds) into the world's action buffer.
    pub fn set_action(&mut self, t: &Tensor) -> Reply<()> {
        let vals = tensor::decode_floats(t, &self.action, &mut self.scratch)?;
        let (lo, hi) = self.action.bounds.unwrap_or((-1.0, 1.0));
        let k = self.spec.agents.len();
        // A branch-free check of the whole batch first (it vectorises); the search for the
        // first bad value only on failure. NaN fails both comparisons.
        let inside = vals.iter().fold(true, |ok, &x| ok & (f64::from(x) >= lo) & (f64::from(x) <= hi));
        for (pos, &x) in vals.iter().enumerate().filter(|_| !inside) {
            if !(lo..=hi).contains(&f64::from(x)) {
                let (e, c) = (pos / (2 * k), (pos % (2 * k)) / 2);
                let pair = [vals[(e * k + c) * 2], vals[(e * k + c) * 2 + 1]];
                let who = match self.num_envs {
                    Some(_) => format!("env {e}, {}", self.spec.agents[c]),
                    None => self.spec.agents[c].clone(),
                };
                let what = if x.is_finite() { format!("must be in [{lo}, {hi}]") } else { "must be finite".into() };
                let e = Error::Action { path: who, message: format!("action {what}, got [{}, {}]", pair[0], pair[1]) };
                return Err(Failure::core(&e));
            }
        }
        for (d, &x) in self.actions.iter_mut().zip(vals) {
            *d = f64::from(x);
        }
        Ok(())
    }

    /// Steps with the last set action. A panic inside the core is caught and reported as
    /// INTERNAL (the caller marks the world broken).
    pub fn step(&mut self) -> Reply<Ended> {
        let (env, out, actions) = (&mut self.env, &mut self.out, &self.actions);
        let r = catch_unwind(AssertUnwindSafe(|| env.step(actions, out.outputs())));
        match r {
            Ok(r) => r.map_err(|e| Failure::core(&e))?,
            Err(_) => return Err(Failure::internal("the step panicked inside the simulation")),
        }
        Ok(match self.num_envs {
            Some(_) => Ended::No,
            None if self.out.terminated[0] => Ended::Terminated,
            None if self.out.truncated[0] => Ended::Truncated,
            None => Ended::No,
        })
    }

    /// Resets env b with `seeds[b]` (empty: streams continue), where `mask` is true (empty: all).
    pub fn reset(&mut self, seeds: &[u64], mask: &[bool]) -> Reply<()> {
        let (env, out) = (&mut self.env, &mut self.out);
        let r = catch_unwind(AssertUnwindSafe(|| env.reset(seeds, mask, out.outputs())));
        match r {
            Ok(r) => r.map_err(|e| Failure::core(&e)),
            Err(_) => Err(Failure::internal("the reset panicked inside the simulation")),
        }
    }

    /// At least the wire size of the observations `uids` (duplicates counted once each time).
    pub fn wire_bound(&self, uids: &[u64]) -> usize {
        let mut seen = Vec::with_capacity(uids.len());
        let mut n = 0usize;
        for &uid in uids {
            let Some((_, spec)) =
                usize::try_from(uid).ok().and_then(|u| u.checked_sub(1)).and_then(|i| self.outputs.get(i))
            else {
                continue;
            };
            if seen.contains(&uid) {
                continue;
            }
            seen.push(uid);
            // A uint32 varint takes at most 5 bytes; 64 covers the keys, lengths and shape.
            let per = match spec.dtype {
                DType::Uint32 => 5,
                d => d.size(),
            };
            n = n.saturating_add(spec.count().saturating_mul(per)).saturating_add(64);
        }
        n
    }

    /// Appends observation `uid` (1-based) as a `StepResponse.observations` entry in wire
    /// bytes; false for an unknown uid.
    pub fn observe_wire(&self, uid: u64, out: &mut Vec<u8>) -> bool {
        let Some((field, spec)) =
            usize::try_from(uid).ok().and_then(|u| u.checked_sub(1)).and_then(|i| self.outputs.get(i))
        else {
            return false;
        };
        encode_wire(&self.out, field, uid, &spec.shape, out)
    }

    /// Observation `uid` (1-based) as a tensor, or None for an unknown uid.
    pub fn observe(&self, uid: u64) -> Option<Tensor> {
        let idx = usize::try_from(uid).ok()?.checked_sub(1)?;
        let (field, spec) = self.outputs.get(idx)?;
        encode(&self.out, field, &spec.shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use formation_core::env::Env;
    use std::collections::HashMap;
    use tonic::Code;

    const LIMITS: Limits = Limits { max_env_agents: 1 << 22, max_response_bytes: 64 << 20 };

    fn settings(pairs: &[(&str, Json)]) -> Vec<(String, Json)> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()
    }

    #[test]
    fn every_output_field_is_an_observation_with_its_data() {
        let w = World::create(&settings(&[("scenario", "paper_fig1_v0".into())]), &LIMITS).unwrap();
        assert_eq!(w.num_observations(), formation_core::env::outputs::FIELDS.len());
        for (uid, spec) in (1..).zip(w.observation_specs()) {
            let t = w.observe(uid).unwrap_or_else(|| panic!("{} has no encoder", spec.name));
            assert_eq!(t.shape, spec.shape.iter().map(|&d| d as i32).collect::<Vec<_>>(), "{}", spec.name);
            assert_eq!(tensor::payload_dtype(&t.payload), Some(spec.dtype), "{}", spec.name);
        }
        assert!(w.observe(0).is_none() && w.observe(w.num_observations() as u64 + 1).is_none());
    }

    #[test]
    fn wire_observations_are_the_bytes_prost_writes() {
        use prost::Message;
        for pairs in [
            vec![("scenario", "paper_fig1_v0".into())],
            vec![("scenario", "paper_fig2_v0".into()), ("num_envs", 5.into())],
        ] {
            let mut w = World::create(&settings(&pairs), &LIMITS).unwrap();
            let a = tensor::floats(&w.action_spec().shape, vec![0.5; w.action_spec().count()]);
            for _ in 0..30 {
                w.set_action(&a).unwrap();
                w.step().unwrap();
            }
            for uid in 1..=w.num_observations() as u64 {
                let mut raw = vec![];
                assert!(w.observe_wire(uid, &mut raw));
                let want = crate::gen::dm_env_rpc::v1::StepResponse {
                    state: 1,
                    observations: HashMap::from([(uid, w.observe(uid).unwrap())]),
                };
                let want = crate::gen::dm_env_rpc::v1::EnvironmentResponse {
                    payload: Some(crate::gen::dm_env_rpc::v1::environment_response::Payload::Step(want)),
                }
                .encode_to_vec();
                assert_eq!(tensor::wire::step_response(1, &raw), want, "uid {uid}");
            }
            assert!(!w.observe_wire(0, &mut vec![]) && !w.observe_wire(w.num_observations() as u64 + 1, &mut vec![]));
        }
    }

    #[test]
    fn a_single_world_steps_like_the_core_env() {
        let mut w =
            World::create(&settings(&[("scenario", "paper_fig1_v0".into()), ("seed", 3.into())]), &LIMITS).unwrap();
        let mut env = Env::new(builtin::load("paper_fig1_v0").unwrap(), EnvOptions::default()).unwrap();
        env.reset(Some(3)).unwrap();
        let k = env.controlled().len();
        let t = tensor::floats(&[k, 2], vec![0.25; 2 * k]);
        for _ in 0..50 {
            w.set_action(&t).unwrap();
            w.step().unwrap();
            env.step(&vec![0.25; 2 * k]).unwrap();
        }
        assert_eq!(w.observe(1).unwrap(), tensor::floats(&[k, env.obs_dim()], env.outputs().obs.clone()));
    }

    #[test]
    fn bad_settings_fail_with_the_core_message() {
        let e = World::create(&settings(&[("scenario", "no_such_v0".into())]), &LIMITS).err().unwrap();
        assert_eq!(e.code, Code::InvalidArgument);
        assert_eq!(e.message, builtin::load("no_such_v0").err().unwrap().to_string());
        let e = World::create(&settings(&[("scenario", "paper_fig1_v0".into()), ("u_max", (-1.0).into())]), &LIMITS)
            .err()
            .unwrap();
        assert!(e.message.contains("u_max"), "{}", e.message);
        let e = World::create(&settings(&[("scenario", "paper_fig1_v0".into()), ("bogus", 1.into())]), &LIMITS)
            .err()
            .unwrap();
        assert!(e.message.contains("bogus"), "{}", e.message);
        let e = World::create(&settings(&[("u_max", 1.0.into())]), &LIMITS).err().unwrap();
        assert!(e.message.starts_with("scenario: required"), "{}", e.message);
    }

    #[test]
    fn out_of_range_actions_name_agent_and_values() {
        let mut w = World::create(&settings(&[("scenario", "paper_fig1_v0".into())]), &LIMITS).unwrap();
        let k = w.agents().len();
        let mut v = vec![0.0f32; 2 * k];
        v[3] = 2.0;
        let e = w.set_action(&tensor::floats(&[k, 2], v)).unwrap_err();
        assert_eq!(e.message, "agent_1: action must be in [-1, 1], got [0, 2]");
        let mut v = vec![0.0f32; 2 * k];
        v[0] = f32::NAN;
        let e = w.set_action(&tensor::floats(&[k, 2], v)).unwrap_err();
        assert_eq!(e.message, "agent_0: action must be finite, got [NaN, 0]");
    }

    #[test]
    fn oversize_replies_are_refused_before_the_envs_are_allocated() {
        // 1.3M envs fit the robot limit (4M) but not a 64 MiB reply: refused at once.
        let t0 = std::time::Instant::now();
        let e =
            World::create(&settings(&[("scenario", "paper_fig1_v0".into()), ("num_envs", 1_300_000.into())]), &LIMITS)
                .err()
                .unwrap();
        assert_eq!(e.code, Code::ResourceExhausted);
        assert!(e.message.contains("step reply"), "{}", e.message);
        assert!(t0.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn oversize_batches_are_resource_exhausted() {
        let limits = Limits { max_env_agents: 1000, max_response_bytes: 64 << 20 };
        let e = World::create(&settings(&[("scenario", "paper_fig1_v0".into()), ("num_envs", 1000.into())]), &limits)
            .err()
            .unwrap();
        assert_eq!(e.code, Code::ResourceExhausted);
    }
}
