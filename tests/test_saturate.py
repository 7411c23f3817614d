"""Mode saturate: the law with its avoidance term capped (and turned) by the policy near obstacles."""

from __future__ import annotations

import numpy as np
import pytest

import formation_gym as fg


def run(sc, actions, steps, **options):
    """Positions and zetas after ``steps`` steps of ``actions(t, obs)`` on ``sc``."""
    env = fg._core.Env(sc, {"terminate_on_success": False, "terminate_on_collision": False, **options})
    env.reset(0)
    for t in range(steps):
        env.step(actions(t, env.observations()))
    return env.state()


def zeros(t, obs):
    return np.zeros((obs.shape[0], 2))


def test_a_zero_action_with_an_unreachable_cap_is_the_law_bit_for_bit():
    sc = fg.load_scenario("paper_fig1_v0")
    law = run(sc, zeros, 600, mode="steer")
    capped = run(sc, zeros, 600, mode="saturate", zeta_limit=1e6)
    np.testing.assert_array_equal(law, capped)
    assert np.abs(law[6:12]).max() > 1.0  # zeta was excited: the test means something


def test_the_cap_bounds_the_avoidance_term_in_u():
    # With the cap at 0.5 m/s the robots' inputs differ from the law's by zeta_i's excess only;
    # the same run in mode steer with (1 + a1) = min(1, cap / |zeta_i|) is the same motion.
    sc = fg.load_scenario("paper_fig1_v0")

    def steer_like(t, obs):
        z = np.hypot(obs[:, 0], obs[:, 1]).astype(np.float64)
        a = np.zeros((obs.shape[0], 2))
        a[:, 1] = np.minimum(1.0, 0.5 / np.maximum(z, 1e-300)) - 1.0
        return a

    capped = run(sc, zeros, 400, mode="saturate", zeta_limit=0.5)
    steered = run(sc, steer_like, 400, mode="steer")
    law = run(sc, zeros, 400, mode="steer")
    assert np.abs(capped[:6] - law[:6]).max() > 1e-2  # the cap acted
    # The observation is float32, so the steer run's scale is rounded: close, not equal.
    np.testing.assert_allclose(capped[:6], steered[:6], atol=1e-3)


def test_the_action_acts_only_within_r_safe_of_an_obstacle():
    sc = fg.load_scenario("paper_fig1_v0")
    rng = np.random.default_rng(0)

    def late_noise(t, obs):  # the law with the cap until t = 2000 (at the goal), then random
        return rng.uniform(-1, 1, (obs.shape[0], 2)) if t >= 2000 else np.zeros((obs.shape[0], 2))

    # At the goal every robot is far outside the annuli and zeta_i holds a bias of several m/s
    # (which a turn would move): random actions there are the zero action, exactly.
    calm = run(sc, zeros, 2300, mode="saturate")
    assert np.abs(calm[6:12]).max() > 1.0
    np.testing.assert_array_equal(run(sc, late_noise, 2300, mode="saturate"), calm)
    # On the way agent_0 passes within R_safe of both obstacles: there the action counts.
    noisy = run(sc, lambda t, obs: rng.uniform(-1, 1, (obs.shape[0], 2)), 600, mode="saturate")
    assert np.abs(noisy[:6] - run(sc, zeros, 600, mode="saturate")[:6]).max() > 1e-3


def test_saturate_converges_to_the_goal_under_any_policy_away_from_obstacles():
    # A random linear policy of the observation (per robot, so robots' outputs differ) cannot
    # hold the formation off its shape at the goal: there the cap is zeta_limit for everyone.
    from formation_gym import bench

    w = np.random.default_rng(1).normal(0, 0.05, (31, 2))

    def linear(obs):
        return np.clip(np.tanh(obs / 10.0) @ w, -1.0, 1.0)

    c = bench.PolicyController("linear", linear, shield="cbf", mode="saturate", options={"cbf_margin": 0.3})
    res = bench.run(["random_n4_v0"], [c], episodes=6, seed=2_000_000, workers=1, progress=False)
    assert all(r["formation_error_final"] < 1e-3 and r["centroid_error_final"] < 1e-3 for r in res.rows)


def test_bad_zeta_limits_are_option_errors_with_the_name():
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(fg.OptionsError, match="zeta_limit"):
            fg.parallel_env("paper_fig1_v0", mode="saturate", zeta_limit=bad)
    with pytest.raises(fg.OptionsError, match=r"options\.shield: 'paper' .*'saturate'"):
        fg.parallel_env("paper_fig1_v0", mode="saturate", shield="paper")
