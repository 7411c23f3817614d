"""formation_v0: robots in formation among circular obstacles (PettingZoo parallel API).

N single-integrator robots in the plane (eq. (1) of Chan, Jayawardhana & Scherpen, MTNS 2018)
must reach a formation with its centroid at the goal without entering the obstacles. The robots
named in ``controlled`` (default: all) are the PettingZoo agents, whose velocity u_i comes from
the policy; every other robot follows the paper's law u = u_f + u_g + zeta (eq. (2)) inside the
Rust core. The controller states zeta (eq. (10)) and gamma (eq. (6)) evolve every step in every
mode, so the paper's action is always defined and reported as ``infos[agent]["reference_action"]``.

The spec is the core's (``env.spec``): the docs' Environments page lists what it holds, each
table generated from the core, so this docstring keeps no copy of them:

- **Action space**: ``Box(-1, 1, (2,), float32)`` per agent; actions outside the box are
  clipped, NaN or infinite ones raise ``ActionError`` naming the agent. The ``mode`` option
  (``replace``, ``residual``, ``steer``, ``saturate``, ``brace``) says how an action becomes u_i, the
  ``shield`` option (``paper``, ``cbf``) what filters it.
- **Observation space**: ``Box(-1e4, 1e4, (obs_dim,), float32)``, the same layout for every
  agent, in the named blocks of ``env.spec["obs_blocks"]``; ``state()`` / ``state_space`` give
  the global state for centralised critics.
- **Rewards**: per agent, the sum of the weighted terms of the scenario's ``reward`` section,
  each also in ``infos[agent]["reward/<term>"]``; every other output of the step (cost,
  clearance, the reference action, shield corrections, flags, episode statistics) is in the
  agent's info.
- **Episode end**: termination on a collision (``terminate_on_collision``) or on success
  (``success_tol``), truncation after ``max_cycles`` steps (default t_final / dt); every agent
  then leaves ``env.agents``. The start is the scenario's, jittered by ``reset_noise``.
- **Arguments**: ``parallel_env(scenario="paper_fig1_v0", render_mode=None, **options)``; the
  options, their defaults and accepted values are the core's ``EnvOptions`` (unknown options
  are errors). ``scenario`` may be a family with a fixed number of robots and obstacles (such
  as ``"random_n4_v0"``): each reset then draws a new layout, ``reset(seed=s)`` the layout
  ``family.sample(s)``, and ``env.scenario`` is the current one.

Example:

>>> import numpy as np
>>> from formation_gym.envs import formation_v0
>>> env = formation_v0.parallel_env("paper_fig2_v0", controlled=[0], shield="cbf")
>>> obs, infos = env.reset(seed=0)
>>> while env.agents:
...     actions = {a: env.action_space(a).sample() for a in env.agents}
...     obs, rewards, terminations, truncations, infos = env.step(actions)
>>> env.close()
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from formation_gym import _core
from formation_gym import spec as _spec
from formation_gym.errors import ActionError, OptionsError, PreconditionError
from formation_gym.scenarios import ScenarioLike, load_source, plain

REWARD_TERMS = tuple(_core.Env.reward_term_names())

__all__ = ["raw_env", "parallel_env", "env"]


class raw_env(ParallelEnv):
    """The formation_v0 parallel env; see the module docstring."""

    metadata = {
        "name": "formation_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 30,
        "is_parallelizable": True,
    }

    def __init__(self, scenario: ScenarioLike = "paper_fig1_v0", render_mode: str | None = None, **options: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise OptionsError(
                f"render_mode: must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        self._scenario = load_source(scenario)  # a Scenario, or a Family (new layout per reset)
        self._options = plain(dict(options))
        self._core = _core.Env(self._scenario, self._options)
        #: The core's spec: agents, observation blocks, array specs, reward terms, outputs.
        self.spec = self._core.spec()
        self._out = self._core.outputs()  # views of the core's buffers, (1, ...) each
        self.render_mode = render_mode
        self.possible_agents = list(self.spec["agents"])
        self.agents: list[str] = []
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        self._obs_space = _spec.box(self.spec["observation"])
        self._act_space = _spec.box(self.spec["action"])
        self.state_space = _spec.box(self.spec["state"])
        # (info key, output name, per agent, column or None): what every agent's info holds.
        self._info_plan = _spec.info_plan(self.spec)
        self._stepped = False
        self._renderer = None
        self._fig = None
        # Informational (pettingzoo's tests assign it); the horizon is the max_cycles option.
        self.max_cycles = self._core.max_cycles

    # -- spaces ---------------------------------------------------------------------------
    @functools.lru_cache(maxsize=None)  # noqa: B019 (one env, a few agents: the cache is tiny)
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    @functools.lru_cache(maxsize=None)  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    # -- API ------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        self._core.reset(seed)
        self._stepped = False
        self.agents = self.possible_agents[:]
        if isinstance(self._scenario, _core.Family):
            self._renderer = None  # a new layout: rebuild the static layer
        elif self._renderer is not None:
            self._renderer.reset()
        obs = self._out["obs"][0]
        return {a: obs[k].copy() for k, a in enumerate(self.agents)}, self._infos()

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise PreconditionError("the episode has ended: call reset()")
        if not isinstance(actions, Mapping):
            raise ActionError(f"actions: must be a dict of agent name -> action, got {type(actions).__name__}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ActionError(f"{missing[0]}: no action given (every live agent needs one)")
        extra = [a for a in actions if a not in self._index]
        if extra:
            raise ActionError(f"{extra[0]!r}: not an agent of this env (agents: {', '.join(self.agents)})")
        arr = np.empty((len(self.agents), 2), np.float64)
        for k, a in enumerate(self.agents):
            arr[k] = _action(a, actions[a], (2,))
        self._core.step(arr)
        self._stepped = True
        out = self._out
        obs, rew = out["obs"][0], out["reward"][0]
        term, trunc = bool(out["terminated"][0]), bool(out["truncated"][0])
        agents = self.agents
        observations = {a: obs[k].copy() for k, a in enumerate(agents)}
        rewards = {a: float(rew[k]) for k, a in enumerate(agents)}
        terminations = {a: term for a in agents}
        truncations = {a: trunc for a in agents}
        infos = self._infos()
        if term or trunc:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _infos(self) -> dict[str, dict]:
        # One pass over the core's buffers: each output converted once (tolist gives the Python
        # bool / int / float that .item() would; a vector output is copied once and handed out
        # by rows), then transposed into the agents' dicts in the plan's key order.
        plan = self._info_plan
        if getattr(self, "_reads_of", None) is not plan:
            # How to read the plan, derived once per plan (a subclass may set its own plan).
            self._info_keys = [key for key, *_ in plan]
            self._info_cols = _info_reads(self._out, plan)
            self._reads_of = plan
        k = len(self.possible_agents)
        cols: list[Any] = []
        for x, kind, columns in self._info_cols:
            if kind == "env":
                cols.append((x.item(),) * k)
            elif kind == "terms":
                rows = x.tolist()
                cols.extend([r[j] for r in rows] for j in columns)
            elif kind == "scalar":
                cols.append(x.tolist())
            else:
                cols.append(list(x.copy()))
        keys = self._info_keys
        return {a: dict(zip(keys, vals)) for a, vals in zip(self.possible_agents, zip(*cols))}

    def state(self) -> np.ndarray:
        return self._out["state"][0].copy()

    @property
    def scenario(self) -> _core.Scenario:
        """The scenario being run (for a family, the layout drawn at the last reset)."""
        return self._core.scenario

    def positions(self) -> np.ndarray:
        """Positions of all robots, (N, 2) float64."""
        return self._out["positions"][0].copy()

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            from formation_gym.render import Renderer

            sc = self._core.scenario.to_dict()
            self._renderer = Renderer(sc, np.array([a["position"] for a in sc["agents"]], float))
        frame = self._renderer.frame(self.positions())
        if self.render_mode == "rgb_array":
            return frame
        from formation_gym.plot import _pyplot

        plt = _pyplot()
        if self._fig is None:
            self._fig, ax = plt.subplots()
            ax.axis("off")
            self._img = ax.imshow(frame)
        else:
            self._img.set_data(frame)
        self._fig.canvas.draw_idle()
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self):
        if self._fig is not None:
            from formation_gym.plot import _pyplot

            _pyplot().close(self._fig)
            self._fig = None

    # Copies rebuild from the scenario and the options. The episode state is not carried, so
    # a copy mid-episode is refused instead of silently returning an env that was never reset.
    def __getstate__(self):
        if self.agents and self._stepped:
            raise PreconditionError(
                f"cannot copy or pickle formation_v0 mid-episode (step {self._core.cycles}): the episode state is "
                "not carried; copy the env before reset() or after its episode has ended"
            )
        kind = "family" if isinstance(self._scenario, _core.Family) else "scenario"
        return {
            "scenario": self._scenario.to_json(),
            "kind": kind,
            "options": self._options,
            "render_mode": self.render_mode,
        }

    def __setstate__(self, st):
        cls = _core.Family if st.get("kind") == "family" else _core.Scenario
        self.__init__(cls.from_json(st["scenario"]), st["render_mode"], **st["options"])


def _info_reads(out: dict[str, np.ndarray], plan: list) -> list[tuple[np.ndarray, str, list[int]]]:
    """How ``_infos`` reads the plan from the (1, ...) buffers: (view without the batch axis,
    kind, columns), kind ``env`` (a per-env scalar), ``terms`` (consecutive columns of one
    per-agent buffer, read in one conversion), ``scalar`` (one value per agent) or ``vector``
    (an array per agent). The views stay valid: the core overwrites its buffers in place."""
    reads: list[tuple[np.ndarray, str, list[int]]] = []
    last = None
    for _, name, per_agent, j in plan:
        x = out[name][0]
        if j is not None:
            if last == name:
                reads[-1][2].append(j)
            else:
                reads.append((x, "terms", [j]))
        elif not per_agent:
            reads.append((out[name][:1], "env", []))  # [0] of a 1-d buffer would be a copy
        else:
            reads.append((x, "scalar" if x.ndim == 1 else "vector", []))
        last = name
    return reads


def _action(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float64 array of ``shape``, or an ActionError naming ``name``."""
    v = np.asarray(value)
    if v.dtype.kind not in "biuf":
        raise ActionError(f"{name}: action must be real numbers, got {v.dtype} ({value!r:.60})")
    if v.shape != shape:
        raise ActionError(f"{name}: action must have shape {shape}, got {v.shape}")
    return v.astype(np.float64, copy=False)


def parallel_env(scenario: ScenarioLike = "paper_fig1_v0", render_mode: str | None = None, **options: Any) -> raw_env:
    """The parallel env (see the module docstring)."""
    return raw_env(scenario, render_mode=render_mode, **options)


def env(scenario: ScenarioLike = "paper_fig1_v0", render_mode: str | None = None, **options: Any):
    """The AEC form of the parallel env (``parallel_to_aec``)."""
    return parallel_to_aec(parallel_env(scenario, render_mode=render_mode, **options))
