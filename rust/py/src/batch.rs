//! B envs: `BatchEnv`, with its outputs in NumPy buffers it owns.

use formation_core::env::batch::{Autoreset, BatchEnv, Outputs};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::env::{parse_options, source, Source};
use crate::errors::{to_py, ActionError, ScenarioError};
use crate::scenario::PyScenario;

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
            return Err(ActionError::new_err(format!(
                "actions: expected shape ({b}, {k}, 2), got {:?}",
                actions.shape()
            )));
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
