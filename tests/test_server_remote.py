"""The remote clients are the in-process env: formation_gym.remote.parallel_env and
formation_gym.remote.BatchEnv over formation-server, compared bit for bit with
formation_gym.parallel_env and formation_gym.BatchEnv."""

from __future__ import annotations

import pickle
import threading
import time

import numpy as np
import pytest

pytest.importorskip("dm_env_rpc")
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

import formation_gym  # noqa: E402
from formation_gym import remote  # noqa: E402
from formation_gym.errors import ActionError, OptionsError, ScenarioError  # noqa: E402
from test_server_support import SERVER  # noqa: E402

CASES = [
    ("paper_fig1_v0", {"mode": "replace"}),
    ("paper_fig2_v0", {"mode": "residual"}),
    ("paper_fig1_v0", {"mode": "replace", "shield": "cbf"}),
    ("paper_fig2_v0", {"mode": "residual", "shield": "cbf"}),
    ("random_n4_v0", {"mode": "replace"}),
    ("random_n4_v0", {"mode": "residual", "shield": "cbf"}),
]


def _equal(x, y, where):
    if isinstance(y, dict):
        assert x.keys() == y.keys(), where
        for k in y:
            _equal(x[k], y[k], f"{where}[{k!r}]")
    elif isinstance(y, (tuple, list)) and not np.isscalar(y):
        assert len(x) == len(y), where
        for i, (a, b) in enumerate(zip(x, y)):
            _equal(a, b, f"{where}[{i}]")
    else:
        assert np.array_equal(np.asarray(x), np.asarray(y)), f"{where}: {x} != {y}"
        assert np.asarray(x).dtype == np.asarray(y).dtype, where


@pytest.mark.parametrize("scenario, options", CASES, ids=[f"{s}-{'-'.join(o.values())}" for s, o in CASES])
def test_remote_parallel_env_equals_local_bit_for_bit(scenario, options):
    options = {**options, "max_cycles": 80, "reset_noise": 0.05}
    local = formation_gym.parallel_env(scenario, **options)
    env = remote.parallel_env(SERVER.address, scenario, **options)
    try:
        rng = np.random.default_rng(7)
        _equal(env.reset(seed=11), local.reset(seed=11), "reset")
        ends = 0
        for t in range(1000):
            if not local.agents:
                ends += 1
                _equal(env.reset(), local.reset(), f"reset after step {t}")
                continue
            act = {a: rng.uniform(-1.2, 1.2, 2).astype(np.float32) for a in local.agents}
            _equal(env.step(act), local.step(act), f"step {t}")
            _equal(env.state(), local.state(), f"state {t}")
            assert env.agents == local.agents
        assert ends >= 3
    finally:
        env.close()


def test_remote_parallel_env_passes_pettingzoo_api_and_seed_tests():
    env = remote.parallel_env(SERVER.address, "paper_fig1_v0", max_cycles=200)
    try:
        parallel_api_test(env, num_cycles=1000)
    finally:
        env.close()
    made = []

    def make():
        made.append(remote.parallel_env(SERVER.address, "paper_fig1_v0", reset_noise=0.05))
        return made[-1]

    try:
        parallel_seed_test(make, num_cycles=200)
    finally:
        for e in made:
            e.close()


def test_remote_batch_env_equals_local_with_autoresets_and_masked_resets():
    b = 16
    local = formation_gym.BatchEnv("paper_fig1_v0", b, num_threads=1, max_cycles=37, reset_noise=0.05)
    env = remote.BatchEnv(SERVER.address, "paper_fig1_v0", b, num_threads=1, max_cycles=37, reset_noise=0.05)
    try:
        rng = np.random.default_rng(3)
        _equal(env.reset(seed=4), local.reset(seed=4), "reset")
        ends = 0
        for t in range(1000):
            if t % 150 == 75:
                mask = rng.random(b) < 0.5
                _equal(env.reset(seed=int(t), mask=mask), local.reset(seed=int(t), mask=mask), f"reset {t}")
            a = rng.uniform(-1.2, 1.2, (b, 3, 2)).astype(np.float32)
            got, want = env.step(a), local.step(a)
            _equal(got, want, f"step {t}")
            ends += int(want[2].sum() + want[3].sum())
        assert ends >= 3 * b
    finally:
        env.close()


def test_remote_batch_env_with_an_infos_subset_fetches_only_those_and_equals_local():
    b = 8
    local = formation_gym.BatchEnv("paper_fig1_v0", b, num_threads=1, max_cycles=23)
    env = remote.BatchEnv(SERVER.address, "paper_fig1_v0", b, num_threads=1, max_cycles=23, infos=["success"])
    try:
        assert sorted(env.outputs) == ["obs", "reward", "success", "terminated", "truncated"]
        obs, infos = env.reset(seed=5)
        lobs, linfos = local.reset(seed=5)
        _equal(obs, lobs, "reset obs")
        _equal(infos, {"success": linfos["success"]}, "reset infos")
        rng = np.random.default_rng(1)
        for t in range(100):
            a = rng.uniform(-1, 1, (b, 3, 2)).astype(np.float32)
            *got, ginfo = env.step(a)
            *want, winfo = local.step(a)
            _equal(got, want, f"step {t}")
            _equal(ginfo, {"success": winfo["success"]}, f"step {t} infos")
        with pytest.raises(formation_gym.PreconditionError, match="positions: not fetched"):
            env.positions(0)
    finally:
        env.close()
    with pytest.raises(OptionsError, match="outputs: unknown output 'sucess'"):
        remote.BatchEnv(SERVER.address, "paper_fig1_v0", 2, infos=["sucess"])


def test_remote_parallel_env_with_an_infos_subset_equals_local_on_those_keys():
    local = formation_gym.parallel_env("paper_fig1_v0", max_cycles=40)
    env = remote.parallel_env(SERVER.address, "paper_fig1_v0", max_cycles=40, infos=["success", "reward_terms"])
    try:
        keys = {"success"} | {f"reward/{t}" for t in env.spec["reward_terms"]}

        def cut(infos):
            return {a: {k: v for k, v in i.items() if k in keys} for a, i in infos.items()}

        obs, infos = env.reset(seed=2)
        lobs, linfos = local.reset(seed=2)
        _equal(obs, lobs, "reset")
        _equal(infos, cut(linfos), "reset infos")
        assert all(i.keys() == keys for i in infos.values())
        rng = np.random.default_rng(0)
        for t in range(60):
            if not local.agents:
                (obs, infos), (lobs, linfos) = env.reset(), local.reset()
                _equal(obs, lobs, f"reset after step {t}")
                _equal(infos, cut(linfos), f"reset infos after step {t}")
                continue
            act = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in local.agents}
            *got, ginfo = env.step(act)
            *want, winfo = local.step(act)
            _equal(got, want, f"step {t}")
            _equal(ginfo, cut(winfo), f"step {t} infos")
        with pytest.raises(formation_gym.PreconditionError, match="state: not fetched"):
            env.state()
    finally:
        env.close()


def test_remote_batch_env_refuses_bad_actions_as_the_local_one_does():
    local = formation_gym.BatchEnv("paper_fig1_v0", 3, controlled=[0, 2])
    env = remote.BatchEnv(SERVER.address, "paper_fig1_v0", 3, controlled=[0, 2])
    try:
        local.reset(seed=0)
        env.reset(seed=0)
        bad = np.zeros((3, 2, 2))
        bad[2, 1, 0] = np.inf
        for a in (bad, np.zeros((3, 3, 2)), np.full((3, 2, 2), "x")):
            with pytest.raises(ActionError) as want:
                local.step(a)
            with pytest.raises(ActionError) as got:
                env.step(a)
            assert str(got.value) == str(want.value)
        with pytest.raises(OptionsError) as want_o:
            local.reset(mask=[True])
        with pytest.raises(OptionsError) as got_o:
            env.reset(mask=[True])
        assert str(got_o.value) == str(want_o.value)
    finally:
        env.close()


def test_remote_errors_are_the_local_types_with_the_local_messages():
    with pytest.raises(ScenarioError) as local:
        formation_gym.parallel_env("no_such_v0")
    with pytest.raises(ScenarioError) as got:
        remote.parallel_env(SERVER.address, "no_such_v0")
    assert str(got.value) == str(local.value)
    with pytest.raises(OptionsError) as local_o:
        formation_gym.parallel_env("paper_fig1_v0", u_max=-1.0)
    with pytest.raises(OptionsError) as got_o:
        remote.parallel_env(SERVER.address, "paper_fig1_v0", u_max=-1.0)
    assert str(got_o.value) == str(local_o.value)
    env = remote.parallel_env(SERVER.address, "paper_fig1_v0")
    try:
        env.reset(seed=0)
        with pytest.raises(ActionError, match="agent_1: action must be finite"):
            env.step({"agent_0": [0, 0], "agent_1": [np.nan, 0], "agent_2": [0, 0]})
        with pytest.raises(ActionError, match="no action given"):
            env.step({"agent_0": [0, 0]})
    finally:
        env.close()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match="cannot reach formation-server"):
        remote.parallel_env("127.0.0.1:1", timeout=0.5)  # nothing listens on port 1
    assert time.monotonic() - t0 < 2


def test_remote_env_pickles_to_a_new_world_and_renders_like_local():
    env = remote.parallel_env(SERVER.address, "paper_fig1_v0", render_mode="rgb_array")
    local = formation_gym.parallel_env("paper_fig1_v0", render_mode="rgb_array")
    copy = pickle.loads(pickle.dumps(env))
    try:
        for e in (env, copy):
            _equal(e.reset(seed=2), local.reset(seed=2), "reset")
            assert np.array_equal(e.render(), local.render())
    finally:
        env.close()
        copy.close()


def test_open_step_close_cycles_leave_no_threads_or_worlds():
    def counts():
        c = SERVER.connect()
        try:
            from dm_env_rpc.v1.extensions import properties

            ext = properties.PropertiesExtension(c)
            return int(ext["server.worlds"]), int(ext["server.connections"])
        finally:
            c.close()

    base_threads, base = threading.active_count(), counts()
    for i in range(100):
        env = remote.parallel_env(SERVER.address, "paper_fig1_v0")
        env.reset(seed=i)
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
        env.close()

    def wait_for(condition, seconds=15.0):
        deadline = time.monotonic() + seconds
        while not condition() and time.monotonic() < deadline:
            time.sleep(0.05)
        return condition()

    # Threads first: counts() opens a connection whose own closing threads live briefly.
    assert wait_for(lambda: threading.active_count() <= base_threads + 1), threading.enumerate()

    # Connections of earlier tests may still be closing when `base` is read: at most base.
    def settled():
        w, c = counts()
        return w == base[0] and c <= base[1]

    assert wait_for(settled), (counts(), base)


def test_supersuit_concat_vec_envs_with_2_subprocess_workers_against_one_server():
    import multiprocessing as mp

    import supersuit as ss

    # gRPC does not survive fork() with live channels: workers must be spawned (each unpickles
    # the env into a new world of its own).
    method = mp.get_start_method()
    mp.set_start_method("spawn", force=True)
    base = remote.parallel_env(SERVER.address, "paper_fig1_v0", max_cycles=30)
    try:
        v = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(base), 2, num_cpus=2, base_class="gymnasium")
    finally:
        mp.set_start_method(method, force=True)
    try:
        obs, _ = v.reset(seed=0)
        assert obs.shape == (6, base.observation_space("agent_0").shape[0])
        for _ in range(40):  # past an episode end
            obs, rew, term, trunc, _ = v.step(np.zeros((6, 2), np.float32))
        assert rew.shape == (6,)
    finally:
        v.close()
        base.close()
