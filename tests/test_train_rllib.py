"""RLlib PPO (new API stack, one shared module) over formation_gym: ``BatchMultiAgentEnv`` (RLlib's
vectorised multi-agent env over one ``BatchEnv``: its contract and the same bits as BatchEnv),
and training on a 2-node ``ray.cluster_utils.Cluster`` on one machine: one iteration with
batched env runners, one per node (in CI); three iterations with a checkpoint saved and
restored, and the CLI (slow). Skipped without ray[rllib] and torch."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("torch")
pytest.importorskip("ray.rllib")

import numpy as np  # noqa: E402

import formation_gym as fg  # noqa: E402

# RLlib 2.61 deprecates parts of its own API that it still calls (third party).
pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning")]


def test_batch_multi_agent_env_follows_rllibs_vector_contract_with_the_same_bits():
    from ray.rllib.env.multi_agent_env import MultiAgentEnv

    from formation_gym.train.rllib import BatchMultiAgentEnv

    opts = {"mode": "residual", "shield": "cbf", "max_cycles": 8}
    env = BatchMultiAgentEnv("random_n4_v0", 3, seed=5, **opts)
    ref = fg.BatchEnv("random_n4_v0", 3, autoreset="next_step", **opts)
    agents = [f"agent_{i}" for i in range(4)]
    assert env.num_envs == 3 and env.metadata["autoreset_mode"] == "next_step"
    assert all(isinstance(e.unwrapped, MultiAgentEnv) and e.unwrapped.possible_agents == agents for e in env.envs)
    assert env.envs[0].unwrapped.get_observation_space("agent_0").shape == (31,)
    assert set(env.single_action_space.keys()) == set(agents)
    obs, infos = env.reset(seed=123)  # RLlib's seed is not used: the env's own layout seed is
    ref_obs, _ = ref.reset(seed=5)
    assert len(obs) == 3 and len(infos) == 3 and list(obs[0]) == agents
    assert all(np.array_equal(obs[b][a], ref_obs[b, k]) for b in range(3) for k, a in enumerate(agents))
    rng = np.random.default_rng(0)
    done, ended = [False] * 3, 0
    for _ in range(20):
        acts = rng.uniform(-1, 1, (3, 4, 2))
        # RLlib gives an env whose episode ended an empty dict; the step resets it (BatchEnv
        # ignores that env's actions in the same step).
        actions = [{} if done[b] else {a: acts[b, k] for k, a in enumerate(agents)} for b in range(3)]
        o, r, t, u, _ = env.step(actions)
        ro, rr, rt, ru, _ = ref.step(acts)
        for b in range(3):
            assert t[b]["__all__"] == bool(rt[b]) and u[b]["__all__"] == bool(ru[b])
            for k, a in enumerate(agents):
                assert np.array_equal(o[b][a], ro[b, k]) and r[b][a] == rr[b, k]
                assert t[b][a] == bool(rt[b]) and u[b][a] == bool(ru[b])
        done = [bool(x) for x in rt | ru]
        ended += sum(done)
    # Observations are copies: a later step does not change them.
    kept = o[0]["agent_0"].copy()
    env.step([{a: np.zeros(2) for a in agents} for _ in range(3)])
    assert np.array_equal(o[0]["agent_0"], kept)
    assert ended >= 3  # episodes of 8 env steps ended and were reset inside the run
    assert len(set(env.layouts())) == 3


def test_one_iteration_with_batched_env_runners_on_two_nodes(two_node_cluster):
    from formation_gym.train import rllib

    batch = 256
    algo = rllib.config(
        "random_n4_v0", seed=0, num_env_runners=2, num_envs=8, train_batch=batch, minibatch=128, epochs=1
    ).build_algo()
    result = algo.train()
    assert result["env_runners"]["num_env_steps_sampled_lifetime"] >= batch
    assert all(math.isfinite(v) for k, v in result["learners"]["shared"].items() if k.endswith("loss"))
    # A lambda travels by value (this test module is not importable on the workers).
    types = algo.env_runner_group.foreach_env_runner(lambda r: type(r.env).__name__, local_env_runner=False)
    assert types == ["BatchMultiAgentEnv", "BatchMultiAgentEnv"]
    layouts = rllib.runner_layouts(algo)
    assert len({node for node, _ in layouts}) == 2  # one runner per node
    names = [n for _, ns in layouts for n in ns]
    assert len(names) == 16 and len(set(names)) == 16  # no layout shared between envs or runners
    algo.stop()


@pytest.fixture(scope="module")
def two_node_cluster():
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
    yield cluster
    ray.shutdown()
    cluster.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("batched", [True, False], ids=["batched", "one-env"])
def test_three_iterations_on_two_nodes_with_distinct_layouts_and_a_checkpoint(two_node_cluster, tmp_path, batched):
    from ray.rllib.algorithms.algorithm import Algorithm

    from formation_gym.train import rllib

    batch = 1000
    num_envs = 8 if batched else 1
    algo = rllib.config(
        "random_n4_v0", seed=0, num_env_runners=2, train_batch=batch, minibatch=250, num_envs=num_envs, batched=batched
    ).build_algo()
    for _ in range(3):
        result = algo.train()
    assert result["env_runners"]["num_env_steps_sampled_lifetime"] >= 3 * batch
    assert all(math.isfinite(v) for k, v in result["learners"]["shared"].items() if k.endswith("loss"))
    layouts = rllib.runner_layouts(algo)
    assert len(layouts) == 2
    assert len({node for node, _ in layouts}) == 2  # one runner per node
    assert layouts[0][1] != layouts[1][1]  # distinct layouts
    path = algo.save_to_path(str(tmp_path / "ckpt"))
    algo.stop()
    restored = Algorithm.from_checkpoint(path)
    assert restored.train()["env_runners"]["num_env_steps_sampled_lifetime"] > 0
    restored.stop()


@pytest.mark.slow
def test_cli_backend_rllib_trains_and_saves(two_node_cluster, tmp_path, capsys):
    import json

    from ray.rllib.algorithms.algorithm import Algorithm

    from formation_gym import cli

    out = tmp_path / "run"
    argv = ["train", "random_n4_v0", "--backend", "rllib", "--steps", "20000", "--quiet", "--out", str(out)]
    assert cli.main(argv) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["backend"] == "rllib" and run["env_steps"] >= 20000 and run["env_runners"] == 2
    assert (out / "curve.csv").read_text().startswith("env_steps,wall_s,episode_return_mean")
    Algorithm.from_checkpoint(run["checkpoint"]).stop()
    assert "env runners" in capsys.readouterr().out
