//! Errors of the core. Every message names the offending field (a path) and its value, in
//! words a user can act on: no serde or Rust internals.
//!
//! Each variant has one [`Kind`], which the binding maps to one Python exception and the
//! server to one gRPC status code.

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
    /// An env option (or a batch or bench setting) that is unknown, mistyped or out of range.
    #[error("{path}: {message}")]
    Options { path: String, message: String },
    /// An external input (a policy's action) that is non-finite or of the wrong shape.
    #[error("{path}: {message}")]
    Action { path: String, message: String },
    /// A call in the wrong state, e.g. stepping an episode that has ended.
    #[error("{message}")]
    Precondition { message: String },
    /// A size over a documented limit (envs, obstacles sensed, recorded samples, threads).
    #[error("{path}: {message}")]
    Limit { path: String, message: String },
    /// The integration produced a non-finite state, its step size underflowed, or it used up
    /// its work budget (`sim.max_rhs_evals`).
    #[error("integration diverged at t = {time}: {message}")]
    Diverged { time: f64, message: String },
    /// A long call stopped by its cancel flag (Ctrl-C, or another episode's error).
    #[error("cancelled")]
    Cancelled,
}

/// What kind of failure an [`Error`] is: one Python exception and one gRPC code each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A scenario or family that does not parse or breaks a rule (`ScenarioError`).
    Scenario,
    /// An env option or setting (`OptionsError`).
    Options,
    /// A policy's action (`ActionError`).
    Action,
    /// A call in the wrong state (`PreconditionError`).
    Precondition,
    /// A size over a documented limit (`LimitError`).
    Limit,
    /// The integration failed (`SimulationError`).
    Diverged,
    /// A long call was cancelled (Ctrl-C, or another episode's error) (`KeyboardInterrupt`).
    Cancelled,
}

/// The gRPC status codes an error kind is answered with (google.rpc.Code's numbers), so that
/// the server and its clients map kinds by type, never by parsing text.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(i32)]
pub enum GrpcCode {
    Cancelled = 1,
    InvalidArgument = 3,
    ResourceExhausted = 8,
    FailedPrecondition = 9,
    Internal = 13,
}

impl Kind {
    /// Every kind.
    pub const ALL: [Kind; 7] =
        [Kind::Scenario, Kind::Options, Kind::Action, Kind::Precondition, Kind::Limit, Kind::Diverged, Kind::Cancelled];

    /// The gRPC status the server answers with.
    pub fn grpc_code(self) -> GrpcCode {
        match self {
            Kind::Scenario | Kind::Options | Kind::Action => GrpcCode::InvalidArgument,
            Kind::Precondition => GrpcCode::FailedPrecondition,
            Kind::Limit => GrpcCode::ResourceExhausted,
            Kind::Diverged => GrpcCode::Internal,
            Kind::Cancelled => GrpcCode::Cancelled,
        }
    }

    /// The kind's name on the wire (the server's error detail), which [`Kind::from_name`] reads back.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Scenario => "Scenario",
            Kind::Options => "Options",
            Kind::Action => "Action",
            Kind::Precondition => "Precondition",
            Kind::Limit => "Limit",
            Kind::Diverged => "Diverged",
            Kind::Cancelled => "Cancelled",
        }
    }

    /// The kind of a [`Kind::name`].
    pub fn from_name(name: &str) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The kind a client raises for a status code that names no kind (another server's error).
    pub fn of_code(code: i32) -> Option<Kind> {
        match code {
            3 => Some(Kind::Options),
            8 => Some(Kind::Limit),
            9 => Some(Kind::Precondition),
            13 => Some(Kind::Diverged),
            _ => None,
        }
    }
}

impl Error {
    pub(crate) fn invalid(path: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid { path: path.into(), message: message.into() }
    }

    /// An option error; `path` is the option's name, without the `options.` prefix.
    pub fn options(path: impl AsRef<str>, message: impl Into<String>) -> Self {
        Error::Options { path: format!("options.{}", path.as_ref()), message: message.into() }
    }

    /// A setting error for a name that is not an env option (`num_envs`, `num_threads`, ...).
    pub fn setting(path: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Options { path: path.into(), message: message.into() }
    }

    /// A size over a documented limit.
    pub fn limit(path: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Limit { path: path.into(), message: message.into() }
    }

    /// A call in the wrong state.
    pub fn precondition(message: impl Into<String>) -> Self {
        Error::Precondition { message: message.into() }
    }

    /// The kind of this error.
    pub fn kind(&self) -> Kind {
        match self {
            Error::Parse { .. } | Error::Invalid { .. } | Error::UnknownScenario { .. } => Kind::Scenario,
            Error::Options { .. } => Kind::Options,
            Error::Action { .. } => Kind::Action,
            Error::Precondition { .. } => Kind::Precondition,
            Error::Limit { .. } => Kind::Limit,
            Error::Diverged { .. } => Kind::Diverged,
            Error::Cancelled => Kind::Cancelled,
        }
    }
}

/// A serde message in a user's words: the names of Rust types and serde's own vocabulary
/// replaced by what the file or the call should contain.
pub fn plain_message(message: &str) -> String {
    // Longest patterns first: several contain shorter ones.
    const WORDS: &[(&str, &str)] = &[
        ("data did not match any variant of untagged enum Range", "expected a number or a [low, high] pair"),
        ("data did not match any variant of untagged enum Count", "expected an integer or a [low, high] pair"),
        ("expected either a str or dict for enum", "expected a string"),
        ("expected a borrowed string", "expected a string"),
        ("expected a tuple of size 2", "expected a pair [x, y]"),
        ("expected an array of length 2", "expected a pair [x, y]"),
        ("expected f64", "expected a number"),
        ("expected f32", "expected a number"),
        ("expected u64", "expected a non-negative integer"),
        ("expected u32", "expected a non-negative integer"),
        ("expected usize", "expected a non-negative integer"),
        ("expected i64", "expected an integer"),
        ("expected a sequence", "expected a list"),
        ("expected struct", "expected an object"),
        ("expected a map", "expected an object"),
        ("unit value", "null"),
        ("invalid type: ", ""),
        ("invalid value: ", ""),
        ("unknown variant", "unknown value"),
    ];
    let mut s = message.to_string();
    for (from, to) in WORDS {
        s = s.replace(from, to);
    }
    // serde names the Rust struct in "expected struct FooSpec": keep only "expected an object".
    if let Some(i) = s.find("expected an object ") {
        let rest = &s[i + "expected an object ".len()..];
        let end = rest.find(|c: char| !c.is_alphanumeric() && c != '_').unwrap_or(rest.len());
        s = format!("{}expected an object{}", &s[..i], &rest[end..]);
    }
    s
}

/// The path of a serde_path_to_error error, with `root` for the top level and for the parts
/// the deserializer could not track (`?`).
pub fn plain_path(path: &str, root: &str) -> String {
    if path == "." || path == "?" || path.is_empty() {
        return root.to_string();
    }
    let p = path.replace(".?", "").replace("?.", "");
    if p == "?" {
        root.to_string()
    } else {
        p
    }
}

/// Parses JSON text into `T`; a parse error names the JSON path (`root` for the top level).
pub(crate) fn parse_json<T: serde::de::DeserializeOwned>(text: &str, root: &str) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = plain_path(&e.path().to_string(), root);
        Error::Parse { path, message: plain_message(&e.into_inner().to_string()) }
    })
}

/// Result with the core's error.
pub type Result<T> = std::result::Result<T, Error>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serde_words_become_plain_words() {
        assert_eq!(plain_message("invalid type: string \"x\", expected f64"), "string \"x\", expected a number");
        assert_eq!(
            plain_message("data did not match any variant of untagged enum Range"),
            "expected a number or a [low, high] pair"
        );
        assert_eq!(plain_message("invalid type: map, expected struct GainsSpec"), "map, expected an object");
        assert_eq!(plain_path("?", "scenario"), "scenario");
        assert_eq!(plain_path("gains.?", "scenario"), "gains");
    }

    #[test]
    fn every_kind_has_a_grpc_code() {
        let all = [
            Error::Parse { path: "a".into(), message: "b".into() },
            Error::options("u_max", "bad"),
            Error::Action { path: "agent_0".into(), message: "bad".into() },
            Error::precondition("ended"),
            Error::limit("num_envs", "too many"),
            Error::Diverged { time: 0.0, message: "x".into() },
            Error::Cancelled,
        ];
        let codes: Vec<_> = all.iter().map(|e| e.kind().grpc_code() as i32).collect();
        assert_eq!(codes, [3, 3, 3, 9, 8, 13, 1]);
        let kinds: Vec<_> = all.iter().map(|e| e.kind()).collect();
        assert_eq!(kinds, Kind::ALL, "ALL lists every kind once, in order");
        for k in Kind::ALL {
            assert_eq!(Kind::from_name(k.name()), Some(k));
        }
        assert_eq!(Kind::from_name("scenario"), None);
        // A code that names no kind maps back to the kind that answers with it.
        for code in [3, 8, 9, 13] {
            assert_eq!(Kind::of_code(code).map(|k| k.grpc_code() as i32), Some(code));
        }
        assert_eq!(Kind::of_code(5), None);
    }
}
