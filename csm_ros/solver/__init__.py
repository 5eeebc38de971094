"""The solver: pure Warp + NumPy, no ROS import.

Model (static description, capacities) / State (dynamic arrays and the topology) / Control (queued commands) /
Solver (the step) are separate; `Simulation` bundles them for one scene.
"""

from csm_ros.solver.commands.control import CommandError, Control
from csm_ros.solver.data.model import Model, resolve_device
from csm_ros.solver.data.state import State
from csm_ros.solver.step.simulation import Simulation, scene_params
from csm_ros.solver.step.solver import Solver, StepReport
from csm_ros.spec.params import PARAM_SPECS, ParamError, SimParams

__all__ = ["CommandError", "Control", "Model", "PARAM_SPECS", "ParamError", "SimParams", "Simulation", "Solver",
           "State", "StepReport", "resolve_device", "scene_params"]
