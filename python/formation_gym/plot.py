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


def plot_trajectory(tr: "Trajectory", path: str | None = None, ax=None):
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
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    if path is not None:
        fig.savefig(path, bbox_inches="tight")
    return fig
