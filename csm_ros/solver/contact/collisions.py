"""The collision stage: a particle grid, a broad phase on its cells and the contact passes,
every substep in which pieces are apart.

See `kernels/collision.py` for the contact model and `kernels/particle_grid.py` for the grid.
The grid is rebuilt from the current positions in every such substep (cell size: the largest
contact distance), inside the captured step; the broad phase reads only the cells, and the
contact passes run only when it flagged a particle.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.contact.particle_grid import ParticleGridBuilder
from csm_ros.solver.kernels.collision import (CELLS_MIXED, CELLS_PIECE_PAIRS, CONTACTS_COUNT, CONTACTS_IMPULSE,
                                              SPEED_LEVELS)
from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.step import host_threads
from csm_ros.solver.step.conditional import run_if

#: Same-fragment pairs collide only if they were this many contact distances apart at rest.
SELF_CONTACT_REST_GAP = 2.5
#: Contact distance between fragments of one body relative to that between bodies (the
#: default radii: 0.5 / 0.75 of the particle spacing; simulation.CONTACT_RADIUS_FACTOR).
PIECE_CONTACT_SCALE = 2.0 / 3.0
#: Largest overlap of a pair [contact distances] that turns into separating velocity.
MAX_PUSH = 0.5
#: Largest gap [contact distances] a speculative contact closes in one substep: the search
#: reach grows by at most this (a grid query then spans up to 2 * (1 + this) + 1 cells per axis,
#: which must not exceed the fewest cells per axis, `kernels/particle_grid.MIN_DIM`).
SPECULATIVE_REACH = 6.5
#: Fraction of an overlap per substep that becomes separating velocity.
SEPARATION = 0.2
#: The one-body broad phase (`kernels.collision.compare_neighbour_cells`, `CELLS_PIECE_PAIRS`):
#: True one thread per grid slot, False one per occupied cell; None: per slot on a GPU, per
#: cell on the CPU (the same flags either way).
PIECE_PAIRS_PER_SLOT: bool | None = None
#: Fraction of a contact's velocity change between pieces of one body the touching particle
#: keeps; the rest goes to its clusters (`kernels/collision.py`).
OWN_SHARE = 0.5
#: Fraction of an overlap removed per substep by moving the clusters (no velocity).
SHIFT = 0.1
#: Deepest vertical overlap [contact distances] a particle keeps with a supported piece it
#: rests on (shock propagation): the rest is projected out of the particle alone, no velocity,
#: as the ground plane does (`kernels/collision.py`, resting depth).
REST_DEPTH = 0.25
#: How long [s] a piece found resting on the ground (directly or through others) counts as
#: supported (`kernels/collision.py`, shock propagation).
SUPPORT_MEMORY = 0.5
#: A pair resting on a supported piece takes the support rule (shock propagation) only while it
#: approaches slower than what gravity adds in this many substeps; an impact meets the support
#: as a body that moves (`kernels/collision.py`).
REST_SUBSTEPS = 10.0
#: Gap [contact distances] a slow particle's search reach covers beyond the contact distance
#: where another body is near: particles slower than what closes half of it in a substep
#: (relative to the mean velocity) find each other's speculative contacts; faster ones look
#: farther and mark their partners (`kernels/collision.py`, `mark_fast_partners`).
SLOW_GAP = 0.25
#: Threads per particle of the contact passes on CUDA (they share the cells around it).
CONTACT_LANES = 32
#: Threads of the one-block mean velocity on CUDA.
SPEED_LANES = 1024


def body_spacing(positions: np.ndarray, samples: int = 2048, seed: int = 0) -> float:
    """Median nearest-neighbour distance [m] of a point set [n, 3] (on a random subset of at
    most `samples` query points against all points; coincident points do not count).

    The neighbours of each query are looked up in a uniform grid (cell h about twice the mean
    spacing, 27 cells around the query), which holds every neighbour closer than h; the rare
    query whose nearest point is farther than h is answered against all points. Same result as
    the brute-force search, in time linear in n.
    """
    x = np.asarray(positions, np.float64).reshape(-1, 3)
    n = len(x)
    if n < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    qi = rng.choice(n, size=min(samples, n), replace=False)
    lo = x.min(axis=0)
    span = x.max(axis=0) - lo
    extent = float(span.max())
    if extent <= 0.0:
        return 0.0
    h = 2.0 * float(np.prod(np.maximum(span, 1e-3 * extent)) / n) ** (1.0 / 3.0)
    dims = np.floor(span / h).astype(np.int64) + 1
    cell = np.minimum(np.floor((x - lo) / h).astype(np.int64), dims - 1)
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    around = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), -1).reshape(27, 3)
    nc = cell[qi][:, None, :] + around[None]  # [Q, 27, 3]
    inside = np.all((nc >= 0) & (nc < dims), axis=2).ravel()
    nkey = ((nc[..., 0] * dims[1] + nc[..., 1]) * dims[2] + nc[..., 2]).ravel()
    first = np.searchsorted(skey, nkey, side="left")
    count = np.where(inside, np.searchsorted(skey, nkey, side="right") - first, 0)
    total = int(count.sum())
    within = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    cand = order[np.repeat(first, count) + within]
    qid = np.repeat(np.repeat(np.arange(len(qi)), 27), count)
    d2 = ((x[cand] - x[qi[qid]]) ** 2).sum(axis=1)
    d2[d2 == 0.0] = np.inf
    best = np.full(len(qi), np.inf)
    np.minimum.at(best, qid, d2)
    far = np.flatnonzero(best > h * h)
    if len(far):
        q = x[qi[far]]
        brute = np.full(len(far), np.inf)
        for s0 in range(0, n, 4096):
            dd = ((q[:, None, :] - x[None, s0:s0 + 4096, :]) ** 2).sum(-1)
            dd[dd == 0.0] = np.inf
            brute = np.minimum(brute, dd.min(axis=1))
        best[far] = brute
    finite = best[np.isfinite(best)]
    return float(np.sqrt(np.median(finite))) if len(finite) else 0.0


def cell_ranges(cells: int, device, precision):
    """A zeroed `kernels/collision.CellRanges` of `precision` for a grid of `cells` cells."""
    ranges = precision.kernels("collision").CellRanges()
    for name, dtype in (("piece", wp.vec2i), ("body", wp.vec2i), ("home_min", wp.vec3i), ("home_max", wp.vec3i),
                        ("mixed", int), ("rest_min", precision.vec3), ("rest_max", precision.vec3),
                        ("radius_min", precision.real)):
        setattr(ranges, name, wp.zeros(cells, dtype=dtype, device=device))
    return ranges


class CollisionStage:
    """Owns the particle grid and the buffers of the contact passes.

    Every substep with pieces apart: grid, cell fragment ranges, speed bound and the broad
    phase over the particles (linear in them, no pair of clusters is compared; with one body
    a grid of the particles near another fragment's box, `_fragment_regions`, and the pairs of
    its neighbouring cells across the cracks); the contact passes, cluster
    responses and impulses run only when it flagged a particle (`conditional.run_if` on
    `near_any`, a conditional node inside the captured graph); with one body the impulse pass
    between bodies and its effective masses are left out (pieces of one body are done in the
    counting pass)."""

    def __init__(self, model):
        self.model = model
        self._allocate()

    def cell_width(self) -> float:
        """Width [m] of the grid's cells: a slow particle's reach (with one body, the contact
        distance: pieces of one body only touch), so its search stays within the 27 cells
        around its own."""
        m = self.model
        return (1.0 + (SLOW_GAP if len(m.body_radius) > 1 else 0.0)) * 2.0 * float(m.max_particle_radius)

    def _allocate(self) -> None:
        m = self.model
        real, vec3 = m.precision.real, m.precision.vec3
        self.k = m.precision.kernels("collision")
        N, C = m.particle_capacity, m.cluster_capacity
        # (the grid spans the bodies' bounding box, chosen on the device at every build: it
        # follows them as they spread, within CELLS_PER_PARTICLE cells per particle)
        self.grid = ParticleGridBuilder(N, m.device, m.precision, reach=self._grid_reach())
        cells = self.grid.cells
        self._cells = cell_ranges(cells, m.device, m.precision)
        # (one body: the fragments' boxes, and the grid takes only the particles near another's)
        boxes = self._boxes = self.k.FragmentBoxes()
        far = float(self.k.FAR)
        boxes.lower = wp.full(N, vec3(far, far, far), dtype=vec3, device=m.device)
        boxes.upper = wp.full(N, vec3(-far, -far, -far), dtype=vec3, device=m.device)
        boxes.first = wp.full(N, 2147483647, dtype=int, device=m.device)
        boxes.last = wp.full(N, -2147483647, dtype=int, device=m.device)
        boxes.count = wp.zeros(N, dtype=int, device=m.device)
        boxes.used = wp.zeros(N, dtype=int, device=m.device)
        boxes.used_count = wp.zeros(1, dtype=int, device=m.device)
        self._runs = None
        if wp.get_device(m.device).is_cpu:  # (the CPU's boxes in two passes: `fragment_runs`)
            runs = self._runs = self.k.FragmentRuns()
            runs.slot = wp.zeros(N, dtype=int, device=m.device)
            runs.lower = wp.zeros(N, dtype=vec3, device=m.device)
            runs.upper = wp.zeros(N, dtype=vec3, device=m.device)
            runs.first = wp.zeros(N, dtype=int, device=m.device)
            runs.last = wp.zeros(N, dtype=int, device=m.device)
            runs.count = wp.zeros(N, dtype=int, device=m.device)
            runs.runs = wp.zeros(-(-N // int(self.k.BOX_CHUNK)), dtype=int, device=m.device)
        keep = self._keep = self.grid.k.GridFilter()
        keep.on = 1
        keep.lower = wp.zeros(N, dtype=vec3, device=m.device)
        keep.upper = wp.zeros(N, dtype=vec3, device=m.device)
        self._broad_near = wp.zeros(N, dtype=int, device=m.device)
        self._broad_level = wp.zeros(N, dtype=int, device=m.device)
        self._marks = wp.zeros((SPEED_LEVELS, N), dtype=int, device=m.device)
        self._reach = wp.zeros(N, dtype=real, device=m.device)
        self._hit = wp.zeros(N, dtype=int, device=m.device)
        self._body_contact = wp.zeros(N, dtype=int, device=m.device)
        self._mean_velocity = wp.zeros(1, dtype=vec3, device=m.device)
        self._dv = wp.zeros(N, dtype=vec3, device=m.device)
        self._dx = wp.zeros(N, dtype=vec3, device=m.device)
        self._dv_own = wp.zeros(N, dtype=vec3, device=m.device)
        self._dx_own = wp.zeros(N, dtype=vec3, device=m.device)
        self._inv_mass = wp.zeros(N, dtype=m.precision.mat33, device=m.device)
        self._inv_mass_linear = wp.zeros(N, dtype=real, device=m.device)
        #: float [N]: summed contact weights (`kernels/collision.py`) of every flagged particle in the last pass
        self.contact_weight = wp.zeros(N, dtype=real, device=m.device)
        #: int [N]: 1 for the particles the broad phase let take part in the last substep
        self.particle_near = wp.zeros(N, dtype=int, device=m.device)
        #: int [1]: 1 if the broad phase flagged any particle in the last substep
        self.near_any = wp.zeros(1, dtype=int, device=m.device)
        #: int [C]: 1 for the clusters with a member in contact in the last contact pass
        self.cluster_near = wp.zeros(C, dtype=int, device=m.device)
        self._rigid = self.k.ContactClusters()  # (rigid-body data and response of the clusters in contact)
        self._response = self.k.ClusterResponse()
        for table, name, dtype in ((self._rigid, "load", real), (self._rigid, "com", vec3),
                                   (self._rigid, "inv_inertia", m.precision.mat33), (self._rigid, "lever", vec3),
                                   (self._response, "dv", vec3), (self._response, "dw", vec3),
                                   (self._response, "dx", vec3), (self._response, "dtheta", vec3)):
            setattr(table, name, wp.zeros(C, dtype=dtype, device=m.device))
        #: float [N] (two): the last time [s] each fragment (by id modulo N) was found resting on
        #: a plane or a kinematic particle, directly or through other pieces (shock
        #: propagation), as of the last contact substep; and the one the current substep fills
        self.fragment_support = wp.full(N, -1.0e30, dtype=real, device=m.device)
        self._support_next = wp.full(N, -1.0e30, dtype=real, device=m.device)
        #: float [N] (two): the same for the fragments found on a plane or kinematic particle
        #: themselves (they support impacts too; the others only resting pairs)
        self.fragment_ground = wp.full(N, -1.0e30, dtype=real, device=m.device)
        self._ground_next = wp.full(N, -1.0e30, dtype=real, device=m.device)
        #: int [1]: 1 if a particle's summed contact push reached the cap in the last contact pass
        self.capped = wp.zeros(1, dtype=int, device=m.device)

    def _grid_reach(self) -> int:
        """Cells a query reaches beyond a particle's own, at most (speculative reach between
        bodies; with one body, one)."""
        m = self.model
        if len(m.body_radius) < 2:
            return 1
        return int(np.ceil((1.0 + SPECULATIVE_REACH) * 2.0 * float(m.max_particle_radius) / self.cell_width()))

    def fit_capacity(self) -> None:
        """Reallocate for the model's current capacities (outside the captured step)."""
        m = self.model
        if self._dv.shape[0] != m.particle_capacity or self.cluster_near.shape[0] != m.cluster_capacity:
            self._allocate()

    def run(self, solver, state, pieces_apart: wp.array | None = None, first: bool = True) -> None:
        """One substep of broad phase and (where pieces came near) contacts; h, gravity and the
        contact coefficients come from the solver's step row (`kernels/step_row.py`).
        `pieces_apart`: int [1] device flag, 0 while the state is a single piece (then nothing
        runs); None: always look. `first`: the step's first substep (whose overlap pushes turn
        into velocity over a longer substep before it, `step_row.substep_inv_h_vel`)."""
        max_radius = float(self.model.max_particle_radius)
        if max_radius <= 0.0:
            return
        self.near_any.zero_()
        if pieces_apart is None:
            self._look(solver, state, first, max_radius)
        else:
            run_if(pieces_apart, lambda: self._look(solver, state, first, max_radius))

    def _look(self, solver, state, first: bool, max_radius: float) -> None:
        """Grid, cell fragment ranges, speed bound and the broad phase; contacts if it flagged any."""
        m, t, k = self.model, state.topology, self.k
        N = m.particle_capacity
        x, v = state.particle_q, state.particle_qd
        margin = SPECULATIVE_REACH * 2.0 * max_radius
        bodies = len(m.body_radius)
        if bodies < 2:  # (pieces only touch: the grid needs only the particles near another fragment)
            self._fragment_regions(state)
            b = self._boxes
            self.grid.build(x, t.active, self.cell_width(), keep=self._keep,
                            boxes=(b.used_count, b.used, b.lower, b.upper))
        else:
            self.grid.build(x, t.active, self.cell_width())
        g = self.grid.grid
        if bodies > 1:  # (with one body pieces only touch: no speed classes, no marks)
            host_threads.launch(k.mean_velocity, dim=[1], block_dim=SPEED_LANES, device=m.device,
                                inputs=[t.active, v], outputs=[self._mean_velocity])
        cells = self._cells
        host_threads.launch(k.cell_pieces, dim=N, device=m.device,
                            inputs=[g.used, g, state.particle_fragment, t.particle_body, t.rest_positions,
                                    t.particle_radius, int(bodies > 1)],
                            outputs=[cells])
        classes = k.SpeedClasses()
        classes.step, classes.slow_gap, classes.max_radius, classes.margin = (solver.device_params.step, SLOW_GAP,
                                                                              max_radius, margin)
        speeds = [classes]
        pieces = [t.particle_radius, state.particle_fragment, t.particle_body]
        neighbours = [g.used, g, t.particle_radius, state.particle_fragment, t.rest_positions, max_radius,
                      PIECE_CONTACT_SCALE]
        near = [self.particle_near, self._reach, self.near_any]
        if bodies < 2:  # (pieces only touch: the pairs across the cracks, no speed classes)
            self.particle_near.zero_()
            per_slot = wp.get_device(m.device).is_cuda if PIECE_PAIRS_PER_SLOT is None else PIECE_PAIRS_PER_SLOT
            host_threads.launch(k.compare_neighbour_cells, dim=N, device=m.device,
                                inputs=neighbours + [CELLS_PIECE_PAIRS, int(per_slot)], outputs=[cells] + near)
        else:
            host_threads.launch(k.compare_neighbour_cells, dim=N, device=m.device,
                                inputs=neighbours + [CELLS_MIXED, 0], outputs=[cells] + near)
            host_threads.launch(k.flag_contact_particles, dim=N, device=m.device,
                                inputs=[t.active, g, x, v] + pieces + [t.rest_positions, cells, self._mean_velocity]
                                + speeds + [PIECE_CONTACT_SCALE],
                                outputs=[self._broad_near, self._broad_level])
            self._marks.zero_()
            host_threads.launch(k.mark_fast_partners, dim=N, device=m.device,
                                inputs=[t.active, g, x, v] + pieces + [cells, self._broad_near, self._broad_level]
                                + speeds,
                                outputs=[self._marks])
            host_threads.launch(k.merge_marks, dim=N, device=m.device,
                                inputs=[t.active, t.particle_radius, self._broad_near, self._broad_level,
                                        self._marks] + speeds,
                                outputs=near)
        run_if(self.near_any, lambda: self._contacts(solver, state, first, max_radius, margin))

    def _fragment_regions(self, state) -> None:
        """The boxes of the fragments and, per fragment, the box of its particles within a cell
        width of another's (`kernels/collision.fragment_regions`): the grid's filter of a scene
        of one body. A pair of pieces that touches lies closer than the contact distance (a cell
        width), so both its particles are in the grid, and so is every partner of a particle
        the broad phase flags (the contact pass pairs flagged particles only): the flags and
        contacts are those of a grid of every particle, at the cost of the regions where
        fragments meet."""
        m, k = self.model, self.k
        N = m.particle_capacity
        boxes = self._boxes
        host_threads.launch(k.clear_fragment_boxes, dim=N, device=m.device, inputs=[boxes])
        boxes.used_count.zero_()
        active = state.topology.active
        if self._runs is None or host_threads.split_parts() == 1:  # (a GPU, or one CPU thread: one pass)
            host_threads.launch(k.fragment_boxes, dim=N, device=m.device,
                                inputs=[active, state.particle_q, state.particle_fragment, boxes])
        else:
            host_threads.launch(k.fragment_runs, dim=-(-N // int(k.BOX_CHUNK)), device=m.device,
                                inputs=[active, state.particle_q, state.particle_fragment, N, self._runs])
            host_threads.launch(k.merge_fragment_runs, dim=1, device=m.device, inputs=[active, self._runs, boxes])
        host_threads.launch(k.fragment_regions, dim=N, device=m.device, inputs=[boxes, self.cell_width()],
                            outputs=[self._keep.lower, self._keep.upper])
        self._keep.group = state.particle_fragment

    def _contacts(self, solver, state, first: bool, max_radius: float, margin: float) -> None:
        """Contact counts and pushes, effective masses, impulses and their rigid responses."""
        m, t, pl, k = self.model, state.topology, solver.tables.planes, self.k
        N, C = m.capacities[:2]
        x, v = state.particle_q, state.particle_qd
        step = solver.device_params.step
        self.capped.zero_()
        self.cluster_near.zero_()
        wp.copy(self.fragment_support, self._support_next)
        wp.copy(self.fragment_ground, self._ground_next)

        def contact_pass(mode: int) -> None:
            host_threads.launch(k.collide_particles, dim=[N], block_dim=CONTACT_LANES, device=m.device,
                            inputs=[t.active, self.grid.grid, x, v, t.rest_positions, t.particle_radius,
                                    t.particle_mass, state.particle_fragment, t.particle_body, state.particle_flags,
                                    self.particle_near, self._cells, self._inv_mass, self._inv_mass_linear, self._reach,
                                    self.fragment_support, self.fragment_ground, state.sim_time, SUPPORT_MEMORY,
                                    REST_SUBSTEPS, max_radius, SELF_CONTACT_REST_GAP, PIECE_CONTACT_SCALE, step,
                                    int(first), solver._last_inv_h, margin, MAX_PUSH, SEPARATION, SHIFT, REST_DEPTH,
                                    OWN_SHARE, mode],
                            outputs=[self.contact_weight, self._body_contact, self._dv, self._dx, self._dv_own, self._dx_own,
                                     self.capped,
                                     self._support_next])

        contact_pass(CONTACTS_COUNT)
        host_threads.launch(k.flag_contact_clusters, dim=N, device=m.device,
                  inputs=[t.active, t.particle_offsets, t.particle_members, t.member_cluster, self.particle_near,
                          self.contact_weight],
                  outputs=[self.cluster_near])
        launch_per_cluster(k.cluster_contact_load, C, device=m.device,
                           inputs=[t.active, t.cluster_offsets, t.member_particle, t.member_mass, t.member_share,
                                   t.cluster_mass64, self.cluster_near, self.particle_near, self.contact_weight, x],
                           outputs=[self._rigid])
        if len(m.body_radius) > 1:  # (pieces of one body only: the counting pass did all their contacts)
            host_threads.launch(k.contact_mass, dim=N, device=m.device,
                                inputs=[t.active, t.particle_offsets, t.particle_members, t.member_cluster,
                                        t.member_share, t.cluster_mass, state.particle_flags, self.particle_near,
                                        self.contact_weight, self._body_contact, x, self._rigid],
                                outputs=[self._inv_mass, self._inv_mass_linear])
            contact_pass(CONTACTS_IMPULSE)
        launch_per_cluster(k.cluster_contact_impulses, C, device=m.device,
                           inputs=[t.active, t.cluster_offsets, t.member_particle, t.member_mass, t.cluster_mass64,
                                   self.cluster_near, self.particle_near, self.contact_weight, x, self._dv, self._dx,
                                   self._rigid],
                           outputs=[self._response])
        self._hit.zero_()
        launch_per_cluster(k.flag_hit_particles, C, device=m.device,
                           inputs=[t.active, t.cluster_offsets, t.member_particle, self.cluster_near],
                           outputs=[self._hit])
        host_threads.launch(k.apply_contact_impulses, dim=N, device=m.device,
                  inputs=[t.active, t.particle_offsets, t.particle_members, t.member_cluster, t.member_share,
                          self._hit, self.particle_near, self.contact_weight, self._dv_own, self._dx_own,
                          self.cluster_near, self._response, self._rigid, state.particle_flags,
                          state.particle_fragment, t.particle_radius, state.sim_time, step, pl.struct,
                          int(len(m.body_radius) > 1)],
                  outputs=[x, v, self._support_next, self._ground_next])

