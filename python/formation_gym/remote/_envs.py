"""The remote faces: ``parallel_env`` (a PettingZoo ParallelEnv) and ``BatchEnv``, each the
in-process face over a world on a formation-server."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_gym import _core
from formation_gym import spec as _spec
from formation_gym.batch import _seeds, check_actions, env_index, mask_flags
from formation_gym.envs.formation_v0 import raw_env
from formation_gym.errors import ActionError, PreconditionError
from formation_gym.remote._connection import DEFAULT_TIMEOUT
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
        self.world.step(actions)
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
        timeout: float = DEFAULT_TIMEOUT,
        token: str | None = None,
        tls_ca: Any = None,
        infos: Sequence[str] | None = None,
        **options: Any,
    ):
        modes: Any = self.metadata["render_modes"]
        if render_mode is not None and render_mode not in modes:
            raise ValueError(f"render_mode: must be one of {modes} or None, got {render_mode!r}")
        self._address, self._timeout, self._token, self._tls_ca = address, timeout, token, tls_ca
        self._remote_args = (scenario, dict(options))
        self._infos_wanted = None if infos is None else list(infos)
        outputs = None if infos is None else [*_spec.OUTPUT_OF_STEP, *infos]
        world = RemoteWorld(
            address, scenario, dict(options), {}, timeout=timeout, token=token, tls_ca=tls_ca, outputs=outputs
        )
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
        # Only the fetched outputs' keys (all of them by default, as in process).
        self._info_plan = [p for p in _spec.info_plan(self.spec) if p[1] in world.outputs]
        self._stepped = False
        self._renderer = None
        self._fig = None
        self.max_cycles = self._core.max_cycles

    def _fetched(self, name: str) -> np.ndarray:
        if name not in self._out:
            raise PreconditionError(f"{name}: not fetched (pass infos=None, or a list with {name!r})")
        return self._out[name]

    def state(self) -> np.ndarray:
        return self._fetched("state")[0].copy()

    def positions(self) -> np.ndarray:
        """Positions of all robots, (N, 2) float64 (needs ``positions`` in ``infos``)."""
        return self._fetched("positions")[0].copy()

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
            "tls_ca": self._tls_ca,
            "infos": self._infos_wanted,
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
            tls_ca=st.get("tls_ca"),
            infos=st.get("infos"),
            **st["options"],
        )


def parallel_env(
    address: str,
    scenario: Any = "paper_fig1_v0",
    render_mode: str | None = None,
    *,
    timeout: float = DEFAULT_TIMEOUT,
    token: str | None = None,
    tls_ca: Any = None,
    infos: Sequence[str] | None = None,
    **options: Any,
) -> RemoteParallelEnv:
    """formation_v0 on the server at ``address`` (``"127.0.0.1:50051"``), with the options of the
    in-process ``formation_gym.parallel_env``. ``scenario`` is a name, JSON text, a dict, a
    ``Scenario``/``Family`` or a file (read here, on the client).

    ``timeout``: seconds to wait for the server when connecting and for each reply (default
    30; past it, ``RemoteError("DEADLINE_EXCEEDED")``). ``token``: the server's token.
    ``tls_ca``: for a TLS server, the PEM certificate(s) to trust (a file or its bytes).
    ``infos``: the outputs whose keys the info dicts hold (names of ``spec["outputs"]``, e.g.
    ``["success", "reward_terms"]``), or None (the default) for all of them, as in process;
    the others are not sent. ``state()`` needs ``state``, ``render()`` needs ``positions``."""
    return RemoteParallelEnv(
        address, scenario, render_mode, timeout=timeout, token=token, tls_ca=tls_ca, infos=infos, **options
    )


class BatchEnv:
    """The in-process ``formation_gym.BatchEnv`` on a formation-server: the same arrays, autoreset
    and ``reset(seed, mask)`` (actions are sent as float32).

    ``reset`` and ``step`` return views of buffers that the next call overwrites, as in process.

    Args:
        address: the server, ``"host:port"``.
        scenario, num_envs, num_threads, autoreset: as for the in-process ``BatchEnv``
            (``num_threads`` are the server's); so are the keyword options.
        infos: the outputs to fetch into ``infos`` (names of ``spec["outputs"]``), or None (the
            default) for all of them, as in process. ``obs``, ``reward``, ``terminated`` and
            ``truncated`` always come. A trainer that reads only ``success`` passes
            ``infos=["success"]``: each reply then carries 5 outputs instead of 19 (at N = 3,
            about 310 bytes per env instead of 770).
        timeout: seconds to wait for the server to answer, when connecting and for each reply
            (default 30); past it the call raises ``RemoteError("DEADLINE_EXCEEDED")``.
        token: the server's token, if it has one.
        tls_ca: for a TLS server, the PEM certificate(s) to trust (a file or its bytes).

    Example:
        >>> import numpy as np, formation_gym as fg
        >>> from formation_gym import remote
        >>> server = fg.serve(port=0)
        >>> env = remote.BatchEnv(f"127.0.0.1:{server.port}", "paper_fig1_v0", 64, infos=["success"])
        >>> obs, infos = env.reset(seed=0)
        >>> obs, rew, term, trunc, infos = env.step(np.zeros((64, 3, 2)))
        >>> obs.shape, sorted(infos)
        ((64, 3, 24), ['success'])
        >>> env.close(); server.stop(1.0)
    """

    def __init__(
        self,
        address: str,
        scenario: Any = "paper_fig1_v0",
        num_envs: int = 1,
        *,
        num_threads: int = 0,
        autoreset: str = "next_step",
        infos: Sequence[str] | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        token: str | None = None,
        tls_ca: Any = None,
        **options: Any,
    ):
        world = {"num_envs": int(num_envs), "num_threads": int(num_threads), "autoreset": autoreset}
        outputs = None if infos is None else [*_spec.OUTPUT_OF_STEP, *infos]
        self._world = RemoteWorld(
            address, scenario, dict(options), world, timeout=timeout, token=token, tls_ca=tls_ca, outputs=outputs
        )
        self.spec = self._world.spec
        self.num_envs = int(num_envs)
        self.agents = list(self.spec["agents"])
        self.obs_dim = self.spec["observation"]["shape"][0]
        self.state_dim = self.spec["state"]["shape"][0]
        self._out = self._world.outputs
        self._infos = {k: v for k, v in self._out.items() if k not in _spec.OUTPUT_OF_STEP}

    def reset(self, seed: int | Sequence[int] | None = None, mask: Sequence[bool] | np.ndarray | None = None):
        """As the in-process ``BatchEnv.reset``: an int seed gives env b seed + b."""
        self._world.reset(_seeds(seed, self.num_envs), mask_flags(mask, self.num_envs))
        return self._out["obs"], self._infos

    def step(self, actions: np.ndarray):
        """As the in-process ``BatchEnv.step``: ``actions`` (B, k, 2), clipped to [-1, 1]."""
        self._world.step(check_actions(actions, self.num_envs, self.agents, finite=True))
        o = self._out
        return o["obs"], o["reward"], o["terminated"], o["truncated"], self._infos

    @property
    def obs(self) -> np.ndarray:
        return self._out["obs"]

    @property
    def outputs(self) -> dict[str, np.ndarray]:
        return self._out

    def positions(self, b: int) -> np.ndarray:
        """Positions of env b's robots, (N, 2) float64, a copy (needs ``positions`` in ``infos``)."""
        b = env_index(b, self.num_envs)
        if "positions" not in self._out:
            raise PreconditionError("positions: not fetched (pass infos=None, or a list with 'positions')")
        return self._out["positions"][b].copy()

    def close(self) -> None:
        self._world.close()

    def __del__(self) -> None:
        world = getattr(self, "_world", None)
        if world is not None:
            world.close(leave=False)
