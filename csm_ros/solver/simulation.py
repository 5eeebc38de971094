"""Simulation: one scene's model, state, control and solver behind a small facade.

This is what the ROS node and the benchmarks drive::

    from csm_ros.scenes import load_scene
    from csm_ros.solver import Simulation

    sim = Simulation(load_scene("bar"))
    report = sim.step()                 # advances solver.dt
    xyz = sim.positions()               # float32 [N, 3] host copy [m]

Parameter changes (`set_params`) take effect at the next step; a change of
``solver.device`` migrates the whole state (topology, positions, velocities, plastic state,
fragments, commands) to the new device.
"""

from __future__ import annotations

import copy

import numpy as np
import warp as wp

from .collisions import body_spacing
from .control import Control
from .interactions import BarrierPlane, Projectile, interaction_from_spec
from .model import Model, cluster_bodies, resolve_device
from .params import SimParams, apply_overrides
from .solver import Solver, StepReport
from .state import State, initial_host_state

wp.config.quiet = True


def scene_interactions(scene) -> dict:
    """The scene's static planes and scripted interactions as named interaction objects."""
    out = {}
    for i, plane in enumerate(scene.planes):
        n = np.asarray(plane.normal, np.float64)
        out[plane.name or f"plane_{i}"] = BarrierPlane(n * float(plane.offset), n)
    for spec in scene.interactions:
        out[spec["name"]] = interaction_from_spec(spec)
    return out


#: Default collision radius in median particle spacings of the body.
CONTACT_RADIUS_FACTOR = 0.75


def body_radii(scene, radius: float = 0.0) -> np.ndarray:
    """Collision radius of every body [m]: `radius` if > 0, else half its median particle spacing."""
    if radius > 0.0:
        return np.full(len(scene.bodies), radius)
    return np.array([CONTACT_RADIUS_FACTOR * body_spacing(b.positions) for b in scene.bodies], np.float64)


def scene_params(scene, base=None, overrides: dict | None = None):
    """Parameters of a scene: defaults < the scene's own values < `overrides` (dotted names)."""
    params = base if base is not None else SimParams()
    params = apply_overrides(params, dict(scene.params))
    return apply_overrides(params, dict(overrides or {}))


class Simulation:
    """A running scene.

    Attributes:
        scene: the `SceneSpec` it was built from.
        params: current `SimParams`.
        model, state, control, solver: the four parts (see DESIGN.md).
        device: resolved Warp device name (``cpu``, ``cuda:0`` ...).
    """

    #: The solver class this simulation steps with (a benchmark may substitute a subclass).
    SOLVER = Solver

    def __init__(self, scene, params=None):
        self.scene = scene
        self.params = params if params is not None else scene_params(scene)
        self.device = resolve_device(self.params.solver_device)
        self._initial_topology = cluster_bodies(scene)
        self._body_radius = body_radii(scene, float(self.params.contact_particle_radius))
        self.control = Control()
        self._scene_interactions = scene_interactions(scene)
        for name, item in self._scene_interactions.items():
            self.control.add(name, item)
        self._build_initial()

    # -- construction -------------------------------------------------------------------------
    def _initial_host(self) -> dict:
        topo = self._initial_topology
        stretch = np.asarray(self.scene.initial_stretch, np.float64)
        positions = topo.rest_positions * stretch[None, :]
        velocities = np.zeros_like(positions)
        start = 0
        for body in self.scene.bodies:
            n = len(body.positions)
            velocities[start:start + n] = np.asarray(body.velocity, np.float64)
            start += n
        return initial_host_state(topo, positions, velocities)

    def _build_initial(self) -> None:
        self.model = Model(self._initial_topology, self.device, self._body_radius,
                           body_material=[b.material for b in self.scene.bodies],
                           body_cluster_radius=[b.clustering.neighbor_radius for b in self.scene.bodies],
                           cluster_collision_blend=float(self.scene.extra.get("collision_restitution", 0.5)))
        host = self._initial_host()
        pieces = len(np.unique(host["particle_fragment"]))
        self.state = State.from_host(self.model, host, self._initial_topology,
                                     next_fragment_id=int(host["particle_fragment"].max(initial=-1)) + 1)
        self.solver = self.SOLVER(self.model, self.params)
        self.solver.fragment_count = pieces

    # -- running ------------------------------------------------------------------------------
    def step(self, *, profile: bool = False) -> StepReport:
        return self.solver.step(self.state, self.control, profile=profile)

    def set_params(self, params) -> None:
        """Adopt new parameters at the next step (migrating if the device changed)."""
        device = resolve_device(params.solver_device)
        self.params = params
        if device != self.device:
            self.to_device(device)
        self.solver.notify_params_changed(params)

    def update_params(self, **overrides) -> None:
        """`set_params` with dotted-name overrides, e.g. ``update_params(**{"material.stiffness": 0.5})``."""
        self.set_params(apply_overrides(self.params, overrides))

    def reset(self) -> None:
        """Back to the scene's initial state: the scene's interactions as loaded, no projectiles,
        no pending impulses. Parameters and interactions added at runtime (other than
        projectiles) are kept."""
        self.control.take_impulses()
        for name, item in self.control.snapshot()[0].items():
            if isinstance(item, Projectile):
                self.control.remove(name)
        for name, item in self._scene_interactions.items():
            self.control.add(name, copy.deepcopy(item))
        self._build_initial()

    def to_device(self, device: str) -> None:
        """Move model, state and solver to `device`, carrying every live value."""
        device = resolve_device(device)
        host, topology = self.state.to_host(), self.state.topology.host()
        if self.solver.fracture is not None:
            self.state.next_fragment_id = self.solver.fracture.pieces()[1]
        time, step, next_id = self.state.time, self.state.step, self.state.next_fragment_id
        self.model = self.model.to_device(device)
        self.state = State.from_host(self.model, host, topology, time, step, next_id)
        self.device = device
        self.params = apply_overrides(self.params, {"solver.device": device})
        fragments = self.solver.fragment_count
        self.solver = self.SOLVER(self.model, self.params)
        self.solver.fragment_count = fragments

    # -- read-out -----------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self.state.time

    @property
    def step_count(self) -> int:
        return self.state.step

    @property
    def particle_count(self) -> int:
        return self.state.particle_count

    @property
    def cluster_count(self) -> int:
        return self.state.cluster_count

    def positions(self) -> np.ndarray:
        """float32 [N, 3] particle positions [m] (host copy)."""
        return self.state.particle_q.numpy()[: self.state.particle_count].copy()

    def velocities(self) -> np.ndarray:
        """float32 [N, 3] particle velocities [m/s] (host copy)."""
        return self.state.particle_qd.numpy()[: self.state.particle_count].copy()

    def output_arrays(self) -> dict[str, wp.array]:
        """Device arrays of the published fields (capacity-sized; the first `particle_count`
        rows are live): ``positions`` vec3 [m], ``fragment`` int, ``cluster`` int (dominant
        cluster), ``strain`` float (largest elastic stretch - 1, blended). For consumers that
        copy them off the device themselves (the node's pinned staging)."""
        cluster, strain = self.solver.particle_fields(self.state)
        return {"positions": self.state.particle_q, "fragment": self.state.particle_fragment,
                "cluster": cluster, "strain": strain}

    def point_fields(self) -> dict[str, np.ndarray]:
        """Per-particle output fields (host copies): ``fragment`` int32 [N], ``cluster`` int32 [N]
        (dominant cluster), ``strain`` float32 [N] (largest elastic stretch - 1, blended)."""
        n = self.state.particle_count
        arrays = self.output_arrays()
        return {
            "fragment": arrays["fragment"].numpy()[:n].astype(np.int32),
            "cluster": arrays["cluster"].numpy()[:n].astype(np.int32),
            "strain": arrays["strain"].numpy()[:n].astype(np.float32),
        }
