"""Reliability of formation-gym: fuzzing, a long soak, churn, adversarial policies, interruption.

Usage:
    python benchmarks/reliability.py            # full run (about 15 min on 2 cores)
    python benchmarks/reliability.py --quick    # a short run, about 2 min (the slow test calls it)
    python benchmarks/reliability.py --parts soak,cycles --soak-agent-steps 2e7
Writes benchmarks/results/reliability.json (``reliability_quick.json`` with ``--quick``, or
``--out``) and prints a Markdown table; ``--readme`` writes it into docs/reliability.md (between
its ``reliability`` markers), ``--from-json FILE --readme`` from a saved run. Outside default CI.
Every part runs even when another fails; a failed part is reported (``ok: false`` and its
error) and the exit code is 1.

Parts:
- ``fuzz``: the hypothesis targets of ``tests/test_fuzz.py`` and the proptest targets of
  ``rust/core/tests/proptest.rs`` with ``FG_FUZZ_SCALE`` times their CI examples; cases tried
  per target and failures (must be 0; known bugs with a reproducer are skipped and counted there).
- ``soak``: >= 1e8 agent-steps of ``BatchEnv`` (B = 4096, N = 3, random actions, autoreset on);
  RSS (``/proc/self/status``) at start, end and peak, which must stay flat.
- ``cycles``: 20,000 create/reset/step/close cycles of ``parallel_env`` and of ``BatchEnv``;
  RSS growth after a warm-up.
- ``adversarial``: each controlled robot drives at full speed at the centre of its nearest
  obstacle, on both paper scenarios and every family (the fixed-shape family through its own
  env, the others through sampled layouts), with no shield (0 exceptions; collisions counted)
  and with the ``paper`` and ``cbf`` shields (collisions; 0 expected for ``cbf``).
- ``bench``: ``formation-gym bench random_sparse_v0 --episodes 8`` uninterrupted, then again
  interrupted by SIGINT partway and resumed with ``--resume``: the two ``rows.csv`` must be
  identical byte for byte.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
import xml.etree.ElementTree as ET

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PARTS = ("fuzz", "soak", "cycles", "adversarial", "bench")


def rss_mb() -> float:
    """Resident set size of this process, MB (VmRSS of /proc/self/status)."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


def count_lines(path: str) -> int:
    """Lines of a text file, 0 if it does not exist."""
    if not os.path.exists(path):
        return 0
    with open(path, encoding="utf-8") as f:
        return sum(1 for _ in f)


def finite(x) -> bool:
    return bool(np.isfinite(np.asarray(x, dtype=float)).all())


# -- fuzz ---------------------------------------------------------------------------------------


def fuzz_python(scale: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        report, junit = os.path.join(tmp, "examples.json"), os.path.join(tmp, "junit.xml")
        env = {**os.environ, "FG_FUZZ_SCALE": str(scale), "FG_FUZZ_REPORT": report}
        cmd = [sys.executable, "-m", "pytest", "tests/test_fuzz.py", "-q", "-p", "no:cacheprovider"]
        cmd += ["-m", "not xfail and not slow", f"--junitxml={junit}"]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        examples = {}
        if os.path.exists(report):
            with open(report, encoding="utf-8") as f:
                examples = json.load(f)
        failed = {}
        if os.path.exists(junit):
            for case in ET.parse(junit).iter("testcase"):
                bad = case.find("failure") if case.find("failure") is not None else case.find("error")
                if bad is not None:
                    failed[case.get("name")] = (bad.get("message") or "")[:300]
    shutil.rmtree(os.path.join(ROOT, ".hypothesis", "patches"), ignore_errors=True)
    targets = {name: {"cases": n, "failures": int(name in failed)} for name, n in sorted(examples.items())}
    for name in failed:
        targets.setdefault(name, {"cases": 0, "failures": 1})
    return {
        "command": f"FG_FUZZ_SCALE={scale} " + shlex.join(["python", *cmd[1:-1]]),
        "seconds": round(seconds, 1),
        "targets": targets,
        "cases": sum(t["cases"] for t in targets.values()),
        "failures": len(failed) + (0 if r.returncode in (0, 1) else 1),
        "failed": failed,
        "exit_code": r.returncode,
        "tail": r.stdout[-400:] if r.returncode else "",
    }


def fuzz_rust(scale: float) -> dict:
    env = {**os.environ, "FG_FUZZ_SCALE": str(scale)}
    cmd = ["cargo", "test", "-p", "formation-core", "--test", "proptest", "--", "--nocapture"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    targets, failed = {}, []
    for line in (r.stdout + r.stderr).splitlines():
        if line.startswith("proptest ") and " cases in " in line:
            name, rest = line[len("proptest ") :].split(": ", 1)
            targets[name] = {"cases": int(rest.split()[0]), "detail": rest.split(" s ", 1)[-1].strip()}
        elif line.startswith("test ") and line.endswith(" FAILED"):
            failed.append(line[5:-7].strip(" ."))
    return {
        "command": f"FG_FUZZ_SCALE={scale} " + " ".join(cmd),
        "seconds": round(seconds, 1),
        "targets": targets,
        "cases": sum(t["cases"] for t in targets.values()),
        "failures": len(failed) + (0 if r.returncode == 0 or failed else 1),
        "failed": failed,
        "exit_code": r.returncode,
        "tail": (r.stdout + r.stderr)[-600:] if r.returncode else "",
    }


def part_fuzz(quick: bool) -> dict:
    py = run_guarded(lambda: fuzz_python(0.3 if quick else 10))
    rs = run_guarded(lambda: fuzz_rust(1 if quick else 20))
    failures = py.get("failures", 1) + rs.get("failures", 1)
    return {"ok": failures == 0 and py["ok"] and rs["ok"], "failures": failures, "python": py, "rust": rs}


# -- soak ---------------------------------------------------------------------------------------


def part_soak(agent_steps: float, num_envs: int = 4096) -> dict:
    import formation_gym as fg

    env = fg.BatchEnv("paper_fig1_v0", num_envs=num_envs, num_threads=0)
    b, k = env.num_envs, len(env.agents)
    steps = math.ceil(agent_steps / (b * k))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = np.empty((b, k, 2))
    for _ in range(20):  # warm-up: pool started, buffers touched
        rng.random(out=acts)
        env.step(acts * 2 - 1)
    rss0 = rss_mb()
    samples, ended, collisions, non_finite = [], 0, 0, 0
    t0 = time.perf_counter()
    for i in range(steps):
        rng.random(out=acts)
        acts *= 2
        acts -= 1
        obs, rew, term, trunc, infos = env.step(acts)
        ended += int(term.sum() + trunc.sum())
        collisions += int(infos["collision"].sum())
        if i % 64 == 0:
            non_finite += int(not (finite(obs) and finite(rew) and finite(infos["state"])))
        if i % max(1, steps // 20) == 0:
            samples.append(round(rss_mb(), 1))
    seconds = time.perf_counter() - t0
    rss1 = rss_mb()
    samples.append(round(rss1, 1))
    growth = rss1 - rss0
    return {
        "ok": non_finite == 0 and growth < max(20.0, 0.02 * rss0),
        "num_envs": b,
        "agents": k,
        "env_steps": steps * b,
        "agent_steps": steps * b * k,
        "batch_steps": steps,
        "seconds": round(seconds, 1),
        "agent_steps_per_s": round(steps * b * k / seconds),
        "episodes_ended": ended,
        "collision_steps": collisions,
        "non_finite_checks": non_finite,
        "rss_start_mb": round(rss0, 1),
        "rss_end_mb": round(rss1, 1),
        "rss_peak_mb": max(samples),
        "rss_growth_mb": round(growth, 1),
        "rss_samples_mb": samples,
    }


# -- cycles -------------------------------------------------------------------------------------


def part_cycles(cycles: int) -> dict:
    import formation_gym as fg

    zero = {f"agent_{i}": np.zeros(2) for i in range(3)}

    def parallel(i: int) -> None:
        env = fg.parallel_env("paper_fig1_v0")
        env.reset(seed=i)
        env.step(zero)
        env.close()

    def batch(i: int) -> None:
        env = fg.BatchEnv("paper_fig1_v0", num_envs=4, num_threads=1)
        env.reset(seed=i)
        env.step(np.zeros((4, 3, 2)))
        del env

    out = {"ok": True, "cycles": cycles}
    for name, fn in (("parallel_env", parallel), ("BatchEnv", batch)):
        warm = min(500, cycles // 10)
        for i in range(warm):
            fn(i)
        rss0 = rss_mb()
        t0 = time.perf_counter()
        for i in range(cycles):
            fn(i)
        seconds = time.perf_counter() - t0
        rss1 = rss_mb()
        growth = rss1 - rss0
        out[name] = {
            "rss_start_mb": round(rss0, 1),
            "rss_end_mb": round(rss1, 1),
            "rss_growth_mb": round(growth, 1),
            "seconds": round(seconds, 1),
            "us_per_cycle": round(1e6 * seconds / cycles),
        }
        out["ok"] = out["ok"] and growth < 10.0
    return out


# -- adversarial --------------------------------------------------------------------------------


def at_nearest_obstacle(env, obstacles: np.ndarray) -> dict:
    """Every live agent at full speed (a unit action) toward the centre of its nearest obstacle."""
    p = env.positions()
    acts = {}
    for a in env.agents:
        i = int(a.rsplit("_", 1)[1])
        if len(obstacles) == 0:
            acts[a] = np.zeros(2)
            continue
        d = obstacles[:, :2] - p[i]
        dist = np.hypot(d[:, 0], d[:, 1])
        k = int(np.argmin(dist - obstacles[:, 2]))
        acts[a] = d[k] / dist[k] if dist[k] > 0 else np.array([1.0, 0.0])
    return acts


def obstacles_of(env) -> np.ndarray:
    obs = env.scenario.to_dict()["obstacles"]
    return np.array([[*o["center"], o["radius"]] for o in obs], float).reshape(-1, 3)


def adversarial_run(target: str, shield: str | None, episodes: int, max_cycles: int) -> dict:
    import formation_gym as fg

    opts = {"shield": shield, "max_cycles": max_cycles, "terminate_on_collision": False}
    res = {"episodes": 0, "steps": 0, "exceptions": 0, "errors": [], "collision_steps": 0}
    res.update({"episodes_with_collision": 0, "min_clearance": math.inf, "non_finite": 0})
    env, fixed = None, False
    if target in fg.family_names():
        # A family of fixed shape has its own env (a new layout per reset); otherwise N or the
        # obstacle count vary, and each episode runs a sampled layout in an env of its own.
        with contextlib.suppress(fg.ScenarioError):
            env, fixed = fg.parallel_env(target, **opts), True
    res["layouts"] = "family env" if fixed else ("sampled" if target in fg.family_names() else "scenario")
    for e in range(episodes):
        try:
            if not fixed:
                sc = target if target in fg.builtin_names() else fg.sample_scenario(target, e)
                env = fg.parallel_env(sc, **opts)
            env.reset(seed=e)
            obstacles = obstacles_of(env)
            hit = False
            while env.agents:
                obs, rew, term, trunc, infos = env.step(at_nearest_obstacle(env, obstacles))
                res["steps"] += 1
                info = next(iter(infos.values()))
                if info["collision"]:
                    res["collision_steps"] += 1
                    hit = True
                res["min_clearance"] = min(res["min_clearance"], min(i["clearance"] for i in infos.values()))
                if not (finite(list(obs.values())) and finite(list(rew.values()))):
                    res["non_finite"] += 1
            res["episodes_with_collision"] += int(hit)
        except Exception as ex:  # noqa: BLE001 (counted: an exception is a failure of this part)
            res["exceptions"] += 1
            res["errors"].append(f"episode {e}: {type(ex).__name__}: {str(ex)[:200]}")
        res["episodes"] += 1
    res["min_clearance"] = round(res["min_clearance"], 4) if math.isfinite(res["min_clearance"]) else None
    return res


def part_adversarial(episodes: int, max_cycles: int) -> dict:
    import formation_gym as fg

    targets = ["paper_fig1_v0", "paper_fig2_v0", *fg.family_names()]
    rows, ok = [], True
    for t in targets:
        for shield in (None, "paper", "cbf"):
            t0 = time.perf_counter()
            r = adversarial_run(t, shield, episodes, max_cycles)
            r.update(target=t, shield=shield or "none", seconds=round(time.perf_counter() - t0, 1))
            # No exception and finite outputs anywhere; no collision under the CBF shield.
            ok = ok and r["exceptions"] == 0 and r["non_finite"] == 0 and (shield != "cbf" or r["collision_steps"] == 0)
            rows.append(r)
            print(
                f"  adversarial {t} shield={r['shield']}: {r['exceptions']} exceptions, "
                f"{r['collision_steps']} collision steps, {r['seconds']} s",
                flush=True,
            )
    return {"ok": ok, "episodes": episodes, "max_cycles": max_cycles, "runs": rows}


# -- bench --------------------------------------------------------------------------------------


def part_bench(episodes: int) -> dict:
    exe = shutil.which("formation-gym")
    base = [exe] if exe else [sys.executable, "-m", "formation_gym.cli"]
    args = ["bench", "random_sparse_v0", "--episodes", str(episodes), "--no-plot", "--quiet", "--workers", "1"]
    with tempfile.TemporaryDirectory() as tmp:
        full, cut = os.path.join(tmp, "full"), os.path.join(tmp, "cut")
        r = subprocess.run([*base, *args, "--out", full], capture_output=True, text=True)
        if r.returncode != 0:
            return {"ok": False, "error": f"uninterrupted run failed ({r.returncode}): {r.stderr[-300:]}"}
        total = count_lines(os.path.join(full, "rows.csv")) - 1
        proc = subprocess.Popen([*base, *args, "--out", cut], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        journal = os.path.join(cut, "journal.jsonl")
        rows_at_interrupt = 0
        deadline = time.monotonic() + 300
        while proc.poll() is None and time.monotonic() < deadline:
            if os.path.exists(journal):
                rows_at_interrupt = max(0, count_lines(journal) - 1)
                if rows_at_interrupt >= max(1, total // 4):
                    break
            time.sleep(0.005)
        interrupted = proc.poll() is None
        if interrupted:
            proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
        kept = max(0, count_lines(journal) - 1)
        r2 = subprocess.run([*base, *args, "--out", cut, "--resume"], capture_output=True, text=True)
        same = False
        if r2.returncode == 0 and os.path.exists(os.path.join(cut, "rows.csv")):
            with open(os.path.join(full, "rows.csv"), "rb") as a, open(os.path.join(cut, "rows.csv"), "rb") as b:
                same = a.read() == b.read()
        return {
            "ok": interrupted and proc.returncode != 0 and 0 < kept < total and r2.returncode == 0 and same,
            "command": " ".join(["formation-gym", *args, "--out", "DIR"]),
            "rows": total,
            "interrupted": interrupted,
            "interrupted_exit_code": proc.returncode,
            "interrupted_stderr": err.strip().splitlines()[-1:] if err.strip() else [],
            "rows_kept_at_interrupt": kept,
            "resume_exit_code": r2.returncode,
            "identical_csv": same,
        }


# -- driver -------------------------------------------------------------------------------------


def run_guarded(fn) -> dict:
    """``fn()``, or a failed part with the error: one part's failure never stops the others."""
    t0 = time.perf_counter()
    try:
        out = fn()
        out.setdefault("ok", True)
    except BaseException as e:  # noqa: BLE001 (a part that fails is reported, the others still run)
        if isinstance(e, KeyboardInterrupt):
            raise
        out = {"ok": False, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-1500:]}
    out.setdefault("seconds", round(time.perf_counter() - t0, 1))
    return out


def table(res: dict) -> str:
    lines = ["| part | figure | result |", "|---|---|---|"]
    f = res.get("fuzz")
    if f:
        for side in ("python", "rust"):
            s = f.get(side, {})
            for name, t in s.get("targets", {}).items():
                lines.append(f"| fuzz ({side}) | {name} | {t['cases']} cases, {t.get('failures', 0)} failures |")
            lines.append(f"| fuzz ({side}) | total | {s.get('cases', 0)} cases, {s.get('failures', '?')} failures |")
    s = res.get("soak")
    if s and "agent_steps" in s:
        lines.append(
            f"| soak | BatchEnv B={s['num_envs']} N={s['agents']}, {s['agent_steps']:.3g} agent-steps in "
            f"{s['seconds']} s ({s['agent_steps_per_s']:.3g}/s) | RSS {s['rss_start_mb']} -> {s['rss_end_mb']} MB "
            f"(peak {s['rss_peak_mb']}), {s['non_finite_checks']} non-finite |"
        )
    c = res.get("cycles")
    if c and "parallel_env" in c:
        for name in ("parallel_env", "BatchEnv"):
            x = c[name]
            lines.append(
                f"| cycles | {c['cycles']} x {name} create/reset/step/close | RSS {x['rss_start_mb']} -> "
                f"{x['rss_end_mb']} MB ({x['rss_growth_mb']:+} MB), {x['us_per_cycle']} us/cycle |"
            )
    a = res.get("adversarial")
    if a and "runs" in a:
        for r in a["runs"]:
            lines.append(
                f"| adversarial | {r['target']}, shield {r['shield']} ({r['episodes']} x {a['max_cycles']} steps) | "
                f"{r['exceptions']} exceptions, {r['collision_steps']} collision steps in "
                f"{r['episodes_with_collision']} episodes, min clearance {r['min_clearance']} |"
            )
    b = res.get("bench")
    if b and "rows" in b:
        lines.append(
            f"| bench | {b['rows']} rows, SIGINT after {b['rows_kept_at_interrupt']} kept, then --resume | "
            f"exit {b['interrupted_exit_code']} then {b['resume_exit_code']}, identical CSV: {b['identical_csv']} |"
        )
    for part in PARTS:
        if part in res and not res[part].get("ok", False):
            lines.append(f"| {part} | FAILED | {res[part].get('error', 'see the JSON')} |")
    return "\n".join(lines)


def write_docs(res: dict) -> None:
    from markers import docs_page, replace_between

    started = str(res.get("started", ""))[:10] or "date not recorded"
    m = res.get("machine", {})
    caption = (
        f"`python benchmarks/reliability.py`, started {started}, {m.get('cpus', '?')} cores, "
        f"Python {m.get('python', '?')}; figures in `benchmarks/results/reliability.json`:"
    )
    replace_between(docs_page("reliability.md"), "reliability", caption + "\n\n" + table(res))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a short run of every part (about 2 min)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    ap.add_argument("--soak-agent-steps", type=float, default=None, help="default 1e8 (1e6 with --quick)")
    ap.add_argument("--cycles", type=int, default=None, help="default 20000 (1000 with --quick)")
    ap.add_argument("--out", default=None, help="JSON path (default benchmarks/results/reliability[_quick].json)")
    ap.add_argument("--merge", action="store_true", help="update these parts in an existing JSON, keep the others")
    ap.add_argument("--from-json", help="print (and with --readme write) the table of a saved run")
    ap.add_argument("--readme", action="store_true", help="write the table into docs/reliability.md")
    args = ap.parse_args(argv)
    if args.from_json:
        with open(args.from_json, encoding="utf-8") as f:
            saved = json.load(f)
        print(table(saved))
        if args.readme:
            write_docs(saved)
        return 0
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        ap.error(f"--parts: unknown part {unknown[0]!r} (parts: {', '.join(PARTS)})")
    q = args.quick
    soak_steps = args.soak_agent_steps or (1e6 if q else 1e8)
    cycles = args.cycles or (1000 if q else 20000)
    runs = {
        "fuzz": lambda: part_fuzz(q),
        "soak": lambda: part_soak(soak_steps),
        "cycles": lambda: part_cycles(cycles),
        "adversarial": lambda: part_adversarial(1 if q else 4, 100 if q else 300),
        "bench": lambda: part_bench(8),
    }
    import formation_gym as fg

    res: dict = {
        "command": " ".join(
            [os.path.relpath(sys.argv[0], ROOT) if sys.argv[0] else "reliability.py", *(argv or sys.argv[1:])]
        ),
        "quick": q,
        "version": fg.__version__,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    for p in parts:
        print(f"== {p}", flush=True)
        load = os.getloadavg()[0]
        res[p] = run_guarded(runs[p])
        # The machine may be shared: the load around a part says how to read its timings.
        res[p]["load_average_1min"] = [round(load, 2), round(os.getloadavg()[0], 2)]
        print(f"   {'ok' if res[p]['ok'] else 'FAILED'} in {res[p]['seconds']} s", flush=True)
    out = args.out or os.path.join(HERE, "results", "reliability_quick.json" if q else "reliability.json")
    if args.merge and os.path.exists(out):
        with open(out, encoding="utf-8") as f:
            old = json.load(f)
        res = {
            **old,
            **{k: v for k, v in res.items() if k in parts},
            "commands": [*old.get("commands", [old.get("command")]), res["command"]],
        }
    res["ok"] = all(res[p]["ok"] for p in PARTS if p in res)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w", encoding="utf-8") as f:
        json.dump(res, f, indent=1, default=str)
        f.write("\n")
    print(table(res))
    if args.readme:
        write_docs(res)
    print(f"wrote {os.path.relpath(out)}; {'all parts ok' if res['ok'] else 'SOME PARTS FAILED'}")
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
