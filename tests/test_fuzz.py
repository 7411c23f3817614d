"""Property-based tests of every public face.

Whatever a user passes (scenario dicts, family dicts, env options, seeds, settings) and whatever
a policy sends (actions of any value, shape, dtype or container), every call returns, or raises
one of the documented exceptions of ``formation_gym.errors`` (``TypeError`` only where the
argument's own Python type is wrong), with a message that names the field or the option and
holds no Rust, serde or Python internals; every returned number is finite; every example ends
within hypothesis' deadline.

Inputs start from the shipped files and are mutated: values of the wrong type, NaN, inf, huge,
tiny and negative numbers, integers past 2**64, NumPy scalars and arrays, missing and extra keys,
lists of the wrong length. The examples are derandomized (CI is reproducible); set
``FG_FUZZ_SCALE`` to run more of each (``benchmarks/reliability.py`` does) and ``FG_FUZZ_REPORT``
to a path to get the number of examples per target as JSON.

Bugs these tests found are kept at the end of the file: as regression tests once fixed, as
strict xfail reproducers until then. The fuzz targets recognise exactly the errors of the open
bugs (``KNOWN_ERRORS``, by call site, type and message) and count them as hypothesis events
(``pytest --hypothesis-show-statistics``) instead of failing.
"""

from __future__ import annotations

import atexit
import collections
import copy
import json
import math
import os
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st

import formation_gym as fg
from formation_gym import _core
from formation_gym.errors import (
    ActionError,
    LimitError,
    OptionsError,
    PreconditionError,
    ScenarioError,
    SimulationError,
)

# hypothesis' pytest plugin imports libcst (and so mypy_extensions, deprecated) to write a patch
# of the failing examples when a target fails; third-party, hypothesis 6.173 / mypy_extensions 1.1.
pytestmark = pytest.mark.filterwarnings("ignore:mypy_extensions.TypedDict is deprecated:DeprecationWarning")

DOCUMENTED = (ScenarioError, OptionsError, ActionError, LimitError, PreconditionError, SimulationError)

SCALE = float(os.environ.get("FG_FUZZ_SCALE", "1"))
EXAMPLES: collections.Counter[str] = collections.Counter()

if os.environ.get("FG_FUZZ_REPORT"):

    @atexit.register
    def _write_report() -> None:
        with open(os.environ["FG_FUZZ_REPORT"], "w", encoding="utf-8") as f:
            json.dump(dict(EXAMPLES), f, indent=1, sort_keys=True)


def fuzz(n: int, deadline_ms: int = 2000):
    """Settings of a target of ``n`` examples (times ``FG_FUZZ_SCALE``), each within ``deadline_ms``."""
    return settings(
        max_examples=max(1, int(n * SCALE)),
        deadline=deadline_ms,
        derandomize=True,
        database=None,
        print_blob=False,
        # No explain phase: it writes patch files into the work tree.
        phases=[Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink],
        # Inputs are built from whole scenario files, and many are rejected on purpose.
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    )


# -- invariants ---------------------------------------------------------------------------------

#: ``agents[1].position``, ``options.u_max``, ``env 3, agent_1``, ``'agent_9'``, ``seed``.
PATH = re.compile(r"""^(env \d+, )?['"]?[A-Za-z_0-9][\w.\[\]'"-]*: """)
INTERNALS = re.compile(
    r"\b(f64|f32|usize|u64|u32|i64|i32|u8)\b|untagged|\bstruct\b|\benum\b|serde|newtype|unit value"
    r"|borrowed string|tuple of size|invalid type:|invalid value:|\?:|\?\.|\.\?|panicked"
    r"|\b[A-Za-z]+Error\b|not an instance of|\bPy[A-Z]\w*|\w::\w"
)
#: A Rust type name (``GainsSpec``); NaN and Python's ``NoneType`` (``got NoneType``) are fine.
CAMEL = re.compile(r"\b(?!NaN\b|NoneType\b)\w*[a-z][A-Z]\w*\b")


def check_error(e: BaseException, *, type_ok: bool = False, names: tuple[str, ...] = ()) -> None:
    """``e`` is documented (``TypeError`` only if ``type_ok``), plainly worded, names a field."""
    msg = str(e)
    documented = isinstance(e, DOCUMENTED) or (type_ok and isinstance(e, TypeError))
    assert documented, f"undocumented {type(e).__name__}: {msg}"
    leak = INTERNALS.search(msg) or CAMEL.search(msg)
    assert leak is None, f"{type(e).__name__} leaks {leak.group(0)!r}: {msg}"
    if isinstance(e, (PreconditionError, SimulationError)):
        return
    assert PATH.match(msg) or any(n in msg for n in names), f"{type(e).__name__} names no field: {msg}"


def attempt(fn, *, type_ok: bool = False, names: tuple[str, ...] = (), site: str = ""):
    """``(True, fn())``, or ``(False, exception)`` for an exception that passes ``check_error``
    or is a known bug of this call ``site`` (counted as a hypothesis event)."""
    try:
        return True, fn()
    except KeyboardInterrupt:
        raise
    except Exception as e:  # noqa: BLE001 (every exception is checked here)
        bug = known_error(e, site)
        if bug:
            event(f"known bug: {bug}")
        else:
            check_error(e, type_ok=type_ok, names=names)
        return False, e


def non_finite(x, where: str = "") -> str | None:
    """Where ``x`` holds a NaN or an infinity, or None."""
    if isinstance(x, dict):
        for k, v in x.items():
            w = non_finite(v, f"{where}[{k!r}]")
            if w:
                return w
        return None
    if isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            w = non_finite(v, f"{where}[{i}]")
            if w:
                return w
        return None
    if isinstance(x, (np.ndarray, np.generic)):
        if x.dtype.kind in "fc" and not np.isfinite(x).all():
            return f"{where} = {x!r}"
        return None
    if isinstance(x, float) and not math.isfinite(x):
        return f"{where} = {x!r}"
    return None


def finite(x, where: str) -> None:
    w = non_finite(x, where)
    assert w is None, f"non-finite output: {w}"


def extreme(x) -> bool:
    """A finite number past f32 or whose square overflows or underflows (|x| > 1e30 or
    0 < |x| < 1e-30), anywhere in ``x``."""
    if isinstance(x, dict):
        return any(extreme(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return any(extreme(v) for v in x)
    if isinstance(x, np.ndarray) and x.dtype.kind in "fiu":
        return any(extreme(float(v)) for v in x.reshape(-1)[:64])
    if isinstance(x, (bool, np.bool_)):
        return False
    if isinstance(x, (int, np.integer)):
        return abs(int(x)) > 10**30
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return math.isfinite(v) and (abs(v) > 1e30 or 0 < abs(v) < 1e-30)
    return False


#: Reproducers of the bugs the targets skip (see the end of the file).
OVERFLOW = "test_huge_coordinates_and_tiny_u_max_give_finite_outputs"
#: Fixed (MAX_COORDINATE and the option bounds): non-finite outputs are failures again.
KNOWN_OVERFLOW = False


def tolerate_overflow(doc, fn) -> None:
    """Runs ``fn``; a non-finite output from an input with an extreme number is the known bug
    ``OVERFLOW`` (counted), every other failure stands."""
    try:
        fn()
    except AssertionError as e:
        if KNOWN_OVERFLOW and "non-finite output" in str(e) and extreme(doc):
            event(f"known bug: {OVERFLOW}")
            return
        raise


# -- inputs -------------------------------------------------------------------------------------

NUMBERS = [
    0,
    -1,
    -0.0,
    1,
    2,
    0.5,
    1.5,
    -2.5,
    1e308,
    -1e308,
    1e-300,
    5e-324,
    1e12,
    2**32,
    2**53 + 1,
    2**63,
    2**64 - 1,
    2**64,
    10**30,
    -(2**63) - 1,
    math.nan,
    math.inf,
    -math.inf,
]
NUMPY = [
    np.float32(1.5),
    np.float64(math.nan),
    np.int64(3),
    np.int64(-1),
    np.uint64(2**64 - 1),
    np.bool_(True),
    np.float16(1.0),
    np.array(5.0),
    np.array([1.0, 2.0]),
    np.array([math.inf, 0.0]),
    np.array([[0, 0], [0, 3], [-2, 0]]),
    np.array([], dtype=float),
    np.array([1, 2, 3], dtype=np.int32),
]
STRINGS = ["", "x", "1.0", "nan", "rk4", "dopri5", "polygon", "complete", "scatter", "corridor", "zero_order_hold"]
OTHER = [None, True, False, {}, {"x": 1}, (1.0, 2.0), [[0, 0]], ["a", "b"], b"x", 1 + 2j, {1, 2}]

number = st.one_of(st.sampled_from(NUMBERS), st.floats(-20, 20), st.integers(0, 12))
value = st.one_of(
    number,
    number,
    st.sampled_from(NUMPY),
    st.sampled_from(STRINGS),
    st.sampled_from(OTHER),
    st.lists(number, max_size=4),
)


def paths(x, here=()):
    """Every node of a document, as key paths (pre-order)."""
    yield here
    if isinstance(x, dict):
        for k, v in x.items():
            yield from paths(v, (*here, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from paths(v, (*here, i))


def get(x, path):
    for k in path:
        x = x[k]
    return x


@st.composite
def mutated(draw, base, numeric_only: bool = False):
    """``base`` with one to three changes: a node replaced (by a value of any kind, or by the same
    list as a NumPy array or a tuple), deleted, given an extra key, lengthened or shortened."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        # Not the document itself: a document of the wrong type is test_a_document_of_the_wrong_type_...
        nodes = list(paths(doc))[1:]
        if numeric_only:
            nodes = [p for p in nodes if isinstance(get(doc, p), (int, float)) and not isinstance(get(doc, p), bool)]
            if not nodes:
                break
        path = draw(st.sampled_from(nodes))
        node = get(doc, path) if path else doc
        op = (
            "replace"
            if numeric_only
            else draw(st.sampled_from(["replace"] * 6 + ["delete", "add", "push", "cut", "numpy"]))
        )
        if op == "replace":
            new = copy.deepcopy(draw(number if numeric_only else value))
        elif op == "delete" and path:
            parent = get(doc, path[:-1])
            del parent[path[-1]]
            continue
        elif op == "add" and isinstance(node, dict):
            node[draw(st.sampled_from(["bogus", "c_q", "dt", "radius", "name"]))] = copy.deepcopy(draw(value))
            continue
        elif op == "push" and isinstance(node, list):
            node.append(copy.deepcopy(node[0]) if node else copy.deepcopy(draw(value)))
            continue
        elif op == "cut" and isinstance(node, list):
            del node[len(node) // 2 :]
            continue
        elif op == "numpy" and isinstance(node, list):
            new = np.asarray(node) if all(isinstance(v, (int, float, list)) for v in node) else tuple(node)
        else:
            new = copy.deepcopy(draw(value))
        if path:
            get(doc, path[:-1])[path[-1]] = new
        else:
            doc = new
    return doc


SCENARIOS = {name: fg.load_scenario(name).to_dict() for name in ("paper_fig1_v0", "paper_fig2_v0")}
FAMILIES = {name: json.loads(_core.Family.builtin(name).to_json()) for name in fg.family_names()}
OPTION_NAMES = list(_core.Env(fg.load_scenario("paper_fig1_v0")).options())

SEEDS = st.one_of(
    st.integers(0, 100),
    st.sampled_from([None, -1, 2**64 - 1, 2**64, 2**64 - 2, 10**30, 1.5, "3", True, np.uint64(5), np.int64(-1)]),
    st.sampled_from([np.array(3), np.array([1, 2]), [0, 1], math.nan]),
)


def valid_option(name: str):
    """A value option ``name`` accepts on some scenario."""
    real = st.floats
    table = {
        "controlled": st.sampled_from([None, [0], [1, 2], [0, 1, 2], [2], (0, 1), np.array([0, 2])]),
        "mode": st.sampled_from(["replace", "residual"]),
        "shield": st.sampled_from(["none", "paper", "cbf", None]),
        "u_max": real(0.1, 20),
        "residual_scale": st.one_of(st.none(), real(0.1, 10)),
        "action_repeat": st.integers(1, 3),
        "observation": st.sampled_from(["local", "global"]),
        "k_obstacles": st.integers(0, 2),
        "sensing_radius": real(0.1, 10),
        "max_cycles": st.integers(1, 6),
        "success_tol": real(1e-3, 1),
        "cost_margin": real(0, 1),
        "cbf_margin": real(0, 0.5),
        "cbf_kappa": real(1, 100),
        "reset_noise": real(0, 0.5),
    }
    return table.get(name, st.booleans() if name.startswith(("terminate", "record")) else real(0, 2))


BAD_OPTION = st.one_of(
    st.sampled_from(NUMBERS),
    st.sampled_from(NUMPY),
    st.sampled_from([None, "x", "", "Replace", "CBF", [], [0, 0], [5], [-1], [1.5], "0", {"0": 1}, b"x", 1 + 2j]),
)


@st.composite
def options(draw):
    """A few valid options and, in most examples, one bad one (any option, or an unknown one)."""
    opts = {}
    for name in draw(st.lists(st.sampled_from(OPTION_NAMES), max_size=3, unique=True)):
        opts[name] = draw(valid_option(name))
    if draw(st.booleans()) or draw(st.booleans()):
        opts[draw(st.sampled_from([*OPTION_NAMES, "bogus_option"]))] = draw(BAD_OPTION)
    return opts


ACTION_FLOAT = st.one_of(
    st.floats(-1, 1),
    st.floats(-1, 1),
    st.floats(-1e3, 1e3),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0]),
)
ACTION = st.one_of(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1)).map(np.array),
    st.lists(ACTION_FLOAT, min_size=2, max_size=2).map(np.array),
    st.lists(ACTION_FLOAT, min_size=2, max_size=2),
    st.tuples(ACTION_FLOAT, ACTION_FLOAT),
    st.sampled_from(
        [
            np.zeros(3),
            np.zeros(()),
            np.zeros((2, 1)),
            np.zeros((1, 2)),
            np.zeros(0),
            [],
            [[0.0, 0.0]],
            0.5,
            np.zeros(2, np.float32),
            np.zeros(2, np.int64),
            np.zeros(2, bool),
            np.zeros(2, np.float16),
            np.zeros(2, object),
            np.array([0.5, -0.5], dtype=np.float128) if hasattr(np, "float128") else np.zeros(2),
        ]
    ),
)
#: Action values of the wrong Python type: ``TypeError`` is allowed (naming the agent).
BAD_TYPED_ACTION = st.sampled_from(
    ["x", None, {"a": 1}, b"xx", np.array(["a", "b"]), np.array([1 + 1j, 0]), [1, "a"], np.array([None, None])]
)


def step_finitely(env, steps: int, actions=None) -> None:
    """Resets and steps a parallel env; every output finite."""
    obs, infos = env.reset(seed=0)
    finite((obs, infos, env.state()), "reset")
    for s in range(steps):
        if not env.agents:
            break
        acts = actions or {a: np.full(2, [0.0, 1.0][s % 2]) for a in env.agents}
        out = env.step(acts)
        finite((*out, env.state()), "step")


# -- known bugs, skipped by the targets (reproducers at the end) -------------------------------

SLOW_FAMILY = "test_a_family_with_a_huge_max_draws_or_many_robots_fails_in_bounded_time"


def known_bug(doc) -> str | None:
    """The reproducer of a known bug this input would hit, or None. None now: SLOW_FAMILY (a huge
    max_draws, or many robots on a complete graph) is fixed by MAX_DRAWS and the size limits."""
    return None


#: (reproducer, call sites or None for any, exception types, message pattern): the errors of
#: known bugs, recognised narrowly. Remove an entry when its reproducer passes.
KNOWN_ERRORS = [
    (
        "test_a_seed_of_the_wrong_type_is_an_error_naming_the_seed",
        {"batch-seed"},
        (TypeError,),
        r"^('float' object is not iterable|iteration over a 0-d array)$",
    ),
    (
        "test_an_env_index_of_the_wrong_type_or_range_is_an_options_error_naming_b",
        {"batch-index"},
        (OverflowError, TypeError, IndexError),
        r"^(can't convert negative int to unsigned|int too big to convert|'\w+' object cannot be interpreted as an "
        r"integer|only integers, slices|'<=' not supported between instances of)",
    ),
    (
        "test_a_controller_of_the_wrong_type_names_the_setting",
        {"controller"},
        (TypeError,),
        r"^'\w+'( object)? is not an instance of 'str'$",
    ),
]


def known_error(e: BaseException, site: str) -> str | None:
    """The reproducer of the known bug that raised ``e`` at ``site``, or None."""
    for bug, sites, types, pattern in KNOWN_ERRORS:
        if (sites is None or site in sites) and type(e) in types and re.search(pattern, str(e)):
            return bug
    return None


def skip_known(doc) -> bool:
    bug = known_bug(doc)
    if bug:
        event(f"known bug: {bug}")
    return bug is not None


# -- targets ------------------------------------------------------------------------------------


@fuzz(500)
@given(st.sampled_from(sorted(SCENARIOS)).flatmap(lambda n: mutated(SCENARIOS[n])))
def test_scenario_dicts_load_or_name_the_field(doc):
    EXAMPLES["test_scenario_dicts_load_or_name_the_field"] += 1
    ok, sc = attempt(lambda: fg.load_scenario(doc))
    event("valid" if ok else type(sc).__name__)
    if ok:

        def run():
            made, env = attempt(lambda: fg.parallel_env(sc))
            if made:
                attempt(lambda: step_finitely(env, 2))

        tolerate_overflow(doc, run)


@fuzz(300)
@given(st.sampled_from(sorted(SCENARIOS)).flatmap(lambda n: mutated(SCENARIOS[n], numeric_only=True)))
def test_scenarios_with_extreme_numbers_validate_or_name_the_field_and_step_finitely(doc):
    EXAMPLES["test_scenarios_with_extreme_numbers_validate_or_name_the_field_and_step_finitely"] += 1
    ok, sc = attempt(lambda: fg.load_scenario(doc))
    event("valid" if ok else type(sc).__name__)
    if ok:

        def run():
            made, env = attempt(lambda: fg.parallel_env(sc, max_cycles=3))
            if made:
                attempt(lambda: step_finitely(env, 3))

        tolerate_overflow(doc, run)


CONTROLLERS = st.sampled_from(["paper", "paper", "zero", "nominal_cbf", "x", "", None, 1, ["paper"]])


@fuzz(150)
@given(
    st.sampled_from(sorted(SCENARIOS)),
    st.dictionaries(st.sampled_from(["gains", "sim", "goal", "r_safe", "obstacles", "reward"]), value, max_size=2),
    CONTROLLERS,
)
def test_simulate_with_overrides_is_finite_or_names_the_field(name, overrides, controller):
    EXAMPLES["test_simulate_with_overrides_is_finite_or_names_the_field"] += 1
    sim = overrides.get("sim")
    overrides["sim"] = {"t_final": 0.05, **(sim if isinstance(sim, dict) else {})}
    typed = not isinstance(controller, str)
    ok, tr = attempt(
        lambda: fg.simulate(name, controller=controller, **overrides),
        type_ok=typed,
        names=("controller",),
        site="controller",
    )
    event("ran" if ok else type(tr).__name__)
    if ok:
        tolerate_overflow(
            overrides,
            lambda: finite((tr.t, tr.p, tr.zeta, tr.gamma, tr.formation_error, tr.centroid_distance), "simulate"),
        )
        json.dumps(tr.metrics, allow_nan=False)


@fuzz(300)
@given(st.sampled_from(sorted(FAMILIES)).flatmap(lambda n: mutated(FAMILIES[n])), SEEDS)
def test_family_dicts_load_and_sample_or_name_the_field(doc, seed):
    EXAMPLES["test_family_dicts_load_and_sample_or_name_the_field"] += 1
    if skip_known(doc):
        return
    ok, fam = attempt(lambda: fg.load_family(doc))
    event("valid" if ok else type(fam).__name__)
    if not ok:
        return
    for s in (0, seed):
        typed = s is None or isinstance(s, (str, float, list, np.ndarray))
        drawn, sc = attempt(lambda s=s: fg.sample_scenario(fam, s), type_ok=typed, names=("seed",))
        if drawn and sc.num_agents <= 40:
            tolerate_overflow(doc, lambda sc=sc: attempt(lambda: step_finitely(fg.parallel_env(sc, max_cycles=2), 2)))
    made, env = attempt(lambda: fg.parallel_env(fam, max_cycles=2))
    if made:
        tolerate_overflow(doc, lambda: attempt(lambda: step_finitely(env, 2)))


@fuzz(150)
@given(SEEDS)
def test_seeds_are_accepted_or_an_error_naming_the_seed(seed):
    EXAMPLES["test_seeds_are_accepted_or_an_error_naming_the_seed"] += 1
    typed = seed is None or isinstance(seed, (str, float, list, np.ndarray))
    attempt(lambda: fg.sample_scenario("random_sparse_v0", seed), type_ok=typed, names=("seed",))
    env = fg.parallel_env("paper_fig1_v0")
    ok, out = attempt(lambda: env.reset(seed=seed), type_ok=typed, names=("seed",))
    if ok:
        finite(out, "reset")
    batch = fg.BatchEnv("paper_fig1_v0", num_envs=2)
    ok, out = attempt(lambda: batch.reset(seed=seed), type_ok=typed, names=("seed",), site="batch-seed")
    if ok:
        finite(out, "reset")


@fuzz(500)
@given(st.sampled_from(["paper_fig1_v0", "paper_fig2_v0", "random_n4_v0"]), options(), SEEDS)
def test_parallel_env_options_are_accepted_or_name_the_option(name, opts, seed):
    EXAMPLES["test_parallel_env_options_are_accepted_or_name_the_option"] += 1
    names = tuple(opts) + ("options",)
    ok, env = attempt(lambda: fg.parallel_env(name, **opts), names=names)
    event("built" if ok else type(env).__name__)
    if not ok:
        return

    def run():
        typed = seed is None or isinstance(seed, (str, float, list, np.ndarray))
        reset, out = attempt(lambda: env.reset(seed=seed), type_ok=typed, names=("seed",))
        if reset:
            finite(out, "reset")
        for _ in range(2):
            if not env.agents:
                break
            acts = {a: env.action_space(a).sample() for a in env.agents}
            stepped, out = attempt(lambda acts=acts: env.step(acts))
            if KNOWN_OVERFLOW and not stepped and isinstance(out, SimulationError) and extreme(opts):
                event(f"known bug: {OVERFLOW} (diverged)")
                return
            assert stepped, f"step failed: {out}"
            finite((*out, env.state()), "step")

    tolerate_overflow(opts, run)


NUM_ENVS = st.one_of(
    st.integers(1, 9),
    st.sampled_from([0, -1, 10**8, 2**62, 2**64, 2**64 + 1, 1.5, "2", None, np.int64(3), np.uint64(2), np.array(2)]),
)
NUM_THREADS = st.one_of(
    st.integers(0, 3),
    st.sampled_from([-1, 257, 10**6, 2**64, 1.5, "1", None, np.int64(1)]),
)
AUTORESET = st.sampled_from(["next_step", "disabled", "x", "", None, 1, "NEXT_STEP"])


@fuzz(300)
@given(
    st.sampled_from(["paper_fig1_v0", "random_n4_v0"]),
    NUM_ENVS,
    NUM_THREADS,
    AUTORESET,
    options(),
    SEEDS,
)
def test_batch_env_settings_are_accepted_or_name_the_setting(name, num_envs, num_threads, autoreset, opts, seed):
    EXAMPLES["test_batch_env_settings_are_accepted_or_name_the_setting"] += 1
    typed = any(isinstance(x, (str, float, list, np.ndarray)) or x is None for x in (num_envs, num_threads))
    typed = typed or not isinstance(autoreset, str)
    names = (*opts, "options", "num_envs", "num_threads", "autoreset")
    ok, env = attempt(
        lambda: fg.BatchEnv(name, num_envs=num_envs, num_threads=num_threads, autoreset=autoreset, **opts),
        type_ok=typed,
        names=names,
    )
    event("built" if ok else type(env).__name__)
    if not ok:
        return

    def run():
        seed_typed = seed is None or isinstance(seed, (str, float, list, np.ndarray))
        reset, out = attempt(lambda: env.reset(seed=seed), type_ok=seed_typed, names=("seed",), site="batch-seed")
        if reset:
            finite(out, "reset")
        b, k = env.num_envs, len(env.agents)
        rng = np.random.default_rng(0)
        for _ in range(2):
            stepped, out = attempt(lambda: env.step(rng.uniform(-1, 1, (b, k, 2))))
            if not stepped:
                assert isinstance(out, PreconditionError) and autoreset == "disabled", out
                env.reset(mask=out_mask(env))
                continue
            finite(out, "step")

    tolerate_overflow(opts, run)


def out_mask(env) -> np.ndarray:
    return np.asarray(env.outputs["terminated"]) | np.asarray(env.outputs["truncated"])


@st.composite
def action_dicts(draw, agents):
    """Actions for some agents (most often all), of any value, shape, dtype or container; now and
    then an extra key, or one value of the wrong Python type (``typed``)."""
    acts = {}
    typed = False
    for a in agents:
        if draw(st.integers(0, 19)) == 0:
            continue  # missing
        if draw(st.integers(0, 11)) == 0:
            acts[a] = draw(BAD_TYPED_ACTION)
            typed = True
        else:
            acts[a] = draw(ACTION)
    if draw(st.integers(0, 15)) == 0:
        acts[draw(st.sampled_from(["agent_9", "bogus", 0, "agent_-1"]))] = np.zeros(2)
    if draw(st.integers(0, 15)) == 0:  # not a dict at all
        return draw(st.sampled_from([list(acts.values()), None, 5, "x", np.zeros((len(agents), 2)), ()])), True
    return acts, typed


@fuzz(500)
@given(st.sampled_from(["paper_fig1_v0", "paper_fig2_v0", "random_n4_v0"]), st.data())
def test_parallel_env_actions_step_finitely_or_name_the_agent(name, data):
    EXAMPLES["test_parallel_env_actions_step_finitely_or_name_the_agent"] += 1
    env = fg.parallel_env(name, max_cycles=4)
    env.reset(seed=0)
    for _ in range(3):
        if not env.agents:
            break
        acts, typed = data.draw(action_dicts(env.agents))
        ok, out = attempt(lambda acts=acts: env.step(acts), type_ok=typed, site="pe-step")
        event("stepped" if ok else type(out).__name__)
        if ok:
            finite((*out, env.state()), "step")
        else:
            assert isinstance(out, (ActionError, TypeError)) or known_error(out, "pe-step"), out


BATCH_ACTIONS = st.one_of(
    st.just("good"),
    st.just("good"),
    st.sampled_from(["nan", "inf", "huge", "list", "float32", "int", "bool", "fortran", "strided", "object"]),
    st.sampled_from(["short", "long", "flat", "4d", "scalar", "empty"]),
    st.sampled_from(["str", "none", "complex", "strings", "dict"]),
)


def batch_actions(kind: str, b: int, k: int):
    """An action array of the given kind for B envs of k agents; whether its Python type is wrong."""
    a = np.random.default_rng(1).uniform(-1, 1, (b, k, 2))
    table = {
        "good": a,
        "nan": np.where(a > 0.9, np.nan, a),
        "inf": np.where(a > 0.9, np.inf, a),
        "huge": a * 1e308,
        "list": a.tolist(),
        "float32": a.astype(np.float32),
        "int": np.zeros((b, k, 2), np.int64),
        "bool": np.ones((b, k, 2), bool),
        "fortran": np.asfortranarray(a),
        "strided": np.repeat(a, 2, axis=2)[:, :, ::2],
        "object": a.astype(object),
        "short": a[:, :, :1],
        "long": np.zeros((b + 1, k, 2)),
        "flat": a.reshape(-1),
        "4d": a[..., None],
        "scalar": 0.5,
        "empty": np.zeros((0, k, 2)),
        "str": "x",
        "none": None,
        "complex": a.astype(complex),
        "strings": a.astype(str),
        "dict": {"agent_0": a},
    }
    return table[kind], kind in ("str", "none", "complex", "strings", "dict")


@fuzz(300)
@given(
    st.sampled_from(["paper_fig1_v0", "random_n4_v0"]),
    st.integers(1, 9),
    st.lists(BATCH_ACTIONS, min_size=1, max_size=3),
)
def test_batch_env_actions_step_finitely_or_name_the_actions(name, b, kinds):
    EXAMPLES["test_batch_env_actions_step_finitely_or_name_the_actions"] += 1
    env = fg.BatchEnv(name, num_envs=b, num_threads=1 + b % 2, max_cycles=3)
    env.reset(seed=0)
    for kind in kinds:
        acts, typed = batch_actions(kind, b, len(env.agents))
        ok, out = attempt(lambda acts=acts: env.step(acts), type_ok=typed)
        event(f"{kind}: {'stepped' if ok else type(out).__name__}")
        if ok:
            finite(out, "step")
        else:
            assert isinstance(out, (ActionError, TypeError)) or known_error(out, "batch-step"), out


@fuzz(150)
@given(st.sampled_from(["good", "nan", "short", "long", "list", "str", "none", "complex"]), st.integers(1, 3))
def test_single_and_vector_env_actions_step_finitely_or_name_the_actions(kind, b):
    EXAMPLES["test_single_and_vector_env_actions_step_finitely_or_name_the_actions"] += 1
    single = fg.make_single("paper_fig1_v0", max_cycles=3)
    obs, info = single.reset(seed=0)
    finite((obs, info), "reset")
    acts, typed = batch_actions(kind, 1, 3)
    acts = np.asarray(acts).reshape(-1) if isinstance(acts, np.ndarray) and acts.dtype.kind in "fcib" else acts
    ok, out = attempt(lambda: single.step(acts), type_ok=typed, site="single")
    if ok:
        finite(out, "single step")
    vec = fg.FormationVectorEnv(b, "paper_fig1_v0", max_cycles=3)
    obs, info = vec.reset(seed=0)
    finite((obs, info), "vector reset")
    acts, typed = batch_actions(kind, b, 3)
    acts = np.asarray(acts).reshape(b, -1) if isinstance(acts, np.ndarray) and acts.size == b * 6 else acts
    ok, out = attempt(lambda: vec.step(acts), type_ok=typed)
    if ok:
        finite(out, "vector step")


INDICES = st.one_of(
    st.integers(-4, 6),
    st.sampled_from([2**63, 2**64, -(2**64), 1.5, "0", None, np.int64(1), np.uint64(2), np.array(1), [0], True]),
)


@fuzz(100)
@given(INDICES)
def test_batch_env_accessors_take_an_env_index_or_name_it(b):
    EXAMPLES["test_batch_env_accessors_take_an_env_index_or_name_it"] += 1
    env = fg.BatchEnv("paper_fig1_v0", num_envs=3)
    typed = not isinstance(b, (int, np.integer)) and not (isinstance(b, np.ndarray) and b.ndim == 0)
    for call in (env.positions, env.scenario_of):
        ok, out = attempt(lambda call=call: call(b), type_ok=typed, names=("b",), site="batch-index")
        event(f"{call.__name__}: {'ok' if ok else type(out).__name__}")
        if ok and call is env.positions:
            finite(out, "positions")


MASKS = st.sampled_from([None, "all", "ones", "ints", "short", "str", 5, "nan", "2d"])


@fuzz(60)
@given(st.integers(1, 5), MASKS)
def test_batch_env_reset_masks_are_accepted_or_name_the_mask(b, kind):
    EXAMPLES["test_batch_env_reset_masks_are_accepted_or_name_the_mask"] += 1
    env = fg.BatchEnv("paper_fig1_v0", num_envs=b, max_cycles=3)
    env.reset(seed=0)
    mask = {
        "all": [True] * b,
        "ones": np.ones(b, bool),
        "ints": [1, 0] * b,
        "short": [True] * (b + 1),
        "str": "ab",
        "nan": np.full(b, np.nan),
        "2d": np.ones((1, b), bool),
    }.get(kind, kind)
    typed = isinstance(mask, (str, int))
    ok, out = attempt(lambda: env.reset(mask=mask), type_ok=typed, names=("mask",))
    if ok:
        finite(out, "reset(mask)")


def test_two_threads_sharing_one_env_wait_for_each_other():
    """Concurrent calls on one env are serialised (never 'Already borrowed')."""
    import threading

    envs = [fg.BatchEnv("paper_fig1_v0", num_envs=16, max_cycles=50), fg.parallel_env("paper_fig1_v0", max_cycles=50)]
    for env in envs:
        env.reset(seed=0)
        errors = []

        def work(env=env, errors=errors):
            rng = np.random.default_rng(threading.get_ident() % 2**32)
            for _ in range(100):
                try:
                    if isinstance(env, fg.BatchEnv):
                        out = env.step(rng.uniform(-1, 1, (16, 3, 2)))
                    else:
                        if not env.agents:
                            env.reset()
                        out = env.step({a: rng.uniform(-1, 1, 2) for a in env.possible_agents})
                    assert non_finite(out[:2]) is None
                except (PreconditionError, ActionError) as exc:
                    check_error(exc)  # the other thread ended or reset the episode in between
                except Exception as exc:  # noqa: BLE001 (collected, asserted below)
                    errors.append(exc)

        threads = [threading.Thread(target=work) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors, [f"{type(x).__name__}: {x}" for x in errors[:3]]


CLI_FLAGS = {
    "bench": [
        ("--episodes", ["1", "2", "0", "-1", "x", "1.5", ""]),
        ("--seed", ["0", "7", "-5", "18446744073709551615", "18446744073709551616", "1e3"]),
        ("--workers", ["0", "1", "2", "-1", "257", "100000", "x"]),
        ("--controllers", ["paper", "zero,paper", "bogus", "", "py:nomod:f", "paper,paper", "policy:/nonexistent"]),
        ("--trajectories", ["0", "2", "-1", "x"]),
        ("--backend", ["local", "x"]),
        ("--resume", None),
        ("--bogus", None),
    ],
    "run": [("--integrator", ["rk4", "dopri5", "x", ""]), ("--bogus", None)],
    "list": [("--bogus", None)],
}
CLI_TARGETS = {
    "bench": [
        "random_sparse_v0",
        "random_n4_v0",
        "paper_fig1_v0",
        "nonexistent_v0",
        "",
        "/etc/passwd",
        "/nonexistent.json",
    ],
    "run": ["paper_fig1_v0", "random_sparse_v0", "nonexistent_v0", "", "/etc/passwd"],
    "list": [],
}


@st.composite
def cli_argv(draw, out: str):
    cmd = draw(st.sampled_from(sorted(CLI_FLAGS)))
    argv = [cmd]
    if CLI_TARGETS[cmd]:
        argv += draw(st.lists(st.sampled_from(CLI_TARGETS[cmd]), min_size=0 if cmd == "run" else 1, max_size=2))
    for flag, values in draw(st.lists(st.sampled_from(CLI_FLAGS[cmd]), max_size=3, unique_by=lambda f: f[0])):
        argv += [flag] if values is None else [flag, draw(st.sampled_from(values))]
    if cmd == "bench" and "--episodes" not in argv:
        argv += ["--episodes", "1"]
    if cmd != "list":
        argv += ["--out", out, "--no-plot", "--quiet"]
    return argv


# A whole bench of 1-2 layouts x the reference controllers per example: 2 s is too tight on a
# loaded 2-core machine.
@fuzz(40, deadline_ms=15000)
@given(st.data())
def test_cli_runs_or_fails_with_one_line_and_an_exit_code(data):
    """Every CLI failure is one line on stderr and a non-zero exit, never a traceback."""
    import contextlib
    import io
    import tempfile

    from formation_gym import cli

    EXAMPLES["test_cli_runs_or_fails_with_one_line_and_an_exit_code"] += 1
    with tempfile.TemporaryDirectory() as tmp:
        argv = data.draw(cli_argv(os.path.join(tmp, "out")))
        err, out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = cli.main(argv)
    lines = err.getvalue().strip().splitlines()
    event(f"{argv[0]}: exit {code}")
    assert code in (0, 1, 2), (argv, code, lines)
    if code:
        assert len(lines) == 1 and lines[0].startswith("formation-gym"), (argv, lines)
        assert "internal error" not in lines[0] and "Traceback" not in lines[0], (argv, lines)
        # A policy module's or checkpoint's own exception is named (it is the user's code or file).
        leak = INTERNALS.search(re.sub(r"\b[A-Za-z]+Error\b", "", lines[0]))
        assert leak is None, (argv, lines)


# -- bugs the targets above found: regression tests once fixed, strict xfail while open -------

FIG1 = SCENARIOS["paper_fig1_v0"]


def with_value(doc: dict, path: tuple, value) -> dict:
    doc = copy.deepcopy(doc)
    get(doc, path[:-1])[path[-1]] = value
    return doc


@pytest.mark.parametrize(
    "value",
    [
        pytest.param("x", id="str"),
        pytest.param({"a": 1}, id="dict"),
        pytest.param(np.array([1 + 1j, 0]), id="complex"),
        pytest.param("batch-str", id="batch-str"),
        pytest.param("batch-complex", id="batch-complex"),
    ],
)
def test_an_action_of_the_wrong_type_is_an_action_error_naming_the_agent(value):
    if isinstance(value, str) and value.startswith("batch"):
        env = fg.BatchEnv("paper_fig1_v0", num_envs=2)
        acts = "x" if value == "batch-str" else np.zeros((2, 3, 2), complex)
        with pytest.raises((ActionError, TypeError)) as e:
            env.step(acts)
        assert str(e.value).startswith("actions: "), e.value
        return
    env = fg.parallel_env("paper_fig1_v0")
    env.reset(seed=0)
    with pytest.raises((ActionError, TypeError)) as e:
        env.step({"agent_0": value, "agent_1": np.zeros(2), "agent_2": np.zeros(2)})
    assert str(e.value).startswith("agent_0: "), e.value


def test_a_zero_dimensional_integer_array_is_a_seed():
    env = fg.BatchEnv("paper_fig1_v0", num_envs=2, reset_noise=0.1)
    a, _ = env.reset(seed=np.array(3))
    a = a.copy()
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "call",
    [
        pytest.param(lambda: fg.sample_scenario("random_sparse_v0", None), id="sample-None"),
        pytest.param(lambda: fg.sample_scenario("random_sparse_v0", math.nan), id="sample-nan"),
        pytest.param(lambda: fg.sample_scenario("random_sparse_v0", 1.5), id="sample-1.5"),
        pytest.param(lambda: fg.sample_scenario("random_sparse_v0", [0, 1]), id="sample-list"),
        pytest.param(lambda: fg.BatchEnv("paper_fig1_v0", num_envs=2).reset(seed=1.5), id="batch-1.5"),
        pytest.param(lambda: fg.BatchEnv("paper_fig1_v0", num_envs=2).reset(seed="3"), id="batch-str"),
    ],
)
def test_a_seed_of_the_wrong_type_is_an_error_naming_the_seed(call):
    with pytest.raises((OptionsError, TypeError)) as e:
        call()
    assert str(e.value).startswith("seed: ") and "must be an integer" in str(e.value), e.value


@pytest.mark.parametrize("autoreset", [None, 1])
def test_batch_env_settings_of_the_wrong_type_name_the_setting(autoreset):
    with pytest.raises((OptionsError, TypeError), match=r"^autoreset: "):
        fg.BatchEnv("paper_fig1_v0", num_envs=2, autoreset=autoreset)


def test_vector_env_actions_of_the_wrong_size_are_action_errors():
    env = fg.FormationVectorEnv(2, "paper_fig1_v0")
    env.reset(seed=0)
    with pytest.raises(ActionError, match=r"^actions: "):
        env.step(np.zeros(3))


@pytest.mark.parametrize("load", [fg.load_scenario, fg.load_family])
def test_a_document_of_the_wrong_type_names_the_argument(load):
    with pytest.raises((TypeError, ScenarioError)) as e:
        load(0)
    assert re.match(r"^(scenario|family|path_or_name): ", str(e.value)), e.value


@pytest.mark.parametrize(
    "scenario, options",
    [
        pytest.param(with_value(FIG1, ("agents", 0, "position", 0), 1e200), {}, id="position=1e200"),
        pytest.param(with_value(FIG1, ("obstacles", 0, "center", 1), 1e200), {}, id="center=1e200"),
        pytest.param(with_value(FIG1, ("goal", 0), 1e200), {}, id="goal=1e200"),
        pytest.param(with_value(FIG1, ("gains", "c_p"), 1e308), {}, id="c_p=1e308"),
        pytest.param(with_value(FIG1, ("reward", "centroid"), 1e308), {}, id="reward.centroid=1e308"),
        pytest.param(FIG1, {"u_max": 1e-320}, id="u_max=1e-320"),
        pytest.param(FIG1, {"u_max": 1e200}, id="u_max=1e200"),
        pytest.param(FIG1, {"reset_noise": 1e200}, id="reset_noise=1e200"),
    ],
)
def test_huge_coordinates_and_tiny_u_max_give_finite_outputs(scenario, options):
    try:
        env = fg.parallel_env(scenario, **options)
    except (ScenarioError, OptionsError) as e:
        check_error(e)
        return
    step_finitely(env, 3)


def run_python(code: str, timeout: float, memory_gb: float = 8) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter with its address space capped (an abort or a hang there
    cannot take the test run down)."""
    import resource

    def cap():
        limit = int(memory_gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=cap,  # noqa: PLW1509 (no threads are started before the fork here)
    )


def test_a_family_with_a_huge_max_draws_or_many_robots_fails_in_bounded_time():
    code = """
        import json, formation_gym as fg
        from formation_gym import _core
        fam = json.loads(_core.Family.builtin("random_sparse_v0").to_json())
        fam["max_draws"] = 2**32 - 1
        fam["obstacles"]["radius"] = [30, 40]
        try:
            fg.sample_scenario(fg.load_family(fam), 0)
        except fg.ScenarioError as e:
            print(e)
        """
    r = run_python(code, timeout=20)
    assert r.returncode == 0, r.stderr


def test_a_batch_whose_outputs_cannot_be_allocated_is_a_limit_error_not_an_abort():
    code = """
        import json, formation_gym as fg
        from formation_gym import _core
        fam = json.loads(_core.Family.builtin("random_sparse_v0").to_json())
        fam["agents"] = 1000
        fam["graph"]["kinds"] = ["complete"]
        sc = fg.sample_scenario(fg.load_family(fam), 0)
        try:
            fg.BatchEnv(sc, num_envs=4000, num_threads=1)
        except fg.LimitError as e:
            print(e)
        else:
            raise SystemExit("accepted")
        """
    r = run_python(code, timeout=60)
    assert r.returncode == 0, (r.returncode, r.stderr[-500:])


@pytest.mark.parametrize(
    "call",
    [
        pytest.param(lambda: fg.load_scenario(with_value(FIG1, ("name",), 0)), id="name=0"),
        pytest.param(lambda: fg.load_scenario(with_value(FIG1, ("gains",), None)), id="gains=None"),
        pytest.param(lambda: fg.load_scenario(with_value(FIG1, ("graph", "edges", 0, 0), -1)), id="edge=-1"),
        pytest.param(lambda: fg.parallel_env(controlled=0), id="controlled=0"),
        pytest.param(lambda: fg.parallel_env(k_obstacles=-1), id="k_obstacles=-1"),
        pytest.param(lambda: fg.parallel_env(max_cycles=2**64), id="max_cycles=2**64"),
        pytest.param(lambda: fg.parallel_env(u_max="1"), id="u_max='1'"),
        pytest.param(lambda: fg.parallel_env(action_repeat=None), id="action_repeat=None"),
    ],
)
def test_binding_messages_have_no_python_internals(call):
    with pytest.raises((ScenarioError, OptionsError)) as e:
        call()
    check_error(e.value)


def test_a_family_dict_with_a_value_json_cannot_hold_is_a_scenario_error():
    fam = FAMILIES["random_sparse_v0"]
    with pytest.raises(ScenarioError, match=r"^family: "):
        fg.load_family(with_value(fam, ("family",), b"x"))
    with pytest.raises(ScenarioError, match=r"^r_safe: "):
        fg.load_family(with_value(fam, ("r_safe",), math.nan))


@pytest.mark.parametrize(
    "method, b",
    [("scenario_of", -1), ("scenario_of", 2**64), ("scenario_of", 1.5), ("positions", 1.5), ("positions", "0")],
)
def test_an_env_index_of_the_wrong_type_or_range_is_an_options_error_naming_b(method, b):
    env = fg.BatchEnv("paper_fig1_v0", num_envs=3)
    with pytest.raises((OptionsError, TypeError), match=r"^b: "):
        getattr(env, method)(b)


@pytest.mark.parametrize("controller", [None, 1])
def test_a_controller_of_the_wrong_type_names_the_setting(controller):
    with pytest.raises((OptionsError, TypeError), match=r"^controller: "):
        fg.simulate("paper_fig1_v0", controller=controller, sim={"t_final": 0.05})


@pytest.mark.parametrize("actions", [[np.zeros(2)] * 3, None, 5, "x"], ids=["list", "None", "int", "str"])
def test_actions_that_are_not_a_dict_are_an_action_error(actions):
    env = fg.parallel_env("paper_fig1_v0")
    env.reset(seed=0)
    with pytest.raises((ActionError, TypeError), match=r"^actions: "):
        env.step(actions)


@pytest.mark.parametrize(
    "action", [None, "x", np.zeros(7), np.zeros(6, complex)], ids=["None", "str", "size-7", "complex"]
)
def test_single_env_actions_of_the_wrong_type_or_size_are_action_errors(action):
    env = fg.make_single("paper_fig1_v0")
    env.reset(seed=0)
    with pytest.raises((ActionError, TypeError), match=r"^action"):
        env.step(action)


def test_an_unknown_render_mode_is_an_options_error():
    with pytest.raises(OptionsError, match=r"^render_mode: "):
        fg.parallel_env(render_mode="x")


def test_a_family_loaded_as_a_scenario_names_the_python_call_not_a_rust_path():
    with pytest.raises(ScenarioError) as e:
        fg.load_scenario("random_sparse_v0")
    check_error(e.value)
    assert "::" not in str(e.value), e.value


def test_a_bench_of_10_to_the_12_episodes_is_refused_before_it_allocates(tmp_path):
    code = f"""
        import sys
        from formation_gym import cli
        sys.exit(cli.main(["bench", "random_sparse_v0", "--episodes", str(10**12), "--out", {str(tmp_path / "o")!r},
                           "--no-plot", "--quiet"]))
        """
    r = run_python(code, timeout=10, memory_gb=2)
    assert r.returncode == 2 and "episodes" in r.stderr, (r.returncode, r.stderr[-300:])


def test_default_options_build_an_env_on_any_valid_scenario():
    doc = with_value(with_value(FIG1, ("sim", "dt"), 0.1), ("sim", "t_final"), 30.0)
    fg.load_scenario(doc)  # valid
    step_finitely(fg.parallel_env(doc), 2)


@pytest.mark.slow
def test_the_quick_reliability_run_passes(tmp_path):
    """``benchmarks/reliability.py --quick``: fuzz, soak, cycles, adversarial policy, bench resume."""
    script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", "reliability.py")
    out = tmp_path / "reliability.json"
    r = subprocess.run(
        [sys.executable, script, "--quick", "--out", str(out)], capture_output=True, text=True, timeout=1800
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert json.loads(out.read_text())["ok"]
