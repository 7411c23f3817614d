//! One env: `Env`, and the option and scenario arguments shared with the batch.

use std::sync::Arc;

use formation_core::env::{Env, EnvOptions, N_TERMS, REWARD_TERMS};
use formation_core::run::bench::EpisodeRow;
use formation_core::{Error, Family, Scenario};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::errors::{to_py, ActionError};
use crate::scenario::{PyFamily, PyScenario};

pub(crate) enum Source {
    Scenario(Scenario),
    Family(Family),
}

pub(crate) fn source(obj: &Bound<'_, PyAny>) -> PyResult<Source> {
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

pub(crate) fn parse_options(obj: Option<&Bound<'_, PyAny>>) -> PyResult<EnvOptions> {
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
            return Err(ActionError::new_err(format!("actions: expected shape ({k}, 2), got {:?}", actions.shape())));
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
