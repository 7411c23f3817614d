"""A Gymnasium single-agent env: one centralised controller for all robots.

Action ``Box(-1, 1, (2N,))`` (agent i's velocity in slots 2i:2i+2, scaled by ``u_max``); the
observation is the global state (p, zeta, gamma, goal, obstacles); the reward is the sum of
the per-robot rewards of formation_v0. Registered as ``formation_gym/Formation-v0``.

Example:
    >>> import gymnasium as gym
    >>> import formation_gym
    >>> env = gym.make("formation_gym/Formation-v0", scenario="paper_fig1_v0", max_cycles=50)
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from formation_gym import spec as _spec
from formation_gym.envs.formation_v0 import raw_env
from formation_gym.errors import ActionError
from formation_gym.scenarios import ScenarioLike


class FormationSingleEnv(gym.Env):
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 30}

    def __init__(self, scenario: ScenarioLike = "paper_fig1_v0", render_mode: str | None = None, **options: Any):
        options.pop("controlled", None)
        self._par = raw_env(scenario, render_mode=render_mode, **options)
        self.render_mode = render_mode
        n = len(self._par.possible_agents)
        self._n = n
        self.action_space = _spec.box(self._par.spec["action"], shape=(2 * n,))
        self.observation_space = _spec.box(self._par.spec["state"])

    def _info(self, infos: dict) -> dict:
        k = self._par.possible_agents
        return {
            "reference_action": np.concatenate([infos[a]["reference_action"] for a in k]),
            "cost": max(infos[a]["cost"] for a in k),
            "clearance": min(infos[a]["clearance"] for a in k),
            "success": infos[k[0]]["success"],
            "collision": infos[k[0]]["collision"],
            "is_success": bool(infos[k[0]]["success"]),
            "shield_correction": max(infos[a]["shield_correction"] for a in k),
            "episode_return": sum(infos[a]["episode_return"] for a in k),
            "episode_length": infos[k[0]]["episode_length"],
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        _, infos = self._par.reset(seed=seed)
        return self._par.state(), self._info(infos)

    def step(self, action):
        a = np.asarray(action)
        if a.dtype.kind not in "biuf":
            raise ActionError(f"action: must be real numbers, got {a.dtype}")
        if a.shape != self.action_space.shape:
            raise ActionError(f"action: expected shape {self.action_space.shape}, got {a.shape}")
        a = a.astype(np.float64).reshape(self._n, 2)
        _, rewards, term, trunc, infos = self._par.step({ag: a[k] for k, ag in enumerate(self._par.agents)})
        ag = self._par.possible_agents[0]
        return self._par.state(), float(sum(rewards.values())), bool(term[ag]), bool(trunc[ag]), self._info(infos)

    def render(self):
        return self._par.render()

    def close(self):
        self._par.close()


def make_single(scenario: ScenarioLike = "paper_fig1_v0", **kwargs: Any) -> FormationSingleEnv:
    """The centralised single-agent env (not wrapped by ``gym.make``)."""
    return FormationSingleEnv(scenario, **kwargs)
