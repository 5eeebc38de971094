"""The collision stage: cluster broad phase, a uniform grid of the particles and one contact
pass per substep.

See `kernels/collision.py` for the contact model and `kernels/particle_grid.py` for the grid.
The grid is rebuilt from the current positions in every substep that has contacts to look for
(cell size: the largest contact distance), inside the captured step.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.contact.particle_grid import ParticleGridBuilder
from csm_ros.solver.kernels.collision import CONTACTS_MARK, CONTACTS_RESCALED, CONTACTS_UNSCALED
from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.step import host_threads
from csm_ros.solver.step.conditional import run_if

#: Same-fragment pairs collide only if they were this many contact distances apart at rest.
SELF_CONTACT_REST_GAP = 2.5
#: Contact distance between fragments of one body relative to that between bodies (the
#: default radii: 0.5 / 0.75 of the particle spacing; simulation.CONTACT_RADIUS_FACTOR).
PIECE_CONTACT_SCALE = 2.0 / 3.0
#: Largest total contact push of a particle per substep, in collision radii.
MAX_PUSH = 1.0
#: Fraction of a contact's velocity change the touching particle keeps; the rest goes to its clusters.
OWN_SHARE = 0.5
#: Threads per particle of the contact pass on CUDA (they share the <= 27 cells around it).
CONTACT_LANES = 32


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


class CollisionStage:
    """Owns the particle grid and the output buffers of the contact pass.

    Every substep: cluster bounding spheres and the broad phase; the rest (grid build, contacts,
    impulses) runs only when the broad phase flagged a cluster (`conditional.run_if` on
    `near_count`, a conditional node inside the captured graph), so pieces that are apart,
    and a single unbroken body, cost only the broad phase."""

    def __init__(self, model):
        self.model = model
        self._allocate()

    def _allocate(self) -> None:
        m = self.model
        real, vec3 = m.precision.real, m.precision.vec3
        self.k = m.precision.kernels("collision")
        self.grid = ParticleGridBuilder(m.particle_capacity, m.device, m.precision)
        self._x = wp.zeros(m.particle_capacity, dtype=vec3, device=m.device)
        self._dv = wp.zeros(m.particle_capacity, dtype=vec3, device=m.device)
        C = m.cluster_capacity
        self._center = wp.zeros(C, dtype=vec3, device=m.device)
        self._radius = wp.zeros(C, dtype=real, device=m.device)
        self._piece = wp.zeros(C, dtype=int, device=m.device)
        self.cluster_near = wp.zeros(C, dtype=int, device=m.device)
        self.near_count = wp.zeros(1, dtype=int, device=m.device)
        self._always = wp.ones(1, dtype=int, device=m.device)
        self._cluster_dv = wp.zeros(C, dtype=vec3, device=m.device)
        self._cluster_dw = wp.zeros(C, dtype=vec3, device=m.device)
        self._cluster_com = wp.zeros(C, dtype=vec3, device=m.device)
        self._particle_near = wp.zeros(m.particle_capacity, dtype=int, device=m.device)
        self._push_scale = wp.ones(m.particle_capacity, dtype=real, device=m.device)
        self._rescale = wp.zeros(m.particle_capacity, dtype=int, device=m.device)
        #: int [1]: particles whose summed contact push reached the cap in the last contact pass
        self.capped = wp.zeros(1, dtype=int, device=m.device)

    def fit_capacity(self) -> None:
        """Reallocate for the model's current capacities (outside the captured step)."""
        m = self.model
        if self._x.shape[0] != m.particle_capacity or self._center.shape[0] != m.cluster_capacity:
            self._allocate()

    def run(self, solver, state, h: float, pieces_apart: wp.array | None = None, h_vel: float | None = None) -> None:
        """One substep (h [s]) of broad phase and (where pieces came near) contacts. `pieces_apart`:
        int [1] device flag, 0 while the state is a single piece (the broad phase then does
        nothing); None: always look. `h_vel` [s]: the time a contact push turns into velocity
        over (default h; longer in the first substep after a longer one, see `Solver`)."""
        m, t = self.model, state.topology
        max_radius = float(m.max_particle_radius)
        if max_radius <= 0.0:
            return
        x = state.particle_q
        # launched over the capacities: the kernels skip rows past the live counts (t.active)
        C = m.cluster_capacity
        apart = self._always if pieces_apart is None else pieces_apart
        launch_per_cluster(self.k.cluster_bounds, C, device=m.device,
                           inputs=[t.active, apart, t.cluster_offsets, t.member_particle, x, state.particle_fragment],
                           outputs=[self._center, self._radius, self._piece, self.near_count])
        launch_per_cluster(self.k.flag_clusters_near_other_pieces, C, device=m.device,
                           inputs=[t.active, apart, self._center, self._radius, self._piece, 2.0 * max_radius],
                           outputs=[self.cluster_near, self.near_count])
        run_if(self.near_count, lambda: self._contacts(solver, state, h, h_vel or h, max_radius))

    def _contacts(self, solver, state, h: float, h_vel: float, max_radius: float) -> None:
        """Particle grid, contacts and their impulses through the clusters (flagged only)."""
        m, t, p, pl = self.model, state.topology, solver.params, solver.tables.planes
        N, C = m.capacities[:2]
        x, v = state.particle_q, state.particle_qd
        self.grid.build(x, t.active, 2.0 * max_radius)
        host_threads.launch(self.k.flag_particles_near, dim=N, device=m.device,
                  inputs=[t.active, t.particle_offsets, t.particle_members, t.member_cluster, self.cluster_near],
                  outputs=[self._particle_near])
        self.capped.zero_()

        def contact_pass(mode: int) -> None:
            host_threads.launch(self.k.collide_particles, dim=[N], block_dim=CONTACT_LANES, device=m.device,
                            inputs=[t.active, self.grid.grid, x, v, t.rest_positions, t.particle_radius,
                                    t.particle_mass, state.particle_fragment, t.particle_body, state.particle_flags,
                                    self._particle_near, max_radius, SELF_CONTACT_REST_GAP, PIECE_CONTACT_SCALE,
                                    float(p.contact_friction), float(p.contact_restitution), 1.0 / h_vel, MAX_PUSH,
                                    mode],
                            outputs=[self._x, self._dv, self._push_scale, self.capped, self._rescale])

        def capped_pairs() -> None:
            self._rescale.zero_()
            contact_pass(CONTACTS_MARK)
            contact_pass(CONTACTS_RESCALED)

        contact_pass(CONTACTS_UNSCALED)
        # where a push reached the cap: its pairs again, scaled alike (the kernel's docstring)
        run_if(self.capped, capped_pairs, graph_node=False)
        launch_per_cluster(self.k.cluster_contact_impulses, C, device=m.device,
                           inputs=[t.active, t.cluster_offsets, t.member_particle, t.member_mass, t.cluster_mass64,
                                   self.cluster_near, x, self._dv],
                           outputs=[self._cluster_dv, self._cluster_dw, self._cluster_com])
        host_threads.launch(self.k.apply_contact_impulses, dim=N, device=m.device,
                  inputs=[t.active, t.particle_offsets, t.particle_members, t.member_cluster, t.member_share,
                          self._particle_near, self._cluster_dv, self._cluster_dw, self._cluster_com, self._dv, OWN_SHARE, state.particle_flags, self._x,
                          state.sim_time, h, pl.struct, float(p.contact_friction), float(p.contact_restitution)],
                  outputs=[x, v])
