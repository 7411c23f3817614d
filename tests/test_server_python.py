"""The server started from Python and from the CLI (formation_gym.serve, formation-gym serve)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import formation_gym as fg

pytest.importorskip("dm_env_rpc")
from formation_gym import remote  # noqa: E402 (needs the remote extra)


def test_serve_from_python_is_the_local_env_and_stops_freeing_the_port():
    server = fg.serve(port=0)
    try:
        assert server.running and server.port > 0
        env = remote.parallel_env(server.address, "paper_fig1_v0", shield="cbf", max_cycles=40)
        local = fg.parallel_env("paper_fig1_v0", shield="cbf", max_cycles=40)
        ro, _ = env.reset(seed=3)
        lo, _ = local.reset(seed=3)
        rng = np.random.default_rng(0)
        while local.agents:
            act = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in local.agents}  # the action spec is float32
            ro, rr, *_ = env.step(act)
            lo, lr, *_ = local.step(act)
            for a in lo:
                np.testing.assert_array_equal(ro[a], lo[a])
                assert rr[a] == lr[a]
        assert server.worlds == 1
        env.close()
    finally:
        server.stop(grace=1.0)
    assert not server.running and server.worlds == 0
    again = fg.serve(port=server.port)  # the port is free at once
    again.stop()


def test_serve_refuses_an_open_address_without_a_token_and_names_bad_settings(tmp_path):
    with pytest.raises(OSError, match="without a token"):
        fg.serve(host="0.0.0.0", port=0)
    with pytest.raises(fg.OptionsError, match="token_file: cannot read"):
        fg.serve(port=0, token_file=tmp_path / "missing")
    with pytest.raises(fg.OptionsError, match="port: must be in 0..=65535"):
        fg.serve(port=70000)
    busy = fg.serve(port=0)
    try:
        with pytest.raises(OSError, match=f"cannot listen on 127.0.0.1:{busy.port}"):
            fg.serve(port=busy.port)
    finally:
        busy.stop()


def test_serve_takes_the_limits_and_names_a_bad_one():
    for name in ("max_connections", "max_worlds", "max_env_agents", "max_message_mb"):
        with pytest.raises(fg.OptionsError, match=f"{name}: must be >= 1, got 0"):
            fg.serve(port=0, **{name: 0})
    with pytest.raises(fg.OptionsError, match="max_message_mb: must be <= 4095"):
        fg.serve(port=0, max_message_mb=5000)
    server = fg.serve(port=0, max_worlds=1, max_env_agents=30)
    try:
        first = remote.parallel_env(server.address, "paper_fig1_v0")
        with pytest.raises(fg.LimitError, match="at most 1 worlds"):
            remote.parallel_env(server.address, "paper_fig1_v0")
        first.close()
        # 11 envs x 3 robots > 30: refused before anything is allocated; 10 x 3 fits.
        with pytest.raises(fg.LimitError, match="30"):
            remote.BatchEnv(server.address, "paper_fig1_v0", 11)
        remote.BatchEnv(server.address, "paper_fig1_v0", 10).close()
    finally:
        server.stop()


def test_a_client_process_exits_without_errors_from_its_closed_connections():
    # grpc, imported first and so torn down late, holds a wrapper whose globals (the script's)
    # hold the last, closed connection and the client module: the connection's __del__ runs
    # after that module's globals are cleared, so the connection keeps what it needs in its
    # closure (else it raises there: sys is None). This script reproduces that every time.
    code = (
        "import sys, numpy as np, grpc\n"
        "import formation_gym as fg\n"
        "import formation_gym.remote._connection as c\n"
        "from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb, tensor_utils as tu\n"
        "server = fg.serve(port=0)\n"
        "orig = grpc.secure_channel\n"
        "for _ in range(2):\n"
        "    grpc.secure_channel = lambda a, c, options=None: orig(a, c, options=options)\n"
        "    conn = c.connect(server.address)\n"
        "    conn.close()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""


def test_the_cli_serves_until_sigterm():
    p = subprocess.Popen(
        [sys.executable, "-m", "formation_gym.cli", "serve", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "FORMATION_GYM_TOKEN": ""},
    )
    try:
        line = p.stdout.readline()
        m = re.search(r"serving dm_env_rpc on (127\.0\.0\.1:\d+)", line)
        assert m, line
        env = remote.BatchEnv(m.group(1), "paper_fig2_v0", 2)
        obs, _ = env.reset(seed=1)
        assert obs.shape == (2, 3, fg.BatchEnv("paper_fig2_v0", 2).obs_dim)
        env.close()
        p.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        assert p.wait(timeout=10) == 0
        assert time.monotonic() - t0 < 5
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stdout.close()
        p.stderr.close()


def test_serve_help_says_how_to_secure_it():
    out = subprocess.run(
        [sys.executable, "-m", "formation_gym.cli", "serve", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "--token-file" in out and "127.0.0.1" in out and "--insecure" in out
