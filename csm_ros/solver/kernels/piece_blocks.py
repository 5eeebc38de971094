"""Piece blocks: the coarse level of the broad phase of a scene of one body on the CPU
(`contact.collisions.CollisionStage`).

In a scene of one body only pieces touch, and a particle takes part in the contacts only if a
cell of another fragment lies within its reach, one cell of the contact grid
(`kernels/collision.py`, `flag_piece_particles`). Blocks of `BLOCK_CELLS` grid cells a side keep the range of fragment ids among their particles; a block is
*mixed* when it and its 26 neighbours hold more than one fragment. A particle of an unmixed
block has only its own fragment within `BLOCK_CELLS` cells (at least one), so it cannot touch another piece, and
no particle that can lies near enough to find it: the contact grid is built over the
particles of mixed blocks only (`particle_grid.ParticleGridBuilder.fill` with their
`include` flags), and its build, the cell passes and the contact passes then cost what lies
along the cracks (a torn plate: 10-30 % of its particles), not the whole body. Every pair
the contact passes find, and the order of their sums, is the same as without blocks: the
particles left out are only ever candidates of particles that do not take part.

One build, after `grid_lower` (the blocks follow the grid's cells: block coordinates are the
unwrapped cell coordinates divided by `BLOCK_CELLS`): `blocks_clear` resets the blocks the last
build occupied, `blocks_bin` takes each particle's block and its fragment into the block's
range (atomic min / max; a particle outside the grid's box, where the grid wraps, sets
``wraps``: then every particle is included), `blocks_mixed` marks the mixed ones (one thread
per occupied block), `blocks_include` writes the particles' flags.
"""

import warp as wp

from .active import PARTICLES
from .particle_grid import ParticleGrid, cell_of

#: The fragment range of an empty block: (EMPTY_LO, -1).
EMPTY_LO = wp.constant(2147483647)
#: Grid cells per side of a block (a constant: the block coordinates divide by it without an
#: integer division). Measured on torn plates: 2 leaves 10-30 % of the particles in, 4 25-55 %,
#: at an eighth of the blocks to look at.
BLOCK_CELLS = wp.constant(2)


@wp.struct
class PieceBlocks:
    """Device view of the blocks (`BLOCK_CELLS` grid cells a side): `lo` / `hi` [blocks] the
    smallest and largest fragment id in each block (EMPTY_LO / -1 when empty), `mixed`
    [blocks] 1 for the mixed ones, `key` [N] each particle's block, `occupied` [N] the
    occupied blocks and `used` [1] how many, `wraps` [1] 1 when a particle lay outside the
    grid's box in the last build."""

    lo: wp.array(dtype=int)
    hi: wp.array(dtype=int)
    mixed: wp.array(dtype=int)
    key: wp.array(dtype=int)
    occupied: wp.array(dtype=int)
    used: wp.array(dtype=int)
    wraps: wp.array(dtype=int)


@wp.func
def block_shape(grid: ParticleGrid):
    """Blocks per axis for the grid's last build (its cells per axis over `BLOCK_CELLS`, rounded up)."""
    n = grid.shape[0]
    return wp.vec3i((n[0] + BLOCK_CELLS - 1) / BLOCK_CELLS, (n[1] + BLOCK_CELLS - 1) / BLOCK_CELLS,
                    (n[2] + BLOCK_CELLS - 1) / BLOCK_CELLS)


@wp.kernel
def blocks_clear(used: wp.array(dtype=int), blocks: PieceBlocks):
    """Empty the blocks the last build occupied (`used`: ``blocks.used``, read before the
    caller zeroes it)."""
    b = wp.tid()
    if b >= used[0]:
        return
    key = blocks.occupied[b]
    blocks.lo[key] = EMPTY_LO
    blocks.hi[key] = -1


@wp.kernel
def blocks_bin(active: wp.array(dtype=int), grid: ParticleGrid, x: wp.array(dtype=wp.vec3),
               particle_fragment: wp.array(dtype=int),
               # in and out
               blocks: PieceBlocks):
    """Each live particle's block into ``blocks.key`` and its fragment into the block's range;
    a block's first particle appends it to ``blocks.occupied`` (``used`` zeroed by the
    caller); a particle outside the grid's box sets ``wraps``."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    c = cell_of(grid, x[p])
    n = grid.shape[0]
    if c[0] < 0 or c[1] < 0 or c[2] < 0 or c[0] >= n[0] or c[1] >= n[1] or c[2] >= n[2]:
        blocks.wraps[0] = 1
        c = wp.vec3i(wp.clamp(c[0], 0, n[0] - 1), wp.clamp(c[1], 0, n[1] - 1), wp.clamp(c[2], 0, n[2] - 1))
    nb = block_shape(grid)
    key = ((c[0] / BLOCK_CELLS) * nb[1] + c[1] / BLOCK_CELLS) * nb[2] + c[2] / BLOCK_CELLS
    blocks.key[p] = key
    f = particle_fragment[p]
    if wp.atomic_min(blocks.lo, key, f) == EMPTY_LO:
        blocks.occupied[wp.atomic_add(blocks.used, 0, 1)] = key
    wp.atomic_max(blocks.hi, key, f)


@wp.kernel
def blocks_mixed(used: wp.array(dtype=int), grid: ParticleGrid, blocks: PieceBlocks):
    """``blocks.mixed`` of every occupied block: 1 where it and its neighbours hold more than
    one fragment. One thread per occupied block (`used`: ``blocks.used``)."""
    t = wp.tid()
    if t >= used[0]:
        return
    key = blocks.occupied[t]
    nb = block_shape(grid)
    bz = key % nb[2]
    by = (key / nb[2]) % nb[1]
    bx = key / (nb[2] * nb[1])
    lo = blocks.lo[key]
    hi = blocks.hi[key]
    for a in range(wp.max(bx - 1, 0), wp.min(bx + 2, nb[0])):
        for b in range(wp.max(by - 1, 0), wp.min(by + 2, nb[1])):
            row = (a * nb[1] + b) * nb[2]
            for c in range(wp.max(bz - 1, 0), wp.min(bz + 2, nb[2])):
                lo = wp.min(lo, blocks.lo[row + c])
                hi = wp.max(hi, blocks.hi[row + c])
    mixed = int(0)
    if lo != hi:
        mixed = 1
    blocks.mixed[key] = mixed


@wp.kernel
def blocks_include(active: wp.array(dtype=int), blocks: PieceBlocks,
                   # output
                   include: wp.array(dtype=int)):
    """1 in `include` for the particles of mixed blocks (every particle when the grid wrapped)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    flag = int(1)
    if blocks.wraps[0] == 0 and blocks.mixed[blocks.key[p]] == 0:
        flag = 0
    include[p] = flag
