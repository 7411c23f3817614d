"""Exceptions raised by formation-gym. All scenario and action errors are ``ValueError``s."""

from formation_gym._core import ActionError, ScenarioError, SimulationError

__all__ = ["ScenarioError", "ActionError", "SimulationError"]
