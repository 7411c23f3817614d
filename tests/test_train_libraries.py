"""SB3 on the libraries' own routes, one iteration each (tests/test_train_libraries.py):
``gym.make("formation_gym/Formation-v0")`` in ``make_vec_env`` (centralised PPO), and the
PettingZoo docs' SuperSuit pipeline with truncation, success and seeding put back
(``formation_gym.train.supersuit``). Skipped without SB3 and torch (or SuperSuit)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

# SuperSuit 3.11's SB3VecEnvWrapper defines no render_mode, and SB3 warns about it (third party).
pytestmark = pytest.mark.filterwarnings("ignore:The `render_mode` attribute is not defined:UserWarning")


def test_ppo_one_iteration_on_formation_v0():
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    import formation_gym  # noqa: F401  (registers formation_gym/Formation-v0)

    venv = make_vec_env(
        lambda: gym.make("formation_gym/Formation-v0", scenario="random_n4_v0", mode="residual", shield="cbf"),
        n_envs=2,
        seed=0,
    )
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    assert math.isfinite(model.logger.name_to_value["train/value_loss"])


def test_supersuit_pipeline_bootstraps_truncations_and_seeds():
    pytest.importorskip("supersuit")
    from stable_baselines3 import PPO

    from formation_gym.train.supersuit import make_vec_env

    v = make_vec_env("random_n4_v0", 2, mode="residual", shield="cbf", max_cycles=30)
    v.seed(0)
    first = v.reset()
    assert first.shape == (8, 31)
    assert not np.array_equal(first[0], first[4])  # the two copies have different layouts
    for _ in range(30):
        _, _, done, infos = v.step(np.zeros((8, 2)))
    assert done.all()
    assert all(i["TimeLimit.truncated"] is True and i["is_success"] is False for i in infos)
    assert all("terminal_observation" in i for i in infos)
    v.seed(0)
    assert np.array_equal(v.reset(), first)
    model = PPO("MlpPolicy", v, n_steps=16, batch_size=64, n_epochs=1, seed=1, device="cpu")  # seed= works
    model.learn(64)
    assert math.isfinite(model.logger.name_to_value["train/value_loss"])
