"""Loading scenarios: by name (the built-in ``envs/`` files), by path, or from a dict.

Parsing and validation happen in the Rust core only; this module finds the text and merges
keyword overrides into the scenario's dict.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from typing import Any, Union

from formation_gym import _core
from formation_gym._core import Family, Scenario
from formation_gym.errors import ScenarioError

ScenarioLike = Union[str, "os.PathLike[str]", Mapping[str, Any], Scenario]

__all__ = [
    "Family",
    "Scenario",
    "load_scenario",
    "load_family",
    "sample_scenario",
    "builtin_names",
    "family_names",
    "resolve",
]


def builtin_names() -> list[str]:
    """Names of the scenarios shipped in ``envs/`` (families excluded)."""
    return list(_core.builtin_names())


def family_names() -> list[str]:
    """Names of the scenario families shipped in ``envs/``."""
    return list(_core.family_names())


def load_family(path_or_name: str | os.PathLike[str] | Mapping[str, Any] | Family) -> Family:
    """Load and validate a scenario family (a built-in name such as ``"random_sparse_v0"``, a
    path to a family JSON file, or the family spec as a dict).

    Raises:
        ScenarioError: the family spec is invalid; the message names the field and the value.
    """
    if isinstance(path_or_name, Family):
        return path_or_name
    if isinstance(path_or_name, Mapping):
        import json

        doc = plain(path_or_name)
        bad = _first_non_json(doc, "")
        if bad is not None:
            raise ScenarioError(f"{bad[0] or 'family'}: {bad[1]}")
        return Family.from_json(json.dumps(doc))
    path = _fspath(path_or_name, "family")
    if os.path.isfile(path):
        return _from_file(path, Family.from_json)
    return Family.builtin(path)


def _first_non_json(obj: Any, path: str) -> tuple[str, str] | None:
    """The path and the reason of the first value JSON cannot hold (NaN, inf, bytes, ...)."""
    import math

    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, str):
                return path, f"keys must be strings, got {k!r:.40}"
            r = _first_non_json(v, f"{path}.{k}" if path else k)
            if r is not None:
                return r
        return None
    if isinstance(obj, list):
        for i, v in enumerate(obj):
            r = _first_non_json(v, f"{path}[{i}]")
            if r is not None:
                return r
        return None
    if isinstance(obj, float) and not math.isfinite(obj):
        return path, f"must be a finite number, got {obj}"
    if obj is None or isinstance(obj, (str, int, float)):
        return None
    return path, f"expected a number, a string, a list or an object, got {type(obj).__name__}"


def _fspath(obj: Any, what: str) -> str:
    if not isinstance(obj, (str, os.PathLike)):
        raise TypeError(f"{what}: expected a name, a path, a dict or a {what.capitalize()}, got {type(obj).__name__}")
    return os.fspath(obj)


def plain(obj: Any) -> Any:
    """``obj`` with NumPy arrays and scalars turned into lists and Python numbers (the core
    reads plain dicts, lists and numbers)."""
    import numpy as np

    if isinstance(obj, Mapping):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _from_file(path: str, parse: Any) -> Any:
    """Reads and parses a file; every error names the file."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{path}: cannot read the file: {e}") from None
    try:
        return parse(text)
    except ScenarioError as e:
        raise ScenarioError(f"{path}: {e}") from None


def load_source(obj: ScenarioLike | Family) -> Scenario | Family:
    """What an env runs on: a ``Family`` (given, a built-in family name or a family file:
    the env then draws a new layout at every reset) or a ``Scenario`` (``load_scenario``)."""
    if isinstance(obj, (Family, Scenario)):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        path = os.fspath(obj)
        if os.path.isfile(path):
            return _from_file(path, lambda t: Family.from_json(t) if _is_family_text(t) else Scenario.from_json(t))
        if _core.is_family(path):
            return Family.builtin(path)
    if isinstance(obj, Mapping) and "family" in obj:
        return load_family(obj)  # a family spec as a dict (e.g. json.loads(family.to_json()))
    return load_scenario(obj)


def sample_scenario(family: str | os.PathLike[str] | Family, seed: int) -> Scenario:
    """The scenario of ``seed`` in a family: the same on every machine and in every face.

    Raises:
        ScenarioError: the family spec is invalid, or no valid layout was found within its
            ``max_draws`` draws (the message counts the reasons).

    Example:
        >>> import formation_gym
        >>> sc = formation_gym.sample_scenario("random_sparse_v0", seed=3)
        >>> sc.name
        'random_sparse_v0_seed3'
        >>> sc.to_json() == formation_gym.sample_scenario("random_sparse_v0", seed=3).to_json()
        True
    """
    import numpy as np

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        from formation_gym.errors import OptionsError

        raise OptionsError(f"seed: must be an integer in [0, 2**64), got {seed!r:.60}")
    scenario, _draws = load_family(family).sample(int(seed))
    return scenario


def load_scenario(path_or_name: ScenarioLike) -> Scenario:
    """Load and validate a scenario.

    Args:
        path_or_name: a path to a JSON file, the name of a built-in scenario (``"paper_fig1_v0"``,
            with or without ``.json``), a dict with the file's structure, or a ``Scenario``.

    Returns:
        The validated ``Scenario``.

    Raises:
        ScenarioError: the text or a value is invalid; the message names the field and the value.

    Example:
        >>> import formation_gym
        >>> sc = formation_gym.load_scenario("paper_fig1_v0")
        >>> sc.num_agents
        3
    """
    if isinstance(path_or_name, Scenario):
        return path_or_name
    if isinstance(path_or_name, Mapping):
        return Scenario.from_dict(plain(path_or_name))
    path = _fspath(path_or_name, "scenario")
    if os.path.isfile(path):

        def parse(text: str) -> Scenario:
            if '"family"' in text and _is_family_text(text):
                raise ScenarioError(f"is a scenario family; draw a scenario with sample_scenario({path!r}, seed)")
            return Scenario.from_json(text)

        return _from_file(path, parse)
    return Scenario.builtin(path)


def _is_family_text(text: str) -> bool:
    import json

    try:
        return "family" in json.loads(text)
    except ValueError:
        return False


def _merge(base: dict, overrides: Mapping[str, Any]) -> dict:
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def resolve(scenario: ScenarioLike, **overrides: Any) -> Scenario:
    """``load_scenario`` plus overrides merged into the dict (nested dicts merge key by key).

    Example:
        >>> import formation_gym
        >>> sc = formation_gym.scenarios.resolve("paper_fig1_v0", sim={"dt": 0.005})
        >>> sc.to_dict()["sim"]["dt"]
        0.005
    """
    sc = load_scenario(scenario)
    if not overrides:
        return sc
    return Scenario.from_dict(_merge(sc.to_dict(), overrides))
