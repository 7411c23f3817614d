"""MARL libraries on formation-gym against VMAS and MPE2, in one run on one machine.

Usage:
    pip install ".[torchrl,bench]"
    python benchmarks/marl.py               # about 5 minutes on 2 cores
    python benchmarks/marl.py --quick       # shorter runs, for a smoke test
Writes benchmarks/results/marl.json (``--out``) and prints the Markdown tables.

Measured, each figure the median of ``--rounds`` rounds taken in turns (ours, then the peer,
then the next round), with the load average at the start and the end:
- TorchRL collector frames/s (frames: env steps x B, TorchRL's count) with random actions
  (``policy=None``, the spec's uniform draw): ``BatchedEnv`` at B = 1024 on ``random_n4_v0``
  (4 robots, 3 obstacles between start and goal, a new layout each episode; the env's defaults,
  and the training settings: steer mode, CBF shield, 10 env steps per decision) against
  VMAS's ``VmasEnv`` (navigation, N = 3, CPU) at the same B, and against TorchRL's
  ``PettingZooWrapper`` over one ``parallel_env`` (the one-env adapter). Targets: >= 5x VMAS,
  >= 20x the one-env adapter.
- End-to-end MAPPO frames/s (collection and training; TorchRL's multi-agent PPO recipe:
  MultiAgentMLP actor and centralised critic, TanhNormal, a collector, GAE, ClipPPOLoss, the same
  sizes, batch and epochs) on ``BatchedEnv`` against ``VmasEnv``, both at B = ``--mappo-envs``.
- RLlib env-runner sampling, decisions/s of one runner (RLlib's PPO module, its connectors and
  episodes included; the runner in this process, torch at ``--threads``): ``BatchEnvRunner``
  over a ``BatchEnv`` of 64 envs against RLlib's list of one-env ``ParallelPettingZooEnv``
  copies (8 and 1), the ``rllib.config`` default env options (residual, CBF shield, 10 env steps
  per decision). Skipped without ray[rllib] (``--no-rllib`` skips it too).
- PettingZoo ``parallel_env.step`` p50 with random actions: ours on ``paper_fig1_v0`` against
  MPE2's simple_spread (N = 3, continuous actions; PettingZoo's ``simple_spread_v3``, in MPE2
  as ``simple_spread_v4``). Target: ours <= 30 us.

Both libraries get the same threads (``--threads``: torch's intra-op threads and the core's
rayon threads), so neither has more cores than the other.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from markers import docs_page, machine, machine_caption, replace_between

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIO = "random_n4_v0"
TRAINING = {"mode": "steer", "shield": "cbf", "action_repeat": 10, "success_tol": 1e-3}
# BatchedEnv's infos= for a training loop: what MAPPO's critic and the logs read.
LEAN_INFOS = ["reward_terms", "success", "collision", "state"]


def _quiet():
    # Third-party notices (torchrl's deprecations, PettingZoo's version check) would interleave
    # with the tables.
    warnings.filterwarnings("ignore")


def ours(b: int, threads: int, **options: Any):
    from formation_gym.train.torchrl_env import BatchedEnv

    env = BatchedEnv(SCENARIO, b, num_threads=threads, **options)
    env.set_seed(0)
    return env


def vmas(b: int, threads: int):
    from torchrl.envs.libs.vmas import VmasEnv

    return VmasEnv("navigation", num_envs=b, n_agents=3, device="cpu", continuous_actions=True, seed=0)


def one_env(threads: int):
    from formation_gym.train.torchrl_env import make_env

    return make_env(SCENARIO, seed=0)


def collector_fps(make: Callable[[], Any], frames_per_batch: int, batches: int) -> float:
    """Frames/s of ``Collector(env, None)`` over ``batches`` batches after one warm-up batch."""
    from torchrl.collectors import Collector

    env = make()
    c = Collector(env, None, frames_per_batch=frames_per_batch, total_frames=frames_per_batch * (batches + 1))
    it = iter(c)
    next(it)
    t0 = time.perf_counter()
    n = 0
    for batch in it:
        n += batch.numel()
    dt = time.perf_counter() - t0
    c.shutdown()
    return n / dt


def mappo_fps(make: Callable[[], Any], steps: int, iterations: int, epochs: int = 2, minibatches: int = 4) -> float:
    """Frames/s of TorchRL's multi-agent PPO recipe (collection + training) on one env group,
    over ``iterations`` iterations after a warm-up one."""
    import torch
    from tensordict.nn import TensorDictModule
    from tensordict.nn.distributions import NormalParamExtractor
    from torchrl.collectors import Collector
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    torch.manual_seed(0)
    env = make()
    group = next(iter(env.group_map))
    n = len(env.group_map[group])
    obs_key, act_key = (group, "observation"), env.action_key
    d = env.full_observation_spec[obs_key].shape[-1]
    spec = env.full_action_spec[act_key]
    actor_net = torch.nn.Sequential(
        MultiAgentMLP(d, 2 * spec.shape[-1], n_agents=n, centralised=False, share_params=True, depth=2, num_cells=64),
        NormalParamExtractor(),
    )
    module = TensorDictModule(actor_net, in_keys=[obs_key], out_keys=[(group, "loc"), (group, "scale")])
    actor = ProbabilisticActor(
        module,
        spec=env.full_action_spec,
        in_keys=[(group, "loc"), (group, "scale")],
        out_keys=[act_key],
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": spec.space.low[(0,) * (spec.ndim - 1)],
            "high": spec.space.high[(0,) * (spec.ndim - 1)],
        },
        return_log_prob=True,
        log_prob_key=(group, "sample_log_prob"),
    )
    critic = TensorDictModule(
        MultiAgentMLP(d, 1, n_agents=n, centralised=True, share_params=True, depth=2, num_cells=64),
        in_keys=[obs_key],
        out_keys=[(group, "state_value")],
    )
    b = env.batch_size[0]
    c = Collector(env, actor, frames_per_batch=b * steps, total_frames=b * steps * (iterations + 1))
    loss = ClipPPOLoss(actor_network=actor, critic_network=critic, normalize_advantage=False)
    loss.set_keys(
        reward=env.reward_key,
        action=act_key,
        sample_log_prob=(group, "sample_log_prob"),
        value=(group, "state_value"),
        done=(group, "done"),
        terminated=(group, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    t0, frames = None, 0
    for i, batch in enumerate(c):
        if i == 1:
            t0, frames = time.perf_counter(), 0
        reward_shape = batch["next", env.reward_key].shape
        for key in ("done", "terminated"):
            batch.set(("next", group, key), batch["next", key].unsqueeze(-1).expand(reward_shape))
        with torch.no_grad():
            loss.value_estimator(
                batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params
            )
        flat = batch.reshape(-1)
        for _ in range(epochs):
            for idx in torch.randperm(flat.numel()).chunk(minibatches):
                out = loss(flat[idx])
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                opt.zero_grad()
                total.backward()
                opt.step()
        c.update_policy_weights_()
        frames += batch.numel()
    c.shutdown()
    assert t0 is not None
    return frames / (time.perf_counter() - t0)


def rllib_decisions_per_s(num_envs: int, batched: bool, seconds: float) -> float:
    """Decisions (env steps of RLlib's count) per second sampled by one local env runner."""
    from formation_gym.train import rllib

    algo = rllib.config(SCENARIO, seed=0, num_env_runners=0, num_envs=num_envs, batched=batched).build_algo()
    runner = algo.env_runner
    runner.sample(num_timesteps=256, random_actions=False)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        n += sum(e.env_steps() for e in runner.sample(num_timesteps=2048, random_actions=False))
    rate = n / (time.perf_counter() - t0)
    algo.stop()
    return rate


def pz_step_p50(make: Callable[[], Any], steps: int, seed: int = 0) -> float:
    """The median ``step`` time (us) of a PettingZoo parallel env with random actions."""
    env = make()
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    spaces = {a: env.action_space(a) for a in env.possible_agents}
    times = []
    for _ in range(steps):
        if not env.agents:
            env.reset()
        acts = {a: rng.uniform(spaces[a].low, spaces[a].high).astype(spaces[a].dtype) for a in env.agents}
        t = time.perf_counter()
        env.step(acts)
        times.append(time.perf_counter() - t)
    return 1e6 * float(np.median(times))


def _mpe2():
    from mpe2 import simple_spread_v4

    return simple_spread_v4.parallel_env(N=3, continuous_actions=True, max_cycles=100)


def _ours_pz():
    import formation_gym as fg

    return fg.parallel_env("paper_fig1_v0")


def rounds(cases: dict[str, Callable[[], float]], n: int) -> dict[str, dict[str, Any]]:
    """Each case once per round, in turns; the median and the spread of the rounds."""
    got: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(n):
        for k, f in cases.items():
            got[k].append(f())
    return {k: {"median": statistics.median(v), "min": min(v), "max": max(v), "rounds": v} for k, v in got.items()}


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for p in ("formation-gym", "torch", "torchrl", "tensordict", "vmas", "mpe2", "pettingzoo"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            out[p] = "missing"
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short runs (a smoke test, not figures)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads = the core's rayon threads")
    p.add_argument("--envs", type=int, default=1024, help="B of the collector comparison")
    p.add_argument("--mappo-envs", type=int, default=256)
    p.add_argument("--no-rllib", action="store_true", help="skip the RLlib runner comparison")
    p.add_argument("--out", default=os.path.join(HERE, "results", "marl.json"))
    p.add_argument("--docs", action="store_true", help="write the tables into docs/performance.md")
    p.add_argument("--from-json", help="print (and with --docs write) the tables of a saved run")
    a = p.parse_args(argv)
    if a.from_json:
        with open(a.from_json, encoding="utf-8") as f:
            saved = json.load(f)
        print(table(saved))
        if a.docs:
            replace_between(docs_page("performance.md"), "marl", table(saved))
        return 0
    _quiet()
    import torch

    torch.set_num_threads(a.threads)
    quick = a.quick
    b, t = a.envs, (10 if quick else 50)
    batches = 1 if quick else 3
    n_rounds = 1 if quick else a.rounds
    load0 = os.getloadavg()
    started = time.time()
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}", file=sys.stderr)

    collect = rounds(
        {
            "ours": lambda: collector_fps(lambda: ours(b, a.threads), b * t, batches),
            "ours_training_options": lambda: collector_fps(lambda: ours(b, a.threads, **TRAINING), b * t, batches),
            "ours_lean": lambda: collector_fps(lambda: ours(b, a.threads, infos=LEAN_INFOS), b * t, batches),
            "vmas": lambda: collector_fps(lambda: vmas(b, a.threads), b * t, batches),
            "one_env_wrapper": lambda: collector_fps(lambda: one_env(a.threads), 200 if quick else 1000, batches),
        },
        n_rounds,
    )
    mb, mt, iters = a.mappo_envs, (10 if quick else 50), (1 if quick else 3)
    mappo = rounds(
        {
            "ours": lambda: mappo_fps(lambda: ours(mb, a.threads), mt, iters),
            "vmas": lambda: mappo_fps(lambda: vmas(mb, a.threads), mt, iters),
        },
        n_rounds,
    )
    rl: dict[str, Any] = {}
    if not a.no_rllib:
        try:
            import ray
            import ray.rllib  # noqa: F401
        except ImportError:
            print("ray[rllib] missing: the RLlib comparison is skipped", file=sys.stderr)
        else:
            ray.init(num_cpus=a.threads, include_dashboard=False, log_to_driver=False)
            secs = 5.0 if quick else 20.0
            rl = rounds(
                {
                    "batched_64": lambda: rllib_decisions_per_s(64, True, secs),
                    "one_env_x8": lambda: rllib_decisions_per_s(8, False, secs),
                    "one_env_x1": lambda: rllib_decisions_per_s(1, False, secs),
                },
                n_rounds,
            )
            ray.shutdown()
    steps = 2000 if quick else 20000
    pz = rounds(
        {"ours": lambda: pz_step_p50(_ours_pz, steps), "mpe2": lambda: pz_step_p50(_mpe2, steps)},
        n_rounds,
    )
    load1 = os.getloadavg()

    def ratio(d, x, y):
        return d[x]["median"] / d[y]["median"]

    result = {
        "config": {
            "scenario": SCENARIO,
            "training_options": TRAINING,
            "lean_infos": LEAN_INFOS,
            "envs": b,
            "steps_per_batch": t,
            "batches": batches,
            "mappo_envs": mb,
            "mappo_steps_per_batch": mt,
            "mappo_iterations": iters,
            "pz_steps": steps,
            "rounds": n_rounds,
            "threads": a.threads,
            "quick": quick,
        },
        "versions": versions(),
        "machine": {**machine(), "platform": platform.platform()},
        "load_average": {"start": load0, "end": load1},
        "elapsed_s": round(time.time() - started, 1),
        "collector_frames_per_s": collect,
        "mappo_frames_per_s": mappo,
        "pettingzoo_step_p50_us": pz,
        "rllib_runner_decisions_per_s": rl,
        "ratios": {
            "collector_ours_vs_vmas": ratio(collect, "ours", "vmas"),
            "collector_ours_training_options_vs_vmas": ratio(collect, "ours_training_options", "vmas"),
            "collector_ours_vs_one_env_wrapper": ratio(collect, "ours", "one_env_wrapper"),
            "mappo_ours_vs_vmas": ratio(mappo, "ours", "vmas"),
            "pettingzoo_step_mpe2_over_ours": ratio(pz, "mpe2", "ours"),
            **({"rllib_batched_64_vs_one_env_x8": ratio(rl, "batched_64", "one_env_x8")} if rl else {}),
        },
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=1)
        f.write("\n")
    print(table(result))
    if a.docs:
        replace_between(docs_page("performance.md"), "marl", table(result))
    return 0


def table(r: dict[str, Any]) -> str:
    c, m, z, q = r["collector_frames_per_s"], r["mappo_frames_per_s"], r["pettingzoo_step_p50_us"], r["ratios"]
    cfg = r["config"]
    la = r["load_average"]

    def f(d, k):
        return f"{d[k]['median']:.3g} [{d[k]['min']:.3g}, {d[k]['max']:.3g}]"

    lines = [
        f"TorchRL collector, random actions, B = {cfg['envs']}, {cfg['threads']} threads "
        f"(frames/s, median [min, max] of {cfg['rounds']} rounds)",
        "",
        "| env | frames/s | ratio |",
        "|---|---|---|",
        f"| BatchedEnv {cfg['scenario']} (defaults) | {f(c, 'ours')} | 1 |",
        f"| BatchedEnv {cfg['scenario']} (steer, cbf, 10 steps/decision) | {f(c, 'ours_training_options')} | "
        f"{c['ours_training_options']['median'] / c['ours']['median']:.2f} |",
        *(
            [
                f"| BatchedEnv {cfg['scenario']} (infos: {', '.join(cfg['lean_infos'])}) | {f(c, 'ours_lean')} | "
                f"{c['ours_lean']['median'] / c['ours']['median']:.2f} (vs VmasEnv "
                f"{c['ours_lean']['median'] / c['vmas']['median']:.1f}x) |"
            ]
            if "ours_lean" in c
            else []
        ),
        f"| VmasEnv navigation N=3 | {f(c, 'vmas')} | "
        f"{1 / q['collector_ours_vs_vmas']:.3f} (ours {q['collector_ours_vs_vmas']:.1f}x) |",
        f"| PettingZooWrapper, one env | {f(c, 'one_env_wrapper')} | "
        f"{1 / q['collector_ours_vs_one_env_wrapper']:.4f} (ours {q['collector_ours_vs_one_env_wrapper']:.0f}x) |",
        "",
        f"MAPPO end to end (TorchRL recipe, B = {cfg['mappo_envs']}, {cfg['mappo_steps_per_batch']} steps per batch)",
        "",
        "| env | frames/s |",
        "|---|---|",
        f"| BatchedEnv {cfg['scenario']} | {f(m, 'ours')} |",
        f"| VmasEnv navigation N=3 | {f(m, 'vmas')} (ours {q['mappo_ours_vs_vmas']:.2f}x) |",
        "",
        "PettingZoo parallel_env.step p50, random actions (us)",
        "",
        "| env | p50 us |",
        "|---|---|",
        f"| formation_v0 paper_fig1_v0 | {f(z, 'ours')} |",
        f"| MPE2 simple_spread_v4 N=3 | {f(z, 'mpe2')} |",
        *(
            [
                "",
                "RLlib env runner (one, local), decisions/s",
                "",
                "| runner | decisions/s |",
                "|---|---|",
                f"| BatchEnvRunner, BatchEnv of 64 | {f(r['rllib_runner_decisions_per_s'], 'batched_64')} |",
                f"| one-env copies x 8 | {f(r['rllib_runner_decisions_per_s'], 'one_env_x8')} |",
                f"| one-env copy x 1 | {f(r['rllib_runner_decisions_per_s'], 'one_env_x1')} |",
            ]
            if r.get("rllib_runner_decisions_per_s")
            else []
        ),
        "",
        f"{machine_caption(r['machine'])}; load average: start {la['start'][0]:.2f}, end {la['end'][0]:.2f}; "
        f"{r['elapsed_s']} s",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
