"""The core against an independent scipy solution of the same equations (tests/reference.py)."""

import json
import multiprocessing
import os

import numpy as np
import pytest

import formation_gym as fg
from reference import random_scenario, solve_reference

N_RANDOM = 20


def _regular_random_cases():
    """The first N_RANDOM seeds in the regular regime: the reference (restart at each event)
    cannot follow a sliding mode, so seeds where the core reports one are skipped, and counted."""
    cases, seed = [], 0
    while len(cases) < N_RANDOM:
        d = random_scenario(seed)
        # Selected with the located-crossing integrators alone (no exact steps, no sliding
        # treatment, dopri5's crossing budget per env step), so that the cases do not depend on
        # the exact free-space step and stay those of the Accuracy table.
        st = fg.simulate(d, sim={"integrator": "dopri5", "exact_free_space": False}).metrics["integrator"]
        if st["fallback_steps"] == 0 and st["crossings"] < 1000:
            cases.append(d)
        seed += 1
    return cases, seed


CASES, SEEDS_DRAWN = _regular_random_cases()
PAPER = [json.loads(fg.load_scenario(n).to_json()) for n in ("paper_fig1_v0", "paper_fig2_v0")]


@pytest.fixture(scope="module")
def references():
    # The 22 scipy solutions are independent: solved in parallel on every core (spawned
    # processes, so that none inherits this one's threads), the same results as one by one.
    cases = PAPER + CASES
    workers = min(len(cases), os.cpu_count() or 1)
    if workers < 2:
        return {d["name"]: solve_reference(d) for d in cases}
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        solved = pool.map(solve_reference, cases, chunksize=1)
    return {d["name"]: s for d, s in zip(cases, solved)}


def test_random_cases_cover_the_requested_ranges():
    n = [len(d["agents"]) for d in CASES]
    m = [len(d["obstacles"]) for d in CASES]
    assert min(n) >= 3 and max(n) <= 8 and min(m) >= 1 and max(m) <= 4
    assert len(set(n)) >= 3 and len(set(m)) >= 2
    print(f"\n{N_RANDOM} regular cases among seeds 0..{SEEDS_DRAWN - 1}")


@pytest.mark.parametrize("d", PAPER + CASES, ids=lambda d: d["name"])
def test_dopri5_matches_reference_to_1e_6(d, references):
    t, p_ref, n_events = references[d["name"]]
    tr = fg.simulate(d, sim={"integrator": "dopri5"})
    err = np.abs(tr.p - p_ref).max()
    crossings = tr.metrics["integrator"]["crossings"]
    print(f"\n{d['name']}: max |p - p_ref| = {err:.2e} (dopri5), crossings core {crossings} / scipy {n_events}")
    np.testing.assert_array_equal(tr.t, t)
    assert crossings == n_events
    assert err <= 1e-6


@pytest.mark.parametrize("d", PAPER + CASES, ids=lambda d: d["name"])
def test_default_settings_match_reference_to_1e_5(d, references):
    # RK4 at 8 substeps with the exact free-space steps and substeps, and the near-rim split
    # (measured worst 6.8e-6 on random_18; 3.2e-5 with `exact_free_space` off).
    _, p_ref, _ = references[d["name"]]
    tr = fg.simulate(d)
    err = np.abs(tr.p - p_ref).max()
    print(f"\n{d['name']}: max |p - p_ref| = {err:.2e} (rk4, {tr.scenario.to_dict()['sim']['substeps']} substeps)")
    assert err <= 1e-5


def test_rk4_converges_at_high_order_with_located_crossings(references):
    # Halving h should cut the error by well over 2 (first order is what ignoring the
    # crossings gives); measured on the paper's Fig. 1.
    d = PAPER[0]
    _, p_ref, _ = references[d["name"]]
    errs = [np.abs(fg.simulate(d, sim={"substeps": s}).p - p_ref).max() for s in (2, 4)]
    print(f"\nfig1 rk4 errors at h = 5e-3, 2.5e-3: {errs}")
    assert errs[1] < errs[0] / 6
