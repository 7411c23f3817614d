"""TorchRL over formation_gym: the batched ``BatchedEnv`` (specs check, the same bits as
``BatchEnv``, stored steps not aliased, partial resets, seeding, one iteration of TorchRL's
multi-agent PPO recipe) and the one-env ``PettingZooWrapper`` adapter. Skipped without torchrl."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

import formation_gym as fg  # noqa: E402
from formation_gym.train.torchrl_env import BatchedEnv, layout, make_env  # noqa: E402

pytestmark = [
    # torchrl warns on every wrapper built with a PettingZoo other than the one it was tested
    # with (third party; it says nothing about this env).
    pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning"),
    # torchrl 0.11.1 deprecates its own weight updaters at import (third party).
    pytest.mark.filterwarnings("ignore:Creating .* which inherits from WeightUpdaterBase:DeprecationWarning"),
]

OPTS = {"mode": "residual", "shield": "cbf", "max_cycles": 40}


@pytest.fixture(autouse=True)
def one_torch_thread():
    # Small networks: one intra-op thread is faster, and much faster when other work shares the cores.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_batched_env_specs_check_and_layout():
    from torchrl.envs.utils import check_env_specs

    env = BatchedEnv("random_n4_v0", num_envs=6, **OPTS)
    assert env.batch_size == torch.Size([6])
    assert env.group_map == {"agents": [f"agent_{i}" for i in range(4)]}
    assert env.max_steps == 40
    check_env_specs(env)
    td = env.reset()
    assert td["agents", "observation"].shape == (6, 4, 31) and td["state"].shape == (6, 29)
    assert env.full_action_spec["agents", "action"].space.low.min() == -1.0
    assert env.full_reward_spec["agents", "reward"].shape == (6, 4, 1)
    keys = set(env.full_observation_spec.keys(True, True))
    # Every output of the core's spec has its place, the per-term rewards one key each.
    for key, *_ in layout(env.batch_env.spec):
        if key[-1] not in ("reward", "terminated", "truncated"):
            assert (key[0] if len(key) == 1 else key) in keys, key
    for term in env.batch_env.spec["reward_terms"]:
        assert ("agents", "info", f"reward_{term}") in keys
    assert ("info", "success") in keys and ("info", "collision") in keys and ("agents", "info", "cost") in keys


def _replay(td, seed, scenario="random_n4_v0", **opts):
    """Replays a rollout's actions on a BatchEnv and compares every output, bit for bit."""
    b, steps = td.batch_size
    env = fg.BatchEnv(scenario, b, autoreset="disabled", **opts)
    env.reset(seed=seed)
    terms = env.spec["reward_terms"]

    def same(a, t):
        assert torch.equal(torch.from_numpy(np.asarray(a)).to(t.dtype).reshape(t.shape), t)

    same(env.obs, td["agents", "observation"][:, 0])
    for t in range(steps):
        env.step(td["agents", "action"][:, t].numpy())
        o, nxt = env.outputs, td["next"][:, t]
        same(o["obs"], nxt["agents", "observation"])
        same(o["reward"], nxt["agents", "reward"])
        same(o["state"], nxt["state"])
        same(o["terminated"], nxt["terminated"])
        same(o["truncated"], nxt["truncated"])
        for name in ("cost", "clearance", "reference_action", "cbf_feasible", "shield_correction", "episode_return"):
            same(o[name], nxt["agents", "info", name])
        for j, term in enumerate(terms):
            same(o["reward_terms"][..., j], nxt["agents", "info", f"reward_{term}"])
        for name in ("success", "collision", "episode_length", "positions", "episode_min_clearance"):
            same(o[name], nxt["info", name])
        done = (o["terminated"] | o["truncated"]).copy()
        if done.any() and t + 1 < steps:
            env.reset(mask=done)
            same(env.obs, td["agents", "observation"][:, t + 1])
    return env


def test_infos_keeps_only_the_outputs_it_names_with_the_same_values():
    from torchrl.envs.utils import check_env_specs

    from formation_gym.errors import OptionsError

    full = BatchedEnv("random_n4_v0", num_envs=3, **OPTS)
    lean = BatchedEnv("random_n4_v0", num_envs=3, infos=["reward_terms", "success", "state"], **OPTS)
    check_env_specs(lean)
    keys = set(lean.full_observation_spec.keys(True, True))
    terms = {("agents", "info", f"reward_{t}") for t in lean.batch_env.spec["reward_terms"]}
    assert keys == {("agents", "observation"), ("info", "success"), "state"} | terms
    assert ("agents", "info", "cost") in set(full.full_observation_spec.keys(True, True))
    for env in (full, lean):
        env.set_seed(5)
    torch.manual_seed(0)
    a = full.rollout(30, break_when_any_done=False)
    torch.manual_seed(0)
    b = lean.rollout(30, break_when_any_done=False)
    for key in [
        ("next", "agents", "observation"),
        ("next", "agents", "reward"),
        ("next", "info", "success"),
        ("next", "state"),
        ("next", "done"),
    ]:
        assert torch.equal(a[key], b[key]), key
    with pytest.raises(OptionsError, match="infos: unknown output 'sucess'"):
        BatchedEnv("random_n4_v0", num_envs=2, infos=["sucess"])
    with pytest.raises(OptionsError, match="infos: a list of output names"):
        BatchedEnv("random_n4_v0", num_envs=2, infos="success")


def test_rollout_is_the_same_bits_as_batch_env_across_partial_resets():
    env = BatchedEnv("random_n4_v0", num_envs=5, **OPTS)
    env.set_seed(11)
    torch.manual_seed(0)
    td = env.rollout(100, break_when_any_done=False)
    assert td["next", "done"].any() and td["next", "done"].sum() < td["next", "done"].numel()
    replay = _replay(td, 11, **OPTS)
    assert replay.outputs["obs"].shape == (5, 4, 31)
    # The same seed gives the same rollout again; another seed another one.
    env.set_seed(11)
    torch.manual_seed(0)
    again = env.rollout(100, break_when_any_done=False)
    assert torch.equal(again["next", "agents", "observation"], td["next", "agents", "observation"])
    env.set_seed(12)
    torch.manual_seed(0)
    other = env.rollout(100, break_when_any_done=False)
    assert not torch.equal(other["agents", "observation"][:, 0], td["agents", "observation"][:, 0])


def test_stored_steps_are_not_aliased():
    from torchrl.collectors import Collector

    env = BatchedEnv("paper_fig1_v0", num_envs=3, max_cycles=30)
    td = env.rollout(8, break_when_any_done=False)
    obs, nxt = td["agents", "observation"], td["next", "agents", "observation"]
    # A reused buffer would make every stored step equal the last.
    assert not torch.equal(obs[:, 0], obs[:, -1]) and not torch.equal(nxt[:, 0], nxt[:, -1])
    assert torch.equal(obs[:, 1:], nxt[:, :-1])
    assert not torch.equal(td["next", "state"][:, 0], td["next", "state"][:, 1])
    assert obs.data_ptr() != nxt.data_ptr()
    # A collector keeps the step tensors until it stacks them: its batch must not repeat a step.
    collector = Collector(env, None, frames_per_batch=3 * 6, total_frames=3 * 6)
    batch = next(iter(collector))
    collector.shutdown()
    steps = batch["next", "agents", "observation"]
    assert all(not torch.equal(steps[:, t], steps[:, t + 1]) for t in range(steps.shape[1] - 1))
    # The env's tensors do not share memory with the core's buffers.
    buf = env.batch_env.outputs["obs"]
    assert not np.shares_memory(buf, steps.numpy())


def test_seed_applies_to_the_next_full_reset_and_partial_resets_touch_only_their_rows():
    env = BatchedEnv("random_n4_v0", num_envs=4, **OPTS)
    env.set_seed(3)
    a = env.reset()["state"]
    env.set_seed(3)
    b = env.reset()["state"]
    assert torch.equal(a, b)
    direct = fg.BatchEnv("random_n4_v0", 4, autoreset="disabled", **OPTS)
    direct.reset(seed=3)
    assert torch.equal(a, torch.from_numpy(direct.outputs["state"]))
    td = env.rand_step(env.reset())
    mask = torch.tensor([[True], [False], [False], [True]])
    out = env.reset(td["next"].clone().set("_reset", mask))
    assert not torch.equal(out["state"][0], a[0])  # a new layout from env 0's stream
    assert torch.equal(out["state"][1:3], td["next", "state"][1:3])


def test_partial_step_mask_is_refused_by_name():
    env = BatchedEnv("paper_fig1_v0", num_envs=2)
    td = env.reset()
    td = env.full_action_spec.rand().update(td)
    td["_step"] = torch.tensor([True, False])
    with pytest.raises(fg.OptionsError, match="_step"):
        env._step(td)


def test_mappo_recipe_trains_one_iteration():
    """TorchRL's multi-agent PPO recipe: MultiAgentMLP actor (TanhNormal) and centralised critic,
    a collector, GAE and ClipPPOLoss; one iteration changes the parameters, finite losses."""
    from tensordict.nn import TensorDictModule
    from tensordict.nn.distributions import NormalParamExtractor
    from torchrl.collectors import Collector
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    torch.manual_seed(0)
    env = BatchedEnv("random_n4_v0", num_envs=16, **OPTS)
    env.set_seed(0)
    n, d = 4, 31
    actor_net = torch.nn.Sequential(
        MultiAgentMLP(d, 2 * 2, n_agents=n, centralised=False, share_params=True, depth=2, num_cells=32),
        NormalParamExtractor(),
    )
    module = TensorDictModule(
        actor_net, in_keys=[("agents", "observation")], out_keys=[("agents", "loc"), ("agents", "scale")]
    )
    spec = env.full_action_spec["agents", "action"]
    actor = ProbabilisticActor(
        module,
        spec=env.full_action_spec,
        in_keys=[("agents", "loc"), ("agents", "scale")],
        out_keys=[("agents", "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low[0], "high": spec.space.high[0]},
        return_log_prob=True,
        log_prob_key=("agents", "sample_log_prob"),
    )
    critic = TensorDictModule(
        MultiAgentMLP(d, 1, n_agents=n, centralised=True, share_params=True, depth=2, num_cells=32),
        in_keys=[("agents", "observation")],
        out_keys=[("agents", "state_value")],
    )
    collector = Collector(env, actor, frames_per_batch=16 * 50, total_frames=16 * 50)
    loss = ClipPPOLoss(actor_network=actor, critic_network=critic, normalize_advantage=False)
    loss.set_keys(
        reward=env.reward_key,
        action=env.action_key,
        sample_log_prob=("agents", "sample_log_prob"),
        value=("agents", "state_value"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    before = [p.detach().clone() for p in loss.parameters()]
    for batch in collector:
        assert batch["next", "agents", "reward"].shape == (16, 50, 4, 1)
        for key in ("done", "terminated"):
            batch.set(
                ("next", "agents", key), batch["next", key].unsqueeze(-1).expand(batch["next", env.reward_key].shape)
            )
        with torch.no_grad():
            loss.value_estimator(
                batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params
            )
        flat = batch.reshape(-1)
        for idx in torch.randperm(flat.numel()).split(200):
            out = loss(flat[idx])
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            assert torch.isfinite(total)
            opt.zero_grad()
            total.backward()
            opt.step()
    collector.shutdown()
    assert any(not torch.equal(a, b) for a, b in zip(before, loss.parameters()))


# -- the one-env PettingZooWrapper adapter -------------------------------------------------


def test_wrapper_check_env_specs_passes():
    from torchrl.envs.utils import check_env_specs

    env = make_env("random_n4_v0", seed=0, **OPTS)
    assert env.group_map == {"agent": [f"agent_{i}" for i in range(4)]}
    check_env_specs(env)


def test_wrapper_copies_get_distinct_layouts():
    states = [make_env("random_n4_v0", seed=0, index=i, **OPTS).reset()["state"] for i in range(3)]
    assert not torch.equal(states[0], states[1]) and not torch.equal(states[1], states[2])
    again = make_env("random_n4_v0", seed=0, index=1, **OPTS).reset()["state"]
    assert torch.equal(again, states[1])
