"""dev/rust_ab.py: its parsing of batchprof, its summary and its refusals; the whole A/B
(two release builds, a minute) is marked slow."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "dev"))
import rust_ab  # noqa: E402


def test_batchprof_result_line_parses_and_a_missing_one_is_quoted():
    line = "B 4096 threads 2: 1.151e7 agent-steps/s (260.7 ns/env-step) outputs hash 937637a59e403975\n"
    assert rust_ab.parse_batchprof(line) == {
        "agent_steps_s": 1.151e7,
        "ns_per_env_step": 260.7,
        "hash": "937637a59e403975",
    }
    with pytest.raises(ValueError, match="no result line: 'thread main panicked'"):
        rust_ab.parse_batchprof("thread main panicked")


def test_the_line_batchprof_prints_is_the_one_parsed():
    # The format the regex reads, from the harness's source (a drift would break the A/B).
    with open(os.path.join(ROOT, "dev", "rust", "src", "bin", "batchprof.rs"), encoding="utf-8") as f:
        src = f.read()
    assert '"B {b} threads {threads}: {:.3e} agent-steps/s ({:.1} ns/env-step) outputs hash {h:016x}"' in src


def test_summary_of_rounds():
    s = rust_ab.summarise([(1.0, 2.0), (3.0, 3.0), (2.0, 5.0)])
    assert s["median"] == (2.0, 3.0) and s["best"] == (3.0, 5.0)
    assert s["median_ratio"] == 1.5 and s["best_ratio"] == 5.0 / 3.0


def test_an_unknown_base_is_refused_before_anything_is_built():
    with pytest.raises(SystemExit, match="base: 'no-such-rev-0123' is not a commit"):
        rust_ab.main(["no-such-rev-0123"])


@pytest.mark.slow
def test_head_against_itself_is_the_same_bits(tmp_path):
    # Only meaningful on a clean tree: the working tree is HEAD's Rust sources.
    dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "rust"], capture_output=True, text=True)
    if dirty.stdout.strip():
        pytest.skip("the Rust sources differ from HEAD")
    r = subprocess.run(
        [sys.executable, os.path.join(ROOT, "dev", "rust_ab.py"), "HEAD", "--rounds", "2", "--steps", "50"]
        + ["--keep", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "bits: the same" in r.stdout
    assert "median" in r.stdout and "x), best" in r.stdout
