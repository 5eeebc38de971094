"""Surface particles for the surface-only cloud (``output.points_surface_only``).

`SurfaceSelector.flags(sim)` returns a device int array [particle capacity]: 1 for a particle on
the outer surface of its fragment (the rule of `kernels/surface.py`: few or one-sided neighbours
of its own fragment within `REACH` spacings in the rest configuration), 0 inside. It is computed
on the simulation's device (a grid build of the rest positions and one pass) and only again when
the topology changed: another live particle, cluster or fragment count than at the last
computation, `invalidate()` (the node calls it when a step reports fractures), a new device or
buffer size, or `REFRESH_STEPS` steps since the last computation (a bound on how long a change
the counts do not show stays unseen). Between those steps it costs nothing.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.contact.collisions import body_spacing
from csm_ros.solver.contact.particle_grid import ParticleGridBuilder
from csm_ros.solver.step import host_threads

#: Neighbourhood radius [body spacings].
REACH = 2.5
#: Centroid offset above which a particle is on the surface [body spacings].
OFFSET = 0.5
#: Fewer same-fragment neighbours within `REACH` than this: on the surface (small fragments).
MIN_NEIGHBOURS = 12
#: Steps after which the flags are computed again even if no count changed.
REFRESH_STEPS = 600


class SurfaceSelector:
    """Device surface flags of one simulation's particles (module docstring)."""

    def __init__(self):
        self._key = None  # (device, capacity, precision name, scene id)
        self._signature = None
        self._step = None
        self._stale = True
        self.computations = 0  # how often the flags were computed (diagnostics, tests)

    def invalidate(self) -> None:
        """Compute the flags again at the next `flags` call (e.g. after a fracture)."""
        self._stale = True

    def _setup(self, sim) -> None:
        m = sim.model
        key = (sim.device, m.particle_capacity, m.precision.name, id(sim.scene))
        if key == self._key:
            return
        self._key = key
        spacing = np.array([body_spacing(b.positions) for b in sim.scene.bodies] or [0.0], np.float64)
        spacing = np.where(spacing > 0, spacing, max(float(spacing.max()), 1e-6))
        self._spacing = wp.array(spacing.astype(m.precision.np_real), dtype=m.precision.real, device=sim.device)
        self._cell = REACH * float(spacing.max())
        self._grid = ParticleGridBuilder(m.particle_capacity, sim.device, m.precision)
        self._flags = wp.zeros(m.particle_capacity, dtype=int, device=sim.device)
        self._k = m.precision.kernels("surface")
        self._stale = True

    def flags(self, sim) -> wp.array:
        """int [particle capacity] device array, 1 on the surface (rows past the live count:
        undefined). Launches only when the topology changed (module docstring)."""
        self._setup(sim)
        t = sim.state.topology
        signature = (t.particle_count, t.cluster_count, int(sim.solver.fragment_count))
        step = sim.step_count
        if not (self._stale or signature != self._signature or self._step is None
                or not 0 <= step - self._step < REFRESH_STEPS):
            return self._flags
        self._compute(sim)
        self._signature, self._step, self._stale = signature, step, False
        return self._flags

    def _compute(self, sim) -> None:
        s, t = sim.state, sim.state.topology
        self._grid.build(t.rest_positions, t.active, self._cell)
        host_threads.launch(self._k.surface_flags, dim=sim.model.particle_capacity,
                            inputs=[self._grid.grid, self._spacing, REACH, OFFSET, MIN_NEIGHBOURS, t.active,
                                    t.rest_positions, t.particle_body, s.particle_fragment],
                            outputs=[self._flags], device=sim.device)
        self.computations += 1
