"""The held-out tables and the learning curves of a set of training runs.

``python -m formation_gym.train.report RESULTS`` benches, per family trained on, the reference
controllers (``paper``, ``paper_no_diffusion``, ``nominal_cbf``, ``nominal_cbf_rsafe``), each
run's shield with a zero action (the law with that shield; for steer runs also the avoidance
term dropped, which is ``nominal_cbf`` at the run's CBF margin; for an ARS run that started from
another action, that fixed rule) and every ``RESULTS/*/checkpoint`` on the 200 held-out layouts
(seeds 1,000,000-1,000,199, never trained on: each run's ``run.json`` says so; a checkpoint
another library's trainer wrote, whose ``run.json`` does not say, is benched as a row with no
budget, curve or shield rows). It writes the bench's files to ``RESULTS/heldout_<family>/``, the
tables to ``RESULTS/results.md`` and one figure of learning curves per group of runs (the run
folders' names without their ``_seed<K>``) to ``RESULTS/learning_curve_<group>.png``. NumPy only (plus
matplotlib for the plots): no torch. ``--from-saved`` takes the held-out rows already in
``RESULTS/heldout_<family>/`` instead of running the bench again (and writes the tables only,
not the figures); ``--readme PATH`` also writes the headline table (per family, the references
and one row per training setup) between PATH's ``train`` markers.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import re

import numpy as np

from formation_gym import bench
from formation_gym.bench.episodes import checkpoint_controller
from formation_gym.train import checkpoint
from formation_gym.train.trainer import HELDOUT_EPISODES, HELDOUT_SEED, REFERENCES, plot_curves

#: The env's default CBF margin (``cbf_margin``), m.
DEFAULT_MARGIN = 0.1


def zero_action(obs: np.ndarray) -> np.ndarray:
    """The zero action for every robot: the paper's law in modes residual and steer."""
    return np.zeros((np.asarray(obs).shape[0], 2))


def constant_action(a0: float, a1: float, obs: np.ndarray) -> np.ndarray:
    """The action ``(a0, a1)`` for every robot: a fixed rule (``functools.partial(constant_action, a0, a1)``)."""
    a = np.zeros((np.asarray(obs).shape[0], 2))
    a[:, 0], a[:, 1] = a0, a1
    return a


def drop_avoidance(obs: np.ndarray) -> np.ndarray:
    """Mode steer's (0, -1) for every robot: the avoidance term dropped, u_i = uf_i + ug; with
    the cbf shield this is ``nominal_cbf`` at the shield's margin."""
    a = np.zeros((np.asarray(obs).shape[0], 2))
    a[:, 1] = -1.0
    return a


def shield_rows(run: dict) -> list[bench.PolicyController]:
    """The rows that show what a run's action and shield do without the policy: its mode's zero
    action (the law in modes residual and steer; in modes saturate and brace the law with zeta_i
    capped at ``zeta_limit``, the same bits in both), the fixed action an ARS run started from
    when not zero (``<mode>_a<a0>_<a1>+<shield>``, a hand rule), and for a cbf shield at another
    margin than nominal_cbf's, the law with the shield (if not that already) and ``nominal_cbf``
    at that margin (the avoidance term dropped)."""
    opts = dict(run["env_options"])
    mode, shield = opts.pop("mode"), opts.pop("shield")
    for k in ("action_repeat", "success_tol"):
        opts.pop(k, None)
    margin = opts.get("cbf_margin", DEFAULT_MARGIN)
    tag = shield if shield != "cbf" or margin == DEFAULT_MARGIN else f"cbf_m{margin:g}"
    law_opts = {k: v for k, v in opts.items() if k not in ("zeta_limit", "residual_scale")}
    rows = []
    if mode in ("saturate", "brace"):
        cap = opts.get("zeta_limit", 16.0)
        rows.append(bench.PolicyController(f"zeta_cap{cap:g}+{tag}", zero_action, shield, "saturate", opts))
    a0, a1 = run["config"].get("start", (0.0, 0.0))
    if (a0, a1) != (0.0, 0.0):
        rule = functools.partial(constant_action, a0, a1)
        rows.append(bench.PolicyController(f"{mode}_a{a0:g}_{a1:g}+{tag}", rule, shield, mode, opts))
    if mode in ("residual", "steer") or (mode in ("saturate", "brace") and shield == "cbf"):
        rows.append(bench.PolicyController(f"law+{tag}", zero_action, shield, "steer", law_opts))
    if mode in ("steer", "saturate", "brace") and shield == "cbf" and margin != DEFAULT_MARGIN:
        # nominal_cbf (margin 0.1) is a reference row already; at another margin, this one.
        name = f"nominal_cbf_m{margin:g}"
        rows.append(bench.PolicyController(name, drop_avoidance, shield, "steer", law_opts))
    return rows


def runs_in(results: str) -> list[str]:
    """The run folders of ``results`` (those with a checkpoint), sorted."""
    return sorted(
        os.path.join(results, d)
        for d in os.listdir(results)
        if os.path.isfile(os.path.join(results, d, "checkpoint", "policy.npz"))
    )


def group_of(run_dir: str) -> str:
    """A run folder's group: its name without ``_seed<K>`` (``steer_cbf_seed2`` -> ``steer_cbf``)."""
    return re.sub(r"_seed\d+$", "", os.path.basename(os.path.normpath(run_dir)))


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)  # saved summaries write null for nan


def _mean(t: list | tuple, digits: int = 0) -> str:
    m, h, n = t
    if not n or not _finite(m):
        return "-"
    return f"{m:.{digits}f}" + (f" ± {h:.{digits}f}" if _finite(h) else "")


def saved_summaries(results: str) -> dict[str, list[dict]]:
    """The held-out summaries written by a run of this script, per family."""
    out = {}
    for d in sorted(os.listdir(results)):
        path = os.path.join(results, d, "summary.json")
        if d.startswith("heldout_") and os.path.isfile(path):
            with open(path, encoding="utf-8") as f:
                out[d.removeprefix("heldout_")] = json.load(f)
    return out


def headline(summaries: dict[str, list[dict]], runs: dict[str, dict]) -> str:
    """Markdown: per family, the controllers that are not trained policies, then one row per
    training setup (runs named ``<setup>_seed<k>``) with the range of its seeds' held-out safe
    success, success and effort."""
    lines = [
        "| family | controller | seeds | safe success | success | collisions | effort |",
        "|---|---|---|---|---|---|---|",
    ]

    def span(values: list[float], fmt: str) -> str:
        lo, hi = min(values), max(values)
        return fmt.format(lo) if lo == hi else f"{fmt.format(lo)}-{fmt.format(hi)}"

    for family, summary in summaries.items():
        groups: dict[str, list[dict]] = {}
        for s in summary:
            run = runs.get(s["controller"])
            if run is not None and "config" in run:  # one of this package's trainers' runs
                algo = run["config"].get("algorithm", "ppo").upper()
                setup = f"{algo}, " + re.sub(r"_seed\d+$", "", s["controller"].removeprefix("policy:"))
                groups.setdefault(setup, []).append(s)
                continue
            cells = [f"{x[0]:.3f} [{x[1]:.2f}, {x[2]:.2f}]" for x in (s["safe_success_rate"], s["success_rate"])]
            lines.append(
                f"| {family} | {s['controller']} | - | {cells[0]} | {cells[1]} | {s['collision_rate'][0]:.2f} "
                f"| {s['control_effort'][0]:.0f} |"
            )
        for setup, rows in groups.items():
            lines.append(
                f"| {family} | {setup} | {len(rows)} | {span([r['safe_success_rate'][0] for r in rows], '{:.3f}')} "
                f"| {span([r['success_rate'][0] for r in rows], '{:.3f}')} "
                f"| {span([r['collision_rate'][0] for r in rows], '{:.2f}')} "
                f"| {span([r['control_effort'][0] for r in rows], '{:.0f}')} |"
            )
    return "\n".join(lines)


def table(summary: list[dict], runs: dict[str, dict]) -> str:
    """Markdown: safe success, success, collisions, min clearance, peak formation error, effort
    and time to converge per controller, with each run's training budget."""
    lines = [
        "| controller | safe success | success | collisions | min clearance (m) | peak formation err (m) "
        "| effort | time to converge (s) | training: env steps, wall, collisions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        r = runs.get(s["controller"])
        budget = f"{r['env_steps'] / 1e6:.1f}M, {r['wall_s'] / 60:.1f} min, {r['stats']['collisions']}" if r else "-"
        cells = [s["controller"]]
        for key in ("safe_success_rate", "success_rate"):
            rate, lo, hi = s[key]
            cells.append(f"{rate:.3f} [{lo:.2f}, {hi:.2f}]")
        cells += [
            f"{s['collision_rate'][0]:.2f}",
            _mean(s["min_clearance"], 3),
            _mean(s["formation_error_peak"], 3),
            _mean(s["control_effort"]),
            _mean(s["time_to_converge"], 1),
            budget,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m formation_gym.train.report", description=__doc__)
    ap.add_argument("results", help="folder of run folders (e.g. benchmarks/results/train)")
    ap.add_argument("--episodes", type=int, default=HELDOUT_EPISODES)
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--from-saved", action="store_true", help="use RESULTS/heldout_*/summary.json; run no episode")
    ap.add_argument("--readme", help="also write the headline table between this file's train markers")
    args = ap.parse_args(argv)
    saved = saved_summaries(args.results) if args.from_saved else {}
    by_family: dict[str, list[str]] = {}
    run_of: dict[str, dict] = {}
    for d in runs_in(args.results):
        with open(os.path.join(d, "run.json"), encoding="utf-8") as f:
            run = json.load(f)
        if "heldout_seeds" not in run:
            # A checkpoint another library's trainer wrote (e.g. BenchMARL's): benched on its
            # family's held-out layouts as a row of its own, with no budget, curve or shield rows.
            family = checkpoint.load(os.path.join(d, "checkpoint")).family
            by_family.setdefault(family, []).append(d)
            continue
        lo, hi = run["heldout_seeds"]
        if run["eval_layouts_seen_in_training"] or lo > HELDOUT_SEED or hi < HELDOUT_SEED + args.episodes - 1:
            raise SystemExit(f"{d}: its held-out seeds {lo}..{hi} do not cover the evaluation, or were trained on")
        run_of[d] = run
        by_family.setdefault(run["config"]["family"], []).append(d)
    texts = []
    summaries: dict[str, list[dict]] = {}
    named: dict[str, dict] = {}
    for family, dirs in sorted(by_family.items()):  # the order of saved_summaries
        ctrls: list = list(REFERENCES)
        for d in dirs:
            for c in shield_rows(run_of[d]) if d in run_of else ():
                if c.name not in {x if isinstance(x, str) else x.name for x in ctrls}:
                    ctrls.append(c)
        for d in dirs:
            c = checkpoint_controller(os.path.join(d, "checkpoint"))
            if d in run_of:
                named[c.name] = run_of[d]
            ctrls.append(c)
        if args.from_saved:
            if family not in saved:
                raise SystemExit(f"--from-saved: {args.results}/heldout_{family}/summary.json: not found")
            summaries[family] = saved[family]
        else:
            res = bench.run([family], ctrls, episodes=args.episodes, seed=HELDOUT_SEED, progress=not args.quiet)
            res.write(os.path.join(args.results, f"heldout_{family}"), plots=False, trajectories=0)
            summaries[family] = res.summary()
        texts.append(f"### {family}\n\n" + table(summaries[family], named))
    text = "\n\n".join(texts)
    with open(os.path.join(args.results, "results.md"), "w", encoding="utf-8") as f:
        f.write(text + "\n")
    groups: dict[str, list[str]] = {}
    for d in run_of:
        groups.setdefault(group_of(d), []).append(d)
    for g, dirs in groups.items() if not args.from_saved else ():  # the tables only, from saved rows
        run = run_of[dirs[0]]
        opts = run["env_options"]
        title = f"{g}: {run['config']['family']}, {opts['mode']} + {opts['shield']}"
        plot_curves(sorted(dirs), os.path.join(args.results, f"learning_curve_{g}.png"), title=title)
    if args.readme:
        from formation_gym.bench.reports import atomic_write

        with open(args.readme, encoding="utf-8") as f:
            doc = f.read()
        start, end = "<!-- train:start -->", "<!-- train:end -->"
        if start not in doc or end not in doc:
            raise SystemExit(f"--readme: {args.readme}: no {start} ... {end} markers")
        head, rest = doc.split(start, 1)
        atomic_write(args.readme, f"{head}{start}\n{headline(summaries, named)}\n{end}{rest.split(end, 1)[1]}")
    print(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
