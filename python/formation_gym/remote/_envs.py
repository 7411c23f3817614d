"""The remote faces: ``parallel_env`` (a PettingZoo ParallelEnv) and ``BatchEnv``, each the
in-process face over a core whose worlds are on formation-servers: ``_core.RemoteCore``, the
Rust dm_env_rpc client compiled into the extension (``client="rust"``, the default), or
:class:`~formation_gym.remote._world.GrpcioCore`, dm_env_rpc's own grpcio client
(``client="grpcio"``). Both give the same bits."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_gym import _core
from formation_gym import batch as _batch
from formation_gym import spec as _spec
from formation_gym.envs.formation_v0 import raw_env
from formation_gym.errors import ActionError, OptionsError, PreconditionError
from formation_gym.remote._connection import DEFAULT_TIMEOUT
from formation_gym.remote._world import GrpcioCore, scenario_text
from formation_gym.scenarios import plain

#: The clients: the Rust one in the extension, and dm_env_rpc's grpcio one.
CLIENTS = ("rust", "grpcio")


def _addresses(address: str | Sequence[str]) -> list[str]:
    if isinstance(address, str):
        out = [a.strip() for a in address.split(",") if a.strip()]
    else:
        out = [str(a) for a in address]
    if not out:
        raise OptionsError(f"address: expected 'host:port' or a list of them, got {address!r}")
    return out


def remote_core(
    address: str | Sequence[str],
    scenario: Any,
    options: dict[str, Any],
    *,
    num_envs: int | None = None,
    num_threads: int = 0,
    autoreset: str | None = None,
    outputs: Sequence[str] | None = None,
    timeout: float = DEFAULT_TIMEOUT,
    token: str | None = None,
    tls_ca: Any = None,
    client: str = "rust",
) -> Any:
    """A core whose worlds are on the servers at ``address`` (one, or a list or a comma-separated
    string of several, which share the ``num_envs`` envs in contiguous slices)."""
    if client not in CLIENTS:
        raise OptionsError(f"client: must be one of {CLIENTS}, got {client!r}")
    if not (isinstance(timeout, (int, float)) and timeout > 0):
        raise ValueError(f"timeout: must be a number of seconds > 0, got {timeout!r}")
    addresses = _addresses(address)
    settings: dict[str, Any] = {"scenario": scenario_text(scenario), **plain(options)}
    if num_envs is not None:
        settings.update(num_envs=int(num_envs), num_threads=int(num_threads), autoreset=autoreset)
    settings = {k: v for k, v in settings.items() if v is not None}
    wanted = None if outputs is None else list(outputs)
    if client == "grpcio":
        return GrpcioCore(addresses, settings, num_envs, wanted, num_threads, timeout, token, tls_ca)
    if tls_ca is not None and not isinstance(tls_ca, bytes):
        with open(os.fspath(tls_ca), "rb") as f:
            tls_ca = f.read()
    return _core.RemoteCore(addresses, settings, num_envs, wanted, int(num_threads), float(timeout), token, tls_ca)


class _RemoteCore:
    """What ``formation_v0.raw_env`` asks of ``_core.Env``, answered by a remote core of one env."""

    def __init__(self, core: Any):
        self.core = core
        self.spec_ = core.spec()
        self.max_cycles = int(self.spec_["max_cycles"])
        self.cycles = 0
        self._family = _is_family(core.scenario_json)

    def spec(self) -> dict[str, Any]:
        return self.spec_

    def outputs(self) -> dict[str, np.ndarray]:
        return self.core.outputs()

    def reset(self, seed: int | None) -> None:
        self.core.reset(None if seed is None else [int(seed)], None)
        self.cycles = 0

    def step(self, actions: np.ndarray) -> None:
        if not np.all(np.isfinite(actions)):
            k, j = np.argwhere(~np.isfinite(actions))[0]
            raise ActionError(f"{self.spec_['agents'][k]}: action must be finite, got {list(actions[k])}")
        self.core.step(np.ascontiguousarray(actions, dtype=np.float64).reshape(1, *np.shape(actions)))
        self.cycles += 1

    @property
    def scenario(self) -> _core.Scenario:
        if self._family:
            raise PreconditionError("the layouts of a family world stay on the server")
        return _core.Scenario.from_json(self.core.scenario_json)


def _is_family(text: str) -> bool:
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
        client: str = "rust",
        **options: Any,
    ):
        modes: Any = self.metadata["render_modes"]
        if render_mode is not None and render_mode not in modes:
            raise ValueError(f"render_mode: must be one of {modes} or None, got {render_mode!r}")
        self._address, self._timeout, self._token, self._tls_ca = address, timeout, token, tls_ca
        self._client = client
        self._remote_args = (scenario, dict(options))
        self._infos_wanted = None if infos is None else list(infos)
        outputs = None if infos is None else [*_spec.OUTPUT_OF_STEP, *infos]
        core = remote_core(
            address,
            scenario,
            dict(options),
            outputs=outputs,
            timeout=timeout,
            token=token,
            tls_ca=tls_ca,
            client=client,
        )
        self._world = core
        self._core = _RemoteCore(core)  # type: ignore[assignment]
        self._scenario = None  # type: ignore[assignment]
        self._options = dict(options)
        self.spec = self._core.spec()
        self._out = core.outputs()
        self.render_mode = render_mode
        self.possible_agents = list(self.spec["agents"])
        self.agents = []
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        self._obs_space = _spec.box(self.spec["observation"])
        self._act_space = _spec.box(self.spec["action"])
        self.state_space = _spec.box(self.spec["state"])
        # Only the fetched outputs' keys (all of them by default, as in process).
        self._info_plan = [p for p in _spec.info_plan(self.spec) if p[1] in self._out]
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
            "client": self._client,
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
            client=st.get("client", "rust"),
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
    client: str = "rust",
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
    the others are not sent. ``state()`` needs ``state``, ``render()`` needs ``positions``.
    ``client``: ``"rust"`` (default: the extension's client) or ``"grpcio"`` (dm_env_rpc's)."""
    return RemoteParallelEnv(
        address,
        scenario,
        render_mode,
        timeout=timeout,
        token=token,
        tls_ca=tls_ca,
        infos=infos,
        client=client,
        **options,
    )


class BatchEnv(_batch.BatchEnv):
    """The in-process ``formation_gym.BatchEnv`` over worlds on one or more formation-servers:
    the same class (``reset``, ``step``, ``step_async`` / ``step_wait``, the arrays, autoreset,
    ``reset(seed, mask)``), with a remote core. Actions are sent as float32.

    With several servers the B envs are split into contiguous slices, one world per server
    (env b keeps the seed it has in process), and every step goes to all of them before any
    reply is awaited, so they step at once: the outputs are bit for bit a local ``BatchEnv``'s
    of the same B and seeds.

    Args:
        address: the server, ``"host:port"``, or several (a list, or one comma-separated string).
        scenario, num_envs, num_threads, autoreset: as for the in-process ``BatchEnv``
            (``num_threads`` are each server's); so are the keyword options.
        infos: the outputs to fetch into ``infos`` (names of ``spec["outputs"]``), or None (the
            default) for all of them, as in process. ``obs``, ``reward``, ``terminated`` and
            ``truncated`` always come. A trainer that reads only ``success`` passes
            ``infos=["success"]``: each reply then carries 5 outputs instead of 19 (at N = 3,
            about 310 bytes per env instead of 770).
        timeout: seconds to wait for each server to answer, when connecting and for each reply
            (default 30); past it the call raises ``RemoteError("DEADLINE_EXCEEDED")`` naming
            the server, and a server that goes away ``RemoteError("UNAVAILABLE")`` at once.
        token: the servers' token, if they have one.
        tls_ca: for TLS servers, the PEM certificate(s) to trust (a file or its bytes).
        client: ``"rust"`` (default: the extension's client, replies decoded straight into the
            arrays) or ``"grpcio"`` (dm_env_rpc's own client).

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

    _check_finite = True

    def __init__(
        self,
        address: str | Sequence[str],
        scenario: Any = "paper_fig1_v0",
        num_envs: int = 1,
        *,
        num_threads: int = 0,
        autoreset: str = "next_step",
        infos: Sequence[str] | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        token: str | None = None,
        tls_ca: Any = None,
        client: str = "rust",
        **options: Any,
    ):
        if not isinstance(autoreset, str):
            raise OptionsError(f"autoreset: must be 'next_step' or 'disabled', got {autoreset!r}")
        outputs = None if infos is None else [*_spec.OUTPUT_OF_STEP, *infos]
        core = remote_core(
            address,
            scenario,
            dict(options),
            num_envs=int(num_envs),
            num_threads=num_threads,
            autoreset=autoreset,
            outputs=outputs,
            timeout=timeout,
            token=token,
            tls_ca=tls_ca,
            client=client,
        )
        self.addresses = list(core.addresses)
        self.client = client
        self._attach(core, num_envs)
        self.scenario_json: str = core.scenario_json

    @property
    def shards(self) -> list[tuple[str, int, int]]:
        """(address, first env, end) of each server's slice of the batch."""
        return list(self._core.shards)

    @property
    def bytes_per_env(self) -> int:
        raise PreconditionError("bytes_per_env: the envs' memory is on the servers")

    def scenario_of(self, b: int) -> _core.Scenario:
        """Env b's scenario (a scenario world; a family's layouts stay on the servers)."""
        _batch.env_index(b, self.num_envs)
        if _is_family(self.scenario_json):
            raise PreconditionError("the layouts of a family world stay on the server")
        return _core.Scenario.from_json(self.scenario_json)

    def close(self) -> None:
        self._core.close()

    def __del__(self) -> None:
        core = getattr(self, "_core", None)
        if core is not None:
            core.close(leave=False)
