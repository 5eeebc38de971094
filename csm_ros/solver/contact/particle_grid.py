"""`ParticleGridBuilder`: owns the arrays of a `kernels.particle_grid.ParticleGrid` and rebuilds
it (six launches on CUDA, all capturable; see that module for the method)."""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.data.precision import SINGLE
from csm_ros.solver.kernels.scan import Scanner
from csm_ros.solver.step import host_threads

#: Threads of the one-block bounding box on CUDA.
BOUNDS_LANES = 1024
#: Fewest cells per axis: a query of the contacts spans at most this many cells per axis
#: (`collisions.SPECULATIVE_REACH`), and wrapped cells must stay distinct within it.
MIN_DIM = 16
#: Cells of the grid per particle of capacity, at most: clearing and scanning them costs
#: about 5 ns a cell per rebuild on one CPU core.
CELLS_PER_PARTICLE = 4
#: Each axis of the grid spans this multiple of the bodies' extent (plus the query reach), so
#: pieces that fly apart stay inside it for a while (beyond it they only share cells).
HEADROOM = 2.0


def grid_dims(particle_capacity: int, extent, cell_width: float, reach_cells: int = 0) -> tuple[int, int, int]:
    """Cells per axis (nx, ny, nz) of a grid of cells `cell_width` [m] wide for bodies of
    `extent` [m] (per axis, [3]): `HEADROOM` times the extent plus `reach_cells` cells on each
    side, at least `MIN_DIM`, and together at most ``CELLS_PER_PARTICLE * particle_capacity``
    cells (or ``MIN_DIM**3``): the axes are then shrunk alike (not below `MIN_DIM`), and a
    scene larger than the grid shares cells."""
    extent = np.maximum(np.asarray(extent, np.float64).reshape(3), 0.0)
    want = np.ceil(HEADROOM * extent / float(cell_width)) + 2 * int(reach_cells) + 1
    dims = np.maximum(want, MIN_DIM)
    budget = max(CELLS_PER_PARTICLE * int(particle_capacity), MIN_DIM ** 3)
    for _ in range(8):  # (shrink the axes above MIN_DIM alike until the product fits)
        if float(np.prod(dims)) <= budget:
            break
        free = dims > MIN_DIM
        scale = (budget / float(np.prod(dims))) ** (1.0 / int(free.sum()))
        dims = np.where(free, np.maximum(np.floor(dims * scale), MIN_DIM), dims)
    return tuple(int(d) for d in dims)


class ParticleGridBuilder:
    """A grid for up to `capacity` particles on `device` (positions in `precision`); `grid` is
    the struct kernels query. `dims`: cells per axis (`grid_dims`); default `MIN_DIM` each."""

    def __init__(self, capacity: int, device, precision=SINGLE, dims: tuple[int, int, int] | None = None):
        self.device = device
        self.k = k = precision.kernels("particle_grid")
        # on the CPU the serial count already leaves every cell in id order
        self._order_cells = wp.get_device(device).is_cuda
        self.capacity = int(capacity)
        self.dims = tuple(int(d) for d in (dims or (MIN_DIM,) * 3))
        if min(self.dims) < 3:
            raise ValueError(f"grid dims {self.dims}: at least 3 cells per axis")
        cells = int(np.prod(self.dims))
        g = k.ParticleGrid()
        g.dims = wp.vec3i(*self.dims)
        g.inv_width = 1.0
        g.lower = wp.zeros(1, dtype=precision.vec3, device=device)
        g.bounds = wp.zeros(2, dtype=precision.vec3, device=device)
        g.count = wp.zeros(cells, dtype=int, device=device)
        g.start = wp.zeros(cells, dtype=int, device=device)
        g.particles = wp.zeros(self.capacity, dtype=int, device=device)
        g.positions = wp.zeros(self.capacity, dtype=precision.vec3, device=device)
        self.grid = g
        self.cells = cells
        self._scanner = Scanner(cells, device)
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
        cells = self.cells
        host_threads.launch(k.grid_lower, dim=[1], inputs=[active, x, g], device=d, block_dim=BOUNDS_LANES)
        host_threads.launch(k.clear_cells, dim=cells, inputs=[g], device=d)
        host_threads.launch(k.count_particles, dim=self.capacity, inputs=[active, g, x], outputs=[self._key, self._slot],
                  device=d)
        self._scanner.exclusive_scan(g.count, g.start, self._total, 0)
        host_threads.launch(k.scatter_particles, dim=self.capacity,
                  inputs=[active, g, x, self._key, self._slot, int(not self._order_cells)],
                  outputs=[self._unordered], device=d)
        if self._order_cells:
            wp.launch(k.order_cells, dim=self.capacity, inputs=[active, g, x, self._key, self._unordered], device=d)
