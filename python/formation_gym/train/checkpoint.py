"""Checkpoints a bench can run without torch: ``policy.npz`` + ``config.json`` in a folder.

``policy.npz`` holds the actor's layers (``pi.<i>.weight`` (out, in), ``pi.<i>.bias``, then
``action.weight`` / ``action.bias``), ``log_std`` and the observation normaliser's running
``obs_mean`` / ``obs_var``. ``config.json`` holds what makes the numbers mean something: the
family, the env options the policy was trained with (``mode``, ``shield``, ``residual_scale``,
``action_repeat``, ...), the activation, the normaliser's ``clip_obs`` and ``epsilon``, the
training settings and the run's statistics. ``CheckpointPolicy`` computes the deterministic
action in NumPy exactly as SB3's ``predict(deterministic=True)`` behind ``VecNormalize`` does
(normalise, clip, MLP, clip to [-1, 1]), then the residual gate if the run had one
(``config["residual_gate"]``: the residual times min(1, (|u_i| / scale)^2), u_i the
paper's command, see ``gate``).
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable

import numpy as np

__all__ = ["CheckpointPolicy", "gate", "load", "save_arrays", "POLICY_FILE", "CONFIG_FILE"]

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
        self._gate = (float(g["u_max"]), float(g["scale"])) if g else None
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
            a = a * gate(np.asarray(reference_action).reshape(-1, 2), *self._gate)[:, None]
        return a


def gate(reference_action: np.ndarray, u_max: float, scale: float) -> np.ndarray:
    """min(1, (|u_i| / scale)^2) per robot, u_i the paper's command (``reference_action``, in
    action units; times ``u_max`` in m/s), ``scale`` in m/s.

    A residual scaled by it is free while the law moves the robots (a deadlock keeps |u_i|
    at 0.3-1.7 m/s: the robots oscillate in front of the obstacle) and fades as the law
    converges (|u_i| decays to 0), faster than the law's own command, so it cannot hold the
    robots off the goal: the bench's convergence to 1e-3 m tolerates a steady residual of
    about 1e-2 m/s only (training.md, probe), which an unconstrained network does not learn.
    """
    u = np.asarray(reference_action, np.float64) * u_max
    return np.minimum(1.0, (np.hypot(u[..., 0], u[..., 1]) / scale) ** 2)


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
