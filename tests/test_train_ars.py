"""formation-gym train --backend ars: augmented random search, NumPy only (no torch needed).

A short run through the CLI writes the run folder the PPO trainer writes (curve, checkpoints,
run.json), its checkpoint runs in the bench, and the same seed gives the same policy bit for
bit, on one thread and on all cores.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from formation_gym import bench, cli
from formation_gym.train import checkpoint
from formation_gym.train.ars import ARSConfig, episode_score, train_ars
from formation_gym.train.trainer import EVAL_SEED, HELDOUT_SEED

TINY = dict(family="random_n4_v0", steps=1_000_000, eval_every=500_000, eval_episodes=2, directions=2, top=1, layouts=3)


@pytest.fixture(scope="module")
def ars_run(tmp_path_factory):
    # One iteration of the default search (8 directions x 2 signs x 32 layouts).
    out = tmp_path_factory.mktemp("ars") / "run"
    argv = ["train", "random_n4_v0", "--backend", "ars", "--steps", "1", "--eval-episodes", "2", "--seed", "4"]
    argv += ["--quiet", "--out", str(out)]
    assert cli.main(argv) == 0
    return out


def test_an_ars_run_writes_the_trainers_files(ars_run):
    with open(ars_run / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and rows[-1]["iteration"] == "1" and float(rows[-1]["env_steps"]) > 1_000_000
    for key in ("eval_success", "eval_safe_success", "train_score", "step_norm"):
        assert math.isfinite(float(rows[-1][key])), key
    run = json.loads((ars_run / "run.json").read_text())
    assert run["config"]["algorithm"] == "ars" and run["env_options"]["mode"] == "saturate"
    assert run["env_options"]["cbf_margin"] == 0.3 and run["stats"]["collisions"] == 0
    assert run["eval_seeds"][0] == EVAL_SEED and run["heldout_seeds"][0] == HELDOUT_SEED
    assert run["eval_layouts_seen_in_training"] == 0 and run["best"]["env_steps"] > 0  # a searched policy
    pol = checkpoint.load(str(ars_run / "checkpoint"))
    assert pol.obs_dim == 31 and pol(np.zeros((4, 31))).shape == (4, 2)


def test_the_ars_checkpoint_runs_in_the_bench(ars_run):
    c = bench.parse_controller(f"policy:{ars_run}/checkpoint")
    res = bench.run(["random_n4_v0"], [c], episodes=2, seed=HELDOUT_SEED, workers=1, progress=False)
    assert [r["collisions"] for r in res.rows] == [0, 0] and all(r["min_clearance"] >= 0.3 - 1e-9 for r in res.rows)


def test_ars_is_reproducible_from_its_seed_on_any_thread_count(tmp_path):
    a = train_ars(ARSConfig(**TINY, seed=9, threads=1), str(tmp_path / "a"), progress=False)
    b = train_ars(ARSConfig(**TINY, seed=9, threads=0), str(tmp_path / "b"), progress=False)
    assert a["env_steps"] == b["env_steps"] and a["stats"] == b["stats"]
    for d in ("last", "checkpoint"):
        pa = np.load(tmp_path / "a" / d / "policy.npz")
        pb = np.load(tmp_path / "b" / d / "policy.npz")
        for k in pa.files:
            np.testing.assert_array_equal(pa[k], pb[k], err_msg=f"{d}/{k}")
    assert np.abs(np.load(tmp_path / "a" / "last" / "policy.npz")["action.weight"]).max() > 0  # it moved


def test_the_episode_score_orders_the_outcomes():
    limit = np.ones(4)
    s = episode_score(
        np.array([True, False, False, False]),
        np.array([True, True, False, False]),
        np.array([0.5, 0.5, 0.5, 3.0]),
        limit,
    )
    assert s[0] > s[1] > s[2] > s[3]
