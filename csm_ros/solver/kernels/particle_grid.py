"""A uniform grid of particles rebuilt by counting sort: the neighbour search of the contacts.

Every kernel here writes only preallocated arrays (no scratch allocation, no host read-back), so
a rebuild can sit anywhere in a captured CUDA graph, inside a conditional node too, and two
simulations never share state. (Observed with `wp.HashGrid`, Warp 1.19 on an H100: its build
cannot sit inside a conditional node, graph instantiation fails with "invalid argument", as its
sort allocates scratch memory; and a graph replaying a build drifted from eager stepping, 5 mm
after 45 steps, when a second simulation built its own grid between the replays - identical
when the two ran one after the other - most likely through the sort's shared scratch.)

Layout: cells of width `w` [m], `shape` = (nx, ny, nz) per axis, starting at the corner
`lower[0]` [m]; both are chosen on the device at every rebuild (`grid_lower`): the grid spans the
live particles' bounding box plus the query reach on each side, within the `cells` the builder
allocated (the axes shrink alike when the box needs more, never below `MIN_DIM`), so it follows
the bodies as they move and spread without a host read or a new allocation. A point outside
the box ``lower + shape * w`` (a scene larger than the cell budget) wraps around modulo
`shape` per axis: it only shares cells, more candidates, never missed ones. A rebuild costs what
the particles occupy, not the cells allocated (the grid's box holds up to 4 cells per particle,
mostly empty):

0. `clear_cells`: zero the counts of the cells the last build occupied (`occupied`; a fresh
   grid is zero);
1. `grid_lower`: the bounding box of the live particles, the grid's shape and corner from it
   (`grid_lower_of_boxes`: the same from boxes of groups of them a caller already has);
2. `count_particles`: each particle's cell (`keys`) and its slot in the cell (atomic count); the
   first particle of a cell appends it to `occupied` (`used[0]` cells); a `GridFilter` may
   leave particles out (by a box per group of particles: key -1, in no cell), so a caller that
   needs only some regions pays for those;
3. `occupied_counts`, the exclusive prefix sum of the occupied cells' counts (`kernels/scan.py`,
   over `used[0]` entries, no host round trip) and `occupied_starts`: `start` is the cell's
   first slot (the cells lie in `particles` in the order of `occupied`);
4. `scatter_particles`: particle ids into their slots;
5. `order_cells`: each cell's ids in ascending order (each particle counts the smaller ids of
   its cell), so the contact sums run in the same order every step and on every device.

On the CPU one thread runs steps 2-4 in id order, which leaves every cell in id order (the
scatter writes the final arrays, no step 5). A threaded step (`step.host_threads`) instead
splits steps 2-3 into three passes that leave the same grid whatever the thread count:
`key_particles` (each particle's cell, a provisional slot and the cell's smallest particle
id `first`, real atomics of `kernels/atomics.py`), then, per chunk of `GRID_CHUNK` particles
in id order, `count_first_cells` (the cells whose first particle the chunk holds, and their
particles) and `place_first_cells` (those cells into `occupied` and their `start`, offset by
the earlier chunks' counts); steps 4 and 5 follow. So `occupied` lists the cells in the
order of their first particle and every cell holds its particles in id order, as one thread
leaves them.

A query of radius r <= w around x visits the cells overlapping the box [x - r, x + r] (2 or 3
per axis, distinct because every axis has at least `MIN_DIM` cells): `cell_of` gives the corner cells, `wrap` their
coordinates, `wrap_step` the coordinates of the others, `cell_index` the cell, whose particles are
``particles[start[c] : start[c] + count[c]]``.
"""

import warp as wp

from .active import PARTICLES
from .atomics import fetch_add, fetch_min
from .reductions import block_max


#: Fewest cells per axis: a query of the contacts spans at most this many cells per axis
#: (`contact.collisions.SPECULATIVE_REACH`), and wrapped cells must stay distinct within it.
MIN_DIM = wp.constant(16)
#: Particles per chunk of the CPU build's ordered passes (`count_first_cells`,
#: `place_first_cells`: one host thread walks a chunk in id order).
GRID_CHUNK = wp.constant(256)
#: ``grid.first`` of a cell no particle has claimed.
NO_PARTICLE = wp.constant(2147483647)


@wp.struct
class ParticleGrid:
    """Device view of the grid: `inv_width` = 1 / cell width [1/m], `cells` the cells allocated,
    `reach` the cells a query reaches beyond a particle's own (room kept around the bounding
    box), `shape` [1] the cells per axis of the last build, `lower` [1] the corner of cell
    (0, 0, 0) [m], `bounds` [2] the live particles' bounding box (min, max corner [m]) at the
    build, `count` / `start` [cells] particles per cell and the cell's first slot in
    `particles`, `particles` [N] the particle ids in cell order, `positions` [N] their positions
    [m] at the build (a query reads a cell's positions contiguously, and the ids only of those
    in reach), `keys` [N] each particle's cell (by particle id), `occupied` [N] the occupied
    cells, `used` [1] how many (passes over cells run over these, not over all `cells`);
    `first` [cells on the CPU, else 1] the smallest particle id of each cell during a CPU build
    (`NO_PARTICLE` outside one)."""

    inv_width: float
    cells: int
    reach: int
    shape: wp.array(dtype=wp.vec3i)
    lower: wp.array(dtype=wp.vec3)
    bounds: wp.array(dtype=wp.vec3)
    count: wp.array(dtype=int)
    start: wp.array(dtype=int)
    particles: wp.array(dtype=int)
    positions: wp.array(dtype=wp.vec3)
    keys: wp.array(dtype=int)
    occupied: wp.array(dtype=int)
    used: wp.array(dtype=int)
    first: wp.array(dtype=int)


@wp.struct
class GridFilter:
    """Which live particles a build takes (`count_particles`): with `on` 0 every one; else
    particle p only where its position lies within the box [`lower[s]`, `upper[s]`] [m] of its
    group s (`group_slot` of ``group[p]``); the others get no cell (key -1) and are in no
    query's candidates."""

    on: int
    group: wp.array(dtype=int)
    lower: wp.array(dtype=wp.vec3)
    upper: wp.array(dtype=wp.vec3)


@wp.func
def group_slot(group: int, slots: int):
    """The slot [0, slots) of a group id (its remainder, never negative)."""
    if group >= 0 and group < slots:
        return group  # (the common case: no integer division)
    r = group % slots
    if r < 0:
        r += slots
    return r


@wp.func
def cell_of(grid: ParticleGrid, x: wp.vec3):
    """Integer cell coordinates of a point (unwrapped)."""
    s = (x - grid.lower[0]) * grid.inv_width
    return wp.vec3i(int(wp.floor(s[0])), int(wp.floor(s[1])), int(wp.floor(s[2])))


@wp.func
def wrap(grid: ParticleGrid, i: int, axis: int):
    """Cell coordinate `i` of axis `axis` wrapped into [0, shape[axis])."""
    n = grid.shape[0][axis]
    if i >= 0 and i < n:
        return i  # (inside the grid's box, the common case: no integer division)
    r = i % n
    if r < 0:
        r += n
    return r


@wp.func
def wrap_step(grid: ParticleGrid, w: int, d: int, axis: int):
    """Wrapped coordinate `w` (in [0, shape[axis])) moved by 0 <= d < shape[axis] cells,
    wrapped again (no modulo)."""
    r = w + d
    n = grid.shape[0][axis]
    if r >= n:
        r -= n
    return r


@wp.func
def cell_index(grid: ParticleGrid, wx: int, wy: int, wz: int):
    """Index of the cell with wrapped coordinates (wx, wy, wz)."""
    n = grid.shape[0]
    return (wx * n[1] + wy) * n[2] + wz


@wp.func
def cell_key(grid: ParticleGrid, c: wp.vec3i):
    """Index of the cell with (unwrapped) coordinates `c`."""
    return cell_index(grid, wrap(grid, c[0], 0), wrap(grid, c[1], 1), wrap(grid, c[2], 2))


@wp.func
def grid_shape(extent: wp.vec3, reach: int, cells: int):
    """Cells per axis for a bounding box of `extent` cells [3]: the extent plus `reach` cells on
    each side and one, at least `MIN_DIM`; when that needs more than `cells` (at least
    ``MIN_DIM**3``), the axes shrink alike, the longest first where `MIN_DIM` stops the others."""
    n = wp.vec3i(0)
    for a in range(3):
        e = extent[a]
        if not (e < 1.0e7):  # (a huge or non-finite box: as large as an axis may be)
            e = 1.0e7
        n[a] = wp.max(MIN_DIM, int(wp.ceil(e)) + 2 * reach + 1)
    total = float(n[0]) * float(n[1]) * float(n[2])
    if total > float(cells):
        scale = wp.pow(float(cells) / total, 1.0 / 3.0)
        for a in range(3):
            n[a] = wp.max(MIN_DIM, int(wp.floor(float(n[a]) * scale)))
        for _k in range(3):  # (MIN_DIM may leave too many: the longest axes give way)
            if n[0] * n[1] * n[2] > cells:
                a = int(0)
                if n[1] > n[a]:
                    a = 1
                if n[2] > n[a]:
                    a = 2
                n[a] = wp.max(MIN_DIM, cells / (n[0] * n[1] * n[2] / n[a]))
    return n


@wp.kernel
def grid_lower(active: wp.array(dtype=int), x: wp.array(dtype=wp.vec3), grid: ParticleGrid):
    """The bounding box of the live particles into ``grid.bounds``, the grid's shape for it into
    ``grid.shape[0]`` (`grid_shape`) and its corner into ``grid.lower[0]``: the grid centred on
    the box, on a multiple of the cell width (the cells of a resting scene do not shift with
    round-off). One block, its lanes strided over the particles (on the CPU one lane walks them
    all)."""
    i, lane = wp.tid()
    count = active[PARTICLES]
    big = float(1.0e30)
    lo = wp.vec3(big)
    hi = wp.vec3(-big)
    p = lane
    while p < count:
        xp = x[p]
        lo = wp.min(lo, xp)
        hi = wp.max(hi, xp)
        p += wp.block_dim()
    lo = -wp.vec3(block_max(-lo[0]), block_max(-lo[1]), block_max(-lo[2]))
    hi = wp.vec3(block_max(hi[0]), block_max(hi[1]), block_max(hi[2]))
    if lane == 0:
        if count == 0:
            lo = wp.vec3(0.0)
            hi = wp.vec3(0.0)
        place_grid(grid, lo, hi)


@wp.func
def place_grid(grid: ParticleGrid, lo: wp.vec3, hi: wp.vec3):
    """The live particles' bounding box [lo, hi] [m] into ``grid.bounds``, the grid's shape for
    it into ``grid.shape[0]`` and its corner into ``grid.lower[0]`` (`grid_lower`)."""
    grid.bounds[0] = lo
    grid.bounds[1] = hi
    n = grid_shape((hi - lo) * grid.inv_width, grid.reach, grid.cells)
    grid.shape[0] = n
    centre = 0.5 * (lo + hi) * grid.inv_width
    corner = wp.vec3(wp.floor(centre[0] - 0.5 * float(n[0])), wp.floor(centre[1] - 0.5 * float(n[1])),
                     wp.floor(centre[2] - 0.5 * float(n[2])))
    grid.lower[0] = corner / grid.inv_width


@wp.kernel
def grid_lower_of_boxes(count: wp.array(dtype=int), used: wp.array(dtype=int), lower: wp.array(dtype=wp.vec3),
                        upper: wp.array(dtype=wp.vec3), grid: ParticleGrid):
    """`grid_lower` from the bounding boxes [`lower[s]`, `upper[s]`] [m] of groups that hold
    every live particle (`used`: the slots of the ``count[0]`` groups): the same box exactly
    (minima and maxima in any order) without a pass over the particles. One thread."""
    n = count[0]
    big = float(1.0e30)
    lo = wp.vec3(big)
    hi = wp.vec3(-big)
    for k in range(n):
        s = used[k]
        lo = wp.min(lo, lower[s])
        hi = wp.max(hi, upper[s])
    if n == 0:
        lo = wp.vec3(0.0)
        hi = wp.vec3(0.0)
    place_grid(grid, lo, hi)


@wp.kernel
def clear_cells(used: wp.array(dtype=int), grid: ParticleGrid):
    """Zero the count of every cell the last build occupied (``grid.occupied``, `used`: its
    ``grid.used``, read before the next build zeroes it), so every count is zero again (a
    fresh grid starts zero)."""
    c = wp.tid()
    if c >= used[0]:
        return
    grid.count[grid.occupied[c]] = 0


@wp.func
def key_particle(grid: ParticleGrid, keep: GridFilter, x: wp.array(dtype=wp.vec3), p: int,
                 particle_slot: wp.array(dtype=int)):
    """Particle `p`'s cell into ``grid.keys[p]`` and returned; -1 (and slot -1) where `keep`
    leaves it out."""
    xp = x[p]
    inside = bool(True)
    if keep.on != 0:
        s = group_slot(keep.group[p], keep.lower.shape[0])
        lo = keep.lower[s]
        hi = keep.upper[s]
        inside = (xp[0] >= lo[0] and xp[1] >= lo[1] and xp[2] >= lo[2] and xp[0] <= hi[0] and xp[1] <= hi[1]
                  and xp[2] <= hi[2])
    key = int(-1)
    if inside:
        key = cell_key(grid, cell_of(grid, xp))
    grid.keys[p] = key
    if key < 0:
        particle_slot[p] = -1
    return key


@wp.kernel
def count_particles(active: wp.array(dtype=int), grid: ParticleGrid, x: wp.array(dtype=wp.vec3), keep: GridFilter,
                    # output
                    particle_slot: wp.array(dtype=int)):
    """Each live particle's cell into ``grid.keys`` and its slot in the cell (-1 for both where
    `keep` leaves it out); a cell's first particle appends the cell to ``grid.occupied``
    (``grid.used[0]``, zeroed by the caller)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    key = key_particle(grid, keep, x, p, particle_slot)
    if key >= 0:
        slot = wp.atomic_add(grid.count, key, 1)
        particle_slot[p] = slot
        if slot == 0:
            grid.occupied[wp.atomic_add(grid.used, 0, 1)] = key


@wp.kernel
def key_particles(active: wp.array(dtype=int), grid: ParticleGrid, x: wp.array(dtype=wp.vec3), keep: GridFilter,
                  # output
                  particle_slot: wp.array(dtype=int)):
    """CPU build, first pass (split over the host threads): each live particle's cell into
    ``grid.keys`` (-1 where `keep` leaves it out, and slot -1), a provisional slot in the cell
    (in any order: `order_cells` sorts the cell) and the cell's smallest particle id into
    ``grid.first`` (real atomics: the counts and minima do not depend on the order)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    key = key_particle(grid, keep, x, p, particle_slot)
    if key >= 0:
        particle_slot[p] = fetch_add(grid.count, key, 1)
        fetch_min(grid.first, key, p)


@wp.kernel
def count_first_cells(active: wp.array(dtype=int), grid: ParticleGrid,
                      # output
                      chunk_counts: wp.array(dtype=wp.vec2i)):
    """CPU build, second pass, one row per chunk of `GRID_CHUNK` particles: (the cells whose
    first particle lies in the chunk, the particles of those cells) into ``chunk_counts[chunk]``."""
    chunk = wp.tid()
    n = active[PARTICLES]
    if chunk >= (n + GRID_CHUNK - 1) // GRID_CHUNK:
        return
    cells = int(0)
    held = int(0)
    for p in range(chunk * GRID_CHUNK, wp.min(n, (chunk + 1) * GRID_CHUNK)):
        key = grid.keys[p]
        if key >= 0:
            if grid.first[key] == p:
                cells += 1
                held += grid.count[key]
    chunk_counts[chunk] = wp.vec2i(cells, held)


@wp.kernel
def place_first_cells(active: wp.array(dtype=int), grid: ParticleGrid, chunk_counts: wp.array(dtype=wp.vec2i)):
    """CPU build, third pass, one row per chunk: the cells whose first particle the chunk holds
    into ``grid.occupied`` in the order of those particles, each one's first slot into
    ``grid.start`` (the earlier chunks' counts, `count_first_cells`, give the chunk's offsets),
    ``grid.first`` back to `NO_PARTICLE` (only a cell's first particle reads it as its own id,
    so resetting it here changes no other chunk's test); the last chunk sets ``grid.used[0]``."""
    chunk = wp.tid()
    n = active[PARTICLES]
    if chunk >= (n + GRID_CHUNK - 1) // GRID_CHUNK:
        return
    cell = int(0)
    slot = int(0)
    for k in range(chunk):
        cell += chunk_counts[k][0]
        slot += chunk_counts[k][1]
    for p in range(chunk * GRID_CHUNK, wp.min(n, (chunk + 1) * GRID_CHUNK)):
        key = grid.keys[p]
        if key >= 0:
            if grid.first[key] == p:
                grid.occupied[cell] = key
                grid.start[key] = slot
                grid.first[key] = NO_PARTICLE
                cell += 1
                slot += grid.count[key]
    if (chunk + 1) * GRID_CHUNK >= n:
        grid.used[0] = cell


@wp.kernel
def occupied_counts(used: wp.array(dtype=int), grid: ParticleGrid,
                    # output
                    counts: wp.array(dtype=int)):
    """The particle count of every occupied cell, in the order of ``grid.occupied`` (`used`:
    ``grid.used``, an argument of its own, so the CPU's row loop stops at its count)."""
    c = wp.tid()
    if c >= used[0]:
        return
    counts[c] = grid.count[grid.occupied[c]]


@wp.kernel
def occupied_starts(used: wp.array(dtype=int), grid: ParticleGrid, starts: wp.array(dtype=int)):
    """Every occupied cell's first slot (`starts`, the scan of `occupied_counts`) into ``grid.start``."""
    c = wp.tid()
    if c >= used[0]:
        return
    grid.start[grid.occupied[c]] = starts[c]


@wp.func
def grid_slots(grid: ParticleGrid):
    """Particles in the grid (its slots): the end of the last occupied cell (`occupied_starts`
    gives the occupied cells their slots in their order)."""
    n = grid.used[0]
    if n == 0:
        return 0
    last = grid.occupied[n - 1]
    return grid.start[last] + grid.count[last]


@wp.kernel
def scatter_particles(active: wp.array(dtype=int), grid: ParticleGrid, x: wp.array(dtype=wp.vec3),
                      particle_slot: wp.array(dtype=int), final: int,
                      # output
                      cell_particles: wp.array(dtype=int)):
    """Ids into their slots; with `final` (no `order_cells` to follow) the positions too
    (particles left out of the build, key -1, have none)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    key = grid.keys[p]
    if key < 0:
        return
    k = grid.start[key] + particle_slot[p]
    cell_particles[k] = p
    if final != 0:
        grid.positions[k] = x[p]


@wp.kernel
def order_cells(active: wp.array(dtype=int), grid: ParticleGrid, x: wp.array(dtype=wp.vec3),
                unordered: wp.array(dtype=int)):
    """Each cell's particle ids in ascending order: a particle's place in its cell is the number
    of smaller ids among the cell's (`unordered`: the scattered ids). One thread per particle,
    so a crowded cell costs its length, not its square."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    key = grid.keys[p]
    if key < 0:
        return  # (left out of the build)
    first = grid.start[key]
    end = first + grid.count[key]
    rank = int(0)
    k = first
    while k < end:
        if unordered[k] < p:
            rank += 1
        k += 1
    grid.particles[first + rank] = p
    grid.positions[first + rank] = x[p]
