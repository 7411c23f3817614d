//! Scenarios and families: `Scenario`, `Family` and the built-in names.

use formation_core::{scenario::builtin, Family, Scenario, ScenarioSpec};
use pyo3::prelude::*;

use crate::errors::{depythonize_error, to_py, ScenarioError};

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
        let spec: ScenarioSpec =
            serde_path_to_error::deserialize(&mut de).map_err(|e| ScenarioError::new_err(depythonize_error(e, "")))?;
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

/// A scenario family (seeded random layouts); `sample(seed)` draws one scenario.
#[pyclass(module = "formation_gym._core", name = "Family", frozen)]
#[derive(Clone)]
pub struct PyFamily {
    pub inner: Family,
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
    fn sample(&self, py: Python<'_>, seed: &Bound<'_, PyAny>) -> PyResult<(PyScenario, u32)> {
        let seed = crate::outputs::u64_arg("seed", seed)?;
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

#[pyfunction]
pub(crate) fn family_names() -> Vec<&'static str> {
    builtin::family_names()
}

#[pyfunction]
pub(crate) fn controller_names() -> Vec<&'static str> {
    formation_core::run::controller::NAMES.to_vec()
}

/// Whether `name` is a built-in family.
#[pyfunction]
pub(crate) fn is_family(name: &str) -> bool {
    builtin::is_family(name)
}

#[pyfunction]
pub(crate) fn builtin_names() -> Vec<&'static str> {
    builtin::names()
}

/// JSON text of a built-in scenario.
#[pyfunction]
pub(crate) fn builtin_text(name: &str) -> PyResult<&'static str> {
    builtin::text(name).map_err(to_py)
}
