"""Scenario families in every face, the bench runner, its outputs, determinism and backends."""

from __future__ import annotations

import csv
import io
import json
import os
import time

import numpy as np
import pytest

import formation_gym as fg
from formation_gym import bench
from formation_gym.cli import main

FAMILIES = ["random_sparse_v0", "random_dense_v0", "random_large_v0", "corridor_v0"]

IMPOSSIBLE = {
    "family": "impossible_v0",
    "agents": 3,
    "formation": {"shapes": ["polygon"], "spacing": 2},
    "graph": {"kinds": ["complete"]},
    "obstacles": {"kind": "scatter", "count": 10, "radius": 5, "min_gap": 1, "lateral": 0},
    "start": {"center": [0, 14]},
    "gains": {"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10},
    "r_safe": 0.5,
}


@pytest.fixture(scope="module")
def small() -> bench.BenchResult:
    return bench.run(["random_sparse_v0", "corridor_v0"], episodes=3, seed=5, progress=False)


def test_families_are_listed_and_sampled_the_same_in_every_face():
    assert set(FAMILIES) <= set(fg.family_names())
    sc = fg.sample_scenario("random_dense_v0", seed=4)
    assert sc.to_json() == fg.sample_scenario("random_dense_v0", seed=4).to_json()
    assert sc.to_json() != fg.sample_scenario("random_dense_v0", seed=5).to_json()
    # simulate, parallel_env and BatchEnv take the drawn scenario as it is.
    tr = fg.simulate(sc)
    assert tr.p.shape[1] == sc.num_agents
    env = fg.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    assert len(obs) == sc.num_agents
    env.close()
    b = fg.BatchEnv(sc, num_envs=2)
    obs, _ = b.reset(seed=0)
    assert obs.shape[:2] == (2, sc.num_agents)
    with pytest.raises(fg.ScenarioError, match="is a scenario family"):
        fg.load_scenario("random_sparse_v0")


def test_an_impossible_family_is_a_clear_error_in_bounded_time(tmp_path):
    path = tmp_path / "impossible_v0.json"
    path.write_text(json.dumps(IMPOSSIBLE))
    t = time.perf_counter()
    with pytest.raises(fg.ScenarioError, match=r"no valid layout in max_draws = 1000 draws .* could not be placed"):
        bench.run([str(path)], ["paper"], episodes=1, progress=False)
    assert time.perf_counter() - t < 20
    with pytest.raises(fg.ScenarioError, match=r"obstacles\.count: lower bound 4 > upper bound 2"):
        fg.load_family(str(path)).from_json(
            json.dumps({**IMPOSSIBLE, "obstacles": {**IMPOSSIBLE["obstacles"], "count": [4, 2]}})
        )


def test_rows_columns_and_summary(small):
    rows = small.rows
    assert len(rows) == 2 * 3 * len(bench.CONTROLLERS)
    assert all(tuple(r) == bench.COLUMNS for r in rows)
    assert [r["controller"] for r in rows[: len(bench.CONTROLLERS)]] == list(bench.CONTROLLERS)
    # Each episode's layout is shared by all controllers.
    for e in range(3):
        same = {(r["n_agents"], r["n_obstacles"]) for r in rows if r["episode"] == e and r["family"] == "corridor_v0"}
        assert len(same) == 1
    for r in rows:
        assert r["seed"] == 5 + r["episode"]
        assert r["success"] == (r["time_to_converge"] is not None and r["collisions"] == 0)
        if r["controller"] == "zero":
            assert r["path_length"] == 0.0 and r["control_effort"] == 0.0 and not r["success"]
        if r["controller"] == "nominal_cbf":
            assert r["collisions"] == 0 and r["min_clearance"] >= 0.1 - 1e-9
    s = small.summary()
    assert [(x["family"], x["controller"]) for x in s][:2] == [
        ("random_sparse_v0", "paper"),
        ("random_sparse_v0", "paper_no_diffusion"),
    ]
    for x in s:
        lo, hi = x["success_rate"][1:]
        assert 0 <= lo <= x["success_rate"][0] <= hi <= 1
        m, h, n = x["path_length"]
        vals = [r["path_length"] for r in rows if r["family"] == x["family"] and r["controller"] == x["controller"]]
        assert (
            n == 3
            and m == pytest.approx(np.mean(vals))
            and h == pytest.approx(1.96 * np.std(vals, ddof=1) / np.sqrt(3))
        )
    md = small.markdown().splitlines()
    assert md[0].startswith(
        "| family | controller | n | success | collision | min clearance (m) | peak formation err (m)"
    )
    assert len(md) == 2 + len(s)


def test_same_seed_same_csv_with_one_and_all_workers(small):
    one = bench.run(["random_sparse_v0", "corridor_v0"], episodes=3, seed=5, workers=1, progress=False)
    assert one.csv() == small.csv()
    parsed = list(csv.DictReader(io.StringIO(small.csv())))
    assert len(parsed) == len(small.rows)
    assert float(parsed[0]["min_clearance"]) == small.rows[0]["min_clearance"]  # exact round trip


def test_ray_backend_gives_identical_rows(small):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        res = bench.run(["random_sparse_v0", "corridor_v0"], episodes=3, seed=5, backend="ray", progress=False)
        pol = bench.PolicyController("still", lambda obs: np.zeros((obs.shape[0], 2)))
        with_py = bench.run(["random_sparse_v0"], ["zero", pol], episodes=2, backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert res.csv() == small.csv()
    local = bench.run(["random_sparse_v0"], ["zero", pol], episodes=2, progress=False)
    assert with_py.csv() == local.csv()


def test_a_python_policy_runs_through_the_env_like_the_core_controller():
    still = bench.PolicyController("zero", lambda obs: np.zeros((obs.shape[0], 2)))
    py = bench.run(["corridor_v0"], [still], episodes=2, progress=False)
    core = bench.run(["corridor_v0"], ["zero"], episodes=2, progress=False)
    assert py.rows == core.rows  # same integrator path, bit for bit
    calls = []

    def toward_goal(obs):
        calls.append(obs.shape)
        return np.zeros((obs.shape[0], 2))

    shielded = bench.run(
        ["random_sparse_v0"], [bench.PolicyController("p", toward_goal, shield="cbf")], episodes=1, progress=False
    )
    assert shielded.rows[0]["controller"] == "p" and len(calls) == fg.sample_scenario("random_sparse_v0", 0).steps


def test_the_papers_two_claims_on_a_ci_sized_run():
    """Eq. (6)'s integral action and eq. (10)'s diffusion, each against the law without it.

    On random_sparse_v0 (seeds 0-7) the paper's law ends with a smaller centroid error than
    paper_no_integral, and a smaller peak formation error than paper_no_diffusion, as the paper
    claims. It is not always successful: in about half of the layouts it deadlocks in front of
    an obstacle that lies dead ahead (README, "Benchmarks"), which this test also pins.
    """
    res = bench.run(
        ["random_sparse_v0"], ["paper", "paper_no_integral", "paper_no_diffusion"], episodes=8, progress=False
    )
    by = {s["controller"]: s for s in res.summary()}
    assert by["paper"]["centroid_error_final"][0] < by["paper_no_integral"]["centroid_error_final"][0]
    assert by["paper"]["formation_error_peak"][0] < by["paper_no_diffusion"]["formation_error_peak"][0]
    assert by["paper_no_integral"]["success_rate"][0] == 0.0
    assert 0.2 <= by["paper"]["success_rate"][0] <= 0.8


def test_cli_bench_writes_rows_summary_and_plots(tmp_path, capsys):
    out = tmp_path / "b"
    rc = main(
        [
            "bench",
            "random_sparse_v0",
            "--episodes",
            "2",
            "--controllers",
            "paper,zero",
            "--out",
            str(out),
            "--quiet",
            "--trajectories",
            "1",
        ]
    )
    assert rc == 0
    for f in [
        "rows.csv",
        "rows.json",
        "summary.md",
        "summary.json",
        "config.json",
        "box_random_sparse_v0.png",
        "trajectories_random_sparse_v0.png",
    ]:
        assert (out / f).stat().st_size > 0, f
    rows = list(csv.DictReader(open(out / "rows.csv")))
    assert [r["controller"] for r in rows] == ["paper", "zero", "paper", "zero"]
    assert json.loads((out / "config.json").read_text())["episodes"] == 2
    assert "| random_sparse_v0 | zero | 2 |" in capsys.readouterr().out
    assert (
        main(["bench", "random_sparse_v0", "--controllers", "paper,bogus", "--quiet", "--no-plot", "--out", str(out)])
        == 2
    )
    assert "unknown controller 'bogus'" in capsys.readouterr().err


def test_paper_no_diffusion_needs_the_error_controlled_integrator():
    """Why the bench families use dopri5: ualpha = c_alpha / d applied directly is stiff, and
    fixed-step RK4 jumps through an obstacle on this dense layout where dopri5 does not."""
    sc = fg.sample_scenario("random_dense_v0", seed=2)
    assert sc.to_dict()["sim"]["integrator"] == "dopri5"
    exact = fg.simulate(sc, controller="paper_no_diffusion")
    assert exact.metrics["collisions"] == [] and exact.metrics["min_clearance_overall"] > 0.4
    rk4 = fg.simulate(sc, controller="paper_no_diffusion", sim={"integrator": "rk4"})
    assert len(rk4.metrics["collisions"]) > 0


def test_cli_runs_a_python_policy_named_as_module_and_function(tmp_path, monkeypatch, capsys):
    monkeypatch.syspath_prepend(os.path.dirname(__file__))
    out = tmp_path / "p"
    rc = main(
        [
            "bench",
            "corridor_v0",
            "--episodes",
            "1",
            "--controllers",
            "zero,py:policies:still:cbf",
            "--out",
            str(out),
            "--quiet",
            "--no-plot",
        ]
    )
    assert rc == 0
    rows = list(csv.DictReader(open(out / "rows.csv")))
    assert [r["controller"] for r in rows] == ["zero", "still+cbf"]
    # Standing still under the CBF shield is standing still.
    assert rows[0]["path_length"] == rows[1]["path_length"] == "0.0"
    assert (
        main(["bench", "corridor_v0", "--controllers", "py:policies", "--quiet", "--no-plot", "--out", str(out)]) == 2
    )
    assert "must look like py:module:function" in capsys.readouterr().err


def test_paper_no_diffusion_with_dopri5_is_the_converged_sliding_solution():
    """paper_no_diffusion rides the annulus rim (a sliding mode, hundreds of crossings). RK4's
    peak formation error converges as h -> 0 toward the dopri5 figure, which is what the
    bench families use; at the default h = 1.25 ms it is 70% too high."""

    def fpeak(**sim):
        return fg.simulate("paper_fig1_v0", controller="paper_no_diffusion", sim=sim).metrics["formation_error_peak"]

    fine = [fpeak(integrator="rk4", substeps=s) for s in (8, 32, 128)]
    dp = fpeak(integrator="dopri5")
    assert fine[0] > fine[1] > fine[2]  # converging from above
    assert abs(dp - fine[2]) < 0.005 * dp
    assert fine[0] > 1.5 * dp
