"""Servers started by a cluster manager: two formation-servers as Ray actors on a 2-node
``ray.cluster_utils.Cluster`` (both nodes on one host), one Stable-Baselines3 PPO iteration
through ``BatchVecEnv`` sharded over both, and the same first observations as in process."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("dm_env_rpc")
pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
ray = pytest.importorskip("ray")

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@ray.remote(num_cpus=1)
class EnvServer:
    """A formation-server in a Ray actor, for as long as the actor lives."""

    def __init__(self) -> None:
        import formation_gym

        # Loopback: both nodes are on one host (across hosts: host="0.0.0.0" and a token).
        self.server = formation_gym.serve(host="127.0.0.1", port=0, threads=1)

    def address(self) -> str:
        return self.server.address

    def node(self) -> str:
        return ray.get_runtime_context().get_node_id()


def test_ppo_trains_one_iteration_on_two_servers_run_as_ray_actors():
    from ray.cluster_utils import Cluster
    from stable_baselines3 import PPO

    from formation_gym.train import BatchVecEnv

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
    try:
        actors = [EnvServer.remote() for _ in range(2)]
        addresses = ray.get([a.address.remote() for a in actors])
        assert len(set(ray.get([a.node.remote() for a in actors]))) == 2  # one server per node
        opts = {"mode": "residual", "shield": "cbf", "residual_scale": 2.0}
        venv = BatchVecEnv("random_n4_v0", 4, env_address=addresses, **opts)
        local = BatchVecEnv("random_n4_v0", 4, **opts)
        try:
            assert [lo for _, lo, _ in venv.batch.shards] == [0, 2]
            venv.seed(0)
            local.seed(0)
            assert np.array_equal(venv.reset(), local.reset())
            model = PPO("MlpPolicy", venv, n_steps=8, batch_size=32, n_epochs=1, seed=0, device="cpu")
            model.learn(total_timesteps=8 * venv.num_envs)
            assert model.num_timesteps == 8 * venv.num_envs
            assert all(np.isfinite(p.detach().numpy()).all() for p in model.policy.parameters())
        finally:
            venv.close()
    finally:
        ray.shutdown()
        cluster.shutdown()
