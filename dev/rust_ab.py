"""A/B of the Rust core: a base revision against the working tree, in Rust alone (no Python).

Builds the harnesses `batchprof` and `trajhash` (`dev/rust`; `rust/core/examples` in revisions
that keep them there) for BASE (a git worktree) and for the working tree, then:
1. **bits**: batchprof's hash of every output (B = 1024, 300 steps, 2 threads) on each scenario,
   and trajhash's lines (simulate and env rollouts, exact steps on and off), base against new:
   the same bits, or which differ;
2. **time**: rounds of `batchprof B STEPS THREADS SCENARIO WARMUP`, the two binaries in turns (the
   order swapped every round, as a shared machine drifts by minutes): per-round figures, median and
   best of each, and new / base of both;
3. **instructions** (`--instructions`, needs valgrind): callgrind's count per env step, the
   difference of a 25-step and a 5-step run at B = 256 after the warm-up, over 20 x 256 env steps
   (exact, where timings on a shared machine are not).

Usage:
    python dev/rust_ab.py                      # HEAD against the working tree
    python dev/rust_ab.py main --rounds 8 --instructions
Building takes a minute per side (the base's target directory is kept under --keep).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from compare_builds import commit_of, worktree  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SCENARIOS = ["envs/paper_fig1_v0.json", "envs/paper_fig2_v0.json", "envs/random_n4_v0.json"]

LINE = re.compile(
    r"B (?P<b>\d+) threads (?P<threads>\d+): (?P<rate>[0-9.eE+-]+) agent-steps/s "
    r"\((?P<ns>[0-9.]+) ns/env-step\) outputs hash (?P<hash>[0-9a-f]{16})"
)


def parse_batchprof(text: str) -> dict:
    """batchprof's result line as numbers and the hash, or ValueError quoting the output."""
    m = LINE.search(text)
    if not m:
        raise ValueError(f"batchprof printed no result line: {text.strip()[-300:]!r}")
    return {"agent_steps_s": float(m["rate"]), "ns_per_env_step": float(m["ns"]), "hash": m["hash"]}


def build(src: str, target: str, out: str) -> dict[str, str]:
    """batchprof and trajhash of the tree at `src`, copied into `out`: name -> path."""
    env = {**os.environ, "CARGO_TARGET_DIR": target}
    if os.path.isfile(os.path.join(src, "dev", "rust", "Cargo.toml")):
        cmd, built = ["-p", "formation-dev", "--bin", "batchprof", "--bin", "trajhash"], "release"
    else:  # a revision with the harnesses as examples of the core
        cmd, built = ["-p", "formation-core", "--example", "batchprof", "--example", "trajhash"], "release/examples"
    subprocess.run(["cargo", "build", "--release", "-q", *cmd], cwd=src, env=env, check=True)
    os.makedirs(out, exist_ok=True)
    paths = {}
    for name in ("batchprof", "trajhash"):
        paths[name] = os.path.join(out, name)
        shutil.copy2(os.path.join(target, built, name), paths[name])
    return paths


def batchprof(binary: str, b: int, steps: int, threads: int, scenario: str, warmup: int) -> dict:
    args = [binary, str(b), str(steps), str(threads), os.path.join(ROOT, scenario), str(warmup)]
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(args)}: exit {r.returncode}: {r.stderr.strip()[-300:]}")
    return parse_batchprof(r.stdout)


def same_bits(base: dict, new: dict, scenarios: list[str]) -> list[str]:
    """What differs between the two builds' outputs (empty: the same bits)."""
    diffs = []
    for sc in scenarios:
        h = [batchprof(x["batchprof"], 1024, 300, 2, sc, 0)["hash"] for x in (base, new)]
        if h[0] != h[1]:
            diffs.append(f"batchprof {sc}: {h[0]} -> {h[1]}")
    for extra in ([], ["all", "no-exact"]):
        t = [
            subprocess.run([x["trajhash"], *extra], capture_output=True, text=True, check=True).stdout
            for x in (base, new)
        ]
        a, b = t[0].splitlines(), t[1].splitlines()
        differ = sum(x != y for x, y in zip(a, b)) + abs(len(a) - len(b))
        if differ:
            diffs.append(f"trajhash {' '.join(extra) or '(default)'}: {differ} lines differ")
    return diffs


def instructions(binary: str, scenario: str, warmup: int) -> float:
    """callgrind's instructions per env step: (25-step run - 5-step run) / (20 x 256)."""
    total = []
    for steps in (5, 25):
        r = subprocess.run(
            ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", binary, "256", str(steps), "1"]
            + [os.path.join(ROOT, scenario), str(warmup)],
            capture_output=True,
            text=True,
        )
        m = re.search(r"Collected : (\d+)", r.stderr)
        if r.returncode != 0 or not m:
            raise SystemExit(f"callgrind on {binary}: exit {r.returncode}: {r.stderr.strip()[-300:]}")
        total.append(int(m[1]))
    return (total[1] - total[0]) / (20 * 256)


def summarise(rounds: list[tuple[float, float]]) -> dict:
    """Medians and bests of (base, new) rounds, and new / base of each."""
    base, new = [r[0] for r in rounds], [r[1] for r in rounds]
    med = (statistics.median(base), statistics.median(new))
    best = (max(base), max(new))
    return {"median": med, "best": best, "median_ratio": med[1] / med[0], "best_ratio": best[1] / best[0]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base", nargs="?", default="HEAD", help="the revision to compare the working tree with")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--b", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--scenario", default=SCENARIOS[0], help="the timed scenario (a path under the repository)")
    ap.add_argument("--instructions", action="store_true", help="also count instructions (valgrind)")
    ap.add_argument("--no-bits", action="store_true", help="skip the same-bits check")
    ap.add_argument("--keep", help="scratch directory (kept, so the base's build is reused)")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        raise SystemExit(f"--rounds: must be >= 1, got {args.rounds}")
    commit = commit_of(args.base, "base")
    if args.instructions and shutil.which("valgrind") is None:
        raise SystemExit("--instructions: valgrind not found on PATH")
    scratch = args.keep or tempfile.mkdtemp(prefix="rust_ab_")
    with worktree(commit, os.path.join(scratch, f"tree_{commit[:12]}")) as tree:
        print(f"building {args.base} ({commit[:12]}) and the working tree ...", file=sys.stderr, flush=True)
        base = build(tree, os.path.join(scratch, f"target_{commit[:12]}"), os.path.join(scratch, "base"))
    new = build(ROOT, os.path.join(ROOT, "target"), os.path.join(scratch, "new"))
    if not args.no_bits:
        diffs = same_bits(base, new, SCENARIOS)
        print("bits: the same" if not diffs else "bits: differ\n  " + "\n  ".join(diffs))

    def rate(x):
        return batchprof(x["batchprof"], args.b, args.steps, args.threads, args.scenario, args.warmup)["agent_steps_s"]

    rounds = []
    for k in range(args.rounds):
        # The order swapped every round: a drift favours neither.
        order = [("base", base), ("new", new)][:: 1 if k % 2 == 0 else -1]
        got = {name: rate(x) for name, x in order}
        rounds.append((got["base"], got["new"]))
        print(f"round {k + 1}: base {rounds[-1][0]:.4g}  new {rounds[-1][1]:.4g}", flush=True)
    s = summarise(rounds)
    print(
        f"{args.scenario}, B = {args.b}, {args.steps} steps, {args.threads} threads, agent-steps/s:"
        f" median {s['median'][0]:.4g} -> {s['median'][1]:.4g} ({s['median_ratio']:.3f}x),"
        f" best {s['best'][0]:.4g} -> {s['best'][1]:.4g} ({s['best_ratio']:.3f}x)"
    )
    if args.instructions:
        i = [instructions(x["batchprof"], args.scenario, args.warmup) for x in (base, new)]
        a, b = round(i[0]), round(i[1])
        print(f"instructions per env step (callgrind): {a} -> {b} ({b - a:+d})")


if __name__ == "__main__":
    main()
