"""formation-server over loopback: step round trips, the remote faces' cost and throughput,
fairness between clients, and the memory of idle worlds, each with a same-run baseline.

Usage:
    pip install ".[remote]"
    python benchmarks/server.py            # about 2 minutes on 2 cores
    python benchmarks/server.py --quick    # shorter runs
    python benchmarks/server.py --awake    # every core kept busy by idle-priority loops (class Awake)
    python benchmarks/server.py --binary target/release/formation-server   # the standalone binary
Writes benchmarks/results/server.json (``--out``) and prints the Markdown table.

The server runs in a separate process: by default ``formation_gym.serve`` of this extension
module, so that the remote and the in-process figures come from one build of the core (the
standalone binary may have been built from other sources); ``--binary`` runs that instead.

Measured (server in a separate process, 127.0.0.1, paper_fig1_v0, N = 3, default integrator;
best of 3 runs for the latencies; the machine's other load is not controlled, its load average
is recorded at the start and the end):
- raw step round trip: dm_env_rpc's ``Connection.send(StepRequest)``, every observation
  requested, p50 / p99; baseline: a do-nothing grpcio Python server in another process that
  answers every request with the same (canned) StepResponse;
- ``formation_gym.remote.parallel_env`` step (dicts and infos included) vs the in-process one;
- ``formation_gym.remote.BatchEnv`` agent-steps/s vs the in-process ``BatchEnv`` at B = 64,
  1024, 4096 (all cores on both sides), fetching every output (the drop-in default, bit for bit
  the local infos) and a training subset (``infos=["success"]``: obs, reward, terminated,
  truncated, success); the three are run in alternating slices so that load changes hit all;
- fairness: a single-env client's step p99 while another client steps B = 4096 back to back;
- RSS of the server with 100 idle joined single-env worlds (one connection each).
- the floor of the batched ratio over this loopback: the in-process step plus a raw TCP round
  trip between two Python processes that carries the reply's bytes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import textwrap
import threading
import time
from typing import Any

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIO = "paper_fig1_v0"
#: What a trainer reads besides obs, reward, terminated and truncated.
TRAINING_INFOS = ["success"]

#: A raw TCP peer in another process: answers each 8-byte length with that many bytes (the
#: floor any transport of a reply of that size pays on the host's loopback).
RAW_TCP_PEER = textwrap.dedent(
    """
    import socket, struct
    srv = socket.socket(); srv.bind(("127.0.0.1", 0)); srv.listen(1)
    print(srv.getsockname()[1], flush=True)
    c, _ = srv.accept(); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    data = b""
    while True:
        head = c.recv(8)
        if len(head) < 8:
            break
        (n,) = struct.unpack("<Q", head)
        if len(data) != n:
            data = bytes(n)
        c.sendall(data)
    """
)

CANNED_SERVER = textwrap.dedent(
    """
    import sys, time
    from concurrent import futures
    import grpc
    from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb, dm_env_rpc_pb2_grpc as pbg
    reply = pb.EnvironmentResponse.FromString(bytes.fromhex(sys.argv[1]))
    class Canned(pbg.EnvironmentServicer):
        def Process(self, requests, context):
            for _ in requests:
                yield reply
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pbg.add_EnvironmentServicer_to_server(Canned(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    server.wait_for_termination()
    """
)


def percentiles(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def best_of(runs: list[tuple[float, float]]) -> tuple[float, float]:
    return min(r[0] for r in runs), min(r[1] for r in runs)


def raw_round_trips(conn, n: int, pb, tu) -> tuple[float, float]:
    act = {1: tu.pack_tensor(np.zeros((3, 2), np.float32))}
    world = conn.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor(SCENARIO)})).world_name
    specs = conn.send(pb.JoinWorldRequest(world_name=world)).specs
    req = pb.StepRequest(actions=act, requested_observations=list(specs.observations))
    conn.send(pb.StepRequest())
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        conn.send(req)
        ts.append(time.perf_counter() - t0)
    conn.send(pb.LeaveWorldRequest())
    conn.send(pb.DestroyWorldRequest(world_name=world))
    return percentiles(ts)


def canned_round_trips(reply_bytes: bytes, n: int, pb, tu) -> tuple[float, float]:
    from formation_gym.remote import connect

    proc = subprocess.Popen([sys.executable, "-c", CANNED_SERVER, reply_bytes.hex()], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        conn = connect(f"127.0.0.1:{port}")
        req = pb.StepRequest(actions={1: tu.pack_tensor(np.zeros((3, 2), np.float32))})
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            conn.send(req)
            ts.append(time.perf_counter() - t0)
        conn.close()
        return percentiles(ts)
    finally:
        proc.kill()
        proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


def raw_tcp_transfer_s(sizes: list[int], n: int = 40) -> dict[int, float]:
    """Median seconds for a raw TCP request of 8 bytes and a reply of each size, two processes."""
    import socket
    import struct

    proc = subprocess.Popen([sys.executable, "-c", RAW_TCP_PEER], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        s = socket.create_connection(("127.0.0.1", int(proc.stdout.readline())))
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        out = {}
        for size in sizes:
            buf = memoryview(bytearray(size))
            ts = []
            for _ in range(n):
                t0 = time.perf_counter()
                s.sendall(struct.pack("<Q", size))
                got = 0
                while got < size:
                    got += s.recv_into(buf[got:], size - got)
                ts.append(time.perf_counter() - t0)
            out[size] = float(np.median(ts))
        s.close()
        return out
    finally:
        proc.kill()
        proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


class Awake:
    """Two idle-priority busy loops, so that no core halts between messages: on a 2-core virtual
    machine an idle vCPU's wake-up costs 40-100 us per hop (a raw TCP ping-pong between two Python
    processes is ~80 us p50 when idle, ~7 us when the cores are busy), as it does not on a machine
    that is training. Against the measured processes they get at most 1.5% of a core (CFS weights of
    nice 19 and 0: 15 and 1024)."""

    def __init__(self, on: bool) -> None:
        self.on = on
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> Awake:
        if self.on:
            spin = "while True: pass"
            cmd = ["nice", "-n", "19", sys.executable, "-c", spin]
            self.procs = [subprocess.Popen(cmd) for _ in range(os.cpu_count() or 1)]
            time.sleep(0.3)
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()
            p.wait()


def step_reply(conn, pb, tu) -> bytes:
    """A real StepResponse (every observation) of the server, for the canned baseline."""
    world = conn.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor(SCENARIO)})).world_name
    specs = conn.send(pb.JoinWorldRequest(world_name=world)).specs
    conn.send(pb.StepRequest())
    stream = conn._stream
    stream.write(
        pb.EnvironmentRequest(
            step=pb.StepRequest(
                actions={1: tu.pack_tensor(np.zeros((3, 2), np.float32))},
                requested_observations=list(specs.observations),
            )
        )
    )
    reply = stream.read()
    conn.send(pb.LeaveWorldRequest())
    conn.send(pb.DestroyWorldRequest(world_name=world))
    return reply.SerializeToString()


def parallel_env_steps(env, n: int) -> tuple[float, float]:
    env.reset(seed=0)
    zero = np.zeros(2, np.float32)
    ts = []
    for _ in range(n):
        if not env.agents:
            env.reset()
        a = {ag: zero for ag in env.agents}
        t0 = time.perf_counter()
        env.step(a)
        ts.append(time.perf_counter() - t0)
    return percentiles(ts)


def batch_rates(envs: dict, b: int, seconds: float, slices: int = 6) -> dict[str, float]:
    """Agent-steps/s of back-to-back steps of each env, run in alternating slices (random
    actions made before the clock)."""
    acts = np.random.default_rng(0).uniform(-1, 1, (4, b, 3, 2)).astype(np.float32)
    steps = dict.fromkeys(envs, 0)
    spent = dict.fromkeys(envs, 0.0)
    for env in envs.values():
        env.reset(seed=0)
        env.step(acts[0])
    for _ in range(slices):
        for name, env in envs.items():
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds / slices:
                env.step(acts[n % 4])
                n += 1
            spent[name] += time.perf_counter() - t0
            steps[name] += n
    return {name: steps[name] * b * 3 / spent[name] for name in envs}


class PythonServer:
    """``formation_gym.serve`` of this extension module in a subprocess."""

    CODE = (
        "import sys, formation_gym as fg; s = fg.serve(port=0, threads=2, max_worlds=200); "
        "print(s.port, flush=True); "
        "sys.stdin.read(); s.stop(2.0)"
    )

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", self.CODE], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        assert self.proc.stdout is not None
        self.address = f"127.0.0.1:{int(self.proc.stdout.readline())}"

    def __enter__(self) -> PythonServer:
        return self

    def __exit__(self, *exc) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()  # the server stops when its stdin ends
        self.proc.wait(timeout=10)


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "server.json"))
    ap.add_argument("--binary", default=None, help="formation-server binary (default: find_binary())")
    ap.add_argument(
        "--awake",
        action="store_true",
        help="keep every core busy with idle-priority loops (see Awake): idle cores' wake-ups left out",
    )
    args = ap.parse_args()

    from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb
    from dm_env_rpc.v1 import tensor_utils as tu

    import formation_gym as fg
    from formation_gym import remote

    n = 2000 if args.quick else 5000
    secs = 1.0 if args.quick else 3.0
    res: dict = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "scenario": SCENARIO,
        "server": args.binary or "formation_gym.serve (this extension module)",
        "load_average_start": list(os.getloadavg()),
        "cores_kept_awake": args.awake,
    }
    # The Python server's world limit is the default 64: the idle-world check uses 100 worlds.
    server_cm = remote.LocalServer("--max-worlds", "200", binary=args.binary) if args.binary else None
    with Awake(args.awake), server_cm or PythonServer() as server:
        addr = server.address
        # 100 idle joined worlds, one connection each, first: a server that has held big worlds
        # reuses their freed heap, and the figure would say nothing.
        time.sleep(0.5)
        before = rss_kb(server.proc.pid)
        n_idle = 100
        idle = [remote.parallel_env(addr, SCENARIO) for _ in range(n_idle)]
        for e in idle:
            e.reset(seed=0)
        after = rss_kb(server.proc.pid)
        for e in idle:
            e.close()
        res["idle_100_worlds_rss_mb"] = (after - before) / 1024
        conn = remote.connect(addr)
        reply = step_reply(conn, pb, tu)
        rust = best_of([raw_round_trips(conn, n, pb, tu) for _ in range(3)])
        conn.close()
        canned = best_of([canned_round_trips(reply, n, pb, tu) for _ in range(3)])
        res["raw_step_us"] = {"p50": rust[0], "p99": rust[1], "reply_bytes": len(reply)}
        res["canned_grpcio_python_us"] = {"p50": canned[0], "p99": canned[1]}

        env = remote.parallel_env(addr, SCENARIO)
        rp = best_of([parallel_env_steps(env, n) for _ in range(3)])
        env.close()
        lp = best_of([parallel_env_steps(fg.parallel_env(SCENARIO), n) for _ in range(3)])
        res["parallel_env_step_us"] = {"remote_p50": rp[0], "remote_p99": rp[1], "local_p50": lp[0], "local_p99": lp[1]}

        res["batch_agent_steps_per_s"] = {}
        for b in (64, 1024, 4096):
            envs: dict[str, Any] = {
                "local": fg.BatchEnv(SCENARIO, b),
                "remote": remote.BatchEnv(addr, SCENARIO, b),
                "remote_subset": remote.BatchEnv(addr, SCENARIO, b, infos=TRAINING_INFOS),
            }
            rates = batch_rates(envs, b, 3 * secs)
            sizes = {k: sum(a.nbytes for a in envs[k].outputs.values()) for k in ("remote", "remote_subset")}
            envs["remote"].close()
            envs["remote_subset"].close()
            loc = rates["local"]
            # The best ratio any transport could reach here: the in-process step plus a raw TCP
            # round trip that carries the reply's bytes.
            tcp = raw_tcp_transfer_s(list(sizes.values()))
            t_local = b * 3 / loc
            res["batch_agent_steps_per_s"][str(b)] = {
                **rates,
                "ratio": rates["remote"] / loc,
                "ratio_subset": rates["remote_subset"] / loc,
                "reply_bytes": sizes["remote"],
                "reply_bytes_subset": sizes["remote_subset"],
                "raw_tcp_s": tcp[sizes["remote"]],
                "raw_tcp_s_subset": tcp[sizes["remote_subset"]],
                "tcp_floor_ratio": t_local / (t_local + tcp[sizes["remote"]]),
                "tcp_floor_ratio_subset": t_local / (t_local + tcp[sizes["remote_subset"]]),
            }

        # Fairness: a B = 4096 client steps back to back while a single-env client is timed.
        stop = threading.Event()

        def hog() -> None:
            big = remote.BatchEnv(addr, SCENARIO, 4096)
            big.reset(seed=0)
            a = np.zeros((4096, 3, 2), np.float32)
            while not stop.is_set():
                big.step(a)
            big.close()

        th = threading.Thread(target=hog)
        th.start()
        time.sleep(0.5)
        env = remote.parallel_env(addr, SCENARIO)
        fair = parallel_env_steps(env, n // 2)
        env.close()
        stop.set()
        th.join()
        res["fairness_single_env_under_b4096_us"] = {"p50": fair[0], "p99": fair[1]}

    res["load_average_end"] = list(os.getloadavg())
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)
    print(table(res))


def table(r: dict) -> str:
    b = r["batch_agent_steps_per_s"]
    p = r["parallel_env_step_us"]
    rows = [
        "| measure | formation-server | same-run baseline | target |",
        "|---|---|---|---|",
        f"| raw step round trip p50 / p99 | {r['raw_step_us']['p50']:.0f} / {r['raw_step_us']['p99']:.0f} us | "
        f"grpcio Python do-nothing server {r['canned_grpcio_python_us']['p50']:.0f} / "
        f"{r['canned_grpcio_python_us']['p99']:.0f} us | <= 150 us / 1 ms, p50 <= 0.8x baseline |",
        f"| remote parallel_env.step p50 / p99 | {p['remote_p50']:.0f} / {p['remote_p99']:.0f} us | "
        f"in process {p['local_p50']:.0f} / {p['local_p99']:.0f} us | p50 <= 250 us |",
    ]
    for key, target in (("64", 0.2), ("1024", 0.6), ("4096", 0.7)):
        x = b[key]
        rows.append(
            f"| BatchEnv B={key} agent-steps/s, every output / training subset | {x['remote']:.3g} "
            f"({x['ratio']:.2f}x) / {x['remote_subset']:.3g} ({x['ratio_subset']:.2f}x) | in process "
            f"{x['local']:.3g}; raw TCP floor {x['tcp_floor_ratio']:.2f}x / {x['tcp_floor_ratio_subset']:.2f}x "
            f"({x['reply_bytes'] / 1e6:.2g} / {x['reply_bytes_subset'] / 1e6:.2g} MB in "
            f"{x['raw_tcp_s'] * 1e3:.2g} / {x['raw_tcp_s_subset'] * 1e3:.2g} ms) | >= {target}x |"
        )
    f = r["fairness_single_env_under_b4096_us"]
    rows.append(f"| single-env step p99 while B=4096 steps | {f['p99']:.0f} us | - | <= 10 ms |")
    rows.append(f"| 100 idle joined worlds | +{r['idle_100_worlds_rss_mb']:.1f} MB RSS | - | <= 100 MB |")
    la0, la1 = r["load_average_start"][0], r["load_average_end"][0]
    awake = "every core kept busy by idle-priority loops" if r.get("cores_kept_awake") else "idle cores"
    rows.append(f"\nLoad average (1 min) {la0:.1f} at the start, {la1:.1f} at the end; {awake}; server: {r['server']}.")
    return "\n".join(rows)


if __name__ == "__main__":
    main()
