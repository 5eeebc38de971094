"""Surface particles of the bodies and their fragments (`sensors/surface.py`, the surface-only cloud).

Particle i is on the surface when, among the particles of its own fragment within `reach` body
spacings (the median nearest-neighbour distance) of it in the *rest* configuration, fewer than
`min_neighbours` are found, or their centroid lies more than `offset` spacings from it. Inside
a body the neighbourhood is full and symmetric: the centroid offset is 0 on a lattice and noise
on the bundled scenes' irregular samplings (2.5 spacings: about 45 neighbours, offsets at most
0.34 spacings more than 2.5 spacings inside the tiny test bar and `bar`). On a face half of it
is missing: 3/8 of the reach for a uniform density, 0.69 spacings or more for 99 % of the
particles within 0.3 spacings of a face of those boxes; the particles about one spacing inside
have 0.25-0.4, so the selected layer is about one spacing thick. Fragments of a few particles
have too few neighbours and are all surface. (A sheet one particle thick with more than
`min_neighbours` neighbours in its plane would be taken for interior: none of the scenes has
one.) Rest positions make the test independent of the deformation (a continuous deformation maps
the rest surface onto the deformed one), so it changes only with the topology: a fracture moves
particles into new fragments, and the faces of the crack lose their neighbours across it.
"""

import warp as wp

from .active import PARTICLES
from .particle_grid import ParticleGrid, cell_index, cell_of, wrap


@wp.kernel
def surface_flags(
    grid: ParticleGrid,
    body_spacing: wp.array(dtype=float),
    reach: float,
    offset: float,
    min_neighbours: int,
    active: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    particle_body: wp.array(dtype=int),
    particle_fragment: wp.array(dtype=int),
    # output
    flags: wp.array(dtype=int),
):
    """flags[i] = 1 if particle i is on the surface (module docstring), else 0. `grid`: the rest
    positions in cells at least `reach` * the largest `body_spacing` [m] wide; `reach`, `offset`
    in spacings of the particle's body; one thread per particle."""
    i = wp.tid()
    if i >= active[PARTICLES]:
        return
    xi = rest_positions[i]
    fi = particle_fragment[i]
    h = reach * body_spacing[particle_body[i]]
    lo = cell_of(grid, xi - wp.vec3(h))
    hi = cell_of(grid, xi + wp.vec3(h))
    count = int(0)
    total = wp.vec3(0.0)
    for a in range(lo[0], hi[0] + 1):
        for b in range(lo[1], hi[1] + 1):
            for c in range(lo[2], hi[2] + 1):
                key = cell_index(grid, wrap(grid, a, 0), wrap(grid, b, 1), wrap(grid, c, 2))
                k = grid.start[key]
                end = k + grid.count[key]
                while k < end:
                    d = grid.positions[k] - xi
                    j = grid.particles[k]
                    k += 1
                    if j == i or particle_fragment[j] != fi or wp.dot(d, d) > h * h:
                        continue
                    count += 1
                    total += d
    flag = int(0)
    if count < min_neighbours:
        flag = 1
    elif wp.length(total) > offset * body_spacing[particle_body[i]] * float(count):
        flag = 1
    flags[i] = flag
