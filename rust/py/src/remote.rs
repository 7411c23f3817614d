//! A core over formation-servers: `RemoteCore`, what `formation_gym.BatchEnv` (and the remote
//! `parallel_env`) ask of the in-process core, answered by worlds on one or more servers
//! (`formation_server::client`). The B envs are split into contiguous slices, one world per
//! server; requests go to every server before any reply is awaited, so they step at once.
//! Replies are decoded straight into NumPy buffers this object owns, the GIL released.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, TryLockError};
use std::time::Duration;

use formation_core::{Error, Kind};
use formation_server::client::{code_name, ClientError, Code, ConnectOptions, Dest, RemoteWorld, Target, Value};
use numpy::{PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyConnectionError, PyRuntimeError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString};

use crate::errors::{kind_error, to_py, ActionError, PreconditionError};

/// The client's tokio runtime, one per process (made again in a forked child, where the
/// parent's threads do not exist). A current-thread runtime, driven by the thread that waits
/// for a reply: that thread writes the requests and reads the replies itself, as a blocking
/// socket client does, with no hand-off to a runtime thread and back (a thread wake-up each
/// way, tens of microseconds on a VM, milliseconds on a loaded machine). Between calls a
/// ticker thread drives it every [`TICK`] that no call has, so that HTTP/2 pings and window
/// updates are answered while Python does other work: a server drops a connection whose
/// pings go unanswered.
struct Client {
    rt: tokio::runtime::Runtime,
    /// Calls driving the runtime now, and when the last one ended (ms since `epoch`).
    calls: AtomicUsize,
    last: AtomicU64,
    epoch: std::time::Instant,
}

/// How often an idle client's runtime is driven.
const TICK: Duration = Duration::from_millis(200);

impl Client {
    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    /// Runs `f` to completion on this thread, driving every connection meanwhile.
    fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        self.calls.fetch_add(1, Ordering::SeqCst);
        let out = self.rt.block_on(f);
        self.last.store(self.now_ms(), Ordering::SeqCst);
        self.calls.fetch_sub(1, Ordering::SeqCst);
        out
    }

    /// The ticker's turn: a few passes over the ready tasks and the sockets, when idle.
    fn tick(&self) {
        let idle = self.calls.load(Ordering::SeqCst) == 0
            && self.now_ms().saturating_sub(self.last.load(Ordering::SeqCst)) >= TICK.as_millis() as u64;
        if idle {
            self.block_on(async {
                for _ in 0..4 {
                    tokio::task::yield_now().await;
                }
            });
        }
    }
}

fn runtime() -> PyResult<Arc<Client>> {
    static RT: Mutex<Option<(u32, Arc<Client>)>> = Mutex::new(None);
    let mut g = RT.lock().unwrap_or_else(|e| e.into_inner());
    let pid = std::process::id();
    if let Some((p, rt)) = g.as_ref() {
        if *p == pid {
            return Ok(rt.clone());
        }
        // A fork's copy: its threads are the parent's; never shut it down here.
        if let Some((_, old)) = g.take() {
            std::mem::forget(old);
        }
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| PyRuntimeError::new_err(format!("cannot start the client's runtime: {e}")))?;
    let client =
        Arc::new(Client { rt, calls: AtomicUsize::new(0), last: AtomicU64::new(0), epoch: std::time::Instant::now() });
    let ticker = Arc::downgrade(&client);
    std::thread::Builder::new()
        .name("formation-gym-client".into())
        .spawn(move || loop {
            std::thread::sleep(TICK);
            match ticker.upgrade() {
                Some(c) => c.tick(),
                None => return,
            }
        })
        .map_err(|e| PyRuntimeError::new_err(format!("cannot start the client's ticker thread: {e}")))?;
    *g = Some((pid, client.clone()));
    Ok(client)
}

fn remote_error(py: Python<'_>, code: Code, message: &str) -> PyErr {
    let made = py
        .import("formation_gym.remote._connection")
        .and_then(|m| m.getattr("RemoteError"))
        .and_then(|cls| cls.call1((code_name(code), message)));
    match made {
        Ok(e) => PyErr::from_value(e),
        Err(e) => e,
    }
}

/// A client error as the exception the grpcio client raises for it: the core's kind (named by
/// the server's detail, or from the code alone), else `RemoteError` with the gRPC code;
/// `ConnectionError` when no channel could be had.
fn to_py_err(py: Python<'_>, e: ClientError) -> PyErr {
    match e {
        ClientError::Unreachable(m) => PyConnectionError::new_err(m),
        ClientError::Answered(f) => match f.kind.or_else(|| Kind::of_code(f.code as i32)) {
            Some(kind) => kind_error(kind, f.message),
            None => remote_error(py, f.code, &f.message),
        },
        ClientError::Lost(f) => remote_error(py, f.code, &f.message),
    }
}

/// A setting's Python value as a tensor value (what the grpcio client packs).
fn setting(name: &str, v: &Bound<'_, PyAny>) -> PyResult<Value> {
    let bad = || {
        to_py(Error::options(
            name,
            format!(
                "cannot send {} to the server (a number, string, bool or list)",
                v.repr().map_or("?".into(), |r| r.to_string())
            ),
        ))
    };
    if v.is_instance_of::<PyBool>() {
        return Ok(Value::Bool(v.extract()?));
    }
    if v.is_instance_of::<PyInt>() {
        return v.extract().map(Value::Int).map_err(|_| bad());
    }
    if v.is_instance_of::<PyFloat>() {
        return Ok(Value::Float(v.extract()?));
    }
    if v.is_instance_of::<PyString>() {
        return Ok(Value::Str(v.extract()?));
    }
    if let Ok(list) = v.cast::<PyList>() {
        let items: Vec<Bound<'_, PyAny>> = list.iter().collect();
        let num = |x: &Bound<'_, PyAny>| !x.is_instance_of::<PyBool>();
        if items.iter().all(|x| x.is_instance_of::<PyInt>() && num(x)) {
            return items
                .iter()
                .map(|x| x.extract())
                .collect::<PyResult<Vec<i64>>>()
                .map(Value::Ints)
                .map_err(|_| bad());
        }
        if items.iter().all(|x| (x.is_instance_of::<PyInt>() || x.is_instance_of::<PyFloat>()) && num(x)) {
            return items.iter().map(|x| x.extract()).collect::<PyResult<Vec<f64>>>().map(Value::Floats);
        }
    }
    Err(bad())
}

/// A NumPy buffer of one fetched output, (B, ...).
enum Buf {
    F32(Py<PyArrayDyn<f32>>),
    F64(Py<PyArrayDyn<f64>>),
    Bool(Py<PyArrayDyn<bool>>),
    U32(Py<PyArrayDyn<u32>>),
}

struct Output {
    name: String,
    buf: Buf,
    /// Values per env.
    per_env: usize,
}

/// A world and its envs [lo, hi) of the batch.
struct Shard {
    world: RemoteWorld,
    lo: usize,
    hi: usize,
    /// The uids of the fetched outputs on this server, in `State::outputs` order.
    requested: Vec<u64>,
}

/// What a step in flight waits for.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Pending {
    Step,
    Reset,
}

struct State {
    shards: Vec<Shard>,
    outputs: Vec<Output>,
    scratch: Vec<f32>,
    pending: Option<(Pending, tokio::time::Instant)>,
    closed: bool,
}

/// Worlds on formation-servers behind the in-process core's API.
#[pyclass(module = "formation_gym._core", name = "RemoteCore", frozen)]
pub struct PyRemoteCore {
    state: Mutex<State>,
    outputs: Py<PyDict>,
    spec_json: String,
    scenario_json: String,
    addresses: Vec<String>,
    num_envs: usize,
    single: bool,
    num_agents: usize,
    num_threads: usize,
}

/// Borrows of the output buffers, and the slices of each shard.
fn with_dests<R>(
    py: Python<'_>,
    st: &mut State,
    f: impl FnOnce(&mut [Shard], Vec<Vec<Target<'_>>>) -> R + Send,
) -> PyResult<R>
where
    R: Send,
{
    let busy = |name: &str, e: numpy::BorrowError| {
        PyRuntimeError::new_err(format!("{name}: the output buffer is borrowed elsewhere ({e})"))
    };
    let mut f32s = vec![];
    let mut f64s = vec![];
    let mut bools = vec![];
    let mut u32s = vec![];
    for o in &st.outputs {
        match &o.buf {
            Buf::F32(a) => f32s.push(a.bind(py).try_readwrite().map_err(|e| busy(&o.name, e))?),
            Buf::F64(a) => f64s.push(a.bind(py).try_readwrite().map_err(|e| busy(&o.name, e))?),
            Buf::Bool(a) => bools.push(a.bind(py).try_readwrite().map_err(|e| busy(&o.name, e))?),
            Buf::U32(a) => u32s.push(a.bind(py).try_readwrite().map_err(|e| busy(&o.name, e))?),
        }
    }
    let mut slices: Vec<Dest<'_>> = Vec::with_capacity(st.outputs.len());
    let (mut i32_, mut i64_, mut ib, mut iu) = (f32s.iter_mut(), f64s.iter_mut(), bools.iter_mut(), u32s.iter_mut());
    for o in &st.outputs {
        // The buffers are C-contiguous arrays this object made.
        let d = match o.buf {
            Buf::F32(_) => Dest::F32(i32_.next().map(|a| a.as_slice_mut()).transpose()?.unwrap_or_default()),
            Buf::F64(_) => Dest::F64(i64_.next().map(|a| a.as_slice_mut()).transpose()?.unwrap_or_default()),
            Buf::Bool(_) => Dest::Bool(ib.next().map(|a| a.as_slice_mut()).transpose()?.unwrap_or_default()),
            Buf::U32(_) => Dest::U32(iu.next().map(|a| a.as_slice_mut()).transpose()?.unwrap_or_default()),
        };
        slices.push(d);
    }
    // Each shard's slice of each buffer.
    let mut per_shard: Vec<Vec<Target<'_>>> = st.shards.iter().map(|_| Vec::new()).collect();
    for (o, mut d) in st.outputs.iter().zip(slices) {
        for (j, sh) in st.shards.iter().enumerate() {
            let n = (sh.hi - sh.lo) * o.per_env;
            let (head, tail) = split(d, n);
            let uid = sh.requested[per_shard[j].len()];
            per_shard[j].push(Target { uid, name: &o.name, dest: head });
            d = tail;
        }
    }
    let shards = &mut st.shards[..];
    Ok(py.detach(move || f(shards, per_shard)))
}

fn split(d: Dest<'_>, n: usize) -> (Dest<'_>, Dest<'_>) {
    match d {
        Dest::F32(s) => {
            let (a, b) = s.split_at_mut(n);
            (Dest::F32(a), Dest::F32(b))
        }
        Dest::F64(s) => {
            let (a, b) = s.split_at_mut(n);
            (Dest::F64(a), Dest::F64(b))
        }
        Dest::Bool(s) => {
            let (a, b) = s.split_at_mut(n);
            (Dest::Bool(a), Dest::Bool(b))
        }
        Dest::U32(s) => {
            let (a, b) = s.split_at_mut(n);
            (Dest::U32(a), Dest::U32(b))
        }
    }
}

impl PyRemoteCore {
    /// The state, waiting (without the GIL) while another thread uses it.
    fn lock(&self, py: Python<'_>) -> PyResult<MutexGuard<'_, State>> {
        loop {
            match self.state.try_lock() {
                Ok(g) => return Ok(g),
                Err(TryLockError::WouldBlock) => py.detach(|| std::thread::sleep(Duration::from_micros(20))),
                Err(TryLockError::Poisoned(p)) => return Ok(p.into_inner()),
            }
        }
    }

    fn open<'a>(&self, py: Python<'_>, st: &'a mut MutexGuard<'_, State>) -> PyResult<&'a mut State> {
        let _ = py;
        if st.closed {
            return Err(PreconditionError::new_err("this remote env is closed"));
        }
        Ok(&mut **st)
    }

    /// Waits for the replies of what is in flight and decodes them into the buffers.
    fn wait(&self, py: Python<'_>, st: &mut State) -> PyResult<()> {
        let Some((what, deadline)) = st.pending.take() else {
            return Err(PreconditionError::new_err("step_wait: no step in flight (call step_async first)"));
        };
        let rt = runtime()?;
        let r = with_dests(py, st, |shards, mut targets| {
            rt.block_on(async {
                for (sh, t) in shards.iter_mut().zip(targets.iter_mut()) {
                    let step = match what {
                        Pending::Step => sh.world.recv_step(deadline).await?,
                        Pending::Reset => sh.world.recv_reset(deadline).await?,
                    };
                    formation_server::client::decode_step(&step, t)?;
                }
                Ok::<(), ClientError>(())
            })
        })?;
        r.map_err(|e| to_py_err(py, e))
    }

    fn send_step(&self, py: Python<'_>, st: &mut State, actions: PyReadonlyArrayDyn<'_, f64>) -> PyResult<()> {
        if st.pending.is_some() {
            return Err(PreconditionError::new_err("step: a step is in flight (call step_wait first)"));
        }
        let want = self.num_envs * self.num_agents * 2;
        if actions.len() != want {
            return Err(ActionError::new_err(format!(
                "actions: expected {want} values ({} envs x {} agents x 2), got shape {:?}",
                self.num_envs,
                self.num_agents,
                actions.shape()
            )));
        }
        let a = actions.as_array();
        let owned;
        let flat: &[f64] = match a.as_slice() {
            Some(s) => s,
            None => {
                owned = a.iter().copied().collect::<Vec<f64>>();
                &owned
            }
        };
        let per = self.num_agents * 2;
        let State { shards, scratch, .. } = st;
        let mut deadline = None;
        for sh in shards.iter_mut() {
            sh.world
                .send_step(&flat[sh.lo * per..sh.hi * per], &sh.requested, scratch)
                .map_err(|e| to_py_err(py, e))?;
            deadline.get_or_insert(sh.world.deadline());
        }
        st.pending = deadline.map(|d| (Pending::Step, d));
        Ok(())
    }
}

#[pymethods]
impl PyRemoteCore {
    /// Connects to every address, creates a world of its slice of `num_envs` envs (None: a
    /// single env, one address) with `settings` and joins it. `outputs`: the names to fetch
    /// (None: all).
    #[new]
    #[pyo3(signature = (addresses, settings, num_envs=None, outputs=None, num_threads=0, timeout=30.0, token=None, tls_ca=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        addresses: Vec<String>,
        settings: &Bound<'_, PyDict>,
        num_envs: Option<usize>,
        outputs: Option<Vec<String>>,
        num_threads: usize,
        timeout: f64,
        token: Option<String>,
        tls_ca: Option<Vec<u8>>,
    ) -> PyResult<Self> {
        if !(timeout.is_finite() && timeout > 0.0) {
            return Err(to_py(Error::setting("timeout", format!("must be a number of seconds > 0, got {timeout}"))));
        }
        let n = addresses.len();
        if n == 0 {
            return Err(to_py(Error::setting("address", "no server address given")));
        }
        let b = num_envs.unwrap_or(1);
        if num_envs.is_none() && n > 1 {
            return Err(to_py(Error::setting(
                "address",
                format!("a single env runs on one server, got {n} addresses"),
            )));
        }
        if b < n {
            return Err(to_py(Error::setting(
                "num_envs",
                format!("{b} envs cannot be split over {n} servers (each needs at least one env)"),
            )));
        }
        let mut base = vec![];
        for (k, v) in settings.iter() {
            let k: String = k.extract()?;
            if v.is_none() {
                continue;
            }
            base.push((k.clone(), setting(&k, &v)?));
        }
        // Contiguous slices, the first B % n one env larger.
        let mut plans = vec![];
        let mut lo = 0;
        for (j, a) in addresses.iter().enumerate() {
            let size = b / n + usize::from(j < b % n);
            let mut s = base.clone();
            if num_envs.is_some() {
                s.retain(|(k, _)| k != "num_envs");
                s.push(("num_envs".into(), Value::Int(size as i64)));
            }
            plans.push((a.clone(), s, lo, lo + size));
            lo += size;
        }
        let opts = ConnectOptions {
            timeout: Duration::from_secs_f64(timeout.min(1e6)),
            token,
            tls_ca,
            ..ConnectOptions::default()
        };
        let rt = runtime()?;
        let made: Vec<Result<(RemoteWorld, usize, usize), ClientError>> =
            py.detach(|| {
                rt.block_on(async {
                    let tasks: Vec<_> = plans
                        .into_iter()
                        .map(|(a, s, lo, hi)| {
                            let opts = opts.clone();
                            tokio::spawn(async move { RemoteWorld::create(&a, &opts, &s).await.map(|w| (w, lo, hi)) })
                        })
                        .collect();
                    let mut out = vec![];
                    for t in tasks {
                        out.push(t.await.unwrap_or_else(|e| {
                            Err(ClientError::Unreachable(format!("the connection task failed: {e}")))
                        }));
                    }
                    out
                })
            });
        let mut worlds = vec![];
        let mut first_err = None;
        for m in made {
            match m {
                Ok(w) => worlds.push(w),
                Err(e) => {
                    first_err.get_or_insert(e);
                }
            }
        }
        if let Some(e) = first_err {
            // The worlds made are dropped with their connections (the servers free them).
            return Err(to_py_err(py, e));
        }
        let spec_json = worlds[0].0.spec_json.clone();
        if let Some((w, _, _)) = worlds.iter().find(|(w, _, _)| w.spec_json != spec_json) {
            return Err(PyRuntimeError::new_err(format!(
                "the server at {} gives another spec than the one at {} (different versions?)",
                w.address(),
                worlds[0].0.address()
            )));
        }
        let spec: serde_json::Value = serde_json::from_str(&spec_json)
            .map_err(|e| PyRuntimeError::new_err(format!("the server's spec is not JSON: {e}")))?;
        let mut wanted: Vec<String> = vec![];
        let all: Vec<&serde_json::Value> = spec["outputs"].as_array().map(|a| a.iter().collect()).unwrap_or_default();
        let known: Vec<&str> = all.iter().filter_map(|o| o["name"].as_str()).collect();
        if let Some(names) = &outputs {
            for name in names {
                if !known.contains(&name.as_str()) {
                    return Err(to_py(Error::setting(
                        "outputs",
                        format!("unknown output '{name}' (outputs: {})", known.join(", ")),
                    )));
                }
            }
        }
        let mut outs = vec![];
        let dict = PyDict::new(py);
        for o in &all {
            let name = o["name"].as_str().unwrap_or_default().to_string();
            if outputs.as_ref().is_some_and(|w| !w.contains(&name)) {
                continue;
            }
            let shape: Vec<usize> = o["shape"]
                .as_array()
                .map(|s| s.iter().filter_map(|d| d.as_u64().map(|d| d as usize)).collect())
                .unwrap_or_default();
            let per_env: usize = shape.iter().product();
            let full: Vec<usize> = std::iter::once(b).chain(shape.iter().copied()).collect();
            let buf = match o["dtype"].as_str().unwrap_or_default() {
                "float32" => {
                    let a = PyArrayDyn::<f32>::zeros(py, full, false);
                    dict.set_item(&name, &a)?;
                    Buf::F32(a.unbind())
                }
                "float64" => {
                    let a = PyArrayDyn::<f64>::zeros(py, full, false);
                    dict.set_item(&name, &a)?;
                    Buf::F64(a.unbind())
                }
                "bool" => {
                    let a = PyArrayDyn::<bool>::zeros(py, full, false);
                    dict.set_item(&name, &a)?;
                    Buf::Bool(a.unbind())
                }
                "uint32" => {
                    let a = PyArrayDyn::<u32>::zeros(py, full, false);
                    dict.set_item(&name, &a)?;
                    Buf::U32(a.unbind())
                }
                d => {
                    return Err(PyRuntimeError::new_err(format!(
                        "the server's spec has an output of dtype {d:?}: this client reads none"
                    )))
                }
            };
            wanted.push(name.clone());
            outs.push(Output { name, buf, per_env });
        }
        let mut shards = vec![];
        for (world, lo, hi) in worlds {
            let mut requested = vec![];
            for name in &wanted {
                match world.uids.get(name) {
                    Some(&u) => requested.push(u),
                    None => {
                        return Err(PyRuntimeError::new_err(format!(
                            "the server at {} has no observation {name:?}",
                            world.address()
                        )))
                    }
                }
            }
            shards.push(Shard { world, lo, hi, requested });
        }
        let scenario_json = shards[0].world.scenario_json.clone();
        let num_agents = spec["agents"].as_array().map_or(0, |a| a.len());
        Ok(PyRemoteCore {
            state: Mutex::new(State { shards, outputs: outs, scratch: vec![], pending: None, closed: false }),
            outputs: dict.unbind(),
            spec_json,
            scenario_json,
            addresses,
            num_envs: b,
            single: num_envs.is_none(),
            num_agents,
            num_threads,
        })
    }

    /// Resets envs (all, or where `mask` is true), env b seeded `seeds[b]` if given.
    #[pyo3(signature = (seeds=None, mask=None))]
    fn reset(&self, py: Python<'_>, seeds: Option<Vec<u64>>, mask: Option<Vec<bool>>) -> PyResult<()> {
        let mut g = self.lock(py)?;
        let st = self.open(py, &mut g)?;
        if st.pending.is_some() {
            return Err(PreconditionError::new_err("reset: a step is in flight (call step_wait first)"));
        }
        let b = self.num_envs;
        if let Some(s) = &seeds {
            if s.len() != b {
                return Err(to_py(Error::setting("seed", format!("expected {b} seeds, got {}", s.len()))));
            }
        }
        if let Some(m) = &mask {
            if self.single {
                return Err(to_py(Error::setting("mask", "only a batch takes a mask")));
            }
            if m.len() != b {
                return Err(to_py(Error::setting("mask", format!("expected {b} flags, got {}", m.len()))));
            }
        }
        let mut deadline = None;
        for sh in st.shards.iter_mut() {
            let (lo, hi) = (sh.lo, sh.hi);
            sh.world
                .send_reset(seeds.as_deref().map(|s| &s[lo..hi]), mask.as_deref().map(|m| &m[lo..hi]), &sh.requested)
                .map_err(|e| to_py_err(py, e))?;
            deadline.get_or_insert(sh.world.deadline());
        }
        st.pending = deadline.map(|d| (Pending::Reset, d));
        self.wait(py, st)
    }

    /// Steps every env with `actions` (B, k, 2) float64 (clipped to the action box, sent as
    /// float32): `step_async` then `step_wait`.
    fn step(&self, py: Python<'_>, actions: PyReadonlyArrayDyn<'_, f64>) -> PyResult<()> {
        let mut g = self.lock(py)?;
        let st = self.open(py, &mut g)?;
        self.send_step(py, st, actions)?;
        self.wait(py, st)
    }

    /// Sends the step to every server and returns; `step_wait` takes the replies into the
    /// output buffers, which until then hold the previous step's outputs.
    fn step_async(&self, py: Python<'_>, actions: PyReadonlyArrayDyn<'_, f64>) -> PyResult<()> {
        let mut g = self.lock(py)?;
        let st = self.open(py, &mut g)?;
        self.send_step(py, st, actions)?;
        // On the wire before this returns: the runtime runs only inside a call.
        let rt = runtime()?;
        let shards = &mut st.shards;
        py.detach(|| {
            rt.block_on(async {
                for sh in shards.iter_mut() {
                    sh.world.flush().await;
                }
            })
        });
        Ok(())
    }

    /// Waits for the step in flight and writes its outputs.
    fn step_wait(&self, py: Python<'_>) -> PyResult<()> {
        let mut g = self.lock(py)?;
        let st = self.open(py, &mut g)?;
        self.wait(py, st)
    }

    /// Whether a step is in flight.
    #[getter]
    fn in_flight(&self, py: Python<'_>) -> PyResult<bool> {
        Ok(self.lock(py)?.pending.is_some())
    }

    /// The core's spec of one env, from the server.
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py.import("json")?.call_method1("loads", (self.spec_json.as_str(),))
    }

    /// The fetched outputs by name, (B, ...) NumPy views that every reset and step overwrite.
    fn outputs<'py>(&self, py: Python<'py>) -> Bound<'py, PyDict> {
        self.outputs.bind(py).clone()
    }

    /// The resolved scenario or family, JSON.
    #[getter]
    fn scenario_json(&self) -> &str {
        &self.scenario_json
    }
    #[getter]
    fn addresses(&self) -> Vec<String> {
        self.addresses.clone()
    }
    /// (address, first env, end) of each server's slice.
    #[getter]
    fn shards(&self, py: Python<'_>) -> PyResult<Vec<(String, usize, usize)>> {
        Ok(self.lock(py)?.shards.iter().map(|s| (s.world.address().to_string(), s.lo, s.hi)).collect())
    }
    #[getter]
    fn num_envs(&self) -> usize {
        self.num_envs
    }
    /// The servers' threads per world (0: all their cores), as asked.
    #[getter]
    fn num_threads(&self) -> usize {
        self.num_threads
    }

    /// Leaves and destroys the worlds and closes the connections (a second call does nothing).
    /// Errors are ignored: a server frees a gone client's worlds anyway.
    #[pyo3(signature = (leave=true))]
    fn close(&self, py: Python<'_>, leave: bool) -> PyResult<()> {
        let mut g = self.lock(py)?;
        if std::mem::replace(&mut g.closed, true) {
            return Ok(());
        }
        let mut shards = std::mem::take(&mut g.shards);
        let pending = g.pending.take();
        drop(g);
        if leave && pending.is_none() {
            let rt = runtime()?;
            py.detach(|| {
                rt.block_on(async {
                    for sh in shards.iter_mut() {
                        let _ = sh.world.close().await;
                    }
                })
            });
        }
        // The connections close with their streams, off the GIL; a few turns of the runtime let
        // HTTP/2 end them now rather than at the next tick.
        let rt = runtime()?;
        py.detach(move || {
            drop(shards);
            rt.block_on(async {
                for _ in 0..4 {
                    tokio::task::yield_now().await;
                }
            })
        });
        Ok(())
    }

    fn __repr__(&self) -> String {
        format!("RemoteCore(addresses={:?}, num_envs={})", self.addresses, self.num_envs)
    }
}
