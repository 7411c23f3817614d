"""Augmented random search of a linear policy (``formation-gym train --backend ars``).

ARS (Mania, Guy and Recht, "Simple random search provides a competitive approach to
reinforcement learning", 2018; version V2-t) perturbs the policy's parameters instead of its
actions: each iteration draws ``directions`` Gaussian directions, runs the policy with the
parameters moved ``+noise`` and ``-noise`` along each on the same ``layouts`` fresh training
layouts (one batch of envs in the core, every episode deterministic), and steps along the
``top`` directions' score differences, divided by their scores' spread. Observations are
normalised by the running mean and variance of every state the search visited.

Why beside PPO: ARS explores in parameter space, so every episode it scores is run by a
deterministic policy, as the bench runs it, and the score is the bench's own objective (safe
success) rather than a per-step reward that stands in for it.

An episode's score: 1 for a safe success (the env's ``safe_success`` on its ending step: converged
to ``success_tol``, clear of the obstacles and in formation by the family's limits), 0.5 for a
success, minus 0.25 x min(2, its peak formation error over the family's limit) (a gradient
where every candidate succeeds). The policy is ``a = clip(W x + b, -1, 1)``, x the normalised,
clipped observation, starting from W = 0, b = ``start`` (default 0: the mode's zero action; another
start is a fixed rule, which the curve's first point evaluates and labels as such). No torch: the
checkpoint is ``checkpoint.CheckpointPolicy`` with no hidden layer.

Sharing the trainer's evaluation: the curve's layouts (``EVAL_SEED``), the held-out ones
(``HELDOUT_SEED``), the run folder's files and the best-checkpoint rule (safe success, then
success) are those of ``trainer.train``. Runs are reproducible bit for bit from ``seed`` (the
core's envs are deterministic and every random draw comes from one NumPy generator), on any
number of threads.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

import numpy as np

import formation_gym as fg
from formation_gym.train import checkpoint as _ckpt
from formation_gym.train.trainer import (
    EVAL_COLUMNS,
    EVAL_SEED,
    HELDOUT_EPISODES,
    HELDOUT_SEED,
    _write_curve,
    evaluate,
    finish_run,
    neighbour_bound,
    reference_levels,
    shapes_of,
    split_envs,
)

__all__ = ["ARSConfig", "train_ars", "episode_score", "ARS_CURVE_COLUMNS"]

ARS_CURVE_COLUMNS = [
    "env_steps",
    "iteration",
    "wall_s",
    *EVAL_COLUMNS,
    "train_score",
    "train_success",
    "train_safe_success",
    "train_collisions",
    "step_norm",
]

#: Normalised observations are clipped to this, as the PPO checkpoints' are.
CLIP_OBS = 10.0
EPSILON = 1e-8


@dataclasses.dataclass
class ARSConfig:
    """What an ARS run does. Defaults: the settings of the committed runs."""

    family: str = "random_n4_v0"
    mode: str = "saturate"
    shield: str = "cbf"
    cbf_margin: float | None = 0.3
    action_repeat: int = 10
    success_tol: float = 1e-3
    steps: int = 200_000_000
    seed: int = 0
    directions: int = 8
    top: int = 4
    layouts: int = 48
    step_size: float = 0.01
    noise: float = 0.02
    eval_every: int = 20_000_000
    eval_episodes: int = 50
    max_minutes: float = 0.0
    threads: int = 0
    #: The action every robot takes at iteration 0 (the bias; W starts at 0).
    start: tuple[float, float] = (0.0, 0.0)

    def env_options(self) -> dict[str, Any]:
        """The env options of training, of the checkpoint and of its evaluation."""
        opts: dict[str, Any] = {"mode": self.mode, "shield": self.shield, "action_repeat": self.action_repeat}
        if self.success_tol != 1e-2:
            opts["success_tol"] = self.success_tol
        if self.cbf_margin is not None:
            opts["cbf_margin"] = self.cbf_margin
        slots = neighbour_bound(self.family)
        if slots is not None:
            opts["neighbour_slots"] = slots
        return opts


def episode_score(safe: np.ndarray, success: np.ndarray, peak: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """The score of ended episodes (see the module's doc).

    Example:
        >>> episode_score(np.array([True, False]), np.array([True, True]), np.array([0.5, 2.0]), np.array([1.0, 1.0]))
        array([1.375, 0.   ])
    """
    ratio = np.minimum(2.0, np.asarray(peak) / np.asarray(limit))
    return 1.0 * np.asarray(safe) + 0.5 * np.asarray(success) - 0.25 * ratio


def _shortest_edge(sc: Any) -> float:
    d = json.loads(sc.to_json())
    off = np.asarray(d["formation"]["offsets"], float)
    edges = np.asarray(d["graph"]["edges"], int).reshape(-1, 2)
    if len(edges) == 0:
        return math.inf
    return float(np.linalg.norm(off[edges[:, 1]] - off[edges[:, 0]], axis=1).min())


class _Shape:
    """One shape's batch: ``candidates`` x ``layouts`` envs (env c * L + l: candidate c on
    layout l), reset on new layouts at each iteration."""

    def __init__(self, family: Any, candidates: int, layouts: int, options: dict, threads: int) -> None:
        self.family, self.C, self.L = family, candidates, layouts
        self.repeat = int(options.get("action_repeat", 1))
        self.env = fg.BatchEnv(family, candidates * layouts, num_threads=threads, **options)
        self.k = len(self.env.agents)
        self.ratio = json.loads(family.to_json())["metrics"]["safe_formation_ratio"]

    def run(self, seeds: list[int], W: np.ndarray, b: np.ndarray, mean: np.ndarray, std: np.ndarray):
        """Scores (C, L) and outcome flags of one episode per env, the sum and the sum of
        squares of the observations seen and their count, and the env steps simulated."""
        C, L, k = self.C, self.L, self.k
        obs, _ = self.env.reset(seed=[int(s) for _ in range(C) for s in seeds])
        limit = np.array([self.ratio * _shortest_edge(self.env.scenario_of(i)) for i in range(L)])
        limit = np.tile(limit, C)
        done = np.zeros(C * L, bool)
        out = {key: np.zeros(C * L) for key in ("score", "safe", "success", "collision")}
        d = obs.shape[-1]
        s1, s2, n = np.zeros(d), np.zeros(d), 0
        decisions = 0
        while not done.all():
            live = obs[~done].reshape(-1, d).astype(np.float64)
            s1 += live.sum(axis=0)
            s2 += (live * live).sum(axis=0)
            n += len(live)
            x = np.clip((obs - mean) / std, -CLIP_OBS, CLIP_OBS).reshape(C, L * k, d)
            a = np.clip(np.einsum("cnd,cod->cno", x, W) + b[:, None, :], -1.0, 1.0).reshape(C * L, k, 2)
            obs, _, term, trunc, info = self.env.step(a)
            decisions += 1
            end = (term | trunc) & ~done
            if end.any():
                peak = info["episode_formation_error_peak"][end]
                out["score"][end] = episode_score(info["safe_success"][end], info["success"][end], peak, limit[end])
                out["safe"][end] = info["safe_success"][end]
                out["success"][end] = info["success"][end] & term[end]
                out["collision"][end] = info["collision"][end]
                done |= end
        # Autoreset (NEXT_STEP) restarts an ended env at its next step; its new episode is not scored.
        steps = decisions * C * L * self.repeat
        return {key: v.reshape(C, L) for key, v in out.items()}, (s1, s2, n), steps


def _checkpoint_config(cfg: ARSConfig, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": "formation-gym checkpoint v1",
        "family": cfg.family,
        "env_options": cfg.env_options(),
        "policy": {"layers": 0, "activation": "tanh", "net_arch": []},
        "normalizer": {"clip_obs": CLIP_OBS, "epsilon": EPSILON},
        "residual_gate": None,
        "train": {"algorithm": "ars", **dataclasses.asdict(cfg)},
        **extra,
    }


def _arrays(W: np.ndarray, b: np.ndarray, mean: np.ndarray, var: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "action.weight": W.copy(),
        "action.bias": b.copy(),
        "log_std": np.full(2, -np.inf),  # deterministic: ARS has no action noise
        "obs_mean": mean.copy(),
        "obs_var": var.copy(),
    }


def train_ars(cfg: ARSConfig, out: str, *, progress: bool = True) -> dict[str, Any]:
    """Runs ARS and writes ``OUT/`` as ``trainer.train`` does: ``checkpoint/`` (best on the
    curve's layouts by safe success, then success), ``last/``, ``curve.csv``,
    ``learning_curve.png``, ``run.json``; returns ``run.json``'s dict."""
    from tqdm import tqdm

    if cfg.top > cfg.directions:
        raise ValueError(f"top: must be <= directions ({cfg.directions}), got {cfg.top}")
    if len(cfg.start) != 2 or not all(math.isfinite(x) and -1.0 <= x <= 1.0 for x in cfg.start):
        raise ValueError(f"start: must be two numbers in [-1, 1], got {cfg.start!r}")
    for name in ("step_size", "noise"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
    os.makedirs(out, exist_ok=True)
    t_start = time.time()
    rng = np.random.default_rng(cfg.seed)
    levels = reference_levels(cfg, cfg.eval_episodes, EVAL_SEED)  # type: ignore[arg-type]
    shapes = shapes_of(cfg.family)
    per_shape = split_envs([w for _, w in shapes], max(cfg.layouts, len(shapes)))
    C = 2 * cfg.directions
    opts = cfg.env_options()
    parts = [_Shape(f, C, n, opts, cfg.threads) for (f, _), n in zip(shapes, per_shape)]
    d = parts[0].env.obs.shape[-1]
    W, bias = np.zeros((2, d)), np.asarray(cfg.start, dtype=float).copy()
    # Running sums of the visited states, started from the start action's states on one batch
    # of layouts (raw observations reach hundreds: a first iteration on unnormalised ones
    # would only saturate the actions).
    s1, s2, count = np.zeros(d), np.zeros(d), 0
    env_steps = 0
    for p in parts:
        seeds = [int(x) for x in rng.integers(0, 2**63, size=p.L)]
        zero = np.zeros((C, 2, d))
        _, (a1, a2, n), steps = p.run(seeds, zero, np.tile(bias, (C, 1)), np.zeros(d), np.ones(d))
        s1, s2, count, env_steps = s1 + a1, s2 + a2, count + n, env_steps + steps

    def stats() -> tuple[np.ndarray, np.ndarray]:
        mean = s1 / count
        return mean, np.maximum(s2 / count - mean * mean, 0.0)

    rows: list[dict[str, Any]] = []
    best: dict[str, Any] = {"safe_success": -1.0, "success": -1.0}
    totals = dict.fromkeys(["episodes", "successes", "safe_successes", "collisions"], 0)
    seen: set[int] = set()
    iteration, next_eval = 0, 0
    deadline = t_start + 60 * cfg.max_minutes if cfg.max_minutes > 0 else math.inf
    bar = tqdm(total=cfg.steps, unit="step", unit_scale=True, disable=not progress, desc=f"ars seed {cfg.seed}")
    last_train: dict[str, float] = {}
    step_norm = 0.0

    def eval_row() -> None:
        mean, var = stats()
        arrays = _arrays(W, bias, mean, var)
        pol = _ckpt.CheckpointPolicy(arrays, _checkpoint_config(cfg, {}))
        s = evaluate(pol, cfg, cfg.eval_episodes, EVAL_SEED).summary()[0]  # type: ignore[arg-type]
        row = {
            "env_steps": env_steps,
            "iteration": iteration,
            "wall_s": round(time.time() - t_start, 2),
            "eval_success": s["success_rate"][0],
            "eval_success_low": s["success_rate"][1],
            "eval_success_high": s["success_rate"][2],
            "eval_safe_success": s["safe_success_rate"][0],
            "eval_safe_success_low": s["safe_success_rate"][1],
            "eval_safe_success_high": s["safe_success_rate"][2],
            "eval_collisions": s["collision_rate"][0],
            "eval_effort": s["control_effort"][0],
            "eval_formation_error_peak": s["formation_error_peak"][0],
            "eval_min_clearance": s["min_clearance"][0],
            "train_score": last_train.get("score", math.nan),
            "train_success": last_train.get("success", math.nan),
            "train_safe_success": last_train.get("safe", math.nan),
            "train_collisions": totals["collisions"],
            "step_norm": step_norm,
        }
        rows.append(row)
        _write_curve_ars(out, rows)
        # Among searched policies: iteration 0 (the start action, a fixed rule) is on the curve, not a candidate.
        key = (row["eval_safe_success"], row["eval_success"])
        if iteration > 0 and key >= (best["safe_success"], best["success"]):
            best.update(
                safe_success=row["eval_safe_success"], success=row["eval_success"], env_steps=env_steps, arrays=arrays
            )

    while iteration == 0 or (env_steps < cfg.steps and time.time() < deadline):
        if env_steps >= next_eval:
            eval_row()
            next_eval += cfg.eval_every
        mean, var = stats()
        std = np.sqrt(var + EPSILON)
        deltas = rng.standard_normal((cfg.directions, 2, d + 1))
        cand = np.concatenate([deltas, -deltas]) * cfg.noise + np.concatenate([W, bias[:, None]], axis=1)[None]
        Wc, bc = cand[:, :, :d], cand[:, :, d]
        scores = []
        flags: dict[str, list[np.ndarray]] = {"safe": [], "success": [], "collision": []}
        for p in parts:
            seeds = [int(x) for x in rng.integers(0, 2**63, size=p.L)]
            seen.update(seeds)
            res, (a1, a2, n), steps = p.run(seeds, Wc, bc, mean, std)
            scores.append(res["score"])
            for key in flags:
                flags[key].append(res[key])
            s1 += a1
            s2 += a2
            count += n
            env_steps += steps
        score = np.concatenate(scores, axis=1).mean(axis=1)  # (C,)
        plus, minus = score[: cfg.directions], score[cfg.directions :]
        order = np.argsort(-np.maximum(plus, minus), kind="stable")[: cfg.top]
        sigma = np.concatenate([plus[order], minus[order]]).std()
        step = np.zeros_like(deltas[0])
        if sigma > 0:
            step = cfg.step_size / (cfg.top * sigma) * np.einsum("k,kij->ij", plus[order] - minus[order], deltas[order])
            W += step[:, :d]
            bias += step[:, d]
        step_norm = float(np.linalg.norm(step))
        iteration += 1
        safe = np.concatenate(flags["safe"], axis=1)
        succ = np.concatenate(flags["success"], axis=1)
        coll = np.concatenate(flags["collision"], axis=1)
        totals["episodes"] += safe.size
        totals["successes"] += int(succ.sum())
        totals["safe_successes"] += int(safe.sum())
        totals["collisions"] += int(coll.sum())
        last_train = {"score": float(score.mean()), "success": float(succ.mean()), "safe": float(safe.mean())}
        bar.n = min(env_steps, cfg.steps)
        bar.set_postfix(score=f"{score.mean():.3f}", safe=f"{safe.mean():.2f}", refresh=False)
        bar.refresh()
    eval_row()
    bar.close()
    wall = time.time() - t_start
    eval_seeds = set(range(EVAL_SEED, EVAL_SEED + cfg.eval_episodes))
    heldout = set(range(HELDOUT_SEED, HELDOUT_SEED + HELDOUT_EPISODES))
    if len(shapes) == 1 and seen & (eval_seeds | heldout):
        raise RuntimeError(f"training saw evaluation layouts {sorted(seen & (eval_seeds | heldout))[:5]}")
    mean, var = stats()
    extra = {
        "stats": totals,
        "training_layouts": len(seen),
        "eval_layouts_seen_in_training": 0,
        "env_steps": env_steps,
        "iterations": iteration,
        "wall_s": round(wall, 1),
        "env_steps_per_s": round(env_steps / wall, 1),
    }
    return finish_run(
        out,
        cfg,
        {"algorithm": "ars", **dataclasses.asdict(cfg)},
        extra,
        _arrays(W, bias, mean, var),
        best,
        levels,
        rows,
        lambda e: _checkpoint_config(cfg, e),
    )


def _write_curve_ars(out: str, rows: list[dict]) -> None:
    _write_curve(out, rows, columns=ARS_CURVE_COLUMNS)
