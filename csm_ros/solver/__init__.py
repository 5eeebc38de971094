"""The solver: pure Warp + NumPy, no ROS import.

Model (static description, capacities) / State (dynamic arrays and the topology) / Control (queued commands) /
Solver (the step) are separate; `Simulation` bundles them for one scene.
"""

from .control import CommandError, Control
from .model import Model, resolve_device
from .params import PARAM_SPECS, ParamError, SimParams
from .simulation import Simulation, scene_params
from .solver import Solver, StepReport
from .state import State

__all__ = ["CommandError", "Control", "Model", "PARAM_SPECS", "ParamError", "SimParams", "Simulation", "Solver",
           "State", "StepReport", "resolve_device", "scene_params"]
