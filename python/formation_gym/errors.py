"""Exceptions raised by formation-gym, one per kind of failure.

- ``ScenarioError`` (a ``ValueError``): a scenario or family does not parse or breaks a rule.
- ``OptionsError`` (``ValueError``): an env option or a batch/bench setting is unknown,
  mistyped or out of range.
- ``ActionError`` (``ValueError``): an action has the wrong shape or a non-finite value.
- ``LimitError`` (``ValueError``): a size is over a documented limit (envs, recorded samples,
  threads).
- ``PreconditionError`` (``RuntimeError``): a call in the wrong state, e.g. stepping an ended
  episode.
- ``SimulationError`` (``RuntimeError``): the integration diverged or used up its work budget.

Every message names the field (for a file, the file) and the value.

A cancelled long call (Ctrl-C) raises ``KeyboardInterrupt``.
"""

from formation_gym._core import (
    ActionError,
    LimitError,
    OptionsError,
    PreconditionError,
    ScenarioError,
    SimulationError,
)

__all__ = ["ScenarioError", "OptionsError", "ActionError", "LimitError", "PreconditionError", "SimulationError"]
