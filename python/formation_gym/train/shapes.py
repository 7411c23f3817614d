"""The trainer's SB3 envs: ``BatchVecEnv`` with a safe-success bonus, and one per (N, m) shape.

``SafeVecEnv`` is ``BatchVecEnv`` plus the env's ``safe_success`` flag of each ending step:
``infos[i]["is_safe_success"]``, a count in ``stats["safe_successes"]``, and ``safe_bonus``
added to every robot's reward on that step. ``ShapeMixVecEnv`` puts several of them (one per
shape of a family whose robot and obstacle counts vary, ``trainer.shapes_of``) behind one SB3
``VecEnv``: their sub-envs one after the other, in shape order. Both need the train extra.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from formation_gym.train.vec_env import BatchVecEnv, VecEnv, WholeBatchAttrs, env_seeds

__all__ = ["SafeVecEnv", "ShapeMixVecEnv"]


class SafeVecEnv(BatchVecEnv):
    """``BatchVecEnv`` that also reports (and pays ``safe_bonus`` for) safe successes.

    Args:
        scenario, num_envs, **kwargs: as ``BatchVecEnv``.
        safe_bonus: added to each robot's reward on the step that ends its env's episode in
            safe success (0: the env's rewards as they are).
    """

    def __init__(self, scenario: Any, num_envs: int, *, safe_bonus: float = 0.0, **kwargs: Any) -> None:
        #: Whether safe successes are seen: a remote batch fetches only the outputs BatchVecEnv
        #: reads, safe_success not among them.
        self.counts_safe = kwargs.get("env_address") is None
        if safe_bonus and not self.counts_safe:
            raise ValueError("safe_bonus: needs the envs in process (safe_success is not fetched from a server)")
        super().__init__(scenario, num_envs, **kwargs)
        self.safe_bonus = float(safe_bonus)
        self.stats["safe_successes"] = 0
        self._safe = np.zeros(self.B, dtype=bool)
        if not self.counts_safe:
            return
        # The ending step's flags are overwritten by the same-step reset, so keep them as the
        # batch returns them (BatchVecEnv collects each step with step_wait).
        collect = self.batch.step_wait

        def collect_and_keep():
            out = collect()
            np.copyto(self._safe, out[4]["safe_success"])
            return out

        self.batch.step_wait = collect_and_keep  # type: ignore[method-assign]

    def step_wait(self):
        obs, rewards, dones, infos = super().step_wait()
        if not self.counts_safe:
            return obs, rewards, dones, infos
        for b in np.flatnonzero(dones[:: self.k]):
            safe = bool(self._safe[b])
            self.stats["safe_successes"] += safe
            if safe and self.safe_bonus:
                rewards[b * self.k : (b + 1) * self.k] += self.safe_bonus
            for i in range(b * self.k, (b + 1) * self.k):
                infos[i]["is_safe_success"] = safe
        return obs, rewards, dones, infos


class ShapeMixVecEnv(WholeBatchAttrs, VecEnv):
    """Envs of several shapes as one SB3 ``VecEnv`` (their sub-envs concatenated).

    Args:
        parts: the envs, one per shape, with the same observation and action spaces.
    """

    def __init__(self, parts: list[SafeVecEnv]) -> None:
        first = parts[0]
        for p in parts[1:]:
            if p.observation_space.shape != first.observation_space.shape:
                raise ValueError(
                    f"shapes: observation sizes differ ({p.observation_space.shape} vs "
                    f"{first.observation_space.shape}): set neighbour_slots"
                )
        self.parts = parts
        self._cuts = np.cumsum([0] + [p.num_envs for p in parts])
        self.render_mode = None
        super().__init__(int(self._cuts[-1]), first.observation_space, first.action_space)
        for name in ("residual_gate", "u_max", "residual_scale", "counts_safe"):
            setattr(self, name, getattr(first, name))

    @property
    def stats(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for p in self.parts:
            for k, v in p.stats.items():
                out[k] = out.get(k, 0) + v
        return out

    @property
    def team_returns(self) -> list[float]:
        return [r for p in self.parts for r in p.team_returns]

    @property
    def layout_seeds(self) -> set[int]:
        """Seeds of the layouts trained on; each shape's layouts are its own family's, named
        after the shape, so none is a layout of the mixed family's seeds."""
        return set()

    @property
    def layouts(self) -> int:
        return sum(len(p.layout_seeds) for p in self.parts)

    def seed(self, seed: int | None = None) -> list[int | None]:
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> 1)
        seeds = env_seeds(seed, len(self.parts))
        return [s for p, ps in zip(self.parts, seeds) for s in p.seed(ps >> 1)]

    def reset(self) -> np.ndarray:
        obs = [p.reset() for p in self.parts]
        self.reset_infos = [i for p in self.parts for i in p.reset_infos]
        return np.concatenate(obs)

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions)
        for p, lo, hi in zip(self.parts, self._cuts[:-1], self._cuts[1:]):
            p.step_async(a[lo:hi])

    def step_wait(self):
        outs = [p.step_wait() for p in self.parts]
        obs = np.concatenate([o[0] for o in outs])
        rewards = np.concatenate([o[1] for o in outs])
        dones = np.concatenate([o[2] for o in outs])
        infos = [i for o in outs for i in o[3]]
        return obs, rewards, dones, infos

    def close(self) -> None:
        for p in self.parts:
            p.close()
