"""The PettingZoo docs' SuperSuit pipeline for SB3, with what it drops put back.

``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1(..., base_class="stable_baselines3")``
gives one SB3 sub-env per robot (shared parameters), but SuperSuit 3.11's
``SB3VecEnvWrapper.step_wait`` returns ``terminations | truncations`` as ``done`` and sets no
``TimeLimit.truncated``, so PPO treats every cut episode (every deadlock at 3,000 steps) as
terminal and never bootstraps; it sets no ``is_success``; and its ``ConcatVecEnv`` has no
``seed``, so ``PPO(seed=...)`` raises and its copies reset unseeded. ``RestoredVecEnv`` puts the
three back from the env's own per-agent infos (an ended episode that is neither a success nor a
collision was truncated). ``BatchVecEnv`` is the faster way to the same training.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from formation_gym.train.vec_env import _MISSING, env_seeds

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnvWrapper
except ImportError:  # pragma: no cover - depends on the environment
    # The module still imports (the package's doctests walk every module).
    class VecEnvWrapper:  # type: ignore[no-redef]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            raise ImportError(_MISSING)


__all__ = ["RestoredVecEnv", "make_vec_env"]


class RestoredVecEnv(VecEnvWrapper):
    """SuperSuit's SB3 vec env with ``TimeLimit.truncated``, ``is_success`` and ``seed``.

    Args:
        venv: the ``concat_vec_envs_v1(..., base_class="stable_baselines3")`` env.
        copies: how many copies of the PettingZoo env it concatenates (each seeded apart).
    """

    def __init__(self, venv, copies: int) -> None:
        super().__init__(venv)
        self.copies = copies
        self._seed: int | None = None

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seeds the next reset: copy c gets ``env_seeds(seed, copies)[c]``."""
        self._seed = seed
        return [seed] * self.num_envs

    def reset(self) -> Any:
        seed = self._seed
        if seed is None:  # unseeded: fresh entropy, never another process's layouts
            seed = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> 1)
        self._seed = None
        # ConcatVecEnv seeds copy c with seed + c: give it the first of a distinct stream per
        # copy, then let the env of each copy draw on its own.
        # SB3VecEnvWrapper.reset(seed) calls the seed() that ConcatVecEnv lacks: reset the
        # ConcatVecEnv itself (copy c gets seed + c) and keep the infos where SB3 looks.
        sb3: Any = self.venv
        obs, infos = sb3.venv.reset(seed=env_seeds(seed, 1)[0] % 2**62)
        sb3.reset_infos = infos
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for i, info in enumerate(infos):
            if dones[i]:
                success = bool(info.get("success", False))
                info["is_success"] = success
                info["TimeLimit.truncated"] = not success and not bool(info.get("collision", False))
        return obs, rewards, dones, infos


def make_vec_env(scenario: str, copies: int, **options: Any) -> RestoredVecEnv:
    """The SuperSuit pipeline of ``parallel_env(scenario, **options)`` in ``copies`` copies,
    in this process (SuperSuit's subprocesses are slower on a small machine), restored."""
    try:
        import supersuit as ss  # type: ignore[import-untyped, import-not-found, unused-ignore]
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the SuperSuit pipeline needs supersuit: pip install supersuit") from e
    import formation_gym as fg

    v = ss.pettingzoo_env_to_vec_env_v1(fg.parallel_env(scenario, **options))
    v = ss.concat_vec_envs_v1(v, copies, num_cpus=0, base_class="stable_baselines3")
    return RestoredVecEnv(v, copies)
