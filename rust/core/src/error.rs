//! Errors of the core. Every message names the offending field (a JSON path) and its value.

/// Everything that can go wrong when building or stepping a scenario.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// The text is not JSON, or a field is unknown, missing or of the wrong type or length.
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    /// A field parsed, but its value breaks a rule of the model (finite, positive, connected, ...).
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    /// A scenario name that is neither a readable file nor a built-in scenario.
    #[error("unknown scenario {name:?}: not a file, and not one of the built-in scenarios ({known})")]
    UnknownScenario { name: String, known: String },
    /// The integration produced a non-finite state or its step size underflowed.
    #[error("integration diverged at t = {time}: {message}")]
    Diverged { time: f64, message: String },
    /// An external input (a policy's action) that is non-finite or of the wrong shape.
    #[error("{path}: {message}")]
    Action { path: String, message: String },
    /// A bench run stopped by its cancel flag (Ctrl-C, or another episode's error).
    #[error("bench: cancelled")]
    Cancelled,
}

impl Error {
    pub(crate) fn invalid(path: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid { path: path.into(), message: message.into() }
    }
}

/// Parses JSON text into `T`; a parse error names the JSON path (`root` for the top level).
pub(crate) fn parse_json<T: serde::de::DeserializeOwned>(text: &str, root: &str) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let path = if path == "." { root.to_string() } else { path };
        Error::Parse { path, message: e.into_inner().to_string() }
    })
}

/// Result with the core's error.
pub type Result<T> = std::result::Result<T, Error>;
