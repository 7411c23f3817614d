//! One env: `Env`, a batch of one in the core (EnvPool's design), so that it returns exactly
//! what `BatchEnv` does.

use formation_core::run::bench::EpisodeRow;
use formation_core::{Autoreset, Term};
use numpy::PyReadonlyArrayDyn;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::to_py;
use crate::outputs::seed_arg;
use crate::scenario::PyScenario;
use crate::shared::{Core, Shared};

/// One RL environment stepped in the core (see `formation_gym.envs.formation_v0`).
#[pyclass(module = "formation_gym._core", name = "Env", frozen)]
pub struct PyEnv {
    core: Shared,
}

fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

#[pymethods]
impl PyEnv {
    /// `scenario`: a Scenario, or a Family (a new layout at every reset).
    #[new]
    #[pyo3(signature = (scenario, options=None))]
    fn new(py: Python<'_>, scenario: &Bound<'_, PyAny>, options: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        Ok(PyEnv { core: Shared::new(Core::new(py, scenario, options, 1, 1, Autoreset::Disabled)?) })
    }

    /// The resolved options as a dict.
    fn options<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let c = self.core.lock(py)?;
        let text = serde_json::to_string(c.batch.env(0).options()).map_err(|e| PyValueError::new_err(e.to_string()))?;
        json_to_py(py, &text)
    }

    /// The spec (agents, observation blocks, array specs, reward terms, outputs) as a dict.
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = self.core.lock(py)?.batch.spec().to_json();
        json_to_py(py, &text)
    }

    /// Resets; `seed` an integer in [0, 2**64) or None (the env's stream continues).
    #[pyo3(signature = (seed=None))]
    fn reset(&self, py: Python<'_>, seed: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let seed = seed_arg("seed", seed)?;
        let seeds: Vec<u64> = seed.into_iter().collect();
        self.core.lock(py)?.reset(py, &seeds, &[])
    }

    /// The current scenario (for a family env, the layout drawn at the last reset).
    #[getter]
    fn scenario(&self, py: Python<'_>) -> PyResult<PyScenario> {
        Ok(PyScenario { inner: self.core.lock(py)?.batch.env(0).scenario().clone() })
    }

    /// Steps with actions of shape (n_controlled, 2), float64; a PreconditionError after the
    /// episode has ended.
    fn step(&self, py: Python<'_>, actions: PyReadonlyArrayDyn<'_, f64>) -> PyResult<()> {
        let mut c = self.core.lock(py)?;
        let k = c.batch.num_agents();
        c.step(py, actions, &[k, 2])
    }

    /// Every output of the last reset or step, by name, with a leading axis of 1 (views that
    /// the next call overwrites; copy what you keep).
    fn outputs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.core.lock(py)?.out.dict(py)
    }

    #[getter]
    fn controlled(&self, py: Python<'_>) -> PyResult<Vec<usize>> {
        Ok(self.core.lock(py)?.batch.spec().controlled.clone())
    }
    #[getter]
    fn obs_dim(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.obs_dim())
    }
    #[getter]
    fn state_dim(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.state_dim())
    }
    #[getter]
    fn max_cycles(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.env(0).max_cycles())
    }
    #[getter]
    fn cycles(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.env(0).cycles())
    }
    #[getter]
    fn terminated(&self, py: Python<'_>) -> PyResult<bool> {
        Ok(self.core.lock(py)?.batch.env(0).terminated)
    }
    #[getter]
    fn truncated(&self, py: Python<'_>) -> PyResult<bool> {
        Ok(self.core.lock(py)?.batch.env(0).truncated)
    }
    #[getter]
    fn success(&self, py: Python<'_>) -> PyResult<bool> {
        Ok(self.core.lock(py)?.batch.env(0).success)
    }
    #[getter]
    fn collision(&self, py: Python<'_>) -> PyResult<bool> {
        Ok(self.core.lock(py)?.batch.env(0).collision)
    }
    /// Time of the current state, seconds.
    #[getter]
    fn time(&self, py: Python<'_>) -> PyResult<f64> {
        let c = self.core.lock(py)?;
        let e = c.batch.env(0);
        Ok(e.state().step as f64 * e.scenario().sim().dt)
    }
    /// Names of the reward terms, in the column order of `reward_terms`.
    #[staticmethod]
    fn reward_term_names() -> Vec<&'static str> {
        Term::ALL.iter().map(|t| t.name()).collect()
    }

    /// The episode's metrics so far (as `simulate` reports them), or None without
    /// `record_metrics`.
    fn episode_metrics<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        let m = self.core.lock(py)?.batch.env(0).episode_metrics();
        m.map(|m| pythonize::pythonize(py, &m).map_err(|e| PyValueError::new_err(e.to_string()))).transpose()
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
        let c = self.core.lock(py)?;
        let e = c.batch.env(0);
        let m = e.episode_metrics().ok_or_else(|| PyRuntimeError::new_err("record_metrics is off"))?;
        let row = EpisodeRow::from_metrics(family, controller, episode, seed, e.scenario(), draws, &m);
        pythonize::pythonize(py, &row).map_err(|e| PyValueError::new_err(e.to_string()))
    }

    /// (n_controlled, obs_dim) float32, a copy.
    fn observations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "obs")
    }
    /// (n_controlled,) float64, a copy.
    fn rewards<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "rewards")
    }
    /// (n_controlled, 5): the weighted reward terms, a copy.
    fn reward_terms<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "reward_terms")
    }
    fn costs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "costs")
    }
    fn clearance<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "clearance")
    }
    fn cbf_feasible<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "cbf_feasible")
    }
    /// (n_controlled, 2): the paper's u_i at the current state, in action units (unclipped).
    fn reference_action<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "reference_action")
    }
    /// (state_dim,) float32: p, zeta, gamma, goal, obstacles.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "state")
    }
    /// (N, 2) float64 positions.
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.copy_of(py, "positions")
    }
}

impl PyEnv {
    /// A copy of output `name` without the batch axis.
    fn copy_of<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        let d = self.core.lock(py)?.out.dict(py)?;
        let a = d.get_item(name)?.ok_or_else(|| to_py(formation_core::Error::setting("output", name.to_string())))?;
        a.get_item(0)?.call_method0("copy")
    }
}
