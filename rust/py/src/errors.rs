//! The core's error kinds ([`formation_core::error::Kind`]) as named Python exceptions, one
//! per kind; re-exported by `formation_gym.errors`.

use formation_core::error::{plain_message, plain_path, Kind};
use formation_core::Error;
use pyo3::create_exception;
use pyo3::exceptions::{PyKeyboardInterrupt, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

create_exception!(
    formation_gym._core,
    ScenarioError,
    PyValueError,
    "A scenario or family that does not parse or breaks a rule; the message names the field and the value."
);
create_exception!(
    formation_gym._core,
    OptionsError,
    PyValueError,
    "An env option or setting that is unknown, mistyped or out of range; the message names it and the value."
);
create_exception!(
    formation_gym._core,
    ActionError,
    PyValueError,
    "An action of the wrong shape or with non-finite values; the message names the agent."
);
create_exception!(
    formation_gym._core,
    LimitError,
    PyValueError,
    "A size over a documented limit (envs, sensed obstacles, recorded samples, threads)."
);
create_exception!(
    formation_gym._core,
    PreconditionError,
    PyRuntimeError,
    "A call in the wrong state, e.g. stepping an episode that has ended."
);
create_exception!(
    formation_gym._core,
    SimulationError,
    PyRuntimeError,
    "The integration diverged (non-finite state, step-size underflow, or its work budget used up)."
);

/// The Python exception of a core error.
pub(crate) fn to_py(e: Error) -> PyErr {
    let msg = e.to_string();
    match e.kind() {
        Kind::Scenario => ScenarioError::new_err(msg),
        Kind::Options => OptionsError::new_err(msg),
        Kind::Action => ActionError::new_err(msg),
        Kind::Limit => LimitError::new_err(msg),
        Kind::Precondition => PreconditionError::new_err(msg),
        Kind::Diverged => SimulationError::new_err(msg),
        Kind::Cancelled => PyKeyboardInterrupt::new_err(msg),
    }
}

/// A deserialization error from a Python object, as the core reports a JSON one: the path
/// under `root`, the message in plain words.
pub(crate) fn depythonize_error(e: serde_path_to_error::Error<pythonize::PythonizeError>, root: &str) -> String {
    let path = plain_path(&e.path().to_string(), "");
    let path = if path.is_empty() { root.to_string() } else { format!("{root}.{path}") };
    format!("{path}: {}", plain_message(&e.into_inner().to_string()))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("ScenarioError", py.get_type::<ScenarioError>())?;
    m.add("OptionsError", py.get_type::<OptionsError>())?;
    m.add("ActionError", py.get_type::<ActionError>())?;
    m.add("LimitError", py.get_type::<LimitError>())?;
    m.add("PreconditionError", py.get_type::<PreconditionError>())?;
    m.add("SimulationError", py.get_type::<SimulationError>())?;
    Ok(())
}
