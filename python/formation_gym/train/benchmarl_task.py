"""BenchMARL: formation_v0 as a BenchMARL task, run by BenchMARL's own ``Experiment``.

``FormationTask`` is BenchMARL's task enum for this environment (``FormationTask.RANDOM_N4_V0``,
``PAPER_FIG1_V0``, ``PAPER_FIG2_V0``); each member builds a ``FormationTaskClass`` whose envs are
``BatchedEnv`` (already batched, so BenchMARL steps them without ``SerialEnv``). A task's config
(``benchmarl_conf/<task>.yaml`` beside this module, or a dict) holds the env options (``mode``,
``shield``, ``action_repeat``, ...) and optional ``reward`` weight overrides of the family. The
defaults are those of the SB3 runs (steer, cbf shield, a 0.1 s decision period, success held
to 1e-3 m, effort weight 2e-3), so the results compare.

Families whose robot count varies (``corridor_v0``, ``random_dense_v0``, ...) are not tasks:
BenchMARL's models have a fixed number of agents and a fixed observation size. ``random_n4_v0``
(4 robots, 3 obstacles, a new layout at every reset) is the training family.

``run(algorithm, task, ...)`` runs MAPPO, IPPO or MASAC through ``Experiment`` with BenchMARL's
own YAML defaults, offline (csv logger, no rendering); ``export(experiment, out)`` writes the
actor as the checkpoint the bench runs in NumPy (``formation_gym.train.checkpoint``), so a
BenchMARL policy is evaluated exactly as the SB3 ones::

    python -m formation_gym.train.benchmarl_task mappo --task random_n4_v0 --frames 5e6 --out runs/mappo
    formation-gym bench random_n4_v0 --episodes 200 --seed 1000000 --controllers policy:runs/mappo/checkpoint

Needs the ``benchmarl`` extra (``pip install 'formation-gym[benchmarl]'``).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from formation_gym.train.torchrl_env import GROUP

try:
    with warnings.catch_warnings():
        # torchrl 0.11.1 deprecates its own weight updaters when BenchMARL imports its collectors
        # (third party; nothing a user of this module can change).
        warnings.filterwarnings("ignore", "Creating .* which inherits from WeightUpdaterBase", DeprecationWarning)
        from benchmarl.environments.common import Task, TaskClass
        from benchmarl.experiment.callback import Callback
except ImportError as e:  # pragma: no cover - depends on the environment
    raise ImportError("the BenchMARL task needs benchmarl: pip install 'formation-gym[benchmarl]'") from e

__all__ = ["FormationTask", "FormationTaskClass", "Progress", "ALGORITHMS"]
__all__ += ["experiment", "run", "export", "task_config"]

CONF_DIR = Path(__file__).parent / "benchmarl_conf"

#: Keys of a task config that are not env options.
_TASK_KEYS = ("scenario", "reward")


def task_config(task: str) -> dict[str, Any]:
    """The config of ``task`` (``random_n4_v0``, ...) from ``benchmarl_conf/<task>.yaml``."""
    from benchmarl.utils import _read_yaml_config

    path = CONF_DIR / f"{task.lower()}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in CONF_DIR.glob("*.yaml"))
        raise ValueError(f"task: no config for {task!r} (known: {', '.join(known)})")
    return _read_yaml_config(str(path))


def _source(config: dict[str, Any]) -> Any:
    """The scenario or family of a task config, with its ``reward`` overrides applied."""
    from formation_gym.scenarios import Family, load_source

    src = load_source(config["scenario"])
    reward = config.get("reward") or {}
    if not reward:
        return src
    spec = json.loads(src.to_json())
    spec["reward"] = {**spec.get("reward", {}), **reward}
    return (Family if isinstance(src, Family) else type(src)).from_json(json.dumps(spec))


#: The clip of standardised observations (the SB3 runs' ``clip_obs``) and the reward scale.
OBS_CLIP = 10.0
REWARD_SCALE = 0.01
_STATS: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def torch_tensor(x: np.ndarray):
    import torch

    return torch.as_tensor(np.asarray(x, np.float32))


def observation_stats(config: dict[str, Any], envs: int = 16, seed: int = 2**40) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std of the observations over one episode of ``envs`` layouts of the
    task driven by the paper's law (a zero action in modes residual and steer; in mode replace
    the robots stay put), from seed ``seed`` (far from the bench's evaluation seeds). Features
    that do not vary get std 1. Deterministic, and cached per config."""
    key = json.dumps(config, sort_keys=True)
    if key not in _STATS:
        from formation_gym.batch import BatchEnv

        options = {k: v for k, v in config.items() if k not in _TASK_KEYS}
        env = BatchEnv(_source(config), envs, num_threads=1, autoreset="disabled", **options)
        obs, _ = env.reset(seed=seed)
        rows = [obs.copy()]
        zeros = np.zeros((envs, len(env.agents), 2))
        live = np.ones(envs, bool)
        while live.any():
            obs, _, term, trunc, _ = env.step(zeros)
            rows.append(obs[live].copy())
            live &= ~(term | trunc)
            if live.any() and (~live).any():
                env.reset(mask=~live)  # an ended env starts a new layout; only live ones count
        x = np.concatenate([r.reshape(-1, r.shape[-1]) for r in rows]).astype(np.float64)
        std = x.std(axis=0)
        _STATS[key] = (x.mean(axis=0), np.where(std > 1e-6, std, 1.0))
    return _STATS[key]


class FormationTaskClass(TaskClass):
    """A formation_v0 task for BenchMARL (its ``TaskClass`` contract)."""

    def env_options(self) -> dict[str, Any]:
        """The env options of the task (its config less ``scenario`` and ``reward``)."""
        return {k: v for k, v in self.config.items() if k not in _TASK_KEYS}

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any) -> Callable:
        if not continuous_actions:
            raise ValueError("formation_v0 has continuous actions only (set prefer_continuous_actions)")
        from formation_gym.train.torchrl_env import BatchedEnv

        config = copy.deepcopy(self.config)
        options = self.env_options()

        def make():
            env = BatchedEnv(_source(config), num_envs, device=device, **options)
            env.set_seed(seed)
            return env

        return make

    def get_env_transforms(self, env) -> list:
        # Observations standardised by fixed statistics (``observation_stats``: the paper's law
        # on the task's own layouts) and clipped, as the SB3 runs' normaliser does; without it
        # the wound-up zeta terms (up to hundreds of m/s) drove MAPPO's losses to NaN. Rewards
        # scaled to O(1) (collision and success weigh 500 and 50 in the family).
        from torchrl.envs import ClipTransform, ObservationNorm, RewardScaling

        mean, std = observation_stats(self.config)
        key = (GROUP, "observation")
        return [
            ObservationNorm(loc=torch_tensor(mean), scale=torch_tensor(std), in_keys=[key], standard_normal=True),
            ClipTransform(in_keys=[key], low=-OBS_CLIP, high=OBS_CLIP),
            RewardScaling(loc=0.0, scale=REWARD_SCALE, in_keys=[(GROUP, "reward")]),
        ]

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env) -> bool:
        return False

    def max_steps(self, env) -> int:
        return env.max_steps

    def group_map(self, env) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env):
        from torchrl.data import Composite

        spec = env.full_observation_spec_unbatched
        return Composite({GROUP: Composite(observation=spec[GROUP, "observation"].clone(), shape=spec[GROUP].shape)})

    def info_spec(self, env):
        from torchrl.data import Composite

        spec = env.full_observation_spec_unbatched
        return Composite({GROUP: Composite(info=spec[GROUP, "info"].clone(), shape=spec[GROUP].shape)})

    def state_spec(self, env):
        from torchrl.data import Composite

        return Composite(state=env.full_observation_spec_unbatched["state"].clone())

    def action_spec(self, env):
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env):
        return None

    @staticmethod
    def env_name() -> str:
        return "formation"

    @staticmethod
    def log_info(batch) -> dict[str, float]:
        # Episode outcomes over the episodes that ended in the batch.
        done = batch.get(("next", "done")).squeeze(-1)
        if not bool(done.any()):
            return {}
        info = batch.get(("next", "info"))
        out = {f"formation/{k}": float(info.get(k).squeeze(-1)[done].float().mean()) for k in ("success", "collision")}
        out["formation/episode_length"] = float(info.get("episode_length").squeeze(-1)[done].float().mean())
        return out


class FormationTask(Task):
    """The formation_v0 tasks: the fixed-size family and the paper's two scenarios."""

    RANDOM_N4_V0 = None
    PAPER_FIG1_V0 = None
    PAPER_FIG2_V0 = None

    @staticmethod
    def associated_class():
        return FormationTaskClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        # The configs live in this package, not in BenchMARL's conf tree.
        if path is None:
            return self.get_task(config=task_config(self.name))
        from benchmarl.utils import _read_yaml_config

        return self.get_task(config=_read_yaml_config(path))


ALGORITHMS = ("mappo", "ippo", "masac")

#: Offline defaults for an experiment (BenchMARL's own YAML otherwise).
_OFFLINE = {"loggers": ["csv"], "render": False, "create_json": True}


def experiment(
    algorithm: str = "mappo",
    task: str = "random_n4_v0",
    *,
    seed: int = 0,
    out: str = "benchmarl_runs",
    frames: int | None = None,
    task_overrides: dict[str, Any] | None = None,
    overrides: dict[str, Any] | None = None,
    algorithm_overrides: dict[str, Any] | None = None,
    num_cells: list[int] | None = None,
    callbacks: list | None = None,
):
    """A BenchMARL ``Experiment`` of ``algorithm`` on ``task``: BenchMARL's YAML defaults for the
    algorithm, the MLP models and the experiment, made offline (csv logs, no rendering, a JSON
    of results), with ``overrides`` of ``ExperimentConfig`` fields and ``algorithm_overrides``
    of the algorithm's, the task config amended by ``task_overrides``. ``frames`` sets
    ``max_n_frames``; ``num_cells`` the hidden layers of actor and critic."""
    from benchmarl.algorithms import IppoConfig, MappoConfig, MasacConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    configs = {"mappo": MappoConfig, "ippo": IppoConfig, "masac": MasacConfig}
    if algorithm not in configs:
        raise ValueError(f"algorithm: must be one of {', '.join(ALGORITHMS)}, got {algorithm!r}")
    algo = configs[algorithm].get_from_yaml()
    for k, v in (algorithm_overrides or {}).items():
        if not hasattr(algo, k):
            raise ValueError(f"algorithm_overrides: {algorithm} has no field {k!r}")
        setattr(algo, k, v)
    exp = ExperimentConfig.get_from_yaml()
    settings = {**_OFFLINE, **(overrides or {})}
    if frames is not None:
        settings["max_n_frames"] = int(frames)
    for k, v in settings.items():
        if not hasattr(exp, k):
            raise ValueError(f"overrides: ExperimentConfig has no field {k!r}")
        setattr(exp, k, v)
    os.makedirs(out, exist_ok=True)
    exp.save_folder = os.path.abspath(out)
    name = task.upper()
    if name not in FormationTask.__members__:
        raise ValueError(
            f"task: must be one of {', '.join(m.lower() for m in FormationTask.__members__)}, got {task!r}"
        )
    config = {**task_config(name), **(task_overrides or {})}
    model = MlpConfig.get_from_yaml()
    critic = MlpConfig.get_from_yaml()
    if num_cells is not None:
        model.num_cells = list(num_cells)
        critic.num_cells = list(num_cells)
    return Experiment(
        task=getattr(FormationTask, name).get_task(config=config),
        algorithm_config=algo,
        model_config=model,
        critic_model_config=critic,
        seed=seed,
        config=exp,
        callbacks=callbacks,
    )


def _actor_mlp(experiment) -> Any:
    """The MultiAgentMLP of the experiment's policy (the shared actor)."""
    from torchrl.modules import MultiAgentMLP

    nets = [m for m in experiment.policy.modules() if isinstance(m, MultiAgentMLP)]
    if len(nets) != 1:
        raise ValueError(f"export: expected one MultiAgentMLP in the policy, found {len(nets)}")
    return nets[0]


def export(experiment, out: str) -> str:
    """Writes the experiment's actor as a bench checkpoint in ``out`` (``policy.npz`` and
    ``config.json``) and returns the folder. The deterministic action is TanhNormal's: tanh of
    the location head (the first half of the MLP's output), for actions in [-1, 1]; the policy
    must share its parameters across robots (BenchMARL's default), as the bench runs one
    policy for every robot. The observation statistics of the task's transform become the
    checkpoint's normaliser (mean, variance, clip)."""
    from formation_gym.train import checkpoint

    mlp = _actor_mlp(experiment)
    if not mlp.share_params:
        raise ValueError("export: the policy has one network per robot; the checkpoint holds one shared policy")
    params = mlp.params.flatten_keys(".")
    names = [k for k in params.keys() if k.endswith(".weight")]  # noqa: SIM118 (a TensorDict)
    linear = sorted({k.rsplit(".", 1)[0] for k in names}, key=_layer_index)
    arrays: dict[str, np.ndarray] = {}
    for i, name in enumerate(linear[:-1]):
        arrays[f"pi.{i}.weight"] = _numpy(params[f"{name}.weight"])
        arrays[f"pi.{i}.bias"] = _numpy(params[f"{name}.bias"])
    w, b = _numpy(params[f"{linear[-1]}.weight"]), _numpy(params[f"{linear[-1]}.bias"])
    act = w.shape[0] // 2  # NormalParamExtractor: location first, then scale
    arrays["action.weight"], arrays["action.bias"] = w[:act], b[:act]
    task = experiment.task
    mean, std = observation_stats(task.config)
    arrays["obs_mean"], arrays["obs_var"] = mean, std**2
    arrays["log_std"] = np.zeros(act)  # not used by the deterministic action
    activation = _activation(mlp)
    env_options = {k: v for k, v in task.config.items() if k not in _TASK_KEYS}
    config = {
        "format": "formation-gym checkpoint v1",
        "family": task.config["scenario"],
        "env_options": env_options,
        "policy": {"layers": len(linear) - 1, "activation": activation, "squash": "tanh"},
        "normalizer": {"clip_obs": OBS_CLIP, "epsilon": 0.0},
        "train": {
            "library": "benchmarl",
            "algorithm": experiment.algorithm_name,
            "seed": experiment.seed,
            "reward": task.config.get("reward") or {},
            "frames": int(experiment.total_frames),
            "iterations": int(experiment.n_iters_performed),
        },
    }
    checkpoint.save_arrays(out, arrays, config)
    return out


def _layer_index(name: str) -> int:
    return int(name.rsplit(".", 1)[-1]) if name.rsplit(".", 1)[-1].isdigit() else -1


def _numpy(t) -> np.ndarray:
    x = t.detach().cpu().numpy()
    return x[0] if x.ndim and x.shape[0] == 1 and x.ndim > 1 else x


def _activation(mlp) -> str:
    import torch

    kinds = {type(m) for m in mlp.modules()}
    if torch.nn.Tanh in kinds:
        return "tanh"
    if torch.nn.ReLU in kinds:
        return "relu"
    raise ValueError(
        f"export: the checkpoint runs tanh or relu networks, the policy has {sorted(k.__name__ for k in kinds)}"
    )


class _TimeUp(KeyboardInterrupt):
    """Raised by ``Progress`` to end an experiment at its wall-time budget (a KeyboardInterrupt,
    so that BenchMARL closes it as a user stop, not as a failure)."""


class Progress(Callback):
    """Records each iteration (frames, wall time, the episodes that ended: success and
    collision rates) and each evaluation; ends the run past ``max_minutes`` (0: no limit)."""

    def __init__(self, max_minutes: float = 0.0):
        super().__init__()
        self.t0 = time.time()
        self.deadline = self.t0 + 60 * max_minutes if max_minutes > 0 else float("inf")
        self.rows: list[dict[str, Any]] = []
        self._last: dict[str, Any] = {}

    def on_batch_collected(self, batch):
        info = FormationTaskClass.log_info(batch)
        self._last = {
            "frames": int(self.experiment.total_frames),
            "wall_s": round(time.time() - self.t0, 2),
            "episodes_success": info.get("formation/success", float("nan")),
            "episodes_collision": info.get("formation/collision", float("nan")),
            "eval_success": float("nan"),
        }
        self.rows.append(self._last)

    def on_evaluation_end(self, rollouts):
        ends = [r.get(("next", "info", "success"))[r.get(("next", "done")).squeeze(-1)] for r in rollouts]
        ended = [e.float() for e in ends if e.numel()]
        if ended and self._last:
            self._last["eval_success"] = float(_cat(ended).mean())

    def on_train_end(self, training_td, group):
        if time.time() > self.deadline:
            raise _TimeUp()


def _cat(xs):
    import torch

    return torch.cat([x.reshape(-1) for x in xs])


def run(
    algorithm: str = "mappo",
    task: str = "random_n4_v0",
    *,
    out: str,
    seed: int = 0,
    max_minutes: float = 0.0,
    **kwargs: Any,
) -> dict[str, Any]:
    """Runs an experiment to its ``max_n_frames`` (or ``max_minutes`` of wall time) and exports
    its actor to ``OUT/checkpoint``; writes ``OUT/curve.csv`` (per iteration: frames, wall time,
    success and collision rates of the episodes that ended, the evaluation's success) and
    ``OUT/run.json`` (frames, iterations, wall time, frames/s, BenchMARL's folder)."""
    import csv

    progress = Progress(max_minutes)
    exp = experiment(algorithm, task, seed=seed, out=out, callbacks=[progress], **kwargs)
    t0 = time.time()
    with contextlib.suppress(_TimeUp):  # Experiment.run closed the experiment; its policy is as trained so far
        exp.run()
    wall = time.time() - t0
    path = export(exp, os.path.join(out, "checkpoint"))
    with open(os.path.join(out, "curve.csv"), "w", newline="", encoding="utf-8") as f:
        fields = ["frames", "wall_s", "episodes_success", "episodes_collision", "eval_success"]
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(progress.rows)
    summary = {
        "library": "benchmarl",
        "algorithm": algorithm,
        "task": task,
        "seed": seed,
        "frames": int(exp.total_frames),
        "iterations": int(exp.n_iters_performed),
        "wall_s": round(wall, 1),
        "frames_per_s": round(exp.total_frames / wall, 1) if wall > 0 else None,
        "experiment_folder": str(exp.folder_name),
        "checkpoint": path,
        "task_config": exp.task.config,
        "experiment_overrides": kwargs.get("overrides") or {},
        "max_minutes": max_minutes,
    }
    with open(os.path.join(out, "run.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=1, default=str)
        f.write("\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m formation_gym.train.benchmarl_task",
        description="Run MAPPO, IPPO or MASAC on a formation_v0 task with BenchMARL; export a bench checkpoint.",
    )
    p.add_argument("algorithm", choices=ALGORITHMS)
    p.add_argument("--task", default="random_n4_v0", help="random_n4_v0 (default), paper_fig1_v0 or paper_fig2_v0")
    p.add_argument("--frames", type=float, default=3e6, help="max_n_frames (env steps x envs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="folder for BenchMARL's logs, run.json and checkpoint/")
    p.add_argument("--envs", type=int, default=None, help="envs per batch (on/off_policy_n_envs_per_worker)")
    p.add_argument("--frames-per-batch", type=float, default=None, help="collected frames per iteration")
    p.add_argument("--max-minutes", type=float, default=0.0, help="stop after this wall time (0: none)")
    p.add_argument("--torch-threads", type=int, default=1, help="torch intra-op threads (small MLPs: 1 is fastest)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an ExperimentConfig field (JSON)")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.torch_threads)
    overrides: dict[str, Any] = {}
    for item in a.set:
        k, _, v = item.partition("=")
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    on = a.algorithm != "masac"
    prefix = "on_policy" if on else "off_policy"
    if a.envs is not None:
        overrides[f"{prefix}_n_envs_per_worker"] = a.envs
    if a.frames_per_batch is not None:
        overrides[f"{prefix}_collected_frames_per_batch"] = int(a.frames_per_batch)
    summary = run(
        a.algorithm,
        a.task,
        out=a.out,
        seed=a.seed,
        frames=int(a.frames),
        max_minutes=a.max_minutes,
        overrides=overrides,
    )
    print(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
