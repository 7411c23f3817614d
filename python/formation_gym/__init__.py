"""formation-gym: robot formations that avoid obstacles, with a Rust core.

The core implements the plant and the control law of Chan, Jayawardhana & Scherpen,
"Distributed Obstacle Avoidance-Formation Control of Mobile Robotic Network with Coordinated
Group Stabilization" (MTNS 2018).
"""

from formation_gym._core import __version__
from formation_gym.errors import ActionError, ScenarioError, SimulationError
from formation_gym.scenarios import Scenario, builtin_names, load_scenario
from formation_gym.sim import Trajectory, simulate

__all__ = [
    "__version__",
    "ActionError",
    "Scenario",
    "ScenarioError",
    "SimulationError",
    "Trajectory",
    "builtin_names",
    "load_scenario",
    "simulate",
]
