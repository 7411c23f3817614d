"""Envs on a scenario family: a new layout at every reset, the same in every face."""

from __future__ import annotations

import json
import pickle

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import formation_gym as fg

FAM = "random_n4_v0"


def test_parallel_env_draws_the_layout_of_the_reset_seed():
    env = fg.parallel_env(FAM, max_cycles=40)
    obs, _ = env.reset(seed=3)
    assert env.scenario.to_json() == fg.sample_scenario(FAM, 3).to_json()
    assert env.positions().tolist() == [a["position"] for a in env.scenario.to_dict()["agents"]]
    first = env.scenario.to_json()
    while env.agents:
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    env.reset()
    assert env.scenario.to_json() != first
    assert obs["agent_0"].shape == env.observation_space("agent_0").shape == (4 + 7 * 3 + 3 * 2,)
    frame = fg.parallel_env(FAM, render_mode="rgb_array")
    frame.reset(seed=1)
    assert frame.render().shape == (400, 400, 3)


def test_a_family_env_passes_the_pettingzoo_api_test_and_pickles():
    env = fg.parallel_env(FAM, max_cycles=60)
    parallel_api_test(env, num_cycles=200)
    env2 = pickle.loads(pickle.dumps(env))
    env2.reset(seed=5)
    assert env2.scenario.to_json() == fg.sample_scenario(FAM, 5).to_json()


def test_batch_env_gives_env_b_the_layout_of_seed_plus_b():
    b = fg.BatchEnv(FAM, num_envs=3, max_cycles=20)
    b.reset(seed=10)
    for k in range(3):
        assert b.scenario_of(k).to_json() == fg.sample_scenario(FAM, 10 + k).to_json()
    for _ in range(21):
        b.step(np.zeros((3, 4, 2)))
    assert all(b.scenario_of(k).to_json() != fg.sample_scenario(FAM, 10 + k).to_json() for k in range(3))
    vec = gym.make_vec("formation_gym/Formation-v0", num_envs=2, vectorization_mode="vector_entry_point", scenario=FAM)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, 4 * 4 + 4 + 3 * 3)  # state: p, zeta, gamma, goal, obstacles
    vec.close()


def test_a_family_whose_shape_varies_is_refused_with_the_field():
    with pytest.raises(
        fg.ScenarioError,
        match=r"agents: an env that draws its layouts from a family needs a fixed number of robots, got \[3, 6\]",
    ):
        fg.parallel_env("random_sparse_v0")
    with pytest.raises(fg.ScenarioError, match="obstacles.count"):
        fg.BatchEnv(
            fg.Family.from_json(fg.load_family(FAM).to_json().replace('"count": 3', '"count": [2, 3]')), num_envs=2
        )


def test_a_family_given_as_a_dict_is_a_family_in_every_face():
    import json

    doc = json.loads(fg.load_family("random_n4_v0").to_json())
    named, given = fg.parallel_env("random_n4_v0"), fg.parallel_env(doc)
    for seed in (3, 4):
        a, b = named.reset(seed=seed)[0], given.reset(seed=seed)[0]
        assert all(np.array_equal(a[k], b[k]) for k in a)
    assert (
        fg.BatchEnv(doc, num_envs=2).reset(seed=5)[0].tobytes()
        == fg.BatchEnv("random_n4_v0", num_envs=2).reset(seed=5)[0].tobytes()
    )


def test_a_drawn_layout_carries_its_exact_step_policy_through_json():
    # A family's layouts wait for the exact step's threshold each episode (their graph may
    # change at every reset); a fixed scenario does not. The setting travels in the JSON, so a
    # saved layout replays the bench's and the family env's run bit for bit.
    drawn = fg.sample_scenario("random_sparse_v0", 3)
    assert '"exact_amortize":true' in drawn.to_json().replace(" ", "")
    assert "exact_amortize" not in fg.load_scenario("paper_fig1_v0").to_json()
    again = fg.Scenario.from_json(drawn.to_json())
    a, b = fg.simulate(drawn), fg.simulate(again)
    assert a.p.tobytes() == b.p.tobytes() and a.zeta.tobytes() == b.zeta.tobytes()
    eager = fg.simulate(drawn, sim={"exact_amortize": False})
    assert eager.p.tobytes() != a.p.tobytes()  # the policy changes which steps are exact
    assert np.abs(eager.p - a.p).max() < 1e-6


def test_neighbour_slots_give_every_layout_of_a_varying_family_one_observation_size():
    # random_dense_v0's graphs have degree 1-5: with 5 slots every layout's observation is
    # 4 + 5 x 7 + 2 x 3 = 45 numbers, the unpadded one with zero slots after its own.
    dims = set()
    for seed in range(12):
        sc = fg.sample_scenario("random_dense_v0", seed)
        plain = fg.parallel_env(sc)
        padded = fg.parallel_env(sc, neighbour_slots=5)
        o, _ = plain.reset(seed=0)
        q, _ = padded.reset(seed=0)
        d = plain.spec["obs_blocks"][2]["slots"]
        for a in plain.agents:
            assert q[a].shape == (45,)
            np.testing.assert_array_equal(q[a][: 4 + 7 * d], o[a][: 4 + 7 * d])
            assert not q[a][4 + 7 * d : 39].any()
            np.testing.assert_array_equal(q[a][39:], o[a][4 + 7 * d :])
        dims.add(d)
    assert len(dims) > 1  # the layouts' own sizes differ
    with pytest.raises(fg.OptionsError, match=r"neighbour_slots: must be in \[3, 10000\] .* got 2"):
        fg.BatchEnv("random_n4_v0", 2, neighbour_slots=2)
    assert fg.BatchEnv("random_n4_v0", 2, neighbour_slots=5).obs.shape == (2, 4, 45)


def test_every_shipped_family_states_its_safe_success_limits():
    # The paper's scales: half of R_safe from every obstacle, half the shortest formation edge.
    names = fg.family_names()
    assert {"random_n4_v0", "random_sparse_v0", "random_dense_v0", "random_large_v0", "corridor_v0"} <= set(names)
    for name in names:
        spec = json.loads(fg.load_family(name).to_json())
        assert spec["metrics"]["safe_clearance_ratio"] == 0.5, name
        assert spec["metrics"]["safe_formation_ratio"] == 0.5, name
