"""Shared-parameter PPO (Stable-Baselines3) on a family, with held-out evaluation by the bench.

``train`` builds ``BatchVecEnv`` (B envs x k robots, one policy for all robots) behind SB3's
``VecNormalize`` (running observation and return normalisation), trains ``PPO("MlpPolicy")``
and, every ``eval_every`` env steps, runs the current deterministic policy in NumPy (the
checkpoint's own inference) through ``bench.run`` on ``eval_episodes`` fixed layouts (seeds
``EVAL_SEED`` ...), with the bench's success and safe success (converged to 1e-3 and held to
the end; safe: also clear of the obstacles and in formation, the family's ``metrics`` limits).
The best policy on those layouts (by safe success, then success) is ``OUT/checkpoint``, the
last one ``OUT/last``; neither the curve's layouts nor the bench's held-out ones
(``HELDOUT_SEED`` ...) are ever trained on, and ``train`` checks it from the seeds of every
training layout.

A family whose robot and obstacle counts vary (``random_dense_v0``) trains on one
``BatchVecEnv`` per (N, m) shape (``ShapeMixVecEnv``), each drawing from the family's spec with
N and m fixed (the family's layouts of that shape: a rejected draw is redrawn whole, so fixing
N and m leaves the rest of the draw's distribution as it is), with envs in proportion to how
often the family draws each shape, and every layout's observation padded to the family's
largest degree (``neighbour_slots``), so one policy sees one observation size. Its layouts are
named after their shape (``random_dense_v0_n4_m7_seed...``): none is a layout of the family's
own seeds, the curve's and the held-out ones included.

Env steps are steps of dt = 10 ms of one env (all its robots); with ``action_repeat`` R a
decision covers R of them.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from formation_gym.train import checkpoint as _ckpt

__all__ = ["TrainConfig", "train", "EVAL_SEED", "HELDOUT_SEED", "CURVE_COLUMNS", "REFERENCES", "shapes_of"]

#: The reference controllers of the learning curve's levels and of the held-out table.
REFERENCES = ("paper", "paper_no_diffusion", "nominal_cbf", "nominal_cbf_rsafe")

#: First layout seed of the learning curve's evaluation (50 layouts by default).
EVAL_SEED = 2_000_000
#: First layout seed of the bench's held-out evaluation of a trained policy (200 layouts).
HELDOUT_SEED = 1_000_000
HELDOUT_EPISODES = 200

#: The learning curve's evaluation columns, shared by every trainer's ``curve.csv``.
EVAL_COLUMNS = [
    "eval_success",
    "eval_success_low",
    "eval_success_high",
    "eval_safe_success",
    "eval_safe_success_low",
    "eval_safe_success_high",
    "eval_collisions",
    "eval_effort",
    "eval_formation_error_peak",
    "eval_min_clearance",
]

CURVE_COLUMNS = [
    "env_steps",
    "decisions",
    "wall_s",
    *EVAL_COLUMNS,
    "train_episodes",
    "train_success",
    "train_safe_success",
    "train_collisions",
    "team_return",
    "policy_loss",
    "value_loss",
    "entropy_loss",
    "approx_kl",
    "std",
]


@dataclasses.dataclass
class TrainConfig:
    """What a run does. Defaults: the settings of the committed runs (the docs' Training page).

    Mode ``steer`` (the policy turns and scales the law's avoidance term zeta_i, where the
    law's deadlocks are), an effort weight of 2e-3 (the family's 1e-4 let turning a wound-up
    zeta cost little), and the levers that PPO on continuous control is known to need: a 0.1 s decision
    period (``action_repeat`` 10, so gamma 0.995 looks 20 s ahead instead of 2 s), in mode
    ``residual`` a residual of at most ``residual_scale`` m/s (the paper's own command is about
    0.8 m/s, u_max is 10 m/s), exploration noise ``exp(log_std_init)`` action units, running
    observation normalisation.
    """

    family: str = "random_n4_v0"
    mode: str = "steer"
    shield: str = "cbf"
    steps: int = 50_000_000
    seed: int = 0
    residual_scale: float = 2.0
    action_repeat: int = 10
    num_envs: int = 32
    n_steps: int = 64
    batch_size: int = 2048
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.995
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    log_std_init: float = -0.5
    residual_gate: float = 0.9
    success_tol: float = 1e-3
    net_arch: tuple[int, ...] = (64, 64)
    clip_obs: float = 10.0
    eval_every: int = 2_000_000
    eval_episodes: int = 50
    max_minutes: float = 0.0
    threads: int = 1
    #: The cbf shield's margin, m (None: the env's 0.1).
    cbf_margin: float | None = None
    #: Added to every robot's reward on the decision that ends an episode in safe success
    #: (the env's ``safe_success``: converged to ``success_tol``, clear of the obstacles and in
    #: formation by the family's limits).
    safe_bonus: float = 0.0
    #: formation-server(s) to run the training envs on (``"host:port"``, or comma-separated
    #: several); None: in process. Evaluations run in process.
    env_address: str | None = None
    #: Overrides of the family's reward weights while training (``{"effort": 1e-3}``); the
    #: evaluations use the bench's metrics, not rewards.
    reward: dict[str, float] = dataclasses.field(default_factory=lambda: {"effort": 2e-3})

    def training_source(self) -> Any:
        """The family trained on: ``family``, with ``reward`` applied to its weights."""
        if not self.reward:
            return self.family
        from formation_gym.scenarios import Family, load_source

        fam = load_source(self.family)
        if not isinstance(fam, Family):
            raise ValueError(f"family: {self.family!r} is a scenario, not a family")
        spec = json.loads(fam.to_json())
        spec["reward"] = {**spec.get("reward", {}), **self.reward}
        return Family.from_json(json.dumps(spec))

    def env_options(self) -> dict[str, Any]:
        """The env options of training, of the checkpoint and of its evaluation."""
        opts: dict[str, Any] = {"mode": self.mode, "shield": self.shield, "action_repeat": self.action_repeat}
        if self.success_tol != 1e-2:  # the env's default
            opts["success_tol"] = self.success_tol
        if self.mode == "residual":
            opts["residual_scale"] = self.residual_scale
        if self.cbf_margin is not None:
            opts["cbf_margin"] = self.cbf_margin
        slots = neighbour_bound(self.family)
        if slots is not None:
            opts["neighbour_slots"] = slots
        return opts


def _family_spec(family: Any) -> dict[str, Any] | None:
    """The family's spec as a dict, or None for a scenario."""
    from formation_gym.scenarios import Family, load_source

    fam = family if isinstance(family, Family) else load_source(family)
    return json.loads(fam.to_json()) if isinstance(fam, Family) else None


def _fixed(count: Any) -> bool:
    return isinstance(count, int) or (isinstance(count, list) and count[0] == count[1])


def neighbour_bound(family: Any) -> int | None:
    """For a family whose robot or obstacle count varies, the most neighbours any of its
    graphs can give a robot (the observation's ``neighbour_slots``); None for a fixed-shape
    family or a scenario (their envs already have one observation size)."""
    spec = _family_spec(family)
    if spec is None or (_fixed(spec["agents"]) and _fixed(spec["obstacles"]["count"])):
        return None
    n_max = spec["agents"] if isinstance(spec["agents"], int) else spec["agents"][1]
    cap = n_max - 1
    bound = {"complete": cap, "ring": min(cap, 2), "path": min(cap, 2)}
    g = spec["graph"]
    return max(bound.get(k, min(cap, max(2, g.get("max_degree", 4)))) for k in g["kinds"])


#: Layouts drawn to estimate how often a family draws each (N, m) shape (seeds 0..SHAPE_DRAWS-1:
#: the shapes only, neither the curve's nor the held-out layouts).
SHAPE_DRAWS = 1000


def shapes_of(family: Any) -> list[tuple[Any, float]]:
    """The fixed-shape families of a family's (N, m) shapes, with the fraction of its layouts
    (out of ``SHAPE_DRAWS`` draws) that have each: the family's spec with ``agents`` and
    ``obstacles.count`` fixed, named ``<family>_n<N>_m<m>``. A fixed-shape family is its own
    only shape, and so is a scenario."""
    from formation_gym.scenarios import Family, load_source

    fam = family if isinstance(family, Family) else load_source(family)
    if not isinstance(fam, Family):
        return [(fam, 1.0)]
    spec = json.loads(fam.to_json())
    if _fixed(spec["agents"]) and _fixed(spec["obstacles"]["count"]):
        return [(fam, 1.0)]
    counts: dict[tuple[int, int], int] = {}
    corridor = spec["obstacles"]["kind"] == "corridor"
    for seed in range(SHAPE_DRAWS):
        sc, _ = fam.sample(seed)
        m = sc.num_obstacles // 2 if corridor else sc.num_obstacles
        counts[(sc.num_agents, m)] = counts.get((sc.num_agents, m), 0) + 1
    out = []
    for (n, m), c in sorted(counts.items()):
        v = json.loads(json.dumps(spec))
        v["family"], v["agents"] = f"{spec['family']}_n{n}_m{m}", n
        v["obstacles"]["count"] = m
        out.append((Family.from_json(json.dumps(v)), c / SHAPE_DRAWS))
    return out


def split_envs(weights: list[float], total: int) -> list[int]:
    """``total`` envs over shapes in proportion to ``weights``, at least one each (largest
    remainders first, ties to the earlier shape).

    Example:
        >>> split_envs([0.5, 0.3, 0.2], 10)
        [5, 3, 2]
        >>> split_envs([0.9, 0.05, 0.05], 4)
        [2, 1, 1]
    """
    if total < len(weights):
        raise ValueError(f"num_envs: {total} envs cannot cover the family's {len(weights)} shapes (one env each)")
    share = [w / sum(weights) * (total - len(weights)) for w in weights]
    counts = [1 + math.floor(x) for x in share]
    order = sorted(range(len(weights)), key=lambda i: (-(share[i] - math.floor(share[i])), i))
    for i in order[: total - sum(counts)]:
        counts[i] += 1
    return counts


def _policy_arrays(model, venv_norm) -> dict[str, np.ndarray]:
    """The actor and the normaliser statistics as NumPy arrays (the checkpoint's contents)."""
    import torch

    pol = model.policy
    linears = [m for m in pol.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    arrays: dict[str, np.ndarray] = {}
    for i, lin in enumerate(linears):
        arrays[f"pi.{i}.weight"] = lin.weight.detach().cpu().numpy().copy()
        arrays[f"pi.{i}.bias"] = lin.bias.detach().cpu().numpy().copy()
    arrays["action.weight"] = pol.action_net.weight.detach().cpu().numpy().copy()
    arrays["action.bias"] = pol.action_net.bias.detach().cpu().numpy().copy()
    arrays["log_std"] = pol.log_std.detach().cpu().numpy().copy()
    arrays["obs_mean"] = venv_norm.obs_rms.mean.copy()
    arrays["obs_var"] = venv_norm.obs_rms.var.copy()
    return arrays


def _ckpt_config(cfg: TrainConfig, venv_norm, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": "formation-gym checkpoint v1",
        "family": cfg.family,
        "env_options": cfg.env_options(),
        "policy": {"layers": len(cfg.net_arch), "activation": "tanh", "net_arch": list(cfg.net_arch)},
        "normalizer": {"clip_obs": float(venv_norm.clip_obs), "epsilon": float(venv_norm.epsilon)},
        "residual_gate": _gate_config(cfg, venv_norm),
        "train": dataclasses.asdict(cfg),
        **extra,
    }


def _gate_config(cfg: TrainConfig, venv_norm) -> dict[str, Any] | None:
    raw = venv_norm.venv
    if raw.residual_gate <= 0:
        return None
    return {"u_max": raw.u_max, "residual_scale": raw.residual_scale, "beta": raw.residual_gate}


def evaluate(policy, cfg: TrainConfig, episodes: int, seed: int, name: str = "policy"):
    """Bench rows of a NumPy policy on ``episodes`` layouts from ``seed`` (the bench's success)."""
    from formation_gym import bench

    options = {k: v for k, v in cfg.env_options().items() if k not in ("mode", "shield")}
    ctrl = bench.PolicyController(name, policy, shield=cfg.shield, mode=cfg.mode, options=options)
    return bench.run([cfg.family], [ctrl], episodes=episodes, seed=seed, workers=1, progress=False)


def reference_levels(cfg: TrainConfig, episodes: int, seed: int) -> dict[str, dict]:
    """Summaries of the ``REFERENCES`` controllers on the curve's layouts."""
    from formation_gym import bench

    res = bench.run([cfg.family], list(REFERENCES), episodes=episodes, seed=seed, workers=1, progress=False)
    return {s["controller"]: s for s in res.summary()}


def make_vec_env(cfg: TrainConfig, num_threads: int = 1):
    """The training env of ``cfg``: a ``SafeVecEnv`` on a fixed-shape family, a
    ``ShapeMixVecEnv`` of one per shape (``shapes_of``, envs by ``split_envs``) otherwise."""
    from formation_gym.train.shapes import SafeVecEnv, ShapeMixVecEnv

    gate = cfg.residual_gate if cfg.mode == "residual" else 0.0
    kw: dict[str, Any] = dict(
        num_threads=num_threads, copy=False, residual_gate=gate, safe_bonus=cfg.safe_bonus, env_address=cfg.env_address
    )
    shapes = shapes_of(cfg.training_source())
    if len(shapes) == 1:
        return SafeVecEnv(shapes[0][0], cfg.num_envs, **kw, **cfg.env_options())
    counts = split_envs([w for _, w in shapes], cfg.num_envs)
    return ShapeMixVecEnv([SafeVecEnv(f, b, **kw, **cfg.env_options()) for (f, _), b in zip(shapes, counts)])


def train(cfg: TrainConfig, out: str, *, progress: bool = True) -> dict[str, Any]:
    """Trains, evaluates and writes ``OUT/``: ``checkpoint/`` (best on the curve's layouts),
    ``last/``, ``curve.csv``, ``learning_curve.png``, ``run.json``; returns ``run.json``'s dict.

    Example:
        >>> from formation_gym.train import TrainConfig, train
        >>> run = train(TrainConfig(steps=20_000, eval_every=10_000, eval_episodes=2), "runs/t")  # doctest: +SKIP
    """
    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.vec_env import VecNormalize
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("training needs stable-baselines3 and torch: pip install 'formation-gym[train]'") from e
    from tqdm import tqdm

    torch.set_num_threads(max(1, cfg.threads))
    os.makedirs(out, exist_ok=True)
    t_start = time.time()
    levels = reference_levels(cfg, cfg.eval_episodes, EVAL_SEED)

    raw = make_vec_env(cfg)
    venv = VecNormalize(raw, norm_obs=True, norm_reward=True, clip_obs=cfg.clip_obs, gamma=cfg.gamma)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=cfg.n_steps,
        batch_size=min(cfg.batch_size, cfg.n_steps * raw.num_envs),  # a small smoke run: one minibatch
        n_epochs=cfg.n_epochs,
        learning_rate=cfg.learning_rate,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm,
        policy_kwargs={
            "net_arch": {"pi": list(cfg.net_arch), "vf": list(cfg.net_arch)},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": cfg.log_std_init,
        },
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )
    env_steps_per_call = cfg.num_envs * cfg.action_repeat  # env steps of one VecEnv step (upper bound)
    total_timesteps = max(1, math.ceil(cfg.steps / env_steps_per_call)) * raw.num_envs
    rows: list[dict[str, Any]] = []
    best: dict[str, Any] = {"success": -1.0, "safe_success": -1.0}
    deadline = t_start + 60 * cfg.max_minutes if cfg.max_minutes > 0 else math.inf
    bar = tqdm(total=cfg.steps, unit="step", unit_scale=True, disable=not progress, desc=f"train seed {cfg.seed}")

    def env_steps() -> int:
        # Decisions taken so far, in env steps (a decision near an episode's end may be shorter).
        return raw.stats["decisions"] * cfg.action_repeat

    def eval_row() -> dict[str, Any]:
        arrays = _policy_arrays(model, venv)
        pol = _ckpt.CheckpointPolicy(arrays, _ckpt_config(cfg, venv, {}))
        res = evaluate(pol, cfg, cfg.eval_episodes, EVAL_SEED)
        s = res.summary()[0]
        lv = model.logger.name_to_value
        n_ep = raw.stats["episodes"]
        recent = raw.team_returns[-max(1, cfg.num_envs) :]
        row = {
            "env_steps": env_steps(),
            "decisions": raw.stats["decisions"],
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
            "train_episodes": n_ep,
            "train_success": raw.stats["successes"] / n_ep if n_ep else float("nan"),
            "train_safe_success": raw.stats["safe_successes"] / n_ep if n_ep and raw.counts_safe else float("nan"),
            "train_collisions": raw.stats["collisions"],
            "team_return": float(np.mean(recent)) if recent else float("nan"),
            "policy_loss": lv.get("train/policy_gradient_loss", float("nan")),
            "value_loss": lv.get("train/value_loss", float("nan")),
            "entropy_loss": lv.get("train/entropy_loss", float("nan")),
            "approx_kl": lv.get("train/approx_kl", float("nan")),
            "std": float(np.exp(arrays["log_std"]).mean()),
        }
        # The objective first (avoid while keeping the formation), then success; among trained
        # policies (the untrained network at 0 steps is on the curve, not a candidate).
        key = (row["eval_safe_success"], row["eval_success"])
        if row["env_steps"] > 0 and key >= (best["safe_success"], best["success"]):
            best.update(
                safe_success=row["eval_safe_success"],
                success=row["eval_success"],
                env_steps=row["env_steps"],
                arrays=arrays,
            )
        return row

    class Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_eval = 0

        def _on_step(self) -> bool:
            return time.time() < deadline

        def _on_rollout_end(self) -> None:
            bar.n = min(env_steps(), cfg.steps)
            n_ep = raw.stats["episodes"]
            bar.set_postfix(
                success=f"{raw.stats['successes'] / n_ep:.2f}" if n_ep else "-",
                safe=f"{raw.stats['safe_successes'] / n_ep:.2f}" if n_ep and raw.counts_safe else "-",
                eval=f"{rows[-1]['eval_success']:.2f}/{rows[-1]['eval_safe_success']:.2f}" if rows else "-",
                refresh=False,
            )
            bar.refresh()

        def _on_rollout_start(self) -> None:
            # After a PPO update (the losses are in the logger), before the next rollout.
            if env_steps() >= self.next_eval:
                rows.append(eval_row())
                _write_curve(out, rows)
                self.next_eval += cfg.eval_every

    model.learn(
        total_timesteps=total_timesteps, callback=Progress(), log_interval=2**62
    )  # never dump: losses stay in the logger
    rows.append(eval_row())
    bar.n = min(env_steps(), cfg.steps)
    bar.close()
    train_wall = time.time() - t_start
    _write_curve(out, rows)

    eval_seeds = set(range(EVAL_SEED, EVAL_SEED + cfg.eval_episodes))
    heldout = set(range(HELDOUT_SEED, HELDOUT_SEED + HELDOUT_EPISODES))
    seen_eval = sorted(raw.layout_seeds & (eval_seeds | heldout))
    if seen_eval:
        raise RuntimeError(f"training saw evaluation layouts {seen_eval[:5]}: seeds overlap")
    stats = dict(raw.stats)
    extra = {
        "stats": stats,
        "training_layouts": getattr(raw, "layouts", len(raw.layout_seeds)),
        "eval_layouts_seen_in_training": 0,
        "env_steps": env_steps(),
        "wall_s": round(train_wall, 1),
        "env_steps_per_s": round(env_steps() / train_wall, 1),
        "agent_decisions_per_s": round(model.num_timesteps / train_wall, 1),
    }
    return finish_run(
        out,
        cfg,
        dataclasses.asdict(cfg),
        extra,
        _policy_arrays(model, venv),
        best,
        levels,
        rows,
        lambda e: _ckpt_config(cfg, venv, e),
    )


def finish_run(
    out: str,
    cfg: Any,
    config: dict,
    extra: dict,
    last: dict,
    best: dict,
    levels: dict,
    rows: list[dict],
    checkpoint_config: Callable[[dict], dict],
) -> dict:
    """A trainer's outputs in ``out``: ``last/`` (the policy ``last``) and ``checkpoint/`` (the
    best one on the curve), each with ``checkpoint_config(extra)``; ``run.json`` (the settings
    ``config``, the run's figures ``extra``, the choice of the best, the reference controllers'
    levels on the curve's layouts, the last curve row) and the learning-curve figure."""
    _ckpt.save_arrays(os.path.join(out, "last"), last, checkpoint_config(extra))
    best_extra = dict(
        extra,
        selected_at_env_steps=best["env_steps"],
        selected_eval_success=best["success"],
        selected_eval_safe_success=best["safe_success"],
    )
    _ckpt.save_arrays(os.path.join(out, "checkpoint"), best["arrays"], checkpoint_config(best_extra))
    run = {
        "config": config,
        "env_options": cfg.env_options(),
        **extra,
        "best": {
            "env_steps": best["env_steps"],
            "eval_success": best["success"],
            "eval_safe_success": best["safe_success"],
        },
        "levels": {
            c: {
                "success": s["success_rate"][0],
                "safe_success": s["safe_success_rate"][0],
                "control_effort": s["control_effort"][0],
                "formation_error_peak": s["formation_error_peak"][0],
            }
            for c, s in levels.items()
        },
        "eval_seeds": [EVAL_SEED, EVAL_SEED + cfg.eval_episodes - 1],
        "heldout_seeds": [HELDOUT_SEED, HELDOUT_SEED + HELDOUT_EPISODES - 1],
        "curve": rows[-1],
    }
    with open(os.path.join(out, "run.json"), "w", encoding="utf-8") as f:
        json.dump(run, f, indent=1, default=float)
        f.write("\n")
    with contextlib.suppress(ImportError):  # matplotlib (the train extra has it): no plot without it
        plot_curves([out], os.path.join(out, "learning_curve.png"))
    return run


def _write_curve(out: str, rows: list[dict], columns: list[str] = CURVE_COLUMNS) -> None:
    tmp = os.path.join(out, "curve.csv.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({c: r[c] for c in columns})
    os.replace(tmp, os.path.join(out, "curve.csv"))


def read_curve(path: str) -> list[dict[str, float]]:
    """The rows of a ``curve.csv`` as floats."""
    with open(path, newline="", encoding="utf-8") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def plot_curves(runs: list[str], path: str, title: str | None = None) -> None:
    """``learning_curve.png``: the curve's success, safe success and control effort against env
    steps and wall time for the run folders ``runs`` (one line each), with the reference
    controllers' levels on the same layouts (a run that predates safe success has no such line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("eval_success", "success", "bench success (curve's layouts)"),
        ("eval_safe_success", "safe_success", "bench safe success (curve's layouts)"),
        ("eval_effort", "control_effort", "control effort (curve's layouts)"),
    )
    fig, axes = plt.subplots(3, 2, figsize=(11, 10), constrained_layout=True)
    levels: dict[str, dict] = {}
    for d in runs:
        curve = read_curve(os.path.join(d, "curve.csv"))
        with open(os.path.join(d, "run.json"), encoding="utf-8") as f:
            run = json.load(f)
        levels = run["levels"]
        label = f"{os.path.basename(os.path.normpath(d))}"
        start = run["config"].get("start", [0.0, 0.0]) if "config" in run else [0.0, 0.0]
        for col, x in enumerate(("env_steps", "wall_s")):
            xs = [r[x] / (1e6 if x == "env_steps" else 60) for r in curve]
            for row, (key, _, _) in enumerate(panels):
                ys = [r.get(key, math.nan) for r in curve]
                axes[row, col].plot(xs, ys, marker="o", ms=3, label=label)
                if any(start) and curve:
                    # An ARS run's iteration 0 is the fixed action it started from: a hand rule.
                    rule = f"iteration 0: the fixed rule a = ({start[0]:g}, {start[1]:g}), not learned"
                    seen = rule in axes[row, col].get_legend_handles_labels()[1]
                    axes[row, col].plot(xs[:1], ys[:1], "k*", ms=11, zorder=5, label=None if seen else rule)
    styles = dict(zip(REFERENCES, ("--", "-.", ":", (0, (1, 4)))))
    for col in range(2):
        for name, style in styles.items():
            for row, (_, level, _) in enumerate(panels):
                if level in levels.get(name, {}):
                    axes[row, col].axhline(levels[name][level], color="k", ls=style, lw=1, label=name)
        for row, (_, _, ylabel) in enumerate(panels):
            axes[row, col].set_ylabel(ylabel)
            axes[row, col].set_xlabel("env steps (millions)" if col == 0 else "wall time (min)")
            axes[row, col].grid(alpha=0.3)
            if row < 2:
                axes[row, col].set_ylim(-0.02, 1.02)
        axes[2, col].set_yscale("log")
    axes[1, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
