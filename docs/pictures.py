"""Draws a picture of every built-in scenario and family with the package's own plotting.

    python docs/pictures.py           # writes docs/images/<name>.png (needs the plot extra)

A scenario is drawn as `formation-gym run` draws it (the paper's law over the whole horizon);
a family as two of its layouts (seeds 0 and 1) under the paper's law. The PNGs are committed:
matplotlib's output differs between versions, so they are not compared in the tests; the
tests check that every built-in name has one (tests/test_docs.py).
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
IMAGES = os.path.join(HERE, "images")


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import formation_gym as fg
    from formation_gym.plot import plot_family_samples, plot_trajectory

    os.makedirs(IMAGES, exist_ok=True)
    for name in fg.builtin_names():
        fig = plot_trajectory(fg.simulate(name))
        fig.set_dpi(80)
        fig.savefig(os.path.join(IMAGES, f"{name}.png"), bbox_inches="tight", dpi=80)
        plt.close(fig)
        print(name, flush=True)
    for name in fg.family_names():
        fig = plot_family_samples(fg.load_family(name), [0, 1])
        fig.savefig(os.path.join(IMAGES, f"{name}.png"), bbox_inches="tight", dpi=60)
        plt.close(fig)
        print(name, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
