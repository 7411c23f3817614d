//! One connection's requests (CreateWorld, JoinWorld, Step, Reset, ResetWorld, LeaveWorld,
//! DestroyWorld, the properties extension) against the server's shared worlds.
//!
//! A world is joined by at most one connection (the team controller of all its robots). Its
//! sequence phase follows dm_env_rpc: the first step of a sequence ignores its actions and
//! returns the current observations; terminated -> TERMINATED, truncated -> INTERRUPTED, and
//! the next step starts a new sequence (the env's stream continues, as a local autoreset).
//! A batched world always answers RUNNING; its envs reset themselves (NEXT_STEP).

use std::collections::hash_map::RandomState;
use std::collections::HashMap;
use std::hash::{BuildHasher, Hasher};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use prost::Message;

use crate::error::{Failure, Reply};
use crate::gen::dm_env_rpc::v1::environment_request::Payload as Req;
use crate::gen::dm_env_rpc::v1::environment_response::Payload as Resp;
use crate::gen::dm_env_rpc::v1::extensions::properties as props;
use crate::gen::dm_env_rpc::v1::{
    ActionObservationSpecs, CreateWorldResponse, DestroyWorldResponse, EnvironmentRequest, EnvironmentResponse,
    EnvironmentStateType, JoinWorldResponse, LeaveWorldResponse, ResetResponse, ResetWorldResponse, StepRequest,
    StepResponse, Tensor,
};
use crate::tensor::{self, DType, Spec};
use crate::world::{Ended, Limits, World};

/// Uid of the one action, `action`.
pub const ACTION_UID: u64 = 1;

const PROPERTY_REQUEST: &str = "type.googleapis.com/dm_env_rpc.v1.extensions.properties.PropertyRequest";
const PROPERTY_RESPONSE: &str = "type.googleapis.com/dm_env_rpc.v1.extensions.properties.PropertyResponse";

/// Where a world's sequence is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// Just reset: the next step ignores actions and returns the observations, RUNNING.
    Fresh,
    Running,
    /// The last step answered TERMINATED or INTERRUPTED: the next step resets (stream continues).
    Ended,
    /// Reset by ResetWorld while a sequence ran: the next step answers INTERRUPTED.
    Interrupted,
}

/// A world and its sharing state.
pub struct Slot {
    world: World,
    joined: bool,
    /// Its creator's connection is gone: destroyed when nobody is joined.
    orphan: bool,
    phase: Phase,
    /// Set by a failure inside the simulation: steps fail until a reset.
    broken: Option<String>,
}

/// The server's worlds and counters, shared by all connections.
pub struct Registry {
    worlds: Mutex<HashMap<String, Arc<Mutex<Slot>>>>,
    connections: AtomicUsize,
    created: AtomicU64,
    names: RandomState,
    pub limits: ServerLimits,
}

/// Limits of the whole server.
#[derive(Clone, Copy, Debug)]
pub struct ServerLimits {
    pub max_connections: usize,
    pub max_worlds: usize,
    pub world: Limits,
}

impl Default for ServerLimits {
    fn default() -> Self {
        ServerLimits {
            max_connections: 256,
            max_worlds: 64,
            world: Limits { max_env_agents: 1 << 22, max_response_bytes: 64 << 20 },
        }
    }
}

/// Batches of at most this many robots (num_envs x N) step on one thread by default: a step
/// takes tens of microseconds (B = 64, N = 3: 15-60 us), less than waking a pool's threads.
pub const LIGHT_ROBOTS: usize = 256;

/// Worlds of at most this many robots step on the async worker that read the request; larger
/// ones in `block_in_place`, which first hands the worker's other streams to another thread.
/// The hand-off costs more than the wait it spares other streams for steps of milliseconds:
/// paper_fig1_v0 at B = 4096 (12,288 robots) on 2 cores, the step and its reply took
/// 0.57-0.61 ms on the worker against 0.72-0.92 ms in `block_in_place`. The runtime's other
/// worker serves the other connections meanwhile.
pub const BLOCKING_ROBOTS: usize = 1 << 16;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while a world was locked is caught inside World (catch_unwind); a poisoned lock
    // can only come from a bug here, and the data it guards stays consistent.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Counts one connection while alive.
pub struct ConnectionGuard(Arc<Registry>);

impl Drop for ConnectionGuard {
    fn drop(&mut self) {
        self.0.connections.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Registry {
    pub fn new(limits: ServerLimits) -> Arc<Self> {
        Arc::new(Registry {
            worlds: Mutex::new(HashMap::new()),
            connections: AtomicUsize::new(0),
            created: AtomicU64::new(0),
            names: RandomState::new(),
            limits,
        })
    }

    /// Admits a connection, or RESOURCE_EXHAUSTED past `max_connections`.
    pub fn connect(self: &Arc<Self>) -> Reply<ConnectionGuard> {
        let n = self.connections.fetch_add(1, Ordering::SeqCst);
        let guard = ConnectionGuard(self.clone());
        if n >= self.limits.max_connections {
            return Err(Failure::exhausted(format!(
                "this server serves at most {} connections at once",
                self.limits.max_connections
            )));
        }
        Ok(guard)
    }

    pub fn connections(&self) -> usize {
        self.connections.load(Ordering::SeqCst)
    }
    pub fn worlds(&self) -> usize {
        lock(&self.worlds).len()
    }

    /// A fresh world name: 128 unpredictable bits (a capability, not a counter).
    fn new_name(&self) -> String {
        let c = self.created.fetch_add(1, Ordering::SeqCst);
        let mut words = [0u64; 2];
        for (i, w) in words.iter_mut().enumerate() {
            let mut h = self.names.build_hasher();
            h.write_u64(c);
            h.write_usize(i);
            h.write_u128(
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos(),
            );
            *w = h.finish();
        }
        format!("world-{:016x}{:016x}", words[0], words[1])
    }

    fn get(&self, name: &str) -> Reply<Arc<Mutex<Slot>>> {
        lock(&self.worlds)
            .get(name)
            .cloned()
            .ok_or_else(|| Failure::not_found(format!("world {name:?} does not exist")))
    }
}

/// One connection's state.
pub struct Session {
    reg: Arc<Registry>,
    joined: Option<(String, Arc<Mutex<Slot>>)>,
    created: Vec<String>,
    /// The last step reply's buffer, reused for the next once the transport let go of it.
    reply: Arc<Vec<u8>>,
    _guard: ConnectionGuard,
}

fn no_settings(what: &str, settings: &HashMap<String, Tensor>) -> Reply<()> {
    if let Some(k) = settings.keys().min() {
        return Err(Failure::invalid(format!("{what}: unknown setting {k:?} ({what} takes none)")));
    }
    Ok(())
}

fn specs_of(world: &World) -> ActionObservationSpecs {
    ActionObservationSpecs {
        actions: HashMap::from([(ACTION_UID, world.action_spec().to_proto())]),
        observations: world.observation_specs().enumerate().map(|(i, s)| (i as u64 + 1, s.to_proto())).collect(),
    }
}

/// Reset settings: `seed` (an integer, or one per env of a batch; env b of a batch gets
/// seed + b from a single seed, as the local BatchEnv) and, for a batch, `mask`.
fn reset_args(what: &str, world: &World, settings: &HashMap<String, Tensor>) -> Reply<(Vec<u64>, Vec<bool>)> {
    let mut seeds = vec![];
    let mut mask = vec![];
    let mut keys: Vec<&String> = settings.keys().collect();
    keys.sort();
    for key in keys {
        let t = &settings[key];
        match (key.as_str(), world.num_envs()) {
            ("seed", None) => seeds = vec![tensor::scalar_u64("seed", t)?],
            ("seed", Some(b)) => {
                let v = tensor::decode_u64s("seed", t)?;
                seeds = match (t.shape.is_empty(), v.len()) {
                    (true, 1) => (0..b as u64).map(|i| v[0].wrapping_add(i)).collect(),
                    (false, n) if n == b => v,
                    (_, n) => return Err(Failure::invalid(format!("seed: expected an integer or {b} seeds, got {n}"))),
                };
            }
            ("mask", Some(b)) => mask = tensor::decode_bools("mask", t, &[b])?,
            ("mask", None) => return Err(Failure::invalid("mask: only a batched world (num_envs set) takes a mask")),
            (k, _) => return Err(Failure::invalid(format!("{what}: unknown setting {k:?} (expected seed or mask)"))),
        }
    }
    Ok((seeds, mask))
}

impl Session {
    pub fn new(reg: Arc<Registry>, guard: ConnectionGuard) -> Self {
        Session { reg, joined: None, created: vec![], reply: Arc::default(), _guard: guard }
    }

    /// Answers one request; failures are in-band.
    pub fn handle(&mut self, req: EnvironmentRequest) -> EnvironmentResponse {
        let payload = match req.payload {
            None => Err(Failure::invalid("request: an EnvironmentRequest without a payload")),
            Some(p) => self.dispatch(p),
        };
        EnvironmentResponse {
            payload: Some(match payload {
                Ok(p) => p,
                Err(f) => Resp::Error(f.to_status()),
            }),
        }
    }

    fn dispatch(&mut self, p: Req) -> Reply<Resp> {
        match p {
            Req::CreateWorld(r) => {
                self.create(&r.settings).map(|world_name| Resp::CreateWorld(CreateWorldResponse { world_name }))
            }
            Req::JoinWorld(r) => {
                no_settings("JoinWorld", &r.settings)?;
                self.join(&r.world_name).map(|specs| Resp::JoinWorld(JoinWorldResponse { specs: Some(specs) }))
            }
            Req::Step(r) => self.step(&r).map(Resp::Step),
            Req::Reset(r) => self.reset(&r.settings).map(|specs| Resp::Reset(ResetResponse { specs: Some(specs) })),
            Req::ResetWorld(r) => {
                self.reset_world(&r.world_name, &r.settings).map(|()| Resp::ResetWorld(ResetWorldResponse {}))
            }
            Req::LeaveWorld(_) => {
                self.leave();
                Ok(Resp::LeaveWorld(LeaveWorldResponse {}))
            }
            Req::DestroyWorld(r) => self.destroy(&r.world_name).map(|()| Resp::DestroyWorld(DestroyWorldResponse {})),
            Req::Extension(any) => self.extension(&any).map(Resp::Extension),
        }
    }

    fn create(&mut self, settings: &HashMap<String, Tensor>) -> Reply<String> {
        if self.reg.worlds() >= self.reg.limits.max_worlds {
            return Err(Failure::exhausted(format!("this server holds at most {} worlds", self.reg.limits.max_worlds)));
        }
        let values = tensor::settings_json(settings)?;
        let world = World::create(&values, &self.reg.limits.world)?;
        let name = self.reg.new_name();
        let slot = Slot { world, joined: false, orphan: false, phase: Phase::Fresh, broken: None };
        {
            let mut worlds = lock(&self.reg.worlds);
            if worlds.len() >= self.reg.limits.max_worlds {
                return Err(Failure::exhausted(format!(
                    "this server holds at most {} worlds",
                    self.reg.limits.max_worlds
                )));
            }
            worlds.insert(name.clone(), Arc::new(Mutex::new(slot)));
        }
        self.created.push(name.clone());
        Ok(name)
    }

    fn join(&mut self, name: &str) -> Reply<ActionObservationSpecs> {
        if let Some((joined, _)) = &self.joined {
            return Err(Failure::precondition(format!("already joined to world {joined:?}: leave it first")));
        }
        let slot = self.reg.get(name)?;
        let specs = {
            let mut s = lock(&slot);
            if s.joined {
                return Err(Failure::precondition(format!(
                    "world {name:?} is joined by another connection (one controller per world)"
                )));
            }
            if s.phase != Phase::Fresh && s.broken.is_none() {
                s.world.reset(&[], &[])?;
                s.phase = Phase::Fresh;
            }
            s.joined = true;
            specs_of(&s.world)
        };
        self.joined = Some((name.to_string(), slot));
        Ok(specs)
    }

    fn joined(&self) -> Reply<&Arc<Mutex<Slot>>> {
        self.joined
            .as_ref()
            .map(|(_, s)| s)
            .ok_or_else(|| Failure::precondition("not joined to a world: send JoinWorld first"))
    }

    /// Whether answering `req` takes at most a few milliseconds (a step or reset of a world of
    /// at most [`BLOCKING_ROBOTS`] robots, join, leave, properties), so that it may run on the
    /// async worker that read it.
    pub fn is_light(&self, req: &EnvironmentRequest) -> bool {
        let small = || {
            self.joined.as_ref().is_some_and(|(_, slot)| {
                let s = lock(slot);
                s.world.num_envs().unwrap_or(1).saturating_mul(s.world.agents().len()) <= BLOCKING_ROBOTS
            })
        };
        match &req.payload {
            Some(Req::Step(_) | Req::Reset(_)) => small(),
            Some(Req::JoinWorld(_) | Req::LeaveWorld(_) | Req::Extension(_)) => true,
            _ => false,
        }
    }

    /// Answers one request as its gRPC frame: the prefix, then the wire bytes of its
    /// `EnvironmentResponse` (a step's observations written straight from the env's buffers,
    /// see [`tensor::wire`]). Returns the bytes and where the frame starts in them.
    pub fn handle_encoded(&mut self, req: EnvironmentRequest) -> (Arc<Vec<u8>>, usize) {
        if let Some(Req::Step(r)) = &req.payload {
            // One buffer of the reply's size, the last reply's when the transport is done with
            // it: growing one step by step re-copies megabytes, a fresh one faults in every page.
            let bound =
                self.joined.as_ref().map_or(0, |(_, slot)| lock(slot).world.wire_bound(&r.requested_observations));
            let mut buf = Arc::try_unwrap(std::mem::take(&mut self.reply)).unwrap_or_default();
            buf.clear();
            buf.reserve(tensor::wire::HEADROOM + bound);
            buf.resize(tensor::wire::HEADROOM, 0);
            return match self.step_into(r, Some(&mut buf)) {
                Ok(resp) => {
                    let start = tensor::wire::finish_step_response(resp.state, &mut buf);
                    let start = tensor::wire::grpc_frame(&mut buf, start);
                    self.reply = Arc::new(buf);
                    (self.reply.clone(), start)
                }
                Err(f) => {
                    self.reply = Arc::new(buf);
                    let reply = EnvironmentResponse { payload: Some(Resp::Error(f.to_status())) };
                    (Arc::new(tensor::wire::framed(&reply)), 0)
                }
            };
        }
        (Arc::new(tensor::wire::framed(&self.handle(req))), 0)
    }

    fn step(&mut self, r: &StepRequest) -> Reply<StepResponse> {
        self.step_into(r, None)
    }

    /// A step; its observations go into the reply's map, or as wire bytes into `wire`.
    fn step_into(&mut self, r: &StepRequest, wire: Option<&mut Vec<u8>>) -> Reply<StepResponse> {
        let slot = self.joined()?.clone();
        let mut s = lock(&slot);
        if let Some(why) = &s.broken {
            return Err(Failure::precondition(format!("the world is broken by an earlier failure ({why}): reset it")));
        }
        let n_obs = s.world.num_observations() as u64;
        if let Some(bad) = r.requested_observations.iter().find(|&&u| u == 0 || u > n_obs) {
            return Err(Failure::invalid(format!(
                "requested_observations: unknown observation uid {bad} (uids are 1 to {n_obs})"
            )));
        }
        let batched = s.world.num_envs().is_some();
        let state = match s.phase {
            Phase::Fresh => {
                s.phase = Phase::Running;
                EnvironmentStateType::Running
            }
            Phase::Interrupted => {
                s.phase = Phase::Fresh;
                EnvironmentStateType::Interrupted
            }
            Phase::Ended => {
                s.world.reset(&[], &[]).inspect_err(|f| s.broken = Some(f.message.clone()))?;
                s.phase = Phase::Running;
                EnvironmentStateType::Running
            }
            Phase::Running => {
                if let Some(bad) = r.actions.keys().find(|&&u| u != ACTION_UID) {
                    return Err(Failure::invalid(format!(
                        "actions: unknown action uid {bad} (the action is uid {ACTION_UID})"
                    )));
                }
                let Some(t) = r.actions.get(&ACTION_UID) else {
                    return Err(Failure::invalid(format!("actions: the action (uid {ACTION_UID}) is missing")));
                };
                s.world.set_action(t)?;
                match s.world.step() {
                    Err(f) => {
                        if f.code == tonic::Code::Internal {
                            s.broken = Some(f.message.clone());
                        }
                        return Err(f);
                    }
                    Ok(_) if batched => EnvironmentStateType::Running,
                    Ok(Ended::No) => EnvironmentStateType::Running,
                    Ok(Ended::Terminated) => {
                        s.phase = Phase::Ended;
                        EnvironmentStateType::Terminated
                    }
                    Ok(Ended::Truncated) => {
                        s.phase = Phase::Ended;
                        EnvironmentStateType::Interrupted
                    }
                }
            }
        };
        let mut observations = HashMap::with_capacity(r.requested_observations.len());
        match wire {
            Some(out) => {
                let mut seen = Vec::with_capacity(r.requested_observations.len());
                for &uid in &r.requested_observations {
                    if !seen.contains(&uid) {
                        seen.push(uid);
                        // The uid was checked above.
                        s.world.observe_wire(uid, out);
                    }
                }
            }
            None => {
                for &uid in &r.requested_observations {
                    if let std::collections::hash_map::Entry::Vacant(e) = observations.entry(uid) {
                        // The uid was checked above.
                        e.insert(s.world.observe(uid).unwrap_or_default());
                    }
                }
            }
        }
        Ok(StepResponse { state: state as i32, observations })
    }

    fn reset(&mut self, settings: &HashMap<String, Tensor>) -> Reply<ActionObservationSpecs> {
        let slot = self.joined()?.clone();
        let mut s = lock(&slot);
        let (seeds, mask) = reset_args("Reset", &s.world, settings)?;
        s.world.reset(&seeds, &mask)?;
        s.broken = None;
        s.phase = Phase::Fresh;
        Ok(specs_of(&s.world))
    }

    fn reset_world(&mut self, name: &str, settings: &HashMap<String, Tensor>) -> Reply<()> {
        let slot = self.reg.get(name)?;
        let mut s = lock(&slot);
        let (seeds, mask) = reset_args("ResetWorld", &s.world, settings)?;
        s.world.reset(&seeds, &mask)?;
        s.broken = None;
        let batched = s.world.num_envs().is_some();
        s.phase = match s.phase {
            Phase::Running if s.joined && !batched => Phase::Interrupted,
            _ => Phase::Fresh,
        };
        Ok(())
    }

    fn leave(&mut self) {
        if let Some((name, slot)) = self.joined.take() {
            let orphan = {
                let mut s = lock(&slot);
                s.joined = false;
                s.orphan
            };
            if orphan {
                lock(&self.reg.worlds).remove(&name);
            }
        }
    }

    fn destroy(&mut self, name: &str) -> Reply<()> {
        let mut worlds = lock(&self.reg.worlds);
        let Some(slot) = worlds.get(name) else {
            return Err(Failure::not_found(format!("world {name:?} does not exist")));
        };
        if lock(slot).joined {
            return Err(Failure::precondition(format!("world {name:?} is joined: leave it before destroying it")));
        }
        worlds.remove(name);
        drop(worlds);
        self.created.retain(|n| n != name);
        Ok(())
    }

    fn extension(&mut self, any: &prost_types::Any) -> Reply<prost_types::Any> {
        if any.type_url != PROPERTY_REQUEST {
            return Err(Failure::unimplemented(format!(
                "extension {:?} is not served (this server serves the properties extension)",
                any.type_url
            )));
        }
        let req = props::PropertyRequest::decode(any.value.as_slice())
            .map_err(|e| Failure::invalid(format!("extension: undecodable PropertyRequest: {e}")))?;
        use props::property_request::Payload as P;
        use props::property_response::Payload as R;
        let payload = match req.payload {
            None => return Err(Failure::invalid("extension: a PropertyRequest without a payload")),
            Some(P::ReadProperty(r)) => {
                R::ReadProperty(props::ReadPropertyResponse { value: Some(self.read_property(&r.key)?) })
            }
            Some(P::WriteProperty(r)) => {
                let known = self.all_properties()?.iter().any(|(k, _, _)| *k == r.key);
                return Err(if known {
                    Failure::precondition(format!("property {:?} is read-only", r.key))
                } else {
                    Failure::not_found(format!("property {:?} does not exist", r.key))
                });
            }
            Some(P::ListProperty(r)) => {
                R::ListProperty(props::ListPropertyResponse { values: self.property_specs(&r.key)? })
            }
        };
        let resp = props::PropertyResponse { payload: Some(payload) };
        Ok(prost_types::Any { type_url: PROPERTY_RESPONSE.into(), value: resp.encode_to_vec() })
    }

    /// (key, spec, description) of every readable property; world ones need a joined world.
    fn all_properties(&self) -> Reply<Vec<(String, Spec, &'static str)>> {
        let mut out = vec![
            ("server.worlds".to_string(), Spec::new("server.worlds", DType::Int64, &[]), "worlds held by the server"),
            (
                "server.connections".to_string(),
                Spec::new("server.connections", DType::Int64, &[]),
                "open Process streams",
            ),
        ];
        if let Some((_, slot)) = &self.joined {
            let s = lock(slot);
            let k = s.world.agents().len();
            out.extend([
                (
                    "agents".to_string(),
                    Spec::new("agents", DType::String, &[k]),
                    "names of the controlled agents, in action row order",
                ),
                (
                    "scenario".to_string(),
                    Spec::new("scenario", DType::String, &[]),
                    "the resolved scenario (or family) as JSON",
                ),
                (
                    "spec".to_string(),
                    Spec::new("spec", DType::String, &[]),
                    "the core's EnvSpec as JSON: observation blocks, array specs, outputs",
                ),
                (
                    "reward_terms".to_string(),
                    Spec::new("reward_terms", DType::String, &[s.world.reward_terms().len()]),
                    "names of the reward_terms columns",
                ),
                ("dt".to_string(), Spec::new("dt", DType::Double, &[]), "env step, s"),
                ("max_cycles".to_string(), Spec::new("max_cycles", DType::Int64, &[]), "truncation horizon, steps"),
                (
                    "num_envs".to_string(),
                    Spec::new("num_envs", DType::Int64, &[]),
                    "envs of the world (0: a single env)",
                ),
            ]);
        }
        Ok(out)
    }

    fn read_property(&self, key: &str) -> Reply<Tensor> {
        let world_key =
            matches!(key, "agents" | "scenario" | "spec" | "reward_terms" | "dt" | "max_cycles" | "num_envs");
        match key {
            "server.worlds" => return Ok(tensor::int64s(&[], vec![self.reg.worlds() as i64])),
            "server.connections" => return Ok(tensor::int64s(&[], vec![self.reg.connections() as i64])),
            _ if !world_key => return Err(Failure::not_found(format!("property {key:?} does not exist"))),
            _ => {}
        }
        let slot = self
            .joined
            .as_ref()
            .map(|(_, s)| s)
            .ok_or_else(|| Failure::precondition(format!("property {key:?} is a world's: join a world first")))?;
        let s = lock(slot);
        let w = &s.world;
        Ok(match key {
            "agents" => tensor::strings(&[w.agents().len()], w.agents().to_vec()),
            "scenario" => tensor::strings(&[], vec![w.scenario_json().to_string()]),
            "spec" => tensor::strings(&[], vec![w.spec_json()]),
            "reward_terms" => {
                tensor::strings(&[w.reward_terms().len()], w.reward_terms().iter().map(|t| t.to_string()).collect())
            }
            "dt" => tensor::doubles(&[], vec![w.dt()]),
            "max_cycles" => tensor::int64s(&[], vec![w.max_cycles() as i64]),
            _ => tensor::int64s(&[], vec![w.num_envs().unwrap_or(0) as i64]),
        })
    }

    fn property_specs(&self, key: &str) -> Reply<Vec<props::PropertySpec>> {
        let all = self.all_properties()?;
        let spec = |name: &str, s: Option<&Spec>, readable: bool, listable: bool, d: &str| props::PropertySpec {
            spec: Some(match s {
                Some(s) => s.to_proto(),
                None => crate::gen::dm_env_rpc::v1::TensorSpec { name: name.to_string(), ..Default::default() },
            }),
            is_readable: readable,
            is_writable: false,
            is_listable: listable,
            description: d.to_string(),
        };
        match key {
            "" => {
                let mut out: Vec<_> = all
                    .iter()
                    .filter(|(k, _, _)| !k.contains('.'))
                    .map(|(k, s, d)| spec(k, Some(s), true, false, d))
                    .collect();
                out.push(spec("server", None, false, true, "the server's counters"));
                Ok(out)
            }
            "server" => Ok(all
                .iter()
                .filter(|(k, _, _)| k.starts_with("server."))
                .map(|(k, s, d)| spec(k, Some(s), true, false, d))
                .collect()),
            k if all.iter().any(|(a, _, _)| a == k) => Ok(vec![]),
            k => Err(Failure::not_found(format!("property {k:?} does not exist"))),
        }
    }
}

impl Drop for Session {
    /// A connection that goes away leaves its world, and its worlds go with it once nobody is joined.
    fn drop(&mut self) {
        self.leave();
        let mut worlds = lock(&self.reg.worlds);
        for name in std::mem::take(&mut self.created) {
            let Some(slot) = worlds.get(&name) else { continue };
            let joined = {
                let mut s = lock(slot);
                s.orphan = true;
                s.joined
            };
            if !joined {
                worlds.remove(&name);
            }
        }
    }
}
