"""The SB3 VecEnv over BatchEnv keeps SB3's contract (tests/test_train_vec_env.py).

SB3's VecEnv is not Gymnasium's vector API: reset returns the observations only, an ended
episode resets in the same step with its last observation in terminal_observation, a
truncation is flagged TimeLimit.truncated (so PPO bootstraps), is_success and episode are set on
the ending step. Also: one policy for all robots (sub-env b*k + j is robot j of env b), and
distinct sub-envs, runs and processes get distinct layouts.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

import formation_gym as fg  # noqa: E402
from formation_gym.train.checkpoint import gate  # noqa: E402
from formation_gym.train.vec_env import BatchVecEnv, env_seeds, layout_seed  # noqa: E402

FAMILY = "random_n4_v0"


def make(b=3, **opts):
    opts.setdefault("mode", "residual")
    opts.setdefault("shield", "cbf")
    return BatchVecEnv(FAMILY, b, **opts)


def test_shapes_spaces_and_reset_returns_obs_only():
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    venv = make(3)
    assert isinstance(venv, VecEnv)
    assert venv.num_envs == 3 * 4 and venv.k == 4
    assert venv.observation_space.shape == (31,) and venv.action_space.shape == (2,)
    venv.seed(1)
    obs = venv.reset()
    assert isinstance(obs, np.ndarray) and obs.shape == (12, 31) and obs.dtype == np.float32
    assert venv.reset_infos == [{} for _ in range(12)]
    obs2, rew, done, infos = venv.step(np.zeros((12, 2), np.float32))
    assert obs2.shape == (12, 31) and rew.shape == (12,) and rew.dtype == np.float32
    assert done.shape == (12,) and done.dtype == bool and len(infos) == 12
    assert venv.get_attr("render_mode") == [None] * 12
    assert venv.env_is_wrapped(object) == [False] * 12


def test_sub_env_is_robot_j_of_env_b_and_obs_equal_batch_env():
    venv = make(2)
    venv.seed(5)
    obs = venv.reset()
    ref = fg.BatchEnv(FAMILY, 2, mode="residual", shield="cbf", autoreset="disabled")
    o, _ = ref.reset(seed=env_seeds(5, 2))
    np.testing.assert_array_equal(obs, o.reshape(8, 31))
    a = np.random.default_rng(0).uniform(-0.1, 0.1, (8, 2)).astype(np.float32)
    obs, rew, _, _ = venv.step(a)
    o, r, *_ = ref.step(a.reshape(2, 4, 2))
    np.testing.assert_array_equal(obs, o.reshape(8, 31))
    np.testing.assert_array_equal(rew, r.reshape(8).astype(np.float32))


def test_same_step_autoreset_truncation_and_is_success():
    # max_cycles 20: every episode is cut by the time limit at the 20th step.
    venv = make(2, max_cycles=20)
    venv.seed(0)
    venv.reset()
    for t in range(20):
        obs, rew, done, infos = venv.step(np.zeros((8, 2), np.float32))
        if t < 19:
            assert not done.any() and all(i == {} for i in infos)
    assert done.all()
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["is_success"] is False
        assert info["terminal_observation"].shape == (31,)
        assert info["episode"]["l"] == 20 and np.isfinite(info["episode"]["r"])
        # the returned observation is the new episode's, not the terminal one
        assert not np.array_equal(info["terminal_observation"], obs[i])
    # the new episode runs: 19 more steps without an end
    for _ in range(19):
        _, _, done, _ = venv.step(np.zeros((8, 2), np.float32))
        assert not done.any()
    assert venv.stats["episodes"] == 2 and venv.stats["truncations"] == 2


def test_success_is_terminal_not_truncated():
    # The paper's law (zero residual) reaches the goal on seed 1000002's layout (step 1556).
    venv = BatchVecEnv(FAMILY, 1, mode="residual", shield="cbf")
    venv._seeds = [1_000_002] * 4  # this test's own layout seed, not a training stream
    venv.reset()
    for _ in range(3000):
        _, _, done, infos = venv.step(np.zeros((4, 2), np.float32))
        if done.any():
            break
    assert done.all()
    assert all(i["is_success"] is True and i["TimeLimit.truncated"] is False for i in infos)
    assert venv.stats["successes"] == 1


def test_ppo_bootstraps_truncation_from_terminal_observation():
    # SB3 adds gamma * V(terminal_observation) to the reward of a truncated step, which needs
    # both keys (stable_baselines3/common/on_policy_algorithm.py, collect_rollouts).
    from stable_baselines3 import PPO

    venv = make(1, max_cycles=8)
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=32, n_epochs=1, seed=0, device="cpu")
    seen = []
    orig = model.policy.predict_values

    def spy(obs):
        seen.append(obs.shape)
        return orig(obs)

    model.policy.predict_values = spy
    model.learn(total_timesteps=32)
    assert (1, 31) in seen  # the terminal observations' values were asked for


def test_distinct_sub_envs_and_runs_get_distinct_layouts():
    venv = make(8)
    venv.seed(0)
    venv.reset()
    names = [venv.batch.scenario_of(b).name for b in range(8)]
    assert len(set(names)) == 8
    other = make(8)
    other.seed(1)
    other.reset()
    assert not set(names) & {other.batch.scenario_of(b).name for b in range(8)}
    assert venv.layout_seeds == {layout_seed(n) for n in names}
    # same seed, same layouts
    again = make(8)
    again.seed(0)
    again.reset()
    assert [again.batch.scenario_of(b).name for b in range(8)] == names


def test_unseeded_processes_draw_different_layouts():
    code = (
        "from formation_gym.train.vec_env import BatchVecEnv\n"
        "v = BatchVecEnv('random_n4_v0', 2); v.reset()\n"
        "print(v.batch.scenario_of(0).name, v.batch.scenario_of(1).name)\n"
    )
    # Both at once: each process spends most of its time importing SB3 and torch.
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in "ab"]
    outs = [p.communicate()[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert outs[0] != outs[1]
    assert len(set(outs[0].split())) == 2


def test_residual_gate_bounds_the_residual_by_beta_times_the_paper_command():
    venv = make(1, residual_gate=0.9, residual_scale=2.0)
    venv.seed(0)
    venv.reset()
    ref = venv.batch.outputs["reference_action"].copy()
    a = np.full((4, 2), 0.5, np.float32)
    venv.step_async(a)
    np.testing.assert_allclose(venv._actions, gate(a.reshape(1, 4, 2), ref, 10.0, 2.0, 0.9))
    # |u_i| = 0.005, 0.05 and 5 m/s at u_max 10; a unit action of norm sqrt(2) is clipped to the disc
    u = np.array([[3e-4, 4e-4], [3e-3, 4e-3], [0.3, 0.4]])
    r = gate(np.ones((3, 2)), u, 10.0, 2.0, 0.9) * 2.0  # m/s
    np.testing.assert_allclose(np.hypot(r[:, 0], r[:, 1]), [0.0045, 0.045, 2.0])
