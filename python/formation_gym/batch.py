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
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from formation_gym import _core
from formation_gym.envs.formation_v0 import OBS_BOUND
from formation_gym.errors import ActionError
from formation_gym.scenarios import ScenarioLike, load_source

__all__ = ["BatchEnv", "FormationVectorEnv"]


def _seeds(seed, b: int):
    if seed is None:
        return None
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + i for i in range(b)]
    seeds = [int(s) for s in seed]
    if len(seeds) != b:
        raise ValueError(f"seed: expected an int or {b} seeds, got {len(seeds)}")
    return seeds


class BatchEnv:
    """B copies of the formation_v0 env, stepped in one call.

    Arrays (k = number of controlled robots, default all N):

    | name | shape, dtype |
    |---|---|
    | obs | (B, k, obs_dim) float32, the formation_v0 observation of each agent |
    | rewards, costs, clearance | (B, k) float64 |
    | terminated, truncated | (B,) bool |
    | infos["reference_action"] | (B, k, 2) float64, the paper's u in action units |
    | infos["state"] | (B, state_dim) float32, the global state |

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
        >>> obs.shape, rew.shape
        ((64, 3, 24), (64, 3))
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
        self.scenario = load_source(scenario)  # a Scenario, or a Family (a layout per env and reset)
        self._core = _core.BatchEnv(self.scenario, num_envs, options, num_threads, autoreset)
        self.num_envs = num_envs
        self.agents = [f"agent_{i}" for i in self._core.controlled]
        self.obs_dim = self._core.obs_dim
        self.state_dim = self._core.state_dim
        self.num_threads = self._core.num_threads
        self._infos = {
            "reference_action": self._core.reference_action,
            "cost": self._core.costs,
            "clearance": self._core.clearance,
            "state": self._core.state,
        }

    def reset(self, seed: int | Sequence[int] | None = None, mask: Sequence[bool] | np.ndarray | None = None):
        """Resets all envs, or those where ``mask`` is true. ``seed``: an int (env b gets
        seed + b), one seed per env, or None (each env's stream continues)."""
        m = None if mask is None else [bool(x) for x in np.asarray(mask).reshape(-1)]
        self._core.reset(_seeds(seed, self.num_envs), m)
        return self._core.obs, self._infos

    def step(self, actions: np.ndarray):
        """``actions`` (B, k, 2) in [-1, 1] (clipped); returns obs, rewards, terminated,
        truncated, infos."""
        a = np.ascontiguousarray(actions, dtype=np.float64)
        shape = (self.num_envs, len(self.agents), 2)
        if a.shape != shape:
            raise ActionError(f"actions: expected shape {shape}, got {a.shape}")
        self._core.step(a)
        c = self._core
        return c.obs, c.rewards, c.terminated, c.truncated, self._infos

    @property
    def obs(self) -> np.ndarray:
        """The current observations (B, k, obs_dim), a view."""
        return self._core.obs

    @property
    def bytes_per_env(self) -> int:
        return self._core.bytes_per_env

    def positions(self, b: int) -> np.ndarray:
        return self._core.positions(b)

    def scenario_of(self, b: int) -> _core.Scenario:
        """Env b's scenario (for a family, the layout drawn at its last reset)."""
        return self._core.scenario_of(b)


class FormationVectorEnv(gym.vector.VectorEnv):
    """Centralised control of all robots in B envs: action (B, 2N), observation the global
    state (B, state_dim), reward the sum over robots; the vector form of
    ``formation_gym/Formation-v0`` (its ``vector_entry_point``). Returned arrays are copies."""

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
        self.single_action_space = spaces.Box(-1.0, 1.0, (2 * n,), np.float32)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.single_observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self._b.state_dim,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.render_mode = None

    def _info(self, infos):
        return {
            "reference_action": infos["reference_action"].reshape(self.num_envs, -1).copy(),
            "cost": infos["cost"].max(axis=1),
            "clearance": infos["clearance"].min(axis=1),
        }

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        mask = None if options is None else options.get("reset_mask")
        _, infos = self._b.reset(seed=seed, mask=mask)
        return infos["state"].copy(), self._info(infos)

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, self._n, 2)
        _, rew, term, trunc, infos = self._b.step(a)
        return infos["state"].copy(), rew.sum(axis=1), term.copy(), trunc.copy(), self._info(infos)
