"""The PettingZoo env (formation_v0) and the Gymnasium single-agent env."""

import pickle
import time

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test

import formation_gym as fg
from formation_gym import ActionError
from formation_gym.envs import formation_v0
from formation_gym.errors import OptionsError, PreconditionError

SCENARIOS = ["paper_fig1_v0", "paper_fig2_v0"]
MODES = [
    dict(mode="replace"),
    dict(mode="residual"),
    dict(mode="replace", shield="paper"),
    dict(mode="replace", shield="cbf"),
    dict(mode="residual", shield="cbf"),
    dict(mode="steer", shield="cbf"),
]
PRESETS = ["local", "global"]


def _id(d):
    return "-".join(f"{v}" for v in d.values())


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("mode", MODES, ids=_id)
def test_parallel_api(scenario, preset, mode):
    env = formation_v0.parallel_env(scenario, observation=preset, **mode)
    parallel_api_test(env, num_cycles=1000)


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("mode", MODES, ids=_id)
def test_aec_api_and_seed(scenario, mode):
    api_test(formation_v0.env(scenario, **mode), num_cycles=200)
    parallel_seed_test(lambda: formation_v0.parallel_env(scenario, reset_noise=0.05, **mode), num_cycles=200)


def test_render_and_max_cycles():
    render_test(lambda render_mode=None: formation_v0.env("paper_fig1_v0", render_mode=render_mode))
    max_cycles_test(formation_v0)


def test_rgb_frame_and_its_cost():
    env = formation_v0.parallel_env("paper_fig2_v0", mode="residual", render_mode="rgb_array")
    env.reset(seed=0)
    f0 = env.render()
    assert f0.shape == (400, 400, 3) and f0.dtype == np.uint8
    assert (f0 == [214, 39, 40]).all(axis=2).any(), "no obstacle pixels"
    steps, t_step, t_render = 200, 0.0, 0.0
    for _ in range(steps):
        a = {ag: np.zeros(2) for ag in env.agents}
        t0 = time.perf_counter()
        env.step(a)
        t1 = time.perf_counter()
        f = env.render()
        t_render += time.perf_counter() - t1
        t_step += t1 - t0
    assert not np.array_equal(f, f0)
    print(f"\nstep {1e6 * t_step / steps:.0f} us, render {1e6 * t_render / steps:.0f} us per frame (400x400)")


def _run(env, seed, steps, rng_seed):
    rng = np.random.default_rng(rng_seed)
    obs, infos = env.reset(seed=seed)
    out = [(obs, infos)]
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset(seed=seed + 1)
            out.append((obs, infos))
            continue
        act = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
        out.append(env.step(act))
    return out


def _same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.tobytes() == b.tobytes()
    return a == b


@pytest.mark.parametrize("mode", MODES, ids=_id)
def test_same_seed_same_500_steps(mode):
    mk = lambda: formation_v0.parallel_env("paper_fig1_v0", reset_noise=0.1, max_cycles=200, **mode)  # noqa: E731
    a, b = _run(mk(), 7, 500, 3), _run(mk(), 7, 500, 3)
    assert _same(a, b)
    c = _run(mk(), 8, 500, 3)
    assert not _same(a, c), "a different seed gave the same episode"


def _fixed_family(name):
    """Family `name` with 4 robots and its largest obstacle count (a batch needs one shape)."""
    import json
    import os

    with open(os.path.join(os.path.dirname(__file__), "..", "envs", f"{name}.json"), encoding="utf-8") as f:
        d = json.load(f)
    d["agents"] = 4
    count = d["obstacles"]["count"]
    d["obstacles"]["count"] = max(count) if isinstance(count, list) else count
    return fg.scenarios.Family.from_json(json.dumps(d))


@pytest.mark.parametrize("scenario", ["paper_fig1_v0", "paper_fig2_v0", "random_sparse_v0"])
def test_a_reset_with_a_seed_replays_a_fresh_env_bit_for_bit(scenario):
    # After an episode (whose exact free-space steps the integrator had started taking), a
    # reset with seed s must give the trajectory of a fresh env reset with s: the float64
    # positions, not only the float32 observations.
    source = _fixed_family(scenario) if scenario.startswith("random") else scenario

    def roll(env, seed):
        env.reset(seed=seed)
        rng = np.random.default_rng(1)
        out = []
        for _ in range(80):
            env.step(rng.uniform(-1, 1, (1, len(env.agents), 2)))
            out.append(env.outputs["positions"].copy())
        return np.array(out)

    used = fg.BatchEnv(source, 1, max_cycles=1000)
    roll(used, 5)
    again = roll(used, 5)
    fresh = roll(fg.BatchEnv(source, 1, max_cycles=1000), 5)
    assert again.tobytes() == fresh.tobytes(), f"max difference {np.abs(again - fresh).max():.3g}"


def test_infos_carry_the_same_numeric_keys_from_reset_on():
    env = formation_v0.parallel_env("paper_fig1_v0", controlled=[0, 2], shield="cbf")
    _, infos = env.reset(seed=0)
    keys = set(infos["agent_0"])
    assert {
        "reference_action",
        "cost",
        "clearance",
        "reward/formation",
        "reward/centroid",
        "reward/progress",
        "reward/effort",
        "reward/collision",
    } <= keys
    _, rewards, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert set(infos["agent_2"]) == keys
    for a in env.agents:
        terms = sum(v for k, v in infos[a].items() if k.startswith("reward/"))
        assert rewards[a] == pytest.approx(terms, rel=1e-12, abs=1e-15)


def test_info_values_keep_their_output_types():
    # A flag is a bool and a count an int (not 0.0/1.0 floats), so `if info["success"]` and
    # `info["episode_length"] == 300` read as they should.
    env = formation_v0.parallel_env("paper_fig1_v0", max_cycles=3)
    _, infos = env.reset(seed=0)
    while env.agents:
        _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    info = infos["agent_0"]
    assert type(info["success"]) is bool and type(info["collision"]) is bool
    assert type(info["cbf_feasible"]) is bool
    assert type(info["cost"]) is float and type(info["clearance"]) is float
    assert type(info["episode_length"]) is int and info["episode_length"] == 3


def test_controlled_subset_and_reference_robots():
    env = formation_v0.parallel_env("paper_fig1_v0", controlled=[1])
    assert env.possible_agents == ["agent_1"]
    env.reset(seed=0)
    # Robots 0 and 2 follow the law; robot 1 stays still under zero replace actions.
    p0 = env.positions().copy()
    for _ in range(10):
        env.step({"agent_1": np.zeros(2)})
    p = env.positions()
    np.testing.assert_array_equal(p[1], p0[1])
    assert np.linalg.norm(p[0] - p0[0]) > 1e-3


def test_reference_action_policy_reproduces_simulate_zoh():
    """A policy returning infos["reference_action"] (replace mode, all robots) is the paper's
    law sampled and held every dt: it must match simulate(law_sampling=zero_order_hold)."""
    steps = 1500
    env = formation_v0.parallel_env(
        "paper_fig1_v0", u_max=100.0, max_cycles=steps, terminate_on_collision=False, success_tol=1e-12
    )
    _, infos = env.reset(seed=0)
    ps = [env.positions()]
    for _ in range(steps):
        ra = {a: infos[a]["reference_action"] for a in env.agents}
        assert all(np.abs(v).max() <= 1 for v in ra.values()), "u_max too small: actions would be clipped"
        _, _, _, _, infos = env.step(ra)
        ps.append(env.positions())
    ps = np.array(ps)
    tr = fg.simulate("paper_fig1_v0", sim={"law_sampling": "zero_order_hold", "t_final": steps * 0.01})
    err = np.abs(ps - tr.p).max()
    print(f"\nmax |p_env - p_simulate| = {err:.2e} over {steps} steps")
    assert err <= 1e-9


def test_residual_zero_action_is_the_paper_bit_for_bit():
    steps = 800
    env = formation_v0.parallel_env("paper_fig2_v0", mode="residual", max_cycles=steps, success_tol=1e-12)
    env.reset()
    ps = [env.positions()]
    for _ in range(steps):
        env.step({a: np.zeros(2) for a in env.agents})
        ps.append(env.positions())
    tr = fg.simulate("paper_fig2_v0", sim={"t_final": steps * 0.01})
    assert np.array(ps).tobytes() == tr.p.tobytes()


def test_steer_zero_action_is_the_paper_and_its_action_doc_says_what_it_turns():
    steps = 500
    env = formation_v0.parallel_env("paper_fig1_v0", mode="steer", max_cycles=steps, success_tol=1e-12)
    assert "avoidance term zeta_i" in env.spec["action"]["doc"]
    env.reset()
    for _ in range(steps):
        env.step({a: np.zeros(2) for a in env.agents})
    tr = fg.simulate("paper_fig1_v0", sim={"t_final": steps * 0.01})
    assert env.positions().tobytes() == tr.p[-1].tobytes()
    with pytest.raises(OptionsError, match="options.shield: 'paper' adds zeta_i .* mode 'steer'"):
        formation_v0.parallel_env("paper_fig1_v0", mode="steer", shield="paper")


def test_steer_quarter_turn_breaks_a_deadlock_of_the_law():
    # random_n4_v0's layout of seed 0 stalls the law in front of an obstacle; a constant
    # quarter turn of zeta_i, filtered by the cbf shield, reaches the goal without a collision.
    res = {}
    for a0 in (0.0, 1.0):
        env = formation_v0.parallel_env("random_n4_v0", mode="steer", shield="cbf", terminate_on_collision=False)
        env.reset(seed=0)
        success = collision = False
        while env.agents:
            _, _, _, _, infos = env.step({a: np.array([a0, 0.0]) for a in env.agents})
            success |= bool(infos["agent_0"]["success"])
            collision |= bool(infos["agent_0"]["collision"])
        res[a0] = (success, collision)
    assert res == {0.0: (False, False), 1.0: (True, False)}, res


def test_bad_actions_name_the_agent():
    env = formation_v0.parallel_env("paper_fig1_v0")
    env.reset()
    ok = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(ActionError, match="agent_2: no action"):
        env.step({k: v for k, v in ok.items() if k != "agent_2"})
    with pytest.raises(ActionError, match="'agent_9'"):
        env.step({**ok, "agent_9": np.zeros(2)})
    with pytest.raises(ActionError, match=r"agent_1: action must have shape \(2,\), got \(3,\)"):
        env.step({**ok, "agent_1": np.zeros(3)})
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ActionError, match="agent_0: action must be finite"):
            env.step({**ok, "agent_0": np.array([0.0, bad])})


def test_actions_outside_the_box_are_clipped():
    e1 = formation_v0.parallel_env("paper_fig1_v0")
    e2 = formation_v0.parallel_env("paper_fig1_v0")
    e1.reset(), e2.reset()
    for _ in range(20):
        e1.step({a: np.array([5.0, -3.0]) for a in e1.agents})
        e2.step({a: np.array([1.0, -1.0]) for a in e2.agents})
    np.testing.assert_array_equal(e1.positions(), e2.positions())


def test_bad_options_name_the_option():
    with pytest.raises(OptionsError, match="options.umax: unknown field `umax`, expected one of `controlled`"):
        formation_v0.parallel_env("paper_fig1_v0", umax=3)
    with pytest.raises(OptionsError, match="options.controlled: agent 5 does not exist"):
        formation_v0.parallel_env("paper_fig1_v0", controlled=[5])
    with pytest.raises(OptionsError, match="options.shield"):
        formation_v0.parallel_env("paper_fig1_v0", mode="residual", shield="paper")
    with pytest.raises(OptionsError, match="options.cbf_kappa"):
        formation_v0.parallel_env("paper_fig1_v0", shield="cbf", cbf_kappa=1000)
    with pytest.raises(OptionsError, match="options.mode"):
        formation_v0.parallel_env("paper_fig1_v0", mode="teleport")
    with pytest.raises(
        OptionsError, match=r"options.k_obstacles: must be <= the number of obstacles \(2\), got 1000000000000"
    ):
        formation_v0.parallel_env("paper_fig1_v0", k_obstacles=10**12)
    # No serde or Rust internals in any message.
    for bad in (dict(u_max="fast"), dict(shield=3), dict(controlled="all"), dict(max_cycles=-1)):
        with pytest.raises(OptionsError) as e:
            formation_v0.parallel_env("paper_fig1_v0", **bad)
        msg = str(e.value)
        assert msg.startswith("options."), msg
        for word in ("f64", "usize", "untagged", "enum", "struct", "?:"):
            assert word not in msg, msg


def test_shield_none_means_no_shield():
    a = formation_v0.parallel_env("paper_fig1_v0", shield=None)
    b = formation_v0.parallel_env("paper_fig1_v0", shield="none")
    assert a._core.options()["shield"] == b._core.options()["shield"] == "none"


def test_episode_ends_for_all_agents():
    env = formation_v0.parallel_env("paper_fig1_v0", max_cycles=5)
    env.reset()
    for _ in range(5):
        _, _, term, trunc, _ = env.step({a: np.zeros(2) for a in env.agents})
    assert all(trunc.values()) and not any(term.values()) and env.agents == []


def test_pickle_and_supersuit_vector_envs():
    env = formation_v0.parallel_env("paper_fig2_v0", controlled=[0, 1], max_cycles=20)
    env2 = pickle.loads(pickle.dumps(env))
    o1, _ = env.reset(seed=1)
    o2, _ = env2.reset(seed=1)
    assert _same(o1, o2)
    import supersuit as ss

    for cpus in (0, 2):
        v = ss.concat_vec_envs_v1(
            ss.pettingzoo_env_to_vec_env_v1(formation_v0.parallel_env("paper_fig1_v0", max_cycles=30)),
            2,
            num_cpus=cpus,
            base_class="gymnasium",
        )
        obs, _ = v.reset(seed=0)
        assert obs.shape == (6, formation_v0.parallel_env("paper_fig1_v0").observation_space("agent_0").shape[0])
        for _ in range(40):
            obs, rew, term, trunc, _ = v.step(np.zeros((6, 2), np.float32))
        assert rew.shape == (6,)
        v.close()


def _dense_layout(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7))
    obstacles = []
    while len(obstacles) < int(rng.integers(6, 11)):
        c, r = rng.uniform(-4, 4, 2), rng.uniform(0.4, 0.9)
        if all(np.linalg.norm(c - o["center"]) > r + o["radius"] + 0.3 for o in obstacles):
            obstacles.append({"center": c.tolist(), "radius": float(r)})
    agents = []
    while len(agents) < n:
        q = rng.uniform(-4, 4, 2)
        if all(np.linalg.norm(q - o["center"]) > o["radius"] + 0.2 for o in obstacles) and all(
            np.linalg.norm(q - np.array(a["position"])) > 0.3 for a in agents
        ):
            agents.append({"position": q.tolist()})
    return {
        "name": f"dense_{seed}",
        "agents": agents,
        "formation": {"offsets": [[np.cos(2 * np.pi * i / n), np.sin(2 * np.pi * i / n)] for i in range(n)]},
        "graph": {"edges": [[i, (i + 1) % n] for i in range(n)]},
        "obstacles": obstacles,
        "gains": {"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10},
        "r_safe": 0.5,
        "sim": {"dt": 0.01, "t_final": 3.0},
    }


def _collisions(layouts, **opts):
    episodes = 0
    for k, d in enumerate(layouts):
        env = formation_v0.parallel_env(d, **opts)
        rng = np.random.default_rng(k)
        env.reset(seed=k)
        hit = False
        while env.agents:
            _, _, _, _, infos = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
            hit |= any(i["collision"] > 0 for i in infos.values())
        episodes += hit
    return episodes


def test_shields_keep_a_random_policy_out_of_obstacles():
    layouts = [_dense_layout(s) for s in range(100)] + [fg.load_scenario(n).to_dict() for n in SCENARIOS]
    none = _collisions(layouts, max_cycles=300)
    paper = _collisions(layouts, max_cycles=300, shield="paper")
    cbf = _collisions(layouts, max_cycles=300, shield="cbf")
    print(f"\nepisodes with a collision, of {len(layouts)}: no shield {none}, paper {paper}, cbf {cbf}")
    assert none > 0
    assert cbf == 0
    assert paper < none


def test_single_agent_env_passes_gymnasium_checks():
    env = fg.make_single("paper_fig2_v0", max_cycles=100)
    check_env(env, skip_render_check=True)
    env2 = gym.make("formation_gym/Formation-v0", scenario="paper_fig1_v0", max_cycles=10)
    obs, info = env2.reset(seed=0)
    assert obs.shape == env2.observation_space.shape and info["reference_action"].shape == (6,)
    for _ in range(10):
        obs, r, term, trunc, info = env2.step(env2.action_space.sample())
    assert trunc and isinstance(r, float)


def test_a_copy_mid_episode_is_refused_not_a_silent_fresh_env():
    import copy

    env = formation_v0.parallel_env("paper_fig1_v0")
    env.reset(seed=0)
    pickle.loads(pickle.dumps(env))  # right after reset: nothing is lost
    env.step({a: np.zeros(2) for a in env.agents})
    for f in (copy.copy, copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))):
        with pytest.raises(PreconditionError, match="mid-episode"):
            f(env)
