"""Sliding on the annulus rims: the equivalent control against a converged solution.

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
    # Without the sliding treatment (`exact_free_space` off) 133,000 crossings are located here.
    assert st["crossings"] < ref.metrics["integrator"]["crossings"] / 4


def test_a_graze_without_sliding_keeps_dopri5_at_reference_quality():
    # Seed 78: 398 crossings, none qualifying as sliding; the scipy reference (tests/reference.py)
    # follows every one. dopri5 falls back to first order here with a crossing budget per env
    # step; with RK4's density (max_events per dt / substeps) it does not.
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


def family_layout(family, seed, t_final):
    d = fg.sample_scenario(family, seed).to_dict()
    d["sim"]["t_final"] = t_final
    return d


def test_two_robots_slide_at_once_each_on_its_own_rim():
    # random_dense_v0 seed 3: robots 0 and 1 deadlock on the rims of two different obstacles from
    # t = 0.2 s on, bouncing every 1-3 ms at 1-3 cm/s. One slot per robot: both slide at once
    # (their equivalent controls decouple: each switch enters only its own robot's d2s/dt2).
    d = family_layout("random_dense_v0", 3, 3.0)
    ref, tr = converged(d), fg.simulate(d)
    st, mr = tr.metrics["integrator"], ref.metrics
    print(f"\n{st} vs {mr['integrator']['crossings']} crossings")
    assert st["sliding_entries"] >= 2 and st["fallback_steps"] == 0
    # Robot-seconds: more than the run's length, so two robots slid at the same time (3.84).
    assert st["sliding_time"] > 3.0
    assert st["crossings"] * 50 < mr["integrator"]["crossings"]
    assert np.abs(tr.p[-1] - ref.p[-1]).max() < 1e-4
    assert abs(tr.metrics["formation_error_final"] - mr["formation_error_final"]) < 1e-4
    assert abs(tr.metrics["centroid_distance_final"] - mr["centroid_distance_final"]) < 1e-4


def test_a_robot_slides_on_the_corner_of_two_overlapping_annuli():
    # random_dense_v0 seed 0: robot 1 deadlocks where the rims of obstacles 0 and 6 meet (the
    # family's gaps of 0.8 m are below 2 R_safe). Both switches then act at once; the 2 x 2
    # equivalent control holds it on the corner.
    d = family_layout("random_dense_v0", 0, 7.0)
    ref, tr = converged(d), fg.simulate(d)
    st, mr = tr.metrics["integrator"], ref.metrics
    print(f"\n{st}; final |dp| {np.abs(tr.p[-1] - ref.p[-1]).max():.1e}, max {np.abs(tr.p - ref.p).max():.1e}")
    assert st["sliding_entries"] >= 3 and st["crossings"] * 20 < mr["integrator"]["crossings"]
    assert np.abs(tr.p[-1] - ref.p[-1]).max() < 1e-4
    assert abs(tr.metrics["formation_error_final"] - mr["formation_error_final"]) < 1e-4
    assert abs(tr.metrics["centroid_distance_final"] - mr["centroid_distance_final"]) < 1e-4


def test_paper_no_diffusion_slides_and_the_switching_solution_converges_to_it():
    # paper_no_diffusion: alpha drives p (a first-order switch), so no crossing-by-crossing
    # solution exists on a rim (the chatter's width is the step's). The switch-at-every-stage
    # RK4 converges to the Filippov solution at first order as h shrinks.
    d = family_layout("random_dense_v0", 1, 0.5)
    tr = fg.simulate(d, controller="paper_no_diffusion")
    st = tr.metrics["integrator"]
    assert st["sliding_entries"] >= 3 and st["fallback_steps"] == 0 and st["crossings"] < 50
    errs = []
    for sub in (100, 400, 1600):
        sim = {"integrator": "rk4", "substeps": sub, "max_events": 1, "exact_free_space": False, "max_rhs_evals": 10**9}
        errs.append(np.abs(fg.simulate(d, controller="paper_no_diffusion", sim=sim).p[-1] - tr.p[-1]).max())
    print(f"\n{st}; switching RK4 at 100, 400, 1600 substeps: {errs}")
    assert errs[0] > 3 * errs[1] > 9 * errs[2]
