"""The committed training results reproduce (tests/test_train_results.py).

The committed checkpoints under benchmarks/results/train/ run in NumPy (no torch needed);
rerunning the bench on the held-out layouts gives the committed success rates within 0.01
(slow: 200 episodes per checkpoint). A fast test runs each committed checkpoint on 2 layouts.
"""

from __future__ import annotations

import json
import os

import pytest

from formation_gym import bench

RESULTS = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "results", "train")


def _checkpoints() -> list[str]:
    if not os.path.isdir(RESULTS):
        return []
    return sorted(
        os.path.join(RESULTS, d, "checkpoint")
        for d in os.listdir(RESULTS)
        if os.path.isfile(os.path.join(RESULTS, d, "checkpoint", "policy.npz"))
    )


def _committed_summary() -> dict[str, dict]:
    with open(os.path.join(RESULTS, "heldout", "summary.json"), encoding="utf-8") as f:
        return {s["controller"]: s for s in json.load(f)}


@pytest.mark.parametrize("path", _checkpoints() or [pytest.param(None, marks=pytest.mark.skip("no results yet"))])
def test_committed_checkpoint_runs_in_the_bench(path):
    c = bench.parse_controller(f"policy:{path}")
    res = bench.run(["random_n4_v0"], [c], episodes=2, seed=1_000_000, workers=1, progress=False)
    assert [r["collisions"] for r in res.rows] == [0, 0]


@pytest.mark.slow
@pytest.mark.parametrize("path", _checkpoints() or [pytest.param(None, marks=pytest.mark.skip("no results yet"))])
def test_committed_checkpoint_reproduces_its_heldout_row(path):
    c = bench.parse_controller(f"policy:{path}")
    want = _committed_summary()[c.name]
    n = want["episodes"]
    res = bench.run(["random_n4_v0"], [c], episodes=n, seed=1_000_000, progress=False)
    got = res.summary()[0]
    assert abs(got["success_rate"][0] - want["success_rate"][0]) <= 0.01
    assert got["collision_rate"][0] == 0
