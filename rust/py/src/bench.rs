//! Reference-controller episodes on a background pool: `BenchRun`.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use formation_core::run::bench::{self, EpisodeRow, Job};
use formation_core::run::controller::Baseline;
use formation_core::{self as core, Family};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::errors::to_py;
use crate::scenario::PyFamily;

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
