"""Solver: advances a `State` by one step of clustered shape matching.

``Solver.step(state, control)`` runs ``solver.substeps`` substeps of the stage list chosen by
`pipeline.build_pipeline` (ALGORITHM.md section 6 order), then fracture when enabled (detection
and the whole topology change on the device, `fracture.FractureStage`). The device part of a
step is captured once into a graph and replayed (a CUDA graph on GPUs; on the CPU Warp records
the launches and replays them natively, without the Python launch overhead); after a change of
the parameters or of the set of planes/projectiles the step runs eagerly and is captured again
once `CAPTURE_AFTER_STEPS` steps have passed without one. A topology change (fracture) is part
of the graph: the kernels launch over the buffer capacities and read the live counts from
`state.topology.active` (`kernels/active.py`); only a reallocation of the buffers (outside the
capture, before a step's launch or in `prepare`) makes the step be captured again. The buffers grow
ahead of need (`GROW_AT`), by copies on the device that wait for nothing.

The host never waits for a step it has submitted: each step ends with its row of the
`mirror.StepMirror` (the non-finite flag, the fracture counters; the colliders' wrench rows
beside it, `ColliderStage.record`) copied asynchronously to
pinned memory, and the solver adopts the rows that have arrived before later steps, running at
most `mirror.MAX_LEAD` steps ahead of the device. What needs the latest step (a live count, a
report's events, a read-out) waits for it then. `prepare` does the next step's host work
(growth, capture) ahead of time, for a caller with time to spare between steps.
"""

from __future__ import annotations

import time as _time
import warnings
import weakref

import numpy as np
import warp as wp

from csm_ros.solver.commands.control import Control
from csm_ros.solver.commands.interactions import InteractionTables
from csm_ros.solver.contact.colliders import Collider, ColliderStage
from csm_ros.solver.contact.collisions import CollisionStage
from csm_ros.solver.contact.reference_collisions import ReferenceCollisionStage
from csm_ros.solver.data.device_params import DeviceParams, structure_changed
from csm_ros.solver.kernels import topology_change as ftk
from csm_ros.solver.kernels.profile import REFERENCE_2016, profile_code
from csm_ros.solver.step import host_load, host_threads
from csm_ros.solver.step.mirror import StepMirror
from csm_ros.solver.step.pipeline import Pipeline, build_pipeline
from csm_ros.solver.step.substep import Substep, substep_stages
from csm_ros.solver.topology.fracture import FractureStage
from csm_ros.spec.params import SPEC_BY_NAME


class StepReport:
    """What one step did.

    Attributes:
        step: index of the step just completed (1 for the first).
        time: simulated time at the end of the step [s].
        wall_ms: host wall time of the step [ms] (on CUDA: submission time unless synchronised).
        fractures: fracture events of this step.
        particle_count, cluster_count, fragment_count: live counts after the step.
        stages: the stages that ran.
        timings: per-stage wall times [ms] when the step was profiled, else empty.
        launch: how the device part ran: "graph" (a captured graph replayed), "capture" (captured
            this step, then launched), "eager" (kernel by kernel: profiling, graphs off, or
            the CAPTURE_AFTER_STEPS steps after a change).
        recovery: set by `Simulation.step` when the step ended non-finite and the simulation
            went back to its checkpoint (`simulation.Recovery`: how far back in ``back_s``
            seconds and ``back_steps`` steps), else None; such a step reports no fracture
            events and the counts of the restored state (`discard`).

    With fracture on, `fractures` and the counts come from the step's row of the solver's
    `mirror.StepMirror`: filled in as soon as that row has arrived (the solver reads rows
    without waiting, between later steps); a read before that waits (on a GPU) for the step,
    so a caller that only steps never synchronises.
    """

    def __init__(self, step: int, time: float, wall_ms: float, *, stages: tuple = (), timings: dict | None = None,
                 launch: str = "eager", fractures: list | None = None, counts: tuple = (0, 0, 1), resolve=None):
        self.step, self.time, self.wall_ms = step, time, wall_ms
        self.stages, self.timings, self.launch = stages, timings if timings is not None else {}, launch
        self._fractures, self._counts, self._resolve = fractures or [], counts, resolve
        self.recovery = None

    def discard(self, counts: tuple) -> None:
        """The step was rolled back (`Simulation`): it reports no fracture events and `counts`
        (particles, clusters, fragments) of the state the simulation continues from."""
        self._fractures, self._counts, self._resolve = [], tuple(counts), None

    def _resolved(self) -> None:
        if self._resolve is not None:
            resolve, self._resolve = self._resolve, None
            self._fractures, self._counts = resolve()

    @property
    def arrived(self) -> bool:
        """Whether the step's results are on the host (reading them then waits for nothing)."""
        return self._resolve is None

    @property
    def fractures(self) -> list:
        self._resolved()
        return self._fractures

    @property
    def particle_count(self) -> int:
        self._resolved()
        return self._counts[0]

    @property
    def cluster_count(self) -> int:
        self._resolved()
        return self._counts[1]

    @property
    def fragment_count(self) -> int:
        self._resolved()
        return self._counts[2]


#: Toughness multiplier of clusters that straddle a grip plane (ALGORITHM.md section 3, decision 4).
GRIP_TOUGHNESS_SCALE = 10.0


#: Steps without a parameter or interaction-set change before the step is captured (again) as a
#: graph; until then it runs eagerly.
CAPTURE_AFTER_STEPS = 2

#: With fracture, the buffers grow (doubling, within the model's cap) as soon as a live count
#: passes this fraction of its capacity, before a split needs the room.
GROW_AT = 0.75


class Solver:
    """Stateless with respect to the scene: owns only scratch buffers and the captured graph."""

    #: Every stage on whatever the scene needs (a benchmark's subclass sets it; `bench/pruning.py`).
    ALL_STAGES = False

    def __init__(self, model, params, *, use_graph: bool = True):
        self.model = model
        self.params = params
        self._graph = None
        self._graph_key = None
        #: (key, graph) of the step captured for another host-thread count of the same state and
        #: buffers, kept so that a load that comes and goes (`host_load`) switches back without a
        #: capture; dropped with the graph
        self._spare = None
        self.use_graph = use_graph
        self._steps_unchanged = 0  # steps since the graph was last invalidated
        self._control_version = None  # (id of the Control, its version) last uploaded
        self._control = Control()  # the Control of the last step (`step` without one reuses it)
        self._toughness_dirty = False  # set when the grips differ from those of state.toughness_key
        self.tables = InteractionTables(model.device, model.precision)
        #: the parameters the kernels read (material rows, the step row), rewritten in place
        self.device_params = DeviceParams(model.device, model.body_material, model.precision)
        self.device_params.update(params)
        #: 1 / the last substep's length [1/s] (+inf before the first; `step_row.substep_inv_h_vel`)
        self._last_inv_h = wp.full(1, float("inf"), dtype=model.precision.real, device=model.device)
        self._allocate_scratch()
        #: the steps' rows on the host (non-finite flag, fracture counters), read without waiting
        self.mirror = StepMirror(model.device, ftk.COUNTER_SLOTS, model.precision)
        self._first_nonfinite = None  # the first step whose row showed a non-finite state
        self._open_reports: dict = {}  # step -> weak reference to its StepReport, until its row arrives
        self._cloud = None  # the packed output points (`pack_points`), made when first asked for
        self.fracture = None  # the FractureStage, made by `attach` when a step first needs it
        self.collisions = None
        self.self_collisions = None  # reference_2016 profile only
        self.collider_stage = None  # kinematic colliders (`colliders.py`), made when a scene first has one
        self._fragment_count = 1
        self.pipeline = self._build_pipeline()

    @property
    def use_graph(self) -> bool:
        """Whether steps are captured and replayed as one graph; set False, every step launches
        its kernels from Python (eager) and the captured graph, if any, is dropped (set True
        again, the step is captured again once nothing changed for `CAPTURE_AFTER_STEPS` steps)."""
        return self._use_graph

    @use_graph.setter
    def use_graph(self, on: bool) -> None:
        self._use_graph = bool(on)
        if not on:
            self._invalidate_graph()

    @property
    def graph(self):
        """The captured step graph the next step replays (`host_threads.capture_launch`
        launches it), None while steps run eagerly."""
        return self._graph

    # -- notifications ------------------------------------------------------------------------
    def _invalidate_graph(self) -> None:
        """The captured step no longer matches (parameters, interaction set, stages): drop it.
        It is captured again once nothing has changed for `CAPTURE_AFTER_STEPS` steps, so a
        command stream that changes the interaction set every step runs eagerly instead of
        paying a capture per step (a fracture does not invalidate: see `notify_model_changed`)."""
        self._graph = self._spare = None
        self._steps_unchanged = 0

    def notify_params_changed(self, params) -> None:
        """New parameter values take effect at the next step: the device rows are rewritten in
        place (`data/device_params.py`), and the captured step is kept unless the change alters
        what it records (a parameter that is not `device_params.LIVE`, or the stage list)."""
        old, old_pipeline = self.params, self.pipeline
        self.params = params
        self.device_params.update(params)
        self.pipeline = self._build_pipeline()
        if structure_changed(old, params) or self.pipeline != old_pipeline:
            self._invalidate_graph()

    def notify_model_changed(self) -> None:
        """The topology was re-uploaded (and possibly reallocated). The captured step stays
        valid unless the buffers were reallocated (the graph key holds the capacities)."""
        if self._x_corr.shape[0] != self.model.particle_capacity or \
                self._cluster_com.shape[0] != self.model.cluster_capacity or \
                self._limit_start_offset.shape[0] != self.model.membership_capacity:
            self._allocate_scratch()
        # buffers follow the capacities here, outside the captured step (no allocation in a graph)
        if self.fracture is not None:
            self.fracture.fit_capacity()
        if self.collisions is not None:
            self.collisions.fit_capacity()
        if self.collider_stage is not None:
            self.collider_stage.fit_capacity()
        # (the grip toughness multipliers are rows of the state, kept by the reallocation: a
        # recomputation would take the x10 from the halves of split straddling clusters, §9.2)

    @property
    def fragment_count(self) -> int:
        """Number of separate pieces (bodies and fragments); more than one enables collisions."""
        if self.fracture is not None:
            return self.fracture.pieces()[0]
        return self._fragment_count

    @fragment_count.setter
    def fragment_count(self, value: int) -> None:
        changed = (int(value) > 1) != (self._fragment_count > 1)
        self._fragment_count = int(value)
        if changed:
            self.pipeline = self._build_pipeline()
            self._invalidate_graph()

    def _build_pipeline(self) -> Pipeline:
        # with fracture, a single piece can break: the collision stage is there, gated on the
        # device by the piece count (FractureStage.multi_piece)
        pieces = self.fragment_count if hasattr(self, "fracture") else 1
        if self.device_params.fracture and not self.ALL_STAGES:
            pieces = max(pieces, 2)
        pipe = build_pipeline(self.params, self.tables.counts, pieces,
                              self.ALL_STAGES, plastic=self.device_params.plastic, fracture=self.device_params.fracture)
        if pipe.collisions and self.collisions is None:
            self.collisions = CollisionStage(self.model)
        if pipe.self_collisions and self.self_collisions is None:
            self.self_collisions = ReferenceCollisionStage(self.model)
        return pipe

    # -- buffers ------------------------------------------------------------------------------
    def _allocate_scratch(self) -> None:
        d, N, C = self.model.device, self.model.particle_capacity, self.model.cluster_capacity
        K = self.model.membership_capacity
        real, vec3, mat33 = self.model.precision.real, self.model.precision.vec3, self.model.precision.mat33
        self._x_corr = wp.zeros(N, dtype=vec3, device=d)
        # per strain-limiting iteration: number of clusters where the limit binds
        self._strain_binding = wp.zeros(int(SPEC_BY_NAME["solver.constraint_iterations"].high), dtype=int, device=d)
        self._cluster_com = wp.zeros(C, dtype=wp.vec3d, device=d)
        self._cluster_qbar = wp.zeros(C, dtype=vec3, device=d)
        self._cluster_vel = wp.zeros(C, dtype=vec3, device=d)
        self._cluster_transform = wp.zeros(C, dtype=mat33, device=d)
        # strain limiting's second buffer (`kernels/strain_limit.py`, SL_B): positions and
        # corrections of every other iteration (its member corrections: `_limit_corrections`)
        self._sl_x = wp.zeros(N, dtype=vec3, device=d)
        self._sl_x_corr = wp.zeros(N, dtype=vec3, device=d)
        self._cluster_fp_new = wp.zeros(C, dtype=mat33, device=d)
        self._cluster_hardening_new = wp.zeros(C, dtype=real, device=d)
        self.cluster_stretch = wp.ones(C, dtype=real, device=d)
        self.cluster_stretch_dir = wp.zeros(C, dtype=vec3, device=d)
        # strain limiting (`kernels/strain_limit.py`): the member corrections of buffers SL_A
        # and SL_B, and what a substep takes from its start positions (member offsets; per
        # cluster the torque-to-spin map, the start centre and whether they are set)
        self._limit_corrections = (wp.zeros(K, dtype=vec3, device=d), wp.zeros(K, dtype=vec3, device=d))
        self._limit_start_offset = wp.zeros(K, dtype=vec3, device=d)
        self._limit_spin_map = wp.zeros(C, dtype=mat33, device=d)
        self._limit_start_lever = wp.zeros(C, dtype=vec3, device=d)
        self._limit_start_ready = wp.zeros(C, dtype=int, device=d)
        # the per-iteration form (CPU): whether the last particle part moved each particle,
        # whether each cluster bound where it was last computed (only those and the clusters of
        # moved particles are computed again), and whether a particle is a member of a cluster
        # that bound in the iteration (only those sum their corrections; zero between iterations)
        self._limit_moved = wp.zeros(N, dtype=int, device=d)
        self._limit_bound = wp.zeros(C, dtype=int, device=d)
        self._limit_touched = wp.zeros(N, dtype=int, device=d)
        iterations_max = int(SPEC_BY_NAME["solver.constraint_iterations"].high)
        self._limit_modes = wp.zeros(3 * iterations_max, dtype=int, device=d)  # (strain_limit.MODES per iteration)
        if not hasattr(self, "_limit_hint"):  # (any value is exact: kept across reallocations)
            self._limit_hint = wp.zeros(1, dtype=int, device=d)
        self._particle_cluster = wp.zeros(N, dtype=int, device=d)
        self._particle_strain = wp.zeros(N, dtype=real, device=d)
        if not hasattr(self, "_nonfinite"):  # (kept across reallocations: it may already be set)
            self._nonfinite = wp.zeros(1, dtype=int, device=d)

    def _sync_control(self, state, control: Control) -> None:
        """Upload the interaction tables when the interaction set changed; refresh the grip
        toughness multipliers then (a split half inherits its cluster's, `copy_cluster`)."""
        interactions, version = control.snapshot()
        key = (id(control), version)
        if key != self._control_version:
            self._control_version = key
            had_grips = self.tables.grips.count > 0
            counts = self.tables.counts
            if self.tables.upload(interactions) or self.tables.counts != counts:
                self.pipeline = self._build_pipeline()
                self._invalidate_graph()
            self._sync_colliders(state, interactions)
            if had_grips and self.tables.grips.count == 0:
                state.particle_flags.zero_()  # release everything the removed grips held
            # the multipliers are state (a split half inherits its cluster's): recomputed only
            # when the interactions differ from those they were computed for, not because this
            # solver is new (a restore, a device or precision switch)
            self._toughness_dirty = state.toughness_key != key
        if self._toughness_dirty and self.pipeline.fracture and state.cluster_count:
            g, m, t = self.tables.grips, self.model, state.topology
            wp.launch(m.precision.kernels("grips").grip_toughness_scale, dim=t.cluster_count, device=m.device,
                      inputs=[t.cluster_offsets, t.member_particle, t.rest_positions, g.struct, float(state.time),
                              GRIP_TOUGHNESS_SCALE],
                      outputs=[state.cluster_toughness_scale])
            self._toughness_dirty = False  # (kept while no fracture stage ran it: switching fracture on applies it)
            state.toughness_key = key

    def _sync_colliders(self, state, interactions: dict) -> None:
        """Upload a changed collider set; a new count or reallocated arrays recapture the step."""
        colliders = {k: v for k, v in interactions.items() if isinstance(v, Collider)}
        stage = self.collider_stage
        if stage is None and not colliders:
            return
        if stage is None:
            stage = self.collider_stage = ColliderStage(self.model)
        count = stage.count
        if stage.sync(colliders, state) or stage.count != count:
            self._invalidate_graph()

    # -- the step -----------------------------------------------------------------------------
    def step(self, state, control: Control | None = None, *, profile: bool = False) -> StepReport:
        """Advance `state` by ``params.solver_dt`` (in place) under `control`'s interactions and
        impulses (None: the Control of the previous step, so its interactions stay in force; an
        empty one before the first step)."""
        t0 = _time.perf_counter()
        control = control if control is not None else self._control
        self._control = control
        self._prepare(state)
        # (growth before the launch, on the rows arrived so far: the step then captures the new
        # graph; a caller with time between steps has done it in `prepare`, off the step)
        self._grow_if_due(state)
        p, m, t = self.params, self.model, state.topology
        dt = float(p.solver_dt)
        timings: dict[str, float] = {}
        launch = "eager"
        vec3 = m.precision.vec3
        for imp in control.take_impulses():
            wp.launch(m.precision.kernels("impulse").apply_impulse, dim=t.particle_count, device=m.device,
                      inputs=[state.particle_q, vec3(*imp.center), float(imp.radius), vec3(*imp.linear),
                              vec3(*imp.angular)],
                      outputs=[state.particle_qd])
        self._sync_control(state, control)
        if self.collider_stage is not None:  # this step's poses, read by the captured kernels
            self.collider_stage.prepare(state.step, state.time, dt, int(p.solver_substeps))
        self.mirror.before_launch(state.step)
        if profile:
            self._run_device_step(state, timings)
        else:
            launch = "capture" if self._capture(state) else ("graph" if self._graph is not None else "eager")
            ran = False
            if self._graph is not None:
                try:
                    # the first launch instantiates the graph: a graph CUDA cannot instantiate
                    # fails here, before anything ran
                    host_threads.capture_launch(self._graph)
                    ran = True
                except Exception as exc:
                    self._graph_failed(exc)
                    launch = "eager"
            if not ran:
                self._run_device_step(state, None)
        # (a fracturing step's row comes back with the event mirror its step copies into)
        self.mirror.submitted(self.fracture.host_events if self._fracturing() else None)
        self._advance_state_clock(state, dt)
        if self.collider_stage is not None:
            self.collider_stage.advance(state.time)
            if self.collider_stage.count:
                self.collider_stage.submitted(state.step, state.time)
        control.advance(state.time)
        self._steps_unchanged += 1
        if self._fracturing():
            self.fracture.step_submitted(state)
        self._adopt(self.mirror.poll())  # (the rows arrived so far: on the CPU this step's)
        wall_ms = 1e3 * (_time.perf_counter() - t0)
        if self._fracturing():
            report = StepReport(state.step, state.time, wall_ms, stages=self.pipeline.stages, timings=timings,
                                launch=launch, resolve=lambda step=state.step: self._step_result(step))
            if self.fracture.has_result(state.step):
                report._resolved()  # (its row is in already, on the CPU at once: no wait)
            else:
                self._open_reports[state.step] = weakref.ref(report)  # resolved when its row arrives
            return report
        return StepReport(state.step, state.time, wall_ms, stages=self.pipeline.stages, timings=timings,
                          launch=launch, counts=(t.particle_count, t.cluster_count, self.fragment_count))

    def cpu_threads_for(self) -> int:
        """Host threads a captured CPU step runs on (``solver.cpu_threads``; 0: the cores other
        processes leave free, `host_load`; fewer for a small scene: `host_threads.threads_for`
        of the scene's particles as loaded, which neither a fracture nor a buffer growth
        changes); 1 on CUDA."""
        if not wp.get_device(self.model.device).is_cpu:
            return 1
        asked = int(self.params.solver_cpu_threads)
        if asked <= 0:
            asked = host_load.shared().free_cores()  # (at most the cores of the process's mask)
        return host_threads.threads_for(asked, self.model.initial_counts[0])

    def _fracturing(self) -> bool:
        return self.pipeline.fracture and self.fracture is not None

    def attach(self, state, pieces: int) -> None:
        """Make the fracture stage for `state` (its step count and fragment ids) with `pieces`
        separate pieces to start from; called by `Simulation` and by `step` if needed."""
        self.fracture = FractureStage(self.model, state, pieces, resolve=self.resolve)
        self._fragment_count = int(pieces)
        self.pipeline = self._build_pipeline()
        self._invalidate_graph()

    def prepare(self, state) -> str:
        """What the next step needs done outside the graph, done now: adopt the rows that have
        arrived, grow the buffers if they are due, capture the step graph if it is due (not
        launched). `step` does it first anyway; a caller with time to spare before the next step
        (the node, between frames) calls it then, so the step itself only launches. Returns
        what it did: "", "grow", "capture" or "grow+capture"."""
        self._prepare(state)
        grew = self._grow_if_due(state)
        captured = self._capture(state)
        return "+".join(name for name, done in (("grow", grew), ("capture", captured)) if done)

    def _prepare(self, state) -> None:
        """Before a step, outside the graph: adopt the rows that have arrived (waiting only when
        `mirror.MAX_LEAD` steps are in flight) and make the fracture stage if it is missing."""
        self._adopt(self.mirror.throttle())
        if self.pipeline.fracture and self.fracture is None:
            self.attach(state, self._fragment_count)

    def _grow_if_due(self, state) -> bool:
        """Outside the graph (before a step's launch, or between steps): grow the buffers when a
        live count of the last adopted step passed `GROW_AT` of its capacity or a change did
        not fit (or stop fracture at the cap). Growing waits for nothing: the copies follow the
        steps in flight on the device. The graph is captured again when next due. Returns
        whether it grew."""
        if self.fracture is None:
            return False
        need, self.fracture.needs = self.fracture.needs, None
        m = self.model
        caps = m.grown_capacities(need) if need is not None else None
        if need is not None and caps is None:  # (outlier clones that do not fit are skipped: warned once)
            if not self.fracture.exhausted:
                warnings.warn("fracture buffers reached their cap: further fracture is disabled, simulation goes on",
                              RuntimeWarning, stacklevel=3)
                self.fracture.exhausted = True
                self._invalidate_graph()
            return False
        if caps is None and not self.fracture.exhausted:
            caps = self._room_ahead()
        if caps is None or caps == m.capacities:
            return False
        state.reallocate(m, caps)
        self.notify_model_changed()
        self.fracture.grown += 1
        self._graph = self._spare = None  # (their buffers are gone: captured again when next due)
        return True

    def _room_ahead(self) -> tuple | None:
        """Grown capacities when a live count (of the last adopted step) passed `GROW_AT` of its
        capacity, within the cap; None when none did or the cap leaves no more room."""
        m, c = self.model, self.fracture.last_counters
        live = (int(c[ftk.LIVE_PARTICLES]), int(c[ftk.LIVE_CLUSTERS]), int(c[ftk.LIVE_MEMBERS]))
        caps = m.capacities
        if all(n <= GROW_AT * cap for n, cap in zip(live, caps)):
            return None
        limit = [max(16, int(m.capacity_cap * n)) for n in m.initial_counts]
        want = tuple(min(limit[i], int(live[i] / GROW_AT) + 1) if live[i] > GROW_AT * caps[i] else caps[i]
                     for i in range(3))
        grown = m.grown_capacities(want)
        return grown if grown is not None and grown != caps else None

    def _capture(self, state) -> bool:
        """Capture the step graph for `state` when it is due and missing (not launched); True
        if it captured. A stage that cannot be captured turns graphs off (with a warning)."""
        m = self.model
        if not self.use_graph or (self._graph is None and self._steps_unchanged < CAPTURE_AFTER_STEPS):
            return False
        threads = self.cpu_threads_for()
        key = (id(state), m.capacities, threads)
        if self._graph is not None and self._graph_key == key:
            return False
        previous = None
        if self._graph is not None and self._graph_key[:2] == key[:2]:
            previous = (self._graph_key, self._graph)  # (another thread count: kept as the spare)
        if self._spare is not None and self._spare[0] == key:
            (self._graph_key, self._graph), self._spare = self._spare, previous
            return False
        self._graph, self._spare = None, previous
        try:
            graph = host_threads.capture(m.device, threads, lambda: self._run_device_step(state, None))
        except Exception as exc:  # a stage that cannot be captured: step without a graph
            self._graph_failed(exc)
            return False
        self._graph, self._graph_key = graph, key
        return True

    def _graph_failed(self, exc) -> None:
        warnings.warn(f"graph capture failed ({type(exc).__name__}: {exc}); stepping without a graph", RuntimeWarning,
                      stacklevel=4)
        self.use_graph = False

    def _step_result(self, step: int):
        """(events, counts) of step `step`; a step at or after the first non-finite one is
        discarded by the recovery (`Simulation`), so it reports no events."""
        res = self.fracture.result(step)
        if res is None:
            return [], (0, 0, self.fragment_count)
        c = res["counters"]
        events = res["events"] if self._first_nonfinite is None or step < self._first_nonfinite else []
        return events, (int(c[ftk.LIVE_PARTICLES]), int(c[ftk.LIVE_CLUSTERS]), int(c[ftk.PIECES]))

    # -- what the host learns from the steps (`mirror.StepMirror`) -----------------------------
    def _adopt(self, rows) -> None:
        for step, row, host_events in rows:
            if self._first_nonfinite is None and self.mirror.nonfinite(row):
                self._first_nonfinite = step
            if self.collider_stage is not None:
                self.collider_stage.adopt(step)
            if host_events is not None and self.fracture is not None:
                self.fracture.adopt(step, self.mirror.counters(row), host_events)
                ref = self._open_reports.pop(step, None)
                report = ref() if ref is not None else None
                if report is not None:
                    report._resolved()  # (its events and counts are here now: no wait)

    def resolve(self) -> None:
        """Wait for every submitted step and adopt its row (counts, events, the non-finite flag)."""
        self._adopt(self.mirror.resolve())

    def first_nonfinite_step(self) -> int | None:
        """The first step whose state held an inf or NaN in a live position or velocity, among the
        steps whose rows have arrived (the device flag of `kernels/health.py`, set at the end of
        every step); never waits, so on a GPU it lags the submitted steps by up to
        `mirror.MAX_LEAD` (on the CPU by none). None: none so far."""
        self._adopt(self.mirror.poll())
        return self._first_nonfinite

    def nonfinite(self) -> bool:
        """Whether a step so far left an inf or NaN in a live position or velocity (waits for
        every submitted step)."""
        self.resolve()
        return self._first_nonfinite is not None

    def _run_device_step(self, state, timings: dict | None) -> None:
        """Everything that runs on the device in one step (captured as one graph)."""
        colliders = self.collider_stage if self.collider_stage is not None and self.collider_stage.count else None
        if colliders is not None:
            colliders.begin_step(self.mirror.step_counter)
        self._run_substeps(state, timings)
        if colliders is not None and self.pipeline.fracture:
            colliders.end_step(self, state, GRIP_TOUGHNESS_SCALE)
        host_threads.launch(self.model.precision.kernels("health").flag_nonfinite, dim=self.model.particle_capacity, device=self.model.device,
                  inputs=[state.topology.active, state.particle_q, state.particle_qd], outputs=[self._nonfinite])
        if self._fracturing() and not self._fractures_in_substep():
            if timings is None:
                self.fracture.record(self, state, self.params)
            else:
                wp.synchronize_device(self.model.device)
                t = _time.perf_counter()
                self.fracture.record(self, state, self.params)
                wp.synchronize_device(self.model.device)
                timings["fracture"] = 1e3 * (_time.perf_counter() - t)
        self.mirror.record(self._nonfinite, self.fracture.counters if self._fracturing() else None)
        if colliders is not None:  # (after the mirror's row: its device counter has this step's index)
            colliders.record(self.mirror.step_counter)

    def _fractures_in_substep(self) -> bool:
        """Whether the fracture stage runs inside the last substep, after strain limiting and
        the velocity update (profile reference_2016: the reference fractures, and tests its
        outliers, there, with the old F^p, and its self-collision and obstacle passes act on
        the new topology; the csm profile fractures at the end of the step)."""
        return profile_code(self.params) == REFERENCE_2016 and self._fracturing()

    @staticmethod
    def _advance_state_clock(state, dt: float) -> None:
        state.time += dt
        state.step += 1
        if state.step % 1024 == 0:  # re-anchor the float32 device clock (projectile motion)
            state.sim_time.fill_(state.time)

    def _run_substeps(self, state, timings: dict | None) -> None:
        """The substeps of one step: the stages of `substep.substep_stages`, in order, each
        timed under its name when `timings` is a dict (profiled: synchronised around each)."""
        p, m, t, pipe = self.params, self.model, state.topology, self.pipeline
        n_sub = int(p.solver_substeps)
        profile = profile_code(p)
        reference = profile == REFERENCE_2016
        dev = m.device
        stages = substep_stages(pipe, clusters=m.cluster_capacity > 0, reference=reference,
                                colliders=self.collider_stage is not None and self.collider_stage.count > 0,
                                fracture_in_substep=self._fractures_in_substep())
        models = dict(
            cluster_model=[t.cluster_offsets, t.member_particle, t.member_mass, t.member_rest_offset, t.cluster_mass,
                           t.cluster_mass64, t.cluster_mq, t.cluster_aqq_inv],
            particle_model=[t.particle_offsets, t.particle_members, t.member_cluster, t.member_share,
                            t.member_rest_offset],
            goal_model=[t.particle_offsets, t.particle_members, t.member_cluster, t.member_mass,
                        t.member_rest_offset, t.particle_mass])
        # (Positions corrected in a substep, by strain limiting and contacts, turn into velocity
        # over the substep, except in the first substep after a longer one, a shorter dt: the
        # error it corrects built up over the longer substep, and dividing it by the short one
        # would turn a residual into a kick, 1e-4 s after a 0.05 s step 500x the velocity. The
        # kernels take that length from the device, `step_row.substep_inv_h_vel`.)
        for sub in range(n_sub):
            s = Substep(self, state, sub, n_sub, profile, reference, 1 if pipe.plastic else 0, **models)
            for stage in stages:
                if timings is None or stage.name is None:
                    stage.run(s)
                    continue
                wp.synchronize_device(dev)
                t0 = _time.perf_counter()
                stage.run(s)
                wp.synchronize_device(dev)
                timings[stage.name] = timings.get(stage.name, 0.0) + 1e3 * (_time.perf_counter() - t0)

    def last_substep_work(self) -> dict:
        """What the last substep had to do (a diagnostic; reads device counters, so it
        synchronises): ``strain_iterations``, the strain-limiting iterations that found the
        limit binding, and ``contacts``, whether the contact pass ran (pieces came near)."""
        iters = int(self.params.solver_constraint_iterations)
        binding = self._strain_binding.numpy()[:iters] if self.pipeline.strain_limit else np.zeros(0)
        near = self.collisions.near_any.numpy()[0] if self.pipeline.collisions and self.collisions else 0
        return {"strain_iterations": int(np.count_nonzero(binding)), "contacts": bool(near > 0)}

    # -- output -------------------------------------------------------------------------------
    def particle_fields(self, state) -> tuple[wp.array, wp.array]:
        """Device arrays (dominant cluster int [N], strain float [N]) from the last matching pass."""
        m, t = self.model, state.topology
        if t.particle_count:
            wp.launch(m.precision.kernels("output").particle_output_fields, dim=t.particle_count, device=m.device,
                      inputs=[t.particle_offsets, t.particle_members, t.member_cluster, t.member_share,
                              self.cluster_stretch],
                      outputs=[self._particle_cluster, self._particle_strain])
        return self._particle_cluster, self._particle_strain

    def pack_points(self, state, palette: wp.array) -> wp.array:
        """The live particles in the published wire layout (`kernels/output.CloudPoint`, one
        launch; on a GPU over the capacity, the kernel reading the live count, so nothing waits
        on the host): a capacity-sized device array whose first ``state.particle_count`` rows are
        this step's. `palette`: int32 [P] device array of 0x00RRGGBB fragment colours."""
        m, t = self.model, state.topology
        kernels = m.precision.kernels("output")
        if self._cloud is None or self._cloud.shape[0] != m.particle_capacity:
            self._cloud = wp.zeros(m.particle_capacity, dtype=kernels.CloudPoint, device=m.device)
        # (on the CPU the live count costs no wait: launched over it, not over the capacity)
        rows = t.particle_count if wp.get_device(m.device).is_cpu else m.particle_capacity
        if rows:
            wp.launch(kernels.pack_cloud_points, dim=rows, device=m.device,
                      inputs=[t.active, t.particle_offsets, t.particle_members, t.member_cluster, t.member_share,
                              self.cluster_stretch, state.particle_q, state.particle_fragment, palette],
                      outputs=[self._cloud])
        return self._cloud
