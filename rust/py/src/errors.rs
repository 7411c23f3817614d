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
    kind_error(e.kind(), e.to_string())
}

/// The Python exception of an error kind, with `msg` (a core error's, or a server's).
pub(crate) fn kind_error(kind: Kind, msg: String) -> PyErr {
    match kind {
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
/// under `root` (`""`: the path alone), the message in plain words.
pub(crate) fn depythonize_error(e: serde_path_to_error::Error<pythonize::PythonizeError>, root: &str) -> String {
    let path = plain_path(&e.path().to_string(), "");
    let path = match (path.is_empty(), root.is_empty()) {
        (true, _) => {
            if root.is_empty() {
                "scenario".to_string()
            } else {
                root.to_string()
            }
        }
        (false, true) => path,
        (false, false) => format!("{root}.{path}"),
    };
    format!("{path}: {}", plain_python(&plain_message(&e.into_inner().to_string())))
}

/// pythonize's and Python's wording of a conversion error in a user's words.
fn plain_python(m: &str) -> String {
    let m = m.trim_start_matches("unexpected type: ");
    // "'int' object is not an instance of 'str'" / "'None' is not an instance of 'Mapping'"
    if let Some(i) = m.find(" is not an instance of '") {
        let got = m[..i].trim_end_matches(" object").trim_matches('\'').replace("NoneType", "None");
        let want = m[i + " is not an instance of '".len()..].trim_end_matches('\'');
        let want = match want {
            "str" => "a string",
            "Mapping" | "dict" => "an object",
            "Sequence" | "list" => "a list",
            "float" | "int" => "a number",
            "bool" => "true or false",
            other => other,
        };
        return format!("expected {want}, got {got}");
    }
    if let Some(i) = m.find(" object cannot be interpreted as an integer") {
        let got = m[..i].trim_start_matches("TypeError: ").trim_matches('\'').replace("NoneType", "None");
        return format!("expected an integer, got {got}");
    }
    match m {
        "OverflowError: can't convert negative int to unsigned" => {
            "expected a non-negative integer, got a negative one".into()
        }
        "OverflowError: int too big to convert" => "integer too large".into(),
        _ if m.starts_with("TypeError: must be real number, not ") => {
            format!(
                "expected a number, got {}",
                m["TypeError: must be real number, not ".len()..].replace("NoneType", "None")
            )
        }
        _ => m.trim_start_matches("TypeError: ").trim_start_matches("OverflowError: ").to_string(),
    }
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
