//! Whole runs: `Simulator`.

use formation_core::run::controller::Controller;
use formation_core::{self as core};
use numpy::{IntoPyArray, PyArray1, PyArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::to_py;
use crate::scenario::PyScenario;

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
        let b = Controller::from_name(controller).map_err(to_py)?;
        Ok(PySimulator { inner: Some(core::Simulator::with_controller(&scenario.inner, b).map_err(to_py)?) })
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
