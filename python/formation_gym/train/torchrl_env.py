"""TorchRL: the PettingZoo env behind ``torchrl.envs.PettingZooWrapper``, seeded per copy.

TorchRL's wrapper groups ``agent_0 .. agent_{N-1}`` as one group ``"agent"`` (stacked
observations, actions, rewards: what a shared-parameter or MAPPO module in TorchRL or
BenchMARL consumes), with the global state as ``"state"`` when ``return_state`` is set. Its
``seed`` seeds the env's layout stream, so each copy of a parallel collector must get its own
(``copy_seed``); unseeded, the core draws every copy's first layout from the same stream.

Example:
    >>> from formation_gym.train.torchrl_env import make_env  # doctest: +SKIP
    >>> env = make_env("random_n4_v0", seed=0, mode="residual", shield="cbf")  # doctest: +SKIP
    >>> env.rollout(3)["agent", "observation"].shape  # doctest: +SKIP
    torch.Size([3, 4, 31])
"""

from __future__ import annotations

from typing import Any

__all__ = ["make_env", "copy_seed"]


def copy_seed(seed: int, index: int) -> int:
    """The layout seed of copy ``index`` of a run seeded ``seed`` (as ``BatchVecEnv.seed``)."""
    from formation_gym.train.vec_env import env_seeds

    return env_seeds(seed, index + 1)[index]


def make_env(scenario: str, seed: int, *, index: int = 0, return_state: bool = True, **options: Any):
    """``PettingZooWrapper(parallel_env(scenario, **options))`` seeded with ``copy_seed(seed, index)``."""
    try:
        from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # type: ignore[import-untyped, import-not-found, unused-ignore]
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the TorchRL adapter needs torchrl: pip install torchrl") from e
    import formation_gym as fg

    return PettingZooWrapper(
        env=fg.parallel_env(scenario, **options), return_state=return_state, seed=copy_seed(seed, index)
    )
