"""Checkpoints a bench can run without torch: ``policy.npz`` + ``config.json`` in a folder.

``policy.npz`` holds the actor's layers (``pi.<i>.weight`` (out, in), ``pi.<i>.bias``, then
``action.weight`` / ``action.bias``), ``log_std`` and the observation normaliser's running
``obs_mean`` / ``obs_var``. ``config.json`` holds what makes the numbers mean something: the
family, the env options the policy was trained with (``mode``, ``shield``, ``residual_scale``,
``action_repeat``, ...), the activation, the normaliser's ``clip_obs`` and ``epsilon``, the
training settings and the run's statistics. ``CheckpointPolicy`` computes the deterministic
action in NumPy exactly as SB3's ``predict(deterministic=True)`` behind ``VecNormalize`` does
(normalise, clip, MLP, clip to [-1, 1]), then the residual gate if the run had one
(``config["residual_gate"]``: the residual bounded by beta times the paper's command u_i,
see ``gate``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["CheckpointPolicy", "gate", "zero_residual", "load", "save_arrays", "POLICY_FILE", "CONFIG_FILE"]

POLICY_FILE = "policy.npz"
CONFIG_FILE = "config.json"

_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}


class CheckpointPolicy:
    """``policy(obs) -> actions`` from a checkpoint folder, in NumPy.

    Args:
        arrays: the ``policy.npz`` arrays.
        config: the ``config.json`` dict.

    Attributes:
        family: the family trained on; ``env_options`` the env options to evaluate it with.
    """

    def __init__(self, arrays: dict[str, np.ndarray], config: dict[str, Any]) -> None:
        self.config = config
        self.family: str = config["family"]
        self.env_options: dict[str, Any] = dict(config["env_options"])
        n = config["policy"]["layers"]
        self._layers = [
            (np.asarray(arrays[f"pi.{i}.weight"], np.float64), np.asarray(arrays[f"pi.{i}.bias"], np.float64))
            for i in range(n)
        ]
        self._out = (np.asarray(arrays["action.weight"], np.float64), np.asarray(arrays["action.bias"], np.float64))
        self._act = _ACTIVATIONS[config["policy"]["activation"]]
        self._mean = np.asarray(arrays["obs_mean"], np.float64)
        self._std = np.sqrt(np.asarray(arrays["obs_var"], np.float64) + config["normalizer"]["epsilon"])
        self._clip = float(config["normalizer"]["clip_obs"])
        g = config.get("residual_gate") or {}
        self._gate = (float(g["u_max"]), float(g["residual_scale"]), float(g["beta"])) if g else None
        #: The bench passes the paper's command to a policy that asks for it.
        self.wants_reference_action = self._gate is not None

    @property
    def obs_dim(self) -> int:
        return int(self._mean.shape[0])

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Observations as the network saw them in training."""
        return np.clip((np.asarray(obs, np.float64) - self._mean) / self._std, -self._clip, self._clip)

    def __call__(self, obs: np.ndarray, reference_action: np.ndarray | None = None) -> np.ndarray:
        """Deterministic actions (N, 2) in [-1, 1] for observations (N, obs_dim); a gated
        residual also needs the paper's command ``reference_action`` (N, 2)."""
        x = self.normalize(np.asarray(obs).reshape(-1, self.obs_dim))
        for w, b in self._layers:
            x = self._act(x @ w.T + b)
        w, b = self._out
        a = np.clip(x @ w.T + b, -1.0, 1.0)
        if self._gate is not None:
            if reference_action is None:
                raise ValueError("this residual policy is gated by the paper's command: pass reference_action")
            a = gate(a, np.asarray(reference_action).reshape(-1, 2), *self._gate)
        return a


def gate(actions: np.ndarray, reference_action: np.ndarray, u_max: float, residual_scale: float, beta: float):
    """Residual actions bounded by ``beta`` times the paper's command, per robot.

    Each action is clipped to the unit disc and scaled by ``min(1, beta |u_i| / residual_scale)``,
    u_i the paper's command (``reference_action`` times ``u_max``, m/s), so the residual's speed
    is at most ``min(residual_scale, beta |u_i|)``. With beta < 1 the law plus the residual moves
    wherever the law moves (``|u_i + r_i| >= (1 - beta) |u_i|``), so the closed loop has no
    equilibrium but the law's own: an unbounded residual learns to hold the robots off the goal
    by cancelling the law (a fixed point r_i = -u_i, formation error about 0.02 m, which the
    env's reward barely sees), and the bench's convergence to 1e-3 m never happens. In a
    deadlock the robots oscillate with ``|u_i|`` of 0.3-1.7 m/s, so the residual keeps its say there.
    """
    a = np.asarray(actions, np.float64)
    norm = np.hypot(a[..., 0], a[..., 1])
    u = np.asarray(reference_action, np.float64) * u_max
    f = np.minimum(1.0, beta * np.hypot(u[..., 0], u[..., 1]) / residual_scale) / np.maximum(1.0, norm)
    return a * f[..., None]


def zero_residual(obs: np.ndarray) -> np.ndarray:
    """The zero action for every robot: in mode residual, the paper's law alone. For the
    bench's reference row ``py:formation_gym.train.checkpoint:zero_residual:cbf:residual``."""
    return np.zeros((np.asarray(obs).shape[0], 2))


def save_arrays(path: str, arrays: dict[str, np.ndarray], config: dict[str, Any]) -> None:
    """Writes ``policy.npz`` and ``config.json`` into the folder ``path`` (created)."""
    os.makedirs(path, exist_ok=True)
    np.savez(os.path.join(path, POLICY_FILE), **{k: np.asarray(v, np.float32) for k, v in arrays.items()})  # type: ignore[arg-type]
    with open(os.path.join(path, CONFIG_FILE), "w", encoding="utf-8") as f:
        json.dump(config, f, indent=1, sort_keys=True)
        f.write("\n")


def load(path: str) -> CheckpointPolicy:
    """The policy of the checkpoint folder ``path`` (needs NumPy only).

    Raises:
        FileNotFoundError: ``path`` has no ``policy.npz`` or ``config.json``.

    Example:
        >>> from formation_gym.train import checkpoint
        >>> pi = checkpoint.load("benchmarks/results/train/residual_cbf_seed0/checkpoint")  # doctest: +SKIP
        >>> pi(obs).shape  # doctest: +SKIP
        (4, 2)
    """
    for name in (POLICY_FILE, CONFIG_FILE):
        if not os.path.isfile(os.path.join(path, name)):
            raise FileNotFoundError(f"checkpoint {path!r}: no {name} (a folder written by formation-gym train)")
    with open(os.path.join(path, CONFIG_FILE), encoding="utf-8") as f:
        config = json.load(f)
    with np.load(os.path.join(path, POLICY_FILE)) as z:
        arrays = {k: z[k] for k in z.files}
    return CheckpointPolicy(arrays, config)
