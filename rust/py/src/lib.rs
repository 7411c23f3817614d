//! Thin PyO3 binding of formation-core: `formation_gym._core`. No dynamics here.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use formation_core::baseline::Baseline;
use formation_core::bench::{self, EpisodeRow, Job};
use formation_core::{self as core, builtin, Error, Family, Scenario, ScenarioSpec};
use formation_core::env::{Env, EnvOptions, N_TERMS, REWARD_TERMS};
use formation_core::batch::{Autoreset, BatchEnv, Outputs};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

create_exception!(_core, ScenarioError, PyValueError, "A scenario that does not parse or breaks a rule; the message names the field and the value.");
create_exception!(_core, ActionError, PyValueError, "An action of the wrong shape or with non-finite values; the message names the agent.");
create_exception!(_core, SimulationError, PyRuntimeError, "The integration diverged (non-finite state or step-size underflow).");

fn to_py(e: Error) -> PyErr {
    match e {
        Error::Parse { .. } | Error::Invalid { .. } | Error::UnknownScenario { .. } => ScenarioError::new_err(e.to_string()),
        Error::Action { .. } => ActionError::new_err(e.to_string()),
        Error::Diverged { .. } => SimulationError::new_err(e.to_string()),
        Error::Cancelled => pyo3::exceptions::PyKeyboardInterrupt::new_err(e.to_string()),
    }
}

/// A parsed and validated scenario (immutable).
#[pyclass(module = "formation_gym._core", name = "Scenario", frozen)]
#[derive(Clone)]
pub struct PyScenario {
    pub inner: Scenario,
}

#[pymethods]
impl PyScenario {
    /// Parses and validates JSON text.
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        Ok(PyScenario { inner: Scenario::from_json(text).map_err(to_py)? })
    }

    /// Parses and validates a dict with the scenario file's structure.
    #[staticmethod]
    fn from_dict(obj: &Bound<'_, PyAny>) -> PyResult<Self> {
        let mut de = pythonize::Depythonizer::from_object(obj);
        let spec: ScenarioSpec = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let path = e.path().to_string();
            let path = if path == "." { "scenario".to_string() } else { path };
            to_py(Error::Parse { path, message: e.into_inner().to_string() })
        })?;
        Ok(PyScenario { inner: Scenario::new(spec).map_err(to_py)? })
    }

    /// A scenario compiled in from the repository's envs/ folder.
    #[staticmethod]
    fn builtin(name: &str) -> PyResult<Self> {
        Ok(PyScenario { inner: builtin::load(name).map_err(to_py)? })
    }

    /// The resolved scenario (defaults filled in) as JSON text.
    fn to_json(&self) -> String {
        self.inner.to_json()
    }

    /// The resolved scenario as a dict.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        // Through JSON, so that fixed-size arrays come back as lists, as in the file.
        py.import("json")?.call_method1("loads", (self.inner.to_json(),))
    }

    #[getter]
    fn name(&self) -> &str {
        self.inner.name()
    }
    #[getter]
    fn num_agents(&self) -> usize {
        self.inner.num_agents()
    }
    #[getter]
    fn num_obstacles(&self) -> usize {
        self.inner.num_obstacles()
    }
    /// Env steps in the horizon, t_final / dt.
    #[getter]
    fn steps(&self) -> usize {
        self.inner.steps
    }

    fn __repr__(&self) -> String {
        format!(
            "Scenario(name={:?}, agents={}, obstacles={})",
            self.inner.name(),
            self.inner.num_agents(),
            self.inner.num_obstacles()
        )
    }

    fn __reduce__(&self, py: Python<'_>) -> PyResult<(Py<PyAny>, (String,))> {
        let cls = py.get_type::<PyScenario>();
        Ok((cls.getattr("from_json")?.unbind(), (self.inner.to_json(),)))
    }
}

/// A whole run in progress; advance it in chunks with `run`, then call `finish`.
#[pyclass(module = "formation_gym._core", name = "Simulator")]
pub struct PySimulator {
    inner: Option<core::Simulator>,
}

impl PySimulator {
    fn get(&mut self) -> PyResult<&mut core::Simulator> {
        self.inner.as_mut().ok_or_else(|| PyRuntimeError::new_err("this Simulator has finished"))
    }
}

#[pymethods]
impl PySimulator {
    /// `controller`: one of the reference controllers (`paper`, `paper_no_diffusion`, ...).
    #[new]
    #[pyo3(signature = (scenario, controller="paper"))]
    fn new(scenario: &PyScenario, controller: &str) -> PyResult<Self> {
        let b = Baseline::from_name(controller).map_err(to_py)?;
        Ok(PySimulator { inner: Some(core::Simulator::with_baseline(&scenario.inner, b).map_err(to_py)?) })
    }

    /// Advances up to k env steps without the GIL; returns how many were done.
    fn run(&mut self, py: Python<'_>, k: usize) -> PyResult<usize> {
        let sim = self.get()?;
        py.detach(|| sim.run(k)).map_err(to_py)
    }

    #[getter]
    fn steps_done(&mut self) -> PyResult<usize> {
        Ok(self.get()?.steps_done())
    }

    #[getter]
    fn total_steps(&mut self) -> PyResult<usize> {
        Ok(self.get()?.total_steps())
    }

    /// Runs to the horizon and returns a dict of arrays and the metrics.
    fn finish<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let sim = self.inner.take().ok_or_else(|| PyRuntimeError::new_err("this Simulator has finished"))?;
        let tr = py.detach(|| sim.finish()).map_err(to_py)?;
        let n = tr.n;
        let steps = tr.t.len();
        let d = PyDict::new(py);
        d.set_item("t", tr.t.into_pyarray(py))?;
        d.set_item("p", tr.p.into_pyarray(py).reshape([steps, n, 2])?)?;
        d.set_item("zeta", tr.zeta.into_pyarray(py).reshape([steps, n, 2])?)?;
        d.set_item("gamma", tr.gamma.into_pyarray(py).reshape([steps, 2])?)?;
        d.set_item("formation_error", PyArray1::from_vec(py, tr.formation_error))?;
        d.set_item("centroid_distance", PyArray1::from_vec(py, tr.centroid_distance))?;
        let m = pythonize::pythonize(py, &tr.metrics).map_err(|e| PyValueError::new_err(e.to_string()))?;
        d.set_item("metrics", m)?;
        Ok(d)
    }
}

enum Source {
    Scenario(Scenario),
    Family(Family),
}

fn source(obj: &Bound<'_, PyAny>) -> PyResult<Source> {
    if let Ok(sc) = obj.cast::<PyScenario>() {
        return Ok(Source::Scenario(sc.get().inner.clone()));
    }
    if let Ok(f) = obj.cast::<PyFamily>() {
        return Ok(Source::Family(f.get().inner.clone()));
    }
    Err(pyo3::exceptions::PyTypeError::new_err(format!(
        "scenario: expected a Scenario or a Family, got {}",
        obj.get_type().name()?
    )))
}

fn parse_options(obj: Option<&Bound<'_, PyAny>>) -> PyResult<EnvOptions> {
    let Some(obj) = obj else { return Ok(EnvOptions::default()) };
    let mut de = pythonize::Depythonizer::from_object(obj);
    serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let path = if path == "." { "options".to_string() } else { format!("options.{path}") };
        to_py(Error::Parse { path, message: e.into_inner().to_string() })
    })
}

/// One RL environment stepped in the core (see `formation_gym.envs.formation_v0`).
#[pyclass(module = "formation_gym._core", name = "Env")]
pub struct PyEnv {
    inner: Env,
    actions: Vec<f64>,
}

#[pymethods]
impl PyEnv {
    /// `scenario`: a Scenario, or a Family (a new layout at every reset).
    #[new]
    #[pyo3(signature = (scenario, options=None))]
    fn new(scenario: &Bound<'_, PyAny>, options: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        let opts = parse_options(options)?;
        let inner = match source(scenario)? {
            Source::Scenario(sc) => Env::new(sc, opts),
            Source::Family(f) => Env::from_family(Arc::new(f), opts),
        }
        .map_err(to_py)?;
        let k = inner.controlled().len();
        Ok(PyEnv { inner, actions: vec![0.0; 2 * k] })
    }

    /// The resolved options as a dict.
    fn options<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(self.inner.options()).map_err(|e| PyValueError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (text,))
    }

    #[pyo3(signature = (seed=None))]
    fn reset(&mut self, seed: Option<u64>) -> PyResult<()> {
        self.inner.reset(seed).map_err(to_py)
    }

    /// The current scenario (for a family env, the layout drawn at the last reset).
    #[getter]
    fn scenario(&self) -> PyScenario {
        PyScenario { inner: self.inner.scenario().clone() }
    }

    /// Steps with actions of shape (n_controlled, 2), float64.
    fn step(&mut self, py: Python<'_>, actions: PyReadonlyArray2<'_, f64>) -> PyResult<()> {
        let k = self.inner.controlled().len();
        if actions.shape() != [k, 2] {
            return Err(ActionError::new_err(format!(
                "actions: expected shape ({k}, 2), got {:?}",
                actions.shape()
            )));
        }
        for (dst, src) in self.actions.iter_mut().zip(actions.as_array().iter()) {
            *dst = *src;
        }
        let (env, acts) = (&mut self.inner, &self.actions);
        py.detach(|| env.step(acts)).map_err(to_py)
    }

    #[getter]
    fn controlled(&self) -> Vec<usize> {
        self.inner.controlled().to_vec()
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }
    #[getter]
    fn max_cycles(&self) -> usize {
        self.inner.max_cycles()
    }
    #[getter]
    fn cycles(&self) -> usize {
        self.inner.cycles()
    }
    #[getter]
    fn terminated(&self) -> bool {
        self.inner.terminated
    }
    #[getter]
    fn truncated(&self) -> bool {
        self.inner.truncated
    }
    #[getter]
    fn success(&self) -> bool {
        self.inner.success
    }
    #[getter]
    fn collision(&self) -> bool {
        self.inner.collision
    }
    /// Time of the current state, seconds.
    #[getter]
    fn time(&self) -> f64 {
        self.inner.state().step as f64 * self.inner.scenario().sim().dt
    }
    /// Names of the reward terms, in the column order of `reward_terms()`.
    #[staticmethod]
    fn reward_term_names() -> Vec<&'static str> {
        REWARD_TERMS.to_vec()
    }

    /// (n_controlled, obs_dim) float32.
    /// The episode's metrics so far (as `simulate` reports them), or None without
    /// `record_metrics`.
    fn episode_metrics<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        self.inner
            .episode_metrics()
            .map(|m| pythonize::pythonize(py, &m).map_err(|e| PyValueError::new_err(e.to_string())))
            .transpose()
    }

    /// The per-episode bench row for this env's finished episode (`record_metrics` on).
    #[pyo3(signature = (family, controller, episode, seed, draws))]
    fn episode_row<'py>(
        &self,
        py: Python<'py>,
        family: &str,
        controller: &str,
        episode: u64,
        seed: u64,
        draws: u32,
    ) -> PyResult<Bound<'py, PyAny>> {
        let m = self.inner.episode_metrics().ok_or_else(|| PyRuntimeError::new_err("record_metrics is off"))?;
        let row = EpisodeRow::from_metrics(family, controller, episode, seed, self.inner.scenario(), draws, &m);
        pythonize::pythonize(py, &row).map_err(|e| PyValueError::new_err(e.to_string()))
    }

    fn observations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let k = self.inner.controlled().len();
        self.inner.obs.clone().into_pyarray(py).reshape([k, self.inner.obs_dim()])
    }
    fn rewards<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.rewards)
    }
    /// (n_controlled, 5): the weighted reward terms.
    fn reward_terms<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let k = self.inner.controlled().len();
        self.inner.terms.clone().into_pyarray(py).reshape([k, N_TERMS])
    }
    fn costs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.costs)
    }
    fn clearance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.clearance)
    }
    fn cbf_feasible(&self) -> Vec<bool> {
        self.inner.cbf_feasible.clone()
    }
    /// (n_controlled, 2): the paper's u_i at the current state, in action units (unclipped).
    fn reference_action<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let k = self.inner.controlled().len();
        self.inner.reference_action.clone().into_pyarray(py).reshape([k, 2])
    }
    /// (state_dim,) float32: p, zeta, gamma, goal, obstacles.
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        let mut out = vec![0.0f32; self.inner.state_dim()];
        self.inner.write_state(&mut out);
        out.into_pyarray(py)
    }
    /// (N, 2) float64 positions.
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = self.inner.scenario().num_agents();
        self.inner.state().y[..2 * n].to_vec().into_pyarray(py).reshape([n, 2])
    }
}

/// B envs stepped in parallel in the core; outputs live in NumPy buffers owned by this object
/// and overwritten by every `reset` / `step` (zero-copy: copy what you keep).
#[pyclass(module = "formation_gym._core", name = "BatchEnv")]
pub struct PyBatchEnv {
    inner: BatchEnv,
    actions: Vec<f64>,
    obs: Py<PyArray3<f32>>,
    rewards: Py<PyArray2<f64>>,
    costs: Py<PyArray2<f64>>,
    clearance: Py<PyArray2<f64>>,
    reference_action: Py<PyArray3<f64>>,
    terminated: Py<PyArray1<bool>>,
    truncated: Py<PyArray1<bool>>,
    state: Py<PyArray2<f32>>,
}

macro_rules! outputs {
    ($self:ident, $py:ident, $body:expr) => {{
        let mut obs = $self.obs.bind($py).readwrite();
        let mut rewards = $self.rewards.bind($py).readwrite();
        let mut costs = $self.costs.bind($py).readwrite();
        let mut clearance = $self.clearance.bind($py).readwrite();
        let mut reference_action = $self.reference_action.bind($py).readwrite();
        let mut terminated = $self.terminated.bind($py).readwrite();
        let mut truncated = $self.truncated.bind($py).readwrite();
        let mut state = $self.state.bind($py).readwrite();
        let out = Outputs {
            obs: obs.as_slice_mut()?,
            rewards: rewards.as_slice_mut()?,
            costs: costs.as_slice_mut()?,
            clearance: clearance.as_slice_mut()?,
            reference_action: reference_action.as_slice_mut()?,
            terminated: terminated.as_slice_mut()?,
            truncated: truncated.as_slice_mut()?,
            state: state.as_slice_mut()?,
        };
        $body(out)
    }};
}

#[pymethods]
impl PyBatchEnv {
    #[new]
    #[pyo3(signature = (scenario, num_envs, options=None, num_threads=0, autoreset="next_step"))]
    fn new(
        py: Python<'_>,
        scenario: &Bound<'_, PyAny>,
        num_envs: usize,
        options: Option<&Bound<'_, PyAny>>,
        num_threads: usize,
        autoreset: &str,
    ) -> PyResult<Self> {
        let opts = parse_options(options)?;
        let mode = match autoreset {
            "next_step" => Autoreset::NextStep,
            "disabled" => Autoreset::Disabled,
            other => {
                return Err(ScenarioError::new_err(format!(
                    "autoreset: must be 'next_step' or 'disabled', got {other:?}"
                )))
            }
        };
        let inner = match source(scenario)? {
            Source::Scenario(sc) => BatchEnv::new(sc, opts, num_envs, num_threads, mode),
            Source::Family(f) => BatchEnv::from_family(f, opts, num_envs, num_threads, mode),
        }
        .map_err(to_py)?;
        let (b, k, od, sd) = (num_envs, inner.num_agents(), inner.obs_dim(), inner.state_dim());
        Ok(PyBatchEnv {
            actions: vec![0.0; b * k * 2],
            obs: PyArray3::zeros(py, [b, k, od], false).unbind(),
            rewards: PyArray2::zeros(py, [b, k], false).unbind(),
            costs: PyArray2::zeros(py, [b, k], false).unbind(),
            clearance: PyArray2::zeros(py, [b, k], false).unbind(),
            reference_action: PyArray3::zeros(py, [b, k, 2], false).unbind(),
            terminated: PyArray1::from_vec(py, vec![false; b]).unbind(),
            truncated: PyArray1::from_vec(py, vec![false; b]).unbind(),
            state: PyArray2::zeros(py, [b, sd], false).unbind(),
            inner,
        })
    }

    /// Resets envs (all, or where `mask` is true), seeding env b with seeds[b] if given.
    #[pyo3(signature = (seeds=None, mask=None))]
    fn reset(&mut self, py: Python<'_>, seeds: Option<Vec<u64>>, mask: Option<Vec<bool>>) -> PyResult<()> {
        let seeds = seeds.unwrap_or_default();
        let mask = mask.unwrap_or_default();
        let inner = &mut self.inner;
        outputs!(self, py, |out| py.detach(|| inner.reset(&seeds, &mask, out)).map_err(to_py))
    }

    /// Steps all envs with actions (B, k, 2) float64, without the GIL.
    fn step(&mut self, py: Python<'_>, actions: PyReadonlyArray3<'_, f64>) -> PyResult<()> {
        let (b, k) = (self.inner.num_envs(), self.inner.num_agents());
        if actions.shape() != [b, k, 2] {
            return Err(ActionError::new_err(format!("actions: expected shape ({b}, {k}, 2), got {:?}", actions.shape())));
        }
        match actions.as_slice() {
            Ok(s) => self.actions.copy_from_slice(s),
            Err(_) => {
                for (dst, src) in self.actions.iter_mut().zip(actions.as_array().iter()) {
                    *dst = *src;
                }
            }
        }
        let inner = &mut self.inner;
        let acts = &self.actions;
        outputs!(self, py, |out| py.detach(|| inner.step(acts, out)).map_err(to_py))
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.inner.num_envs()
    }
    #[getter]
    fn num_agents(&self) -> usize {
        self.inner.num_agents()
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }
    #[getter]
    fn num_threads(&self) -> usize {
        self.inner.threads()
    }
    #[getter]
    fn controlled(&self) -> Vec<usize> {
        self.inner.env(0).controlled().to_vec()
    }
    /// Bytes the core holds per env (its vectors' capacities plus the struct; the shared
    /// scenario, the per-thread scratch and the batch's output buffers not counted).
    #[getter]
    fn bytes_per_env(&self) -> usize {
        self.inner.env(0).memory_bytes()
    }

    /// Bytes of the batch's output buffers per env (obs, rewards, costs, clearance, reference
    /// actions, flags, state).
    #[getter]
    fn output_bytes_per_env(&self) -> usize {
        let (k, od, sd) = (self.inner.num_agents(), self.inner.obs_dim(), self.inner.state_dim());
        4 * k * od + 8 * (3 * k + 2 * k) + 2 + 4 * sd
    }
    #[getter]
    fn obs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f32>> {
        self.obs.bind(py).clone()
    }
    #[getter]
    fn rewards<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.rewards.bind(py).clone()
    }
    #[getter]
    fn costs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.costs.bind(py).clone()
    }
    #[getter]
    fn clearance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.clearance.bind(py).clone()
    }
    #[getter]
    fn reference_action<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        self.reference_action.bind(py).clone()
    }
    #[getter]
    fn terminated<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        self.terminated.bind(py).clone()
    }
    #[getter]
    fn truncated<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        self.truncated.bind(py).clone()
    }
    #[getter]
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        self.state.bind(py).clone()
    }
    /// (N, 2) positions of env b.
    /// Env b's current scenario (for a family batch, the layout drawn at its last reset).
    fn scenario_of(&self, b: usize) -> PyResult<PyScenario> {
        if b >= self.inner.num_envs() {
            return Err(PyValueError::new_err(format!("b: env {b} does not exist ({} envs)", self.inner.num_envs())));
        }
        Ok(PyScenario { inner: self.inner.env(b).scenario().clone() })
    }

    fn positions<'py>(&self, py: Python<'py>, b: usize) -> PyResult<Bound<'py, PyArray2<f64>>> {
        if b >= self.inner.num_envs() {
            return Err(PyValueError::new_err(format!("b: env {b} does not exist ({} envs)", self.inner.num_envs())));
        }
        let e = self.inner.env(b);
        let n = e.scenario().num_agents();
        e.state().y[..2 * n].to_vec().into_pyarray(py).reshape([n, 2])
    }
}

/// Names of the built-in scenarios.
/// A scenario family (seeded random layouts); `sample(seed)` draws one scenario.
#[pyclass(module = "formation_gym._core", name = "Family", frozen)]
#[derive(Clone)]
pub struct PyFamily {
    inner: Family,
}

#[pymethods]
impl PyFamily {
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        Ok(PyFamily { inner: Family::from_json(text).map_err(to_py)? })
    }

    /// A family compiled in from the repository's envs/ folder.
    #[staticmethod]
    fn builtin(name: &str) -> PyResult<Self> {
        Ok(PyFamily { inner: builtin::family(name).map_err(to_py)? })
    }

    /// The scenario of `seed` and the number of draws it took.
    fn sample(&self, py: Python<'_>, seed: u64) -> PyResult<(PyScenario, u32)> {
        let s = py.detach(|| self.inner.sample(seed)).map_err(to_py)?;
        Ok((PyScenario { inner: s.scenario }, s.draws))
    }

    fn to_json(&self) -> String {
        self.inner.to_json()
    }

    #[getter]
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn __repr__(&self) -> String {
        format!("Family(name={:?})", self.inner.name())
    }

    fn __reduce__(&self, py: Python<'_>) -> PyResult<(Py<PyAny>, (String,))> {
        let cls = py.get_type::<PyFamily>();
        Ok((cls.getattr("from_json")?.unbind(), (self.inner.to_json(),)))
    }
}

/// Reference-controller episodes running on a background thread pool. Poll `done` for
/// progress, then call `results` (which waits). `cancel` stops the run early.
#[pyclass(module = "formation_gym._core", name = "BenchRun")]
pub struct PyBenchRun {
    done: Arc<AtomicUsize>,
    cancel: Arc<AtomicBool>,
    total: usize,
    handle: Option<std::thread::JoinHandle<core::error::Result<Vec<EpisodeRow>>>>,
}

#[pymethods]
impl PyBenchRun {
    /// `jobs`: (family index, episode, seed, controller name) tuples; `threads` 0 = all cores.
    #[new]
    #[pyo3(signature = (families, jobs, threads=0))]
    fn new(families: Vec<PyRef<'_, PyFamily>>, jobs: Vec<(usize, u64, u64, String)>, threads: usize) -> PyResult<Self> {
        let fams: Vec<Family> = families.iter().map(|f| f.inner.clone()).collect();
        let jobs = jobs
            .into_iter()
            .map(|(family, episode, seed, c)| Ok(Job { family, episode, seed, controller: Baseline::from_name(&c)? }))
            .collect::<core::error::Result<Vec<_>>>()
            .map_err(to_py)?;
        let done = Arc::new(AtomicUsize::new(0));
        let cancel = Arc::new(AtomicBool::new(false));
        let (d, c) = (done.clone(), cancel.clone());
        let total = jobs.len();
        let handle = std::thread::Builder::new()
            .name("formation-bench".into())
            .spawn(move || bench::run_jobs(&fams, &jobs, threads, &d, &c))
            .map_err(|e| PyRuntimeError::new_err(format!("cannot start the bench thread: {e}")))?;
        Ok(PyBenchRun { done, cancel, total, handle: Some(handle) })
    }

    /// Episodes finished so far.
    #[getter]
    fn done(&self) -> usize {
        self.done.load(Ordering::Relaxed)
    }

    #[getter]
    fn total(&self) -> usize {
        self.total
    }

    /// Whether the worker thread has ended.
    #[getter]
    fn finished(&self) -> bool {
        self.handle.as_ref().is_none_or(|h| h.is_finished())
    }

    /// Asks the workers to stop; `results` then raises.
    fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    /// Waits for the run and returns its rows (dicts, in job order).
    fn results<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let h = self.handle.take().ok_or_else(|| PyRuntimeError::new_err("results() was already taken"))?;
        let rows = py
            .detach(|| h.join())
            .map_err(|_| PyRuntimeError::new_err("a bench worker panicked (a bug: please report it)"))?
            .map_err(to_py)?;
        pythonize::pythonize(py, &rows).map_err(|e| PyValueError::new_err(e.to_string()))
    }
}

impl Drop for PyBenchRun {
    fn drop(&mut self) {
        // Do not leave workers running after the Python object is gone.
        self.cancel.store(true, Ordering::Relaxed);
    }
}

#[pyfunction]
fn family_names() -> Vec<&'static str> {
    builtin::family_names()
}

#[pyfunction]
fn controller_names() -> Vec<&'static str> {
    formation_core::baseline::NAMES.to_vec()
}

/// Whether `name` is a built-in family.
#[pyfunction]
fn is_family(name: &str) -> bool {
    builtin::is_family(name)
}

#[pyfunction]
fn builtin_names() -> Vec<&'static str> {
    builtin::names()
}

/// JSON text of a built-in scenario.
#[pyfunction]
fn builtin_text(name: &str) -> PyResult<&'static str> {
    builtin::text(name).map_err(to_py)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyScenario>()?;
    m.add_class::<PySimulator>()?;
    m.add_class::<PyEnv>()?;
    m.add_class::<PyBatchEnv>()?;
    m.add_class::<PyFamily>()?;
    m.add_class::<PyBenchRun>()?;
    m.add_function(wrap_pyfunction!(family_names, m)?)?;
    m.add_function(wrap_pyfunction!(controller_names, m)?)?;
    m.add_function(wrap_pyfunction!(is_family, m)?)?;
    m.add_function(wrap_pyfunction!(builtin_names, m)?)?;
    m.add_function(wrap_pyfunction!(builtin_text, m)?)?;
    m.add("ScenarioError", m.py().get_type::<ScenarioError>())?;
    m.add("ActionError", m.py().get_type::<ActionError>())?;
    m.add("SimulationError", m.py().get_type::<SimulationError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
