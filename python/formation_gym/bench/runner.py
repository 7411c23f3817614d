"""``bench.run``: the jobs of a run, run locally or on Ray, their rows streamed to the run's
journal as they finish, and put back in job order."""

from __future__ import annotations

import time
from collections.abc import Iterable

from formation_gym import _core
from formation_gym.bench.episodes import (
    CONTROLLERS,
    ControllerLike,
    Job,
    LocalRun,
    PolicyController,
    RayRun,
    check_reference,
    controller_name,
    controller_spec,
)
from formation_gym.bench.journal import JOURNAL, Journal
from formation_gym.bench.reports import BenchResult
from formation_gym.errors import LimitError, OptionsError, ScenarioError
from formation_gym.scenarios import Family, load_family

__all__ = ["run", "BenchInterrupted", "MAX_SEED"]

#: Largest layout seed (seeds are unsigned 64-bit integers).
MAX_SEED = 2**64 - 1
#: Most episodes per family a run may ask for (its job list is built up front).
MAX_EPISODES = 1_000_000


class BenchInterrupted(KeyboardInterrupt):
    """Ctrl-C during ``run``: the finished rows are saved (with ``out``); ``str()`` says how
    many and how to finish the run."""

    def __init__(self, done: int, total: int, out: str | None) -> None:
        self.done, self.total, self.out = done, total, out
        if out is None:
            msg = f"interrupted after {done} of {total} episodes (no out: nothing saved)"
        else:
            msg = f"interrupted: {done} of {total} episodes saved in {out}/{JOURNAL}; run again with --resume to finish"
        super().__init__(msg)


def _check_int(name: str, value: object, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise OptionsError(f"{name}: expected an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise OptionsError(f"{name}: must be {bound}, got {value}")
    return value


def run(
    families: Iterable[str | Family],
    controllers: Iterable[ControllerLike] = CONTROLLERS,
    *,
    episodes: int = 100,
    seed: int = 0,
    workers: int = 0,
    backend: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
    out: str | None = None,
    resume: bool = False,
) -> BenchResult:
    """Run every controller on ``episodes`` layouts of each family.

    Args:
        families: built-in family names, family file paths or ``Family`` objects.
        controllers: reference controller names and/or ``PolicyController`` objects.
        episodes: layouts per family; episode ``e`` uses seed ``seed + e``.
        seed: the first layout seed (>= 0).
        workers: threads for the reference controllers (0: all cores); Python policies run in
            this process (local) or in Ray tasks.
        backend: ``"local"`` or ``"ray"`` (``ray.init(address=ray_address)`` unless Ray is
            already initialised).
        progress: show a progress bar with ETA.
        out: a folder to stream the rows to as episodes finish (``journal.jsonl``, and
            ``rows.csv`` at checkpoints; see ``formation_gym.bench.journal``); checked writable
            before any episode runs. ``BenchResult.write(out)`` then writes the reports.
        resume: continue the run journaled in ``out`` (same families, controllers, episodes
            and seed): its finished episodes are not run again, and the rows are the same as
            an uninterrupted run's. Without a journal in ``out`` the run starts afresh.

    Returns:
        A ``BenchResult``; the same rows for any ``workers``, either backend, and resumed or not.

    Raises:
        ScenarioError: an unknown family, an invalid family spec, or a family that cannot
            produce a layout within its ``max_draws``.
        OptionsError: an unknown controller, a bad setting (episodes, seed, workers, backend,
            a policy's env options), or an ``out`` that holds another unfinished run.
        OSError: ``out`` cannot be written to.
        BenchInterrupted: Ctrl-C (a ``KeyboardInterrupt``); the rows finished so far are in ``out``.

    Example:
        >>> from formation_gym import bench
        >>> res = bench.run(["corridor_v0"], ["paper", "zero"], episodes=2, seed=7, progress=False)
        >>> [(r["controller"], r["episode"], r["seed"]) for r in res.rows]
        [('paper', 0, 7), ('zero', 0, 7), ('paper', 1, 8), ('zero', 1, 8)]
    """
    fams = [load_family(f) for f in families]
    ctrls = list(controllers)
    if not fams:
        raise ScenarioError("families: name at least one family")
    if not ctrls:
        raise OptionsError("controllers: name at least one controller")
    _check_int("episodes", episodes, 1)
    if episodes > MAX_EPISODES:
        raise LimitError(f"episodes: must be <= {MAX_EPISODES:,} per family, got {episodes:,}")
    _check_int("seed", seed, 0, MAX_SEED)
    if seed + episodes - 1 > MAX_SEED:
        raise OptionsError(f"seed: seed + episodes - 1 must be <= {MAX_SEED}, got {seed + episodes - 1}")
    _check_int("workers", workers, 0)
    if backend not in ("local", "ray"):
        raise OptionsError(f"backend: must be 'local' or 'ray', got {backend!r}")
    for c in ctrls:
        if isinstance(c, str):
            check_reference(c)
        elif not isinstance(c, PolicyController):
            raise OptionsError(f"controllers: expected a controller name or a PolicyController, got {c!r}")
    names = [controller_name(c) for c in ctrls]
    if len(set(names)) != len(names):
        raise OptionsError(f"controllers: names must be unique, got {names}")
    if resume and out is None:
        raise OptionsError("resume: needs out, the folder of the run to resume")
    fam_json = [f.to_json() for f in fams]
    # Fail fast, before any episode runs: an impossible family, a policy's bad env options.
    for f in fams:
        sc = f.sample(seed)[0]
        for c in ctrls:
            if isinstance(c, PolicyController):
                _core.Env(sc, c.env_options())

    jobs = [Job(fi, e, seed + e, c) for fi in range(len(fams)) for e in range(episodes) for c in ctrls]
    identity = {
        "families": [f.name for f in fams],
        "family_specs": fam_json,
        "controllers": [controller_spec(c) for c in ctrls],
        "episodes": episodes,
        "seed": seed,
        "version": _core.__version__,
    }
    journal = Journal(out, identity, len(jobs), resume=resume) if out is not None else None
    rows: dict[int, dict] = {}
    if journal is not None:
        keys = [(fams[j.family].name, j.episode, controller_name(j.controller)) for j in jobs]
        for i, r in journal.rows.items():
            if not 0 <= i < len(jobs) or (r.get("family"), r.get("episode"), r.get("controller")) != keys[i]:
                raise OptionsError(f"resume: {journal.path}: the row of job {i} is not this run's; remove the journal")
        rows.update(journal.rows)
    resumed = len(rows)
    todo = [(i, j) for i, j in enumerate(jobs) if i not in rows]

    bar = _bar(len(jobs), resumed, progress)
    t0 = time.perf_counter()

    def record(i: int, row: dict) -> None:
        rows[i] = row
        if journal is not None:
            journal.append(i, row)
        bar.update(1)

    pool: LocalRun | RayRun | None = None
    try:
        if todo:
            pool = LocalRun(fams, todo, workers) if backend == "local" else RayRun(fam_json, todo, ray_address)
            for i, row in pool.rows():
                record(i, row)
    except BaseException as e:
        # Keep what finished: the rows that came in while the pool stopped, then a checkpoint.
        if pool is not None:
            for i, row in pool.stop():
                record(i, row)
        if journal is not None:
            journal.close()
        if isinstance(e, KeyboardInterrupt) and not isinstance(e, BenchInterrupted):
            raise BenchInterrupted(len(rows), len(jobs), out) from None
        raise
    finally:
        bar.close()
    if journal is not None:
        journal.close()
    elapsed = time.perf_counter() - t0
    config = {
        **{k: v for k, v in identity.items() if k != "controllers"},
        "controllers": names,
        "backend": backend,
        "workers": workers,
        "resumed_episodes": resumed,
        "elapsed_s": round(elapsed, 1),
    }
    return BenchResult(rows=[rows[i] for i in range(len(jobs))], config=config)


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, initial: int, progress: bool):
    if not progress:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="bench", unit="episode", smoothing=0.05)
