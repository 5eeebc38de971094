"""The stages of one substep, as objects with one interface.

`substep_stages` turns the step's `Pipeline` into the ordered list of stages a substep runs;
`Solver._run_substeps` calls ``stage.run(s)`` for each, with one `Substep` per substep (what
every stage reads: the state, the substep's index and length, the profile, the kernel argument
lists). A stage reads nothing else and keeps no state between substeps, so the list is built
when the step is recorded (eagerly or into its graph) and the order of the list is the order of
ALGORITHM.md's substep (docs/PROFILES.md for the reference_2016 variant):

    grips (hold flags; csm: chord velocities) -> match_clusters -> integrate_goals ->
    strain_limit -> [reference_2016 with fracture, last substep: velocity update, fracture] ->
    self_collisions -> finish_substep -> colliders -> grips (reference_2016: tangent velocities)
    -> projectiles -> collisions -> commit_plastic -> advance_time

Stages with a `name` are timed under it when the step is profiled (`StepReport.timings`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import warp as wp

from csm_ros.solver.kernels.grips import GRIP_CHORD, GRIP_FLAGS_ONLY, GRIP_TANGENT
from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.step import host_threads
from csm_ros.solver.step.conditional import run_if


@dataclass
class Substep:
    """What the stages of one substep read.

    Attributes:
        solver: the `Solver` (its scratch buffers, tables, materials and contact stages).
        state: the `State` stepped in place.
        index, count: this substep's index and the number of substeps in the step (its length,
            and every other parameter value, the kernels read from the solver's
            `device_params`).
        profile: `kernels.profile` code; reference: whether it is reference_2016.
        plastic: 1 when the pipeline has plastic flow, else 0.
        cluster_model, particle_model, goal_model: the topology arrays the cluster, particle and
            goal kernels take, in their argument order.
    """

    solver: Any
    state: Any
    index: int
    count: int
    profile: int
    reference: bool
    plastic: int
    cluster_model: list
    particle_model: list
    goal_model: list

    @property
    def last(self) -> bool:
        return self.index == self.count - 1

    def kernels(self, module: str):
        return self.solver.model.precision.kernels(module)


class Stage:
    """One pass of a substep: `run(s)` records its launches for the `Substep` `s`."""

    #: name under which a profiled step times it (None: not timed)
    name: str | None = None

    def run(self, s: Substep) -> None:
        raise NotImplementedError


class DriveGrips(Stage):
    """Grip planes: flag the held particles and set their motion (`kernels/grips.py`).
    `tangent`: the reference_2016 pass after the contacts (tangent velocities); otherwise the
    pass at the start of the substep (csm: chord velocities; reference_2016: flags only)."""

    name = "grips"

    def __init__(self, *, tangent: bool = False):
        self.tangent = tangent

    def run(self, s: Substep) -> None:
        sol, st, t = s.solver, s.state, s.state.topology
        mode = GRIP_TANGENT if self.tangent else (GRIP_FLAGS_ONLY if s.reference else GRIP_CHORD)
        host_threads.launch(s.kernels("grips").drive_grips, dim=sol.model.particle_capacity, device=sol.model.device,
                            inputs=[t.active, t.rest_positions, sol.tables.grips.struct, st.sim_time, sol.device_params.step,
                                    mode],
                            outputs=[st.particle_q, st.particle_qd, st.particle_flags])


class MatchClusters(Stage):
    """The cluster pass of shape matching: centres, velocities, goal rotations, plastic flow
    (not committed), stretch (`kernels/shape_matching.py`)."""

    name = "match_clusters"

    def run(self, s: Substep) -> None:
        sol, st, t = s.solver, s.state, s.state.topology
        launch_per_cluster(
            s.kernels("shape_matching").match_clusters, sol.model.cluster_capacity, device=sol.model.device,
            inputs=[t.active] + s.cluster_model + [st.particle_q, st.particle_qd, st.cluster_fp, st.cluster_hardening,
                                                   t.rest_positions, t.cluster_body, sol.device_params.materials,
                                                   s.plastic, sol.device_params.step, s.profile],
            outputs=[sol._cluster_com, sol._cluster_qbar, sol._cluster_vel, sol._cluster_transform,
                     sol._cluster_fp_new, sol._cluster_hardening_new, sol.cluster_stretch,
                     sol.cluster_stretch_dir, sol._strain_binding])


class IntegrateGoals(Stage):
    """Blended goal positions and velocities, then symplectic Euler towards them."""

    name = "integrate_goals"

    def run(self, s: Substep) -> None:
        sol, st, t = s.solver, s.state, s.state.topology
        m = sol.model
        host_threads.launch(
            s.kernels("shape_matching").integrate_goals, dim=m.particle_capacity, device=m.device,
            inputs=[t.active] + s.goal_model + [sol._cluster_com, sol._cluster_qbar, sol._cluster_vel,
                                                sol._cluster_transform, st.particle_flags, t.particle_body,
                                                sol.device_params.materials, sol.device_params.step],
            outputs=[st.particle_q, st.particle_qd, sol._x_corr])


class StrainLimit(Stage):
    """Jacobi strain limiting (`kernels/strain_limit.py`); an iteration that moved nothing ends
    the loop (its launches return at once: they read the counters; on the CPU they are not
    even launched).

    On a GPU, n iterations take n + 1 launches (each iteration kernel runs the particle part of
    the iteration before for its cluster's members). On the CPU, where a launch costs little and
    work is what counts, each iteration is its cluster part and then its particle part once per
    particle (`strain_limit_finish` of that one iteration), not once per membership as the
    fused form does, and an iteration after one where the limit bound in some clusters and left
    more than an eighth unbound is *sparse* (`strain_limit.limit_mode`): it computes only the
    clusters that can bind and sums only the corrections of the members of those that do
    (`strain_limit_touched`).
    A cluster's start offsets are computed where it first binds in the substep (the first
    iteration, `first`, resets them). All forms give the same result bit for bit."""

    name = "strain_limit"
    #: True / False: the fused (GPU) or the per-iteration (CPU) form on any device; None: by device
    fused: bool | None = None
    #: False: the per-iteration form runs every iteration dense (for comparisons)
    sparse: bool = True

    def run(self, s: Substep) -> None:
        sol, st, t, p = s.solver, s.state, s.state.topology, s.solver.params
        m = sol.model
        strain_limit = s.kernels("strain_limit")
        binding = sol._strain_binding  # one counter per iteration, zeroed by match_clusters
        iterations = int(p.solver_constraint_iterations)
        # buffers SL_A / SL_B (strain_limit.py: n iterations, n + 1 launches), each with its
        # member corrections; the substep's start offsets (set where a cluster first binds)
        corrections = sol._limit_corrections
        start = [sol._limit_start_offset, sol._limit_spin_map, sol._limit_start_lever,
                 sol._limit_start_ready]
        xs = ([st.particle_q, sol._x_corr], [sol._sl_x, sol._sl_x_corr])
        width_mat = [t.cluster_width, st.particle_qd, sol.device_params.step, st.cluster_fp, s.plastic,
                     st.particle_flags, t.cluster_body, sol.device_params.materials]
        # sparse iterations of the per-iteration form (`strain_limit.limit_mode`): whether the
        # particle part before moved each particle, whether each cluster bound where last
        # computed, the members of the clusters that bind; the modes of the iterations and the
        # hint for iteration 0
        moved, bound, touched = sol._limit_moved, sol._limit_bound, sol._limit_touched
        modes, hint = sol._limit_modes, sol._limit_hint

        def iteration(it, counts=binding, first=None, sparse=0, nth=0):  # (it = 0: the cluster part alone; its *_in arguments are not read)
            before = max(it - 1, 0) % 2
            launch_per_cluster(strain_limit.strain_limit_iteration, m.cluster_capacity, device=m.device,
                               inputs=[t.active] + s.cluster_model + [t.particle_offsets, t.particle_members,
                                                                      t.member_share] + width_mat
                               + [it, int(it == 0 if first is None else first), s.profile, sparse, nth, binding, hint,
                                  modes, moved, bound, touched, corrections[before]] + xs[before],
                               outputs=xs[it % 2] + [corrections[it % 2]] + start + [counts])

        def finish(n=iterations, counts=binding, x_in=None):
            last = (n - 1) % 2
            host_threads.launch(strain_limit.strain_limit_finish, dim=m.particle_capacity, device=m.device,
                                inputs=[t.active, t.particle_offsets, t.particle_members, corrections[last], counts, n,
                                        st.particle_flags, sol.device_params.step, s.profile]
                                + (x_in or xs[last]) + xs[1],
                                outputs=xs[0])

        def one(k):  # the per-iteration form's iteration k (counted in binding[k]), every cluster and particle
            count = binding[k:k + 1]
            iteration(0, count, first=k == 0)
            finish(1, count, xs[0])

        def either(k):  # dense or sparse, as the cluster part decides on the device (`limit_mode`)
            count = binding[k:k + 1]
            iteration(0, count, first=k == 0, sparse=1, nth=k)
            if k == 0:  # (the next substep's iteration 0 reads it)
                host_threads.launch(strain_limit.strain_limit_hint, dim=1, device=m.device,
                                    inputs=[t.active, binding], outputs=[hint])
            dense, sparse = (strain_limit.MODES * k + j for j in (strain_limit.MODE_DENSE, strain_limit.MODE_SPARSE))
            run_if(modes[dense:dense + 1], lambda: finish(1, count, xs[0]))
            run_if(modes[sparse:sparse + 1], lambda: host_threads.launch(
                strain_limit.strain_limit_touched, dim=m.particle_capacity, device=m.device,
                inputs=[t.active, t.particle_offsets, t.particle_members, corrections[0], count, st.particle_flags,
                        sol.device_params.step, s.profile, touched],
                outputs=xs[0] + [moved]))

        if not (self.fused if self.fused is not None else not wp.get_device(m.device).is_cpu):
            each = either if self.sparse else one
            each(0)
            for k in range(1, iterations):
                run_if(binding[k - 1:k], lambda k=k: each(k), graph_node=False)
            return
        iteration(0)
        for it in range(1, iterations):
            run_if(binding[it - 1:it], lambda it=it: iteration(it), graph_node=False)
        run_if(binding[0:1], finish, graph_node=False)


class FractureInSubstep(Stage):
    """reference_2016 (`Solver._fractures_in_substep`), in the last substep: the velocity update
    (the strain-limiting displacement over the substep, S7, consumed: `finish_substep` then adds
    nothing), then the whole fracture stage (`topology/fracture.py`) on the positions after
    strain limiting and the old F^p, before the self-collision and the obstacles, which then
    act on the new topology (the reference's `World::timestep` order)."""

    name = "fracture"

    def run(self, s: Substep) -> None:
        if not s.last:
            return
        sol, st = s.solver, s.state
        m = sol.model
        host_threads.launch(s.kernels("integrate").correction_velocity, dim=m.particle_capacity, device=m.device,
                            inputs=[st.topology.active, sol.device_params.step, 1 if s.index == 0 else 0,
                                    sol._last_inv_h], outputs=[sol._x_corr, st.particle_qd])
        sol.fracture.record(sol, st, sol.params)


class SelfCollisions(Stage):
    """reference_2016's cluster-proxy self-collision (its moves are not in the correction
    buffer, so they never become velocity; S12)."""

    name = "self_collisions"

    def run(self, s: Substep) -> None:
        s.solver.self_collisions.run(s.state)


class FinishSubstep(Stage):
    """Velocities from the position change, plane and cylinder contacts (`kernels/integrate.py`)."""

    name = "finish_substep"

    def run(self, s: Substep) -> None:
        sol, st = s.solver, s.state
        m, tables = sol.model, sol.tables
        host_threads.launch(
            s.kernels("integrate").finish_substep, dim=m.particle_capacity, device=m.device,
            inputs=[st.topology.active, st.particle_q, sol._x_corr, st.particle_flags, sol.device_params.step,
                    1 if s.index == 0 else 0, sol._last_inv_h, st.sim_time, tables.planes.struct,
                    tables.cylinders.struct, s.profile],
            outputs=[st.particle_q, st.particle_qd])


class Colliders(Stage):
    """Kinematic colliders against the particles (`contact/colliders.py`)."""

    name = "colliders"

    def run(self, s: Substep) -> None:
        s.solver.collider_stage.run(s.solver, s.state, s.index, s.count)


class Projectiles(Stage):
    """Projectile spheres against the particles (`kernels/contact.py`)."""

    name = "projectiles"

    def run(self, s: Substep) -> None:
        sol, st = s.solver, s.state
        m = sol.model
        host_threads.launch(s.kernels("contact").push_out_of_projectiles, dim=m.particle_capacity, device=m.device,
                            inputs=[st.topology.active, sol.tables.projectiles.struct, st.sim_time, sol.device_params.step,
                                    s.profile],
                            outputs=[st.particle_q, st.particle_qd])


class Collisions(Stage):
    """Contacts between bodies and fragments (`contact/collisions.py`), gated on the device by
    the piece count when fracture is on."""

    name = "collisions"

    def run(self, s: Substep) -> None:
        sol = s.solver
        apart = sol.fracture.multi_piece if sol._fracturing() else None
        sol.collisions.run(sol, s.state, apart, first=s.index == 0)


class CommitPlastic(Stage):
    """Commit the plastic state the cluster pass computed."""

    name = "commit_plastic"

    def run(self, s: Substep) -> None:
        sol, st = s.solver, s.state
        m = sol.model
        host_threads.launch(s.kernels("integrate").commit_plastic, dim=m.cluster_capacity, device=m.device,
                            inputs=[st.topology.active, sol._cluster_fp_new, sol._cluster_hardening_new],
                            outputs=[st.cluster_fp, st.cluster_hardening])


class AdvanceTime(Stage):
    """The device clock by one substep."""

    def run(self, s: Substep) -> None:
        wp.launch(s.kernels("integrate").advance_time, dim=1, device=s.solver.model.device,
                  inputs=[s.state.sim_time, s.solver.device_params.step, s.solver._last_inv_h])


def substep_stages(pipe, *, clusters: bool, reference: bool, colliders: bool, fracture_in_substep: bool) -> list[Stage]:
    """The stages of a substep for the `Pipeline` `pipe`: `clusters`, whether any cluster
    capacity exists; `reference`, profile reference_2016; `colliders`, whether kinematic
    colliders are declared; `fracture_in_substep`, whether the fracture stage runs after
    strain limiting (`Solver._fractures_in_substep`; else the solver runs it after the step)."""
    out: list[Stage] = []
    if pipe.grips:
        out.append(DriveGrips())
    if clusters:
        out.append(MatchClusters())
    out.append(IntegrateGoals())
    if pipe.strain_limit and clusters:
        out.append(StrainLimit())
    if fracture_in_substep:
        out.append(FractureInSubstep())
    if pipe.self_collisions:
        out.append(SelfCollisions())
    out.append(FinishSubstep())
    if colliders:
        out.append(Colliders())
    if pipe.grips and reference:
        out.append(DriveGrips(tangent=True))
    if pipe.projectiles:
        out.append(Projectiles())
    if pipe.collisions:
        out.append(Collisions())
    if pipe.plastic and clusters:
        out.append(CommitPlastic())
    out.append(AdvanceTime())
    return out
