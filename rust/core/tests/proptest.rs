//! Property-based tests: whatever a user writes in a scenario,
//! a family or the env options, and whatever a policy sends as actions, every call returns Ok
//! or an [`Error`] whose message names the field, in plain words (no serde or Rust internals);
//! nothing panics, every output is finite, and every call ends in bounded time.
//!
//! Inputs start from the shipped files and are mutated: values of the wrong type, non-finite,
//! huge, negative or zero numbers, missing and extra keys, lists of the wrong length, and
//! byte-level damage to the JSON text. The runner's seed is fixed (CI is reproducible); set
//! `FG_FUZZ_SCALE` to multiply the cases of every target (`benchmarks/reliability.py` does).
//!
//! Bugs found by these tests and not yet fixed are kept as `#[ignore]`d reproducers at the end
//! of the file, each named after its claim; the fuzz targets skip exactly those inputs
//! (`known_bug`) and count them, so that a fix is noticed when the reproducer is un-ignored.

use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use formation_core::env::EnvOptions;
use formation_core::error::{plain_message, plain_path, Error, Kind};
use formation_core::scenario::builtin;
use formation_core::{Autoreset, BatchEnv, Env, Family, OutputBuffers, Scenario};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed, TestCaseError, TestRunner};
use serde_json::{json, Map, Value};

// ---------------------------------------------------------------------------------------------
// Invariants
// ---------------------------------------------------------------------------------------------

/// Words of serde and Rust that must never reach a user.
const INTERNALS: &[&str] = &[
    "f64",
    "f32",
    "usize",
    "u64",
    "u32",
    "i64",
    "i32",
    "untagged",
    "struct ",
    "enum ",
    "newtype",
    "unit value",
    "a sequence",
    "borrowed string",
    "tuple of size",
    "invalid type:",
    "invalid value:",
    "serde",
    "panicked",
    "?:",
    "?.",
    ".?",
    "Option<",
    "Vec<",
    "::",
];

/// A Rust type name such as `GainsSpec` or `FieldKind`: a lower-case letter followed by an
/// upper-case one inside a word (the values these tests write are all lower case).
fn has_camel_case_word(msg: &str) -> Option<&str> {
    msg.split(|c: char| !c.is_alphanumeric() && c != '_').find(|w| {
        let b = w.as_bytes();
        *w != "NaN" && b.windows(2).any(|p| p[0].is_ascii_lowercase() && p[1].is_ascii_uppercase())
    })
}

/// `agents[1].position`, `options.u_max`, `env 3, agent_1`: the prefix of a message before
/// its first ": ". It starts with a name (the root `scenario`, `family` or `options` when the
/// whole document is wrong); a key the user misspelt may hold any character.
fn is_path(prefix: &str) -> bool {
    // `[0]...` is the path of a document that is a list: it lacks the root's name.
    let root_list = prefix.strip_prefix('[').is_some_and(|r| r.starts_with(|c: char| c.is_ascii_digit()));
    prefix.chars().next().is_some_and(|c| !c.is_whitespace() && !"?.".contains(c))
        && !prefix.contains('?')
        && !root_list
}

/// The message of an error of a call that took user input: names a field, plain words.
fn check_error(what: &str, e: &Error) -> std::result::Result<(), TestCaseError> {
    note(kind_name(e));
    let msg = e.to_string();
    // What the user wrote is echoed: the path (a key may be any text) and `quoted` values.
    let words = own_words(&msg);
    for w in INTERNALS {
        prop_assert!(!words.contains(w), "{what}: message leaks {w:?}: {msg}");
    }
    if let Some(w) = has_camel_case_word(&words) {
        return Err(TestCaseError::fail(format!("{what}: message names a Rust type {w:?}: {msg}")));
    }
    match e.kind() {
        Kind::Scenario | Kind::Options | Kind::Action | Kind::Limit => {
            // An unknown key is named in backquotes (its path is the key, which may be any text).
            if !matches!(e, Error::UnknownScenario { .. }) && !msg.contains(": unknown field `") {
                let prefix = msg.split(": ").next().unwrap_or("");
                prop_assert!(
                    msg.contains(": ") && is_path(prefix),
                    "{what}: message does not start with a field path: {msg}"
                );
            }
        }
        Kind::Precondition | Kind::Diverged => {}
        Kind::Cancelled => return Err(TestCaseError::fail(format!("{what}: cancelled without a cancel flag"))),
    }
    Ok(())
}

/// The message without its path prefix and without the `backquoted` text it echoes.
fn own_words(msg: &str) -> String {
    let mut rest = msg.to_string();
    // An unknown key is both the path and the quoted value: remove it wherever it appears.
    for quoted in msg.split('`').skip(1).step_by(2).filter(|q| !q.is_empty()) {
        rest = rest.replace(quoted, "");
    }
    let rest = rest.split_once(": ").map_or(rest.as_str(), |(_, r)| r);
    rest.split('`').step_by(2).collect::<Vec<_>>().join("``")
}

trait AllFinite {
    fn first_non_finite(&self) -> Option<f64>;
}
impl AllFinite for [f32] {
    fn first_non_finite(&self) -> Option<f64> {
        self.iter().find(|x| !x.is_finite()).map(|&x| x as f64)
    }
}
impl AllFinite for [f64] {
    fn first_non_finite(&self) -> Option<f64> {
        self.iter().find(|x| !x.is_finite()).copied()
    }
}
impl AllFinite for [bool] {
    fn first_non_finite(&self) -> Option<f64> {
        None
    }
}
impl AllFinite for [u32] {
    fn first_non_finite(&self) -> Option<f64> {
        None
    }
}

macro_rules! check_fields {
    ($($name:ident: $ty:ident [$($dim:ident),*] $doc:literal;)*) => {
        /// Every output of the schema is finite.
        fn check_outputs(what: &str, o: &OutputBuffers) -> std::result::Result<(), TestCaseError> {
            $(
                if let Some(x) = o.$name[..].first_non_finite() {
                    return Err(TestCaseError::fail(format!(
                        "{what}: output {} holds the non-finite value {x}", stringify!($name)
                    )));
                }
            )*
            Ok(())
        }
    };
}
formation_core::for_each_output!(check_fields);

/// Runs `f` on its own thread and fails the case if it panics or takes longer than `limit`
/// (a hang is reported, not waited for: the thread is left behind).
fn bounded<T: Send + 'static>(
    what: &str,
    limit: Duration,
    f: impl FnOnce() -> std::result::Result<T, TestCaseError> + Send + 'static,
) -> std::result::Result<T, TestCaseError> {
    let (tx, rx) = mpsc::channel();
    let start = Instant::now();
    let target = TARGET.with(|t| t.borrow().clone());
    std::thread::Builder::new()
        .stack_size(8 << 20)
        .spawn(move || {
            TARGET.with(|t| *t.borrow_mut() = target);
            let _ = tx.send(f());
        })
        .map_err(|e| TestCaseError::fail(format!("cannot spawn: {e}")))?;
    match rx.recv_timeout(limit) {
        Ok(r) => r,
        Err(mpsc::RecvTimeoutError::Timeout) => {
            Err(TestCaseError::fail(format!("{what}: no answer after {:.1} s", start.elapsed().as_secs_f64())))
        }
        Err(mpsc::RecvTimeoutError::Disconnected) => Err(TestCaseError::fail(format!("{what}: panicked"))),
    }
}

thread_local! {
    /// The target this thread works for (copied into the threads of [`bounded`]).
    static TARGET: std::cell::RefCell<String> = const { std::cell::RefCell::new(String::new()) };
}

/// Outcomes per target: how many inputs were rejected with which error kind, how many ran.
static OUTCOMES: std::sync::Mutex<Vec<(String, &'static str, usize)>> = std::sync::Mutex::new(Vec::new());

fn note(outcome: &'static str) {
    let target = TARGET.with(|t| t.borrow().clone());
    let mut o = OUTCOMES.lock().unwrap_or_else(|e| e.into_inner());
    match o.iter_mut().find(|(t, n, _)| *t == target && *n == outcome) {
        Some((_, _, c)) => *c += 1,
        None => o.push((target, outcome, 1)),
    }
}

fn kind_name(e: &Error) -> &'static str {
    match e {
        Error::Parse { .. } => "parse error",
        Error::Invalid { .. } => "invalid",
        Error::UnknownScenario { .. } => "unknown scenario",
        Error::Options { .. } => "options error",
        Error::Action { .. } => "action error",
        Error::Precondition { .. } => "precondition",
        Error::Limit { .. } => "limit",
        Error::Diverged { .. } => "diverged",
        Error::Cancelled => "cancelled",
    }
}

/// Per-case time limit: generous, since the machine is shared; a real hang is far longer.
const LIMIT: Duration = Duration::from_secs(20);

fn config(cases: u32) -> Config {
    // FG_FUZZ_SCALE multiplies every target's cases (benchmarks/reliability.py sets it).
    let scale: f64 = std::env::var("FG_FUZZ_SCALE").ok().and_then(|s| s.parse().ok()).unwrap_or(1.0);
    let cases = ((cases as f64 * scale).round() as u32).max(1);
    Config {
        cases,
        failure_persistence: None,
        rng_seed: RngSeed::Fixed(12),
        max_shrink_iters: 200,
        max_shrink_time: 30_000,
        ..Config::default()
    }
}

fn run<S: Strategy>(
    name: &str,
    cases: u32,
    strategy: S,
    test: impl Fn(S::Value) -> std::result::Result<(), TestCaseError>,
) where
    S::Value: std::fmt::Debug,
{
    let mut runner = TestRunner::new(config(cases));
    let start = Instant::now();
    KNOWN.with(|k| k.borrow_mut().clear());
    TARGET.with(|t| *t.borrow_mut() = name.to_string());
    let result = runner.run(&strategy, test);
    let known = KNOWN.with(|k| k.borrow().iter().map(|(n, c)| format!(", {c} known bug {n}")).collect::<String>());
    let outcomes = OUTCOMES
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .filter(|(t, ..)| t == name)
        .map(|(_, o, c)| format!("{o} {c}"))
        .collect::<Vec<_>>()
        .join(", ");
    eprintln!(
        "proptest {name}: {} cases in {:.1} s ({outcomes}){known}",
        runner.config().cases,
        start.elapsed().as_secs_f64()
    );
    if let Err(e) = result {
        panic!("{name}: {e}");
    }
}

// ---------------------------------------------------------------------------------------------
// Inputs
// ---------------------------------------------------------------------------------------------

/// Numbers a user or a typo writes: zero, negative, huge, tiny, past the integer types.
fn number() -> impl Strategy<Value = Value> {
    prop_oneof![
        3 => prop::sample::select(vec![
            json!(0),
            json!(-1),
            json!(-0.0),
            json!(1),
            json!(2),
            json!(0.5),
            json!(1.5),
            json!(-2.5),
            json!(1e308),
            json!(-1e308),
            json!(1e-300),
            json!(5e-324),
            json!(1e12),
            json!(1e9),
            json!(4294967295u64),
            json!(4294967296u64),
            json!(9007199254740993u64),
            json!(u64::MAX),
            json!(i64::MIN),
            json!(1.8446744073709552e19),
        ]),
        2 => (-20.0f64..20.0).prop_map(|x| json!(x)),
        1 => (0u64..12).prop_map(|x| json!(x)),
    ]
}

/// Any value, weighted toward numbers and short lists of numbers.
fn value() -> impl Strategy<Value = Value> {
    prop_oneof![
        6 => number(),
        2 => prop::sample::select(vec![
            json!(""),
            json!("x"),
            json!("1.0"),
            json!("nan"),
            json!("rk4"),
            json!("dopri5"),
            json!("polygon"),
            json!("complete"),
            json!("random"),
            json!("scatter"),
            json!("corridor"),
            json!("zero_order_hold"),
        ]),
        2 => prop::sample::select(vec![json!(null), json!(true), json!(false)]),
        3 => prop::collection::vec(number(), 0..4).prop_map(Value::Array),
        1 => prop::collection::vec(prop::collection::vec(number(), 0..3).prop_map(Value::Array), 0..3)
            .prop_map(Value::Array),
        1 => prop::sample::select(vec![json!({}), json!({"x": 1}), json!([[0, 0]]), json!(["a", "b"])]),
    ]
}

/// One structural change to a JSON document.
#[derive(Clone, Debug)]
enum Op {
    Replace(Value),
    Delete,
    AddKey(String, Value),
    Push(Value),
    Truncate,
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        8 => value().prop_map(Op::Replace),
        2 => Just(Op::Delete),
        1 => (prop::sample::select(vec!["bogus", "c_q", "dt", "radius", "name"]), value())
            .prop_map(|(k, v)| Op::AddKey(k.to_string(), v)),
        1 => value().prop_map(Op::Push),
        1 => Just(Op::Truncate),
    ]
}

#[derive(Clone, Debug)]
enum Key {
    Field(String),
    Index(usize),
}

fn paths(v: &Value, here: &mut Vec<Key>, out: &mut Vec<Vec<Key>>) {
    out.push(here.clone());
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                here.push(Key::Field(k.clone()));
                paths(x, here, out);
                here.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                here.push(Key::Index(i));
                paths(x, here, out);
                here.pop();
            }
        }
        _ => {}
    }
}

fn at<'v>(v: &'v mut Value, path: &[Key]) -> &'v mut Value {
    path.iter().fold(v, |v, k| match k {
        Key::Field(f) => &mut v[f.as_str()],
        Key::Index(i) => &mut v[*i],
    })
}

/// Applies `op` at the node of `root` that `which` selects (pre-order over every node).
fn apply(root: &mut Value, which: prop::sample::Index, op: &Op) {
    let mut all = vec![];
    paths(root, &mut vec![], &mut all);
    let path = &all[which.index(all.len())];
    match op {
        Op::Replace(x) => *at(root, path) = x.clone(),
        Op::Delete => match path.split_last() {
            Some((Key::Field(f), parent)) => {
                at(root, parent).as_object_mut().map(|m| m.remove(f));
            }
            Some((Key::Index(i), parent)) => {
                if let Some(a) = at(root, parent).as_array_mut() {
                    a.remove(*i);
                }
            }
            None => *root = Value::Null,
        },
        Op::AddKey(k, x) => match at(root, path) {
            Value::Object(m) => {
                m.insert(k.clone(), x.clone());
            }
            Value::Array(a) => a.push(x.clone()),
            node => *node = x.clone(),
        },
        Op::Push(x) => match at(root, path) {
            Value::Array(a) => {
                let first = a.first().cloned();
                a.push(first.unwrap_or_else(|| x.clone()));
            }
            node => *node = x.clone(),
        },
        Op::Truncate => match at(root, path) {
            Value::Array(a) => a.truncate(a.len() / 2),
            Value::String(s) => s.clear(),
            Value::Object(m) => m.clear(),
            node => *node = Value::Null,
        },
    }
}

fn mutations() -> impl Strategy<Value = Vec<(prop::sample::Index, Op)>> {
    prop::collection::vec((any::<prop::sample::Index>(), op()), 1..4)
}

/// Only numbers replaced: most of these documents still validate, and are then stepped.
fn numeric_mutations() -> impl Strategy<Value = Vec<(prop::sample::Index, Value)>> {
    prop::collection::vec((any::<prop::sample::Index>(), number()), 1..3)
}

fn apply_numeric(root: &mut Value, which: prop::sample::Index, x: &Value) {
    let mut all = vec![];
    paths(root, &mut vec![], &mut all);
    let numeric: Vec<_> = all.into_iter().filter(|p| at(root, p).is_number()).collect();
    if !numeric.is_empty() {
        let p = &numeric[which.index(numeric.len())];
        *at(root, p) = x.clone();
    }
}

/// Damage to the JSON text itself.
#[derive(Clone, Debug)]
enum TextOp {
    /// Replace the selected number literal by this token.
    Number(prop::sample::Index, &'static str),
    Truncate(prop::sample::Index),
    Insert(prop::sample::Index, char),
    Delete(prop::sample::Index, usize),
}

fn text_op() -> impl Strategy<Value = TextOp> {
    let token = prop::sample::select(vec![
        "NaN",
        "Infinity",
        "-Infinity",
        "inf",
        "1e999",
        "-1e999",
        "1e-999",
        "1e309",
        "00",
        "+1",
        "0x1F",
        "1.",
        "-",
        "99999999999999999999999999",
        "-0",
        "null",
        "\"1\"",
        "[]",
        "{}",
        "true",
        "1e1000000000",
    ]);
    let ch = prop::sample::select(vec!['{', '}', '[', ']', ',', ':', '"', '\\', '0', 'a', ' ', '\0', 'é', '\u{fffd}']);
    prop_oneof![
        4 => (any::<prop::sample::Index>(), token).prop_map(|(i, t)| TextOp::Number(i, t)),
        1 => any::<prop::sample::Index>().prop_map(TextOp::Truncate),
        2 => (any::<prop::sample::Index>(), ch).prop_map(|(i, c)| TextOp::Insert(i, c)),
        1 => (any::<prop::sample::Index>(), 1usize..20).prop_map(|(i, n)| TextOp::Delete(i, n)),
    ]
}

/// Byte ranges of the number literals of compact JSON text (outside strings).
fn number_spans(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let (mut spans, mut i, mut in_str) = (vec![], 0, false);
    while i < b.len() {
        let c = b[i];
        if in_str {
            if c == b'\\' {
                i += 1;
            } else if c == b'"' {
                in_str = false;
            }
            i += 1;
        } else if c == b'"' {
            in_str = true;
            i += 1;
        } else if c == b'-' || c.is_ascii_digit() {
            let s = i;
            while i < b.len() && (b[i].is_ascii_digit() || b"+-.eE".contains(&b[i])) {
                i += 1;
            }
            spans.push((s, i));
        } else {
            i += 1;
        }
    }
    spans
}

fn boundary(text: &str, mut i: usize) -> usize {
    while !text.is_char_boundary(i) {
        i -= 1;
    }
    i
}

fn apply_text(text: &mut String, op: &TextOp) {
    match op {
        TextOp::Number(which, token) => {
            let spans = number_spans(text);
            if !spans.is_empty() {
                let (s, e) = spans[which.index(spans.len())];
                text.replace_range(s..e, token);
            }
        }
        TextOp::Truncate(at) => {
            let i = boundary(text, at.index(text.len() + 1));
            text.truncate(i);
        }
        TextOp::Insert(at, c) => {
            let i = boundary(text, at.index(text.len() + 1));
            text.insert(i, *c);
        }
        TextOp::Delete(at, n) => {
            let s = boundary(text, at.index(text.len() + 1));
            let e = boundary(text, (s + n).min(text.len()));
            text.replace_range(s..e, "");
        }
    }
}

/// A random JSON document, from the vocabulary of the files (keys that exist, values that
/// almost fit).
fn random_document() -> impl Strategy<Value = Value> {
    let keys = prop::sample::select(vec![
        "name",
        "agents",
        "position",
        "zeta",
        "formation",
        "offsets",
        "graph",
        "edges",
        "weights",
        "obstacles",
        "center",
        "radius",
        "gains",
        "c_f",
        "c_p",
        "c_i",
        "c_alpha",
        "c_zeta",
        "r_safe",
        "goal",
        "sim",
        "dt",
        "t_final",
        "substeps",
        "family",
        "shapes",
        "spacing",
        "kinds",
        "kind",
        "count",
        "start",
        "max_draws",
        "bogus",
    ]);
    let object = |keys: BoxedStrategy<&'static str>, inner: BoxedStrategy<Value>| {
        prop::collection::btree_map(keys, inner, 0..6)
            .prop_map(|m| Value::Object(m.into_iter().map(|(k, v)| (k.to_string(), v)).collect::<Map<_, _>>()))
    };
    let k2 = keys.clone().boxed();
    let tree = value().prop_recursive(4, 48, 6, move |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..5).prop_map(Value::Array),
            object(k2.clone(), inner.boxed()),
        ]
    });
    // The document itself is an object (a list is the known bug LIST_DOCUMENT).
    object(keys.boxed(), tree.boxed())
}

fn base(name: &str) -> Value {
    serde_json::from_str(builtin::text(name).unwrap()).unwrap()
}

fn resolved_scenario(name: &str) -> Value {
    serde_json::from_str(&builtin::load(name).unwrap().to_json()).unwrap()
}

fn resolved_family(name: &str) -> Value {
    serde_json::from_str(&builtin::family(name).unwrap().to_json()).unwrap()
}

const SCENARIOS: [&str; 2] = ["paper_fig1_v0", "paper_fig2_v0"];
const FAMILIES: [&str; 5] = ["random_sparse_v0", "random_dense_v0", "random_n4_v0", "corridor_v0", "random_large_v0"];

fn scenario_base(which: usize, resolved: bool) -> Value {
    let name = SCENARIOS[which % SCENARIOS.len()];
    if resolved {
        resolved_scenario(name)
    } else {
        base(name)
    }
}

fn family_base(which: usize, resolved: bool) -> Value {
    let name = FAMILIES[which % FAMILIES.len()];
    if resolved {
        resolved_family(name)
    } else {
        base(name)
    }
}

// ---------------------------------------------------------------------------------------------
// Known bugs, skipped by the fuzz targets (see the ignored reproducers at the end)
// ---------------------------------------------------------------------------------------------

thread_local! {
    /// Inputs of the current target that hit a known bug, by reproducer name.
    static KNOWN: std::cell::RefCell<Vec<(&'static str, usize)>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn count_known(name: &'static str) {
    KNOWN.with(|k| {
        let mut k = k.borrow_mut();
        match k.iter_mut().find(|(n, _)| *n == name) {
            Some((_, c)) => *c += 1,
            None => k.push((name, 1)),
        }
    });
}

/// Reproducer: [`a_scenario_written_as_a_list_is_an_error_naming_the_root`].
const LIST_DOCUMENT: &str = "a_scenario_written_as_a_list_is_an_error_naming_the_root";
/// Reproducer: [`huge_coordinates_and_gains_are_rejected_or_give_finite_outputs`] and
/// [`a_tiny_u_max_gives_finite_reference_actions`].
const OVERFLOW: &str = "huge_or_tiny_numbers_give_finite_outputs";

/// Reproducer: [`an_impossible_family_with_a_huge_max_draws_fails_in_bounded_time`].
const HUGE_MAX_DRAWS: &str = "an_impossible_family_with_a_huge_max_draws_fails_in_bounded_time";
/// Reproducer: [`a_family_of_10000_robots_on_a_complete_graph_is_refused_or_fast`].
const MANY_ROBOTS: &str = "a_family_of_10000_robots_on_a_complete_graph_is_refused_or_fast";

/// Whether the fuzz targets skip this document as a known bug (counted).
fn known_bug(doc: &Value) -> bool {
    let big = |v: &Value, limit: f64| match v {
        Value::Number(n) => n.as_f64().is_some_and(|x| x > limit),
        Value::Array(a) => a.iter().any(|x| x.as_f64().is_some_and(|x| x > limit)),
        _ => false,
    };
    let bug = if doc.is_array() {
        Some(LIST_DOCUMENT)
    } else if KNOWN_SLOW_FAMILIES && doc.get("family").is_some() && big(&doc["max_draws"], 1e5) {
        Some(HUGE_MAX_DRAWS)
    } else if KNOWN_SLOW_FAMILIES && doc.get("family").is_some() && big(&doc["agents"], 200.0) {
        Some(MANY_ROBOTS)
    } else {
        None
    };
    if let Some(b) = bug {
        count_known(b);
    }
    bug.is_some()
}

/// Damaged text that is a list at the top: the known bug [`LIST_DOCUMENT`] (counted).
fn known_list_text(text: &str) -> bool {
    let list = text.trim_start().starts_with('[');
    if list {
        count_known(LIST_DOCUMENT);
    }
    list
}

/// Whether [`OVERFLOW`] is still a known bug (fixed: MAX_COORDINATE and the option bounds).
const KNOWN_OVERFLOW: bool = false;
/// Whether [`HUGE_MAX_DRAWS`] and [`MANY_ROBOTS`] are still known bugs (fixed: MAX_DRAWS and
/// the limits on observation size).
const KNOWN_SLOW_FAMILIES: bool = false;

/// A number past f32 (the state output) or whose square overflows or underflows: |x| > 1e30
/// or 0 < |x| < 1e-30. Numbers up to 1e12 in any field give finite outputs today.
fn has_extreme_number(v: &Value) -> bool {
    match v {
        Value::Number(n) => n.as_f64().is_some_and(|x| x.abs() > 1e30 || (x != 0.0 && x.abs() < 1e-30)),
        Value::Array(a) => a.iter().any(has_extreme_number),
        Value::Object(m) => m.values().any(has_extreme_number),
        _ => false,
    }
}

/// A non-finite output or a diverged step from an input with an extreme number is the known
/// bug [`OVERFLOW`] (counted); every other failure stands.
fn tolerate(r: std::result::Result<(), TestCaseError>, extreme: bool) -> std::result::Result<(), TestCaseError> {
    match r {
        Err(e)
            if KNOWN_OVERFLOW
                && extreme
                && (e.to_string().contains("non-finite value") || e.to_string().contains("diverged")) =>
        {
            count_known(OVERFLOW);
            Ok(())
        }
        r => r,
    }
}

// ---------------------------------------------------------------------------------------------
// Checks shared by the targets
// ---------------------------------------------------------------------------------------------

/// Parses a scenario; a valid one is built into an env and stepped a few times.
fn check_scenario_text(text: String, steps: usize) -> std::result::Result<(), TestCaseError> {
    bounded("Scenario::from_json", LIMIT, move || match Scenario::from_json(&text) {
        Ok(sc) => step_scenario(sc, EnvOptions::default(), 0, steps, true),
        Err(e) => check_error("Scenario::from_json", &e),
    })
}

/// Builds an env on `sc`, resets it with `seed` and steps it with zero and full-speed actions.
/// `diverge_ok`: a SimulationError is allowed (a stiff or ill-posed scenario), else it fails.
fn step_scenario(
    sc: Scenario,
    opts: EnvOptions,
    seed: u64,
    steps: usize,
    diverge_ok: bool,
) -> std::result::Result<(), TestCaseError> {
    let mut env = match Env::new(sc, opts) {
        Ok(env) => env,
        Err(e) => return check_error("Env::new", &e),
    };
    check_outputs("Env::new", env.outputs())?;
    if let Err(e) = env.reset(Some(seed)) {
        return check_error("Env::reset", &e);
    }
    check_outputs("Env::reset", env.outputs())?;
    let k = env.controlled().len();
    for s in 0..steps {
        if env.terminated || env.truncated {
            break;
        }
        let a: Vec<f64> = (0..2 * k).map(|j| if s % 2 == 0 { 0.0 } else { [1.0, -1.0][j % 2] }).collect();
        match env.step(&a) {
            Ok(()) => {
                note("stepped");
                check_outputs("Env::step", env.outputs())?
            }
            Err(e) if e.kind() == Kind::Diverged && diverge_ok => return check_error("Env::step", &e),
            Err(e) => return Err(TestCaseError::fail(format!("Env::step: unexpected error {e}"))),
        }
    }
    Ok(())
}

/// Parses a family; a valid one draws two layouts, and an env on it is stepped when it has a
/// fixed shape.
fn check_family_text(text: String) -> std::result::Result<(), TestCaseError> {
    bounded("Family::from_json", LIMIT, move || {
        let f = match Family::from_json(&text) {
            Ok(f) => f,
            Err(e) => return check_error("Family::from_json", &e),
        };
        for seed in [0u64, u64::MAX] {
            match f.sample(seed) {
                Ok(s) => {
                    note("sampled");
                    prop_assert!(s.draws >= 1);
                    if s.scenario.num_agents() <= 40 {
                        step_scenario(s.scenario, EnvOptions::default(), seed, 2, true)?;
                    }
                }
                Err(e) => check_error("Family::sample", &e)?,
            }
        }
        if f.fixed_shape().is_ok() {
            match Env::from_family(Arc::new(f), EnvOptions::default()) {
                Ok(mut env) => {
                    check_outputs("Env::from_family", env.outputs())?;
                    if let Err(e) = env.reset(None) {
                        check_error("Env::reset (family)", &e)?;
                    }
                }
                Err(e) => check_error("Env::from_family", &e)?,
            }
        }
        Ok(())
    })
}

/// The binding's and the server's way to read options: a path-tracking deserializer, the
/// path under `options`, the message in plain words.
fn parse_options(v: &Value) -> std::result::Result<EnvOptions, Error> {
    serde_path_to_error::deserialize::<_, EnvOptions>(v.clone()).map_err(|e| {
        let path = plain_path(&e.path().to_string(), "");
        let path = if path.is_empty() { "options".to_string() } else { format!("options.{path}") };
        Error::Options { path, message: plain_message(&e.into_inner().to_string()) }
    })
}

/// Names of the env options, in the order of [`valid_option`] and [`bad_option`].
const OPTION_NAMES: [&str; 21] = [
    "controlled",
    "mode",
    "shield",
    "u_max",
    "residual_scale",
    "action_repeat",
    "observation",
    "k_obstacles",
    "sensing_radius",
    "max_cycles",
    "terminate_on_collision",
    "success_tol",
    "cost_margin",
    "cbf_margin",
    "cbf_kappa",
    "reset_noise",
    "terminate_on_success",
    "record_metrics",
    "zeta_limit",
    "neighbour_slots",
    "bogus_option",
];

/// A value option `i` accepts on some scenario.
fn valid_option(i: usize) -> BoxedStrategy<Value> {
    let pick = |v: Vec<Value>| prop::sample::select(v).boxed();
    let real = |lo: f64, hi: f64| (lo..hi).prop_map(|x| json!(x)).boxed();
    match OPTION_NAMES[i] {
        "controlled" => pick(vec![json!(null), json!([0]), json!([1, 2]), json!([0, 1, 2]), json!([2])]),
        "mode" => pick(vec![json!("replace"), json!("residual")]),
        "shield" => pick(vec![json!("none"), json!("paper"), json!("cbf"), json!(null)]),
        "u_max" => real(0.1, 20.0),
        "residual_scale" => prop_oneof![Just(json!(null)), (0.1f64..10.0).prop_map(|x| json!(x))].boxed(),
        "action_repeat" => (1u64..4).prop_map(|x| json!(x)).boxed(),
        "observation" => pick(vec![json!("local"), json!("global")]),
        "k_obstacles" => (0u64..3).prop_map(|x| json!(x)).boxed(),
        "sensing_radius" => real(0.1, 10.0),
        "max_cycles" => (1u64..8).prop_map(|x| json!(x)).boxed(),
        "success_tol" => real(1e-3, 1.0),
        "cost_margin" => real(0.0, 1.0),
        "cbf_margin" => real(0.0, 0.5),
        "cbf_kappa" => real(1.0, 100.0),
        "reset_noise" => real(0.0, 0.5),
        "zeta_limit" => real(0.1, 50.0),
        "neighbour_slots" => pick(vec![json!(null), json!(64)]),
        "bogus_option" => pick(vec![json!(1)]),
        _ => any::<bool>().prop_map(|b| json!(b)).boxed(),
    }
}

/// A value of the wrong type, out of range, huge, negative or past the integer types.
fn bad_option(i: usize) -> BoxedStrategy<Value> {
    let int = prop::sample::select(vec![
        json!(null),
        json!(-1),
        json!(0),
        json!(1e12),
        json!(1_000_000_000_000u64),
        json!(u64::MAX),
        json!(1.8446744073709552e19),
        json!(1.5),
        json!("2"),
        json!([1]),
        json!(1_000_000_001u64),
        json!(1_000_000_000u64),
    ]);
    let real = prop_oneof![
        3 => number(),
        1 => prop::sample::select(vec![json!(null), json!("1"), json!([1.0]), json!(true), json!(1e-320)]),
    ];
    let word =
        prop::sample::select(vec![json!("Replace"), json!("CBF"), json!("all"), json!(""), json!(1), json!(null)]);
    match OPTION_NAMES[i] {
        "controlled" => prop::sample::select(vec![
            json!([]),
            json!([0, 0]),
            json!([5]),
            json!([-1]),
            json!([1.5]),
            json!("0"),
            json!(0),
            json!([u64::MAX]),
            json!([1e12]),
            json!({"0": 1}),
        ])
        .boxed(),
        "mode" | "shield" | "observation" => word.boxed(),
        "k_obstacles" | "max_cycles" | "action_repeat" | "neighbour_slots" => int.boxed(),
        "terminate_on_collision" | "terminate_on_success" | "record_metrics" => {
            prop::sample::select(vec![json!(0), json!("true"), json!(null), json!([])]).boxed()
        }
        "bogus_option" => value().boxed(),
        _ => real.boxed(),
    }
}

/// Env options: a few valid ones and, in most documents, one bad one.
fn options_doc() -> impl Strategy<Value = Value> {
    let valid = prop::collection::vec((0..OPTION_NAMES.len() - 1).prop_flat_map(|i| (Just(i), valid_option(i))), 0..4);
    let bad = prop::option::weighted(0.6, (0..OPTION_NAMES.len()).prop_flat_map(|i| (Just(i), bad_option(i))));
    (valid, bad).prop_map(|(valid, bad)| {
        let mut m = Map::new();
        for (i, v) in valid.into_iter().chain(bad) {
            m.insert(OPTION_NAMES[i].to_string(), v);
        }
        Value::Object(m)
    })
}

/// An action value: mostly in the box, sometimes outside it, huge or non-finite.
fn action_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        30 => -1.0f64..1.0,
        8 => -1e3f64..1e3,
        1 => prop::sample::select(vec![
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            -0.0,
            1e308,
        ]),
    ]
}

/// The scenarios the stepping targets run on: both paper scenarios and a draw of each family.
fn stepping_scenario(which: usize, seed: u64) -> Scenario {
    match which % 7 {
        0 => builtin::load("paper_fig1_v0").unwrap(),
        1 => builtin::load("paper_fig2_v0").unwrap(),
        i => builtin::family(FAMILIES[(i - 2) % FAMILIES.len()]).unwrap().sample(seed % 4).unwrap().scenario,
    }
}

#[derive(Clone, Debug)]
struct StepCase {
    scenario: usize,
    options: Value,
    seed: u64,
    /// Per step: the actions (more than needed; the first 2k are used) and whether to send a
    /// wrong number of them.
    steps: Vec<(Vec<f64>, bool)>,
}

fn step_case(max_steps: usize) -> impl Strategy<Value = StepCase> {
    (
        0usize..7,
        options_doc(),
        prop_oneof![3 => 0u64..100, 1 => Just(u64::MAX), 1 => any::<u64>()],
        prop::collection::vec((prop::collection::vec(action_value(), 64), prop::bool::weighted(0.05)), 1..max_steps),
    )
        .prop_map(|(scenario, options, seed, steps)| StepCase { scenario, options, seed, steps })
}

/// The error a step must give for these actions: an action error when one is non-finite or
/// their number is wrong; else none (a collision is an outcome, never an error).
fn expect_step(
    what: &str,
    r: formation_core::error::Result<()>,
    bad: bool,
) -> std::result::Result<bool, TestCaseError> {
    match r {
        Ok(()) => {
            note("stepped");
            prop_assert!(!bad, "{what}: accepted a non-finite action or a wrong number of actions");
            Ok(true)
        }
        Err(e) => {
            check_error(what, &e)?;
            prop_assert!(bad && e.kind() == Kind::Action, "{what}: unexpected error: {e}");
            Ok(false)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Targets
// ---------------------------------------------------------------------------------------------

#[test]
fn mutated_scenarios_parse_or_name_the_field() {
    let strategy = (0usize..2, any::<bool>(), mutations());
    run("scenario mutations", 1500, strategy, |(which, resolved, ops)| {
        let mut doc = scenario_base(which, resolved);
        for (i, op) in &ops {
            apply(&mut doc, *i, op);
        }
        if known_bug(&doc) {
            return Ok(());
        }
        tolerate(check_scenario_text(doc.to_string(), 2), has_extreme_number(&doc))
    });
}

#[test]
fn scenarios_with_extreme_numbers_validate_or_name_the_field_and_step_finitely() {
    let strategy = (0usize..2, numeric_mutations());
    run("scenario numbers", 600, strategy, |(which, ops)| {
        let mut doc = scenario_base(which, true);
        for (i, x) in &ops {
            apply_numeric(&mut doc, *i, x);
        }
        tolerate(check_scenario_text(doc.to_string(), 3), has_extreme_number(&doc))
    });
}

#[test]
fn damaged_scenario_text_parses_or_names_the_place() {
    let strategy = (0usize..2, any::<bool>(), prop::collection::vec(text_op(), 1..3));
    run("scenario text", 800, strategy, |(which, resolved, ops)| {
        let mut text = scenario_base(which, resolved).to_string();
        for op in &ops {
            apply_text(&mut text, op);
        }
        if known_list_text(&text) {
            return Ok(());
        }
        check_scenario_text(text, 1)
    });
}

#[test]
fn random_documents_are_scenario_errors_naming_a_field() {
    run("scenario random documents", 300, random_document(), |doc| {
        if known_bug(&doc) {
            return Ok(());
        }
        tolerate(check_scenario_text(doc.to_string(), 1), has_extreme_number(&doc))
    });
}

#[test]
fn mutated_families_parse_or_name_the_field() {
    let strategy = (0usize..5, any::<bool>(), mutations());
    run("family mutations", 500, strategy, |(which, resolved, ops)| {
        let mut doc = family_base(which, resolved);
        for (i, op) in &ops {
            apply(&mut doc, *i, op);
        }
        if known_bug(&doc) {
            return Ok(());
        }
        tolerate(check_family_text(doc.to_string()), has_extreme_number(&doc))
    });
}

#[test]
fn families_with_extreme_numbers_validate_or_name_the_field() {
    let strategy = (0usize..5, numeric_mutations());
    run("family numbers", 300, strategy, |(which, ops)| {
        let mut doc = family_base(which, true);
        for (i, x) in &ops {
            apply_numeric(&mut doc, *i, x);
        }
        if known_bug(&doc) {
            return Ok(());
        }
        tolerate(check_family_text(doc.to_string()), has_extreme_number(&doc))
    });
}

#[test]
fn damaged_family_text_parses_or_names_the_place() {
    let strategy = (0usize..5, prop::collection::vec(text_op(), 1..3));
    run("family text", 400, strategy, |(which, ops)| {
        let mut text = family_base(which, false).to_string();
        for op in &ops {
            apply_text(&mut text, op);
        }
        if known_list_text(&text) {
            return Ok(());
        }
        check_family_text(text)
    });
}

#[test]
fn random_documents_are_family_errors_naming_a_field() {
    run("family random documents", 200, random_document(), |doc| {
        if known_bug(&doc) {
            return Ok(());
        }
        tolerate(check_family_text(doc.to_string()), has_extreme_number(&doc))
    });
}

#[test]
fn short_runs_of_extreme_scenarios_are_finite_or_a_documented_error() {
    let strategy = (0usize..2, numeric_mutations());
    run("simulate", 300, strategy, |(which, ops)| {
        let mut doc = scenario_base(which, true);
        doc["sim"]["t_final"] = json!(0.05);
        for (i, x) in &ops {
            apply_numeric(&mut doc, *i, x);
        }
        let extreme = has_extreme_number(&doc);
        let text = doc.to_string();
        let r = bounded("simulate", LIMIT, move || {
            let sc = match Scenario::from_json(&text) {
                Ok(sc) => sc,
                Err(e) => return check_error("Scenario::from_json", &e),
            };
            match formation_core::simulate(&sc) {
                Ok(tr) => {
                    note("simulated");
                    for (name, xs) in [
                        ("p", &tr.p),
                        ("zeta", &tr.zeta),
                        ("gamma", &tr.gamma),
                        ("formation_error", &tr.formation_error),
                        ("centroid_distance", &tr.centroid_distance),
                    ] {
                        if let Some(x) = xs[..].first_non_finite() {
                            return Err(TestCaseError::fail(format!(
                                "simulate: trajectory {name} holds the non-finite value {x}"
                            )));
                        }
                    }
                    Ok(())
                }
                Err(e) => check_error("simulate", &e),
            }
        });
        tolerate(r, extreme)
    });
}

#[test]
fn every_env_option_is_fuzzed() {
    let all = serde_json::to_value(EnvOptions::default()).unwrap();
    for name in all.as_object().unwrap().keys() {
        assert!(OPTION_NAMES.contains(&name.as_str()), "option {name} is missing from OPTION_NAMES");
    }
}

#[test]
fn env_options_parse_and_resolve_or_name_the_option() {
    let strategy = (0usize..7, options_doc());
    let scenarios: Vec<Scenario> = (0..7).map(|i| stepping_scenario(i, 1)).collect();
    run("options", 800, strategy, |(which, doc)| {
        let opts = match parse_options(&doc) {
            Ok(o) => o,
            Err(e) => return check_error("options", &e),
        };
        let sc = scenarios[which].clone();
        let r = bounded("Env::new(options)", LIMIT, move || match Env::new(sc, opts) {
            Ok(env) => {
                note("env built");
                check_outputs("Env::new", env.outputs())
            }
            Err(e) => check_error("Env::new", &e),
        });
        tolerate(r, has_extreme_number(&doc))
    });
}

#[test]
fn env_steps_any_actions_and_options_to_finite_outputs_or_an_action_error() {
    run("env stepping", 400, step_case(6), |case| {
        let opts = match parse_options(&case.options) {
            Ok(o) => o,
            Err(e) => return check_error("options", &e),
        };
        let sc = stepping_scenario(case.scenario, case.seed);
        let extreme = has_extreme_number(&case.options);
        let r = bounded("Env::step", LIMIT, move || {
            let mut env = match Env::new(sc, opts) {
                Ok(env) => env,
                Err(e) => return check_error("Env::new", &e),
            };
            if let Err(e) = env.reset(Some(case.seed)) {
                return Err(TestCaseError::fail(format!("Env::reset: unexpected error {e}")));
            }
            check_outputs("Env::reset", env.outputs())?;
            let k = env.controlled().len();
            for (acts, wrong_len) in &case.steps {
                if env.terminated || env.truncated {
                    env.reset(None).map_err(|e| TestCaseError::fail(format!("Env::reset: {e}")))?;
                    check_outputs("Env::reset", env.outputs())?;
                }
                let n = if *wrong_len { 2 * k + 1 } else { 2 * k };
                let a = &acts[..n.min(acts.len())];
                let bad = *wrong_len || a.iter().any(|x| !x.is_finite());
                if expect_step("Env::step", env.step(a), bad)? {
                    check_outputs("Env::step", env.outputs())?;
                }
            }
            Ok(())
        });
        tolerate(r, extreme)
    });
}

#[test]
fn batch_steps_any_actions_to_finite_outputs_or_an_action_error() {
    let strategy = (step_case(5), 1usize..12, 0usize..4, any::<bool>());
    run("batch stepping", 250, strategy, |(case, b, threads, autoreset)| {
        let opts = match parse_options(&case.options) {
            Ok(o) => o,
            Err(e) => return check_error("options", &e),
        };
        let n4 = case.scenario == 4;
        let sc = stepping_scenario(case.scenario, case.seed);
        let ar = if autoreset { Autoreset::NextStep } else { Autoreset::Disabled };
        let extreme = has_extreme_number(&case.options);
        let r = bounded("BatchEnv::step", LIMIT, move || {
            let made = if n4 {
                BatchEnv::from_family(builtin::family("random_n4_v0").unwrap(), opts, b, threads, ar)
            } else {
                BatchEnv::new(sc, opts, b, threads, ar)
            };
            let mut batch = match made {
                Ok(batch) => batch,
                Err(e) => return check_error("BatchEnv::new", &e),
            };
            let mut out = batch.buffers();
            let seeds: Vec<u64> = (0..b as u64).map(|i| case.seed.wrapping_add(i)).collect();
            batch.reset(&seeds, &[], out.outputs()).map_err(|e| TestCaseError::fail(format!("reset: {e}")))?;
            check_outputs("BatchEnv::reset", &out)?;
            let k = batch.num_agents();
            for (acts, wrong_len) in &case.steps {
                let mut a: Vec<f64> = acts.iter().cycle().take(b * k * 2).copied().collect();
                if *wrong_len {
                    a.pop();
                }
                let bad = *wrong_len || a.iter().any(|x| !x.is_finite());
                let r = batch.step(&a, out.outputs());
                match r {
                    Err(e) if e.kind() == Kind::Precondition && !autoreset => {
                        check_error("BatchEnv::step", &e)?;
                        let mask: Vec<bool> = (0..b).map(|i| batch.ended(i)).collect();
                        batch.reset(&[], &mask, out.outputs()).map_err(|e| TestCaseError::fail(format!("{e}")))?;
                        check_outputs("BatchEnv::reset(mask)", &out)?;
                    }
                    r => {
                        if expect_step("BatchEnv::step", r, bad)? {
                            check_outputs("BatchEnv::step", &out)?;
                        }
                    }
                }
            }
            Ok(())
        });
        tolerate(r, extreme)
    });
}

// ---------------------------------------------------------------------------------------------
// Reproducers of bugs found by the targets above (ignored until fixed)
// ---------------------------------------------------------------------------------------------

fn scenario_with(name: &str, path: &[&str], x: Value) -> Value {
    let mut d = resolved_scenario(name);
    let mut node = &mut d;
    for k in path {
        node = match k.parse::<usize>() {
            Ok(i) => &mut node[i],
            Err(_) => &mut node[*k],
        };
    }
    *node = x;
    d
}

/// A scenario that validates is stepped to finite outputs; else the error names `field`.
fn rejected_or_finite(doc: &Value, field: &str, opts: EnvOptions) {
    match Scenario::from_json(&doc.to_string()) {
        Err(e) => assert!(e.to_string().starts_with(field), "{field}: {e}"),
        Ok(sc) => {
            if let Err(e) = step_scenario(sc, opts, 0, 3, false) {
                panic!("{field}: accepted, then {e}");
            }
        }
    }
}

#[test]
#[ignore = "bug: JSON lists are read as structs in field order (gains, agents, options), and a top-level list's error has no root name ('[0]: ...')"]
fn a_scenario_written_as_a_list_is_an_error_naming_the_root() {
    let e = Scenario::from_json("[0]").unwrap_err().to_string();
    assert!(e.starts_with("scenario: "), "{e}");
    let doc = scenario_with("paper_fig1_v0", &["gains"], json!([10, 1, 0.9, 400, 10]));
    let e = Scenario::from_json(&doc.to_string()).map(|_| ()).unwrap_err().to_string();
    assert!(e.starts_with("gains: ") && e.contains("object"), "{e}");
    let e = parse_options(&json!([null, "residual"])).map(|_| ()).unwrap_err().to_string();
    assert!(e.starts_with("options: "), "{e}");
}

#[test]
fn huge_coordinates_are_rejected_or_give_finite_outputs() {
    for (path, field) in [
        (&["agents", "0", "position", "0"][..], "agents[0].position"),
        (&["obstacles", "0", "center", "1"], "obstacles[0].center"),
        (&["goal", "0"], "goal"),
        (&["formation", "offsets", "1", "0"], "formation.offsets[1]"),
    ] {
        rejected_or_finite(&scenario_with("paper_fig1_v0", path, json!(1e200)), field, EnvOptions::default());
    }
    let mut d = resolved_family("random_sparse_v0");
    d["formation"]["spacing"] = json!([1.5, 1e200]);
    let f = Family::from_json(&d.to_string()).unwrap();
    match f.sample(0) {
        // Every draw fails validation (coordinates past MAX_COORDINATE): an error naming the family.
        Err(e) => assert_eq!(e.kind(), Kind::Scenario, "{e}"),
        Ok(s) => step_scenario(s.scenario, EnvOptions::default(), 0, 2, false).unwrap(),
    }
}

#[test]
fn huge_gains_and_reward_weights_are_rejected_or_give_finite_outputs() {
    for path in [&["gains", "c_p"][..], &["reward", "centroid"], &["reward", "effort"]] {
        let field = path.join(".");
        rejected_or_finite(&scenario_with("paper_fig1_v0", path, json!(1e308)), &field, EnvOptions::default());
    }
}

#[test]
fn u_max_and_reset_noise_out_of_scale_are_option_errors() {
    let sc = builtin::load("paper_fig1_v0").unwrap();
    for (name, x) in [("u_max", 1e-320), ("u_max", 1e200), ("reset_noise", 1e200)] {
        let opts = parse_options(&json!({ name: x })).unwrap();
        match Env::new(sc.clone(), opts.clone()) {
            Err(e) => assert!(e.to_string().starts_with(&format!("options.{name}")), "{e}"),
            Ok(_) => step_scenario(sc.clone(), opts, 0, 3, false).map_err(|e| format!("{name} = {x:e}: {e}")).unwrap(),
        }
    }
}

#[test]
fn an_impossible_family_with_a_huge_max_draws_fails_in_bounded_time() {
    let mut d = resolved_family("random_sparse_v0");
    d["max_draws"] = json!(u32::MAX);
    d["obstacles"]["radius"] = json!([30, 40]);
    let f = Family::from_json(&d.to_string()).map_err(|e| e.to_string());
    bounded("Family::sample", Duration::from_secs(10), move || {
        match f {
            Ok(f) => assert!(f.sample(0).is_err()),
            Err(e) => assert!(e.starts_with("max_draws"), "{e}"),
        }
        Ok(())
    })
    .unwrap();
}

#[test]
fn a_family_of_10000_robots_on_a_complete_graph_is_refused_or_fast() {
    let mut d = resolved_family("random_sparse_v0");
    d["agents"] = json!(10_000);
    d["graph"]["kinds"] = json!(["complete"]);
    let f = Family::from_json(&d.to_string()).map_err(|e| e.to_string());
    bounded("Family::sample", Duration::from_secs(10), move || {
        if let Ok(f) = f {
            if let Ok(s) = f.sample(0) {
                if let Err(e) = Env::new(s.scenario, EnvOptions::default()) {
                    check_error("Env::new", &e)?;
                }
            }
        }
        Ok(())
    })
    .unwrap();
}

#[test]
fn a_batch_whose_outputs_cannot_be_allocated_is_a_limit_error() {
    let mut d = resolved_family("random_sparse_v0");
    d["agents"] = json!(1000);
    d["graph"]["kinds"] = json!(["complete"]);
    let sc = Family::from_json(&d.to_string()).unwrap().sample(0).unwrap().scenario;
    // The buffers are not allocated here: that is the abort.
    match BatchEnv::new(sc, EnvOptions::default(), 4000, 1, Autoreset::NextStep) {
        Ok(b) => {
            panic!("accepted {} envs with {} x {} observation values each", b.num_envs(), b.num_agents(), b.obs_dim())
        }
        Err(e) => assert_eq!(e.kind(), Kind::Limit, "{e}"),
    }
}
