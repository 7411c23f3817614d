"""The examples in the docstrings of the installed package run and print what they show.

Runs ``doctest`` on every module of the *installed* ``formation_gym`` (found with ``pkgutil``),
not on ``python/``: in CI the package is installed into site-packages, and ``python/`` has no
compiled ``_core`` there, so ``pytest --doctest-modules python`` could not import it.
"""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import formation_gym

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
MODULES = sorted(
    ["formation_gym"] + [m.name for m in pkgutil.walk_packages(formation_gym.__path__, prefix="formation_gym.")]
)
# The public entry points promise a runnable example (STYLE.md); these modules define them.
MODULES_WITH_EXAMPLES = [
    "formation_gym.batch",
    "formation_gym.envs.formation_v0",
    "formation_gym.scenarios",
    "formation_gym.sim",
    "formation_gym.single",
]
# Fewer than this many examples in the whole package means the finder does not see them, not
# that the package lost its examples.
MIN_EXAMPLES = 30


def run_doctests(name: str) -> tuple[int, int, str]:
    """(failed, attempted, report) of the docstring examples of module ``name``."""
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    report: list[str] = []
    for test in finder.find(module, name):
        runner.run(test, out=report.append)
    return runner.failures, runner.tries, "".join(report)


@pytest.fixture(scope="module")
def results() -> dict[str, tuple[int, int, str]]:
    return {}


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name, results, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # an example that writes files writes them here
    failed, attempted, report = run_doctests(name)
    results[name] = (failed, attempted, report)
    assert failed == 0, f"{failed} of {attempted} docstring examples of {name} failed:\n{report}"


def test_the_doctests_are_not_vacuous(results):
    counts = {name: results[name][1] if name in results else run_doctests(name)[1] for name in MODULES}
    missing = [name for name in MODULES_WITH_EXAMPLES if counts.get(name, 0) == 0]
    assert not missing, f"no docstring example found in {missing}; examples per module: {counts}"
    total = sum(counts.values())
    assert total >= MIN_EXAMPLES, f"only {total} docstring examples found (expected >= {MIN_EXAMPLES}): {counts}"
