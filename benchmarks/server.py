"""formation-server over loopback: step round trips, the remote faces' cost and throughput,
fairness between clients, and the memory of idle worlds, each with a same-run baseline.

Usage:
    cargo build -p formation-server --release
    pip install ".[remote]"
    python benchmarks/server.py            # about 2 minutes on 2 cores
    python benchmarks/server.py --quick    # shorter runs
Writes benchmarks/results/server.json (``--out``) and prints the Markdown table.

Measured (server in a separate process, 127.0.0.1, paper_fig1_v0, N = 3, default integrator;
best of 3 runs for the latencies; the machine's other load is not controlled):
- raw step round trip: dm_env_rpc's ``Connection.send(StepRequest)``, every observation
  requested, p50 / p99; baseline: a do-nothing grpcio Python server in another process that
  answers every request with the same (canned) StepResponse;
- ``formation_gym.remote.parallel_env`` step (dicts and infos included) vs the in-process one;
- ``formation_gym.remote.BatchEnv`` agent-steps/s vs the in-process ``BatchEnv`` at B = 64,
  1024, 4096 (all cores on both sides);
- fairness: a single-env client's step p99 while another client steps B = 4096 back to back;
- RSS of the server with 100 idle joined single-env worlds (one connection each).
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

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIO = "paper_fig1_v0"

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


def batch_rate(env, b: int, seconds: float) -> float:
    """Agent-steps/s of back-to-back steps (random actions made before the clock)."""
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (4, b, 3, 2)).astype(np.float32)
    env.step(acts[0])
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.step(acts[steps % 4])
        steps += 1
    return steps * b * 3 / (time.perf_counter() - t0)


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "server.json"))
    ap.add_argument("--binary", default=None, help="formation-server binary (default: find_binary())")
    args = ap.parse_args()

    from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb
    from dm_env_rpc.v1 import tensor_utils as tu

    import formation_gym as fg
    from formation_gym import remote

    n = 2000 if args.quick else 5000
    secs = 1.0 if args.quick else 3.0
    res: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version()}, "scenario": SCENARIO}
    with remote.LocalServer("--max-worlds", "200", binary=args.binary) as server:
        addr = server.address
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
            renv = remote.BatchEnv(addr, SCENARIO, b)
            r = batch_rate(renv, b, secs)
            renv.close()
            lenv = fg.BatchEnv(SCENARIO, b)
            loc = batch_rate(lenv, b, secs)
            del lenv
            res["batch_agent_steps_per_s"][str(b)] = {"remote": r, "local": loc, "ratio": r / loc}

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

        # 100 idle joined worlds, one connection each.
        time.sleep(0.5)
        before = rss_kb(server.proc.pid)
        idle = [remote.parallel_env(addr, SCENARIO) for _ in range(100)]
        for e in idle:
            e.reset(seed=0)
        after = rss_kb(server.proc.pid)
        for e in idle:
            e.close()
        res["idle_100_worlds_rss_mb"] = (after - before) / 1024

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
            f"| BatchEnv B={key} agent-steps/s | {x['remote']:.3g} | in process {x['local']:.3g} "
            f"({x['ratio']:.2f}x) | >= {target}x |"
        )
    f = r["fairness_single_env_under_b4096_us"]
    rows.append(f"| single-env step p99 while B=4096 steps | {f['p99']:.0f} us | - | <= 10 ms |")
    rows.append(f"| 100 idle joined worlds | +{r['idle_100_worlds_rss_mb']:.1f} MB RSS | - | <= 100 MB |")
    return "\n".join(rows)


if __name__ == "__main__":
    main()
