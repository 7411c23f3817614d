"""The held-out table and the combined learning curve of a set of training runs.

``python -m formation_gym.train.report RESULTS`` benches ``paper``, ``nominal_cbf``, the zero
residual + cbf and every ``RESULTS/*/checkpoint`` on the 200 held-out layouts (seeds
1,000,000-1,000,199, never trained on: each run's ``run.json`` says so), writes the bench's
files to ``RESULTS/heldout/``, the table to ``RESULTS/results.md`` and the curves of the runs
to ``RESULTS/learning_curve.png`` (``steer*`` runs), ``learning_curve_residual.png`` and
``learning_curve_replace.png``. NumPy only (plus matplotlib for the plot): no torch.
``--from-saved`` takes the held-out rows already in ``RESULTS/heldout/`` instead of running the
bench again (and writes the tables only, not the figures); ``--readme PATH`` also writes the
headline table (one row per training setup) between PATH's ``train`` markers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re

from formation_gym import bench
from formation_gym.bench.episodes import checkpoint_controller
from formation_gym.train.trainer import HELDOUT_EPISODES, HELDOUT_SEED, plot_curves

ZERO_RESIDUAL = "py:formation_gym.train.checkpoint:zero_residual:cbf:residual"


def runs_in(results: str) -> list[str]:
    """The run folders of ``results`` (those with a checkpoint), sorted."""
    return sorted(
        os.path.join(results, d)
        for d in os.listdir(results)
        if os.path.isfile(os.path.join(results, d, "checkpoint", "policy.npz"))
    )


def table(summary: list[dict], runs: dict[str, dict]) -> str:
    """Markdown: success, collisions, effort, time to converge per controller, with each run's
    training budget."""
    lines = [
        "| controller | success (bench, 1e-3 held) | collisions | effort | time to converge (s) "
        "| training: env steps, wall, collisions |",
        "|---|---|---|---|---|---|",
    ]
    for s in summary:
        rate, lo, hi = s["success_rate"]
        eff = s["control_effort"]
        ttc = s["time_to_converge"]
        r = runs.get(s["controller"])
        budget = f"{r['env_steps'] / 1e6:.1f}M, {r['wall_s'] / 60:.1f} min, {r['stats']['collisions']}" if r else "-"
        finite = all(x is not None and math.isfinite(x) for x in ttc[:2])  # saved rows write null for nan
        ttc_text = f"{ttc[0]:.1f} ± {ttc[1]:.1f}" if finite else "-"
        lines.append(
            f"| {s['controller']} | {rate:.3f} [{lo:.2f}, {hi:.2f}] | {s['collision_rate'][0]:.2f} "
            f"| {eff[0]:.0f} ± {eff[1]:.0f} | {ttc_text} | {budget} |"
        )
    return "\n".join(lines)


def headline(summary: list[dict], runs: dict[str, dict]) -> str:
    """Markdown: the baselines' rows, then one row per training setup (runs named
    ``<setup>_seed<k>``) with the range of its seeds' held-out success and effort."""
    lines = [
        "| controller | seeds | held-out success | collisions | effort |",
        "|---|---|---|---|---|",
    ]
    groups: dict[str, list[dict]] = {}
    for s in summary:
        if s["controller"] in runs:
            setup = re.sub(r"_seed\d+$", "", s["controller"].removeprefix("policy:"))
            groups.setdefault(setup, []).append(s)
            continue
        rate, lo, hi = s["success_rate"]
        eff = s["control_effort"]
        lines.append(
            f"| {s['controller']} | - | {rate:.3f} [{lo:.2f}, {hi:.2f}] | {s['collision_rate'][0]:.2f} | {eff[0]:.0f} |"
        )

    def span(values: list[float], fmt: str) -> str:
        lo, hi = min(values), max(values)
        return fmt.format(lo) if lo == hi else f"{fmt.format(lo)}-{fmt.format(hi)}"

    for setup, rows in groups.items():
        lines.append(
            f"| PPO, {setup} | {len(rows)} | {span([r['success_rate'][0] for r in rows], '{:.3f}')} "
            f"| {span([r['collision_rate'][0] for r in rows], '{:.2f}')} "
            f"| {span([r['control_effort'][0] for r in rows], '{:.0f}')} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m formation_gym.train.report", description=__doc__)
    ap.add_argument("results", help="folder of run folders (e.g. benchmarks/results/train)")
    ap.add_argument("--episodes", type=int, default=HELDOUT_EPISODES)
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--from-saved", action="store_true", help="use RESULTS/heldout/summary.json; run no episode")
    ap.add_argument("--readme", help="also write the headline table between this file's train markers")
    args = ap.parse_args(argv)
    dirs = runs_in(args.results)
    ctrls = ["paper", "nominal_cbf", bench.parse_controller(ZERO_RESIDUAL)]
    runs: dict[str, dict] = {}
    mode_of: dict[str, str] = {}
    for d in dirs:
        c = checkpoint_controller(os.path.join(d, "checkpoint"))
        with open(os.path.join(d, "run.json"), encoding="utf-8") as f:
            run = json.load(f)
        seen = run["eval_layouts_seen_in_training"]
        lo, hi = run["heldout_seeds"]
        if seen or lo > HELDOUT_SEED or hi < HELDOUT_SEED + args.episodes - 1:
            raise SystemExit(f"{d}: its held-out seeds {lo}..{hi} do not cover the evaluation, or were trained on")
        runs[c.name] = run
        mode_of[d] = run["env_options"]["mode"]
        ctrls.append(c)
    out = os.path.join(args.results, "heldout")
    if args.from_saved:
        with open(os.path.join(out, "summary.json"), encoding="utf-8") as f:
            summary = json.load(f)
    else:
        res = bench.run(["random_n4_v0"], ctrls, episodes=args.episodes, seed=HELDOUT_SEED, progress=not args.quiet)
        res.write(out, plots=False, trajectories=0)
        summary = res.summary()
    text = table(summary, runs)
    with open(os.path.join(args.results, "results.md"), "w", encoding="utf-8") as f:
        f.write(text + "\n")
    # One figure per mode (as each run recorded it): learning_curve.png for steer (the
    # headline), _residual, _replace.
    for mode, title in (("steer", "steer + cbf"), ("residual", "residual + cbf"), ("replace", "replace + cbf")):
        group = [d for d in dirs if mode_of[d] == mode]
        if group and not args.from_saved:  # the tables only, from saved rows
            name = "learning_curve.png" if mode == "steer" else f"learning_curve_{mode}.png"
            plot_curves(group, os.path.join(args.results, name), title=f"{title}, random_n4_v0")
    if args.readme:
        from formation_gym.bench.reports import atomic_write

        with open(args.readme, encoding="utf-8") as f:
            doc = f.read()
        start, end = "<!-- train:start -->", "<!-- train:end -->"
        if start not in doc or end not in doc:
            raise SystemExit(f"--readme: {args.readme}: no {start} ... {end} markers")
        head, rest = doc.split(start, 1)
        atomic_write(args.readme, f"{head}{start}\n{headline(summary, runs)}\n{end}{rest.split(end, 1)[1]}")
    print(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
