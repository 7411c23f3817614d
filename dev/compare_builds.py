"""Throughput of older revisions against the installed build, measured in turns on one machine.

A figure measured on another machine says little: the same code's throughput has differed by a
third between two hosts of the same 2-core virtual machine (an Intel Xeon and an AMD EPYC). What
carries over is a ratio between builds measured in turns in one run. This script builds each
REV's wheel (a git worktree, ``maturin build --release``, unpacked into a scratch directory),
then runs rounds in which every build, the installed one included, measures the same workload
with this checkout's ``throughput.bench_workload`` (each build at its own default settings),
with VMAS navigation (N = 3, same B and cores) after each round.

Usage:
    python dev/compare_builds.py REV --then REV=1.093e7 --rounds 4
    python dev/compare_builds.py REV1 REV2 --workload paper_fig2_v0 --policy law

``--then REV=FIGURE`` projects the installed build onto the machine where REV measured FIGURE
(agent-steps/s on the same workload): FIGURE x the median over rounds of installed / REV.
Each build runs in its own process (``PYTHONPATH`` selects it), so no build sees another's
extension. Building a wheel takes a minute or two per revision; ``--keep DIR`` reuses them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import zipfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# benchmarks/throughput.py: the workloads and the VMAS peer every build is measured on.
BENCHMARKS = os.path.join(ROOT, "benchmarks")
INSTALLED = "installed"

# One measurement in a child process: prints {"agent_steps_s": ...} or {"error": ...}.
CHILD = """
import json, sys
sys.path.insert(0, {here!r})
try:
    import throughput
    if {what!r} == "vmas":
        r = throughput.bench_vmas(3, {b}, {threads}, {min_time})
        out = {{"agent_steps_s": r["agent_steps_s"]}} if r else {{"error": "vmas is not installed"}}
    else:
        r = throughput.bench_workload({workload!r}, {b}, {threads}, {policy!r}, None, {min_time})
        out = {{"agent_steps_s": r["agent_steps_s"]}}
except Exception as e:
    out = {{"error": f"{{type(e).__name__}}: {{e}}"}}
print(json.dumps(out))
"""


def parse_then(items: list[str]) -> dict[str, float]:
    """``REV=FIGURE`` pairs as a dict, or SystemExit naming the malformed one."""
    out = {}
    for item in items:
        rev, sep, fig = item.partition("=")
        try:
            value = float(fig)
        except ValueError:
            value = float("nan")
        if not sep or not rev or not (math.isfinite(value) and value > 0):
            raise SystemExit(f"--then: expected REV=FIGURE with FIGURE > 0 (agent-steps/s), got {item!r}")
        out[rev] = value
    return out


def commit_of(rev: str, what: str = "revs") -> str:
    """REV's commit hash, or SystemExit naming it (`what`: the argument it came from)."""
    r = subprocess.run(
        ["git", "-C", ROOT, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], capture_output=True
    )
    if r.returncode != 0:
        raise SystemExit(f"{what}: {rev!r} is not a commit of {ROOT}")
    return r.stdout.decode().strip()


def check_revs(revs: list[str]) -> dict[str, str]:
    """Each revision's commit hash, or SystemExit naming one git does not know (or a missing
    maturin), before any build."""
    out = {rev: commit_of(rev) for rev in revs}
    if shutil.which("maturin") is None:
        raise SystemExit("maturin not found on PATH: pip install maturin (it builds each revision's wheel)")
    return out


@contextlib.contextmanager
def worktree(commit: str, path: str):
    """A detached git worktree of `commit` at `path`, removed afterwards."""
    subprocess.run(
        ["git", "-C", ROOT, "worktree", "add", "--detach", "-f", path, commit], check=True, capture_output=True
    )
    try:
        yield path
    finally:
        subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", path], check=False)


def build_wheel(rev: str, commit: str, scratch: str) -> str:
    """The directory holding REV's unpacked wheel (built once per commit and scratch directory:
    a branch name that moves gets a new build)."""
    short = commit[:12]
    pkg = os.path.join(scratch, f"pkg_{short}")
    if os.path.isdir(os.path.join(pkg, "formation_gym")):
        return pkg
    tree = os.path.join(scratch, f"tree_{short}")
    wheels = os.path.join(scratch, f"wheel_{short}")
    shutil.rmtree(wheels, ignore_errors=True)
    with worktree(commit, tree):
        env = {**os.environ, "CARGO_TARGET_DIR": os.path.join(scratch, "target")}
        print(f"building {rev} ({short}, maturin build --release) ...", file=sys.stderr, flush=True)
        subprocess.run(["maturin", "build", "--release", "--quiet", "-o", wheels], cwd=tree, env=env, check=True)
    (wheel,) = [w for w in os.listdir(wheels) if w.endswith(".whl")]
    # Unpacked beside, then renamed: an interrupted unpack is not taken for a build next time.
    part = pkg + ".part"
    shutil.rmtree(part, ignore_errors=True)
    with zipfile.ZipFile(os.path.join(wheels, wheel)) as z:
        z.extractall(part)
    shutil.rmtree(pkg, ignore_errors=True)
    os.rename(part, pkg)
    return pkg


def measure(what: str, pkg: str | None, args) -> float | str:
    """agent-steps/s of one build (pkg None: the installed one) or of VMAS; an error as text."""
    code = CHILD.format(
        here=BENCHMARKS,
        what=what,
        workload=args.workload,
        b=args.b,
        threads=args.threads,
        policy=args.policy,
        min_time=args.min_time,
    )
    env = dict(os.environ)
    if pkg is not None:
        env["PYTHONPATH"] = pkg + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        return f"exit {r.returncode}: {r.stderr.strip()[-300:]}"
    out = json.loads(lines[-1])
    return out.get("agent_steps_s", out.get("error"))


def summarise(runs: dict[str, list], then: dict[str, float]) -> list[dict]:
    """Per build: the rounds, their median and the median over rounds of installed / build; per
    ``then`` entry, the installed build projected onto that revision's machine."""
    rows = []
    mine = runs[INSTALLED]
    for name, figures in runs.items():
        ok = [x for x in figures if isinstance(x, float)]
        row = {"build": name, "rounds": figures, "median": statistics.median(ok) if ok else None}
        ratios = [a / b for a, b in zip(mine, figures) if isinstance(a, float) and isinstance(b, float)]
        row["installed_over_this"] = statistics.median(ratios) if ratios else None
        if name in then and row["installed_over_this"] is not None:
            row["then"] = then[name]
            row["installed_projected"] = then[name] * row["installed_over_this"]
        rows.append(row)
    return rows


def table(rows: list[dict], args) -> str:
    def f(x):
        # 1.16e7, not 1.16e+07: the README's form.
        return "-" if x is None else x if isinstance(x, str) else f"{x:.3g}".replace("e+0", "e").replace("e+", "e")

    head = (
        f"{args.workload}, {args.policy} actions, B = {args.b}, threads {args.threads or 'all'}, "
        f"agent-steps/s, {args.rounds} interleaved rounds"
    )
    lines = [head, "", "| build | rounds | median | installed / build | projected |", "|---|---|---|---|---|"]
    for r in rows:
        rounds = ", ".join(f(x) if isinstance(x, float) else "error" for x in r["rounds"])
        proj = "-"
        if "installed_projected" in r:
            proj = f"{f(r['installed_projected'])} (where it measured {f(r['then'])})"
        ratio = {INSTALLED: "-", "vmas": f"{f(r['installed_over_this'])} (x VMAS)"}.get(
            r["build"], f(r["installed_over_this"])
        )
        lines.append(f"| {r['build']} | {rounds} | {f(r['median'])} | {ratio} | {proj} |")
    errors = {x for r in rows for x in r["rounds"] if isinstance(x, str)}
    lines += [f"error: {e}" for e in sorted(errors)]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("revs", nargs="+", help="git revisions to build and compare with the installed build")
    ap.add_argument("--workload", default="paper_fig1_v0", help="a name of throughput.WORKLOADS")
    ap.add_argument("--policy", default="random", choices=["random", "law"])
    ap.add_argument("--b", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=0, help="0: all cores")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--min-time", type=float, default=2.0, help="seconds per timed run")
    ap.add_argument("--then", nargs="*", default=[], metavar="REV=FIGURE")
    ap.add_argument("--no-vmas", action="store_true")
    ap.add_argument("--keep", help="scratch directory for the wheels (kept, reused)")
    ap.add_argument("--json", help="write the rounds and the summary here")
    args = ap.parse_args(argv)
    then = parse_then(args.then)
    for rev in args.revs:
        if rev in (INSTALLED, "vmas"):
            raise SystemExit(f"revs: {rev!r} names a row of the table; pass the commit's hash instead")
    for rev in then:
        if rev not in args.revs:
            raise SystemExit(f"--then: {rev!r} is not among the revisions compared ({', '.join(args.revs)})")
    if args.rounds < 1:
        raise SystemExit(f"--rounds: must be >= 1, got {args.rounds}")
    if args.threads == 0:
        args.threads = os.cpu_count() or 1
    commits = check_revs(args.revs)
    scratch = args.keep or tempfile.mkdtemp(prefix="compare_builds_")
    os.makedirs(scratch, exist_ok=True)
    pkgs = {rev: build_wheel(rev, commits[rev], scratch) for rev in args.revs}
    builds = {INSTALLED: None, **pkgs}
    runs = {name: [] for name in builds}
    if not args.no_vmas:
        runs["vmas"] = []
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    rounds = tqdm(range(args.rounds), desc="rounds") if tqdm else range(args.rounds)
    order = list(builds.items())
    for k in rounds:
        # Each round starts one build later: a drift within rounds favours none of them.
        for name, pkg in order[k % len(order) :] + order[: k % len(order)]:
            runs[name].append(measure("workload", pkg, args))
        if not args.no_vmas:
            runs["vmas"].append(measure("vmas", None, args))
    rows = summarise(runs, then)
    print(table(rows, args))
    if args.json:
        sys.path.insert(0, BENCHMARKS)
        import throughput

        head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        meta = {"cpu": throughput.cpu_model(), "cores": os.cpu_count(), "checkout": head.stdout.strip()}
        with open(args.json, "w") as fh:
            json.dump({**meta, "args": vars(args), "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
