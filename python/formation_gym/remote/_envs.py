"""The remote faces: ``parallel_env`` (a PettingZoo ParallelEnv) and ``BatchEnv``, each the
in-process face over a world on a formation-server."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_gym import _core
from formation_gym import spec as _spec
from formation_gym.batch import _seeds
from formation_gym.envs.formation_v0 import raw_env
from formation_gym.errors import ActionError, OptionsError, PreconditionError
from formation_gym.remote._world import RemoteWorld


class _RemoteCore:
    """What ``formation_v0.raw_env`` asks of ``_core.Env``, answered by a server world."""

    def __init__(self, world: RemoteWorld):
        self.world = world
        self.max_cycles = int(world.spec["max_cycles"])
        self.cycles = 0
        self._family = _is_family(world.scenario_json)

    def spec(self) -> dict[str, Any]:
        return self.world.spec

    def outputs(self) -> dict[str, np.ndarray]:
        return self.world.outputs

    def reset(self, seed: int | None) -> None:
        self.world.reset(seed)
        self.cycles = 0

    def step(self, actions: np.ndarray) -> None:
        if not np.all(np.isfinite(actions)):
            k, j = np.argwhere(~np.isfinite(actions))[0]
            raise ActionError(f"{self.world.spec['agents'][k]}: action must be finite, got {list(actions[k])}")
        self.world.step(np.clip(actions, -1.0, 1.0).astype(np.float32))
        self.cycles += 1

    @property
    def scenario(self) -> _core.Scenario:
        if self._family:
            raise PreconditionError("the layouts of a family world stay on the server")
        return _core.Scenario.from_json(self.world.scenario_json)


def _is_family(text: str) -> bool:
    import json

    try:
        return "family" in json.loads(text)
    except ValueError:
        return False


class RemoteParallelEnv(raw_env):
    """formation_v0 on a formation-server: the in-process ``parallel_env``'s API, spaces,
    observations, rewards, flags and infos, bit for bit (actions are sent as float32, the action
    space's dtype; float64 actions are rounded to it)."""

    def __init__(
        self,
        address: str,
        scenario: Any = "paper_fig1_v0",
        render_mode: str | None = None,
        *,
        timeout: float = 10.0,
        token: str | None = None,
        **options: Any,
    ):
        modes: Any = self.metadata["render_modes"]
        if render_mode is not None and render_mode not in modes:
            raise ValueError(f"render_mode: must be one of {modes} or None, got {render_mode!r}")
        self._address, self._timeout, self._token = address, timeout, token
        self._remote_args = (scenario, dict(options))
        world = RemoteWorld(address, scenario, dict(options), {}, timeout=timeout, token=token)
        self._world = world
        self._core = _RemoteCore(world)  # type: ignore[assignment]
        self._scenario = None  # type: ignore[assignment]
        self._options = dict(options)
        self.spec = world.spec
        self._out = world.outputs
        self.render_mode = render_mode
        self.possible_agents = list(self.spec["agents"])
        self.agents = []
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        self._obs_space = _spec.box(self.spec["observation"])
        self._act_space = _spec.box(self.spec["action"])
        self.state_space = _spec.box(self.spec["state"])
        self._info_plan = _spec.info_plan(self.spec)
        self._stepped = False
        self._renderer = None
        self._fig = None
        self.max_cycles = self._core.max_cycles

    def close(self) -> None:
        super().close()
        self._world.close()

    def __getstate__(self):
        scenario, options = self._remote_args
        return {
            "address": self._address,
            "scenario": scenario,
            "options": options,
            "render_mode": self.render_mode,
            "timeout": self._timeout,
            "token": self._token,
        }

    def __setstate__(self, st):
        # A copy is a new world on the same server (reset it before use, as a new env).
        RemoteParallelEnv.__init__(
            self,
            st["address"],
            st["scenario"],
            st["render_mode"],
            timeout=st["timeout"],
            token=st["token"],
            **st["options"],
        )


def parallel_env(
    address: str,
    scenario: Any = "paper_fig1_v0",
    render_mode: str | None = None,
    *,
    timeout: float = 10.0,
    token: str | None = None,
    **options: Any,
) -> RemoteParallelEnv:
    """formation_v0 on the server at ``address`` (``"127.0.0.1:50051"``), with the options of the
    in-process ``formation_gym.parallel_env``. ``scenario`` is a name, JSON text, a dict, a
    ``Scenario``/``Family`` or a file (read here, on the client)."""
    return RemoteParallelEnv(address, scenario, render_mode, timeout=timeout, token=token, **options)


class BatchEnv:
    """The in-process ``formation_gym.BatchEnv`` on a formation-server: the same arrays, autoreset
    and ``reset(seed, mask)`` (actions are sent as float32).

    ``reset`` and ``step`` return views of buffers that the next call overwrites, as in process.
    """

    def __init__(
        self,
        address: str,
        scenario: Any = "paper_fig1_v0",
        num_envs: int = 1,
        *,
        num_threads: int = 0,
        autoreset: str = "next_step",
        timeout: float = 10.0,
        token: str | None = None,
        **options: Any,
    ):
        world = {"num_envs": int(num_envs), "num_threads": int(num_threads), "autoreset": autoreset}
        self._world = RemoteWorld(address, scenario, dict(options), world, timeout=timeout, token=token)
        self.spec = self._world.spec
        self.num_envs = int(num_envs)
        self.agents = list(self.spec["agents"])
        self.obs_dim = self.spec["observation"]["shape"][0]
        self.state_dim = self.spec["state"]["shape"][0]
        self._out = self._world.outputs
        self._infos = {k: v for k, v in self._out.items() if k not in _spec.OUTPUT_OF_STEP}

    def reset(self, seed: int | Sequence[int] | None = None, mask: Sequence[bool] | np.ndarray | None = None):
        """As the in-process ``BatchEnv.reset``: an int seed gives env b seed + b."""
        m = None if mask is None else [bool(x) for x in np.asarray(mask).reshape(-1)]
        if m is not None and len(m) != self.num_envs:
            raise OptionsError(f"mask: expected {self.num_envs} flags, got {len(m)}")
        self._world.reset(_seeds(seed, self.num_envs), m)
        return self._out["obs"], self._infos

    def step(self, actions: np.ndarray):
        shape = (self.num_envs, len(self.agents), 2)
        a = np.asarray(actions)
        if a.shape != shape:
            raise ActionError(f"actions: expected shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            e, k, _ = np.argwhere(~np.isfinite(a))[0]
            raise ActionError(f"env {e}, {self.agents[k]}: action must be finite, got {list(a[e, k])}")
        self._world.step(np.clip(a, -1.0, 1.0).astype(np.float32))
        o = self._out
        return o["obs"], o["reward"], o["terminated"], o["truncated"], self._infos

    @property
    def obs(self) -> np.ndarray:
        return self._out["obs"]

    @property
    def outputs(self) -> dict[str, np.ndarray]:
        return self._out

    def positions(self, b: int) -> np.ndarray:
        if not 0 <= b < self.num_envs:
            raise OptionsError(f"b: env {b} does not exist ({self.num_envs} envs)")
        return self._out["positions"][b].copy()

    def close(self) -> None:
        self._world.close()

    def __del__(self) -> None:
        world = getattr(self, "_world", None)
        if world is not None:
            world.close()
