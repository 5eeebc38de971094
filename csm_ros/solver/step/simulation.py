"""Simulation: one scene's model, state, control and solver behind a small facade.

This is what the ROS node and the benchmarks drive::

    from csm_ros.scenes import load_scene
    from csm_ros.solver import Simulation

    sim = Simulation(load_scene("bar"))
    report = sim.step()                 # advances solver.dt
    xyz = sim.positions()               # float32 [N, 3] host copy [m] (float64 in float64 precision)

Parameter changes (`set_params`) take effect at the next step; a change of
``solver.device`` or ``solver.precision`` migrates the whole state (topology, positions, velocities, plastic state,
fragments, commands) to the new device.

Non-finite states: every step ends with a device check of the positions and velocities
(`kernels/health.py`). When it finds an inf or NaN, or a runaway state that is still finite (a
particle faster than `health.MAX_SPEED` or farther than `health.MAX_DISTANCE` from the origin),
the simulation goes back to its last confirmed checkpoint (`step/checkpoint.py`: device copies
of the whole state, topology included, taken before the first step, before every parameter
change and every ``solver.checkpoint_interval`` seconds of simulated time) with the parameters
in force then: a change made since is refused, the report of the step during which the host
learnt of it carries a `Recovery` (how far back it went, in seconds and steps), a
RuntimeWarning says what happened and `recoveries` counts it. Commands (impulses,
interactions) are not undone. The simulated time continues from the restored time: it runs
back by `Recovery.back_s` (a consumer that published it, as the node does on /clock, says so).
A step that is rolled back because it failed (the failing step and those submitted after it)
reports no fracture events; its report, if it is the one carrying the `Recovery`, has the
restored state's counts.

The host does not wait for a step to learn whether it stayed finite: the flag travels in the
step's row of the solver's `mirror.StepMirror`, read once it has arrived. On the CPU that is
right after the step; on a GPU up to `mirror.MAX_LEAD` steps later, so the steps submitted
after the failing one are discarded with it (the checkpoint is older than all of them). A
recovery only ever goes back to a checkpoint of a state known to be finite: a periodic one is
pending until its step's row has arrived finite (`checkpoint.Checkpoints`); a parameter change
first waits for the steps in flight and, if one of them failed, recovers before it applies
(the refused change reverted, the new one kept; the next step's report carries that
`Recovery`).
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass

import numpy as np
import warp as wp

from csm_ros.solver.commands.control import Control
from csm_ros.solver.commands.interactions import BarrierPlane, Projectile, interaction_from_spec
from csm_ros.solver.contact.collisions import body_spacing
from csm_ros.solver.data.materials import fracture_possible
from csm_ros.solver.data.model import Model, check_memory, cluster_bodies, resolve_device
from csm_ros.solver.data.state import State, initial_host_state
from csm_ros.solver.step.checkpoint import Checkpoints, Snapshot
from csm_ros.solver.step.solver import Solver, StepReport
from csm_ros.spec.params import PARAM_SPECS, SimParams, apply_overrides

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


@dataclass
class Recovery:
    """What the non-finite policy did after a step (see the module docstring).

    Attributes:
        step: the step whose state was non-finite (or ran away); time: its end time [s].
        restored_step: the step the checkpoint was taken at (the simulation continues from it);
            restored_time: its time [s].
        reverted: dotted parameter name -> (refused value, restored value).
        from_step: the newest step submitted when the host learnt of the failure (on a GPU up to
            `mirror.MAX_LEAD` steps after `step`); from_time: its end time [s], the latest
            simulated time a consumer may have published.
    """

    step: int
    time: float
    restored_step: int
    reverted: dict
    restored_time: float = 0.0
    from_step: int = -1
    from_time: float = 0.0

    @property
    def back_steps(self) -> int:
        """Steps the simulation went back (from `from_step` to `restored_step`)."""
        return max(self.from_step, self.step) - self.restored_step

    @property
    def back_s(self) -> float:
        """Simulated time the simulation went back [s] (from `from_time` to `restored_time`)."""
        return max(self.from_time, self.time) - self.restored_time

    def describe(self) -> str:
        refused = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in self.reverted.items()) or "no parameter change"
        return (f"non-finite or runaway positions or velocities after step {self.step} (t = {self.time:.4g} s): "
                f"restored the checkpoint of step {self.restored_step} (t = {self.restored_time:.4g} s), "
                f"{self.back_s:.4g} s and {self.back_steps} steps back; reverted: {refused}")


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
        #: Check every step for a non-finite state and recover (module docstring); False skips
        #: the check's read-back.
        self.guard = True
        #: Number of recoveries from a non-finite state; `last_recovery`: the latest `Recovery`.
        self.recoveries = 0
        self.last_recovery: Recovery | None = None
        #: the checkpoints a recovery goes back to (`step/checkpoint.py`)
        self.checkpoints = Checkpoints()
        self._unreported: Recovery | None = None  # a recovery made outside a step, for the next report
        check_memory(sum(len(b.positions) for b in scene.bodies), self.device)
        self._initial_topology, self._cluster_radius = cluster_bodies(scene, int(self.params.solver_seed))
        self._body_radius = body_radii(scene, float(self.params.contact_particle_radius))
        self.control = Control()
        self._limit_projectiles()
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
        materials = [b.material for b in self.scene.bodies]
        self.model = Model(self._initial_topology, self.device, self._body_radius,
                           body_material=materials,
                           body_cluster_radius=self._cluster_radius,
                           cluster_collision_blend=float(self.scene.extra.get("collision_restitution", 0.5)),
                           precision=self.params.solver_precision,
                           fracture=fracture_possible(self.params, materials))
        host = self._initial_host()
        pieces = len(np.unique(host["particle_fragment"]))
        self.state = State.from_host(self.model, host, self._initial_topology,
                                     next_fragment_id=int(host["particle_fragment"].max(initial=-1)) + 1)
        self.solver = self.SOLVER(self.model, self.params)
        self.solver.fragment_count = pieces
        self.control.time = self.state.time

    # -- running ------------------------------------------------------------------------------
    def step(self, *, profile: bool = False) -> StepReport:
        """Advance one step of ``solver.dt``; with `guard`, recover from a non-finite result
        (the report's ``recovery`` is then set)."""
        if self.guard and self.checkpoints.confirmed is None:
            self.checkpoints.take(self, confirmed=True)
        report = self.solver.step(self.state, self.control, profile=profile)
        if self.guard:
            bad = self.solver.first_nonfinite_step()  # (never waits: the rows that have arrived)
            if bad is not None:
                report.recovery = self._recover(bad)
                # (this step is discarded with the failing one: no events, the restored counts)
                report.discard((self.state.particle_count, self.state.cluster_count, self.solver.fragment_count))
            else:
                if self._unreported is not None:
                    report.recovery, self._unreported = self._unreported, None
                self.checkpoints.update(self, float(self.params.solver_checkpoint_interval))
        return report

    def failed_unrecovered(self) -> bool:
        """Whether a step already submitted left a non-finite state that the next step will
        recover from (never waits: the steps whose rows have arrived; with `guard` only). A
        consumer about to publish the current state skips it then."""
        return self.guard and self.solver.first_nonfinite_step() is not None

    def prepare_step(self) -> str:
        """Do now what the next step would do before it launches - adopt the rows of the steps
        that have finished, grow the buffers if due, capture the step graph if due - so the
        step itself only launches (`Solver.prepare`). For a caller with time to spare (the node
        between frames); returns what it did ("" if nothing, else "grow", "capture" or
        "grow+capture")."""
        return self.solver.prepare(self.state)

    def _recover(self, bad_step: int) -> Recovery:
        """Go back to the newest checkpoint of a step before `bad_step` (`Checkpoints.settle`)."""
        self.checkpoints.settle(self.solver.mirror.last_read, bad_step)
        snap = self.checkpoints.confirmed.snapshot()  # (the one host read of a recovery)
        reverted = {}
        for spec in PARAM_SPECS:
            new, old = self.params.get(spec.name), snap.params.get(spec.name)
            if new != old and spec.name != "solver.device":
                reverted[spec.name] = (new, old)
        dt = float(self.params.solver_dt)
        rec = Recovery(bad_step, self.state.time - dt * (self.state.step - bad_step), snap.step, reverted,
                       restored_time=snap.time, from_step=self.state.step, from_time=self.state.time)
        self.restore(snap)
        self.recoveries += 1
        self.last_recovery = rec
        warnings.warn(rec.describe(), RuntimeWarning, stacklevel=3)
        return rec

    def _limit_projectiles(self) -> None:
        self.control.projectile_lifetime = float(self.params.projectile_lifetime)
        self.control.max_projectiles = int(self.params.projectile_max_count)

    def snapshot(self) -> Snapshot:
        """A host copy of the state at this step boundary (`restore` continues from it)."""
        if self.solver.fracture is not None:
            self.state.next_fragment_id = self.solver.fracture.pieces()[1]
        s = self.state
        return Snapshot(s.to_host(), s.topology.host(), s.time, s.step, s.next_fragment_id,
                        self.solver.fragment_count, self.params, s.toughness_key)

    def restore(self, snap: Snapshot, device: str | None = None) -> None:
        """Continue from `snap` (on `device`, default the current one) with its parameters (in
        its ``solver.precision``); the control (interactions, queued impulses) stays as it is."""
        device = resolve_device(device or self.device)
        precision = snap.params.solver_precision
        if device != self.model.device or precision != self.model.precision.name:
            self.model = self.model.to_device(device, precision)
        self.state = State.from_host(self.model, snap.host, snap.topology, snap.time, snap.step, snap.next_fragment_id)
        self.state.toughness_key = snap.toughness_key
        self.device = device
        self.params = apply_overrides(snap.params, {"solver.device": device})
        self.solver = self.SOLVER(self.model, self.params)
        self.solver.fragment_count = snap.fragments
        self.control.time = snap.time
        self._limit_projectiles()

    def set_params(self, params) -> None:
        """Adopt new parameters at the next step (migrating if the device or the precision
        changed). With
        `guard`, the state before the change is kept as the checkpoint to recover to."""
        device = resolve_device(params.solver_device)
        if self.guard and params != self.params and self.checkpoints.confirmed is not None and self.solver.nonfinite():
            # a step in flight failed: recover first (refusing the change it ran under), then
            # apply what this call changes on top of the restored parameters
            failed = self.params
            self._unreported = self._recover(self.solver.first_nonfinite_step())
            params = apply_overrides(self.params, {spec.name: params.get(spec.name) for spec in PARAM_SPECS
                                                   if params.get(spec.name) != failed.get(spec.name)})
        if self.guard and params != self.params:
            # (`nonfinite` above waited for every step in flight: they all ended finite)
            self.checkpoints.confirm_all()
            self.checkpoints.take(self, confirmed=True)
        self.params = params
        self._limit_projectiles()
        if device != self.device or params.solver_precision != self.model.precision.name:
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
        self.checkpoints.clear()
        self._build_initial()

    def to_device(self, device: str) -> None:
        """Move model, state and solver to `device`, carrying every live value."""
        self.restore(self.snapshot(), device)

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

    @property
    def planes_dropped(self) -> int:
        """Split half-spaces a full self-collision proxy (16 per cluster) could not take so far
        (profile reference_2016: those splits collide as if uncut; 0 on the other profile and
        without fracture), as of the last step whose results arrived (no wait)."""
        fracture = self.solver.fracture
        return fracture.planes_dropped if fracture is not None else 0

    def positions(self) -> np.ndarray:
        """float32 [N, 3] particle positions [m] (host copy; float64 in float64 precision)."""
        return self.state.particle_q.numpy()[: self.state.particle_count].copy()

    def velocities(self) -> np.ndarray:
        """float32 [N, 3] particle velocities [m/s] (host copy; float64 in float64 precision)."""
        return self.state.particle_qd.numpy()[: self.state.particle_count].copy()

    def output_arrays(self) -> dict[str, wp.array]:
        """Device arrays of the published fields (capacity-sized; the first `particle_count`
        rows are live): ``positions`` vec3 [m], ``fragment`` int, ``cluster`` int (dominant
        cluster), ``strain`` float (largest elastic stretch - 1, blended). For consumers that
        copy them off the device themselves (the node's pinned staging)."""
        cluster, strain = self.solver.particle_fields(self.state)
        return {"positions": self.state.particle_q, "fragment": self.state.particle_fragment,
                "cluster": cluster, "strain": strain}

    def packed_points(self, palette: np.ndarray) -> wp.array:
        """The live particles packed on the device in the published PointCloud2 layout
        (`kernels/output.CloudPoint`, 28 bytes a point, `ros/pointcloud.POINT_DTYPE`): a
        capacity-sized device array whose first `particle_count` rows are this step's, packed
        behind the step without waiting for it (read the count once the rows are needed).
        `palette`: uint32 [P] 0x00RRGGBB colours cycled by fragment id (uploaded once per
        palette object and device)."""
        cached = getattr(self, "_palette", None)
        if cached is None or cached[0] is not palette or cached[1] != self.device:
            colours = wp.array(np.asarray(palette, "<u4").view("<i4"), dtype=wp.int32, device=self.device)
            self._palette = cached = (palette, self.device, colours)
        return self.solver.pack_points(self.state, cached[2])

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
