"""`ParticleGridBuilder`: owns the arrays of a `kernels.particle_grid.ParticleGrid` and rebuilds
it (five launches on CUDA, all capturable; see that module for the method)."""

from __future__ import annotations

import warp as wp

from csm_ros.solver.data.precision import SINGLE
from csm_ros.solver.kernels.scan import Scanner
from csm_ros.solver.step import host_threads

#: Cells per axis (they wrap around, so the grid need not cover the scene): the smallest of these
#: whose cube holds at least half the particle capacity.
GRID_DIMS = (16, 32, 64)


def grid_dim(particle_capacity: int) -> int:
    """Cells per axis of a grid for `particle_capacity` particles."""
    return next((d for d in GRID_DIMS if 2 * d ** 3 >= particle_capacity), GRID_DIMS[-1])


class ParticleGridBuilder:
    """A grid for up to `capacity` particles on `device` (positions in `precision`); `grid` is
    the struct kernels query."""

    def __init__(self, capacity: int, device, precision=SINGLE):
        self.device = device
        self.k = k = precision.kernels("particle_grid")
        # on the CPU the serial count already leaves every cell in id order
        self._order_cells = wp.get_device(device).is_cuda
        self.capacity = int(capacity)
        dim = grid_dim(self.capacity)
        g = k.ParticleGrid()
        g.dim = dim
        g.inv_width = 1.0
        g.count = wp.zeros(dim ** 3, dtype=int, device=device)
        g.start = wp.zeros(dim ** 3, dtype=int, device=device)
        g.particles = wp.zeros(self.capacity, dtype=int, device=device)
        g.positions = wp.zeros(self.capacity, dtype=precision.vec3, device=device)
        self.grid = g
        self._scanner = Scanner(dim ** 3, device)
        self._total = wp.zeros(1, dtype=int, device=device)  # (the scan's total: the live particles)
        self._key = wp.zeros(self.capacity, dtype=int, device=device)
        self._slot = wp.zeros(self.capacity, dtype=int, device=device)
        # CUDA: the scattered ids (atomic slots, any order) before `order_cells` sorts each cell
        self._unordered = wp.zeros(self.capacity, dtype=int, device=device) if self._order_cells else g.particles

    def build(self, x: wp.array, active: wp.array, cell_width: float) -> None:
        """Sort the first ``active[0]`` positions x [m] into cells `cell_width` [m] wide.

        x: vec3 [>= capacity]; active: int device array whose element 0 is the live particle
        count (<= capacity; read on the device, so a captured build follows it: `state.topology.active`)."""
        g, d, k = self.grid, self.device, self.k
        if x.shape[0] < self.capacity:
            raise ValueError(f"{x.shape[0]} positions for a grid of capacity {self.capacity}: "
                             "pass capacity-sized arrays")
        g.inv_width = 1.0 / float(cell_width)
        cells = g.dim ** 3
        host_threads.launch(k.clear_cells, dim=cells, inputs=[g], device=d)
        host_threads.launch(k.count_particles, dim=self.capacity, inputs=[active, g, x], outputs=[self._key, self._slot],
                  device=d)
        self._scanner.exclusive_scan(g.count, g.start, self._total, 0)
        host_threads.launch(k.scatter_particles, dim=self.capacity,
                  inputs=[active, g, x, self._key, self._slot, int(not self._order_cells)],
                  outputs=[self._unordered], device=d)
        if self._order_cells:
            wp.launch(k.order_cells, dim=self.capacity, inputs=[active, g, x, self._key, self._unordered], device=d)
