"""Versioned environments: ``formation_gym.envs.formation_v0``."""

from formation_gym.envs import formation_v0

__all__ = ["formation_v0"]
