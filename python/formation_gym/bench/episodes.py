"""Episodes of the bench: what runs (jobs, controllers) and where (the core's pool, Ray).

An episode is a job ``(family, episode, seed, controller)``. Reference controllers run in the
Rust core on a background thread pool (``_core.BenchRun``); a Python policy runs through the
core env (``PolicyController``) in this process or in Ray tasks. A row depends only on its job,
so the rows are the same for any number of workers and on either backend; the runners hand
rows over as they finish, with their job index, and the caller puts them back in job order.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import numpy as np

from formation_gym import _core
from formation_gym.errors import ActionError, OptionsError, SimulationError
from formation_gym.scenarios import Family

__all__ = ["CONTROLLERS", "PolicyController", "ControllerLike", "Job", "parse_controller"]

#: Reference controllers implemented in the core, in table order.
CONTROLLERS: tuple[str, ...] = tuple(_core.controller_names())

#: Seconds between checks of the core's pool for finished rows.
POLL_S = 0.05

#: Most jobs in one Ray task: small enough that rows reach the disk soon after they finish and
#: an interrupted run loses little, large enough that the task overhead (ms) does not matter.
RAY_CHUNK = 16


@dataclasses.dataclass(frozen=True)
class PolicyController:
    """A Python policy run through the core env (``formation_gym._core.Env``).

    The env has the family's observation layout whenever the family has a fixed shape (one
    robot count and graph size, as ``random_n4_v0``): it is the env a policy trained on that
    family saw, ``_core.Env(family, options)`` reset with the episode's seed, which draws
    exactly ``family.sample(seed)``. For a family whose shape varies (``random_sparse_v0``),
    each layout gets its own env. The episode runs the full horizon (no termination on success
    or collision), so its metrics mean the same as the reference controllers'.

    Args:
        name: the controller's name in the tables.
        policy: ``policy(obs) -> actions``, obs (N, obs_dim) float32 as in ``parallel_env``
            (agent order), actions (N, 2) in [-1, 1] (scaled by ``u_max``).
        shield: ``"none"``, ``"paper"`` or ``"cbf"`` (see ``parallel_env``).
        mode: ``"replace"``, ``"residual"`` (the action is added to the paper's law),
            ``"steer"`` (the action turns and scales the law's avoidance term), ``"saturate"``
            (it turns the term and sets the cap on its length) or ``"brace"`` (it stiffens the
            formation term and slows the group; the avoidance term capped).
        options: further env options (``u_max``, ``observation``, ...).

    Example:
        >>> import numpy as np
        >>> from formation_gym import bench
        >>> still = bench.PolicyController("still", lambda obs: np.zeros((obs.shape[0], 2)), shield="cbf")
        >>> res = bench.run(["random_n4_v0"], ["zero", still], episodes=1, progress=False)
        >>> [(r["controller"], r["path_length"]) for r in res.rows]
        [('zero', 0.0), ('still', 0.0)]
    """

    name: str
    policy: Callable[..., Any]
    shield: str = "none"
    mode: str = "replace"
    options: dict = dataclasses.field(default_factory=dict)

    def env_options(self) -> dict:
        """The env options of its episodes: ``options`` with the mode, the shield, metrics on
        and no early termination."""
        opts = dict(self.options)
        opts.update(
            mode=self.mode,
            shield=self.shield,
            record_metrics=True,
            terminate_on_success=False,
            terminate_on_collision=False,
        )
        return opts

    def spec(self) -> dict:
        """What identifies it in a run's journal (``resume`` checks it): its name and settings.
        The policy itself is not compared: resuming with a fixed bug in it is allowed."""
        return {"name": self.name, "shield": self.shield, "mode": self.mode, "options": self.options}


ControllerLike = str | PolicyController


class Job(NamedTuple):
    """One episode: the family's index, the episode number, its layout seed, the controller."""

    family: int
    episode: int
    seed: int
    controller: ControllerLike


def controller_name(c: ControllerLike) -> str:
    """The name of a controller in rows and tables."""
    return c if isinstance(c, str) else c.name


def controller_spec(c: ControllerLike) -> str | dict:
    """What identifies a controller in a run's journal."""
    return c if isinstance(c, str) else c.spec()


def check_reference(name: str, also: str = "") -> None:
    """Raises ``OptionsError`` unless ``name`` is a reference controller."""
    if name not in CONTROLLERS:
        raise OptionsError(f"controllers: unknown controller {name!r}; known: {', '.join(CONTROLLERS)}{also}")


PY_SPEC = "py:module:function[:shield[:mode]]"
POLICY_SPEC = "policy:DIR"


def parse_controller(spec: str) -> ControllerLike:
    """A controller from its command-line name: a reference controller, or
    ``py:module:function[:shield[:mode]]`` for a Python policy (shield ``none``, ``paper`` or
    ``cbf``, default ``none``; mode ``replace``, ``residual`` or ``steer``, default ``replace``), or
    ``policy:DIR`` for a checkpoint of ``formation-gym train`` (``checkpoint_controller``). The module
    is looked up on ``sys.path`` and in the current directory. Its name in the tables is the
    function's, with ``+shield`` and ``+mode`` when they are not the defaults.

    The shield and the mode are env options, checked by the core when the run starts.

    Raises:
        OptionsError: an unknown controller, a malformed spec, or a module or function that
            cannot be loaded (the message says why).

    Example:
        >>> from formation_gym import bench
        >>> bench.parse_controller("nominal_cbf")
        'nominal_cbf'
        >>> c = bench.parse_controller("py:numpy:zeros_like:cbf:residual")
        >>> c.name, c.shield, c.mode
        ('zeros_like+cbf+residual', 'cbf', 'residual')
    """
    if spec.startswith("policy:"):
        return checkpoint_controller(spec[len("policy:") :])
    if not spec.startswith("py:"):
        check_reference(spec, f", {PY_SPEC} or {POLICY_SPEC}")
        return spec
    parts = spec[3:].split(":")
    if not 2 <= len(parts) <= 4 or not all(parts):
        raise OptionsError(f"controllers: {spec!r} must look like {PY_SPEC}")
    module, function = parts[0], parts[1]
    shield = parts[2] if len(parts) > 2 else "none"
    mode = parts[3] if len(parts) > 3 else "replace"
    try:
        fn = getattr(_import_from_cwd(module), function)
    except Exception as e:  # an import runs arbitrary code: any failure is "cannot load"
        raise OptionsError(f"controllers: cannot load {spec!r}: {type(e).__name__}: {e}") from e
    if not callable(fn):
        raise OptionsError(f"controllers: cannot load {spec!r}: {module}.{function} is not callable")
    name = function + (f"+{shield}" if shield != "none" else "") + (f"+{mode}" if mode != "replace" else "")
    return PolicyController(name=name, policy=fn, shield=shield, mode=mode)


def checkpoint_controller(path: str) -> PolicyController:
    """The controller of a checkpoint folder written by ``formation-gym train`` (``policy:DIR``):
    its NumPy policy with the shield, mode and env options it was trained with. Its name in the
    tables is ``policy:`` and the folder's name (the run's, when DIR ends in ``checkpoint``).

    Raises:
        OptionsError: ``path`` is not a checkpoint folder.
    """
    from formation_gym.train import checkpoint

    if not path:
        raise OptionsError(f"controllers: {POLICY_SPEC} needs a folder")
    try:
        pol = checkpoint.load(path)
    except (OSError, ValueError, KeyError) as e:
        raise OptionsError(f"controllers: cannot load policy:{path}: {type(e).__name__}: {e}") from e
    opts = dict(pol.env_options)
    shield, mode = opts.pop("shield", "none"), opts.pop("mode", "replace")
    parts = os.path.normpath(os.path.abspath(path)).split(os.sep)
    label = parts[-2] if parts[-1] in ("checkpoint", "last") and len(parts) > 1 else parts[-1]
    return PolicyController(name=f"policy:{label}", policy=pol, shield=shield, mode=mode, options=opts)


def _import_from_cwd(module: str) -> Any:
    """``importlib.import_module``, with the current directory on the path as ``python -m``
    has it (a console script does not)."""
    cwd = os.getcwd()
    added = "" not in sys.path and cwd not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        return importlib.import_module(module)
    finally:
        if added:
            sys.path.remove(cwd)


# --- one episode of a Python policy ----------------------------------------------------------


def policy_env(family: Family, seed: int, ctrl: PolicyController) -> _core.Env:
    """The env of a policy's episode, reset on the layout of ``seed`` (see ``PolicyController``)."""
    opts = ctrl.env_options()
    try:
        env = _core.Env(family, opts)  # the family's observation layout
    except ValueError:
        # A family whose shape varies has no family-wide layout: the layout's own env. (A bad
        # option fails here too, with its own message.)
        env = _core.Env(family.sample(seed)[0], opts)
    env.reset(seed)
    return env


def policy_episode(family: Family, episode: int, seed: int, ctrl: PolicyController) -> dict:
    """The row of one episode of a Python policy.

    A diverged integration ends the episode as a failed one (its ``error`` says why), as for
    the reference controllers.

    Raises:
        ActionError: the policy raised, or returned actions that are not (N, 2) finite numbers.
    """
    env = policy_env(family, seed, ctrl)
    draws = family.sample(seed)[1]
    n = len(env.controlled)
    error = ""
    # A policy with ``wants_reference_action`` (a gated residual checkpoint) gets the paper's
    # command too: ``policy(obs, reference_action)``, (N, 2) in action units.
    wants_reference = bool(getattr(ctrl.policy, "wants_reference_action", False))
    while not (env.terminated or env.truncated):
        try:
            if wants_reference:
                a = ctrl.policy(env.observations(), env.reference_action())
            else:
                a = ctrl.policy(env.observations())
            a = np.asarray(a, dtype=np.float64).reshape(n, 2)
        except Exception as e:
            where = f"{family.name} episode {episode} (seed {seed}), step {env.cycles}"
            raise ActionError(f"controllers: policy {ctrl.name!r} failed on {where}: {type(e).__name__}: {e}") from e
        try:
            env.step(a)
        except SimulationError as e:
            error = str(e)
            break
    row = env.episode_row(family.name, ctrl.name, episode, seed, draws)
    if error:
        row.update(success=False, safe_success=False, time_to_converge=None, error=error)
    return row


# --- runners: rows as they finish -------------------------------------------------------------


class LocalRun:
    """Jobs in this process: reference controllers on the core's background pool, Python
    policies in this thread meanwhile.

    Args:
        families: the run's families (job ``family`` indexes them).
        items: (job index, job) pairs to run.
        workers: threads of the core's pool (0: all cores).
    """

    def __init__(self, families: list[Family], items: list[tuple[int, Job]], workers: int) -> None:
        self._families = families
        core = [(i, j) for i, j in items if isinstance(j.controller, str)]
        self._py = deque((i, j) for i, j in items if not isinstance(j.controller, str))
        self._index = [i for i, _ in core]
        self._handle = None
        if core:
            jobs = [(j.family, j.episode, j.seed, str(j.controller)) for _, j in core]
            self._handle = _core.BenchRun(families, jobs, workers)

    def _drain(self) -> list[tuple[int, dict]]:
        if self._handle is None:
            return []
        return [(self._index[k], row) for k, row in self._handle.poll()]

    def rows(self) -> Iterator[tuple[int, dict]]:
        """(job index, row) as episodes finish, until all have; raises the core's error, if any."""
        while True:
            yield from self._drain()
            if self._py:
                i, j = self._py.popleft()
                assert isinstance(j.controller, PolicyController)
                yield i, policy_episode(self._families[j.family], j.episode, j.seed, j.controller)
            elif self._handle is None:
                return
            elif self._handle.finished:
                yield from self._drain()
                self._handle.wait()
                return
            else:
                time.sleep(POLL_S)

    def stop(self) -> list[tuple[int, dict]]:
        """Stops the pool (episodes in flight are dropped); the rows finished meanwhile."""
        self._py.clear()
        if self._handle is None:
            return []
        self._handle.cancel()
        while not self._handle.finished:
            time.sleep(0.01)
        return self._drain()


def _core_chunk(family_json: list[str], jobs: list[tuple[int, int, int, str]]) -> list[dict]:
    fams = [Family.from_json(t) for t in family_json]
    return _core.BenchRun(fams, jobs, 1).results()


def _policy_chunk(family_json: list[str], jobs: list[Job]) -> list[dict]:
    fams = [Family.from_json(t) for t in family_json]
    return [policy_episode(fams[j.family], j.episode, j.seed, j.controller) for j in jobs]  # type: ignore[arg-type]


class RayRun:
    """Jobs in Ray tasks of at most ``RAY_CHUNK`` episodes (one CPU each).

    Args:
        family_json: the run's families as JSON text.
        items: (job index, job) pairs to run.
        address: ``ray.init(address=...)`` unless Ray is already initialised.
    """

    def __init__(self, family_json: list[str], items: list[tuple[int, Job]], address: str | None) -> None:
        try:
            import ray
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("the ray backend needs ray: pip install 'formation-gym[ray]'") from e
        self._ray = ray
        if not ray.is_initialized():
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        core_task = ray.remote(num_cpus=1)(_core_chunk)
        py_task = ray.remote(num_cpus=1)(_policy_chunk)
        self._pending: dict[Any, list[int]] = {}
        core = [(i, j) for i, j in items if isinstance(j.controller, str)]
        py = [(i, j) for i, j in items if not isinstance(j.controller, str)]
        for ch in _chunks(core, 4 * cpus):
            jobs = [(j.family, j.episode, j.seed, str(j.controller)) for _, j in ch]
            self._pending[core_task.remote(family_json, jobs)] = [i for i, _ in ch]
        for ch in _chunks(py, 4 * cpus):
            self._pending[py_task.remote(family_json, [j for _, j in ch])] = [i for i, _ in ch]

    def rows(self) -> Iterator[tuple[int, dict]]:
        """(job index, row) as Ray tasks finish, until all have."""
        while self._pending:
            ready, _ = self._ray.wait(list(self._pending), num_returns=1)
            for ref in ready:
                yield from zip(self._pending.pop(ref), self._ray.get(ref))

    def stop(self) -> list[tuple[int, dict]]:
        """Cancels the tasks still running; the rows of those that had finished."""
        refs = list(self._pending)
        if not refs:
            return []
        ready, rest = self._ray.wait(refs, num_returns=len(refs), timeout=0)
        for ref in rest:
            self._ray.cancel(ref)
        out: list[tuple[int, dict]] = []
        for ref in ready:
            out.extend(zip(self._pending.pop(ref), self._ray.get(ref)))
        self._pending.clear()
        return out


def _chunks(items: list, k: int) -> list[list]:
    size = max(1, min(RAY_CHUNK, math.ceil(len(items) / k)))
    return [items[i : i + size] for i in range(0, len(items), size)]
