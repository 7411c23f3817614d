"""Spaces and info dicts built from the core's spec (``_core.Env.spec()``): the only place a
face learns sizes, bounds, agent names and output names.

Example:
    >>> import formation_gym as fg
    >>> from formation_gym import _core, spec
    >>> s = _core.Env(fg.load_scenario("paper_fig1_v0")).spec()
    >>> spec.box(s["observation"]).shape, spec.box(s["action"]).high.tolist()
    ((24,), [1.0, 1.0])
    >>> [b["name"] for b in s["obs_blocks"]]
    ['zeta', 'u_group', 'neighbours', 'obstacles']
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

__all__ = ["box", "agent_info_keys", "info_plan", "OUTPUT_OF_STEP"]

#: Outputs that a step returns on its own (not in infos).
OUTPUT_OF_STEP = ("obs", "reward", "terminated", "truncated")


def box(array_spec: dict[str, Any], shape: tuple[int, ...] | None = None) -> spaces.Box:
    """The Box of an array spec (unbounded axes get +-inf); ``shape`` overrides the spec's."""
    dtype = np.dtype(array_spec["dtype"])
    lo = -np.inf if array_spec["low"] is None else array_spec["low"]
    hi = np.inf if array_spec["high"] is None else array_spec["high"]
    return spaces.Box(lo, hi, tuple(array_spec["shape"]) if shape is None else shape, dtype)


def info_plan(spec: dict[str, Any]) -> list[tuple[str, str, bool, int | None]]:
    """What a PettingZoo agent's info dict holds, in schema order: (info key, output name, per
    agent, column or None). Every per-agent output but the observation and the reward
    (``reward_terms`` as ``reward/<term>``, one column each), then every per-env scalar output
    (flags and episode statistics) but terminated/truncated."""
    plan: list[tuple[str, str, bool, int | None]] = []
    for o in spec["outputs"]:
        name = o["name"]
        if name in OUTPUT_OF_STEP:
            continue
        if name == "reward_terms":
            plan += [(f"reward/{t}", name, True, j) for j, t in enumerate(spec["reward_terms"])]
        elif o["per_agent"] or o["shape"] == []:
            plan.append((name, name, o["per_agent"], None))
    return plan


def agent_info_keys(spec: dict[str, Any]) -> list[str]:
    """The keys of a PettingZoo agent's info dict, in schema order (see ``info_plan``)."""
    return [key for key, *_ in info_plan(spec)]
