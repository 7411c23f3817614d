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
from gymnasium import spaces

from formation_gym.envs.formation_v0 import OBS_BOUND, raw_env
from formation_gym.scenarios import ScenarioLike


class FormationSingleEnv(gym.Env):
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 30}

    def __init__(self, scenario: ScenarioLike = "paper_fig1_v0", render_mode: str | None = None, **options: Any):
        options.pop("controlled", None)
        self._par = raw_env(scenario, render_mode=render_mode, **options)
        self.render_mode = render_mode
        n = len(self._par.possible_agents)
        self._n = n
        self.action_space = spaces.Box(-1.0, 1.0, (2 * n,), np.float32)
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self._par._core.state_dim,), np.float32)

    def _info(self, infos: dict) -> dict:
        k = self._par.possible_agents
        return {
            "reference_action": np.concatenate([infos[a]["reference_action"] for a in k]),
            "cost": max(infos[a]["cost"] for a in k),
            "clearance": min(infos[a]["clearance"] for a in k),
            "success": infos[k[0]]["success"],
            "collision": infos[k[0]]["collision"],
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        _, infos = self._par.reset(seed=seed)
        return self._par.state(), self._info(infos)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(self._n, 2)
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
