"""The baselines' distributions behind ``safe_success``'s two limits, from a bench run's rows.

Usage: python benchmarks/safe_thresholds.py [DIR] [--docs]

``safe_success`` is ``success`` with the minimum clearance to every obstacle at least
``metrics.safe_clearance_ratio`` x R_safe and the peak formation error at most
``metrics.safe_formation_ratio`` x the formation's shortest edge (the least ||p*_j - p*_i|| over
the graph's edges). For each family and controller of the run in DIR (default
``benchmarks/results/bench_v0``) this prints how often each limit holds, the clearance's 5th
percentile and median, the formation error over the edge's median and 90th percentile, and the
safe-success rate. The limits are recomputed here from each episode's layout (drawn again from its
family and seed), independently of the core's own ``safe_success``, and the two are checked to
agree on every row. ``--docs`` writes the table into docs/controllers.md (between its
``thresholds`` markers).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import formation_gym as fg  # noqa: E402
from markers import docs_page, replace_between  # noqa: E402

DEFAULT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_v0")


def read_rows(run_dir: str) -> list[dict]:
    """The rows of a bench run (``rows.csv`` or its gzipped copy)."""
    plain = os.path.join(run_dir, "rows.csv")
    if os.path.exists(plain):
        with open(plain, encoding="utf-8", newline="") as f:
            return list(csv.DictReader(f))
    with gzip.open(plain + ".gz", "rb") as f:
        return list(csv.DictReader(io.TextIOWrapper(f, encoding="utf-8", newline="")))


def limits(family: str, seed: int) -> tuple[float, float, float]:
    """(clearance limit, formation-error limit, shortest edge), in m, of a family's layout."""
    d = fg.sample_scenario(family, seed).to_dict()
    offsets = np.asarray(d["formation"]["offsets"], dtype=float)
    edges = d["graph"]["edges"]
    shortest = min(float(np.linalg.norm(offsets[j] - offsets[i])) for i, j in edges)
    m = d["metrics"]
    return m["safe_clearance_ratio"] * d["r_safe"], m["safe_formation_ratio"] * shortest, shortest


def summarise(rows: list[dict]) -> list[dict]:
    """One entry per (family, controller), in the run's order."""
    cache: dict[tuple[str, int], tuple[float, float, float]] = {}
    groups: dict[tuple[str, str], list[tuple[dict, float, float, float]]] = {}
    for r in rows:
        key = (r["family"], int(r["seed"]))
        if key not in cache:
            cache[key] = limits(*key)
        groups.setdefault((r["family"], r["controller"]), []).append((r, *cache[key]))
    out = []
    for (family, controller), items in groups.items():
        clearance = np.array([float(it[0]["min_clearance"]) for it in items])
        peak = np.array([float(it[0]["formation_error_peak"]) for it in items])
        c_lim = np.array([it[1] for it in items])
        f_lim = np.array([it[2] for it in items])
        edge = np.array([it[3] for it in items])
        success = np.array([it[0]["success"] == "True" for it in items])
        mine = success & (clearance >= c_lim) & (peak <= f_lim)
        core = np.array([it[0]["safe_success"] == "True" for it in items])
        if not np.array_equal(mine, core):
            bad = int(np.flatnonzero(mine != core)[0])
            r = items[bad][0]
            raise SystemExit(
                f"{family} {controller} seed {r['seed']}: the core's safe_success {r['safe_success']} differs "
                f"from the limits recomputed here (clearance {clearance[bad]} vs {c_lim[bad]}, "
                f"peak formation error {peak[bad]} vs {f_lim[bad]})"
            )
        ratio = peak / edge
        out.append(
            {
                "family": family,
                "controller": controller,
                "n": len(items),
                "success": float(success.mean()),
                "clearance_ok": float((clearance >= c_lim).mean()),
                "clearance_q05": float(np.quantile(clearance, 0.05)),
                "clearance_q50": float(np.quantile(clearance, 0.5)),
                "formation_ok": float((peak <= f_lim).mean()),
                "edge_ratio_q50": float(np.quantile(ratio, 0.5)),
                "edge_ratio_q90": float(np.quantile(ratio, 0.9)),
                "safe_success": float(mine.mean()),
            }
        )
    return out


def table(entries: list[dict], run_dir: str) -> str:
    with open(os.path.join(run_dir, "config.json"), encoding="utf-8") as f:
        config = json.load(f)
    episodes = config.get("episodes")
    rel = os.path.relpath(run_dir, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    lines = [
        f"Per family and controller, {episodes} episodes each (`{rel}`; "
        "`python benchmarks/safe_thresholds.py --docs`): the share of episodes within each limit, "
        "the minimum clearance's 5th percentile and median, the peak formation error over the "
        "shortest edge (median, 90th percentile), and safe success.",
        "",
        "| family | controller | success | clearance >= limit | clearance q05 / q50 (m) "
        "| formation <= limit | error / edge q50 / q90 | safe success |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in entries:
        lines.append(
            f"| {e['family']} | {e['controller']} | {e['success']:.2f} | {e['clearance_ok']:.2f} "
            f"| {e['clearance_q05']:.3f} / {e['clearance_q50']:.3f} | {e['formation_ok']:.2f} "
            f"| {e['edge_ratio_q50']:.2f} / {e['edge_ratio_q90']:.2f} | {e['safe_success']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", nargs="?", default=DEFAULT, help="a bench run's folder (default: the committed run)")
    ap.add_argument("--docs", action="store_true", help="write the table into docs/controllers.md")
    args = ap.parse_args(argv)
    text = table(summarise(read_rows(args.dir)), args.dir)
    print(text)
    if args.docs:
        replace_between(docs_page("controllers.md"), "thresholds", text)


if __name__ == "__main__":
    main()
