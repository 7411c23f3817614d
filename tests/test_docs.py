"""The docs say what the code does: the generated reference pages are what docs/gen.py writes
from the core now, the result tables are what the benchmark scripts write from the committed
result files, every built-in scenario and family has its picture, the README stays short, and
no narrative of past development is left in the tree."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")


def _load(path: str, name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _read(*parts: str) -> str:
    with open(os.path.join(ROOT, *parts), encoding="utf-8") as f:
        return f.read()


def _between(text: str, name: str) -> str:
    m = re.search(rf"<!-- {name}:start -->\n(.*?)\n<!-- {name}:end -->", text, re.S)
    assert m, f"no {name} markers"
    return m.group(1)


@pytest.fixture(scope="module")
def gen():
    return _load("docs/gen.py", "docs_gen")


def test_generated_pages_are_what_gen_writes_now(gen):
    diffs = gen.differences(gen.render_all())
    assert not diffs, "\n\n".join(diffs) + "\n\nregenerate with: python docs/gen.py (and commit docs/generated/)"


def test_the_generator_sees_every_output_option_and_term_of_the_core(gen):
    import formation_gym._core as core

    env = core.Env(core.Scenario.builtin("paper_fig1_v0"))
    spec = env.spec()
    pages = gen.render_all()
    for o in spec["outputs"]:
        assert f"| `{o['name']}` |" in pages["outputs.md"], o["name"]
    for name in env.options():
        assert f"| `{name}` |" in pages["options.md"], name
    for term in spec["reward_terms"]:
        assert f"| `{term}` |" in pages["rewards.md"], term
    assert "(undocumented)" not in "".join(pages.values())


def test_every_built_in_scenario_and_family_has_a_section_and_a_picture(gen):
    import formation_gym as fg

    page = gen.render_all()["builtins.md"]
    for name in [*fg.builtin_names(), *fg.family_names()]:
        assert f"\n### {name}\n" in page, name
        picture = os.path.join(ROOT, "docs", "images", f"{name}.png")
        assert os.path.getsize(picture) > 1000, f"{picture}: missing; draw it with python docs/pictures.py"


def test_readme_is_at_most_300_lines():
    assert len(_read("README.md").splitlines()) <= 300


def test_result_tables_are_what_the_scripts_write_from_the_committed_results():
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    try:
        accuracy = _load("benchmarks/accuracy.py", "accuracy_script")
        throughput = _load("benchmarks/throughput.py", "throughput_script")
        reliability = _load("benchmarks/reliability.py", "reliability_script")
        thresholds = _load("benchmarks/safe_thresholds.py", "safe_thresholds_script")
        server = _load("benchmarks/server.py", "server_script")
        marl = _load("benchmarks/marl.py", "marl_script")
    finally:
        sys.path.remove(os.path.join(ROOT, "benchmarks"))
    from formation_gym.bench.episodes import checkpoint_controller
    from formation_gym.cli import readme_text
    from formation_gym.train import report

    readme = _read("README.md")
    with open(os.path.join(RESULTS, "accuracy.json"), encoding="utf-8") as f:
        acc = json.load(f)
    with open(os.path.join(RESULTS, "throughput.json"), encoding="utf-8") as f:
        thr = json.load(f)
    with open(os.path.join(RESULTS, "reliability.json"), encoding="utf-8") as f:
        rel = json.load(f)
    with open(os.path.join(RESULTS, "server.json"), encoding="utf-8") as f:
        srv = json.load(f)
    with open(os.path.join(RESULTS, "marl.json"), encoding="utf-8") as f:
        mrl = json.load(f)
    bench_dir = os.path.join(RESULTS, "bench_v0")
    with open(os.path.join(bench_dir, "config.json"), encoding="utf-8") as f:
        config = json.load(f)
    with open(os.path.join(bench_dir, "summary.json"), encoding="utf-8") as f:
        summary = json.load(f)
    train = os.path.join(RESULTS, "train")
    heldout = report.saved_summaries(train)
    runs = {}
    for d in report.runs_in(train):
        with open(os.path.join(d, "run.json"), encoding="utf-8") as f:
            runs[checkpoint_controller(os.path.join(d, "checkpoint")).name] = json.load(f)

    how = "rewrite with the script named beside the table (see docs/architecture.md)"
    assert _between(readme, "accuracy") == accuracy.table(acc), how
    assert _between(_read("docs", "accuracy.md"), "accuracy") == accuracy.table(acc), how
    assert _between(_read("docs", "accuracy.md"), "grazing") == accuracy.grazing_table(acc["grazing"]), how
    assert _between(_read("docs", "accuracy.md"), "sliding") == accuracy.sliding_table(acc["sliding"]), how
    assert _between(readme, "perf") == throughput.headline(thr), how
    assert _between(_read("docs", "performance.md"), "perf") == throughput.table(thr), how
    assert table_of(_between(_read("docs", "reliability.md"), "reliability")) == reliability.table(rel), how
    assert _between(_read("docs", "server.md"), "server") == server.table(srv), how
    assert _between(_read("docs", "performance.md"), "marl") == marl.table(mrl), how
    assert table_of(_between(readme, "bench")) == table_of(readme_text(config, summary, "benchmarks/results/bench_v0"))
    assert _between(readme, "train") == report.headline(heldout, runs), how
    safe = thresholds.table(thresholds.summarise(thresholds.read_rows(bench_dir)), bench_dir)
    assert _between(_read("docs", "controllers.md"), "thresholds") == safe, how


def table_of(text: str) -> str:
    """The Markdown table of a block (its caption may name the machine it was written on)."""
    return "\n".join(line for line in text.splitlines() if line.startswith("|"))


# Words that narrate history; a bracket in two of them, so that this line does not match itself.
HISTORY = r"session [0-9]|sessions [0-9]|issue [0-9]|as befor[e]|this (vm|machine)|other engine[e]r"


@pytest.mark.skipif(
    shutil.which("git") is None
    or not os.path.isdir(os.path.join(ROOT, ".git"))
    and not os.path.isfile(os.path.join(ROOT, ".git")),
    reason="not a git checkout",
)
def test_no_narrative_of_past_development_outside_the_changelog_and_dev():
    r = subprocess.run(
        [
            "git",
            "grep",
            "-n",
            "-i",
            "-E",
            HISTORY,
            "--",
            ".",
            ":!CHANGELOG.md",
            ":!dev",
            ":!Cargo.lock",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode in (0, 1), r.stderr
    assert r.stdout == "", "say what the code does, not how it came to be:\n" + r.stdout
