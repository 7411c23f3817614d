"""The PettingZoo step's info dicts: built in one pass from the core's buffers, they hold the same
keys (in the same order), the same Python types and the same values as a plain per-key reading
of the buffers (``reference_infos``: every entry of the spec's info plan read with ``.item()``
or copied), over many steps, episode ends included, on every scenario and fixed-size family and
in every mode."""

from __future__ import annotations

import numpy as np
import pytest

from formation_gym import spec as _spec
from formation_gym.envs import formation_v0
from formation_gym.errors import ScenarioError
from formation_gym.scenarios import builtin_names, family_names

MODES = [
    dict(mode="replace"),
    dict(mode="residual"),
    dict(mode="replace", shield="paper"),
    dict(mode="replace", shield="cbf"),
    dict(mode="residual", shield="cbf"),
    dict(mode="steer", shield="cbf"),
]


def reference_infos(env) -> dict[str, dict]:
    """Each agent's info read key by key from the spec's plan."""
    out = env._core.outputs()
    infos = {}
    for k, a in enumerate(env.possible_agents):
        info = {}
        for key, name, per_agent, j in _spec.info_plan(env.spec):
            x = out[name][0]
            if per_agent:
                x = x[k] if j is None else x[k, j]
            info[key] = x.item() if x.ndim == 0 else x.copy()
        infos[a] = info
    return infos


def assert_same(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for a in want:
        assert list(got[a]) == list(want[a]), a
        for key, w in want[a].items():
            g = got[a][key]
            assert type(g) is type(w), (a, key, type(g), type(w))
            if isinstance(w, np.ndarray):
                assert g.dtype == w.dtype and g.shape == w.shape and np.array_equal(g, w), (a, key)
            else:
                # Bit for bit (NaN equal to NaN): the same float, not a close one.
                assert g == w or (g != g and w != w), (a, key, g, w)


def sources() -> list[str]:
    names = list(builtin_names())
    for f in family_names():
        try:
            formation_v0.parallel_env(f)
        except ScenarioError:  # a family whose robot count varies is not a PettingZoo env
            continue
        names.append(f)
    return names


def test_fixed_size_families_are_covered():
    assert "random_n4_v0" in sources()


@pytest.mark.parametrize("scenario", sources())
@pytest.mark.parametrize("mode", MODES, ids=lambda d: "-".join(d.values()))
def test_infos_equal_a_plain_reading_of_the_buffers(scenario, mode):
    env = formation_v0.parallel_env(scenario, max_cycles=60, reset_noise=0.05, **mode)
    rng = np.random.default_rng(7)
    _, infos = env.reset(seed=3)
    assert_same(infos, reference_infos(env))
    ends = 0
    for _ in range(150):
        if not env.agents:
            ends += 1
            _, infos = env.reset()
            assert_same(infos, reference_infos(env))
        # Large actions: collisions, shield corrections and CBF activity, not only quiet steps.
        actions = {a: rng.uniform(-1.5, 1.5, 2) for a in env.agents}
        _, _, _, _, infos = env.step(actions)
        assert_same(infos, reference_infos(env))
    assert ends >= 2  # the episode statistics of finished episodes were compared too


def test_infos_are_not_views_of_the_core_buffers():
    env = formation_v0.parallel_env("paper_fig1_v0")
    _, infos = env.reset(seed=0)
    _, _, _, _, first = env.step({a: np.ones(2) for a in env.agents})
    kept = first["agent_0"]["reference_action"].copy()
    env.step({a: -np.ones(2) for a in env.agents})
    assert np.array_equal(first["agent_0"]["reference_action"], kept)
    ra = [first[a]["reference_action"] for a in env.possible_agents]
    assert not any(np.shares_memory(r, env._core.outputs()["reference_action"]) for r in ra)
