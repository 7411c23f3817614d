"""The default reward pays for reaching the goal in formation, not for crashing."""

from __future__ import annotations

import numpy as np
import pytest

import formation_gym as fg


def _team_return(source, policy, **options) -> tuple[float, bool, bool]:
    env = fg.parallel_env(source, **options)
    obs, _ = env.reset(seed=0)
    total, success, collision = 0.0, False, False
    while env.agents:
        obs, rewards, _, _, infos = env.step(policy(env))
        total += sum(rewards.values())
        success |= infos[env.possible_agents[0]]["success"] > 0
        collision |= infos[env.possible_agents[0]]["collision"] > 0
    return total, success, collision


def _still(env):
    return {a: np.zeros(2) for a in env.agents}


def _crash(env):
    """Every robot at full speed toward the centre of its nearest obstacle."""
    centres = np.array([o["center"] for o in env.scenario.to_dict()["obstacles"]])
    p = env.positions()
    out = {}
    for k, a in enumerate(env.agents):
        q = p[env.spec["controlled"][k]]
        d = centres[np.argmin(np.linalg.norm(centres - q, axis=1))] - q
        out[a] = d / np.linalg.norm(d)
    return out


@pytest.mark.parametrize("source", ["paper_fig1_v0", "paper_fig2_v0", "random_n4_v0"])
def test_the_papers_law_beats_idling_which_beats_crashing(source):
    law, law_success, law_collision = _team_return(source, _still, mode="residual")  # zero residual: the law
    idle, _, idle_collision = _team_return(source, _still)
    crash, _, crash_collision = _team_return(source, _crash)
    assert crash_collision and not law_collision and not idle_collision
    assert law > idle + 50 and idle > crash + 50, (law, idle, crash)
    if source.startswith("paper"):
        assert law_success and law > 0, law
