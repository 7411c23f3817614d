//! The scenarios and scenario families shipped in the repository's `envs/` folder, compiled in
//! by `build.rs`. A family file is told apart by its top-level `family` key.

use crate::error::{Error, Result};
use crate::scenario::family::Family;
use crate::scenario::Scenario;

include!(concat!(env!("OUT_DIR"), "/builtin_envs.rs"));

fn is_family_text(text: &str) -> bool {
    serde_json::from_str::<serde_json::Value>(text).is_ok_and(|v| v.get("family").is_some())
}

/// Names of the built-in scenarios (families excluded).
pub fn names() -> Vec<&'static str> {
    BUILTIN.iter().filter(|(_, t)| !is_family_text(t)).map(|(n, _)| *n).collect()
}

/// Names of the built-in scenario families.
pub fn family_names() -> Vec<&'static str> {
    BUILTIN.iter().filter(|(_, t)| is_family_text(t)).map(|(n, _)| *n).collect()
}

fn lookup(name: &str) -> Option<&'static str> {
    let key = name.strip_suffix(".json").unwrap_or(name);
    BUILTIN.iter().find(|(n, _)| *n == key).map(|(_, t)| *t)
}

/// Whether `name` is a built-in family.
pub fn is_family(name: &str) -> bool {
    lookup(name).is_some_and(is_family_text)
}

/// JSON text of a built-in scenario or family (the name with or without `.json`).
pub fn text(name: &str) -> Result<&'static str> {
    lookup(name).ok_or_else(|| {
        let mut known = names();
        known.extend(family_names());
        Error::UnknownScenario { name: name.to_string(), known: known.join(", ") }
    })
}

/// Parses and validates a built-in scenario.
pub fn load(name: &str) -> Result<Scenario> {
    let t = text(name)?;
    if is_family_text(t) {
        return Err(Error::invalid(
            "scenario",
            format!("{name:?} is a scenario family, not a scenario: draw one with sample_scenario({name:?}, seed)"),
        ));
    }
    Scenario::from_json(t)
}

/// Parses and validates a built-in family.
pub fn family(name: &str) -> Result<Family> {
    let t = text(name)?;
    if !is_family_text(t) {
        return Err(Error::invalid("family", format!("{name:?} is a scenario, not a scenario family")));
    }
    Family::from_json(t)
}
