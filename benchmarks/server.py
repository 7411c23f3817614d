"""formation-server over loopback: step round trips through the Rust client and dm_env_rpc's
grpcio client, the remote faces' cost and throughput, pipelined steps, two servers behind one
client, fairness between clients and the memory of idle worlds, each beside same-run baselines.

Usage:
    pip install ".[remote]"
    python benchmarks/server.py            # about 3 minutes on 2 cores
    python benchmarks/server.py --quick    # shorter runs
    python benchmarks/server.py --awake    # every core kept busy by idle-priority loops (class Awake)
    python benchmarks/server.py --binary target/release/formation-server   # the standalone binary
Writes benchmarks/results/server.json (``--out``) and prints the Markdown table.

The servers run in separate processes: by default ``formation_gym.serve`` of this extension
module, so that the remote and the in-process figures come from one build of the core (the
standalone binary may have been built from other sources); ``--binary`` runs that instead.

Measured (127.0.0.1, paper_fig1_v0, N = 3, default settings; best of 3 runs for the latencies;
the machine's other load is not controlled, its load average is recorded at the start and the
end):
- raw step round trip of a single-env world, every observation: the Rust client
  (``_core.RemoteCore.step``, the reply decoded into its arrays) and dm_env_rpc's
  ``Connection.send(StepRequest)`` (grpcio), p50 / p99; the floor: a raw TCP round trip of the
  same bytes between two processes;
- ``formation_gym.remote.parallel_env`` step (dicts and infos included), both clients, vs the
  in-process one;
- ``formation_gym.remote.BatchEnv`` agent-steps/s vs the in-process ``BatchEnv`` at B = 64,
  1024, 4096 (all cores on both sides), fetching every output (the drop-in default, bit for bit
  the local infos) and the training outputs (``infos=["success"]``: obs, reward, terminated,
  truncated, success), through both clients, run in alternating slices so that load changes
  hit all; the floor: the in-process step plus a raw TCP round trip carrying the reply's bytes;
  the same ratios on median steps beside them;
- a pipelined loop at B = 1024 (``step_async``, 0.5 ms of waiting as for a policy on an
  accelerator, ``step_wait``) against the synchronous loop with the same wait, in process and
  remote (training outputs): throughput, and the median iteration beside it;
- the training outputs' throughput of one client over two servers (B split in halves) against
  one server; a 2-core machine runs both servers and the client on the same two cores, so it
  cannot show scaling: the figure says what sharding costs, not what it gains;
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
from typing import Any

import numpy as np

from markers import docs_page, machine, machine_caption, replace_between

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


def raw_tcp_transfer_s(sizes: list[int], n: int = 40, p99: bool = False) -> dict[int, Any]:
    """Median seconds (``p99``: p50 and p99, us) for a raw TCP request of 8 bytes and a reply of
    each size, two processes."""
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
            out[size] = percentiles(ts) if p99 else float(np.median(ts))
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


def rust_round_trips(addr: str, n: int) -> tuple[float, float]:
    """The Rust client's step of a single-env world, every observation decoded into its arrays."""
    from formation_gym import _core

    core = _core.RemoteCore([addr], {"scenario": SCENARIO})
    core.reset(None, None)
    a = np.zeros((1, 3, 2))
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        core.step(a)
        ts.append(time.perf_counter() - t0)
    core.close()
    return percentiles(ts)


def step_reply_bytes(conn, pb, tu) -> int:
    """The size of a single-env world's StepResponse with every observation."""
    world = conn.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor(SCENARIO)})).world_name
    specs = conn.send(pb.JoinWorldRequest(world_name=world)).specs
    conn.send(pb.StepRequest())
    reply = conn.exchange(
        pb.EnvironmentRequest(
            step=pb.StepRequest(
                actions={1: tu.pack_tensor(np.zeros((3, 2), np.float32))},
                requested_observations=list(specs.observations),
            )
        ),
        "step",
    )
    conn.send(pb.LeaveWorldRequest())
    conn.send(pb.DestroyWorldRequest(world_name=world))
    return len(reply.SerializeToString())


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


def wait_for(seconds: float) -> None:
    """Sleeps until ``seconds`` from now (the CPU free, as for a policy on an accelerator)."""
    end = time.perf_counter() + seconds
    while True:
        left = end - time.perf_counter()
        if left <= 0:
            return
        time.sleep(left)


def batch_rates(
    envs: dict,
    b: int,
    seconds: float,
    slices: int = 6,
    wait: float | None = None,
    iterations: dict[str, list[float]] | None = None,
) -> dict[str, float]:
    """Agent-steps/s of back-to-back steps of each env, run in alternating slices (random
    actions made before the clock). ``wait``: each step is followed by that many seconds of
    waiting, and an env whose name ends in ``_pipelined`` waits between ``step_async`` and
    ``step_wait`` instead. ``iterations``: filled with each env's loop iteration times, s."""
    acts = np.random.default_rng(0).uniform(-1, 1, (4, b, 3, 2)).astype(np.float32)
    steps = dict.fromkeys(envs, 0)
    spent = dict.fromkeys(envs, 0.0)
    for env in envs.values():
        env.reset(seed=0)
        env.step(acts[0])
    for _ in range(slices):
        for name, env in envs.items():
            n, t0 = 0, time.perf_counter()
            piped = name.endswith("_pipelined")
            times = iterations.setdefault(name, []) if iterations is not None else None
            t = t0
            while t - t0 < seconds / slices:
                if piped:
                    env.step_async(acts[n % 4])
                    wait_for(wait or 0.0)
                    env.step_wait()
                else:
                    env.step(acts[n % 4])
                    if wait:
                        wait_for(wait)
                n += 1
                t_end = time.perf_counter()
                if times is not None:
                    times.append(t_end - t)
                t = t_end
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
    ap.add_argument("--docs", action="store_true", help="write the table into docs/server.md")
    ap.add_argument("--from-json", help="print (and with --docs write) the table of a saved run")
    args = ap.parse_args()
    if args.from_json:
        with open(args.from_json) as f:
            saved = json.load(f)
        print(table(saved))
        if args.docs:
            replace_between(docs_page("server.md"), "server", table(saved))
        return

    from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb
    from dm_env_rpc.v1 import tensor_utils as tu

    import formation_gym as fg
    from formation_gym import remote

    n = 2000 if args.quick else 5000
    secs = 1.0 if args.quick else 3.0
    res: dict = {
        "machine": {**machine(), "python": platform.python_version()},
        "scenario": SCENARIO,
        "server": args.binary or "formation_gym.serve (this extension module)",
        "load_average_start": list(os.getloadavg()),
        "cores_kept_awake": args.awake,
    }
    # The Python server's world limit is the default 64: the idle-world check uses 100 worlds.
    server_cm = remote.LocalServer("--max-worlds", "200", binary=args.binary) if args.binary else None
    server_cm2 = remote.LocalServer(binary=args.binary) if args.binary else None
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
        reply_bytes = step_reply_bytes(conn, pb, tu)
        grpcio = best_of([raw_round_trips(conn, n, pb, tu) for _ in range(3)])
        conn.close()
        rust = best_of([rust_round_trips(addr, n) for _ in range(3)])
        tcp = best_of([raw_tcp_transfer_s([reply_bytes], n, p99=True)[reply_bytes] for _ in range(3)])
        res["raw_step_us"] = {
            "rust_p50": rust[0],
            "rust_p99": rust[1],
            "grpcio_p50": grpcio[0],
            "grpcio_p99": grpcio[1],
            "raw_tcp_p50": tcp[0],
            "raw_tcp_p99": tcp[1],
            "reply_bytes": reply_bytes,
        }

        steps: dict[str, tuple[float, float]] = {}
        for client in ("rust", "grpcio"):
            env = remote.parallel_env(addr, SCENARIO, client=client)
            steps[client] = best_of([parallel_env_steps(env, n) for _ in range(3)])
            env.close()
        lp = best_of([parallel_env_steps(fg.parallel_env(SCENARIO), n) for _ in range(3)])
        res["parallel_env_step_us"] = {
            "rust_p50": steps["rust"][0],
            "rust_p99": steps["rust"][1],
            "grpcio_p50": steps["grpcio"][0],
            "grpcio_p99": steps["grpcio"][1],
            "local_p50": lp[0],
            "local_p99": lp[1],
        }

        res["batch_agent_steps_per_s"] = {}
        for b in (64, 1024, 4096):
            envs: dict[str, Any] = {
                "local": fg.BatchEnv(SCENARIO, b),
                "rust": remote.BatchEnv(addr, SCENARIO, b),
                "rust_training": remote.BatchEnv(addr, SCENARIO, b, infos=TRAINING_INFOS),
                "grpcio": remote.BatchEnv(addr, SCENARIO, b, client="grpcio"),
                "grpcio_training": remote.BatchEnv(addr, SCENARIO, b, infos=TRAINING_INFOS, client="grpcio"),
            }
            its: dict[str, list[float]] = {}
            rates = batch_rates(envs, b, 2 * secs, slices=12, iterations=its)
            sizes = {k: sum(a.nbytes for a in envs[k].outputs.values()) for k in ("rust", "rust_training")}
            for k, e in envs.items():
                if k != "local":
                    e.close()
            loc = rates["local"]
            # The best rate any transport could reach here: the in-process step plus a raw TCP
            # round trip that carries the reply's bytes.
            tcp_s = raw_tcp_transfer_s(list(sizes.values()))
            t_local = b * 3 / loc
            floor = {k: b * 3 / (t_local + tcp_s[sizes[k]]) for k in sizes}
            row: dict[str, Any] = {**rates, "reply_bytes": sizes["rust"]}
            row["reply_bytes_training"] = sizes["rust_training"]
            row["raw_tcp_s"] = tcp_s[sizes["rust"]]
            row["raw_tcp_s_training"] = tcp_s[sizes["rust_training"]]
            row["floor"] = floor["rust"]
            row["floor_training"] = floor["rust_training"]
            for k in ("rust", "grpcio"):
                row[f"{k}_vs_local"] = rates[k] / loc
                row[f"{k}_training_vs_local"] = rates[f"{k}_training"] / loc
                row[f"{k}_vs_floor"] = rates[k] / floor["rust"]
                row[f"{k}_training_vs_floor"] = rates[f"{k}_training"] / floor["rust_training"]
            # The same ratios on median steps: the machine's other load lands on whichever env
            # runs at the time, and on the mean; the median step is what the code costs.
            p50 = {k: float(np.median(v)) for k, v in its.items()}
            row["p50_step_ms"] = {k: v * 1e3 for k, v in p50.items()}
            for k, size in (("rust", sizes["rust"]), ("rust_training", sizes["rust_training"])):
                row[f"{k}_vs_floor_p50"] = (p50["local"] + tcp_s[size]) / p50[k]
                row[f"{k}_vs_local_p50"] = p50["local"] / p50[k]
            res["batch_agent_steps_per_s"][str(b)] = row

        # Pipelining at B = 1024: 0.5 ms of waiting per step, after the step or while it runs.
        b = 1024
        local = fg.BatchEnv(SCENARIO, b)
        far = remote.BatchEnv(addr, SCENARIO, b, infos=TRAINING_INFOS)
        envs = {"local": local, "local_pipelined": local, "remote": far, "remote_pipelined": far}
        its: dict[str, list[float]] = {}
        rates = batch_rates(envs, b, 2 * secs, wait=0.5e-3, iterations=its)
        far.close()
        # The median iteration beside the throughput: the machine's other load lengthens the
        # tail of a loop with more thread hand-offs, which the mean carries and the median not.
        p50 = {k: float(np.median(v)) * 1e3 for k, v in its.items()}
        res["pipelined_b1024_wait_0.5ms_agent_steps_per_s"] = {
            **rates,
            "local_speedup": rates["local_pipelined"] / rates["local"],
            "remote_speedup": rates["remote_pipelined"] / rates["remote"],
            "p50_iteration_ms": p50,
            "local_p50_speedup": p50["local"] / p50["local_pipelined"],
            "remote_p50_speedup": p50["remote"] / p50["remote_pipelined"],
        }

        # Two servers behind one client (training outputs), against one server.
        with server_cm2 or PythonServer() as server2:
            addr2 = server2.address
            res["sharded_training_agent_steps_per_s"] = {}
            for b in (1024, 4096):
                envs = {
                    "one_server": remote.BatchEnv(addr, SCENARIO, b, infos=TRAINING_INFOS),
                    "two_servers": remote.BatchEnv([addr, addr2], SCENARIO, b, infos=TRAINING_INFOS),
                    "two_servers_grpcio": remote.BatchEnv(
                        [addr, addr2], SCENARIO, b, infos=TRAINING_INFOS, client="grpcio"
                    ),
                }
                rates = batch_rates(envs, b, 2 * secs)
                for e in envs.values():
                    e.close()
                res["sharded_training_agent_steps_per_s"][str(b)] = {
                    **rates,
                    "ratio": rates["two_servers"] / rates["one_server"],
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
    if args.docs:
        replace_between(docs_page("server.md"), "server", table(res))


def table(r: dict) -> str:
    b = r["batch_agent_steps_per_s"]
    p = r["parallel_env_step_us"]
    w = r["raw_step_us"]
    rows = [
        "| measure | Rust client | grpcio client | same-run baseline | target |",
        "|---|---|---|---|---|",
        f"| raw step round trip p50 / p99 ({w['reply_bytes']} B reply) | {w['rust_p50']:.0f} / {w['rust_p99']:.0f} us"
        f" ({w['rust_p50'] / w['grpcio_p50']:.2f}x grpcio) | {w['grpcio_p50']:.0f} / {w['grpcio_p99']:.0f} us | "
        f"raw TCP {w['raw_tcp_p50']:.0f} / {w['raw_tcp_p99']:.0f} us | p50 <= 120 us and <= 0.5x grpcio, p99 <= 1 ms |",
        f"| remote parallel_env.step p50 / p99 | {p['rust_p50']:.0f} / {p['rust_p99']:.0f} us "
        f"(local + {p['rust_p50'] - p['local_p50']:.0f}) | {p['grpcio_p50']:.0f} / {p['grpcio_p99']:.0f} us | "
        f"in process {p['local_p50']:.0f} / {p['local_p99']:.0f} us | p50 <= local + 120 us |",
    ]
    for key in ("64", "1024", "4096"):
        x = b[key]
        target = {"64": "", "1024": "; training >= 0.5x local", "4096": "; training >= 0.7x local"}[key]
        med = ""
        if "p50_step_ms" in x:
            med = (
                f"; median steps: {x['rust_vs_floor_p50']:.2f}x / {x['rust_training_vs_floor_p50']:.2f}x floor, "
                f"training {x['rust_training_vs_local_p50']:.2f}x local"
            )
        rows.append(
            f"| BatchEnv B={key} agent-steps/s, every output / training outputs | {x['rust']:.3g} "
            f"({x['rust_vs_floor']:.2f}x floor, {x['rust_vs_local']:.2f}x local) / {x['rust_training']:.3g} "
            f"({x['rust_training_vs_floor']:.2f}x floor, {x['rust_training_vs_local']:.2f}x local{med}) | "
            f"{x['grpcio']:.3g} ({x['grpcio_vs_floor']:.2f}x) / {x['grpcio_training']:.3g} "
            f"({x['grpcio_training_vs_floor']:.2f}x) | in process {x['local']:.3g}; raw TCP floor {x['floor']:.3g} / "
            f"{x['floor_training']:.3g} ({x['reply_bytes'] / 1e6:.2g} / {x['reply_bytes_training'] / 1e6:.2g} MB in "
            f"{x['raw_tcp_s'] * 1e3:.2g} / {x['raw_tcp_s_training'] * 1e3:.2g} ms) | >= 0.85x floor{target} |"
        )
    q = r["pipelined_b1024_wait_0.5ms_agent_steps_per_s"]
    m = q.get("p50_iteration_ms")

    def p50(k: str) -> str:
        if not m:
            return ""
        return f"; p50 iteration {m[k]:.3f} vs {m[k + '_pipelined']:.3f} ms ({q[k + '_p50_speedup']:.2f}x)"

    rows.append(
        f"| pipelined B=1024, 0.5 ms wait: step_async/step_wait vs step | remote {q['remote_pipelined']:.3g} vs "
        f"{q['remote']:.3g} ({q['remote_speedup']:.2f}x{p50('remote')}) | - | in process {q['local_pipelined']:.3g} vs "
        f"{q['local']:.3g} ({q['local_speedup']:.2f}x{p50('local')}) | >= 1.3x both |"
    )
    for key, x in r["sharded_training_agent_steps_per_s"].items():
        rows.append(
            f"| two servers, B={key} training outputs | {x['two_servers']:.3g} ({x['ratio']:.2f}x one server) | "
            f"{x['two_servers_grpcio']:.3g} | one server {x['one_server']:.3g} | reported (2 cores: no scaling) |"
        )
    f = r["fairness_single_env_under_b4096_us"]
    rows.append(f"| single-env step p99 while B=4096 steps | {f['p99']:.0f} us | - | - | <= 10 ms |")
    rows.append(f"| 100 idle joined worlds | +{r['idle_100_worlds_rss_mb']:.1f} MB RSS | - | - | <= 100 MB |")
    la0, la1 = r["load_average_start"][0], r["load_average_end"][0]
    awake = "every core kept busy by idle-priority loops" if r.get("cores_kept_awake") else "idle cores"
    rows.append(
        f"\n{machine_caption(r['machine'])}; load average (1 min) {la0:.1f} at the start, {la1:.1f} at the end; "
        f"{awake}; server: {r['server']}."
    )
    return "\n".join(rows)


if __name__ == "__main__":
    main()
