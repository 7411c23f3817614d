"""Loading, validation errors (one test per rule), determinism, the paper's scenarios."""

import copy
import json
import math
import pickle

import numpy as np
import pytest

import formation_gym as fg
from formation_gym import ScenarioError


@pytest.fixture
def base():
    return fg.load_scenario("paper_fig1_v0").to_dict()


def check(d, *needles):
    with pytest.raises(ScenarioError) as e:
        fg.load_scenario(d)
    msg = str(e.value)
    for s in needles:
        assert s in msg, msg
    return msg


def test_names_paths_and_dicts_load_the_same(tmp_path):
    a = fg.load_scenario("paper_fig1_v0")
    b = fg.load_scenario("paper_fig1_v0.json")
    p = tmp_path / "s.json"
    p.write_text(a.to_json())
    c = fg.load_scenario(str(p))
    d = fg.load_scenario(a.to_dict())
    assert a.to_json() == b.to_json() == c.to_json() == d.to_json()
    assert set(fg.builtin_names()) >= {"paper_fig1_v0", "paper_fig2_v0"}


def test_unknown_name_lists_the_builtins():
    check("no_such_scenario_v9", "no_such_scenario_v9", "paper_fig1_v0")


def test_malformed_json(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"name": "x", "agents": [')
    check(str(p), "agents", "EOF", "line 1")


def test_unknown_field(base):
    base["gains"]["c_q"] = 1.0
    check(base, "gains", "unknown field `c_q`")


def test_unknown_top_level_field(base):
    base["obstacle"] = []
    check(base, "unknown field `obstacle`")


def test_wrong_position_length(base):
    base["agents"][1]["position"] = [1.0, 2.0, 3.0]
    check(base, "agents[1].position")


def test_wrong_offsets_count(base):
    base["formation"]["offsets"] = base["formation"]["offsets"][:2]
    check(base, "formation.offsets", "expected 3", "got 2")


def test_wrong_weights_count(base):
    base["graph"]["weights"] = [1.0]
    check(base, "graph.weights", "expected 3", "got 1")


@pytest.mark.parametrize("value, shown", [(math.nan, "NaN"), (math.inf, "got inf"), (-math.inf, "got -inf")])
def test_non_finite_number(base, value, shown):
    base["obstacles"][0]["center"][1] = value
    check(base, "obstacles[0].center[1]", "finite", shown)


def test_non_finite_gain(base):
    base["gains"]["c_f"] = math.nan
    check(base, "gains.c_f", "NaN")


def test_non_positive_radius(base):
    base["obstacles"][1]["radius"] = -0.5
    check(base, "obstacles[1].radius", "> 0", "-0.5")


@pytest.mark.parametrize("gain", ["c_f", "c_p", "c_alpha", "c_zeta"])
def test_non_positive_gain(base, gain):
    base["gains"][gain] = 0.0
    check(base, f"gains.{gain}", "> 0", "got 0")


def test_negative_integral_gain(base):
    base["gains"]["c_i"] = -0.1
    check(base, "gains.c_i", ">= 0", "-0.1")


def test_non_positive_r_safe(base):
    base["r_safe"] = 0
    check(base, "r_safe", "> 0")


def test_agent_inside_obstacle_names_agent_and_obstacle(base):
    base["agents"][2]["position"] = [1.2, 4.1]
    check(base, "agents[2].position", "agent 2", "obstacles[1]", "radius 0.75")


def test_disconnected_graph(base):
    base["graph"] = {"edges": [[0, 1]]}
    check(base, "graph", "not connected", "[2]")


def test_edge_to_missing_agent(base):
    base["graph"]["edges"][2] = [0, 3]
    check(base, "graph.edges[2]", "agent 3", "3 agents")


def test_negative_agent_index(base):
    base["graph"]["edges"][2] = [0, -1]
    check(base, "graph.edges[2][1]", "negative")


def test_duplicate_edge(base):
    base["graph"]["edges"][2] = [1, 0]
    check(base, "graph.edges[2]", "duplicates graph.edges[0]")


def test_self_loop(base):
    base["graph"]["edges"][2] = [2, 2]
    check(base, "graph.edges[2]", "self-loop")


def test_non_positive_weight(base):
    base["graph"]["weights"] = [1, 0, 1]
    check(base, "graph.weights[1]", "> 0", "got 0")


def test_bad_time_stepping(base):
    b = copy.deepcopy(base)
    b["sim"]["dt"] = -0.01
    check(b, "sim.dt", "> 0")
    b = copy.deepcopy(base)
    b["sim"]["t_final"] = 1.005
    check(b, "sim.t_final", "multiple of sim.dt")
    b = copy.deepcopy(base)
    b["sim"]["substeps"] = 0
    check(b, "sim.substeps")
    b = copy.deepcopy(base)
    b["sim"]["integrator"] = "euler"
    check(b, "sim.integrator", "euler")


def test_huge_horizon_is_refused_not_allocated(base):
    base["sim"]["t_final"] = 1e9
    check(base, "sim.t_final", "limit")


def test_overrides_merge_and_are_validated():
    tr = fg.simulate("paper_fig1_v0", sim={"t_final": 1.0})
    assert tr.t[-1] == pytest.approx(1.0) and tr.p.shape == (101, 3, 2)
    with pytest.raises(ScenarioError, match="gains.c_f"):
        fg.simulate("paper_fig1_v0", gains={"c_f": -1})


def test_trajectory_arrays_and_metrics_shapes():
    tr = fg.simulate("paper_fig2_v0", sim={"t_final": 2.0})
    T = 201
    assert tr.t.shape == (T,) and tr.p.shape == (T, 3, 2) and tr.zeta.shape == (T, 3, 2)
    assert tr.gamma.shape == (T, 2)
    assert all(a.dtype == np.float64 for a in (tr.t, tr.p, tr.zeta, tr.gamma))
    np.testing.assert_array_equal(tr.p[0], np.array([a["position"] for a in tr.scenario.to_dict()["agents"]]))
    m = tr.metrics
    for key in (
        "formation_error_final",
        "centroid_distance_final",
        "min_clearance",
        "annulus_events",
        "collisions",
        "assumption_2_1_violations",
        "control_effort",
        "time_to_converge",
    ):
        assert key in m
    assert np.array(m["min_clearance"]).shape == (3, 2)
    json.dumps(m)  # metrics are plain JSON


def test_same_scenario_bit_identical_trajectories():
    for integ in ("rk4", "dopri5"):
        a = fg.simulate("paper_fig1_v0", sim={"integrator": integ})
        b = fg.simulate("paper_fig1_v0", sim={"integrator": integ})
        assert a.p.tobytes() == b.p.tobytes() and a.zeta.tobytes() == b.zeta.tobytes()
        assert a.metrics == b.metrics


def test_progress_bar_does_not_change_the_result():
    a = fg.simulate("paper_fig1_v0", sim={"t_final": 5.0})
    b = fg.simulate("paper_fig1_v0", sim={"t_final": 5.0}, progress=True)
    assert a.p.tobytes() == b.p.tobytes()


def test_scenario_pickles():
    sc = fg.load_scenario("paper_fig2_v0")
    assert pickle.loads(pickle.dumps(sc)).to_json() == sc.to_json()


def _centroid_min_dist(tr, c):
    return np.linalg.norm(tr.p.mean(axis=1) - np.asarray(c), axis=1).min()


def test_paper_fig1_behaviour():
    tr = fg.simulate("paper_fig1_v0")
    m, mc = tr.metrics, np.array(tr.metrics["min_clearance"])
    r = tr.scenario.to_dict()["r_safe"]
    entered = {(e["agent"], e["obstacle"]) for e in m["annulus_events"] if e["kind"] == "enter"}
    assert entered == {(0, 0), (0, 1)}
    assert (mc[0] <= r).all() and (mc[1:] > r).all() and (mc > 0).all()
    assert m["collisions"] == []
    assert m["formation_error_final"] < 1e-3 and m["centroid_distance_final"] < 1e-3


def test_paper_fig2_behaviour():
    tr = fg.simulate("paper_fig2_v0")
    m = tr.metrics
    entered = {(e["agent"], e["obstacle"]) for e in m["annulus_events"] if e["kind"] == "enter"}
    assert entered == {(0, 0), (1, 1)}
    o1 = tr.scenario.to_dict()["obstacles"][0]
    assert _centroid_min_dist(tr, o1["center"]) < o1["radius"]
    assert m["collisions"] == []
    assert m["formation_error_final"] < 1e-3 and m["centroid_distance_final"] < 1e-3


def test_collision_is_detected_and_reported():
    # Remove the barrier's strength: the group drives straight through O1.
    d = fg.load_scenario("paper_fig1_v0").to_dict()
    d["agents"] = [{"position": [4.0, 9.0]}, {"position": [4.0, 12.0]}, {"position": [2.0, 9.0]}]
    d["gains"]["c_alpha"] = 1e-6
    m = fg.simulate(d, sim={"t_final": 5.0}).metrics
    assert any(c["agent"] == 0 and c["obstacle"] == 0 and c["depth"] > 0.1 for c in m["collisions"]), m["collisions"]
    assert m["min_clearance_overall"] < 0
