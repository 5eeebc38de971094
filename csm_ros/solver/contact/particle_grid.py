"""`ParticleGridBuilder`: owns the arrays of a `kernels.particle_grid.ParticleGrid` and rebuilds
it (eight launches and a memset on CUDA, seven and a memset on the CPU, all capturable, each
over the particles, chunks of them or the occupied cells, none over all the cells; see that
module for the method: one thread's count, or passes split over the host threads)."""

from __future__ import annotations

import warp as wp

from csm_ros.solver.data.precision import SINGLE
from csm_ros.solver.kernels.scan import Scanner
from csm_ros.solver.step import host_threads

#: Threads of the one-block bounding box on CUDA.
BOUNDS_LANES = 1024
#: Cells of the grid per particle of capacity (a rebuild touches only the occupied ones); the grid
#: spans the bodies' bounding box within them.
CELLS_PER_PARTICLE = 4


class ParticleGridBuilder:
    """A grid for up to `capacity` particles on `device` (positions in `precision`); `grid` is
    the struct kernels query. `reach`: the cells a query reaches beyond a particle's own (the
    room kept around the bounding box); `cells`: the cells allocated (default
    ``max(CELLS_PER_PARTICLE * capacity, MIN_DIM**3)``). Each build chooses the grid's shape
    and corner for the particles' bounding box on the device (`kernels/particle_grid.py`)."""

    def __init__(self, capacity: int, device, precision=SINGLE, reach: int = 1, cells: int | None = None):
        self.device = device
        self.k = k = precision.kernels("particle_grid")
        self._cpu = wp.get_device(device).is_cpu
        self.capacity = int(capacity)
        least = int(k.MIN_DIM) ** 3
        self.cells = max(int(cells) if cells is not None else CELLS_PER_PARTICLE * self.capacity, least)
        g = k.ParticleGrid()
        g.inv_width = 1.0
        g.cells = self.cells
        g.reach = int(reach)
        g.shape = wp.array([wp.vec3i(int(k.MIN_DIM), int(k.MIN_DIM), int(k.MIN_DIM))], dtype=wp.vec3i, device=device)
        g.lower = wp.zeros(1, dtype=precision.vec3, device=device)
        g.bounds = wp.zeros(2, dtype=precision.vec3, device=device)
        g.count = wp.zeros(self.cells, dtype=int, device=device)
        g.start = wp.zeros(self.cells, dtype=int, device=device)
        g.particles = wp.zeros(self.capacity, dtype=int, device=device)
        g.positions = wp.zeros(self.capacity, dtype=precision.vec3, device=device)
        g.keys = wp.zeros(self.capacity, dtype=int, device=device)
        g.occupied = wp.zeros(self.capacity, dtype=int, device=device)
        g.used = wp.zeros(1, dtype=int, device=device)
        g.first = wp.full(self.cells if self._cpu else 1, int(k.NO_PARTICLE), dtype=int, device=device)
        self.grid = g
        self._slot = wp.zeros(self.capacity, dtype=int, device=device)
        self._scanner = Scanner(self.capacity, device)
        self._total = wp.zeros(1, dtype=int, device=device)  # (the scan's total: the live particles)
        self._cell_count = wp.zeros(self.capacity, dtype=int, device=device)  # [occupied cells]
        self._cell_start = wp.zeros(self.capacity, dtype=int, device=device)
        # cells and their particles per chunk of particles (`count_first_cells`; CPU)
        self._chunk_counts = wp.zeros(-(-self.capacity // int(k.GRID_CHUNK)) if self._cpu else 1, dtype=wp.vec2i,
                                      device=device)
        # the scattered ids (atomic slots, any order) before `order_cells` sorts each cell
        self._unordered = wp.zeros(self.capacity, dtype=int, device=device)
        self._keep_all = k.GridFilter()  # (no filter: every live particle)
        self._keep_all.on = 0
        self._keep_all.group = wp.zeros(1, dtype=int, device=device)
        self._keep_all.lower = wp.zeros(1, dtype=precision.vec3, device=device)
        self._keep_all.upper = wp.zeros(1, dtype=precision.vec3, device=device)

    @property
    def dims(self) -> tuple[int, int, int]:
        """Cells per axis of the last build (a host read: synchronises on CUDA)."""
        return tuple(int(n) for n in self.grid.shape.numpy()[0])

    def build(self, x: wp.array, active: wp.array, cell_width: float, keep=None, boxes=None) -> None:
        """Sort the first ``active[0]`` positions x [m] into cells `cell_width` [m] wide.

        x: vec3 [>= capacity]; active: int device array whose element 0 is the live particle
        count (<= capacity; read on the device, so a captured build follows it: `state.topology.active`).
        keep: a `kernels/particle_grid.GridFilter` (which particles the build takes; default
        all). The grid's shape and corner follow every live particle whatever it takes; boxes:
        (count, used, lower, upper), the bounding boxes of groups that hold every live particle
        (`kernels/particle_grid.grid_lower_of_boxes`), which then give them without a pass
        over the particles."""
        g, d, k = self.grid, self.device, self.k
        if x.shape[0] < self.capacity:
            raise ValueError(f"{x.shape[0]} positions for a grid of capacity {self.capacity}: "
                             "pass capacity-sized arrays")
        g.inv_width = 1.0 / float(cell_width)
        n = self.capacity
        host_threads.launch(k.clear_cells, dim=n, inputs=[g.used, g], device=d)
        if boxes is None:
            host_threads.launch(k.grid_lower, dim=[1], inputs=[active, x, g], device=d, block_dim=BOUNDS_LANES)
        else:
            host_threads.launch(k.grid_lower_of_boxes, dim=1, inputs=list(boxes) + [g], device=d)
        g.used.zero_()
        keep = keep if keep is not None else self._keep_all
        # (one CPU thread's count leaves every cell in id order: the scatter is final; a
        # threaded step's split passes and `order_cells` cost about 1.8x it on one thread)
        ordered = self._cpu and host_threads.split_parts() == 1
        if self._cpu and not ordered:
            chunks = -(-n // int(k.GRID_CHUNK))
            host_threads.launch(k.key_particles, dim=n, inputs=[active, g, x, keep], outputs=[self._slot], device=d)
            host_threads.launch(k.count_first_cells, dim=chunks, inputs=[active, g], outputs=[self._chunk_counts],
                                device=d)
            host_threads.launch(k.place_first_cells, dim=chunks, inputs=[active, g, self._chunk_counts], device=d)
        else:
            host_threads.launch(k.count_particles, dim=n, inputs=[active, g, x, keep], outputs=[self._slot], device=d)
            host_threads.launch(k.occupied_counts, dim=n, inputs=[g.used, g], outputs=[self._cell_count], device=d)
            self._scanner.exclusive_scan(self._cell_count, self._cell_start, self._total, 0, live=(g.used, 0))
            host_threads.launch(k.occupied_starts, dim=n, inputs=[g.used, g, self._cell_start], device=d)
        host_threads.launch(k.scatter_particles, dim=n, inputs=[active, g, x, self._slot, int(ordered)],
                            outputs=[g.particles if ordered else self._unordered], device=d)
        if not ordered:
            host_threads.launch(k.order_cells, dim=n, inputs=[active, g, x, self._unordered], device=d)
