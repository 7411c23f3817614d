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


def test_a_search_from_a_fixed_action_starts_from_that_rule(tmp_path):
    # Mode brace from (1, 0): every robot's formation term at full stiffness at iteration 0; the
    # curve's first point is that rule, the same as the rule run as a bench controller.
    cfg = ARSConfig(**TINY, seed=3, mode="brace", start=(1.0, 0.0))
    run = train_ars(cfg, str(tmp_path / "r"), progress=False)
    with open(tmp_path / "r" / "curve.csv", newline="") as f:
        first = next(csv.DictReader(f))
    assert first["iteration"] == "0" and run["config"]["start"] == (1.0, 0.0)

    def rule(obs):
        return np.tile([1.0, 0.0], (np.asarray(obs).shape[0], 1))

    opts = {k: v for k, v in cfg.env_options().items() if k not in ("mode", "shield")}
    c = bench.PolicyController("rule", rule, "cbf", "brace", opts)
    s = bench.run(["random_n4_v0"], [c], episodes=2, seed=EVAL_SEED, progress=False).summary()[0]
    assert float(first["eval_formation_error_peak"]) == pytest.approx(s["formation_error_peak"][0], rel=1e-12)
    with pytest.raises(ValueError, match=r"start: must be two numbers in \[-1, 1\], got \(2\.0, 0\.0\)"):
        train_ars(ARSConfig(**TINY, start=(2.0, 0.0)), str(tmp_path / "bad"), progress=False)


def test_the_report_benches_a_brace_runs_start_rule_and_its_modes_zero_action():
    from formation_gym.train.report import shield_rows

    run = {
        "config": {"algorithm": "ars", "start": [1.0, 0.0]},
        "env_options": {"mode": "brace", "shield": "cbf", "action_repeat": 10, "cbf_margin": 0.3},
    }
    rows = {c.name: c for c in shield_rows(run)}
    assert list(rows) == ["zeta_cap16+cbf_m0.3", "brace_a1_0+cbf_m0.3", "law+cbf_m0.3", "nominal_cbf_m0.3"]
    # The zero action of mode brace is mode saturate's, bit for bit: one row for both.
    assert rows["zeta_cap16+cbf_m0.3"].mode == "saturate" and rows["brace_a1_0+cbf_m0.3"].mode == "brace"
    np.testing.assert_array_equal(rows["brace_a1_0+cbf_m0.3"].policy(np.zeros((3, 7))), [[1.0, 0.0]] * 3)
    run["config"]["start"] = [0.0, 0.0]
    assert "brace_a1_0+cbf_m0.3" not in {c.name for c in shield_rows(run)}
