"""RLlib PPO (new API stack, one shared module) on a 2-node ``ray.cluster_utils.Cluster`` on this
machine (tests/test_train_rllib.py, slow): 3 iterations with one env runner per node, finite
losses, sampled env steps >= 3 train batches, the runners on distinct layouts, and a checkpoint
saved and restored. Skipped without ray[rllib] and torch."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("torch")
pytest.importorskip("ray.rllib")

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::DeprecationWarning")]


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


def test_three_iterations_on_two_nodes_with_distinct_layouts_and_a_checkpoint(two_node_cluster, tmp_path):
    from ray.rllib.algorithms.algorithm import Algorithm

    from formation_gym.train import rllib

    batch = 1000
    algo = rllib.config("random_n4_v0", seed=0, num_env_runners=2, train_batch=batch, minibatch=250).build_algo()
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
