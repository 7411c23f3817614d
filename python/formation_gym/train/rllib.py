"""RLlib (new API stack): PPO with one shared module for all robots, env runners as Ray actors.

Each env runner steps a ``BatchEnv`` of ``num_envs_per_env_runner`` envs in one call
(``BatchEnvRunner``, a ``MultiAgentEnvRunner`` whose env is ``BatchMultiAgentEnv``, RLlib's
``VectorMultiAgentEnv`` over the core's batch with its next-step autoreset), instead of a
Python list of one-env copies. RLlib's own per-agent bookkeeping (its episodes, connectors)
still runs in Python per env and robot. The layout stream of runner w is seeded apart from
the run's seed and w (``copy_seed``; RLlib's own sub-env seeds overlap across runners), env b
of it at ``base + b``. Every agent maps to the module ``"shared"`` (parameter sharing, the
local observation). ``ray.init(address=...)`` joins a cluster: ``ray start --head --port=6379``
on one machine, ``ray start --address=HEAD:6379`` on each other, then ``ray_address="HEAD:6379"``.

``config(..., batched=False)`` is the one-env route instead: RLlib's ``ParallelPettingZooEnv``
over ``parallel_env`` in each of RLlib's sub-env slots.

Example (needs ``pip install "ray[rllib]" torch``):
    >>> from formation_gym.train import rllib  # doctest: +SKIP
    >>> algo = rllib.config("random_n4_v0", seed=0, num_env_runners=2, num_envs=64).build_algo()  # doctest: +SKIP
    >>> algo.train()["env_runners"]["num_env_steps_sampled"]  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

# BatchMultiAgentEnv and BatchEnvRunner subclass RLlib's classes: built when first used.
__all__ = ["ENV_NAME", "BatchMultiAgentEnv", "BatchEnvRunner", "config", "make_env", "runner_layouts", "train"]  # noqa: F822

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


def _slot_class():
    from ray.rllib.env.multi_agent_env import MultiAgentEnv

    class _Slot(MultiAgentEnv):
        """One env of the batch as RLlib's runner sees it (``envs[i].unwrapped``): the agents
        and their spaces. It is never stepped on its own."""

        def __init__(self, agents, obs_space, act_space):
            super().__init__()
            self.possible_agents = list(agents)
            self.agents = list(agents)
            self.observation_spaces = {a: obs_space for a in agents}
            self.action_spaces = {a: act_space for a in agents}

    return _Slot


def _batch_classes():
    """``BatchMultiAgentEnv`` and ``BatchEnvRunner``, built on first use (they subclass RLlib's)."""
    if "_CLASSES" in globals():
        return globals()["_CLASSES"]
    import gymnasium as gym
    import numpy as np
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner
    from ray.rllib.env.vector.vector_multi_agent_env import VectorMultiAgentEnv

    from formation_gym import spec as _spec
    from formation_gym.batch import BatchEnv
    from formation_gym.train.torchrl_env import copy_seed

    slot_cls = _slot_class()

    class BatchMultiAgentEnv(VectorMultiAgentEnv):
        """RLlib's vectorised multi-agent env over one ``BatchEnv`` (next-step autoreset).

        ``reset`` and ``step`` return RLlib's lists of B per-env dicts; the observations of a
        step are copied once from the core's buffer (RLlib keeps them in its episodes). An env
        whose episode ended is reset by the next ``step`` (its empty action dict is ignored),
        which returns its reset observation, as RLlib's runner expects. ``"__all__"`` is in
        every terminated/truncated dict; every agent gets its final obs and reward."""

        metadata = {"autoreset_mode": "next_step"}

        def __init__(self, scenario: Any, num_envs: int, *, seed: int | None = None, num_threads: int = 1, **options):
            super().__init__()
            self.batch = BatchEnv(scenario, num_envs, num_threads=num_threads, autoreset="next_step", **options)
            self.num_envs = self.batch.num_envs
            self.agents = list(self.batch.agents)
            spec = self.batch.spec
            obs_space, act_space = _spec.box(spec["observation"]), _spec.box(spec["action"])
            self.single_observation_spaces = {a: obs_space for a in self.agents}
            self.single_action_spaces = {a: act_space for a in self.agents}
            self.single_observation_space = gym.spaces.Dict(self.single_observation_spaces)
            self.single_action_space = gym.spaces.Dict(self.single_action_spaces)
            self.envs = [slot_cls(self.agents, obs_space, act_space) for _ in range(self.num_envs)]
            self._seed = seed
            self._zeros = np.zeros((self.num_envs, len(self.agents), 2))

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            # The first reset takes this env's own layout seed (env b: seed + b); later ones
            # continue each env's stream. RLlib's seed is not used: it overlaps across runners.
            first, self._seed = self._seed, None
            obs, _ = self.batch.reset(seed=first)
            return self._obs(obs.copy()), [{} for _ in range(self.num_envs)]

        def step(self, actions: list[dict]):  # type: ignore[override]
            agents = self.agents
            a = self._zeros.copy()
            for b, d in enumerate(actions):
                if d:  # an env whose episode ended gets {} and is reset by this step
                    a[b] = [d[ag] for ag in agents]
            obs, rew, term, trunc, _ = self.batch.step(a)
            observations = self._obs(obs.copy())
            rewards = [dict(zip(agents, r)) for r in rew.tolist()]
            terminateds, truncateds = [], []
            for t, u in zip(term.tolist(), trunc.tolist()):
                td = dict.fromkeys(agents, t)
                td["__all__"] = t
                tu = dict.fromkeys(agents, u)
                tu["__all__"] = u
                terminateds.append(td)
                truncateds.append(tu)
            return observations, rewards, terminateds, truncateds, [{} for _ in range(self.num_envs)]

        def _obs(self, obs):
            agents = self.agents
            return [dict(zip(agents, o)) for o in obs]

        def layouts(self) -> list[str]:
            """The current layout of each env (names)."""
            return [self.batch.scenario_of(b).name for b in range(self.num_envs)]

        def close_extras(self, **kwargs):
            pass

    class BatchEnvRunner(MultiAgentEnvRunner):
        """``MultiAgentEnvRunner`` whose env is one ``BatchMultiAgentEnv`` of
        ``num_envs_per_env_runner`` envs (``env_config``: ``scenario``, ``seed``, ``options``)."""

        def make_env(self):
            if self.env is not None:
                self.env.close()
            cfg = self.config.env_config
            seed = copy_seed(int(cfg.get("seed", 0)), int(self.worker_index))
            self.env = BatchMultiAgentEnv(
                cfg["scenario"], self.config.num_envs_per_env_runner, seed=seed, **cfg.get("options", {})
            )
            self.num_envs = self.env.num_envs
            self._needs_initial_reset = True

    globals()["_CLASSES"] = (BatchMultiAgentEnv, BatchEnvRunner)
    return BatchMultiAgentEnv, BatchEnvRunner


def __getattr__(name: str) -> Any:
    if name == "BatchMultiAgentEnv":
        return _batch_classes()[0]
    if name == "BatchEnvRunner":
        return _batch_classes()[1]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def config(
    scenario: Any = "random_n4_v0",
    *,
    seed: int = 0,
    num_env_runners: int = 2,
    train_batch: int = 2000,
    minibatch: int = 500,
    epochs: int = 2,
    options: dict | None = None,
    num_envs: int = 64,
    batched: bool = True,
):
    """A ``PPOConfig`` (new API stack) for ``scenario`` with one shared module.

    ``train_batch`` counts env steps (each holds k agent steps); ``options`` are env options
    (default: residual mode, the cbf shield, a 0.1 s decision period, a 2 m/s residual); given,
    they replace the default, not amend it. ``batched``: each runner steps a ``BatchEnv`` of
    ``num_envs`` envs (``BatchEnvRunner``); else ``num_envs`` one-env ``ParallelPettingZooEnv``
    copies in RLlib's list.
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)
    if options is None:
        options = {"mode": "residual", "shield": "cbf", "action_repeat": 10, "residual_scale": 2.0}
    opts = dict(options)
    runners: dict[str, Any] = {}
    if batched:
        # The runner builds its own env (no per-slot env to check).
        runners = {"env_runner_cls": _batch_classes()[1]}
    cfg = (
        PPOConfig()
        .environment(
            ENV_NAME, env_config={"scenario": scenario, "seed": seed, "options": opts}, disable_env_checking=batched
        )
        .env_runners(
            num_env_runners=num_env_runners, num_envs_per_env_runner=num_envs, num_cpus_per_env_runner=1, **runners
        )
        .learners(num_learners=0)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={"shared": RLModuleSpec()}))
        .training(train_batch_size_per_learner=train_batch, minibatch_size=minibatch, num_epochs=epochs)
        .debugging(seed=seed)
    )
    return cfg


def _layouts_of(runner) -> list[str]:
    if hasattr(runner.env, "layouts"):  # BatchMultiAgentEnv
        return runner.env.layouts()
    # SyncVectorMultiAgentEnv -> envs[i] (OrderEnforcing) -> ParallelPettingZooEnv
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
