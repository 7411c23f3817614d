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
        (
            "time to converge (tol %g)" % m["converge_tol"],
            "not converged" if m["time_to_converge"] is None else f"{m['time_to_converge']:.2f} s",
        ),
        ("min clearance to any obstacle", f"{m['min_clearance_overall']:.4f}"),
        ("annulus entries", str(sum(e["kind"] == "enter" for e in m["annulus_events"]))),
        ("collisions", str(len(m["collisions"]))),
        ("Assumption 2.1 violated for", f"{m['assumption_2_1_violation_time']:.3f} s"),
        ("control effort (int sum |u|^2 dt)", f"{m['control_effort']:.4g}"),
        (
            "integrator (rhs evals / crossings / fallback steps)",
            "{rhs_evals} / {crossings} / {fallback_steps}".format(**m["integrator"]),
        ),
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


def cmd_bench(args: argparse.Namespace) -> int:
    from formation_gym import bench

    ctrls = [bench.parse_controller(c.strip()) for c in args.controllers.split(",") if c.strip()]
    res = bench.run(
        args.families,
        ctrls,
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        backend=args.backend,
        ray_address=args.ray_address,
        progress=not args.quiet,
    )
    wrote = res.write(args.out, plots=not args.no_plot, trajectories=0 if args.no_plot else args.trajectories)
    if args.readme:
        c = res.config
        bench.update_readme(
            args.readme,
            f"{c['episodes']} episodes per family and controller, seeds {c['seed']}..{c['seed'] + c['episodes'] - 1}, "
            f"{len(res.rows)} episodes in {c['elapsed_s']:.0f} s on this machine (`{args.out}/`):\n\n" + res.markdown(),
        )
        wrote.append(args.readme)
    print(res.markdown())
    print(f"\n{len(res.rows)} episodes in {res.config['elapsed_s']} s; wrote {', '.join(wrote)} to {args.out}/")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation-gym", description=__doc__)
    sub = ap.add_subparsers(dest="command")
    run = sub.add_parser("run", help="simulate a scenario with the paper's law; write trajectory, metrics and plot")
    run.add_argument(
        "scenario",
        nargs="?",
        default=DEFAULT_SCENARIO,
        help=f"built-in name or JSON path (default {DEFAULT_SCENARIO}); built-in: {', '.join(builtin_names())}",
    )
    run.add_argument("--out", help="output folder (default runs/<scenario name>)")
    run.add_argument("--integrator", choices=["rk4", "dopri5"], help="override sim.integrator")
    run.add_argument("--no-plot", action="store_true", help="skip trajectory.png")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    from formation_gym.bench import CONTROLLERS
    from formation_gym.scenarios import family_names

    b = sub.add_parser("bench", help="compare controllers on seeded random layouts of scenario families")
    b.add_argument(
        "families", nargs="+", help=f"built-in family names or family JSON paths; built-in: {', '.join(family_names())}"
    )
    b.add_argument(
        "--controllers",
        default=",".join(CONTROLLERS),
        help="comma-separated: "
        + ", ".join(CONTROLLERS)
        + ", or py:module:function[:shield] (default: all reference controllers)",
    )
    b.add_argument(
        "--episodes", type=int, default=100, help="layouts per family (default 100); episode e uses seed SEED + e"
    )
    b.add_argument("--seed", type=int, default=0, help="first layout seed (default 0)")
    b.add_argument("--workers", type=int, default=0, help="threads, 0 = all cores (results do not depend on it)")
    b.add_argument("--backend", choices=["local", "ray"], default="local")
    b.add_argument(
        "--ray-address", default=None, help="ray.init(address=...) for --backend ray (default: start a local cluster)"
    )
    b.add_argument("--out", default="runs/bench", help="output folder (default runs/bench)")
    b.add_argument("--trajectories", type=int, default=4, help="sample trajectory panels per family (default 4)")
    b.add_argument("--no-plot", action="store_true", help="skip the box plots and trajectory figures")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument(
        "--readme", default=None, help="also write the summary table between the bench markers of this Markdown file"
    )
    sub.add_parser("list", help="list the built-in scenarios and scenario families")
    args = ap.parse_args(argv)
    if args.command is None:
        args = ap.parse_args(["run", *(argv or [])])
    try:
        if args.command == "list":
            print("\n".join(builtin_names()))
            print("\n".join(f"{n} (family)" for n in family_names()))
            return 0
        if args.command == "bench":
            return cmd_bench(args)
        return cmd_run(args)
    except (ScenarioError, SimulationError) as e:
        print(f"formation-gym: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
