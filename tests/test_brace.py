"""Mode brace: the law with zeta_i capped (mode saturate's zero action), its formation term
stiffened per robot and the group slowed by one shared pace."""

from __future__ import annotations

import numpy as np
import pytest

import formation_gym as fg
from formation_gym import bench


def run(sc, actions, steps, **options):
    """Positions and zetas after ``steps`` steps of ``actions(t, obs)`` on ``sc``."""
    env = fg._core.Env(sc, {"terminate_on_success": False, "terminate_on_collision": False, **options})
    env.reset(0)
    for t in range(steps):
        env.step(actions(t, env.observations()))
    return env.state()


def const(a0, a1):
    def f(*args):
        obs = args[-1]
        a = np.zeros((np.asarray(obs).shape[0], 2))
        a[:, 0], a[:, 1] = a0, a1
        return a

    return f


@pytest.mark.parametrize("shield", ["none", "cbf"])
def test_a_zero_action_is_mode_saturates_bit_for_bit(shield):
    sc = fg.load_scenario("paper_fig1_v0")
    opts = {"shield": shield, "zeta_limit": 0.5}
    capped = run(sc, const(0, 0), 600, mode="saturate", **opts)
    np.testing.assert_array_equal(run(sc, const(0, 0), 600, mode="brace", **opts), capped)
    # A pace asked above 1 is full pace: still the same bits.
    np.testing.assert_array_equal(run(sc, const(0, 0.7), 600, mode="brace", **opts), capped)
    law = run(sc, const(0, 0), 600, mode="steer", shield=shield)
    assert np.abs(capped[:6] - law[:6]).max() > 1e-2  # the cap acted: the test means something


def test_the_pace_is_the_slowest_robots_and_slows_the_group():
    sc = fg.load_scenario("paper_fig1_v0")
    p0 = run(sc, const(0, 0), 0, mode="brace")[:6].reshape(3, 2)

    def one_slow(t, obs):
        a = np.zeros((obs.shape[0], 2))
        a[1, 1] = -1.0
        return a

    slow = run(sc, one_slow, 5, mode="brace")
    np.testing.assert_array_equal(run(sc, const(0, -1), 5, mode="brace"), slow)
    full = run(sc, const(0, 0), 5, mode="brace")
    moved = [np.linalg.norm(s[:6].reshape(3, 2).mean(0) - p0.mean(0)) for s in (slow, full)]
    # In formation and far from the obstacles, u is the group term: over a few steps (before the
    # PI term feels the slower centroid) the group moves at a quarter of the pace.
    assert moved[1] > 0.01 and moved[0] / moved[1] == pytest.approx(0.25, rel=0.05)


def test_a_stiff_formation_keeps_its_shape_and_still_converges():
    opts = {"cbf_margin": 0.3, "neighbour_slots": 5}
    ctrls = [
        bench.PolicyController("rule", const(0, 0), "cbf", "saturate", opts),
        bench.PolicyController("stiff", const(1, 0), "cbf", "brace", opts),
    ]
    res = bench.run(["random_dense_v0"], ctrls, episodes=4, seed=3_000_000, progress=False)
    by = {c: [r for r in res.rows if r["controller"] == c] for c in ("rule", "stiff")}
    assert all(r["success"] and not r["collisions"] for r in by["stiff"])
    for a, b in zip(by["rule"], by["stiff"]):
        assert b["formation_error_peak"] < a["formation_error_peak"], (a["seed"], a, b)


def test_a_stiffness_past_the_loops_limit_is_bounded():
    # c_f = 50 on the triangle: dt c_f lambda_max(L) = 1.5, so the limit is the law's own
    # stiffness; 4x (dt c_f k lambda = 6 > 2) held over dt would blow the formation up.
    d = fg.load_scenario("paper_fig1_v0").to_dict()
    d["gains"]["c_f"] = 50.0
    sc = fg.Scenario.from_dict(d)
    stiff = run(sc, const(1, 0), 300, mode="brace", shield="cbf")
    np.testing.assert_array_equal(stiff, run(sc, const(0, 0), 300, mode="brace", shield="cbf"))


def test_brace_refuses_the_paper_shield():
    with pytest.raises(fg.OptionsError, match=r"options\.shield: 'paper' .*'brace'"):
        fg.parallel_env("paper_fig1_v0", mode="brace", shield="paper")
