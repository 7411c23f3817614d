"""Command line: ``formation-gym run [SCENARIO] [--out DIR]``."""

from __future__ import annotations

import argparse
import json
import os
import sys

from formation_gym.errors import ScenarioError, SimulationError
from formation_gym.scenarios import builtin_names
from formation_gym.sim import simulate

DEFAULT_SCENARIO = "paper_fig1_v0"


def _summary(m: dict) -> str:
    rows = [
        ("formation error (final / peak)", f"{m['formation_error_final']:.3e} / {m['formation_error_peak']:.3e}"),
        ("centroid distance to goal (final)", f"{m['centroid_distance_final']:.3e}"),
        ("time to converge (tol %g)" % m["converge_tol"], "not converged" if m["time_to_converge"] is None else f"{m['time_to_converge']:.2f} s"),
        ("min clearance to any obstacle", f"{m['min_clearance_overall']:.4f}"),
        ("annulus entries", str(sum(e["kind"] == "enter" for e in m["annulus_events"]))),
        ("collisions", str(len(m["collisions"]))),
        ("Assumption 2.1 violated for", f"{m['assumption_2_1_violation_time']:.3f} s"),
        ("control effort (int sum |u|^2 dt)", f"{m['control_effort']:.4g}"),
        ("integrator (rhs evals / crossings / fallback steps)", "{rhs_evals} / {crossings} / {fallback_steps}".format(**m["integrator"])),
    ]
    w = max(len(r[0]) for r in rows)
    lines = [f"| {'metric'.ljust(w)} | value |", f"|{'-' * (w + 2)}|-------|"]
    lines += [f"| {k.ljust(w)} | {v} |" for k, v in rows]
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    overrides = {}
    if args.integrator:
        overrides["sim"] = {"integrator": args.integrator}
    tr = simulate(args.scenario, progress=not args.quiet, **overrides)
    out = args.out or os.path.join("runs", tr.scenario.name)
    os.makedirs(out, exist_ok=True)
    tr.save(os.path.join(out, "trajectory.npz"))
    with open(os.path.join(out, "metrics.json"), "w", encoding="utf-8") as f:
        json.dump(tr.metrics, f, indent=1)
    with open(os.path.join(out, "scenario.json"), "w", encoding="utf-8") as f:
        f.write(tr.scenario.to_json())
    wrote = ["trajectory.npz", "metrics.json", "scenario.json"]
    if not args.no_plot:
        try:
            from formation_gym.plot import plot_trajectory
        except ImportError as e:  # pragma: no cover
            print(f"no plot: {e}", file=sys.stderr)
        else:
            plot_trajectory(tr, os.path.join(out, "trajectory.png"))
            wrote.append("trajectory.png")
    print(_summary(tr.metrics))
    print(f"\nwrote {', '.join(wrote)} to {out}/")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation-gym", description=__doc__)
    sub = ap.add_subparsers(dest="command")
    run = sub.add_parser("run", help="simulate a scenario with the paper's law; write trajectory, metrics and plot")
    run.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help=f"built-in name or JSON path (default {DEFAULT_SCENARIO}); built-in: {', '.join(builtin_names())}")
    run.add_argument("--out", help="output folder (default runs/<scenario name>)")
    run.add_argument("--integrator", choices=["rk4", "dopri5"], help="override sim.integrator")
    run.add_argument("--no-plot", action="store_true", help="skip trajectory.png")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    sub.add_parser("list", help="list the built-in scenarios")
    args = ap.parse_args(argv)
    if args.command is None:
        args = ap.parse_args(["run", *(argv or [])])
    try:
        if args.command == "list":
            print("\n".join(builtin_names()))
            return 0
        return cmd_run(args)
    except (ScenarioError, SimulationError) as e:
        print(f"formation-gym: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
