"""Training on formation-gym: shared-parameter PPO on Stable-Baselines3 over ``BatchEnv``.

- ``BatchVecEnv``: SB3's ``VecEnv`` over ``BatchEnv`` (B envs x k robots sub-envs, one policy
  for all robots, same-step autoreset, ``TimeLimit.truncated``, ``is_success``).
- ``train`` / ``TrainConfig``: the trainer behind ``formation-gym train``.
- ``checkpoint.load``: a trained policy in NumPy (no torch), as the bench runs it
  (``--controllers policy:DIR``).

``BatchVecEnv`` and ``train`` need the ``train`` extra (``pip install 'formation-gym[train]'``:
stable-baselines3 and torch); ``checkpoint`` needs NumPy only.
"""

from __future__ import annotations

from typing import Any

from formation_gym.train import checkpoint
from formation_gym.train.checkpoint import CheckpointPolicy

__all__ = ["BatchVecEnv", "TrainConfig", "train", "checkpoint", "CheckpointPolicy"]


def __getattr__(name: str) -> Any:
    # SB3 and torch load only when asked for: the bench imports checkpoint without them.
    if name == "BatchVecEnv":
        from formation_gym.train.vec_env import BatchVecEnv

        return BatchVecEnv
    if name in ("TrainConfig", "train"):
        from formation_gym.train import trainer

        return getattr(trainer, name)
    raise AttributeError(f"module 'formation_gym.train' has no attribute {name!r}")
