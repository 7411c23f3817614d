//! Reference-controller episodes on a background pool: `BenchRun`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use formation_core::env::batch::check_threads;
use formation_core::run::bench::{self, EpisodeRow, Finished, Job};
use formation_core::run::controller::Controller;
use formation_core::{self as core, Error, Family};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::errors::to_py;
use crate::scenario::PyFamily;

/// Reference-controller episodes running on a background thread pool. `poll` hands over the
/// rows finished since the last poll (to save them as they come); `results` waits and returns
/// them all in job order. `cancel` stops the run early.
#[pyclass(module = "formation_gym._core", name = "BenchRun")]
pub struct PyBenchRun {
    finished: Arc<Finished>,
    cancel: Arc<AtomicBool>,
    total: usize,
    handle: Option<std::thread::JoinHandle<core::error::Result<Vec<EpisodeRow>>>>,
}

#[pymethods]
impl PyBenchRun {
    /// `jobs`: (family index, episode, seed, controller name) tuples; `threads` 0 = all cores.
    #[new]
    #[pyo3(signature = (families, jobs, threads=0))]
    fn new(families: Vec<PyRef<'_, PyFamily>>, jobs: Vec<(usize, u64, u64, String)>, threads: i64) -> PyResult<Self> {
        let threads = usize::try_from(threads)
            .map_err(|_| to_py(Error::setting("threads", format!("must be >= 0 (0 = all cores), got {threads}"))))?;
        check_threads("threads", threads).map_err(to_py)?;
        let fams: Vec<Family> = families.iter().map(|f| f.inner.clone()).collect();
        let jobs = jobs
            .into_iter()
            .map(|(family, episode, seed, c)| Ok(Job { family, episode, seed, controller: Controller::from_name(&c)? }))
            .collect::<core::error::Result<Vec<_>>>()
            .map_err(to_py)?;
        let finished = Arc::new(Finished::default());
        let cancel = Arc::new(AtomicBool::new(false));
        let (f, c) = (finished.clone(), cancel.clone());
        let total = jobs.len();
        let handle = std::thread::Builder::new()
            .name("formation-bench".into())
            .spawn(move || bench::run_jobs(&fams, &jobs, threads, &f, &c))
            .map_err(|e| PyRuntimeError::new_err(format!("cannot start the bench thread: {e}")))?;
        Ok(PyBenchRun { finished, cancel, total, handle: Some(handle) })
    }

    /// Episodes finished so far.
    #[getter]
    fn done(&self) -> usize {
        self.finished.count()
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

    /// The rows finished since the last poll, as (job index, row dict), in finishing order.
    /// Rows of a cancelled or failed run that finished before it stopped are still handed over.
    fn poll<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let rows = self.finished.drain();
        pythonize::pythonize(py, &rows).map_err(|e| PyValueError::new_err(e.to_string()))
    }

    /// Asks the workers to stop; `results` then raises KeyboardInterrupt.
    fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    /// Waits for the run to end and raises its error, if any (KeyboardInterrupt if cancelled).
    fn wait(&mut self, py: Python<'_>) -> PyResult<()> {
        self.join(py).map(drop)
    }

    /// Waits for the run and returns all its rows (dicts, in job order), whether polled or not.
    fn results<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let rows = self.join(py)?;
        pythonize::pythonize(py, &rows).map_err(|e| PyValueError::new_err(e.to_string()))
    }
}

impl PyBenchRun {
    fn join(&mut self, py: Python<'_>) -> PyResult<Vec<EpisodeRow>> {
        let h = self.handle.take().ok_or_else(|| PyRuntimeError::new_err("the run was already waited for"))?;
        py.detach(|| h.join())
            .map_err(|_| PyRuntimeError::new_err("a bench worker panicked (a bug: please report it)"))?
            .map_err(to_py)
    }
}

impl Drop for PyBenchRun {
    fn drop(&mut self) {
        // Do not leave workers running after the Python object is gone.
        self.cancel.store(true, Ordering::Relaxed);
    }
}
