"""Shared-parameter PPO (Stable-Baselines3) on a family, with held-out evaluation by the bench.

``train`` builds ``BatchVecEnv`` (B envs x k robots, one policy for all robots) behind SB3's
``VecNormalize`` (running observation and return normalisation), trains ``PPO("MlpPolicy")``
and, every ``eval_every`` env steps, runs the current deterministic policy in NumPy (the
checkpoint's own inference) through ``bench.run`` on ``eval_episodes`` fixed layouts (seeds
``EVAL_SEED`` ...), the bench's definition of success (converged to 1e-3 and held to the end).
The best policy on those layouts is ``OUT/checkpoint``, the last one ``OUT/last``; neither the
curve's layouts nor the bench's held-out ones (``HELDOUT_SEED`` ...) are ever trained on, and
``train`` checks it from the seeds of every training layout.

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
from typing import Any

import numpy as np

from formation_gym.train import checkpoint as _ckpt

__all__ = ["TrainConfig", "train", "EVAL_SEED", "HELDOUT_SEED", "CURVE_COLUMNS"]

#: First layout seed of the learning curve's evaluation (50 layouts by default).
EVAL_SEED = 2_000_000
#: First layout seed of the bench's held-out evaluation of a trained policy (200 layouts).
HELDOUT_SEED = 1_000_000
HELDOUT_EPISODES = 200

CURVE_COLUMNS = [
    "env_steps",
    "decisions",
    "wall_s",
    "eval_success",
    "eval_success_low",
    "eval_success_high",
    "eval_collisions",
    "eval_effort",
    "train_episodes",
    "train_success",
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
        return opts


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
    """Summaries of ``paper``, ``nominal_cbf`` and the zero residual + shield on the curve's layouts."""
    from formation_gym import bench

    res = bench.run([cfg.family], ["paper", "nominal_cbf"], episodes=episodes, seed=seed, workers=1, progress=False)
    out = {s["controller"]: s for s in res.summary()}
    return out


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

    from formation_gym.train.vec_env import BatchVecEnv

    torch.set_num_threads(max(1, cfg.threads))
    os.makedirs(out, exist_ok=True)
    t_start = time.time()
    levels = reference_levels(cfg, cfg.eval_episodes, EVAL_SEED)

    gate = cfg.residual_gate if cfg.mode == "residual" else 0.0
    raw = BatchVecEnv(
        cfg.training_source(),
        cfg.num_envs,
        num_threads=1,
        copy=False,
        residual_gate=gate,
        env_address=cfg.env_address,
        **cfg.env_options(),
    )
    k = raw.k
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
    best: dict[str, Any] = {"success": -1.0}
    deadline = t_start + 60 * cfg.max_minutes if cfg.max_minutes > 0 else math.inf
    bar = tqdm(total=cfg.steps, unit="step", unit_scale=True, disable=not progress, desc=f"train seed {cfg.seed}")

    def env_steps() -> int:
        # Decisions taken so far, in env steps (a decision near an episode's end may be shorter).
        return model.num_timesteps // k * cfg.action_repeat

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
            "eval_collisions": s["collision_rate"][0],
            "eval_effort": s["control_effort"][0],
            "train_episodes": n_ep,
            "train_success": raw.stats["successes"] / n_ep if n_ep else float("nan"),
            "train_collisions": raw.stats["collisions"],
            "team_return": float(np.mean(recent)) if recent else float("nan"),
            "policy_loss": lv.get("train/policy_gradient_loss", float("nan")),
            "value_loss": lv.get("train/value_loss", float("nan")),
            "entropy_loss": lv.get("train/entropy_loss", float("nan")),
            "approx_kl": lv.get("train/approx_kl", float("nan")),
            "std": float(np.exp(arrays["log_std"]).mean()),
        }
        if row["eval_success"] >= best["success"]:
            best.update(success=row["eval_success"], env_steps=row["env_steps"], arrays=arrays)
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
                eval=f"{rows[-1]['eval_success']:.2f}" if rows else "-",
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
        "training_layouts": len(raw.layout_seeds),
        "eval_layouts_seen_in_training": 0,
        "env_steps": env_steps(),
        "wall_s": round(train_wall, 1),
        "env_steps_per_s": round(env_steps() / train_wall, 1),
        "agent_decisions_per_s": round(model.num_timesteps / train_wall, 1),
    }
    _ckpt.save_arrays(os.path.join(out, "last"), _policy_arrays(model, venv), _ckpt_config(cfg, venv, extra))
    best_extra = dict(extra, selected_at_env_steps=best["env_steps"], selected_eval_success=best["success"])
    _ckpt.save_arrays(os.path.join(out, "checkpoint"), best["arrays"], _ckpt_config(cfg, venv, best_extra))
    run = {
        "config": dataclasses.asdict(cfg),
        "env_options": cfg.env_options(),
        **extra,
        "best": {"env_steps": best["env_steps"], "eval_success": best["success"]},
        "levels": {
            c: {"success": s["success_rate"][0], "control_effort": s["control_effort"][0]} for c, s in levels.items()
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


def _write_curve(out: str, rows: list[dict]) -> None:
    tmp = os.path.join(out, "curve.csv.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=CURVE_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({c: r[c] for c in CURVE_COLUMNS})
    os.replace(tmp, os.path.join(out, "curve.csv"))


def read_curve(path: str) -> list[dict[str, float]]:
    """The rows of a ``curve.csv`` as floats."""
    with open(path, newline="", encoding="utf-8") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def plot_curves(runs: list[str], path: str, title: str | None = None) -> None:
    """``learning_curve.png``: eval success and control effort vs env steps and wall time for
    the run folders ``runs`` (each line one seed), with the ``paper`` and ``nominal_cbf`` levels
    of the same layouts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    levels: dict[str, dict] = {}
    for d in runs:
        curve = read_curve(os.path.join(d, "curve.csv"))
        with open(os.path.join(d, "run.json"), encoding="utf-8") as f:
            run = json.load(f)
        levels = run["levels"]
        label = f"{os.path.basename(os.path.normpath(d))}"
        for col, x in enumerate(("env_steps", "wall_s")):
            xs = [r[x] / (1e6 if x == "env_steps" else 60) for r in curve]
            axes[0, col].plot(xs, [r["eval_success"] for r in curve], marker="o", ms=3, label=label)
            axes[1, col].plot(xs, [r["eval_effort"] for r in curve], marker="o", ms=3, label=label)
    for col in range(2):
        for name, style in (("paper", "--"), ("nominal_cbf", ":")):
            if name in levels:
                axes[0, col].axhline(levels[name]["success"], color="k", ls=style, lw=1, label=name)
                axes[1, col].axhline(levels[name]["control_effort"], color="k", ls=style, lw=1, label=name)
        axes[0, col].set_ylim(-0.02, 1.02)
        axes[0, col].set_ylabel("bench success (held-out layouts)")
        axes[1, col].set_ylabel("control effort (held-out layouts)")
        axes[1, col].set_yscale("log")
        for row in range(2):
            axes[row, col].set_xlabel("env steps (millions)" if col == 0 else "wall time (min)")
            axes[row, col].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
