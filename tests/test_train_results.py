"""The committed training results reproduce (tests/test_train_results.py).

The committed checkpoints under benchmarks/results/train/ run in NumPy (no torch needed), each
on the family it was trained on (its config's ``family``); rerunning the bench on the held-out
layouts gives the committed success and safe-success rates within 0.01 (slow: 200 episodes per
checkpoint). A fast test runs each committed checkpoint on 2 layouts.
"""

from __future__ import annotations

import json
import os

import pytest

from formation_gym import bench
from formation_gym.train import checkpoint

RESULTS = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "results", "train")


def _checkpoints() -> list[str]:
    if not os.path.isdir(RESULTS):
        return []
    return sorted(
        os.path.join(RESULTS, d, "checkpoint")
        for d in os.listdir(RESULTS)
        if os.path.isfile(os.path.join(RESULTS, d, "checkpoint", "policy.npz"))
    )


CHECKPOINTS = _checkpoints() or [pytest.param(None, marks=pytest.mark.skip("no results yet"))]


def _committed_summary(family: str) -> dict[str, dict]:
    with open(os.path.join(RESULTS, f"heldout_{family}", "summary.json"), encoding="utf-8") as f:
        return {s["controller"]: s for s in json.load(f)}


def test_the_committed_runs_cover_both_families():
    families = {checkpoint.load(p).family for p in _checkpoints()}
    assert {"random_n4_v0", "random_dense_v0"} <= families


@pytest.mark.parametrize("path", CHECKPOINTS)
def test_committed_checkpoint_runs_in_the_bench(path):
    c = bench.parse_controller(f"policy:{path}")
    family = checkpoint.load(path).family
    res = bench.run([family], [c], episodes=2, seed=1_000_000, workers=1, progress=False)
    assert [r["collisions"] for r in res.rows] == [0, 0]
    assert c.name in _committed_summary(family)


@pytest.mark.slow
@pytest.mark.parametrize("path", CHECKPOINTS)
def test_committed_checkpoint_reproduces_its_heldout_row(path):
    c = bench.parse_controller(f"policy:{path}")
    family = checkpoint.load(path).family
    want = _committed_summary(family)[c.name]
    res = bench.run([family], [c], episodes=want["episodes"], seed=1_000_000, progress=False)
    got = res.summary()[0]
    for key in ("success_rate", "safe_success_rate"):
        assert abs(got[key][0] - want[key][0]) <= 0.01, key
    assert got["collision_rate"][0] == 0
