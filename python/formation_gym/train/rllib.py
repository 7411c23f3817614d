"""RLlib (new API stack): PPO with one shared module for all robots, env runners as Ray actors.

The env of each runner is RLlib's ``ParallelPettingZooEnv`` over ``parallel_env``; its layout
stream is seeded from the run's seed and the runner's ``worker_index`` / ``vector_index``
(``copy_seed``), so the runners of a run never collect the same layouts (RLlib resets its envs
unseeded). Every agent maps to the module ``"shared"`` (parameter sharing, the local
observation). ``ray.init(address=...)`` joins a cluster: ``ray start --head --port=6379`` on one
machine, ``ray start --address=HEAD:6379`` on each other, then ``ray_address="HEAD:6379"``.

Example (needs ``pip install "ray[rllib]" torch``):
    >>> from formation_gym.train import rllib  # doctest: +SKIP
    >>> algo = rllib.config("random_n4_v0", seed=0, num_env_runners=2).build_algo()  # doctest: +SKIP
    >>> algo.train()["env_runners"]["num_env_steps_sampled"]  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

__all__ = ["ENV_NAME", "config", "make_env", "runner_layouts", "train"]

ENV_NAME = "formation_gym_parallel"


def make_env(env_config: Any):
    """The creator RLlib calls in every runner: ``ParallelPettingZooEnv(parallel_env(...))``
    with its layout stream seeded apart (``env_config``: ``scenario``, ``seed``, ``options``)."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    import formation_gym as fg
    from formation_gym.train.torchrl_env import copy_seed

    env = fg.parallel_env(env_config["scenario"], **env_config.get("options", {}))
    worker = int(getattr(env_config, "worker_index", 0))
    vector = int(getattr(env_config, "vector_index", 0))
    env.reset(seed=copy_seed(int(env_config.get("seed", 0)), 1000 * worker + vector))
    return ParallelPettingZooEnv(env)


def config(
    scenario: Any = "random_n4_v0",
    *,
    seed: int = 0,
    num_env_runners: int = 2,
    train_batch: int = 2000,
    minibatch: int = 500,
    epochs: int = 2,
    options: dict | None = None,
):
    """A ``PPOConfig`` (new API stack) for ``scenario`` with one shared module.

    ``train_batch`` counts env steps (each holds k agent steps); ``options`` are env options
    (default: residual mode, the cbf shield, a 0.1 s decision period, a 2 m/s residual); given,
    they replace the default, not amend it.
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)
    if options is None:
        options = {"mode": "residual", "shield": "cbf", "action_repeat": 10, "residual_scale": 2.0}
    opts = dict(options)
    return (
        PPOConfig()
        .environment(ENV_NAME, env_config={"scenario": scenario, "seed": seed, "options": opts})
        .env_runners(num_env_runners=num_env_runners, num_envs_per_env_runner=1, num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={"shared": RLModuleSpec()}))
        .training(train_batch_size_per_learner=train_batch, minibatch_size=minibatch, num_epochs=epochs)
        .debugging(seed=seed)
    )


def _layouts_of(runner) -> list[str]:
    # MultiAgentEnvRunner.env: SyncVectorMultiAgentEnv -> envs[i] (OrderEnforcing) -> ParallelPettingZooEnv
    return [e.unwrapped.par_env.scenario.name for e in runner.env.envs]


def _node_of(runner) -> str:
    import ray

    return ray.get_runtime_context().get_node_id()


def runner_layouts(algo) -> list[tuple[str, list[str]]]:
    """(node id, current layout names) of each remote env runner of ``algo``."""
    nodes = algo.env_runner_group.foreach_env_runner(_node_of, local_env_runner=False)
    names = algo.env_runner_group.foreach_env_runner(_layouts_of, local_env_runner=False)
    return list(zip(nodes, names))


def train(cfg, out: str, *, ray_address: str | None = None, progress: bool = True) -> dict[str, Any]:
    """``formation-gym train --backend rllib``: PPO iterations until ``cfg.steps`` env steps (of dt)
    or ``cfg.max_minutes``; writes ``OUT/rllib_checkpoint/`` (``Algorithm.from_checkpoint``),
    ``curve.csv`` (per iteration: env steps, wall time, mean episode return) and ``run.json``.
    ``cfg`` is a ``trainer.TrainConfig`` (family, seed, env options); RLlib's own PPO settings
    are ``config``'s defaults. The checkpoint is RLlib's, not the bench's NumPy format."""
    import csv
    import json
    import math
    import os
    import time

    import ray
    from tqdm import tqdm

    os.makedirs(out, exist_ok=True)
    if not ray.is_initialized():
        ray.init(address=ray_address, include_dashboard=False, log_to_driver=False)
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    opts = {k: v for k, v in cfg.env_options().items()}
    algo = config(cfg.training_source(), seed=cfg.seed, num_env_runners=cpus, options=opts).build_algo()
    t0 = time.time()
    deadline = t0 + 60 * cfg.max_minutes if cfg.max_minutes > 0 else math.inf
    rows = []
    bar = tqdm(total=cfg.steps, unit="step", unit_scale=True, disable=not progress, desc=f"rllib seed {cfg.seed}")
    env_steps = 0
    while env_steps < cfg.steps and time.time() < deadline:
        r = algo.train()
        decisions = int(r["env_runners"]["num_env_steps_sampled_lifetime"])
        env_steps = decisions * cfg.action_repeat
        ret = r["env_runners"].get("episode_return_mean", float("nan"))
        rows.append({"env_steps": env_steps, "wall_s": round(time.time() - t0, 2), "episode_return_mean": ret})
        bar.n = min(env_steps, cfg.steps)
        bar.refresh()
    bar.close()
    with open(os.path.join(out, "curve.csv"), "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=["env_steps", "wall_s", "episode_return_mean"])
        w.writeheader()
        w.writerows(rows)
    path = algo.save_to_path(os.path.abspath(os.path.join(out, "rllib_checkpoint")))
    wall = time.time() - t0
    algo.stop()
    run = {
        "backend": "rllib",
        "env_options": opts,
        "env_steps": env_steps,
        "wall_s": round(wall, 1),
        "env_steps_per_s": round(env_steps / wall, 1),
        "iterations": len(rows),
        "env_runners": cpus,
        "checkpoint": str(path),
        "best": {"env_steps": env_steps, "eval_success": float("nan")},
    }
    with open(os.path.join(out, "run.json"), "w", encoding="utf-8") as f:
        json.dump(run, f, indent=1)
        f.write("\n")
    return run
