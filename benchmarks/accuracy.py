"""Accuracy of the core against an independent scipy solution, and error against step size.

Usage: python benchmarks/accuracy.py [--random 20] [--readme] [--free-space-only] [--sliding-only] [--grazing-only]
       python benchmarks/accuracy.py --from-json benchmarks/results/accuracy.json [--readme]

For the two paper scenarios and seeded random scenarios (tests/reference.py) in the regular
regime (the core reports no sliding-mode fallback and fewer than 1,000 crossings; the
reference cannot follow a sliding mode), prints the max position error over the dt grid of
dopri5 and of RK4 at several steps h = dt / substeps, each with the exact free-space step on
(the default) and, for dopri5 and the default RK4, off (`sim.exact_free_space = false`).
The rows go to benchmarks/results/accuracy.json; ``--readme`` writes the table into the README
and the docs' Accuracy page (between their ``accuracy`` markers).

Then the exact free-space step alone: the same random scenarios with every obstacle moved
1,000 m away (no annulus is ever reachable, so every step is exact), against dopri5 at
rtol 1e-12 with the exact step off: positions, zeta, gamma and the control effort.

Then the rims' sliding modes (`sliding()`): three chattering layouts against a converged
solution that follows every crossing, and a graze without sliding against scipy.

Then the grazing layouts (`grazing()`, tests/data/grazing.json): paths tangent to a rim within
1e-3 m, three robots grazing at once, one robot grazing two rims in turn, and three layouts
with hundreds of crossings where a robot rides a rim; default settings and dopri5 against scipy.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
import formation_gym as fg  # noqa: E402
import reference  # noqa: E402
from markers import docs_page, readme, replace_between  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "accuracy.json")

# The rows of the table, in order: the key of a row's error and what it ran.
LABELS = {
    "dopri5": "dopri5, rtol 1e-10, atol 1e-12",
    "rk4_h0.01": "rk4, 1 substep (h = 10 ms)",
    "rk4_h0.005": "rk4, 2 substeps (h = 5 ms)",
    "rk4_h0.0025": "rk4, 4 substeps (h = 2.5 ms)",
    "rk4_h0.00125": "**rk4, 8 substeps (h = 1.25 ms), the default**",
    "dopri5_no_exact": "dopri5, `exact_free_space = false`",
    "rk4_h0.00125_no_exact": "rk4, 8 substeps, `exact_free_space = false`",
}


def table(res: dict) -> str:
    """The worst and median error over the cases, per integrator setting, with its caption."""
    rows = res["rows"]
    n = len(rows)
    lines = [
        f"Max position error over the dt = 0.01 grid against scipy's DOP853 at rtol = atol = 1e-12, "
        f"{n} scenarios (the two paper scenarios and {n - 2} seeded random ones); "
        f"`python benchmarks/accuracy.py`, {res['date']}:",
        "",
        f"| integrator (`sim`) | worst of {n} | median of {n} |",
        "|---|---|---|",
    ]
    for key, label in LABELS.items():
        v = np.array([r[key] for r in rows if key in r])
        if len(v):
            lines.append(f"| {label} | {v.max():.2e} | {np.median(v):.2e} |")
    return "\n".join(lines)


def write_tables(res: dict) -> None:
    md = table(res)
    replace_between(readme(), "accuracy", md)
    replace_between(docs_page("accuracy.md"), "accuracy", md)
    if "grazing" in res:
        replace_between(docs_page("accuracy.md"), "grazing", grazing_table(res["grazing"]))
    if "sliding" in res:
        replace_between(docs_page("accuracy.md"), "sliding", sliding_table(res["sliding"]))


def regular_cases(n_random: int):
    cases = [json.loads(fg.load_scenario(n).to_json()) for n in ("paper_fig1_v0", "paper_fig2_v0")]
    seed, found = 0, 0
    while found < n_random:
        d = reference.random_scenario(seed)
        # Selected with the located-crossing integrators alone (as tests/test_reference.py does),
        # so that the cases do not depend on the exact free-space step.
        m = fg.simulate(d, sim={"integrator": "dopri5", "exact_free_space": False}).metrics["integrator"]
        if m["fallback_steps"] == 0 and m["crossings"] < 1000:
            cases.append(d)
            found += 1
        seed += 1
    return cases, seed


def free_space(n_random: int) -> None:
    """The exact step against dopri5 at rtol 1e-12 on runs where every step is exact."""
    print("\n| scenario | N | exact steps | max dp | max dzeta | max dgamma | effort, relative |")
    print("|---|---|---|---|---|---|---|")
    worst = 0.0
    for seed in range(n_random):
        d = reference.random_scenario(seed)
        for o in d["obstacles"]:
            o["center"] = [o["center"][0] + 1000.0, o["center"][1] + 1000.0]
        # dopri5 at rtol 1e-12 in both: the steps an env integrates before its exponential pays
        # (threshold(N), 10 to 143 here) are then as accurate as the reference's.
        tight = {"integrator": "dopri5", "rtol": 1e-12, "atol": 1e-14}
        ex = fg.simulate(d, sim=tight)
        ref = fg.simulate(d, sim={**tight, "exact_free_space": False})
        errs = [float(np.abs(getattr(ex, k) - getattr(ref, k)).max()) for k in ("p", "zeta", "gamma")]
        e_ref = ref.metrics["control_effort"]
        de = abs(ex.metrics["control_effort"] - e_ref) / e_ref
        worst = max(worst, errs[0])
        steps = ex.metrics["integrator"]["exact_steps"]
        print(
            f"| {d['name']} | {len(d['agents'])} | {steps} / {len(ex.t) - 1} | {errs[0]:.1e} | {errs[1]:.1e} "
            f"| {errs[2]:.1e} | {de:.1e} |"
        )
    print(f"\nworst position difference, exact vs dopri5 at rtol 1e-12: {worst:.1e}")


def sliding() -> dict:
    """Where the rims chatter (seeds 2, 3, 8 of tests/reference.py's random scenarios): default
    settings and dopri5, with the sliding treatment, against the core's dopri5 at rtol 1e-12
    following every crossing (`sim.exact_free_space = false`: no exact steps, no sliding
    treatment, max_events 100,000); and a graze without sliding (seed 78) against scipy."""
    tight = {"integrator": "dopri5", "rtol": 1e-12, "atol": 1e-14, "max_events": 100_000, "max_rhs_evals": 10**8}
    rows = []
    for seed in (2, 3, 8):
        d = reference.random_scenario(seed)
        ref = fg.simulate(d, sim={**tight, "exact_free_space": False})
        rows.append({"seed": seed, "run": "converged reference", "crossings": ref.metrics["integrator"]["crossings"]})
        for name, sim in (("default", {}), ("dopri5", {"integrator": "dopri5"})):
            tr = fg.simulate(d, sim=sim)
            m, mr, st = tr.metrics, ref.metrics, tr.metrics["integrator"]
            rows.append(
                {
                    "seed": seed,
                    "run": name,
                    "max_dp": float(np.abs(tr.p - ref.p).max()),
                    "final_dp": float(np.abs(tr.p[-1] - ref.p[-1]).max()),
                    "formation_final": abs(m["formation_error_final"] - mr["formation_error_final"]),
                    "centroid_final": abs(m["centroid_distance_final"] - mr["centroid_distance_final"]),
                    "crossings": st["crossings"],
                    "sliding_entries": st["sliding_entries"],
                    "sliding_time": st["sliding_time"],
                }
            )
    d = reference.random_scenario(78)
    _, pref, nev = reference.solve_reference(d)
    graze = {"seed": 78, "crossings_scipy": nev}
    for name, sim in (("default", {}), ("dopri5", {"integrator": "dopri5"})):
        tr = fg.simulate(d, sim=sim)
        st = tr.metrics["integrator"]
        graze[name] = {
            "max_dp": float(np.abs(tr.p - pref).max()),
            "crossings": st["crossings"],
            "fallback_steps": st["fallback_steps"],
            "sliding_entries": st["sliding_entries"],
        }
    out = {"rows": rows, "graze_without_sliding": graze}
    print(sliding_table(out))
    return out


def sliding_table(res: dict) -> str:
    lines = [
        "| seed | run | max position error | final positions | formation / centroid error, final "
        "| crossings | sliding |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        if r["run"] == "converged reference":
            lines.append(f"| {r['seed']} | converged reference | - | - | - | {r['crossings']:,} | - |")
        else:
            lines.append(
                f"| {r['seed']} | {r['run']} | {r['max_dp']:.1e} | {r['final_dp']:.1e} | {r['formation_final']:.0e} / "
                f"{r['centroid_final']:.0e} | {r['crossings']:,} | {r['sliding_entries']} x {r['sliding_time']:.2f} s |"
            )
    g = res["graze_without_sliding"]
    lines.append(
        f"\nA graze without a sliding mode (seed {g['seed']}, {g['crossings_scipy']} crossings in scipy), "
        "against scipy: "
        f"dopri5 {g['dopri5']['max_dp']:.1e} ({g['dopri5']['crossings']} crossings, {g['dopri5']['fallback_steps']} "
        f"fallback steps), the default {g['default']['max_dp']:.1e} ({g['default']['crossings']} crossings)."
    )
    return "\n".join(lines)


def grazing_table(rows: list[dict]) -> str:
    lines = ["| layout | N | m | crossings (scipy) | default | dopri5 |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['n']} | {r['m']} | {r['crossings']:,} | {r['default']:.1e} | {r['dopri5']:.1e} |"
        )
    return "\n".join(lines)


def grazing() -> list[dict]:
    """The grazing layouts against scipy: max position error of the default settings and of
    dopri5, with the core's crossings and sliding entries."""
    print("\n| layout | N | m | crossings (scipy) | default | crossings, sliding | dopri5 | crossings, sliding |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for d in reference.grazing_scenarios():
        _, pref, nev = reference.solve_reference(d, max_events=100_000)
        row = {"name": d["name"], "n": len(d["agents"]), "m": len(d["obstacles"]), "crossings": nev}
        cells = []
        for name, sim in (("default", {}), ("dopri5", {"integrator": "dopri5"})):
            tr = fg.simulate(d, sim=sim)
            st = tr.metrics["integrator"]
            row[name] = float(np.abs(tr.p - pref).max())
            cells.append(f"{row[name]:.1e} | {st['crossings']}, {st['sliding_entries']}")
        rows.append(row)
        print(f"| {d['name']} | {row['n']} | {row['m']} | {nev} | " + " | ".join(cells) + " |", flush=True)
    worst = {k: max(r[k] for r in rows) for k in ("default", "dopri5")}
    print(f"\nworst over the grazing layouts: default {worst['default']:.1e}, dopri5 {worst['dopri5']:.1e}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--random", type=int, default=20)
    ap.add_argument("--json", default=RESULTS, help=f"where the rows go (default {os.path.relpath(RESULTS)})")
    ap.add_argument("--from-json", help="print (and with --readme write) the table of a saved run")
    ap.add_argument("--readme", action="store_true", help="write the table into README.md and docs/accuracy.md")
    ap.add_argument("--free-space-only", action="store_true")
    ap.add_argument("--sliding-only", action="store_true")
    ap.add_argument("--grazing-only", action="store_true")
    args = ap.parse_args()
    if args.grazing_only or args.sliding_only:
        # One part rerun; with --readme it replaces that part of the saved run and its table.
        key, out = ("grazing", grazing()) if args.grazing_only else ("sliding", sliding())
        if args.readme:
            with open(args.json, encoding="utf-8") as f:
                res = json.load(f)
            res[key] = out
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump(res, f, indent=1)
            write_tables(res)
        return
    if args.from_json:
        with open(args.from_json, encoding="utf-8") as f:
            res = json.load(f)
        print(table(res))
        if args.readme:
            write_tables(res)
        return
    if args.free_space_only:
        free_space(args.random)
        return
    cases, seeds = regular_cases(args.random)
    substeps = [1, 2, 4, 8]
    rows = []
    t0 = time.time()
    for d in cases:
        _, pref, nev = reference.solve_reference(d)
        row = {"name": d["name"], "n": len(d["agents"]), "m": len(d["obstacles"]), "crossings": nev}
        row["dopri5"] = float(np.abs(fg.simulate(d, sim={"integrator": "dopri5"}).p - pref).max())
        off = {"integrator": "dopri5", "exact_free_space": False}
        row["dopri5_no_exact"] = float(np.abs(fg.simulate(d, sim=off).p - pref).max())
        for s in substeps:
            tr = fg.simulate(d, sim={"integrator": "rk4", "substeps": s})
            row[f"rk4_h{d['sim']['dt'] / s:g}"] = float(np.abs(tr.p - pref).max())
        tr = fg.simulate(d, sim={"integrator": "rk4", "exact_free_space": False})
        row[f"rk4_h{d['sim']['dt'] / 8:g}_no_exact"] = float(np.abs(tr.p - pref).max())
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(
        f"\n{len(rows)} scenarios ({args.random} random, regular among seeds 0..{seeds - 1}), {time.time() - t0:.0f} s"
    )
    res = {
        "date": datetime.date.today().isoformat(),
        "version": fg.__version__,
        "seconds": round(time.time() - t0, 1),
        "random_seeds_tried": seeds,
        "rows": rows,
    }
    res["grazing"] = grazing()
    res["sliding"] = sliding()
    print(table(res))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=1)
    if args.readme:
        write_tables(res)
    free_space(args.random)


if __name__ == "__main__":
    main()
