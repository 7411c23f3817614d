"""``simulate`` under what users do wrong: stiff gains, oversized runs, Ctrl-C, odd layouts."""

from __future__ import annotations

import _thread
import json
import threading
import time

import pytest

import formation_gym
from formation_gym.errors import LimitError, SimulationError


def ring(n: int, t_final: float, obstacles: list | None = None) -> dict:
    """A valid scenario of n robots on a ring graph, in formation, far from any obstacle."""
    return {
        "name": f"ring_{n}",
        "agents": [{"position": [float(i), 50.0]} for i in range(n)],
        "formation": {"offsets": [[float(i), 0.0] for i in range(n)]},
        "graph": {"edges": [[i, (i + 1) % n] for i in range(n)]},
        "obstacles": [{"center": [-30, -30], "radius": 1}] if obstacles is None else obstacles,
        "gains": {"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10},
        "r_safe": 0.5,
        "goal": [0, 0],
        "sim": {"dt": 0.01, "t_final": t_final},
    }


def test_stiff_gains_fail_fast_naming_the_work_budget():
    t0 = time.perf_counter()
    with pytest.raises(SimulationError, match="sim.max_rhs_evals"):
        formation_gym.simulate("paper_fig1_v0", gains={"c_f": 1e9}, sim={"integrator": "dopri5"})
    assert time.perf_counter() - t0 < 10.0


def test_a_run_over_the_recorded_sample_limit_is_a_limit_error_before_allocating():
    t0 = time.perf_counter()
    with pytest.raises(LimitError, match="sim.t_final"):
        formation_gym.simulate(ring(200, 2e5))
    assert time.perf_counter() - t0 < 5.0


def test_ctrl_c_stops_simulate_between_chunks_without_a_progress_bar():
    # About 10 s of work (20 robots, 3e5 steps); Ctrl-C after 0.3 s must stop it within a chunk.
    sc = ring(20, 3000.0)
    timer = threading.Timer(0.3, _thread.interrupt_main)
    t0 = time.perf_counter()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            formation_gym.simulate(sc)
    finally:
        timer.cancel()
    assert time.perf_counter() - t0 < 2.0


def test_metrics_are_valid_json_without_obstacles():
    tr = formation_gym.simulate(ring(3, 1.0, obstacles=[]))
    text = json.dumps(tr.metrics, allow_nan=False)
    assert json.loads(text)["min_clearance_overall"] is None
    assert tr.metrics["min_clearance"] == [[], [], []]
