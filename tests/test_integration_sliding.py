"""Sliding on the annulus rims (issue 13): the equivalent control against a converged solution.

The rim chatters where the switch of eq. (8), acting on d2s/dt2 through zeta (eqs. (10), (11)),
holds a robot on s = ||p_i - c_k|| - R_k - R_safe = 0: a second-order sliding mode. The core
then integrates the Filippov (equivalent-control) motion instead of locating every crossing.
The reference is the core's own dopri5 at rtol 1e-12 with every crossing located (no sliding
treatment is entered there only if the chatter never qualifies; its crossings are counted).
"""

import numpy as np
import pytest

import formation_gym as fg
from reference import random_scenario, solve_reference

# Seeds of tests/reference.py's random scenarios where the rim chatters: 2 (a long graze that
# then converges, 24,000 crossings), 3 (a deadlock on the rim, 163,000 crossings), 8 (a graze).
SLIDING_SEEDS = [2, 3, 8]


def converged(d):
    tight = {"integrator": "dopri5", "rtol": 1e-12, "atol": 1e-14, "max_events": 100_000}
    return fg.simulate(d, sim={**tight, "max_rhs_evals": 10**8, "exact_free_space": False})


@pytest.mark.parametrize("seed", SLIDING_SEEDS)
@pytest.mark.parametrize("sim", [{}, {"integrator": "dopri5"}], ids=["default", "dopri5"])
def test_sliding_runs_match_a_converged_solution_to_1e_4(seed, sim):
    d = random_scenario(seed)
    ref, tr = converged(d), fg.simulate(d, sim=sim)
    m, mr = tr.metrics, ref.metrics
    st = m["integrator"]
    print(
        f"\nseed {seed} {sim}: final |dp| {np.abs(tr.p[-1] - ref.p[-1]).max():.1e}, "
        f"max {np.abs(tr.p - ref.p).max():.1e}; "
        f"crossings {st['crossings']} vs {mr['integrator']['crossings']}, sliding {st['sliding_entries']} x "
        f"{st['sliding_time']:.3f} s"
    )
    assert st["fallback_steps"] == 0
    assert np.abs(tr.p[-1] - ref.p[-1]).max() < 1e-4
    assert abs(m["formation_error_final"] - mr["formation_error_final"]) < 1e-4
    assert abs(m["centroid_distance_final"] - mr["centroid_distance_final"]) < 1e-4
    # Over the whole run too (measured: at most 4.4e-6).
    assert np.abs(tr.p - ref.p).max() < 2e-5


def test_the_default_slides_on_a_deadlocked_rim_instead_of_chattering():
    d = random_scenario(3)
    ref, tr = converged(d), fg.simulate(d)
    st = tr.metrics["integrator"]
    assert tr.metrics["time_to_converge"] is None and tr.metrics["collisions"] == []  # the deadlock
    assert st["sliding_entries"] >= 1 and st["sliding_time"] > 5.0
    # Before the sliding treatment the default located 133,000 crossings here (1.6 s).
    assert st["crossings"] < ref.metrics["integrator"]["crossings"] / 4


def test_a_graze_without_sliding_keeps_dopri5_at_reference_quality():
    # Seed 78: 398 crossings, none qualifying as sliding; the scipy reference (tests/reference.py)
    # follows every one. dopri5 fell back to first order here before its crossing budget was
    # made RK4's density (max_events per dt / substeps).
    d = random_scenario(78)
    _, p_ref, n_events = solve_reference(d)
    dp = fg.simulate(d, sim={"integrator": "dopri5"})
    st = dp.metrics["integrator"]
    assert st["fallback_steps"] == 0 and st["sliding_entries"] == 0 and st["crossings"] == n_events
    assert np.abs(dp.p - p_ref).max() < 1e-6
    assert np.abs(fg.simulate(d).p - p_ref).max() < 1e-5


def test_a_batch_on_a_sliding_rim_gives_the_same_bits_on_1_and_2_threads_and_on_repeat():
    # Seed 3 under the law (a zero residual): the robot slides on the rim from t = 2.5 s on; the
    # sliding state lives in each env's integrator, never in the thread's work vectors.
    d = random_scenario(3)
    assert fg.simulate(d).metrics["integrator"]["sliding_time"] > 5.0
    outs = []
    for threads in (1, 2, 2):
        env = fg.BatchEnv(d, num_envs=16, num_threads=threads, mode="residual", max_cycles=3000)
        env.reset(seed=0)
        for _ in range(1500):
            obs, *_ = env.step(np.zeros((16, len(d["agents"]), 2)))
        outs.append(obs.copy())
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[1], outs[2])
