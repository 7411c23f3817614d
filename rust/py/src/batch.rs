//! B envs: `BatchEnv`, with its outputs in NumPy buffers it owns.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Mutex, OnceLock};

use formation_core::{Autoreset, Error};
use numpy::PyReadonlyArrayDyn;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{to_py, PreconditionError};
use crate::outputs::{count_arg, u64_arg};
use crate::scenario::PyScenario;
use crate::shared::{Core, Shared};

/// B envs stepped in parallel in the core; outputs live in NumPy buffers owned by this object
/// and overwritten by every `reset` / `step` (zero-copy: copy what you keep).
#[pyclass(module = "formation_gym._core", name = "BatchEnv", frozen)]
pub struct PyBatchEnv {
    core: Shared,
    /// Set once at construction.
    outputs: Py<PyDict>,
    /// The thread that runs `step_async`'s steps, started on the first: one thread for the
    /// env's life, so that the integrator's per-thread work vectors are made once.
    worker: OnceLock<Worker>,
    /// A step started by `step_async` and not yet waited for.
    in_flight: AtomicBool,
}

struct Worker {
    jobs: mpsc::Sender<()>,
    done: Mutex<mpsc::Receiver<formation_core::error::Result<()>>>,
}

impl PyBatchEnv {
    /// A PreconditionError while a step is in flight (`what` names the call).
    fn idle(&self, what: &str) -> PyResult<()> {
        if self.in_flight.load(Ordering::SeqCst) {
            return Err(PreconditionError::new_err(format!("{what}: a step is in flight (call step_wait first)")));
        }
        Ok(())
    }

    fn worker(&self) -> PyResult<&Worker> {
        if let Some(w) = self.worker.get() {
            return Ok(w);
        }
        let core = self.core.arc();
        let (jobs, todo) = mpsc::channel::<()>();
        let (tell, done) = mpsc::channel();
        std::thread::Builder::new()
            .name("formation-gym-step".into())
            .spawn(move || {
                // Ends when the env (and with it the job queue) is dropped.
                for () in todo {
                    let r = core.lock().unwrap_or_else(|e| e.into_inner()).step_staged();
                    if tell.send(r).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(format!("cannot start a step thread: {e}")))?;
        Ok(self.worker.get_or_init(|| Worker { jobs, done: Mutex::new(done) }))
    }
}

#[pymethods]
impl PyBatchEnv {
    #[new]
    #[pyo3(signature = (scenario, num_envs, options=None, num_threads=None, autoreset=None))]
    fn new(
        py: Python<'_>,
        scenario: &Bound<'_, PyAny>,
        num_envs: &Bound<'_, PyAny>,
        options: Option<&Bound<'_, PyAny>>,
        num_threads: Option<&Bound<'_, PyAny>>,
        autoreset: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let autoreset: String = match autoreset {
            None => "next_step".to_string(),
            Some(a) => a.extract().map_err(|_| {
                to_py(Error::setting(
                    "autoreset",
                    format!(
                        "must be 'next_step' or 'disabled', got {}",
                        a.repr().map_or("?".into(), |r| r.to_string())
                    ),
                ))
            })?,
        };
        let b = count_arg("num_envs", num_envs)?;
        let threads = match num_threads {
            Some(t) if !t.is_none() => count_arg("num_threads", t)?,
            _ => 0,
        };
        let mode = match autoreset.as_str() {
            "next_step" => Autoreset::NextStep,
            "disabled" => Autoreset::Disabled,
            other => {
                return Err(to_py(Error::setting(
                    "autoreset",
                    format!("must be 'next_step' or 'disabled', got {other:?}"),
                )))
            }
        };
        let core = Core::new(py, scenario, options, b, threads, mode)?;
        let outputs = core.out.dict(py)?.unbind();
        Ok(PyBatchEnv { core: Shared::new(core), outputs, worker: OnceLock::new(), in_flight: AtomicBool::new(false) })
    }

    /// Resets envs (all, or where `mask` is true), seeding env b with seeds[b] if given (each
    /// an integer in [0, 2**64)).
    #[pyo3(signature = (seeds=None, mask=None))]
    fn reset(&self, py: Python<'_>, seeds: Option<Vec<Bound<'_, PyAny>>>, mask: Option<Vec<bool>>) -> PyResult<()> {
        self.idle("reset")?;
        let seeds = seeds.unwrap_or_default().iter().map(|s| u64_arg("seed", s)).collect::<PyResult<Vec<u64>>>()?;
        let mask = mask.unwrap_or_default();
        self.core.lock(py)?.reset(py, &seeds, &mask)
    }

    /// Steps all envs with actions (B, k, 2) float64, without the GIL.
    fn step(&self, py: Python<'_>, actions: PyReadonlyArrayDyn<'_, f64>) -> PyResult<()> {
        self.idle("step")?;
        let mut c = self.core.lock(py)?;
        let shape = [c.batch.num_envs(), c.batch.num_agents(), 2];
        c.step(py, actions, &shape)
    }

    /// Starts a step with actions (B, k, 2) float64 on the env's step thread (and the batch's
    /// pool) and returns at once; `step_wait` writes its outputs into the buffers, which until
    /// then hold the previous call's outputs, untouched.
    fn step_async(&self, py: Python<'_>, actions: PyReadonlyArrayDyn<'_, f64>) -> PyResult<()> {
        self.idle("step_async")?;
        let worker = self.worker()?;
        {
            let mut c = self.core.lock(py)?;
            let shape = [c.batch.num_envs(), c.batch.num_agents(), 2];
            c.set_actions(actions, &shape)?;
        }
        if self.in_flight.swap(true, Ordering::SeqCst) {
            return Err(PreconditionError::new_err("step_async: a step is in flight (call step_wait first)"));
        }
        if worker.jobs.send(()).is_err() {
            self.in_flight.store(false, Ordering::SeqCst);
            return Err(pyo3::exceptions::PyRuntimeError::new_err(
                "this env's step thread is gone (a step panicked inside the core: a bug, please report it)",
            ));
        }
        Ok(())
    }

    /// Waits for the step started by `step_async` and writes its outputs into the buffers.
    fn step_wait(&self, py: Python<'_>) -> PyResult<()> {
        if !self.in_flight.swap(false, Ordering::SeqCst) {
            return Err(PreconditionError::new_err("step_wait: no step in flight (call step_async first)"));
        }
        let Some(worker) = self.worker.get() else {
            return Err(PreconditionError::new_err("step_wait: no step in flight (call step_async first)"));
        };
        // Only the one step_wait that cleared the flag gets here.
        let r = py.detach(|| worker.done.lock().unwrap_or_else(|e| e.into_inner()).recv());
        let r = r.map_err(|_| {
            pyo3::exceptions::PyRuntimeError::new_err("a step panicked inside the core (a bug: please report it)")
        })?;
        r.map_err(to_py)?;
        self.core.lock(py)?.load_stage(py)
    }

    /// Whether a step is in flight.
    #[getter]
    fn in_flight(&self) -> bool {
        self.in_flight.load(Ordering::SeqCst)
    }

    /// The spec of one env (agents, observation blocks, array specs, reward terms, outputs).
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = self.core.lock(py)?.batch.spec().to_json();
        py.import("json")?.call_method1("loads", (text,))
    }

    /// Every output by name, (B, ...) NumPy views that every reset and step overwrite.
    fn outputs<'py>(&self, py: Python<'py>) -> Bound<'py, PyDict> {
        self.outputs.bind(py).clone()
    }

    #[getter]
    fn num_envs(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.num_envs())
    }
    #[getter]
    fn num_agents(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.num_agents())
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
    fn num_threads(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.threads())
    }
    #[getter]
    fn controlled(&self, py: Python<'_>) -> PyResult<Vec<usize>> {
        Ok(self.core.lock(py)?.batch.spec().controlled.clone())
    }
    /// Bytes the core holds per env (its vectors' capacities plus the struct; the shared
    /// scenario, the per-thread scratch and the batch's output buffers not counted).
    #[getter]
    fn bytes_per_env(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.core.lock(py)?.batch.env(0).memory_bytes())
    }
    /// Bytes of the batch's output buffers per env.
    #[getter]
    fn output_bytes_per_env(&self, py: Python<'_>) -> PyResult<usize> {
        let d = self.outputs.bind(py);
        let b = self.num_envs(py)?;
        let mut total = 0usize;
        for (_, v) in d.iter() {
            total += v.getattr("nbytes")?.extract::<usize>()?;
        }
        Ok(total / b)
    }

    /// Env b's current scenario (for a family batch, the layout drawn at its last reset).
    fn scenario_of(&self, py: Python<'_>, b: usize) -> PyResult<PyScenario> {
        let c = self.core.lock(py)?;
        if b >= c.batch.num_envs() {
            return Err(to_py(Error::setting("b", format!("env {b} does not exist ({} envs)", c.batch.num_envs()))));
        }
        Ok(PyScenario { inner: c.batch.env(b).scenario().clone() })
    }
}
