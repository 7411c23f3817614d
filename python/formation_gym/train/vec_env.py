"""Stable-Baselines3's ``VecEnv`` over ``BatchEnv``: B envs x k robots = B*k SB3 sub-envs.

Shared parameters: every (env, robot) pair is one SB3 sub-env with that robot's local
observation (the paper's decentralised information structure), so one policy acts for all
robots. Sub-env ``b * k + j`` is robot ``j`` of env ``b``.

SB3's contract (``stable_baselines3.common.vec_env.VecEnv``), which differs from Gymnasium's
vector API: ``reset()`` returns the observations only (infos in ``reset_infos``); an env whose
episode ended is reset in the same ``step`` (the core runs ``autoreset="disabled"`` and this
class calls ``reset(mask=done)``), its last observation in ``infos[i]["terminal_observation"]``;
``infos[i]["TimeLimit.truncated"]`` is true when the episode was cut by ``max_cycles`` and not
ended by success or collision, so PPO bootstraps from the value of the terminal observation;
``infos[i]["is_success"]`` (the core's ``success``, tolerance ``success_tol``) and
``infos[i]["episode"]`` (``r`` the robot's return, ``l`` its length in decisions, ``t`` wall
time) are set on the ending step, so SB3 logs ``rollout/success_rate`` and ``ep_rew_mean``.

Seeding: ``seed(s)`` gives env b the layout seed ``SeedSequence([s]).generate_state(B)[b]``, a
64-bit draw (so different training seeds never share a stream); an unseeded first reset draws the seed from
OS entropy, so two processes never repeat each other's layouts. Each later reset continues the
env's own stream. ``layout_seeds`` keeps the seed of every layout trained on (parsed from the
core's layout name), so evaluation can prove its layouts were never seen (for envs of a
scenario, or on servers, where a family's layouts stay, it stays empty).

``env_address`` runs the B envs on formation-servers (``"host:port"``, or several, which share
them in contiguous slices; ``formation_gym.remote.BatchEnv``, fetching the outputs this class
reads): the same trajectories as in process. ``step_async`` starts the step (in process on the
core's threads, remote on the wire) and ``step_wait`` collects it, so whatever SB3 does between
the two overlaps with the step.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from formation_gym import spec as _spec
from formation_gym.batch import BatchEnv
from formation_gym.scenarios import ScenarioLike
from formation_gym.train.checkpoint import gate

_MISSING = "training needs stable-baselines3 and torch: pip install 'formation-gym[train]'"
try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError:  # pragma: no cover - depends on the environment
    # The module still imports (the package's doctests walk every module); the class says why
    # it cannot be built.
    class VecEnv:  # type: ignore[no-redef]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            raise ImportError(_MISSING)


__all__ = ["BatchVecEnv", "gate", "layout_seed", "env_seeds"]

#: The outputs ``step_wait`` and the gate read besides obs, reward and the flags.
_INFOS = ["reference_action", "cbf_feasible", "success", "collision", "episode_length", "episode_return"]


def env_seeds(seed: int, num_envs: int) -> list[int]:
    """The layout seeds of the ``num_envs`` envs of a run seeded ``seed`` (64-bit, distinct)."""
    return [int(x) for x in np.random.SeedSequence([int(seed)]).generate_state(num_envs, np.uint64)]


def layout_seed(name: str) -> int | None:
    """The seed in a family layout's name (``random_n4_v0_seed123`` -> 123), else None."""
    head, sep, tail = name.rpartition("_seed")
    return int(tail) if sep and tail.isdigit() else None


class WholeBatchAttrs:
    """SB3's per-env attribute calls for a VecEnv whose sub-envs are one object: an attribute is
    the env's own for every index, and there are no per-env methods or wrappers."""

    num_envs: int

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        raise AttributeError(f"{type(self).__name__} has no per-env method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)


class BatchVecEnv(WholeBatchAttrs, VecEnv):
    """B envs of ``BatchEnv`` as B*k SB3 sub-envs sharing one policy.

    Args:
        scenario: a scenario or family name (as ``BatchEnv``), e.g. ``"random_n4_v0"``.
        num_envs: B (the SB3 ``num_envs`` is B * k).
        num_threads: the core's threads (0 = all cores).
        residual_gate: beta > 0 bounds each robot's residual by beta times the paper's command
            (``checkpoint.gate``) before the core adds it to the law (0: off).
        copy: return fresh observation arrays (default). ``copy=False`` returns the core's
            zero-copy view, overwritten by the next step: safe only when a wrapper that makes
            new arrays (``VecNormalize``) sits between this env and the algorithm, because
            SB3 stores ``_last_obs`` after stepping.
        env_address: formation-server(s) to run the envs on (``"host:port"``, a list, or a
            comma-separated string); None (default): in process.
        **options: env options (``mode``, ``shield``, ``residual_scale``, ``action_repeat``, ...).

    Example (with the train extra):
        >>> from formation_gym.train import BatchVecEnv
        >>> venv = BatchVecEnv("random_n4_v0", num_envs=2, mode="residual", shield="cbf")  # doctest: +SKIP
        >>> venv.num_envs, venv.observation_space.shape, venv.action_space.shape  # doctest: +SKIP
        (8, (31,), (2,))
        >>> _ = venv.seed(0)  # doctest: +SKIP
        >>> venv.reset().shape  # doctest: +SKIP
        (8, 31)
    """

    def __init__(
        self,
        scenario: ScenarioLike,
        num_envs: int,
        *,
        num_threads: int = 1,
        copy: bool = True,
        residual_gate: float = 0.0,
        env_address: str | Sequence[str] | None = None,
        **options: Any,
    ) -> None:
        self.batch: BatchEnv
        if env_address is None:
            self.batch = BatchEnv(scenario, num_envs, num_threads=num_threads, autoreset="disabled", **options)
        else:
            from formation_gym import remote

            self.batch = remote.BatchEnv(
                env_address, scenario, num_envs, num_threads=num_threads, autoreset="disabled", infos=_INFOS, **options
            )
        self._remote = env_address is not None
        self.B = int(num_envs)
        self.k = len(self.batch.agents)
        self.copy = copy
        spec = self.batch.spec
        self.render_mode = None  # SB3 asks every VecEnv for it; BatchEnv does not render
        #: ``residual_gate`` beta (mode residual): the residual's speed is at most beta times
        #: the paper's command (see ``checkpoint.gate``); 0 = off.
        self.residual_gate = float(residual_gate)
        self.u_max = float(options.get("u_max", 10.0))
        self.residual_scale = float(options.get("residual_scale") or self.u_max)
        super().__init__(self.B * self.k, _spec.box(spec["observation"]), _spec.box(spec["action"]))
        self._actions = np.zeros((self.B, self.k, 2))
        self._t0 = time.time()
        #: Counters over the episodes that ended (all envs): episodes, successes, collisions,
        #: truncations, env steps (of dt), decisions, and steps where the CBF-QP was infeasible.
        self.stats = dict.fromkeys(
            ["episodes", "successes", "collisions", "truncations", "env_steps", "decisions", "cbf_infeasible"], 0
        )
        #: Team returns of the episodes that ended, in order.
        self.team_returns: list[float] = []
        #: Seeds of every layout trained on (the family's layout names carry them).
        self.layout_seeds: set[int] = set()
        self._repeat = int(options.get("action_repeat", 1))

    # --- the VecEnv contract -------------------------------------------------------------

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seeds the next ``reset``: env b gets ``env_seeds(seed, B)[b]``; returns the seed of
        each sub-env (its env's)."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> 1)
        seeds = env_seeds(seed, self.B)
        self._seeds = [seeds[i // self.k] for i in range(self.num_envs)]
        return list(self._seeds)

    def reset(self) -> np.ndarray:
        if any(s is None for s in self._seeds):  # unseeded: fresh entropy, never another process's layouts
            self.seed(None)
        self.batch.reset(seed=[int(self._seeds[b * self.k]) for b in range(self.B)])
        self._reset_seeds()
        self._note_layouts(np.ones(self.B, dtype=bool))
        self.reset_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions, dtype=np.float64).reshape(self.B, self.k, 2)
        if self.residual_gate > 0:
            ref = self.batch.outputs["reference_action"]
            a = gate(np.clip(a, -1.0, 1.0), ref, self.u_max, self.residual_scale, self.residual_gate)
        self._actions = a
        self.batch.step_async(a)

    def step_wait(self):
        obs, rew, term, trunc, infos = self.batch.step_wait()
        rewards = rew.reshape(-1).astype(np.float32)
        done = term | trunc
        self.stats["decisions"] += self.B
        self.stats["cbf_infeasible"] += int((~infos["cbf_feasible"]).sum())
        dones = np.repeat(done, self.k)
        out_infos: list[dict] = [{} for _ in range(self.num_envs)]
        ended = np.flatnonzero(done)
        if ended.size:
            final = obs.reshape(self.num_envs, -1)
            now = round(time.time() - self._t0, 6)
            for b in ended:
                success = bool(infos["success"][b])
                cut = bool(trunc[b] and not term[b])
                length = int(infos["episode_length"][b])
                self.stats["episodes"] += 1
                self.stats["successes"] += success
                self.stats["collisions"] += bool(infos["collision"][b])
                self.stats["truncations"] += cut
                self.stats["env_steps"] += length
                self.team_returns.append(float(infos["episode_return"][b].sum()))
                decisions = -(-length // self._repeat)
                for j in range(self.k):
                    i = b * self.k + j
                    out_infos[i] = {
                        "terminal_observation": final[i].copy(),
                        "TimeLimit.truncated": cut,
                        "is_success": success,
                        "episode": {"r": float(infos["episode_return"][b, j]), "l": decisions, "t": now},
                    }
            self.batch.reset(mask=done)
            self._note_layouts(done)
        return self._obs(), rewards, dones, out_infos

    def close(self) -> None:
        self.batch.close()

    # --- helpers -------------------------------------------------------------------------

    def _obs(self) -> np.ndarray:
        o = self.batch.obs.reshape(self.num_envs, -1)
        return o.copy() if self.copy else o

    def _note_layouts(self, which: np.ndarray) -> None:
        if self._remote:
            return
        for b in np.flatnonzero(which):
            s = layout_seed(self.batch.scenario_of(int(b)).name)
            if s is not None:
                self.layout_seeds.add(s)
