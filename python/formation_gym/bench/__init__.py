"""Baseline comparisons on randomised obstacle layouts: ``formation-gym bench``.

An episode is (family, seed, controller). Episode ``e`` of a run with ``seed=s`` uses the layout
``family.sample(s + e)``, the same for every controller, so controllers are compared on the same
layouts. Reference controllers (``paper``, ``paper_no_diffusion``, ``paper_no_integral``,
``nominal_cbf``, ``nominal_cbf_rsafe``, ``zero``) run in the Rust core on all cores; a Python
policy runs through the core env (``PolicyController``). A row depends only on its episode, so
the rows are identical for any number of workers, with the Ray backend, and for a run resumed
after an interruption.

The package is split by job: ``episodes`` (jobs, controllers, running them locally or on Ray),
``statistics`` (summary, confidence intervals), ``reports`` (CSV, JSON, Markdown, plots, README),
``journal`` (rows on disk as they finish; resume) and ``runner`` (``run``).

Example:
    >>> from formation_gym import bench
    >>> res = bench.run(["random_sparse_v0"], controllers=["paper", "zero"], episodes=2, progress=False)
    >>> [(r["controller"], r["episode"]) for r in res.rows]
    [('paper', 0), ('zero', 0), ('paper', 1), ('zero', 1)]
    >>> s = res.summary()[0]
    >>> s["family"], s["controller"], s["episodes"]
    ('random_sparse_v0', 'paper', 2)
    >>> list(s)[3:7]
    ['success_rate', 'safe_success_rate', 'collision_rate', 'assumption_violation_rate']
    >>> rate, low, high = s["success_rate"]
    >>> 0 <= low <= rate <= high <= 1
    True
"""

from formation_gym.bench.episodes import CONTROLLERS, ControllerLike, PolicyController, parse_controller
from formation_gym.bench.reports import COLUMNS, BenchResult, update_readme
from formation_gym.bench.runner import BenchInterrupted, run
from formation_gym.bench.statistics import MEAN_METRICS

__all__ = [
    "CONTROLLERS",
    "COLUMNS",
    "MEAN_METRICS",
    "ControllerLike",
    "PolicyController",
    "BenchResult",
    "BenchInterrupted",
    "run",
    "parse_controller",
    "update_readme",
]
