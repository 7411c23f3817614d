//! The scenarios shipped in the repository's `envs/` folder, compiled in by `build.rs`.

use crate::error::{Error, Result};
use crate::scenario::Scenario;

include!(concat!(env!("OUT_DIR"), "/builtin_envs.rs"));

/// Names of the built-in scenarios.
pub fn names() -> Vec<&'static str> {
    BUILTIN.iter().map(|(n, _)| *n).collect()
}

/// JSON text of a built-in scenario (the name with or without `.json`).
pub fn text(name: &str) -> Result<&'static str> {
    let key = name.strip_suffix(".json").unwrap_or(name);
    BUILTIN
        .iter()
        .find(|(n, _)| *n == key)
        .map(|(_, t)| *t)
        .ok_or_else(|| Error::UnknownScenario { name: name.to_string(), known: names().join(", ") })
}

/// Parses and validates a built-in scenario.
pub fn load(name: &str) -> Result<Scenario> {
    Scenario::from_json(text(name)?)
}
