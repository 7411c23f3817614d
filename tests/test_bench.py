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
from formation_gym.errors import LimitError, OptionsError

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
        if r["controller"] == "nominal_cbf_rsafe":
            assert r["collisions"] == 0 and r["min_clearance"] >= 0.5 - 1e-9
        # safe_success is success with the clearance and formation limits on top.
        assert not r["safe_success"] or (r["success"] and r["min_clearance"] >= 0.25)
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
        "| family | controller | n | success | safe success | collision | min clearance (m) | peak formation err (m)"
    )
    assert len(md) == 2 + len(s)


def test_same_seed_same_csv_with_one_and_all_workers(small):
    one = bench.run(["random_sparse_v0", "corridor_v0"], episodes=3, seed=5, workers=1, progress=False)
    assert one.csv() == small.csv()
    parsed = list(csv.DictReader(io.StringIO(small.csv())))
    assert len(parsed) == len(small.rows)
    assert float(parsed[0]["min_clearance"]) == small.rows[0]["min_clearance"]  # exact round trip


def test_ray_backend_gives_identical_rows(small, tmp_path):
    ray = pytest.importorskip("ray")
    pol = bench.PolicyController("still", lambda obs: np.zeros((obs.shape[0], 2)))
    local = bench.run(["random_sparse_v0"], ["zero", pol], episodes=2, progress=False)
    # A run interrupted locally, resumed on Ray.
    out = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt):
        steps = fg.sample_scenario("random_sparse_v0", 0).steps
        interrupted = bench.PolicyController("still", InterruptAt(steps + 100))  # in episode 1
        bench.run(["random_sparse_v0"], ["zero", interrupted], episodes=2, progress=False, out=str(out))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        res = bench.run(["random_sparse_v0", "corridor_v0"], episodes=3, seed=5, backend="ray", progress=False)
        with_py = bench.run(["random_sparse_v0"], ["zero", pol], episodes=2, backend="ray", progress=False)
        resumed = bench.run(
            ["random_sparse_v0"], ["zero", pol], episodes=2, backend="ray", progress=False, out=str(out), resume=True
        )
    finally:
        ray.shutdown()
    assert res.csv() == small.csv()
    assert with_py.csv() == local.csv()
    assert resumed.csv() == local.csv() and 0 < resumed.config["resumed_episodes"] < 4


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
    an obstacle that lies dead ahead (the docs' Controllers and the bench page), which this test also pins.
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
    rows = list(csv.DictReader((out / "rows.csv").read_text().splitlines()))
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
    # RK4 everywhere: the exact free-space steps would take over away from the annuli.
    rk4 = fg.simulate(sc, controller="paper_no_diffusion", sim={"integrator": "rk4", "exact_free_space": False})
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
    rows = list(csv.DictReader((out / "rows.csv").read_text().splitlines()))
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
    bench families use; at the default h = 1.25 ms it is 27% too high."""

    def fpeak(**sim):
        # Without the exact free-space steps, which also turns off the sliding treatment:
        # paper_no_diffusion's switch is of first order (alpha drives p), so the rim is followed
        # by located crossings and the chattering RK4 fallback, and dopri5's figure is itself a
        # chattering solution (5,581 fallback steps) that RK4's converges to (0.799, 0.660, 0.630
        # at 8, 32, 128 substeps against 0.632). With it on, the rim is integrated as its
        # Filippov motion (0.617 at each of these steps; tests/test_integration_sliding.py).
        sim = {"exact_free_space": False, **sim}
        return fg.simulate("paper_fig1_v0", controller="paper_no_diffusion", sim=sim).metrics["formation_error_peak"]

    fine = [fpeak(integrator="rk4", substeps=s) for s in (8, 32, 128)]
    dp = fpeak(integrator="dopri5")
    assert fine[0] > fine[1] > fine[2]  # converging from above
    assert abs(dp - fine[2]) < 0.005 * dp
    assert fine[0] > 1.2 * dp


# --- streaming, resume, interruption ----------------------------------------------------------


def journal_rows(out) -> list[dict]:
    """The finished rows in a run's journal (header and a torn last line left out)."""
    path = out / "journal.jsonl"
    if not path.exists():
        return []
    return [json.loads(line)["row"] for line in path.read_text().splitlines()[1:] if line.endswith("}")]


def zero_policy(obs):
    return np.zeros((obs.shape[0], 2))


class InterruptAt:
    """A still policy that raises KeyboardInterrupt (as Ctrl-C would) at its n-th call."""

    def __init__(self, n: int) -> None:
        self.n, self.calls = n, 0

    def __call__(self, obs):
        self.calls += 1
        if self.calls == self.n:
            raise KeyboardInterrupt
        return zero_policy(obs)


RESUME_RUN = dict(families=["corridor_v0"], episodes=4, seed=11, progress=False)


def resume_controllers(policy) -> list:
    return ["paper", "zero", bench.PolicyController("still", policy, shield="cbf")]


@pytest.fixture(scope="module")
def uninterrupted() -> bench.BenchResult:
    return bench.run(controllers=resume_controllers(zero_policy), **RESUME_RUN)


class NotesRowsOnDisk:
    """A still policy that notes, at the first step of each episode, how many rows are on disk."""

    def __init__(self, out, steps: int) -> None:
        self.out, self.steps, self.calls, self.on_disk = out, steps, 0, []

    def __call__(self, obs):
        if self.calls % self.steps == 0:
            self.on_disk.append(len(journal_rows(self.out)))
        self.calls += 1
        return zero_policy(obs)


def test_rows_stream_to_the_journal_as_episodes_finish(tmp_path):
    out = tmp_path / "run"
    steps = {fg.sample_scenario("corridor_v0", s).steps for s in (11, 12, 13)}
    assert len(steps) == 1
    policy = NotesRowsOnDisk(out, steps.pop())
    res = bench.run(
        ["corridor_v0"], [bench.PolicyController("still", policy)], episodes=3, seed=11, progress=False, out=str(out)
    )
    # Episode e of the policy starts with the rows of episodes 0 .. e-1 on disk.
    assert policy.on_disk == [0, 1, 2]
    assert journal_rows(out) == res.rows  # exact, through JSON
    assert (out / "rows.csv").read_text() == res.csv()  # the last checkpoint is the whole run


def test_an_unwritable_out_is_found_before_any_episode_runs(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    calls = []

    def policy(obs):
        calls.append(1)
        return zero_policy(obs)

    with pytest.raises(OSError, match=r"out: cannot write to .*file/sub"):
        bench.run(["corridor_v0"], ["zero", bench.PolicyController("p", policy)], episodes=2, out=str(blocker / "sub"))
    assert calls == []


def test_an_interrupted_run_keeps_its_rows_and_resumes_to_the_same_csv(tmp_path, uninterrupted):
    out = tmp_path / "run"
    steps = fg.sample_scenario("corridor_v0", 11).steps
    with pytest.raises(bench.BenchInterrupted, match=r"interrupted: \d+ of 12 episodes saved in .*journal.jsonl"):
        # Ctrl-C in the middle of the policy's second episode.
        bench.run(controllers=resume_controllers(InterruptAt(steps + 100)), out=str(out), **RESUME_RUN)
    saved = journal_rows(out)
    assert 1 <= len(saved) < 12
    by_key = {(r["episode"], r["controller"]): r for r in uninterrupted.rows}
    assert all(r == by_key[(r["episode"], r["controller"])] for r in saved)
    assert ("still" in {r["controller"] for r in saved}) and (1, "still") not in {
        (r["episode"], r["controller"]) for r in saved
    }
    # The checkpointed rows.csv is a whole CSV of the finished rows, in job order.
    partial = list(csv.DictReader((out / "rows.csv").read_text().splitlines()))
    order = [(r["episode"], r["controller"]) for r in uninterrupted.rows]
    keys = [(int(r["episode"]), r["controller"]) for r in partial]
    assert sorted(keys, key=order.index) == keys and len(keys) == len(saved)

    # Starting afresh over it would lose those rows: refused; another run's arguments: refused.
    with pytest.raises(OptionsError, match=r"holds an unfinished run \(\d+ of 12 episodes done\); resume it"):
        bench.run(controllers=resume_controllers(zero_policy), out=str(out), **RESUME_RUN)
    with pytest.raises(OptionsError, match=r"is of another run \(episodes 4 -> 5\)"):
        bench.run(
            controllers=resume_controllers(zero_policy), out=str(out), resume=True, **{**RESUME_RUN, "episodes": 5}
        )

    ran = []

    def counting(obs):
        ran.append(1)
        return zero_policy(obs)

    res = bench.run(controllers=resume_controllers(counting), out=str(out), resume=True, **RESUME_RUN)
    assert res.csv() == uninterrupted.csv()
    assert res.config["resumed_episodes"] == len(saved)
    done_still = sum(r["controller"] == "still" for r in saved)
    assert len(ran) == (4 - done_still) * steps  # finished episodes are not run again
    res.write(str(out), plots=False)
    assert (out / "rows.csv").read_text() == uninterrupted.csv()  # byte for byte
    assert not (out / "journal.jsonl").exists()  # complete and reported


def test_a_line_torn_by_a_crash_is_dropped_and_its_episode_rerun(tmp_path, uninterrupted):
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        bench.run(controllers=resume_controllers(InterruptAt(5)), out=str(out), **RESUME_RUN)
    with open(out / "journal.jsonl", "a") as f:
        f.write('{"job": 2, "row": {"family": "corr')  # a crash in the middle of a write
    res = bench.run(controllers=resume_controllers(zero_policy), out=str(out), resume=True, **RESUME_RUN)
    assert res.csv() == uninterrupted.csv()
    lines = (out / "journal.jsonl").read_text().splitlines()
    assert all(json.loads(line) for line in lines)  # the torn line is gone, no line is corrupt


def test_resume_without_a_journal_starts_afresh(tmp_path, uninterrupted):
    res = bench.run(controllers=resume_controllers(zero_policy), out=str(tmp_path / "new"), resume=True, **RESUME_RUN)
    assert res.csv() == uninterrupted.csv() and res.config["resumed_episodes"] == 0


def test_json_reports_are_strict_json(tmp_path):
    """One episode has no confidence interval (nan): null in summary.json, not NaN."""
    res = bench.run(["random_sparse_v0"], ["paper"], episodes=1, progress=False)
    res.write(str(tmp_path), plots=False)

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    for f in ("rows.json", "summary.json", "config.json"):
        json.loads((tmp_path / f).read_text(), parse_constant=refuse)
    assert json.loads((tmp_path / "summary.json").read_text())[0]["path_length"][1] is None


def test_bench_settings_are_option_errors_with_their_name():
    for kw, match in [
        ({"episodes": 0}, r"episodes: must be >= 1, got 0"),
        ({"episodes": -2}, r"episodes: must be >= 1, got -2"),
        ({"workers": -1}, r"workers: must be >= 0, got -1"),
        ({"seed": -1}, r"seed: must be in \[0, 18446744073709551615\], got -1"),
        ({"seed": 2**64 - 1, "episodes": 2}, r"seed: seed \+ episodes - 1 must be <= "),
        ({"backend": "dask"}, r"backend: must be 'local' or 'ray'"),
        ({"resume": True}, r"resume: needs out"),
    ]:
        with pytest.raises(OptionsError, match=match):
            bench.run(["corridor_v0"], ["zero"], **{"episodes": 1, **kw})
    with pytest.raises(LimitError, match=r"threads: must be <= 256"):
        bench.run(["corridor_v0"], ["zero"], episodes=1, workers=10**6, progress=False)
    with pytest.raises(OptionsError, match=r"options.shield"):
        bench.run(["corridor_v0"], [bench.PolicyController("p", zero_policy, shield="cbff")], episodes=1)


# --- policies trained on a family env ---------------------------------------------------------


def test_a_policy_trained_on_a_family_env_is_evaluated_in_that_env():
    """On random_n4_v0 the family env has 31 observations per robot whatever the graph; a
    layout's own env has 24 on ring graphs. The bench gives a policy the family's layout."""
    from formation_gym import _core

    fam = fg.load_family("random_n4_v0")
    own = {_core.Env(fam.sample(s)[0], {}).obs_dim for s in range(20, 26)}
    family_dim = _core.Env(fam, {}).obs_dim
    assert family_dim == 31 and own == {24, 31}  # the seeds cover both graph kinds
    shapes = set()
    weights = np.zeros((family_dim, 2))  # a linear policy trained on the family env, whose weights are 0

    def trained(obs):
        shapes.add(obs.shape)
        return obs @ weights  # fails on 24 observations

    py = bench.run(["random_n4_v0"], [bench.PolicyController("zero", trained)], episodes=6, seed=20, progress=False)
    assert shapes == {(4, 31)}
    # The rows are the reference path's, bit for bit (a layout drawn by the env's reset is the
    # family's sample of that seed).
    core = bench.run(["random_n4_v0"], ["zero"], episodes=6, seed=20, progress=False)
    assert py.rows == core.rows
    # The mode reaches the env: a zero residual on the paper's law is the paper's law (the same
    # metrics; the integrator's work differs, as the env stops at every step).
    paper = bench.run(["random_n4_v0"], ["paper"], episodes=2, seed=20, progress=False)
    residual = bench.run(
        ["random_n4_v0"],
        [bench.PolicyController("paper", trained, mode="residual")],
        episodes=2,
        seed=20,
        progress=False,
    )
    drop = lambda rows: [{k: v for k, v in r.items() if k != "rhs_evals"} for r in rows]  # noqa: E731
    assert drop(residual.rows) == drop(paper.rows)


def test_a_diverged_policy_episode_is_a_failed_row_not_a_failed_bench(monkeypatch):
    from formation_gym.bench import episodes

    real = episodes.policy_env

    class Diverging:
        def __init__(self, env):
            self.env, self.n = env, 0

        def __getattr__(self, name):
            return getattr(self.env, name)

        def step(self, a):
            self.n += 1
            if self.n == 50:
                raise fg.SimulationError("integration diverged at t = 0.5: step size underflow")
            self.env.step(a)

    monkeypatch.setattr(episodes, "policy_env", lambda *a: Diverging(real(*a)))
    res = bench.run(["corridor_v0"], [bench.PolicyController("p", zero_policy)], episodes=2, progress=False)
    assert [r["error"] for r in res.rows] == ["integration diverged at t = 0.5: step size underflow"] * 2
    assert not any(r["success"] for r in res.rows)


# --- safe_success: hand-made episodes at the limits' edges ----------------------------------

# Two robots in formation at the goal stay put under the law (u_f = u_g = zeta = 0, no annulus
# in reach), so the episode's clearance and formation error are the start's, exactly.
EDGE = 2.0**-40


def still_pair(obstacle_radius: float | None = None, spread: float = 1.0, **metrics) -> fg.Scenario:
    """Robots at (-spread, 0) and (spread, 0) for offsets (-1, 0), (1, 0) (shortest edge 2 m,
    centroid at the goal); R_safe 0.125 m, so an obstacle at (1, 1) of radius 0.75 (clearance
    0.25 m) does not act."""
    obstacles = [] if obstacle_radius is None else [{"center": [1.0, 1.0], "radius": obstacle_radius}]
    return fg.load_scenario(
        {
            "name": "still_pair",
            "agents": [{"position": [-spread, 0.0]}, {"position": [spread, 0.0]}],
            "formation": {"offsets": [[-1.0, 0.0], [1.0, 0.0]]},
            "graph": {"edges": [[0, 1]]},
            "obstacles": obstacles,
            "gains": {"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10},
            "r_safe": 0.125,
            "sim": {"dt": 0.01, "t_final": 2.0},
            "metrics": metrics,
        }
    )


def law_row(sc: fg.Scenario) -> dict:
    """The bench row of the paper's law on ``sc`` (steer with a zero action is the law),
    through the same env and row code as a policy's bench episode."""
    env = fg._core.Env(
        sc, {"mode": "steer", "record_metrics": True, "terminate_on_success": False, "terminate_on_collision": False}
    )
    env.reset(0)
    while not env.truncated:
        env.step(np.zeros((2, 2)))
    return env.episode_row("hand", "paper", 0, 0, 1)


def env_safe_success(sc: fg.Scenario) -> tuple[bool, bool]:
    """(success, safe_success) of the env's first step on ``sc`` under the law."""
    env = fg.parallel_env(sc, mode="steer")
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    return infos["agent_0"]["success"], infos["agent_0"]["safe_success"]


def test_safe_success_clearance_edge():
    # Limit 2 x 0.125 = 0.25 m; clearance 1 - 0.75 = 0.25 m exactly: safe at the edge.
    at = law_row(still_pair(0.75, safe_clearance_ratio=2.0))
    assert at["min_clearance"] == 0.25 and at["formation_error_peak"] < 1e-12 and at["success"]
    assert at["safe_success"]
    inside = law_row(still_pair(0.75 + EDGE, safe_clearance_ratio=2.0))
    assert inside["min_clearance"] < 0.25 and inside["success"] and not inside["safe_success"]
    assert env_safe_success(still_pair(0.75, safe_clearance_ratio=2.0)) == (True, True)
    assert env_safe_success(still_pair(0.75 + EDGE, safe_clearance_ratio=2.0)) == (True, False)
    # A looser limit admits it again; no obstacle at all is clear of every obstacle.
    assert law_row(still_pair(0.75 + EDGE, safe_clearance_ratio=1.0))["safe_success"]
    assert law_row(still_pair(None, safe_clearance_ratio=2.0))["safe_success"]


def test_safe_success_formation_edge():
    # Limit 0.5 x 2 m = 1 m; the pair starts 1 m out of formation (error 1.0 exactly, then it
    # decays): safe at the edge, not a hair past it.
    at = law_row(still_pair(spread=1.5, safe_formation_ratio=0.5))
    assert at["formation_error_peak"] == 1.0 and at["success"] and at["safe_success"]
    past = law_row(still_pair(spread=1.5 + 2 * EDGE, safe_formation_ratio=0.5))
    assert past["formation_error_peak"] > 1.0 and past["success"] and not past["safe_success"]
    env = fg.parallel_env(still_pair(spread=1.5 + 2 * EDGE, safe_formation_ratio=0.5), mode="steer")
    env.reset(seed=0)
    while env.agents:
        *_, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert infos["agent_0"]["success"] and not infos["agent_0"]["safe_success"]
    assert env_safe_success(still_pair(spread=1.5, safe_formation_ratio=0.5))[1] is False  # not converged yet
    assert law_row(still_pair(spread=1.5 + 2 * EDGE, safe_formation_ratio=0.51))["safe_success"]


def test_safe_success_needs_success_and_its_limits_are_checked():
    # Without convergence (the horizon too short for the formation to close) there is no
    # safe success, whatever the limits.
    sc = fg.load_scenario({**json.loads(still_pair(spread=1.5).to_json()), "sim": {"dt": 0.01, "t_final": 0.1}})
    row = law_row(sc)
    assert not row["success"] and not row["safe_success"]
    for field, bad in (("safe_clearance_ratio", -0.1), ("safe_formation_ratio", float("nan"))):
        with pytest.raises(fg.ScenarioError, match=rf"metrics\.{field}: must be in \[0, 1000000\]"):
            still_pair(**{field: bad})
