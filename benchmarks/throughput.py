"""Throughput of formation-gym against its peers, measured side by side in one run.

Usage:
    pip install ".[bench]"                   # vmas with torch, mpe2
    python benchmarks/throughput.py          # full grid (long: about 10 min on 2 cores)
    python benchmarks/throughput.py --quick  # a small grid, a minute
    python benchmarks/throughput.py --workloads-only  # the honest workloads alone, a few minutes
Writes benchmarks/results/throughput.json and its Markdown tables; with --readme, the headline
table into the README and the full tables into docs/performance.md (between their ``perf``
markers; ``--from-json FILE --readme`` rewrites both from a saved run).

Measured, time per step only (action generation excluded):
- the headline, honest workloads: `BatchEnv` B = 4096 on the paper scenarios (obstacles in the
  robots' path) and on the families (a new layout at every reset), random actions (a fresh draw
  each step from a pool) and the paper's law (mode residual, zero actions), autoreset on, with
  the exact free-space step on (the default) and off (`sim.exact_free_space = false`: the
  located-crossing integrators alone), 1 thread and all cores; the free-space layout as a labelled row;
- formation-gym BatchEnv: B x N x obstacles on layouts with the obstacles in the path (drawn
  once from random_dense_v0 with N robots and m obstacles, then a fixed scenario), default
  integrator settings (RK4, 8 substeps), random actions, 1 thread and all cores; the cost per
  env step against N (deg + m) from the same cells;
- N = 3, 2 obstacles out of reach (free space: what the NumPy version models), default and
  1 substep, beside the peers;
- formation-gym parallel_env (one env, Python dicts included): steps/s, us/step;
- VMAS `navigation` on CPU (torch), same N and B;
- PettingZoo MPE2 `simple_spread` (v4 in mpe2 1.2, v3 before; one env, parallel API);
- a hand-written batched NumPy version of the same law and RK4 (switch evaluated at each
  stage, broadcasting, in-place where NumPy allows), same N and B;
- bytes per env and the peak RSS of a B = 65536 process.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

from markers import cpu_model, docs_page, readme, replace_between

HERE = os.path.dirname(os.path.abspath(__file__))


def scenario(n: int, m: int, substeps: int = 8) -> dict:
    """n robots on a circle heading for the origin, m obstacles on a grid beside their path."""
    ang = 2 * np.pi * np.arange(n) / n
    rad = 1.0 + 0.05 * n
    off = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    start = np.array([30.0, 30.0])
    edges = [[i, (i + 1) % n] for i in range(n)] if n > 2 else [[0, 1], [1, 2], [0, 2]]
    edges += [[i, (i + n // 2) % n] for i in range(n // 2) if n > 3 and (i + n // 2) % n != (i + 1) % n]
    seen, uniq = set(), []
    for i, j in edges:
        key = (min(i, j), max(i, j))
        if i != j and key not in seen:
            seen.add(key)
            uniq.append([i, j])
    obstacles = [{"center": [-20.0 + 4.0 * (k % 8), -20.0 - 4.0 * (k // 8)], "radius": 0.75} for k in range(m)]
    return {
        "name": f"bench_n{n}_m{m}",
        "agents": [{"position": (start + q).tolist()} for q in off],
        "formation": {"offsets": off.tolist()},
        "graph": {"edges": uniq},
        "obstacles": obstacles,
        "gains": {"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10},
        "r_safe": 0.5,
        "sim": {"dt": 0.01, "t_final": 1000.0, "substeps": substeps},
    }


def timeit(step, min_time: float, max_iters: int = 100000, repeats: int = 3) -> float:
    """Best of `repeats` runs of seconds per call of step() (each run at least min_time)."""
    step()
    best = float("inf")
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            step()
            n += 1
            el = time.perf_counter() - t0
            if el >= min_time or n >= max_iters:
                break
        best = min(best, el / n)
    return best


def in_path_scenario(n: int, m: int) -> dict:
    """A layout with the obstacles in the robots' path: random_dense_v0's draw of seed 0 with n
    robots and m obstacles (start, goal and obstacle field of that family), as a fixed scenario
    at the default integrator settings."""
    import formation_gym as fg

    with open(os.path.join(HERE, "..", "envs", "random_dense_v0.json"), encoding="utf-8") as f:
        d = json.load(f)
    d["agents"] = n
    d["obstacles"]["count"] = m
    drawn = json.loads(fg.scenarios.Family.from_json(json.dumps(d)).sample(0)[0].to_json())
    drawn["name"] = f"in_path_n{n}_m{m}"
    drawn["sim"] = {"dt": 0.01, "t_final": 1000.0}
    return drawn


def bench_batch(n, m, b, threads, substeps, min_time, layout="path"):
    """Agent-steps/s of BatchEnv on `layout` "path" (`in_path_scenario`) or "free"
    (`scenario`: the obstacles out of reach), random actions as in `bench_workload`, after a
    warm-up of 100 steps or 2 s."""
    import formation_gym as fg

    if layout == "path":
        d = in_path_scenario(n, m)
        d["sim"]["substeps"] = substeps
    else:
        d = scenario(n, m, substeps)
    env = fg.BatchEnv(d, b, num_threads=threads, max_cycles=1000)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    pool = [rng.uniform(-1, 1, (b, n, 2)) for _ in range(16)]
    it = [0]

    def step():
        env.step(pool[it[0] % len(pool)])
        it[0] += 1

    t0 = time.perf_counter()
    while it[0] < 100 and time.perf_counter() - t0 < 2.0:
        step()
    s = timeit(step, min_time)
    return {"env_steps_s": b / s, "agent_steps_s": b * n / s, "bytes_per_env": env.bytes_per_env}


WORKLOADS = [
    "paper_fig1_v0",
    "paper_fig2_v0",
    "random_n4_v0",
    "random_sparse_v0",
    "random_dense_v0",
    "corridor_v0",
    "random_large_v0",
    "free_space_n3_m2",
]

# A batch needs one robot and obstacle count: families that draw them get them fixed (robots
# at 4, or 20 for random_large_v0; obstacles at the family's largest count).
FIXED_N = {"random_sparse_v0": 4, "random_dense_v0": 4, "corridor_v0": 4, "random_large_v0": 20}


def workload_source(name: str, exact: bool):
    """The scenario or family `name` with `sim.exact_free_space` set (None: as in the file, for
    builds that predate the field); `free_space_n3_m2` is the layout of `scenario(3, 2)`, whose
    obstacles are out of the robots' reach."""
    import formation_gym as fg

    if name == "free_space_n3_m2":
        d = scenario(3, 2)
    else:
        with open(os.path.join(HERE, "..", "envs", f"{name}.json"), encoding="utf-8") as f:
            d = json.load(f)
    if name in FIXED_N:
        d["agents"] = FIXED_N[name]
        count = d["obstacles"]["count"]
        d["obstacles"]["count"] = max(count) if isinstance(count, list) else count
    if exact is not None:
        d.setdefault("sim", {})["exact_free_space"] = exact
    text = json.dumps(d)
    return fg.scenarios.Family.from_json(text) if "family" in d else fg.Scenario.from_json(text)


def bench_workload(name, b, threads, policy, exact, min_time):
    """Agent-steps/s of BatchEnv on a workload: `policy` "random" (a fresh uniform action per
    step, from a pool of 16 draws) or "law" (mode residual, zero actions: the paper's law)."""
    import formation_gym as fg

    opts = {"mode": "residual"} if policy == "law" else {}
    env = fg.BatchEnv(workload_source(name, exact), b, num_threads=threads, max_cycles=1000, **opts)
    env.reset(seed=0)
    k = len(env.agents)
    rng = np.random.default_rng(0)
    pool = [rng.uniform(-1, 1, (b, k, 2)) for _ in range(16)] if policy == "random" else [np.zeros((b, k, 2))]
    it = [0]

    def step():
        env.step(pool[it[0] % len(pool)])
        it[0] += 1

    # Warm up past the first episodes' starts, so that the timing sees the steady mix of
    # free-space steps, annulus passes and resets.
    for _ in range(100):
        step()
    s = timeit(step, min_time, repeats=2)
    return {"env_steps_s": b / s, "agent_steps_s": b * k / s}


def bench_workloads(b, threads_list, min_time, names=WORKLOADS):
    """The paper scenarios and the free-space layout with both policies and thread counts; the
    families (a new layout at every reset) with both policies on all cores."""
    rows = []
    for name in names:
        family = name.startswith(("random_", "corridor_"))
        for policy in ("random", "law"):
            for th in threads_list[-1:] if family else threads_list:
                for exact in (True, False):
                    r = bench_workload(name, b, th, policy, exact, min_time)
                    rows.append({"workload": name, "policy": policy, "b": b, "threads": th, "exact": exact, **r})
                    print(json.dumps(rows[-1]), flush=True)
    return rows


def vmas_figure(vmas):
    """The VMAS figure a ratio is against, with the two measurements it is the faster of."""
    if not vmas:
        return "not installed"
    runs = vmas.get("runs")
    if not runs:
        return f"{fmt(vmas['agent_steps_s'])} agent-steps/s"
    return (
        f"{fmt(vmas['agent_steps_s'])} agent-steps/s, the faster of two measurements just before and"
        f" just after these rows: {fmt(runs[0])} and {fmt(runs[1])}"
    )


def workloads_table(rows, cores, vmas=None):
    def get(**kw):
        for r in rows:
            if all(r.get(k) == v for k, v in kw.items()):
                return r
        return None

    b = rows[0]["b"]
    lines = [
        f"Agent-steps/s of `BatchEnv`, B = {b}, default integrator settings, autoreset on; exact "
        "free-space steps on (the default) / off (the located-crossing integrators alone), 1 thread and "
        f"{cores} cores; the last column against VMAS `navigation` on CPU, N = 3, the same B and"
        f" cores, same run ({vmas_figure(vmas)}):",
        "",
        "| workload | policy | 1 thread, exact / off | speed-up | all cores, exact / off | speed-up | vs VMAS |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(r["workload"] for r in rows):
        for policy in ("random", "law"):
            cells = []
            for th in (1, cores):
                on, off = (
                    get(workload=name, policy=policy, threads=th, exact=True),
                    get(workload=name, policy=policy, threads=th, exact=False),
                )
                if not (on and off):
                    cells += ["-", "-"]
                    continue
                cells += [
                    f"{fmt(on['agent_steps_s'])} / {fmt(off['agent_steps_s'])}",
                    f"{on['agent_steps_s'] / off['agent_steps_s']:.2f}x",
                ]
            if all(c == "-" for c in cells):
                continue
            top = get(workload=name, policy=policy, threads=cores, exact=True)
            cells.append(f"{top['agent_steps_s'] / vmas['agent_steps_s']:.1f}x" if top and vmas else "-")
            if name.startswith("free_space"):
                label = name + " (free space, obstacles out of reach)"
            else:
                label = name + (f" (N = {FIXED_N[name]}, obstacles fixed)" if name in FIXED_N else "")
            lines.append(f"| {label} | {policy} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bench_parallel_env(min_time):
    import formation_gym as fg

    env = fg.parallel_env("paper_fig1_v0", max_cycles=10**6, terminate_on_collision=False, success_tol=1e-12)
    env.reset(seed=0)
    acts = {a: np.zeros(2, np.float32) for a in env.agents}
    s = timeit(lambda: env.step(acts), min_time)
    return {"steps_s": 1 / s, "us_per_step": 1e6 * s}


def bench_mpe2(min_time):
    import importlib

    # mpe2 1.2 renamed simple_spread_v3 to simple_spread_v4 (same task, N = 3).
    for name in ("simple_spread_v4", "simple_spread_v3"):
        try:
            mod = importlib.import_module(f"mpe2.{name}")
            break
        except ImportError:
            continue
    else:
        return None
    env = mod.parallel_env(max_cycles=10**9, continuous_actions=True)
    env.reset(seed=0)
    acts = {a: env.action_space(a).sample() for a in env.agents}
    s = timeit(lambda: env.step(acts), min_time)
    return {"steps_s": 1 / s, "us_per_step": 1e6 * s, "env": name}


def bench_vmas(n, b, threads, min_time):
    try:
        import torch
        import vmas
    except ImportError:
        return None
    torch.set_num_threads(threads)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = vmas.make_env("navigation", num_envs=b, device="cpu", continuous_actions=True, n_agents=n, max_steps=None)
    env.reset()
    g = torch.Generator().manual_seed(0)
    acts = [torch.rand(b, 2, generator=g) * 2 - 1 for _ in range(n)]
    with torch.no_grad():
        s = timeit(lambda: env.step(acts), min_time, max_iters=2000)
    return {"env_steps_s": b / s, "agent_steps_s": b * n / s}


class NumpyBatch:
    """What a careful user would write in NumPy: the same law and RK4 (switch evaluated at
    every stage), broadcast over (B, N, 2)."""

    def __init__(self, d, b, u_max=10.0):
        n = len(d["agents"])
        self.n, self.b = n, b
        L = np.zeros((n, n))
        for i, j in d["graph"]["edges"]:
            L[i, j] -= 1
            L[j, i] -= 1
            L[i, i] += 1
            L[j, j] += 1
        self.L = L
        self.off = np.array(d["formation"]["offsets"])
        self.c = np.array([o["center"] for o in d["obstacles"]]).reshape(-1, 2)
        self.R = np.array([o["radius"] for o in d["obstacles"]])
        g = d["gains"]
        self.g = g
        self.r_safe = d["r_safe"]
        self.h = d["sim"]["dt"] / d["sim"]["substeps"]
        self.sub = d["sim"]["substeps"]
        self.u_max = u_max
        p0 = np.array([a["position"] for a in d["agents"]])
        self.p = np.broadcast_to(p0, (b, n, 2)).copy()
        self.z = np.zeros((b, n, 2))
        self.gam = np.zeros((b, 2))

    def rhs(self, p, z, gam, u):
        g = self.g
        pc = p.mean(axis=1)
        r = p[:, :, None, :] - self.c
        dist = np.linalg.norm(r, axis=3)
        d = dist - self.R
        on = d <= self.r_safe
        alpha = (r / (dist * np.abs(d))[..., None] * on[..., None]).sum(axis=2)
        dz = -g["c_zeta"] * (self.L @ z) + g["c_alpha"] * alpha
        return u, dz, -pc

    def step(self, actions):
        u = self.u_max * np.clip(actions, -1, 1)
        h = self.h
        for _ in range(self.sub):
            p, z, gam = self.p, self.z, self.gam
            k1 = self.rhs(p, z, gam, u)
            k2 = self.rhs(p + 0.5 * h * k1[0], z + 0.5 * h * k1[1], gam + 0.5 * h * k1[2], u)
            k3 = self.rhs(p + 0.5 * h * k2[0], z + 0.5 * h * k2[1], gam + 0.5 * h * k2[2], u)
            k4 = self.rhs(p + h * k3[0], z + h * k3[1], gam + h * k3[2], u)
            for s, ks in ((self.p, 0), (self.z, 1), (self.gam, 2)):
                s += h / 6 * (k1[ks] + 2 * k2[ks] + 2 * k3[ks] + k4[ks])
        # the reference action, as the env reports it
        pc = self.p.mean(axis=1, keepdims=True)
        ug = -self.g["c_p"] * pc + self.g["c_i"] * self.gam[:, None, :]
        return (self.g["c_f"] * (self.L @ (self.off - self.p)) + ug + self.z) / self.u_max


def bench_vmas_around(run, n, b, threads, min_time):
    """`run()` with VMAS measured just before and just after it: its result and the faster of
    the two VMAS figures (both kept under "runs"), so that a ratio against VMAS is not inflated
    by a slow minute of the host's. None for VMAS where it is not installed."""
    before = bench_vmas(n, b, threads, min_time)
    out = run()
    after = bench_vmas(n, b, threads, min_time)
    if before is None or after is None:
        return out, None
    best = max(before, after, key=lambda r: r["agent_steps_s"])
    return out, {**best, "runs": [before["agent_steps_s"], after["agent_steps_s"]]}


def bench_numpy(n, m, b, substeps, min_time):
    env = NumpyBatch(scenario(n, m, substeps), b)
    a = np.random.default_rng(0).uniform(-1, 1, (b, n, 2))
    s = timeit(lambda: env.step(a), min_time, max_iters=2000)
    return {"env_steps_s": b / s, "agent_steps_s": b * n / s}


def peak_rss_child(b):
    code = (
        f"import resource, numpy as np, formation_gym as fg, sys; sys.path.insert(0, {HERE!r});"
        "from throughput import scenario;"
        f"env = fg.BatchEnv(scenario(3, 2), {b:d}, max_cycles=1000); env.reset(seed=0);"
        f"a = np.zeros(({b:d}, 3, 2));\nfor _ in range(3): env.step(a)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip()) * 1024


def versions():
    out = {"python": platform.python_version()}
    for mod in ("formation_gym", "numpy", "torch", "vmas", "mpe2", "pettingzoo", "gymnasium"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except ImportError:
            out[mod] = None
    if out["formation_gym"] is not None:
        # "pgo" for a build of dev/build_pgo, "release" for pip's.
        import formation_gym._core as core

        out["formation_gym build"] = getattr(core, "__build__", "?")
    return out


def fmt(x):
    return "-" if x is None else f"{x:.3g}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--readme", action="store_true", help="write the table into README.md")
    ap.add_argument("--min-time", type=float, default=None)
    ap.add_argument("--from-json", help="print (and with --readme write) the tables of a saved run")
    ap.add_argument("--workloads-only", action="store_true", help="only the honest workloads (B = 4096)")
    ap.add_argument("--workloads", nargs="+", default=WORKLOADS, choices=WORKLOADS, help="with --workloads-only")
    args = ap.parse_args()
    if args.workloads_only:
        cores = os.cpu_count() or 1
        t0 = time.time()
        mt = args.min_time or 0.5
        rows, vm = bench_vmas_around(
            lambda: bench_workloads(4096, sorted({1, cores}), mt, args.workloads), 3, 4096, cores, mt
        )
        res = {"cpu": cpu_model(), "cores": cores, "versions": versions(), "workloads": rows, "vmas_workloads": vm}
        res["seconds"] = time.time() - t0
        os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
        with open(os.path.join(HERE, "results", "throughput_workloads.json"), "w") as f:
            json.dump(res, f, indent=1)
        print(workloads_table(rows, cores, vm))
        return
    if args.from_json:
        with open(args.from_json) as f:
            res = json.load(f)
        print(table(res))
        if args.readme:
            write_readme(res)
        return
    quick = args.quick
    min_time = args.min_time or (0.05 if quick else 0.3)
    cores = os.cpu_count() or 1
    Bs = [1, 32, 1024] if quick else [1, 32, 1024, 4096, 65536]
    Ns = [3, 10] if quick else [3, 10, 50]
    Ms = [2] if quick else [2, 16]
    res = {"cpu": cpu_model(), "cores": cores, "date": datetime.date.today().isoformat(), "versions": versions()}
    res.update({"batch": [], "peers": {}})
    t_start = time.time()
    wb = 1024 if quick else 4096
    res["workloads"], res["vmas_workloads"] = bench_vmas_around(
        lambda: bench_workloads(
            wb, sorted({1, cores}), min_time, WORKLOADS[:1] + WORKLOADS[-1:] if quick else WORKLOADS
        ),
        3,
        wb,
        cores,
        max(min_time, 0.5),
    )
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    grid = [(n, m, b, th) for n in Ns for m in Ms for b in Bs for th in sorted({1, cores})]
    it = tqdm(grid, desc="formation-gym BatchEnv") if tqdm else grid
    for n, m, b, th in it:
        if n * b > 65536 * 10:  # keep the N = 50, B = 65536 cell out: ~1.5 GB and minutes
            continue
        r = bench_batch(n, m, b, th, 8, min_time)
        res["batch"].append({"layout": "path", "n": n, "m": m, "b": b, "threads": th, "substeps": 8, **r})
    # Free space (obstacles out of reach), N = 3, 2 obstacles: the layout the NumPy version models.
    for b in Bs:
        r = bench_batch(3, 2, b, cores, 8, min_time, layout="free")
        res["batch"].append({"layout": "free", "n": 3, "m": 2, "b": b, "threads": cores, "substeps": 8, **r})
    for b in [1, 4096] if not quick else [1, 1024]:
        r = bench_batch(3, 2, b, cores, 1, min_time, layout="free")
        res["batch"].append({"layout": "free", "n": 3, "m": 2, "b": b, "threads": cores, "substeps": 1, **r})
    res["parallel_env"] = bench_parallel_env(min_time)
    res["peers"]["mpe2_simple_spread"] = bench_mpe2(min_time)
    vm, npy = [], []
    for n in Ns:
        for b in Bs:
            if b > 4096 and not quick:
                continue
            # VMAS's navigation spawns agents by rejection in a fixed world: at N = 50 its
            # make_env did not return within minutes even at B = 1, so N = 50 is not measured.
            v = bench_vmas(n, b, cores, min_time) if n < 50 else None
            if v:
                vm.append({"n": n, "b": b, **v})
            for sub in (1, 8):
                r = bench_numpy(n, 2, b, sub, min_time)
                npy.append({"n": n, "m": 2, "b": b, "substeps": sub, **r})
    res["peers"]["vmas_navigation_cpu"] = vm
    res["peers"]["numpy_same_law"] = npy
    res["peak_rss_b65536"] = None if quick else peak_rss_child(65536)
    res["seconds"] = time.time() - t_start
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "throughput.json" if not quick else "throughput_quick.json"), "w") as f:
        json.dump(res, f, indent=1)
    print(table(res))
    if args.readme:
        write_readme(res)


def write_readme(res):
    """The headline table into the README, every table into docs/performance.md."""
    replace_between(readme(), "perf", headline(res))
    replace_between(docs_page("performance.md"), "perf", table(res))


def caption(res):
    build = res["versions"].get("formation_gym build", "release")
    return f"{res['cpu']}, {res['cores']} cores, {res.get('date', 'date not recorded')}, {build} build"


def headline(res):
    """formation-gym against each peer on the workloads users run, one row each."""

    def get(lst, **kw):
        return next((r for r in lst or [] if all(r.get(k) == v for k, v in kw.items())), None)

    cores, vmas = res["cores"], res.get("vmas_workloads")
    b = res["workloads"][0]["b"] if res.get("workloads") else None
    lines = [
        f"Agent-steps/s measured side by side in one run ({caption(res)}; `python benchmarks/throughput.py"
        f" --readme`), random actions, B = {b}, all cores:",
        "",
        "| workload | formation-gym | peer | ratio |",
        "|---|---|---|---|",
    ]
    for name, what in (
        ("paper_fig1_v0", "paper_fig1_v0, obstacles in the path"),
        ("paper_fig2_v0", "paper_fig2_v0, obstacles in the path"),
        ("random_n4_v0", "random_n4_v0, a new layout every reset"),
    ):
        r = get(res.get("workloads"), workload=name, policy="random", threads=cores, exact=True)
        if r and vmas:
            lines.append(
                f"| {what} | {fmt(r['agent_steps_s'])} | VMAS `navigation` (CPU, N = 3) {fmt(vmas['agent_steps_s'])}"
                f" | {r['agent_steps_s'] / vmas['agent_steps_s']:.1f}x |"
            )
    f8 = get(res.get("batch"), layout="free", n=3, m=2, b=b, threads=cores, substeps=8)
    n8 = get(res.get("peers", {}).get("numpy_same_law"), n=3, b=b, substeps=8)
    if f8 and n8:
        lines.append(
            f"| free space, N = 3, 8 RK4 substeps | {fmt(f8['agent_steps_s'])} | the same law in batched NumPy"
            f" {fmt(n8['agent_steps_s'])} | {f8['agent_steps_s'] / n8['agent_steps_s']:.0f}x |"
        )
    pe, mp = res.get("parallel_env"), res.get("peers", {}).get("mpe2_simple_spread")
    if pe and mp:
        lines.append(
            f"| one env through Python (`parallel_env`, env steps/s) | {fmt(pe['steps_s'])} | MPE2"
            f" `{mp['env']}` {fmt(mp['steps_s'])} | {pe['steps_s'] / mp['steps_s']:.1f}x |"
        )
    return "\n".join(lines)


def table(res):
    def get(lst, **kw):
        for r in lst:
            if all(r.get(k) == v for k, v in kw.items()):
                return r
        return None

    cores = res["cores"]
    lines = [
        f"Measured on {caption(res)}. Versions: "
        + ", ".join(f"{k} {v}" for k, v in res["versions"].items() if v)
        + f". Run: {res['seconds']:.0f} s.",
        "",
    ]
    if res.get("workloads"):
        lines += [workloads_table(res["workloads"], cores, res.get("vmas_workloads")), ""]
    lines += [
        "Agent-steps/s of `BatchEnv` on layouts with the obstacles in the path (random_dense_v0's "
        "draw of seed 0 with N robots and m obstacles, as a fixed scenario; default RK4, 8 substeps; "
        "random actions, autoreset on), 1 thread / all cores:",
        "",
        "| N | obstacles | " + " | ".join(f"B = {b}" for b in sorted({r["b"] for r in res["batch"]})) + " |",
        "|---|---|" + "---|" * len({r["b"] for r in res["batch"]}),
    ]
    Bs = sorted({r["b"] for r in res["batch"]})
    for n in sorted({r["n"] for r in res["batch"]}):
        for m in sorted({r["m"] for r in res["batch"]}):
            cells = []
            for b in Bs:
                one = get(res["batch"], layout="path", n=n, m=m, b=b, threads=1, substeps=8)
                allc = get(res["batch"], layout="path", n=n, m=m, b=b, threads=cores, substeps=8)
                cells.append("-" if not one else f"{fmt(one['agent_steps_s'])} / {fmt(allc['agent_steps_s'])}")
            lines.append(f"| {n} | {m} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "N = 3, 2 obstacles out of reach (free space: the layout the NumPy version models), side by "
        "side (agent-steps/s, all cores; ratios are formation-gym / peer):",
        "",
        "| B | formation-gym, 1 substep | formation-gym, default (8) | NumPy same law, 1 substep | NumPy, 8 "
        "| VMAS navigation CPU | ratio vs VMAS (1 substep / default) | ratio vs NumPy (same substeps) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for b in Bs:
        f1 = get(res["batch"], layout="free", n=3, m=2, b=b, threads=cores, substeps=1)
        f8 = get(res["batch"], layout="free", n=3, m=2, b=b, threads=cores, substeps=8)
        n1 = get(res["peers"]["numpy_same_law"], n=3, b=b, substeps=1)
        n8 = get(res["peers"]["numpy_same_law"], n=3, b=b, substeps=8)
        v = get(res["peers"]["vmas_navigation_cpu"], n=3, b=b)
        rv = (
            "-"
            if not (v and f8)
            else (fmt((f1 or f8)["agent_steps_s"] / v["agent_steps_s"]) if f1 else "-")
            + f" / {fmt(f8['agent_steps_s'] / v['agent_steps_s'])}"
        )
        rn = (
            "-"
            if not (n8 and f8)
            else (f"{fmt(f1['agent_steps_s'] / n1['agent_steps_s'])} / " if (f1 and n1) else "- / ")
            + fmt(f8["agent_steps_s"] / n8["agent_steps_s"])
        )
        cells = [fmt(r and r["agent_steps_s"]) for r in (f1, f8, n1, n8, v)]
        lines.append(f"| {b} | " + " | ".join(cells) + f" | {rv} | {rn} |")
    pe, mp = res["parallel_env"], res["peers"]["mpe2_simple_spread"]
    lines += [
        "",
        f"Single env, Python API included: formation-gym `parallel_env` (N = 3) {fmt(pe['steps_s'])} steps/s "
        f"({pe['us_per_step']:.1f} us/step); MPE2 `{(mp or {}).get('env', 'simple_spread_v3')}` "
        + (
            f"{fmt(mp['steps_s'])} steps/s ({mp['us_per_step']:.1f} us/step): "
            f"ratio {pe['steps_s'] / mp['steps_s']:.1f}x."
            if mp
            else "not installed."
        ),
    ]
    lines += [
        "",
        "Cost per env step against N x (mean degree + obstacles), B = 1024, 1 thread, default integrator, "
        "the in-path layouts above:",
        "",
        "| N | obstacles | N (deg + m) | us per env step | ns per unit of N (deg + m) |",
        "|---|---|---|---|---|",
    ]
    for n in sorted({r["n"] for r in res["batch"]}):
        for m in sorted({r["m"] for r in res["batch"]}):
            r = get(res["batch"], layout="path", n=n, m=m, b=1024, threads=1, substeps=8)
            if not r:
                continue
            d = in_path_scenario(n, m)
            deg = 2 * len(d["graph"]["edges"]) / n
            units = n * (deg + m)
            us = 1e6 / r["env_steps_s"]
            lines.append(f"| {n} | {m} | {units:.0f} | {us:.2f} | {1e3 * us / units:.0f} |")
    bpe = get(res["batch"], layout="path", n=3, m=2, b=1, threads=1, substeps=8)
    lines += [
        "",
        f"Memory: {bpe['bytes_per_env']} bytes of core buffers per env (N = 3, 2 obstacles)"
        + (
            f"; peak RSS of a B = 65536 process: {res['peak_rss_b65536'] / 2**20:.0f} MiB."
            if res.get("peak_rss_b65536")
            else "."
        ),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
