"""formation-gym train: the CI smoke run and the checkpoint (tests/test_train.py).

A few thousand env steps of PPO through the CLI (finite losses, a curve, a learning-curve
plot, checkpoints), the checkpoint's NumPy inference equal to SB3's deterministic prediction
behind VecNormalize, and the bench running the checkpoint as ``policy:DIR``. Needs the train
extra (skipped without torch); the full runs are marked slow.
"""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from formation_gym import cli  # noqa: E402
from formation_gym.train import checkpoint  # noqa: E402
from formation_gym.train.trainer import EVAL_SEED, HELDOUT_SEED, TrainConfig, _ckpt_config, _policy_arrays  # noqa: E402


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    argv = ["train", "random_n4_v0", "--mode", "residual", "--shield", "cbf", "--steps", "20000", "--seed", "3"]
    argv += ["--num-envs", "4", "--n-steps", "32", "--eval-every", "10000", "--eval-episodes", "2", "--quiet"]
    argv += ["--out", str(out)]
    assert cli.main(argv) == 0
    return out


def test_smoke_run_writes_a_curve_with_finite_losses(smoke_run):
    with open(smoke_run / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 2
    assert float(rows[-1]["env_steps"]) >= 20000
    for key in ("policy_loss", "value_loss", "approx_kl", "std", "eval_success", "eval_safe_success", "wall_s"):
        assert math.isfinite(float(rows[-1][key])), key
    assert os.path.getsize(smoke_run / "learning_curve.png") > 10_000
    run = json.loads((smoke_run / "run.json").read_text())
    assert run["stats"]["collisions"] == 0  # the cbf shield
    assert run["eval_layouts_seen_in_training"] == 0
    assert run["training_layouts"] > 4  # 4 envs, and new layouts after their episodes end
    assert run["eval_seeds"][0] == EVAL_SEED and run["heldout_seeds"][0] == HELDOUT_SEED
    assert set(run["levels"]) == {"paper", "paper_no_diffusion", "nominal_cbf", "nominal_cbf_rsafe"}
    assert run["env_steps_per_s"] > 0
    assert run["config"]["reward"] == {"effort": 2e-3}  # TrainConfig's default reaches the run


def test_checkpoint_is_small_and_loads_without_torch(smoke_run):
    for d in ("checkpoint", "last"):
        files = os.listdir(smoke_run / d)
        assert sorted(files) == ["config.json", "policy.npz"]
        assert sum(os.path.getsize(smoke_run / d / f) for f in files) < 1_000_000
    pol = checkpoint.load(str(smoke_run / "checkpoint"))
    assert pol.family == "random_n4_v0" and pol.obs_dim == 31
    assert pol.env_options["mode"] == "residual" and pol.env_options["action_repeat"] == 10
    with pytest.raises(ValueError, match="reference_action"):
        pol(np.zeros((4, 31)))
    a = pol(np.zeros((4, 31)), np.zeros((4, 2)))
    assert a.shape == (4, 2) and not a.any()  # the gate: no residual when the law is at rest


def test_bench_runs_the_checkpoint_as_policy_dir(smoke_run, tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["bench", "random_n4_v0", "--controllers", f"paper,policy:{smoke_run}/checkpoint", "--episodes", "2"]
    argv += ["--seed", str(HELDOUT_SEED), "--out", str(out), "--no-plot", "--quiet"]
    assert cli.main(argv) == 0
    with open(out / "rows.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["controller"] for r in rows] == ["paper", "policy:run"] * 2
    assert all(r["collisions"] == "0" for r in rows)
    assert "policy:run" in capsys.readouterr().out


def test_numpy_inference_equals_sb3_deterministic_prediction():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from formation_gym.train.vec_env import BatchVecEnv

    cfg = TrainConfig(residual_gate=0.0, num_envs=2, n_steps=16, batch_size=64)
    raw = BatchVecEnv(cfg.family, 2, residual_gate=0.0, **cfg.env_options())
    venv = VecNormalize(raw, clip_obs=cfg.clip_obs)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=256)  # moves the weights and the normaliser off their initial values
    pol = checkpoint.CheckpointPolicy(_policy_arrays(model, venv), _ckpt_config(cfg, venv, {}))
    assert not pol.wants_reference_action
    obs = raw.reset()
    obs = obs + np.random.default_rng(0).normal(0, 3, obs.shape).astype(np.float32)
    want, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
    np.testing.assert_allclose(pol(obs), want, rtol=0, atol=2e-5)


def test_policy_dir_errors_name_the_folder(tmp_path):
    from formation_gym import bench
    from formation_gym.errors import OptionsError

    with pytest.raises(OptionsError, match="no policy.npz"):
        bench.parse_controller(f"policy:{tmp_path}")
    assert cli.main(["bench", "random_n4_v0", "--controllers", f"policy:{tmp_path}", "--episodes", "1"]) == 2


@pytest.fixture(scope="module")
def dense_run(tmp_path_factory):
    """A smoke run on random_dense_v0, whose robot and obstacle counts vary: one env per shape."""
    out = tmp_path_factory.mktemp("train") / "dense_run"
    argv = ["train", "random_dense_v0", "--cbf-margin", "0.3", "--safe-bonus", "50", "--steps", "12000"]
    argv += ["--num-envs", "24", "--n-steps", "8", "--eval-every", "6000", "--eval-episodes", "2", "--quiet"]
    argv += ["--seed", "1", "--out", str(out)]
    assert cli.main(argv) == 0
    return out


def test_a_family_of_varying_shape_trains_on_one_env_per_shape(dense_run):
    from formation_gym.train.shapes import SafeVecEnv, ShapeMixVecEnv
    from formation_gym.train.trainer import make_vec_env, shapes_of

    run = json.loads((dense_run / "run.json").read_text())
    assert run["env_options"]["neighbour_slots"] == 5 and run["env_options"]["cbf_margin"] == 0.3
    assert run["stats"]["collisions"] == 0 and run["training_layouts"] >= 24
    shapes = shapes_of("random_dense_v0")
    assert len(shapes) == 24 and abs(sum(w for _, w in shapes) - 1) < 1e-9  # N 3-6 x m 5-10
    cfg = TrainConfig(family="random_dense_v0", cbf_margin=0.3, num_envs=24, safe_bonus=50.0)
    venv = make_vec_env(cfg)
    assert isinstance(venv, ShapeMixVecEnv) and all(isinstance(p, SafeVecEnv) for p in venv.parts)
    assert [p.batch.spec["num_robots"] for p in venv.parts] == [n for n in (3, 4, 5, 6) for _ in range(6)]
    assert venv.num_envs == sum(p.B * p.k for p in venv.parts) and venv.observation_space.shape == (45,)
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (venv.num_envs, 45)
    a = np.tile([0.0, -1.0], (venv.num_envs, 1))
    for _ in range(40):
        obs, rew, done, infos = venv.step(a)
    assert obs.shape == (venv.num_envs, 45) and rew.shape == done.shape == (venv.num_envs,)


def test_the_safe_bonus_pays_exactly_the_safe_endings():
    from formation_gym.train.shapes import SafeVecEnv

    kw = dict(mode="steer", shield="cbf", cbf_margin=0.3, action_repeat=10, success_tol=1e-3)
    plain = SafeVecEnv("random_n4_v0", 8, **kw)
    paid = SafeVecEnv("random_n4_v0", 8, safe_bonus=7.0, **kw)
    plain.seed(5), paid.seed(5)
    plain.reset(), paid.reset()
    a = np.tile([0.0, -1.0], (plain.num_envs, 1))  # nominal_cbf at margin 0.3: converges, often safe
    ended = 0
    for _ in range(300):
        _, r0, d0, i0 = plain.step(a)
        _, r1, d1, i1 = paid.step(a)
        assert (d0 == d1).all()
        for i in np.flatnonzero(d0):
            assert i0[i]["is_safe_success"] == i1[i]["is_safe_success"]
            assert not i0[i]["is_safe_success"] or i0[i]["is_success"]
        bonus = np.array([7.0 if d0[i] and i0[i]["is_safe_success"] else 0.0 for i in range(len(d0))])
        np.testing.assert_allclose(r1 - r0, bonus, atol=1e-4)
        ended += int(d0.sum())
    assert ended >= 8 * 4 and 0 < paid.stats["safe_successes"] <= paid.stats["successes"]


def test_a_dense_checkpoint_runs_in_the_bench_on_every_shape(dense_run):
    from formation_gym import bench

    c = bench.parse_controller(f"policy:{dense_run}/checkpoint")
    assert c.options["neighbour_slots"] == 5
    res = bench.run(["random_dense_v0"], [c], episodes=3, seed=HELDOUT_SEED, workers=1, progress=False)
    assert len({(r["n_agents"], r["n_obstacles"]) for r in res.rows}) > 1
    assert all(r["collisions"] == 0 and r["min_clearance"] >= 0.3 - 1e-9 for r in res.rows)
