"""Batched stepping: ``BatchEnv`` (array API for multi-agent trainers) and ``FormationVectorEnv``
(a ``gymnasium.vector.VectorEnv`` for centralised control).

The B envs are stepped in parallel inside the Rust core, without the GIL, by a rayon pool of
``num_threads`` threads (0 = all cores; 1 works). Results do not depend on the thread count.

Autoreset is Gymnasium's NEXT_STEP: the step that ends an env's episode returns its final
outputs; the next ``step`` resets that env (its actions are ignored) and returns the reset
observation, reward 0 and both flags false. ``reset(mask=...)`` resets a subset.
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector.utils import batch_space

from formation_gym import _core
from formation_gym import spec as _spec
from formation_gym.errors import ActionError, OptionsError, PreconditionError
from formation_gym.scenarios import ScenarioLike, load_source, plain

__all__ = ["BatchEnv", "FormationVectorEnv"]

_SEED_END = 2**64


def _is_int(x: Any) -> bool:
    """An integer (Python or NumPy, 0-d arrays included), not a bool."""
    if isinstance(x, np.ndarray):
        return x.ndim == 0 and x.dtype.kind in "iu"
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _seeds(seed, b: int):
    if seed is None:
        return None
    if _is_int(seed):
        s = int(seed)
        if not s >= 0 or s + b > _SEED_END:
            raise OptionsError(f"seed: env b gets seed + b, so seed must be an integer in [0, 2**64 - {b}], got {s}")
        return [s + i for i in range(b)]
    if isinstance(seed, (str, bytes)) or not hasattr(seed, "__len__") or not all(_is_int(x) for x in seed):
        raise OptionsError(f"seed: must be an integer, {b} integers or None, got {seed!r:.60}")
    seeds = [int(x) for x in seed]
    if len(seeds) != b:
        raise OptionsError(f"seed: expected an integer or {b} seeds, got {len(seeds)}")
    return seeds


def _rust_float(x: float) -> str:
    """A non-finite float as the core writes it (``NaN``, ``inf``, ``-inf``)."""
    return "NaN" if x != x else ("inf" if x > 0 else "-inf")


def check_actions(actions: Any, num_envs: int, agents: Sequence[str], *, finite: bool = False) -> np.ndarray:
    """``actions`` as an array of shape (num_envs, k, 2), or ``ActionError`` naming what is
    wrong: not real numbers, the shape, and (``finite``: for a client that must check before
    sending what the core checks in process) a non-finite value, in the core's words.

    Shared by the in-process and the remote ``BatchEnv``, so both refuse the same input alike.
    """
    shape = (num_envs, len(agents), 2)
    a = np.asarray(actions)
    if a.dtype.kind not in "biuf":
        raise ActionError(f"actions: must be real numbers, got {a.dtype}")
    if a.shape != shape:
        raise ActionError(f"actions: expected shape {shape}, got {a.shape}")
    if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
        e, k, j = np.argwhere(~np.isfinite(a))[0]
        raise ActionError(f"env {e}, {agents[k]}: action must be finite, got {_rust_float(float(a[e, k, j]))}")
    return a


def mask_flags(mask: Any, num_envs: int) -> list[bool] | None:
    """A reset ``mask`` as ``num_envs`` flags (None: every env), or ``OptionsError``."""
    if mask is None:
        return None
    m = [bool(x) for x in np.asarray(mask).reshape(-1)]
    if len(m) != num_envs:
        raise OptionsError(f"mask: expected {num_envs} flags, got {len(m)}")
    return m


def env_index(b: Any, num_envs: int) -> int:
    """``b`` as an env index of a batch of ``num_envs``, or ``OptionsError`` naming it."""
    if not _is_int(b):
        raise OptionsError(f"b: must be an integer env index, got {b!r:.60}")
    if not 0 <= int(b) < num_envs:
        raise OptionsError(f"b: env {int(b)} does not exist ({num_envs} envs)")
    return int(b)


class BatchEnv:
    """B copies of the formation_v0 env, stepped in one call.

    ``reset`` and ``step`` return ``obs`` (B, k, obs_dim) float32, and ``step`` also
    ``rewards`` (B, k), ``terminated`` and ``truncated`` (B,); every other output of the core's
    schema is in ``infos`` under its name, with a leading B axis: ``reward_terms``, ``cost``,
    ``clearance``, ``reference_action``, ``cbf_feasible``, ``shield_correction``, ``success``,
    ``collision``, ``state``, ``positions`` and the ``episode_*`` statistics (set on the step
    that ends an episode). ``env.spec`` lists them with shapes, dtypes and meaning.

    Zero-copy: these are NumPy views of buffers that the core overwrites on every ``reset`` and
    ``step``; copy what you keep across steps.

    Args:
        scenario: as for ``parallel_env``.
        num_envs: B.
        num_threads: rayon threads (0 = all cores).
        autoreset: ``"next_step"`` (default) or ``"disabled"``.
        **options: the formation_v0 options (``controlled``, ``mode``, ``shield``, ...).

    Example:
        >>> import numpy as np, formation_gym as fg
        >>> env = fg.BatchEnv("paper_fig1_v0", num_envs=64, max_cycles=100)
        >>> obs, infos = env.reset(seed=0)
        >>> obs, rew, term, trunc, infos = env.step(np.zeros((64, 3, 2)))
        >>> obs.shape, rew.shape, infos["success"].shape
        ((64, 3, 24), (64, 3), (64,))
    """

    def __init__(
        self,
        scenario: ScenarioLike = "paper_fig1_v0",
        num_envs: int = 1,
        *,
        num_threads: int = 0,
        autoreset: str = "next_step",
        **options: Any,
    ):
        if not isinstance(autoreset, str):
            raise OptionsError(f"autoreset: must be 'next_step' or 'disabled', got {autoreset!r}")
        self.scenario = load_source(scenario)  # a Scenario, or a Family (a layout per env and reset)
        self._attach(_core.BatchEnv(self.scenario, num_envs, plain(options), num_threads, autoreset), num_envs)

    #: Whether ``step`` checks actions for non-finite values itself (a remote core, whose
    #: server would name them in its own words), rather than leaving it to the core.
    _check_finite = False

    def _attach(self, core: Any, num_envs: int) -> None:
        """Takes ``core`` (``_core.BatchEnv``, or a remote core with the same methods) as this
        env's: its spec, its output buffers."""
        self._core = core
        #: The core's spec of one env (agents, observation blocks, array specs, outputs).
        self.spec = core.spec()
        self.num_envs = int(num_envs)
        self.agents = list(self.spec["agents"])
        self.obs_dim = self.spec["observation"]["shape"][0]
        self.state_dim = self.spec["state"]["shape"][0]
        self.num_threads = core.num_threads
        self._out = core.outputs()
        self._infos = {k: v for k, v in self._out.items() if k not in _spec.OUTPUT_OF_STEP}

    def reset(self, seed: int | Sequence[int] | None = None, mask: Sequence[bool] | np.ndarray | None = None):
        """Resets all envs, or those where ``mask`` is true. ``seed``: an int (env b gets
        seed + b), one seed per env, or None (each env's stream continues)."""
        self._core.reset(_seeds(seed, self.num_envs), mask_flags(mask, self.num_envs))
        return self._out["obs"], self._infos

    def _actions(self, actions: Any) -> np.ndarray:
        a = check_actions(actions, self.num_envs, self.agents, finite=self._check_finite)
        return np.ascontiguousarray(a, dtype=np.float64)

    def _result(self):
        o = self._out
        return o["obs"], o["reward"], o["terminated"], o["truncated"], self._infos

    def step(self, actions: np.ndarray):
        """``actions`` (B, k, 2) in [-1, 1] (clipped); returns obs, rewards, terminated,
        truncated, infos."""
        self._core.step(self._actions(actions))
        return self._result()

    def step_async(self, actions: np.ndarray) -> None:
        """Starts ``step(actions)`` and returns at once: the step runs on the core's threads (or,
        for a remote env, on the servers) while Python goes on, e.g. with the policy's next
        forward pass. ``step_wait()`` then returns what ``step`` would have, bit for bit.

        Between the two calls the output arrays (``obs``, ``infos``, ...) still hold the previous
        call's outputs, untouched; ``step_wait`` overwrites them in place, as ``step`` does. A
        second ``step_async``, a ``step`` or a ``reset`` before ``step_wait`` is a
        ``PreconditionError``, and so is ``step_wait`` with no step in flight. Bad actions are
        refused here, before anything starts."""
        self._core.step_async(self._actions(actions))

    def step_wait(self):
        """Waits for the step started by ``step_async``; returns obs, rewards, terminated,
        truncated, infos, as ``step``."""
        self._core.step_wait()
        return self._result()

    @property
    def in_flight(self) -> bool:
        """Whether a step started by ``step_async`` awaits its ``step_wait``."""
        return bool(self._core.in_flight)

    def close(self) -> None:
        """Nothing to release in process (the core's threads go with the env); a remote
        ``BatchEnv`` closes its connections here, so that code written for one runs on both."""

    @property
    def obs(self) -> np.ndarray:
        """The current observations (B, k, obs_dim), a view."""
        return self._out["obs"]

    @property
    def outputs(self) -> dict[str, np.ndarray]:
        """Every output by name, (B, ...) views."""
        return self._out

    @property
    def bytes_per_env(self) -> int:
        return self._core.bytes_per_env

    def _env_index(self, b: Any) -> int:
        return env_index(b, self.num_envs)

    def positions(self, b: int) -> np.ndarray:
        """Positions of env b's robots, (N, 2) float64, a copy."""
        b = self._env_index(b)
        if "positions" not in self._out:
            raise PreconditionError("positions: not fetched (pass infos=None, or a list with 'positions')")
        return self._out["positions"][b].copy()

    def scenario_of(self, b: int) -> _core.Scenario:
        """Env b's scenario (for a family, the layout drawn at its last reset)."""
        return self._core.scenario_of(self._env_index(b))


class FormationVectorEnv(gym.vector.VectorEnv):
    """Centralised control of all robots in B envs: action (B, 2N), observation the global
    state (B, state_dim), reward the sum over robots; the vector form of
    ``formation_gym/Formation-v0`` (its ``vector_entry_point``). Infos hold every output of the
    schema but the observation (B, ...), and ``is_success``; returned arrays are copies."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self, num_envs: int = 1, scenario: ScenarioLike = "paper_fig1_v0", *, num_threads: int = 0, **options: Any
    ):
        options.pop("controlled", None)
        options.pop("render_mode", None)
        self._b = BatchEnv(scenario, num_envs, num_threads=num_threads, **options)
        self.num_envs = num_envs
        n = len(self._b.agents)
        self._n = n
        spec = self._b.spec
        self.single_action_space = _spec.box(spec["action"], shape=(2 * n,))
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.single_observation_space = _spec.box(spec["state"])
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.render_mode = None

    def _info(self, infos):
        info = {k: v.copy() for k, v in infos.items() if k != "state"}
        info["reference_action"] = info["reference_action"].reshape(self.num_envs, -1)
        info["is_success"] = info["success"].copy()
        return info

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        mask = None if options is None else options.get("reset_mask")
        _, infos = self._b.reset(seed=seed, mask=mask)
        return infos["state"].copy(), self._info(infos)

    def step(self, actions):
        a = np.asarray(actions)
        if a.shape != self.action_space.shape:
            raise ActionError(f"actions: expected shape {self.action_space.shape}, got {a.shape}")
        _, rew, term, trunc, infos = self._b.step(a.reshape(self.num_envs, self._n, 2))
        return infos["state"].copy(), rew.sum(axis=1), term.copy(), trunc.copy(), self._info(infos)
