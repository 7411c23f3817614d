"""BenchMARL over formation_gym (formation_gym.train.benchmarl_task): MAPPO, IPPO and MASAC each
run a short experiment through BenchMARL's own Experiment (offline: csv logs, no rendering), the
task's specs are what BenchMARL asks for, and the exported checkpoint's NumPy policy gives the
experiment's deterministic actions. Skipped without benchmarl."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("benchmarl")

pytestmark = [
    # Third party (torchrl 0.11.1, benchmarl 1.5.2): torchrl deprecates its own weight updaters
    # at import, and BenchMARL builds its collector with SyncDataCollector, deprecated in 0.11.
    pytest.mark.filterwarnings("ignore:Creating .* which inherits from WeightUpdaterBase:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:SyncDataCollector has been deprecated:DeprecationWarning"),
    # BenchMARL's note when no episode ended within an iteration (its episode reward is NaN then).
    pytest.mark.filterwarnings("ignore:No episode terminated this iteration:UserWarning"),
    pytest.mark.filterwarnings("ignore::DeprecationWarning:hydra.*"),
    pytest.mark.filterwarnings("ignore::DeprecationWarning:omegaconf.*"),
]

B, T = 8, 20


@pytest.fixture(autouse=True)
def one_torch_thread():
    # Small networks on a shared 2-core machine: one intra-op thread is several times faster.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _short(algorithm: str) -> dict:
    if algorithm == "masac":
        return dict(
            off_policy_n_envs_per_worker=B,
            off_policy_collected_frames_per_batch=B * T,
            off_policy_n_optimizer_steps=3,
            off_policy_train_batch_size=32,
            off_policy_memory_size=2000,
            evaluation_interval=2 * B * T,
            evaluation_episodes=2,
        )
    return dict(
        on_policy_n_envs_per_worker=B,
        on_policy_collected_frames_per_batch=B * T,
        on_policy_minibatch_size=B * T // 2,
        on_policy_n_minibatch_iters=2,
        evaluation_interval=2 * B * T,
        evaluation_episodes=2,
    )


@pytest.mark.parametrize("algorithm", ["mappo", "ippo", "masac"])
def test_a_short_experiment_runs_and_exports_a_checkpoint_the_bench_reads(algorithm, tmp_path):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from formation_gym.train import benchmarl_task as bt
    from formation_gym.train import checkpoint

    summary = bt.run(
        algorithm,
        "random_n4_v0",
        out=str(tmp_path),
        seed=1,
        frames=2 * B * T,
        overrides=_short(algorithm),
        num_cells=[16, 16],
        task_overrides={"max_cycles": 400},  # evaluation episodes of 40 decisions
    )
    assert summary["frames"] == 2 * B * T and summary["iterations"] == 2
    folder = summary["experiment_folder"]
    logs = list((tmp_path / folder.split("/")[-1]).rglob("*.csv"))
    assert logs, "BenchMARL's csv logger wrote nothing"
    assert not list(tmp_path.rglob("wandb"))
    assert json.loads((tmp_path / "run.json").read_text())["algorithm"] == algorithm

    pi = checkpoint.load(str(tmp_path / "checkpoint"))
    assert pi.family == "random_n4_v0"
    assert pi.env_options == {
        "mode": "steer",
        "shield": "cbf",
        "action_repeat": 10,
        "success_tol": 0.001,
        "max_cycles": 400,
    }
    # The NumPy policy gives the experiment's deterministic actions on the same observations.
    exp = bt.experiment(
        algorithm, "random_n4_v0", seed=1, out=str(tmp_path / "again"), frames=2 * B * T,
        overrides=_short(algorithm), num_cells=[16, 16], task_overrides={"max_cycles": 400},
    )  # fmt: skip
    exp.run()
    bt.export(exp, str(tmp_path / "again_ckpt"))
    pi = checkpoint.load(str(tmp_path / "again_ckpt"))
    # The experiment's own test env: its transforms standardise and clip the observations.
    env = exp.test_env
    td = env.reset()
    raw = env.base_env.batch_env.obs.reshape(-1, pi.obs_dim).copy()  # what the bench feeds the policy
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        acted = exp.policy(td.clone())
    want = acted["agents", "action"].numpy().reshape(-1, 2)
    np.testing.assert_allclose(pi.normalize(raw), td["agents", "observation"].numpy().reshape(raw.shape), atol=1e-4)
    got = pi(raw)
    assert np.abs(want).max() > 1e-3  # not a trivial zero policy
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_task_specs_follow_benchmarls_contract():
    from formation_gym.train.benchmarl_task import FormationTask

    task = FormationTask.RANDOM_N4_V0.get_from_yaml()
    assert task.config["scenario"] == "random_n4_v0" and task.config["mode"] == "steer"
    env = task.get_env_fun(num_envs=4, continuous_actions=True, seed=0, device="cpu")()
    assert env.batch_size == (4,)  # already batched: BenchMARL adds no SerialEnv
    assert task.group_map(env) == {"agents": [f"agent_{i}" for i in range(4)]}
    assert list(task.observation_spec(env)["agents"].keys()) == ["observation"]
    assert task.observation_spec(env)["agents", "observation"].shape == (4, 31)
    assert list(task.state_spec(env).keys()) == ["state"]
    assert ("agents", "info", "reward_progress") in task.info_spec(env).keys(True)
    assert task.action_spec(env)["agents", "action"].space.high.max() == 1.0
    assert task.max_steps(env) == 300  # 3000 env steps at 10 per decision
    with pytest.raises(ValueError, match="continuous"):
        task.get_env_fun(num_envs=1, continuous_actions=False, seed=0, device="cpu")
    info = task.log_info(env.rollout(3, break_when_any_done=False))
    assert info == {}  # no episode ended in 3 steps


def test_families_whose_robot_count_varies_are_not_tasks(tmp_path):
    from formation_gym.train import benchmarl_task as bt

    with pytest.raises(ValueError, match="random_dense_v0"):
        bt.experiment("mappo", "random_dense_v0", out=str(tmp_path))
    with pytest.raises(ValueError, match="algorithm"):
        bt.experiment("qmix", "random_n4_v0", out=str(tmp_path))
