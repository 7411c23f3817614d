"""Both clients (the Rust one in the extension, dm_env_rpc's grpcio one) against one, two and
three servers: bit for bit the in-process envs, pipelined or not; errors of the local kinds; a
server lost mid-run named within the timeout."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

pytest.importorskip("dm_env_rpc")

import formation_gym  # noqa: E402
from formation_gym import remote  # noqa: E402
from formation_gym.errors import ActionError, OptionsError, PreconditionError, ScenarioError  # noqa: E402
from test_server_support import SERVER, start  # noqa: E402

CLIENTS = ["rust", "grpcio"]


@pytest.fixture(scope="module")
def servers():
    """Three addresses: the session's server and two of this module's."""
    extra = [start(), start()]
    yield [SERVER.address, *(s.address for s in extra)]
    for s in extra:
        s.stop()


def _same(a: dict, b: dict, where: str) -> None:
    assert a.keys() == b.keys(), where
    for k in b:
        assert a[k].dtype == b[k].dtype, f"{where}: {k}"
        assert np.array_equal(a[k], b[k]), f"{where}: {k}"


@pytest.mark.parametrize("client", CLIENTS)
@pytest.mark.parametrize("n_servers", [1, 2, 3])
def test_sharded_batch_env_equals_local_for_every_output(servers, client, n_servers):
    # B = 7 does not split evenly; short episodes give autoresets; masked resets with seeds.
    b, opts = 7, {"max_cycles": 25, "reset_noise": 0.05, "mode": "residual", "shield": "cbf"}
    local = formation_gym.BatchEnv("paper_fig2_v0", b, **opts)
    env = remote.BatchEnv(servers[:n_servers], "paper_fig2_v0", b, client=client, **opts)
    try:
        assert [hi - lo for _, lo, hi in env.shards] == [len(x) for x in np.array_split(np.arange(b), n_servers)]
        rng = np.random.default_rng(3)
        local.reset(seed=5)
        env.reset(seed=5)
        _same(env.outputs, local.outputs, "reset")
        ends = 0
        for t in range(120):
            a = rng.uniform(-1.2, 1.2, (b, 3, 2)).astype(np.float32)
            if t % 2:
                env.step_async(a)
                env.step_wait()
            else:
                env.step(a)
            local.step(a)
            _same(env.outputs, local.outputs, f"step {t}")
            ends += int((local.outputs["terminated"] | local.outputs["truncated"]).sum())
            if t in (40, 90):
                mask = rng.random(b) < 0.5
                seeds = [int(x) for x in rng.integers(0, 2**63, b)]
                local.reset(seed=seeds, mask=mask)
                env.reset(seed=seeds, mask=mask)
                _same(env.outputs, local.outputs, f"masked reset at {t}")
        assert ends >= 7
    finally:
        env.close()


@pytest.mark.parametrize("client", CLIENTS)
def test_parallel_env_equals_local_under_either_client(client):
    opts = {"max_cycles": 60, "reset_noise": 0.05, "shield": "cbf"}
    local = formation_gym.parallel_env("random_n4_v0", **opts)
    env = remote.parallel_env(SERVER.address, "random_n4_v0", client=client, **opts)
    try:
        rng = np.random.default_rng(1)
        o, _ = env.reset(seed=2)
        w, _ = local.reset(seed=2)
        assert all(np.array_equal(o[k], w[k]) for k in w)
        ends = 0
        for t in range(300):
            if not local.agents:
                ends += 1
                o, i = env.reset()
                w, j = local.reset()
                assert all(np.array_equal(o[k], w[k]) for k in w), t
                continue
            act = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in local.agents}
            got, want = env.step(act), local.step(act)
            for g, x in zip(got, want):
                assert g.keys() == x.keys()
                for k in x:
                    if isinstance(x[k], dict):
                        assert all(np.array_equal(g[k][q], x[k][q]) for q in x[k]), (t, k)
                    else:
                        assert np.array_equal(g[k], x[k]), (t, k)
        assert ends >= 3
    finally:
        env.close()


@pytest.mark.parametrize("client", CLIENTS)
def test_errors_are_the_local_kinds_with_the_local_text(client):
    b = 3
    with pytest.raises(ScenarioError) as e:
        remote.BatchEnv(SERVER.address, "no_such_v0", b, client=client)
    with pytest.raises(ScenarioError) as local:
        formation_gym.BatchEnv("no_such_v0", b)
    assert str(e.value) == str(local.value)
    with pytest.raises(OptionsError, match=r"options\.u_max"):
        remote.BatchEnv(SERVER.address, "paper_fig1_v0", b, u_max=-1.0, client=client)
    with pytest.raises(OptionsError, match="outputs: unknown output 'sucess'"):
        remote.BatchEnv(SERVER.address, "paper_fig1_v0", b, infos=["sucess"], client=client)
    with pytest.raises(OptionsError, match="3 envs cannot be split over 4 servers"):
        remote.BatchEnv([SERVER.address] * 4, "paper_fig1_v0", b, client=client)
    env = remote.BatchEnv(SERVER.address, "paper_fig1_v0", b, client=client)
    try:
        env.reset(seed=0)
        bad = np.zeros((b, 3, 2))
        bad[1, 2, 0] = np.nan
        with pytest.raises(ActionError) as e:
            env.step(bad)
        with pytest.raises(ActionError) as local:
            formation_gym.BatchEnv("paper_fig1_v0", b).step(bad)
        assert str(e.value) == str(local.value)
        # Misuse of the pipelined step, and the env still works after it.
        with pytest.raises(PreconditionError, match="no step in flight"):
            env.step_wait()
        env.step_async(np.zeros((b, 3, 2)))
        assert env.in_flight
        for call in (lambda: env.step(np.zeros((b, 3, 2))), lambda: env.step_async(np.zeros((b, 3, 2))), env.reset):
            with pytest.raises(PreconditionError, match="a step is in flight"):
                call()
        env.step_wait()
        assert not env.in_flight
        env.step(np.zeros((b, 3, 2)))
    finally:
        env.close()
    with pytest.raises(OptionsError, match="client"):
        remote.BatchEnv(SERVER.address, "paper_fig1_v0", b, client="http")


@pytest.mark.parametrize("client", CLIENTS)
def test_remote_outputs_hold_the_previous_step_until_step_wait(client):
    env = remote.BatchEnv(SERVER.address, "paper_fig1_v0", 4, client=client)
    try:
        env.reset(seed=0)
        env.step(np.full((4, 3, 2), 0.5))
        before = {k: v.copy() for k, v in env.outputs.items()}
        env.step_async(np.full((4, 3, 2), -0.5))
        time.sleep(0.05)  # the reply has come by now, and waits
        _same(env.outputs, before, "between step_async and step_wait")
        obs, *_ = env.step_wait()
        assert obs is env.outputs["obs"] and not np.array_equal(obs, before["obs"])
    finally:
        env.close()


def _wait_stopped(pid: int) -> None:
    """Until every thread of ``pid`` is stopped: a thread on the other core, or not scheduled
    yet on a loaded machine, stops only when it next enters the kernel, and may answer a step
    or two before that."""
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        states = []
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/stat", encoding="ascii") as f:
                states.append(f.read().rsplit(")", 1)[1].split()[0])
        if all(s in ("T", "t") for s in states):
            return
        time.sleep(0.001)
    raise AssertionError(f"server {pid} did not stop within 5 s: thread states {states}")


@pytest.mark.parametrize("client", CLIENTS)
@pytest.mark.parametrize("how", ["killed", "stopped"])
def test_a_lost_server_is_named_within_the_timeout(servers, client, how):
    victim = start()
    timeout = 2.0
    env = remote.BatchEnv([servers[0], victim.address], "paper_fig1_v0", 4, timeout=timeout, client=client)
    try:
        env.reset(seed=0)
        env.step(np.zeros((4, 3, 2)))
        if how == "killed":
            victim.proc.kill()
            victim.proc.wait()
        else:
            os.kill(victim.proc.pid, signal.SIGSTOP)
            _wait_stopped(victim.proc.pid)
        t0 = time.monotonic()
        with pytest.raises(remote.RemoteError) as e:
            for _ in range(3):
                env.step(np.zeros((4, 3, 2)))
        took = time.monotonic() - t0
        assert victim.address in str(e.value)
        assert e.value.code == ("DEADLINE_EXCEEDED" if how == "stopped" else "UNAVAILABLE"), str(e.value)
        assert took < timeout + 1.0, took
        # Closed for good: the next call fails at once, naming the server again.
        t0 = time.monotonic()
        with pytest.raises(remote.RemoteError, match=victim.address.replace(".", r"\.")):
            env.step(np.zeros((4, 3, 2)))
        assert time.monotonic() - t0 < 1.0
    finally:
        env.close()
        if how == "stopped":
            os.kill(victim.proc.pid, signal.SIGCONT)
        victim.stop()
