"""Figures in the style of the paper's Figs. 1 and 2 (needs the ``plot`` extra)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from formation_gym.sim import Trajectory


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("plotting needs matplotlib: pip install 'formation-gym[plot]'") from e
    return plt


def plot_trajectory(tr: Trajectory, path: str | None = None, ax=None):
    """Trajectories per agent, obstacles filled red, safe annuli blue, start and final shapes.

    Args:
        tr: a finished ``Trajectory``.
        path: if given, the figure is saved there (PNG).
        ax: an existing matplotlib axes to draw into.

    Returns:
        The matplotlib figure.
    """
    plt = _pyplot()
    from matplotlib.patches import Circle

    d = tr.scenario.to_dict()
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 5.5), dpi=120)
    else:
        fig = ax.figure
    r_safe = d["r_safe"]
    for k, o in enumerate(d["obstacles"]):
        ax.add_patch(Circle(o["center"], o["radius"] + r_safe, color="tab:blue", alpha=0.25, lw=0))
        ax.add_patch(Circle(o["center"], o["radius"], color="tab:red", alpha=0.9, lw=0))
        ax.annotate(f"O{k + 1}", o["center"], ha="center", va="center", color="white", fontsize=8)
    edges = np.array(d["graph"]["edges"], int).reshape(-1, 2)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    n = tr.p.shape[1]
    for i in range(n):
        ax.plot(tr.p[:, i, 0], tr.p[:, i, 1], color=colors[i % len(colors)], lw=1.4, label=f"agent_{i}")
        ax.plot(*tr.p[0, i], "o", color=colors[i % len(colors)], ms=5)
        ax.plot(*tr.p[-1, i], "s", color=colors[i % len(colors)], ms=5)
    for k, style in ((0, ":"), (-1, "--")):
        for i, j in edges:
            ax.plot(tr.p[k, [i, j], 0], tr.p[k, [i, j], 1], style, color="0.35", lw=0.9)
    cen = tr.p.mean(axis=1)
    ax.plot(cen[:, 0], cen[:, 1], color="0.5", lw=0.8, alpha=0.7, label="centroid")
    ax.plot(*d["goal"], "k+", ms=10, label="goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    m = tr.metrics
    ax.set_title(
        f"{d['name']}: final formation error {m['formation_error_final']:.1e}, "
        f"centroid {m['centroid_distance_final']:.1e}",
        fontsize=9,
    )
    if n <= 8:
        ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    if path is not None:
        fig.savefig(path, bbox_inches="tight")
    return fig


#: Metrics in the bench box plots: (row key, axis label, log scale).
BOX_METRICS = (
    ("min_clearance", "min clearance (m)", False),
    ("formation_error_peak", "peak formation error (m)", True),
    ("centroid_error_final", "final centroid error (m)", True),
    ("time_to_converge", "time to converge (s)", False),
    ("path_length", "path length per robot (m)", True),
    ("control_effort", "control effort", True),
)


def plot_bench_boxes(rows: list[dict], path: str | None = None, title: str = ""):
    """One box plot per metric, one box per controller (rows of one family).

    ``time_to_converge`` counts converged episodes only; log axes drop values <= 0.
    """
    plt = _pyplot()
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), dpi=110)
    for ax, (key, label, log) in zip(axes.flat, BOX_METRICS):
        data = []
        for c in ctrls:
            v = np.array([r[key] for r in rows if r["controller"] == c and r[key] is not None], float)
            v = v[np.isfinite(v)]
            if log:
                v = v[v > 0]
            data.append(v)
        ax.boxplot(data, showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(ctrls) + 1), ctrls, rotation=25, ha="right", fontsize=8)
        ax.set_title(label, fontsize=9)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{title}: {len(rows) // max(1, len(ctrls))} episodes per controller", fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)
    return fig


def plot_family_samples(family, seeds: list[int], path: str | None = None, controller: str = "paper"):
    """Trajectories of a few layouts of a family under one controller, as in the paper's figures."""
    plt = _pyplot()
    from formation_gym.sim import simulate

    k = len(seeds)
    cols = 2 if k > 1 else 1
    rows = (k + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.5 * cols, 5 * rows), dpi=100, squeeze=False)
    for ax, s in zip(axes.flat, seeds):
        sc, _ = family.sample(s)
        plot_trajectory(simulate(sc, controller=controller), ax=ax)
    for ax in list(axes.flat)[k:]:
        ax.axis("off")
    fig.suptitle(f"{family.name} under {controller!r}: seeds {seeds}", fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)
    return fig
