"""Baseline comparisons on randomised obstacle layouts: ``formation-gym bench``.

An episode is (family, seed, controller). Episode ``e`` of a run with ``seed=s`` uses the layout
``family.sample(s + e)``, the same for every controller, so controllers are compared on the same
layouts. Reference controllers (``paper``, ``paper_no_diffusion``, ``paper_no_integral``,
``nominal_cbf``, ``zero``) run in the Rust core on all cores; a Python policy runs through the
core env (``PolicyController``). A row depends only on its episode, so the rows are identical for
any number of workers and with the Ray backend.

Example:
    >>> from formation_gym import bench
    >>> res = bench.run(["random_sparse_v0"], controllers=["paper", "zero"], episodes=2, progress=False)
    >>> [(r["controller"], r["episode"]) for r in res.rows]
    [('paper', 0), ('zero', 0), ('paper', 1), ('zero', 1)]
    >>> sorted(res.summary()[0])[:3]
    ['centroid_error_final', 'collision_rate', 'control_effort']
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import io
import json
import math
import os
import time
from typing import Any, Callable, Iterable, Sequence, Union

import numpy as np

from formation_gym import _core
from formation_gym.errors import ScenarioError
from formation_gym.scenarios import Family, load_family

__all__ = ["CONTROLLERS", "COLUMNS", "PolicyController", "BenchResult", "run", "parse_controller", "update_readme"]

README_START = "<!-- bench:start -->"
README_END = "<!-- bench:end -->"


def update_readme(path: str, text: str) -> None:
    """Replace the text between the bench markers of a Markdown file."""
    with open(path, encoding="utf-8") as f:
        doc = f.read()
    a, b = doc.find(README_START), doc.find(README_END)
    if a < 0 or b < a:
        raise ValueError(f"{path}: no {README_START} ... {README_END} markers")
    doc = doc[: a + len(README_START)] + "\n" + text.rstrip() + "\n" + doc[b:]
    with open(path, "w", encoding="utf-8") as f:
        f.write(doc)


#: Reference controllers implemented in the core, in table order.
CONTROLLERS: tuple[str, ...] = tuple(_core.controller_names())

#: Columns of the per-episode rows (CSV order).
COLUMNS: tuple[str, ...] = (
    "family",
    "controller",
    "episode",
    "seed",
    "n_agents",
    "n_obstacles",
    "draws",
    "success",
    "collisions",
    "assumption_violations",
    "assumption_violation_time",
    "min_clearance",
    "formation_error_peak",
    "formation_error_final",
    "centroid_error_final",
    "time_to_converge",
    "path_length",
    "control_effort",
    "rhs_evals",
    "error",
)

#: Metrics summarised as mean +- 95% CI (time_to_converge over converged episodes only).
MEAN_METRICS: tuple[str, ...] = (
    "min_clearance",
    "formation_error_peak",
    "formation_error_final",
    "centroid_error_final",
    "time_to_converge",
    "path_length",
    "control_effort",
    "assumption_violation_time",
)


@dataclasses.dataclass(frozen=True)
class PolicyController:
    """A Python policy run through the core env (``formation_gym._core.Env``).

    Args:
        name: the controller's name in the tables.
        policy: ``policy(obs) -> actions``, obs (N, obs_dim) float32 as in ``parallel_env``
            (agent order), actions (N, 2) in [-1, 1] (scaled by ``u_max``).
        shield: ``"none"``, ``"paper"`` or ``"cbf"`` (see ``parallel_env``).
        mode: ``"replace"`` or ``"residual"``.
        options: further env options (``u_max``, ``observation``, ...).

    The episode runs the full horizon (no termination on success or collision), so its metrics
    mean the same as the reference controllers'.
    """

    name: str
    policy: Callable[[np.ndarray], Any]
    shield: str = "none"
    mode: str = "replace"
    options: dict = dataclasses.field(default_factory=dict)


ControllerLike = Union[str, PolicyController]


def parse_controller(spec: str) -> ControllerLike:
    """A controller from its command-line name: a reference controller, or
    ``py:module:function[:shield]`` for a Python policy."""
    if not spec.startswith("py:"):
        _check_reference(spec, " or py:module:function[:shield]")
        return spec
    parts = spec[3:].split(":")
    if len(parts) not in (2, 3) or not all(parts):
        raise ScenarioError(f"controllers: {spec!r} must look like py:module:function or py:module:function:shield")
    try:
        fn = getattr(importlib.import_module(parts[0]), parts[1])
    except (ImportError, AttributeError) as e:
        raise ScenarioError(f"controllers: cannot load {spec!r}: {e}") from e
    return PolicyController(
        name=f"{parts[1]}" + (f"+{parts[2]}" if len(parts) == 3 else ""),
        policy=fn,
        shield=parts[2] if len(parts) == 3 else "none",
    )


def _check_reference(name: str, also: str = "") -> None:
    if name not in CONTROLLERS:
        raise ScenarioError(f"controllers: unknown controller {name!r}; known: {', '.join(CONTROLLERS)}{also}")


def _name(c: ControllerLike) -> str:
    return c if isinstance(c, str) else c.name


def _policy_episode(family: Family, episode: int, seed: int, ctrl: PolicyController) -> dict:
    sc, draws = family.sample(seed)
    opts = dict(ctrl.options)
    opts.update(
        mode=ctrl.mode,
        shield=ctrl.shield,
        record_metrics=True,
        terminate_on_success=False,
        terminate_on_collision=False,
    )
    env = _core.Env(sc, opts)
    env.reset(seed)
    n = len(env.controlled)
    while not (env.terminated or env.truncated):
        a = np.asarray(ctrl.policy(env.observations()), dtype=np.float64).reshape(n, 2)
        env.step(a)
    return env.episode_row(family.name, ctrl.name, episode, seed, draws)


def _policy_chunk(family_json: list[str], items: list[tuple[int, int, int, PolicyController]]) -> list[dict]:
    fams = [Family.from_json(t) for t in family_json]
    return [_policy_episode(fams[f], e, s, c) for f, e, s, c in items]


def _core_chunk(family_json: list[str], jobs: list[tuple[int, int, int, str]], threads: int = 1) -> list[dict]:
    fams = [Family.from_json(t) for t in family_json]
    return _core.BenchRun(fams, jobs, threads).results()


# --- statistics -------------------------------------------------------------------------------


def _mean_ci(xs: Sequence[float]) -> tuple[float, float, int]:
    """Mean and the half-width of its 95% normal CI (nan with fewer than 2 values)."""
    v = [x for x in xs if x is not None and math.isfinite(x)]
    n = len(v)
    if n == 0:
        return math.nan, math.nan, 0
    m = math.fsum(v) / n
    if n < 2:
        return m, math.nan, n
    sd = math.sqrt(math.fsum((x - m) ** 2 for x in v) / (n - 1))
    return m, 1.96 * sd / math.sqrt(n), n


def _wilson(k: int, n: int) -> tuple[float, float, float]:
    """Rate and its 95% Wilson score interval."""
    if n == 0:
        return math.nan, math.nan, math.nan
    z = 1.96
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return p, max(0.0, c - h), min(1.0, c + h)


@dataclasses.dataclass
class BenchResult:
    """Rows (one dict per episode, in (family, episode, controller) order) and their summary."""

    rows: list[dict]
    config: dict

    def summary(self) -> list[dict]:
        """One dict per (family, controller): rates with Wilson 95% CIs, means with 95% CIs."""
        out = []
        keys: list[tuple[str, str]] = []
        for r in self.rows:
            k = (r["family"], r["controller"])
            if k not in keys:
                keys.append(k)
        for fam, ctrl in keys:
            rs = [r for r in self.rows if r["family"] == fam and r["controller"] == ctrl]
            s: dict[str, Any] = {"family": fam, "controller": ctrl, "episodes": len(rs)}
            s["success_rate"] = _wilson(sum(r["success"] for r in rs), len(rs))
            s["collision_rate"] = _wilson(sum(r["collisions"] > 0 for r in rs), len(rs))
            s["assumption_violation_rate"] = _wilson(sum(r["assumption_violations"] > 0 for r in rs), len(rs))
            for m in MEAN_METRICS:
                s[m] = _mean_ci([r[m] for r in rs])
            s["errors"] = sum(bool(r["error"]) for r in rs)
            out.append(s)
        return out

    def markdown(self) -> str:
        """The summary as a Markdown table."""

        def rate(t):
            return f"{t[0]:.2f} [{t[1]:.2f}, {t[2]:.2f}]"

        def mean(t, fmt="{:.3g}"):
            m, h, n = t
            if n == 0:
                return "n/a"
            return fmt.format(m) + (f" ± {fmt.format(h)}" if math.isfinite(h) else "")

        head = [
            "family",
            "controller",
            "n",
            "success",
            "collision",
            "min clearance (m)",
            "peak formation err (m)",
            "final centroid err (m)",
            "time to converge (s)",
            "path length (m)",
            "effort",
            "A2.1 violated (s)",
        ]
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        for s in self.summary():
            ttc = s["time_to_converge"]
            cells = [
                s["family"],
                s["controller"],
                str(s["episodes"]),
                rate(s["success_rate"]),
                rate(s["collision_rate"]),
                mean(s["min_clearance"]),
                mean(s["formation_error_peak"]),
                mean(s["centroid_error_final"]),
                (mean(ttc, "{:.1f}") + f" (n={ttc[2]})") if ttc[2] else "none converged",
                mean(s["path_length"], "{:.1f}"),
                mean(s["control_effort"]),
                mean(s["assumption_violation_time"]),
            ]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def csv(self) -> str:
        """The rows as CSV text (floats in shortest round-trip form, so the text is exact)."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(COLUMNS)
        for r in self.rows:
            w.writerow(["" if r[c] is None else (repr(r[c]) if isinstance(r[c], float) else r[c]) for c in COLUMNS])
        return buf.getvalue()

    def write(self, out: str, *, plots: bool = True, trajectories: int = 4) -> list[str]:
        """Write rows.csv, rows.json, summary.md, summary.json, config.json and the plots;
        returns the file names written."""
        os.makedirs(out, exist_ok=True)
        files = {
            "rows.csv": self.csv(),
            "rows.json": json.dumps(self.rows, indent=0),
            "summary.md": self.markdown() + "\n",
            "summary.json": json.dumps(self.summary(), indent=1),
            "config.json": json.dumps(self.config, indent=1),
        }
        for name, text in files.items():
            with open(os.path.join(out, name), "w", encoding="utf-8") as f:
                f.write(text)
        wrote = list(files)
        if plots:
            from formation_gym.plot import plot_bench_boxes, plot_family_samples

            for fam in dict.fromkeys(r["family"] for r in self.rows):
                p = os.path.join(out, f"box_{fam}.png")
                plot_bench_boxes([r for r in self.rows if r["family"] == fam], p, title=fam)
                wrote.append(os.path.basename(p))
                if trajectories:
                    spec = self.config["family_specs"][self.config["families"].index(fam)]
                    p = os.path.join(out, f"trajectories_{fam}.png")
                    plot_family_samples(
                        Family.from_json(spec), [self.config["seed"] + e for e in range(trajectories)], p
                    )
                    wrote.append(os.path.basename(p))
        return wrote


def run(
    families: Iterable[Union[str, Family]],
    controllers: Iterable[ControllerLike] = CONTROLLERS,
    *,
    episodes: int = 100,
    seed: int = 0,
    workers: int = 0,
    backend: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> BenchResult:
    """Run every controller on ``episodes`` layouts of each family.

    Args:
        families: built-in family names, family file paths or ``Family`` objects.
        controllers: reference controller names and/or ``PolicyController`` objects.
        episodes: layouts per family; episode ``e`` uses seed ``seed + e``.
        workers: threads for the reference controllers (0: all cores); Python policies run in
            this process (local) or in Ray tasks.
        backend: ``"local"`` or ``"ray"`` (``ray.init(address=ray_address)`` unless Ray is
            already initialised).
        progress: show a progress bar with ETA.

    Returns:
        A ``BenchResult``; the same rows for any ``workers`` and either backend.

    Raises:
        ScenarioError: an unknown family or controller, an invalid family spec, or a family
            that cannot produce a layout within its ``max_draws``.
    """
    fams = [load_family(f) for f in families]
    ctrls = list(controllers)
    if not fams:
        raise ScenarioError("families: name at least one family")
    if not ctrls:
        raise ScenarioError("controllers: name at least one controller")
    if episodes < 1:
        raise ScenarioError(f"episodes: must be >= 1, got {episodes}")
    if backend not in ("local", "ray"):
        raise ScenarioError(f"backend: must be 'local' or 'ray', got {backend!r}")
    for c in ctrls:
        if isinstance(c, str):
            _check_reference(c)
    names = [_name(c) for c in ctrls]
    if len(set(names)) != len(names):
        raise ScenarioError(f"controllers: names must be unique, got {names}")
    fam_json = [f.to_json() for f in fams]
    # Fail fast on an impossible family, before any episode runs.
    for f in fams:
        f.sample(seed)

    order: list[tuple[int, int, int, ControllerLike]] = [
        (fi, e, seed + e, c) for fi in range(len(fams)) for e in range(episodes) for c in ctrls
    ]
    core_jobs = [(fi, e, s, c) for fi, e, s, c in order if isinstance(c, str)]
    py_jobs = [(fi, e, s, c) for fi, e, s, c in order if not isinstance(c, str)]
    bar = _bar(len(order), progress)
    t0 = time.perf_counter()
    try:
        if backend == "local":
            core_rows = _run_local(fams, core_jobs, workers, bar)
            py_rows = []
            for item in py_jobs:
                py_rows.append(_policy_episode(fams[item[0]], item[1], item[2], item[3]))
                bar.update(1)
        else:
            core_rows, py_rows = _run_ray(fam_json, core_jobs, py_jobs, ray_address, bar)
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    by_key = {(r["family"], r["episode"], r["controller"]): r for r in core_rows + py_rows}
    rows = [by_key[(fams[fi].name, e, _name(c))] for fi, e, _, c in order]
    config = {
        "families": [f.name for f in fams],
        "family_specs": fam_json,
        "controllers": names,
        "episodes": episodes,
        "seed": seed,
        "backend": backend,
        "workers": workers,
        "elapsed_s": round(elapsed, 1),
        "version": _core.__version__,
    }
    return BenchResult(rows=rows, config=config)


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, progress: bool):
    if not progress:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="bench", unit="episode", smoothing=0.05)


def _run_local(fams: list[Family], jobs: list, workers: int, bar) -> list[dict]:
    if not jobs:
        return []
    handle = _core.BenchRun(fams, [(f, e, s, c) for f, e, s, c in jobs], workers)
    seen = 0
    try:
        while not handle.finished:
            time.sleep(0.1)
            d = handle.done
            bar.update(d - seen)
            seen = d
    except KeyboardInterrupt:
        handle.cancel()
        raise
    bar.update(handle.done - seen)
    return handle.results()


def _run_ray(
    fam_json: list[str], core_jobs: list, py_jobs: list, address: str | None, bar
) -> tuple[list[dict], list[dict]]:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the ray backend needs ray: pip install 'formation-gym[ray]'") from e
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    core_task = ray.remote(num_cpus=1)(_core_chunk)
    py_task = ray.remote(num_cpus=1)(_policy_chunk)

    def chunks(items: list, k: int) -> list[list]:
        size = max(1, math.ceil(len(items) / k))
        return [items[i : i + size] for i in range(0, len(items), size)]

    pending = {}
    for ch in chunks(core_jobs, 4 * cpus):
        pending[core_task.remote(fam_json, [(f, e, s, c) for f, e, s, c in ch], 1)] = ("core", len(ch))
    for ch in chunks(py_jobs, 4 * cpus):
        pending[py_task.remote(fam_json, ch)] = ("py", len(ch))
    core_rows: list[dict] = []
    py_rows: list[dict] = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            kind, n = pending.pop(ref)
            (core_rows if kind == "core" else py_rows).extend(ray.get(ref))
            bar.update(n)
    return core_rows, py_rows
