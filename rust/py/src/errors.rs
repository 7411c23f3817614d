//! The core's error kinds as named Python exceptions.

use formation_core::Error;
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

create_exception!(
    _core,
    ScenarioError,
    PyValueError,
    "A scenario that does not parse or breaks a rule; the message names the field and the value."
);
create_exception!(
    _core,
    ActionError,
    PyValueError,
    "An action of the wrong shape or with non-finite values; the message names the agent."
);
create_exception!(
    _core,
    SimulationError,
    PyRuntimeError,
    "The integration diverged (non-finite state or step-size underflow)."
);

pub(crate) fn to_py(e: Error) -> PyErr {
    match e {
        Error::Parse { .. } | Error::Invalid { .. } | Error::UnknownScenario { .. } => {
            ScenarioError::new_err(e.to_string())
        }
        Error::Action { .. } => ActionError::new_err(e.to_string()),
        Error::Diverged { .. } => SimulationError::new_err(e.to_string()),
        Error::Cancelled => pyo3::exceptions::PyKeyboardInterrupt::new_err(e.to_string()),
    }
}
