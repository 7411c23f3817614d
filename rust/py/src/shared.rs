//! What `Env` (a batch of one) and `BatchEnv` share: the core batch, its NumPy outputs and a
//! lock, so that two Python threads calling one env wait for each other instead of failing.

use std::sync::{Mutex, MutexGuard, TryLockError};

use formation_core::{Autoreset, BatchEnv, EnvOptions, Error, Family, Scenario};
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
}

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
        let mut core = Core { actions: vec![0.0; num_envs * batch.num_agents() * 2], out, batch };
        core.reset(py, &[], &[])?;
        Ok(core)
    }

    pub(crate) fn reset(&mut self, py: Python<'_>, seeds: &[u64], mask: &[bool]) -> PyResult<()> {
        let batch = &mut self.batch;
        self.out.with(py, |out| py.detach(|| batch.reset(seeds, mask, out)).map_err(to_py))
    }

    /// Steps with actions of shape `shape` (float64; any layout).
    pub(crate) fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArrayDyn<'_, f64>,
        shape: &[usize],
    ) -> PyResult<()> {
        if actions.shape() != shape {
            return Err(ActionError::new_err(format!("actions: expected shape {shape:?}, got {:?}", actions.shape())));
        }
        match actions.as_slice() {
            Ok(s) => self.actions.copy_from_slice(s),
            Err(_) => self.actions.iter_mut().zip(actions.as_array().iter()).for_each(|(d, s)| *d = *s),
        }
        let (batch, acts) = (&mut self.batch, &self.actions);
        self.out.with(py, |out| py.detach(|| batch.step(acts, out)).map_err(to_py))
    }
}

/// A [`Core`] behind a lock.
pub(crate) struct Shared(Mutex<Core>);

impl Shared {
    pub(crate) fn new(core: Core) -> Self {
        Shared(Mutex::new(core))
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
