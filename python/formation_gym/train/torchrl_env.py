"""TorchRL: ``BatchedEnv``, a batched ``EnvBase`` over ``BatchEnv``, and the one-env adapter.

``BatchedEnv(scenario, num_envs, **options)`` is a TorchRL env of ``batch_size=[B]`` stepped by
the Rust core in one call (no Python loop over envs or robots), with the robots as one group
``"agents"`` (VMAS's layout in TorchRL, what MultiAgentMLP, MAPPO/IPPO/MASAC and BenchMARL
consume). Its keys, shapes and specs come from the core's spec (``BatchEnv.spec``):

- ``("agents", "observation")`` (B, N, D) float32: each robot's observation;
- ``("agents", "action")`` (B, N, 2) float32: Bounded in [-1, 1];
- ``("agents", "reward")`` (B, N, 1) float32: each robot's reward;
- ``("agents", "info", "reward_<term>")`` (B, N, 1) float32: the weighted reward terms;
- ``("agents", "info", name)`` (B, N, ...): every other per-robot output (``cost``,
  ``clearance``, ``reference_action``, ``cbf_feasible``, ``shield_correction``,
  ``episode_return``);
- ``"state"`` (B, S) float32: the global state (a centralised critic's input);
- ``("info", name)`` (B, ...): every per-env output (``success``, ``collision``,
  ``positions``, ``episode_length`` and the other ``episode_*`` statistics);
- ``"done"``, ``"terminated"``, ``"truncated"`` (B, 1) bool: per env.

``infos=[...]`` keeps only the outputs it names (output names of the core's schema, e.g.
``["reward_terms", "success", "state"]``) besides the observation, reward and flags, as the
remote ``BatchEnv``'s ``infos=`` does: fewer keys cost TorchRL less per step.

Float64 outputs become float32, ``episode_length`` int64, per-robot and per-env scalars get a
trailing axis of 1. Each step copies every output once into fresh tensors: TorchRL keeps the
tensors a step returns (collectors stack them later), so handing out the core's buffers, which
the next step overwrites, would make every stored step equal the last.

Resets are TorchRL's: the core's autoreset is off and a collector resets the envs that are
done through ``"_reset"`` (B, 1), in one call. ``set_seed(s)`` seeds the next full reset (env
b gets s + b); partial resets continue each env's stream, so a run is the same bits every time.
Families whose robot count varies cannot be batched (their observation size changes with the
layout); use a fixed-size family such as ``random_n4_v0``.

``make_env`` is TorchRL's ``PettingZooWrapper`` over one ``parallel_env`` (group ``"agent"``),
kept for comparison and for code written against it.

Example:
    >>> from formation_gym.train.torchrl_env import BatchedEnv  # doctest: +SKIP
    >>> env = BatchedEnv("random_n4_v0", num_envs=256, mode="residual", shield="cbf")  # doctest: +SKIP
    >>> env.rollout(3)["next", "agents", "reward"].shape  # doctest: +SKIP
    torch.Size([256, 3, 4, 1])
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["BatchedEnv", "GROUP", "layout", "make_env", "copy_seed"]  # noqa: F822 (BatchedEnv: built when first used)

#: The name of the robots' group (VMAS's in TorchRL).
GROUP = "agents"

# Outputs of the core's schema with a place of their own (the rest go under "info").
_OBS, _REWARD, _TERMS, _DONES, _STATE = "obs", "reward", "reward_terms", ("terminated", "truncated"), "state"


def _np_dtype(np_dtype: str) -> np.dtype:
    """The dtype an output has in the tensordict: float32 for values (TorchRL's default),
    bool for flags, int64 for counts."""
    return np.dtype({"float32": "float32", "float64": "float32", "bool": "bool"}.get(np_dtype, "int64"))


def _torch_dtype(np_dtype: str):
    import torch

    return torch.from_numpy(np.zeros(0, _np_dtype(np_dtype))).dtype


def layout(
    spec: dict[str, Any], infos: list[str] | tuple[str, ...] | None = None
) -> list[tuple[tuple[str, ...], str, int | None, dict[str, Any]]]:
    """Where each output of the core's ``spec`` goes in the tensordict: (key, output name,
    column of ``reward_terms`` or None, the output's array spec). Per-robot and per-env scalars
    get a trailing axis of 1 (TorchRL's reward and done shapes). ``infos``: the outputs kept
    besides the observation, reward and flags (None: every output); an unknown name is an
    ``OptionsError`` naming it."""
    names = [o["name"] for o in spec["outputs"]]
    keep = None
    if infos is not None:
        from formation_gym.errors import OptionsError

        if isinstance(infos, str):
            raise OptionsError(f"infos: a list of output names, got the string {infos!r}")
        unknown = [n for n in infos if n not in names]
        if unknown:
            raise OptionsError(f"infos: unknown output {unknown[0]!r}; the outputs are {names}")
        keep = {_OBS, _REWARD, *_DONES, *infos}
    rows: list[tuple[tuple[str, ...], str, int | None, dict[str, Any]]] = []
    for o in spec["outputs"]:
        name = o["name"]
        if keep is not None and name not in keep:
            continue
        if name == _OBS:
            rows.append(((GROUP, "observation"), name, None, o))
        elif name == _REWARD:
            rows.append(((GROUP, "reward"), name, None, o))
        elif name in _DONES:
            rows.append(((name,), name, None, o))
        elif name == _STATE:
            rows.append((("state",), name, None, o))
        elif name == _TERMS:
            rows += [((GROUP, "info", f"reward_{t}"), name, j, o) for j, t in enumerate(spec["reward_terms"])]
        elif o["per_agent"]:
            rows.append(((GROUP, "info", name), name, None, o))
        else:
            rows.append((("info", name), name, None, o))
    return rows


def _shape(o: dict[str, Any], column: int | None) -> tuple[int, ...]:
    """The per-env shape of an output in the tensordict."""
    shape = tuple(o["shape"])
    if column is not None:
        return shape[:1] + (1,)
    if shape == () or (o["per_agent"] and len(shape) == 1):
        return shape + (1,)
    return shape


def _leaf_spec(o: dict[str, Any], shape: tuple[int, ...]):
    from torchrl.data import Bounded, Categorical, Unbounded

    dtype = _torch_dtype(o["dtype"])
    import torch

    if dtype == torch.bool:
        return Categorical(n=2, shape=shape, dtype=torch.bool)
    if dtype.is_floating_point and o["low"] is not None and o["high"] is not None:
        return Bounded(low=o["low"], high=o["high"], shape=shape, dtype=dtype)
    return Unbounded(shape=shape, dtype=dtype)


def _nest(flat: dict[tuple[str, ...], Any]) -> dict[str, Any]:
    """{("a", "b"): x} as {"a": {"b": x}}."""
    tree: dict[str, Any] = {}
    for key, v in flat.items():
        node = tree
        for part in key[:-1]:
            node = node.setdefault(part, {})
        node[key[-1]] = v
    return tree


def _base():
    try:
        from torchrl.envs import EnvBase
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the TorchRL env needs torchrl: pip install 'formation-gym[torchrl]'") from e
    return EnvBase


def __getattr__(name: str) -> Any:
    # BatchedEnv subclasses torchrl's EnvBase: defined when first asked for, so that importing
    # this module (for make_env's docs, copy_seed) needs no torch.
    if name == "BatchedEnv":
        cls = _define_batched_env(_base())
        globals()["BatchedEnv"] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _define_batched_env(EnvBase):  # noqa: C901 - one class body
    import torch
    from tensordict import TensorDict
    from torchrl.data import Bounded, Categorical, Composite, Unbounded

    from formation_gym.batch import BatchEnv
    from formation_gym.errors import OptionsError

    class BatchedEnv(EnvBase):  # type: ignore[valid-type, misc]
        """B formation_v0 envs as one TorchRL env (see the module docstring).

        Args:
            scenario: a built-in scenario or fixed-size family name, a file, a Scenario or a Family.
            num_envs: B.
            num_threads: the core's threads (0 = all cores).
            device: where the tensors go (the core steps on the CPU; default ``"cpu"``).
            infos: the outputs kept in the tensordict besides ``obs``, ``reward``,
                ``terminated`` and ``truncated`` (default: every output).
            **options: the formation_v0 options (``mode``, ``shield``, ``max_cycles``, ...).
        """

        def __init__(
            self,
            scenario: Any = "random_n4_v0",
            num_envs: int = 1,
            *,
            num_threads: int = 0,
            device: Any = "cpu",
            infos: list[str] | tuple[str, ...] | None = None,
            **options: Any,
        ):
            self._env = BatchEnv(scenario, num_envs, num_threads=num_threads, autoreset="disabled", **options)
            super().__init__(device=device, batch_size=torch.Size([self._env.num_envs]))
            spec = self._env.spec
            self.scenario = scenario
            self.options = dict(options)
            self.agent_names = list(spec["agents"])
            #: TorchRL's group map (VMAS's layout): every robot in one group.
            self.group_map = {GROUP: self.agent_names}
            #: The longest episode in steps of this env (``max_cycles`` env steps over ``action_repeat``).
            self.max_steps = -(-int(spec["max_cycles"]) // int(options.get("action_repeat", 1)))
            self._seed: int | None = None
            b, n = self._env.num_envs, len(self.agent_names)
            out = self._env.outputs
            # (key, the core's NumPy buffer, column, dtype in the tensordict, shape), in schema order.
            self._reads = []
            leaves: dict[tuple[str, ...], Any] = {}
            for key, name, column, o in layout(spec, infos):
                shape = _shape(o, column)
                self._reads.append((key, out[name], column, _np_dtype(o["dtype"]), (b, *shape)))
                leaves[key] = _leaf_spec(o, (b, *shape))
            group = (b, n)
            self._group_shape = torch.Size(group)
            act = spec["action"]
            self.full_action_spec = Composite(
                {
                    GROUP: Composite(
                        action=Bounded(low=act["low"], high=act["high"], shape=(b, n, 2), dtype=torch.float32),
                        shape=group,
                    )
                },
                shape=(b,),
            )
            self.full_reward_spec = Composite(
                {GROUP: Composite(reward=Unbounded((b, n, 1), dtype=torch.float32), shape=group)}, shape=(b,)
            )
            flag = Categorical(n=2, shape=(b, 1), dtype=torch.bool)
            self.full_done_spec = Composite(
                done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(b,)
            )
            obs_leaves = {k: v for k, v in leaves.items() if k[-1] not in ("reward", "terminated", "truncated")}
            self.full_observation_spec = _composite(obs_leaves, b, n)
            self._obs_keys = [r for r in self._reads if r[0] in obs_leaves]
            self._done_reads = [r for r in self._reads if r[0][-1] in ("terminated", "truncated")]
            reward = [r for r in self._reads if r[0] == (GROUP, "reward")]
            # What a reset returns (no reward) and what a step returns.
            self._reset_reads = self._obs_keys + self._done_reads
            self._step_reads = self._reset_reads + reward

        # -- TorchRL's contract ------------------------------------------------------------
        def _set_seed(self, seed: int | None) -> None:
            # Kept for the next full reset (TorchRL seeds and resets in separate calls).
            self._seed = None if seed is None else int(seed)

        def _reset(self, tensordict=None, **kwargs):
            mask = None
            m = None if tensordict is None else tensordict.get("_reset", None)
            if m is not None:
                m = m.reshape(self._env.num_envs)
                if not bool(m.all()):
                    mask = m.cpu().numpy()
            seed = self._seed if mask is None else None
            if mask is None:
                self._seed = None
            self._env.reset(seed=seed, mask=mask)
            return self._read(with_reward=False)

        def _step(self, tensordict):
            step = tensordict.get("_step", None)
            if step is not None and not bool(step.all()):
                raise OptionsError(
                    "_step: the core steps every env of the batch; reset the envs that are done (a collector or "
                    "rollout(break_when_any_done=False) does) instead of stepping a part of the batch"
                )
            a = tensordict.get((GROUP, "action"))
            self._env.step(np.ascontiguousarray(a.detach().cpu().numpy(), dtype=np.float64))
            return self._read(with_reward=True)

        # -- outputs -----------------------------------------------------------------------
        def _read(self, *, with_reward: bool):
            # One copy of each output (NumPy's cast: torch's float64 -> float32 is several times
            # slower), split into columns or given a trailing axis by views of that copy.
            leaves: dict[tuple[str, ...], Any] = {}
            copies: dict[int, Any] = {}
            for key, buf, column, dtype, shape in self._step_reads if with_reward else self._reset_reads:
                t = copies.get(id(buf))
                if t is None:
                    t = copies[id(buf)] = torch.from_numpy(buf.astype(dtype))
                if column is not None:
                    t = t[..., column : column + 1]
                leaves[key] = t.reshape(shape)
            term, trunc = leaves[("terminated",)], leaves[("truncated",)]
            leaves[("done",)] = term | trunc
            return self._tensordict(_nest(leaves), ())

        def _tensordict(self, node: dict[str, Any], path: tuple[str, ...]):
            # The group's sub-tensordicts carry the robot axis in their batch size, as its specs do.
            shape = self._group_shape if path[:1] == (GROUP,) else self.batch_size
            src = {k: self._tensordict(v, (*path, k)) if isinstance(v, dict) else v for k, v in node.items()}
            return TensorDict(src, batch_size=shape, device=self.device)

        @property
        def batch_env(self) -> BatchEnv:
            """The ``BatchEnv`` underneath (its ``spec``, ``scenario_of(b)``, ``positions(b)``)."""
            return self._env

        def __repr__(self) -> str:
            return f"BatchedEnv({self.scenario!r}, num_envs={self._env.num_envs}, agents={len(self.agent_names)})"

    def _composite(leaves: dict[tuple[str, ...], Any], b: int, n: int):
        tree = _nest(leaves)

        def build(node: dict[str, Any], path: tuple[str, ...]):
            shape = (b, n) if path[:1] == (GROUP,) else (b,)
            return Composite(
                {k: build(v, (*path, k)) if isinstance(v, dict) else v for k, v in node.items()}, shape=shape
            )

        return build(tree, ())

    BatchedEnv.__qualname__ = "BatchedEnv"  # pickled by reference to this module
    BatchedEnv.__module__ = __name__
    return BatchedEnv


def copy_seed(seed: int, index: int) -> int:
    """The layout seed of copy ``index`` of a run seeded ``seed`` (as ``BatchVecEnv.seed``)."""
    from formation_gym.train.vec_env import env_seeds

    return env_seeds(seed, index + 1)[index]


def make_env(scenario: str, seed: int, *, index: int = 0, return_state: bool = True, **options: Any):
    """``PettingZooWrapper(parallel_env(scenario, **options))`` seeded with ``copy_seed(seed, index)``:
    one env, stepped through PettingZoo's dicts (``BatchedEnv`` is the fast path)."""
    try:
        from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # type: ignore[import-untyped, import-not-found, unused-ignore]
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the TorchRL adapter needs torchrl: pip install torchrl") from e
    import formation_gym as fg

    return PettingZooWrapper(
        env=fg.parallel_env(scenario, **options), return_state=return_state, seed=copy_seed(seed, index)
    )
