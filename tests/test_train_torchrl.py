"""TorchRL's PettingZooWrapper over formation_gym (tests/test_train_torchrl.py): the specs
check, seeded copies see different layouts, and one iteration of a shared-parameter policy
(rollout, loss, gradient step) runs. Skipped without torchrl."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from formation_gym.train.torchrl_env import make_env  # noqa: E402

# torchrl 0.15 warns on every wrapper built with a PettingZoo other than 1.24.3 (third party;
# it says nothing about this env).
pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")

OPTS = {"mode": "residual", "shield": "cbf", "max_cycles": 40}


def test_check_env_specs_passes():
    from torchrl.envs.utils import check_env_specs

    env = make_env("random_n4_v0", seed=0, **OPTS)
    assert env.group_map == {"agent": [f"agent_{i}" for i in range(4)]}
    check_env_specs(env)


def test_copies_get_distinct_layouts():
    states = [make_env("random_n4_v0", seed=0, index=i, **OPTS).reset()["state"] for i in range(3)]
    assert not torch.equal(states[0], states[1]) and not torch.equal(states[1], states[2])
    again = make_env("random_n4_v0", seed=0, index=1, **OPTS).reset()["state"]
    assert torch.equal(again, states[1])


def test_one_iteration_of_a_shared_parameter_policy():
    from tensordict.nn import TensorDictModule

    torch.manual_seed(0)
    env = make_env("random_n4_v0", seed=1, **OPTS)
    net = torch.nn.Sequential(torch.nn.Linear(31, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2), torch.nn.Tanh())
    policy = TensorDictModule(net, in_keys=[("agent", "observation")], out_keys=[("agent", "action")])
    td = env.rollout(20, policy, auto_reset=True, break_when_any_done=False)
    assert td["agent", "action"].shape == (20, 4, 2)
    reward = td["next", "agent", "reward"]
    assert reward.dtype == torch.float32 and torch.isfinite(reward).all()
    # One gradient step on a surrogate (actions re-evaluated, weighted by the reward-to-go).
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    rtg = reward.flip(0).cumsum(0).flip(0).squeeze(-1)
    loss = -(net(td["agent", "observation"]).sum(-1) * (rtg - rtg.mean())).mean()
    before = [p.detach().clone() for p in net.parameters()]
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)
    assert any(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
