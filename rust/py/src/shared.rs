//! What `Env` (a batch of one) and `BatchEnv` share: the core batch, its NumPy outputs and a
//! lock, so that two Python threads calling one env wait for each other instead of failing.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, TryLockError};

use formation_core::{Autoreset, BatchEnv, EnvOptions, Error, Family, OutputBuffers, Scenario};
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

use crate::errors::{depythonize_error, to_py, ActionError, OptionsError};
use crate::outputs::PyOutputs;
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
    serde_path_to_error::deserialize(&mut de).map_err(|e| OptionsError::new_err(depythonize_error(e, "options")))
}

pub(crate) struct Core {
    pub batch: BatchEnv,
    actions: Vec<f64>,
    pub out: PyOutputs,
    /// What a step started by `step_async` writes, off the GIL, until `step_wait` copies it
    /// into `out` (allocated on the first `step_async`).
    stage: Option<Box<OutputBuffers>>,
    /// Steps that may take long (dopri5, or a large batch) run on a worker thread while this
    /// thread watches for Ctrl-C; short ones run here (a thread costs tens of microseconds).
    watched: bool,
}

/// Robots per batch from which a step runs watched for Ctrl-C.
const WATCH_FROM_ROBOTS: usize = 16_384;

impl Core {
    pub(crate) fn new(
        py: Python<'_>,
        scenario: &Bound<'_, PyAny>,
        options: Option<&Bound<'_, PyAny>>,
        num_envs: usize,
        threads: usize,
        autoreset: Autoreset,
    ) -> PyResult<Self> {
        let opts = parse_options(options)?;
        let src = source(scenario)?;
        let batch = py
            .detach(|| match src {
                Source::Scenario(sc) => BatchEnv::new(sc, opts, num_envs, threads, autoreset),
                Source::Family(f) => BatchEnv::from_family(f, opts, num_envs, threads, autoreset),
            })
            .map_err(to_py)?;
        let out = PyOutputs::new(py, num_envs, batch.dims());
        let sc = batch.env(0).scenario();
        let watched = sc.sim().integrator == formation_core::scenario::Method::Dopri5
            || num_envs * sc.num_agents() >= WATCH_FROM_ROBOTS;
        let mut core = Core { actions: vec![0.0; num_envs * batch.num_agents() * 2], out, stage: None, batch, watched };
        core.reset(py, &[], &[])?;
        Ok(core)
    }

    pub(crate) fn reset(&mut self, py: Python<'_>, seeds: &[u64], mask: &[bool]) -> PyResult<()> {
        let (batch, watched) = (&mut self.batch, self.watched);
        let cancel = batch.cancel_flag();
        self.out.with(py, |out| run(py, watched, &cancel, || batch.reset(seeds, mask, out)))
    }

    /// Steps with actions of shape `shape` (float64; any layout).
    pub(crate) fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArrayDyn<'_, f64>,
        shape: &[usize],
    ) -> PyResult<()> {
        self.set_actions(actions, shape)?;
        let (batch, acts, watched) = (&mut self.batch, &self.actions, self.watched);
        let cancel = batch.cancel_flag();
        self.out.with(py, |out| run(py, watched, &cancel, || batch.step(acts, out)))
    }

    /// Copies actions of shape `shape` (float64; any layout) in, for the next step.
    pub(crate) fn set_actions(&mut self, actions: PyReadonlyArrayDyn<'_, f64>, shape: &[usize]) -> PyResult<()> {
        if actions.shape() != shape {
            return Err(ActionError::new_err(format!("actions: expected shape {shape:?}, got {:?}", actions.shape())));
        }
        match actions.as_slice() {
            Ok(s) => self.actions.copy_from_slice(s),
            Err(_) => self.actions.iter_mut().zip(actions.as_array().iter()).for_each(|(d, s)| *d = *s),
        }
        Ok(())
    }

    /// Steps with the actions set into the stage buffers (no GIL, no NumPy: for a worker thread).
    pub(crate) fn step_staged(&mut self) -> formation_core::error::Result<()> {
        let (n, dims) = (self.batch.num_envs(), self.batch.dims());
        let stage = self.stage.get_or_insert_with(|| Box::new(OutputBuffers::new(n, dims)));
        self.batch.step(&self.actions, stage.outputs())
    }

    /// Copies the stage buffers (the last staged step's outputs) into the NumPy buffers.
    pub(crate) fn load_stage(&self, py: Python<'_>) -> PyResult<()> {
        match &self.stage {
            Some(s) => self.out.load(py, s),
            None => Ok(()),
        }
    }
}

/// Runs `work` without the GIL: here, or (`watched`) on a scoped worker thread while this
/// thread checks for Ctrl-C every 50 ms and, on a signal, sets `cancel` (the batch stops
/// between envs) and raises the signal's exception.
fn run(
    py: Python<'_>,
    watched: bool,
    cancel: &AtomicBool,
    work: impl FnOnce() -> formation_core::error::Result<()> + Send,
) -> PyResult<()> {
    if !watched {
        return py.detach(work).map_err(to_py);
    }
    cancel.store(false, Ordering::Relaxed);
    let finished = (Mutex::new(false), std::sync::Condvar::new());
    std::thread::scope(|s| {
        let fin = &finished;
        let worker = s.spawn(move || {
            let r = work();
            *fin.0.lock().unwrap_or_else(|e| e.into_inner()) = true;
            fin.1.notify_all();
            r
        });
        loop {
            let done = py.detach(|| {
                let g = finished.0.lock().unwrap_or_else(|e| e.into_inner());
                let (g, _) = finished
                    .1
                    .wait_timeout_while(g, std::time::Duration::from_millis(50), |d| !*d)
                    .unwrap_or_else(|e| e.into_inner());
                *g
            });
            if done {
                break;
            }
            if let Err(e) = py.check_signals() {
                cancel.store(true, Ordering::Relaxed);
                let _ = py.detach(|| worker.join());
                return Err(e);
            }
        }
        match py.detach(|| worker.join()) {
            Ok(r) => r.map_err(to_py),
            Err(_) => Err(PyRuntimeError::new_err("a step panicked inside the core (a bug: please report it)")),
        }
    })
}

/// A [`Core`] behind a lock (shared with the thread of a step in flight).
pub(crate) struct Shared(Arc<Mutex<Core>>);

impl Shared {
    pub(crate) fn new(core: Core) -> Self {
        Shared(Arc::new(Mutex::new(core)))
    }

    /// The lock itself, for a worker thread.
    pub(crate) fn arc(&self) -> Arc<Mutex<Core>> {
        self.0.clone()
    }

    /// The core, waiting (without the GIL) while another thread uses it.
    pub(crate) fn lock(&self, py: Python<'_>) -> PyResult<MutexGuard<'_, Core>> {
        loop {
            match self.0.try_lock() {
                Ok(g) => return Ok(g),
                Err(TryLockError::WouldBlock) => py.detach(|| std::thread::sleep(std::time::Duration::from_micros(20))),
                Err(TryLockError::Poisoned(_)) => {
                    return Err(PyRuntimeError::new_err(
                        to_py(Error::precondition("this env failed inside a step on another thread; create a new one"))
                            .to_string(),
                    ))
                }
            }
        }
    }
}
