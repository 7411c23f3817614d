"""formation-gym: robot formations that avoid obstacles, with a Rust core.

The core implements the plant and the control law of Chan, Jayawardhana & Scherpen,
"Distributed Obstacle Avoidance-Formation Control of Mobile Robotic Network with Coordinated
Group Stabilization" (MTNS 2018).
"""

import gymnasium as _gym

from formation_gym._core import __version__
from formation_gym.batch import BatchEnv, FormationVectorEnv
from formation_gym.envs.formation_v0 import env, parallel_env
from formation_gym.errors import (
    ActionError,
    LimitError,
    OptionsError,
    PreconditionError,
    ScenarioError,
    SimulationError,
)
from formation_gym.scenarios import (
    Family,
    Scenario,
    builtin_names,
    family_names,
    load_family,
    load_scenario,
    sample_scenario,
)
from formation_gym.server import serve
from formation_gym.sim import Trajectory, simulate
from formation_gym.single import FormationSingleEnv, make_single

if "formation_gym/Formation-v0" not in _gym.registry:
    _gym.register(
        id="formation_gym/Formation-v0",
        entry_point="formation_gym.single:FormationSingleEnv",
        vector_entry_point="formation_gym.batch:FormationVectorEnv",
    )

__all__ = [
    "__version__",
    "ActionError",
    "LimitError",
    "OptionsError",
    "PreconditionError",
    "BatchEnv",
    "FormationVectorEnv",
    "Scenario",
    "ScenarioError",
    "SimulationError",
    "Trajectory",
    "FormationSingleEnv",
    "Family",
    "builtin_names",
    "family_names",
    "load_family",
    "sample_scenario",
    "env",
    "make_single",
    "parallel_env",
    "load_scenario",
    "serve",
    "simulate",
]
