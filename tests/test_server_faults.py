"""formation-server under faults, in bounded loopback loops: clients that vanish, pipelining,
concurrent clients (each equal to in-process), tokens, refused binds, graceful shutdown."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

pytest.importorskip("dm_env_rpc")
import grpc  # noqa: E402
from dm_env_rpc.v1 import connection as dm_connection  # noqa: E402
from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb  # noqa: E402
from dm_env_rpc.v1 import tensor_utils as tu  # noqa: E402
from dm_env_rpc.v1.extensions import properties  # noqa: E402

import formation_gym  # noqa: E402
import formation_gym.remote  # noqa: E402
from formation_gym.remote import connect  # noqa: E402
from test_server_support import REPO, SERVER, server_binary, start  # noqa: E402


def counters() -> tuple[int, int]:
    c = SERVER.connect()
    try:
        ext = properties.PropertiesExtension(c)
        # This connection counts itself.
        return int(ext["server.worlds"]), int(ext["server.connections"]) - 1
    finally:
        c.close()


def wait_for(want, timeout=2.0):
    """Waits until the worlds are `want`'s and the connections at most `want`'s (connections of
    earlier tests may still have been closing when `want` was read); returns `want` then."""
    deadline = time.monotonic() + timeout
    while True:
        got = counters()
        if got[0] == want[0] and got[1] <= want[1]:
            return want
        if time.monotonic() > deadline:
            return got
        time.sleep(0.05)


def open_world(conn, **settings):
    settings.setdefault("scenario", "paper_fig1_v0")
    world = conn.send(pb.CreateWorldRequest(settings={k: tu.pack_tensor(v) for k, v in settings.items()})).world_name
    specs = conn.send(pb.JoinWorldRequest(world_name=world)).specs
    return world, specs


def test_connections_closed_without_leave_or_destroy_free_their_worlds():
    base = counters()
    for _ in range(20):
        c = SERVER.connect()
        open_world(c)
        c.send(pb.StepRequest())
        c.close()  # no LeaveWorld, no DestroyWorld
    # dm_env_rpc's own client: close() leaves the request stream open; closing the channel ends it.
    raw = grpc.secure_channel(SERVER.address, grpc.local_channel_credentials())
    c = dm_connection.Connection(raw)
    open_world(c)
    raw.close()
    assert wait_for(base) == base


def test_sigkilled_clients_free_their_worlds_within_2_s():
    base = counters()
    script = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {str(REPO / "tests")!r})
        from formation_gym.remote import connect
        from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb, tensor_utils as tu
        c = connect({SERVER.address!r})
        w = c.send(pb.CreateWorldRequest(settings={{"scenario": tu.pack_tensor("paper_fig1_v0")}})).world_name
        c.send(pb.JoinWorldRequest(world_name=w))
        c.send(pb.StepRequest())
        print("ready", flush=True)
        time.sleep(60)
        """
    )
    for _ in range(3):
        with subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True) as p:
            try:
                assert p.stdout is not None and p.stdout.readline().strip() == "ready"
                assert counters()[0] == base[0] + 1
            finally:
                p.send_signal(signal.SIGKILL)
                p.wait()
        assert wait_for(base) == base


def _write_all(stream, reqs):
    for r in reqs:
        stream.write(r)


def test_pipelined_requests_reply_in_order_equal_to_lockstep():
    rng = np.random.default_rng(1)
    acts = [tu.pack_tensor(rng.uniform(-1, 1, (3, 2)).astype(np.float32)) for _ in range(300)]
    runs = []
    for pipelined in (False, True):
        c = SERVER.connect()
        try:
            world, specs = open_world(c, seed=5, max_cycles=120)
            reqs = [
                pb.EnvironmentRequest(step=pb.StepRequest(actions={1: a}, requested_observations=[1, 2])) for a in acts
            ]
            stream = c._stream
            if pipelined:
                writer = threading.Thread(target=_write_all, args=(stream, reqs))
                writer.start()
                replies = [stream.read() for _ in reqs]
                writer.join()
            else:
                replies = []
                for r in reqs:
                    stream.write(r)
                    replies.append(stream.read())
            runs.append([r.SerializeToString(deterministic=True) for r in replies])
            c.send(pb.LeaveWorldRequest())
            c.send(pb.DestroyWorldRequest(world_name=world))
        finally:
            c.close()
    assert runs[0] == runs[1]


def test_8_concurrent_clients_each_equal_in_process():
    n_steps = 150

    def actions(i):
        return np.random.default_rng(100 + i).uniform(-1, 1, (n_steps, 3, 2)).astype(np.float32)

    results: dict[int, object] = {}

    def client(i):
        try:
            c = SERVER.connect()
            world, specs = open_world(c, seed=i, max_cycles=60)
            names = {s.name: uid for uid, s in specs.observations.items()}
            obs = []
            c.send(pb.StepRequest())
            for a in actions(i):
                r = c.send(pb.StepRequest(actions={1: tu.pack_tensor(a)}, requested_observations=[names["obs"]]))
                obs.append(np.array(r.observations[names["obs"]].floats.array, np.float32).reshape(3, -1))
            c.send(pb.LeaveWorldRequest())
            c.send(pb.DestroyWorldRequest(world_name=world))
            c.close()
            results[i] = np.stack(obs)
        except Exception as e:  # reported below
            results[i] = e

    threads = [threading.Thread(target=client, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    for i in range(8):
        got = results[i]
        assert not isinstance(got, Exception), got
        # In process: after an episode ends, the server's next step starts a new sequence
        # (an unseeded reset, its action ignored), as a local loop that resets.
        env = formation_gym.parallel_env("paper_fig1_v0", max_cycles=60)
        env.reset(seed=i)
        want, ended = [], False
        for a in actions(i):
            if ended:
                obs, _ = env.reset()
                ended = False
            else:
                obs, _, term, trunc, _ = env.step({ag: a[k] for k, ag in enumerate(env.possible_agents)})
                ended = any(term.values()) or any(trunc.values())
            want.append(np.stack([obs[ag] for ag in env.possible_agents]))
        np.testing.assert_array_equal(got, np.stack(want))


def test_token_missing_or_wrong_is_unauthenticated_and_never_logged(tmp_path):
    token = "s3cret-token-do-not-log"
    (tmp_path / "token").write_text(token + "\n")
    log = tmp_path / "stderr"
    with open(log, "w") as err:
        server = start("--token-file", str(tmp_path / "token"), stderr=err)
    try:
        for bad in (None, "wrong"):
            c = connect(server.address, token=bad)
            try:
                with pytest.raises(grpc.RpcError) as e:
                    c.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor("paper_fig1_v0")}))
                assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            finally:
                c.close()
        c = connect(server.address, token=token)
        try:
            assert int(properties.PropertiesExtension(c)["server.worlds"]) == 0  # none was created
            c.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor("paper_fig1_v0")}))
        finally:
            c.close()
    finally:
        assert server.stop() == 0
    assert token not in log.read_text()


def test_non_loopback_bind_without_token_is_refused():
    p = subprocess.run(
        [server_binary(), "--host", "0.0.0.0", "--port", "0"],
        capture_output=True,
        text=True,
        timeout=10,
        env={k: v for k, v in os.environ.items() if k != "FORMATION_GYM_TOKEN"},
    )
    assert p.returncode != 0
    assert "refusing to serve on 0.0.0.0 without a token" in p.stderr


def test_port_in_use_is_a_clear_error():
    t0 = time.monotonic()
    p = subprocess.run([server_binary(), "--port", str(SERVER.server.port)], capture_output=True, text=True, timeout=10)
    assert p.returncode != 0
    assert f"cannot listen on 127.0.0.1:{SERVER.server.port}" in p.stderr
    assert time.monotonic() - t0 < 5


def test_sigterm_mid_stream_ends_streams_and_exits_0():
    server = start()
    c = connect(server.address)
    try:
        world, specs = open_world(c)
        c.send(pb.StepRequest())
        t0 = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        assert server.proc.wait(timeout=5) == 0
        assert time.monotonic() - t0 < 3.5
        with pytest.raises(grpc.RpcError) as e:
            c.send(pb.StepRequest(actions={1: tu.pack_tensor(np.zeros((3, 2), np.float32))}))
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        c.close()
        server.stop()


def _status(pid: int, key: str) -> str:
    """The first value of line `key` (e.g. "State:") in /proc/pid/status."""
    with open(f"/proc/{pid}/status") as f:
        return next(line.split()[1] for line in f if line.startswith(key))


def _stop(pid: int) -> None:
    """SIGSTOP, returning once the kernel has stopped the process: kill() only queues the
    signal, and a request sent in between could still be answered."""
    os.kill(pid, signal.SIGSTOP)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        if _status(pid, "State:") == "T":
            return
        time.sleep(0.001)
    raise AssertionError(f"process {pid} did not stop within 5 s of SIGSTOP")


def _rss_kb(pid: int) -> int:
    return int(_status(pid, "VmRSS:"))


def test_a_half_open_peer_is_dropped_by_keepalive():
    server = start("--keepalive", "1")
    script = textwrap.dedent(
        f"""
        import time
        from formation_gym.remote import connect
        from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb, tensor_utils as tu
        c = connect({server.address!r})
        w = c.send(pb.CreateWorldRequest(settings={{"scenario": tu.pack_tensor("paper_fig1_v0")}})).world_name
        c.send(pb.JoinWorldRequest(world_name=w))
        print("ready", flush=True)
        time.sleep(60)
        """
    )
    try:
        with subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True) as p:
            try:
                assert p.stdout is not None and p.stdout.readline().strip() == "ready"
                p.send_signal(signal.SIGSTOP)  # alive for TCP, silent for HTTP/2 pings
                c = connect(server.address)
                try:
                    ext = properties.PropertiesExtension(c)
                    assert int(ext["server.worlds"]) == 1
                    deadline = time.monotonic() + 5
                    while int(ext["server.worlds"]) and time.monotonic() < deadline:
                        time.sleep(0.1)
                    assert int(ext["server.worlds"]) == 0
                finally:
                    c.close()
            finally:
                p.send_signal(signal.SIGKILL)
                p.send_signal(signal.SIGCONT)
                p.wait()
    finally:
        server.stop()


def test_a_slow_reader_holds_the_server_to_bounded_memory():
    server = start()
    try:
        c = connect(server.address)
        world, specs = open_world(c, num_envs=1024, num_threads=1)
        c.send(pb.StepRequest())
        act = tu.pack_tensor(np.zeros((1024, 3, 2), np.float32))
        req = pb.EnvironmentRequest(
            step=pb.StepRequest(actions={1: act}, requested_observations=list(specs.observations))
        )
        before = _rss_kb(server.proc.pid)
        stream = c._stream
        for _ in range(300):  # about 250 MB of replies if they were all buffered
            stream.write(req)
        time.sleep(2.0)
        grown = (_rss_kb(server.proc.pid) - before) / 1024
        replies = [stream.read() for _ in range(300)]
        assert all(r.WhichOneof("payload") == "step" for r in replies)
        assert grown < 64, f"server RSS grew {grown:.0f} MB"
        c.close()
    finally:
        server.stop()


def test_a_server_killed_under_a_client_is_a_clear_error():
    server = start()
    env = formation_gym.remote.parallel_env(server.address, "paper_fig1_v0")
    env.reset(seed=0)
    server.proc.kill()
    server.proc.wait()
    t0 = time.monotonic()
    with pytest.raises(formation_gym.remote.RemoteError, match="UNAVAILABLE"):
        for _ in range(10):
            env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert time.monotonic() - t0 < 5
    env.close()
    server.stop()


def test_a_stopped_server_is_a_deadline_error_within_the_client_timeout():
    server = start()
    try:
        env = formation_gym.remote.BatchEnv(server.address, "paper_fig1_v0", 4, timeout=1.0)
        env.reset(seed=0)
        a = np.zeros((4, 3, 2), np.float32)
        env.step(a)
        _stop(server.proc.pid)
        try:
            t0 = time.monotonic()
            with pytest.raises(formation_gym.remote.RemoteError, match="no reply to step within timeout = 1.0 s") as e:
                env.step(a)
            assert e.value.code == "DEADLINE_EXCEEDED"
            assert 1.0 <= time.monotonic() - t0 < 2.5
            with pytest.raises(formation_gym.remote.RemoteError, match="DEADLINE_EXCEEDED"):
                env.step(a)  # the stream was cancelled: fails at once, never hangs
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
        env.close()
        # The server is fine once it runs again.
        c = connect(server.address, timeout=5)
        try:
            assert int(properties.PropertiesExtension(c)["server.connections"]) >= 1
        finally:
            c.close()
    finally:
        server.stop()


def test_a_plain_connection_times_out_too():
    server = start()
    try:
        c = connect(server.address, timeout=0.5)
        world, _ = open_world(c)
        _stop(server.proc.pid)
        try:
            t0 = time.monotonic()
            with pytest.raises(formation_gym.remote.RemoteError, match="DEADLINE_EXCEEDED"):
                c.send(pb.StepRequest())
            assert time.monotonic() - t0 < 1.5
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
        c.close()
    finally:
        server.stop()


def test_an_unclosed_remote_env_does_not_hold_the_interpreter_at_exit():
    # Guards against garbage collection at exit waiting for a Leave reply that gRPC's threads,
    # already gone, can never deliver (the process would hang for ever).
    code = textwrap.dedent(
        f"""
        import numpy as np
        from formation_gym import remote
        env = remote.BatchEnv({SERVER.address!r}, "paper_fig1_v0", 4)
        env.reset(seed=0)
        env.step(np.zeros((4, 3, 2)))
        print("stepped", flush=True)
        """
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "stepped"


def test_sigterm_with_4_streams_mid_step_delivers_replies_then_unavailable():
    server = start()
    errors: list[Exception] = []
    steps = [0] * 4
    ready = threading.Barrier(5)

    def client(i):
        env = formation_gym.remote.BatchEnv(server.address, "paper_fig1_v0", 512, num_threads=1)
        env.reset(seed=i)
        a = np.zeros((512, 3, 2), np.float32)
        ready.wait()
        try:
            while True:
                env.step(a)
                steps[i] += 1
        except Exception as e:  # the end of the stream
            errors.append(e)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    ready.wait()
    time.sleep(0.3)
    t0 = time.monotonic()
    server.proc.send_signal(signal.SIGTERM)
    for t in threads:
        t.join(timeout=10)
    assert server.proc.wait(timeout=5) == 0
    assert time.monotonic() - t0 < 4
    assert len(errors) == 4 and all(s > 0 for s in steps)
    assert all(isinstance(e, formation_gym.remote.RemoteError) and e.code == "UNAVAILABLE" for e in errors), errors
    server.stop()


def test_connection_and_world_limits_are_resource_exhausted():
    server = start("--max-connections", "2", "--max-worlds", "1")
    conns = []
    try:
        a, b = connect(server.address), connect(server.address)
        conns += [a, b]
        a.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor("paper_fig1_v0")}))
        with pytest.raises(Exception) as e:
            b.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor("paper_fig1_v0")}))
        assert getattr(e.value, "code", None) == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0], e.value
        c = connect(server.address)
        conns.append(c)
        with pytest.raises(grpc.RpcError) as e2:
            c.send(pb.LeaveWorldRequest())
        assert e2.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "at most 2 connections" in e2.value.details()
    finally:
        for c in conns:
            c.close()
        server.stop()


def test_an_idle_rust_client_answers_keepalive_pings_between_calls():
    # The Rust client's runtime runs inside its calls; between them a ticker answers the
    # server's HTTP/2 pings. Unanswered, a 0.3 s keepalive drops the connection after 0.6 s.
    server = start("--keepalive", "0.3")
    try:
        env = formation_gym.remote.BatchEnv(server.address, "paper_fig1_v0", num_envs=4, infos=["success"])
        env.reset(seed=0)
        env.step(np.zeros((4, 3, 2)))
        c = connect(server.address)
        try:
            ext = properties.PropertiesExtension(c)
            time.sleep(2.0)  # no call on env meanwhile
            assert int(ext["server.worlds"]) == 1
        finally:
            c.close()
        obs, *_ = env.step(np.zeros((4, 3, 2)))
        assert obs.shape == (4, 3, 24)
        env.close()
    finally:
        server.stop()
