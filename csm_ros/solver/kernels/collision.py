"""Particle collisions between separate pieces (ALGORITHM.md 10.8, replaced; see below).

The reference projects particles into the collision proxies of non-neighbouring clusters. Here
contacts are particle-particle through a uniform grid (`kernels/particle_grid.py`), which
handles separate bodies, the fragments of one body and a body folding onto itself alike. One
substep of the stage (`collisions.CollisionStage` launches the kernels in this order):

* broad phase, linear in the particles, no pair of clusters compared: the grid is built (cells
  as wide as a slow particle's reach), every occupied cell records the ranges of fragment and
  body ids among its particles and of the copies of the wrapped cell they lie in
  (`cell_pieces`), and whether its 27 cells hold more than one fragment
  (`compare_neighbour_cells`, `CELLS_MIXED`); a particle takes part only if a cell within its
  reach holds another body, or it touches another fragment of its body by the pair rules
  below (`touches_another_piece`: at most 2 cells a side, only the cells of other fragments
  read particle by particle), checked only in the cells of mixed neighbourhoods
  (`flag_contact_particles`; a slow particle in an unmixed cell is done at once), so a torn
  body pays for the contact passes only where its pieces press, not along every crack, and
  bodies apart pay for the broad phase alone (the grid and the cell passes run over the
  particles and the occupied cells, never all cells). A scene of one body (pieces only
  touch) builds its grid over the particles within a cell width of another fragment's box
  alone (`fragment_boxes`, `fragment_regions`: where fragments meet) and tests the particle
  pairs of neighbouring cells unless both hold one and the same fragment
  (`compare_neighbour_cells`, `CELLS_PIECE_PAIRS`);
* reach and speculative contacts: particles i and j touch when ``|x_i - x_j| < d_ij``
  (``d_ij = r_i + r_j``, collision radii); particles of two bodies are also a *speculative*
  contact when apart but closing fast enough to touch within the substep h: gap
  ``g = |x_i - x_j| - d_ij < min(h * max(-v_n, 0), margin)`` (`margin`: `SPECULATIVE_REACH`
  contact distances; a pair closing faster is caught once it is that near). A pair closes at
  most at twice the faster particle's speed relative to the mean velocity u (`mean_velocity`);
  each particle's speed class (`speed_level`, doubling bounds above the slow one) sets how far
  it looks (`speculative_reach`), and a fast particle marks the slower particles of other
  bodies within its reach with its class (`mark_fast_partners`, `merge_marks`), so both
  particles of every pair look far enough to find it, while pieces that move together, and
  slow scenes, keep small reaches;
* pair rules: pieces of one body touch at `piece_scale` of the contact distance and never
  closer than their rest distance (a crack opens freely and closes back to where it was;
  clones made by a split, closer than `CLONE_GAP` contact distances at rest, never touch);
  pairs of one fragment collide only when at least `self_gap` contact distances apart at
  rest, so shape-matching neighbours never push each other; both particles of a pair must
  take part (`particle_near`), or its impulse would be one-sided;
* between bodies, an impulse per pair on the relative normal velocity ``v_n``: a speculative
  pair gets ``-g / h - v_n`` (it closes exactly its gap in the next substep: a fast impact
  stops at the surface), a touching one ``max(separation * overlap / h, -(1 + e) v_n)`` (at
  least the approach removed, `restitution` e of it given back; a little of the overlap
  becomes velocity) and `shift_rate` of its overlap removed by moving the clusters, which
  adds no velocity; Coulomb friction removes the sliding velocity up to `friction` times the
  normal impulse. The impulse acts on the particle's clusters as rigid bodies
  (`cluster_contact_impulses`, `apply_contact_impulses`) and uses their mass and inertia split
  among the contacts on them (`cluster_contact_load`, `contact_mass`: each contact weighted by
  the share of the approach it removes, `contact_weight_of`), so one pass stops a body, not
  only its touching particles, whose change the next shape-matching pass would pull straight
  back; several contacts on one cluster share its mass instead of each stopping it alone;
* shock propagation: a body resting (normal within 60 degrees of up) on a piece that rests on
  the ground, directly or through others (`fragment_support`, remembered `support_memory`
  seconds), sees it as immovable and takes the whole impulse, the supporting particle only its
  horizontal part (the ground takes the vertical one): a stack is held in one pass instead of
  a pass per body. A pair approaching faster than `rest_speed` (an impact) takes the rule only
  from a piece on the ground itself (`fragment_ground`): a body falling onto one that rests on
  others meets it as a body that gives. Only with gravity;
* resting depth: a particle resting on a supported piece is, beyond `rest_depth` contact
  distances of vertical overlap (the deepest of its supported pairs), projected up out of it on
  its own, position only, as the ground plane projects it. The impulses move clusters rigidly,
  so they hold a body's mean but not the part of the overlap by which a soft body's particles
  are pressed in relative to their clusters (the weight above, passed on by shape matching):
  that part grew until particles slipped between the support's particles, where the pair
  normals turn sideways, out of the support rule (a soft ball sank into a slab by 1 cm/s);
* pieces of one body touch as position-based dynamics on their particles: the overlap pushed
  out in the ratio of the masses (capped at one collision radius per substep) and turned into
  velocity, at least the approach removed, and a `friction` fraction of the sliding velocity;
  `own_share` of the velocity change stays on the particle, the rest goes through its
  clusters with the particle's own mass (mass-split impulses kicked the pressing faces of a
  fresh crack open and tore the pieces further);
* every pair's impulse is equal and opposite (both particles compute it from the same
  symmetric inputs; the vertical part taken by a support is the exception), and the rigid
  responses of the clusters carry exactly the momentum and angular momentum of their members'
  changes, so a pass conserves momentum and, without friction, angular momentum, up to
  round-off;
* the planes are applied again, so no contact pushes a particle through the ground.

Threads: every kernel writes only its own index (particle, cell or cluster), except the
"anything there" outputs that every writer gives the same value (`near_any`, `capped`,
`cluster_near`, `particle_hit`, `marks`, ``cells.mixed``, `particle_near` and `particle_reach` in `compare_neighbour_cells`: 1 and the reach; `support_next`: the current time), and
`mean_velocity`, one block that must run as one thread on the CPU.
"""

import warp as wp

from .active import CLUSTERS, PARTICLES
from .contact import plane_contacts
from .particle_grid import ParticleGrid, cell_index, cell_key, cell_of, grid_slots, group_slot, wrap, wrap_step
from .profile import CSM
from .reductions import block_max, block_sum
from .shape_matching import cluster_mean
from .step_row import FRICTION, RESTITUTION, SUB_H, StepRow, row_gravity, substep_inv_h_vel
from .tables import PlaneTable

#: `collide_particles` modes: count the contacts of every particle and push the positions, then
#: the velocity impulses (which need every particle's count: the effective masses).
CONTACTS_COUNT = wp.constant(0)
CONTACTS_IMPULSE = wp.constant(1)
@wp.struct
class CellRanges:
    """What the broad phase keeps per cell of the grid [cells] (written for the occupied cells
    of the last build; a reader tests ``grid.count``): `piece` the smallest and largest
    fragment id among its particles, `body` the same for their body index, `home_min` /
    `home_max` the range of unwrapped coordinates of the copies of the wrapped cell they lie in
    (per axis), `mixed` 1 where its 27 cells may hold more than one fragment, `rest_min` /
    `rest_max` [m] the bounding box of its particles' rest positions and `radius_min` [m] their
    smallest collision radius (`rest_near`)."""

    piece: wp.array(dtype=wp.vec2i)
    body: wp.array(dtype=wp.vec2i)
    home_min: wp.array(dtype=wp.vec3i)
    home_max: wp.array(dtype=wp.vec3i)
    mixed: wp.array(dtype=int)
    rest_min: wp.array(dtype=wp.vec3)
    rest_max: wp.array(dtype=wp.vec3)
    radius_min: wp.array(dtype=float)


@wp.struct
class ContactClusters:
    """Rigid-body data of the clusters with a member in contact [C] (`cluster_contact_load`):
    `load` K_c (the share-weighted contact count of their members), `com` [m] the centre of
    their effective masses, `inv_inertia` [1/(kg m^2)] the inverse inertia tensor about it,
    `lever` [m] the count-weighted centroid of their contacts minus the centre."""

    load: wp.array(dtype=float)
    com: wp.array(dtype=wp.vec3)
    inv_inertia: wp.array(dtype=wp.mat33)
    lever: wp.array(dtype=wp.vec3)


@wp.struct
class ClusterResponse:
    """The rigid response of the clusters with a member in contact [C]
    (`cluster_contact_impulses`): velocity change `dv` [m/s], angular velocity change `dw`
    [rad/s], displacement `dx` [m] and turn `dtheta` [rad]."""

    dv: wp.array(dtype=wp.vec3)
    dw: wp.array(dtype=wp.vec3)
    dx: wp.array(dtype=wp.vec3)
    dtheta: wp.array(dtype=wp.vec3)


@wp.func
def cell_counts(grid: ParticleGrid, key: int, home: wp.vec3i, cells: CellRanges):
    """Whether the cell `key`, looked at as its copy with unwrapped coordinates `home`, may
    hold particles there: occupied, and `home` within the range of its particles' copies
    (exact for one or two copies per axis)."""
    if grid.count[key] == 0:
        return False
    lo = cells.home_min[key]
    hi = cells.home_max[key]
    return (home[0] >= lo[0] and home[0] <= hi[0] and home[1] >= lo[1] and home[1] <= hi[1]
            and home[2] >= lo[2] and home[2] <= hi[2])


#: Pieces of one body closer than this many contact distances at rest are clones of one
#: particle (or nearly): they never touch.
CLONE_GAP = wp.constant(0.25)


#: Speed classes above the slow one (`speed_level`): class k reaches 2**k times farther.
SPEED_LEVELS = wp.constant(5)
#: A pair rests one particle on the other when its normal is within 60 degrees of up.
SUPPORT_SLOPE = wp.constant(0.5)


@wp.func
def supported_at(stamp: float, now: float, memory: float):
    """Whether a piece last found supported at time `stamp` [s] counts as supported at `now`:
    for `memory` [s] after (a resting piece that bounces for a moment keeps its support)."""
    return stamp <= now and now - stamp <= memory


@wp.func
def on_plane(xp: wp.vec3, radius: float, time: float, planes: PlaneTable):
    """1 if a live plane lies within `radius` [m] below the particle at `xp` [m], else 0."""
    for k in range(planes.count):
        if time >= planes.start[k] and time <= planes.end[k]:
            n = planes.normal[k]
            gap = wp.dot(n, xp) - (planes.offset[k] + wp.dot(n, planes.velocity[k]) * (time - planes.start[k]))
            if gap < radius:
                return 1
    return 0


@wp.kernel
def cell_pieces(
    used: wp.array(dtype=int),
    grid: ParticleGrid,
    particle_fragment: wp.array(dtype=int),
    particle_body: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    particle_radius: wp.array(dtype=float),
    several_bodies: int,
    # outputs
    cells: CellRanges,
):
    """`CellRanges` of every occupied cell: the smallest and largest fragment id and body index
    among its particles, the bounding box of their rest positions and their smallest collision
    radius (the contact passes skip, at once, a cell of their own fragment whose particles all
    lie too near at rest to touch: `rest_near`, most of the cells a particle along a crack
    walks); with `several_bodies` (the broad phase of one body reads neither) also the range
    of the unwrapped coordinates of the copies of the wrapped cell they lie in (`home_min`,
    `home_max`, per axis: the broad phase skips a cell looked at as a copy outside that range,
    so pieces a grid period apart do not count as near) and `mixed` 1 for a cell of several
    fragments, else 0 (`compare_neighbour_cells` completes it). Cells left empty by the last
    build keep stale values: readers test ``grid.count``. One thread per occupied cell
    (``grid.occupied``)."""
    c = wp.tid()
    if c >= used[0]:
        return
    key = grid.occupied[c]
    k = grid.start[key]
    home = wp.vec3i(0)
    # (every particle inside the grid's box, the common case: all of a cell's in one copy)
    wraps = False
    if several_bodies != 0:
        home = cell_of(grid, grid.positions[k])
        first = cell_of(grid, grid.bounds[0])
        last = cell_of(grid, grid.bounds[1])
        n = grid.shape[0]
        wraps = (first[0] < 0 or first[1] < 0 or first[2] < 0 or last[0] >= n[0] or last[1] >= n[1]
                 or last[2] >= n[2])
    p = grid.particles[k]
    home_lo = home
    home_hi = home
    lo = particle_fragment[p]
    hi = lo
    blo = particle_body[p]
    bhi = blo
    rest_lo = rest_positions[p]
    rest_hi = rest_lo
    radius = particle_radius[p]
    end = k + grid.count[key]
    s = k + 1
    while s < end:
        p = grid.particles[s]
        f = particle_fragment[p]
        lo = wp.min(lo, f)
        hi = wp.max(hi, f)
        rest = rest_positions[p]
        rest_lo = wp.min(rest_lo, rest)
        rest_hi = wp.max(rest_hi, rest)
        radius = wp.min(radius, particle_radius[p])
        bd = particle_body[p]
        blo = wp.min(blo, bd)
        bhi = wp.max(bhi, bd)
        if wraps:
            at = cell_of(grid, grid.positions[s])
            home_lo = wp.vec3i(wp.min(home_lo[0], at[0]), wp.min(home_lo[1], at[1]), wp.min(home_lo[2], at[2]))
            home_hi = wp.vec3i(wp.max(home_hi[0], at[0]), wp.max(home_hi[1], at[1]), wp.max(home_hi[2], at[2]))
        s += 1
    cells.piece[key] = wp.vec2i(lo, hi)
    cells.body[key] = wp.vec2i(blo, bhi)
    cells.rest_min[key] = rest_lo
    cells.rest_max[key] = rest_hi
    cells.radius_min[key] = radius
    if several_bodies == 0:
        return
    cells.home_min[key] = home_lo
    cells.home_max[key] = home_hi
    several = int(0)
    if lo < hi:
        several = 1
    cells.mixed[key] = several


#: Fragments (slots of fragment ids) beyond which `fragment_regions` keeps every particle: its
#: pairs of boxes cost their square.
FRAGMENT_REGION_LIMIT = wp.constant(64)


@wp.struct
class FragmentBoxes:
    """The bounding boxes of the fragments of the live particles (`fragment_boxes`), per slot
    (`particle_grid.group_slot` of the fragment id; [slots], the particle capacity): `lower`,
    `upper` [m] the box of its particles' positions, `first`, `last` the smallest and largest
    fragment id among them (two fragments may share a slot), `count` its particles; `used`
    [slots] the slots touched, in the order first touched (``used_count[0]`` of them)."""

    lower: wp.array(dtype=wp.vec3)
    upper: wp.array(dtype=wp.vec3)
    first: wp.array(dtype=int)
    last: wp.array(dtype=int)
    count: wp.array(dtype=int)
    used: wp.array(dtype=int)
    used_count: wp.array(dtype=int)


#: An empty box's corner, and the corner of a box that holds everything [m].
FAR = wp.constant(1.0e30)


@wp.kernel
def clear_fragment_boxes(boxes: FragmentBoxes):
    """Empty the boxes of the slots the last accumulation used (the caller then zeroes
    ``used_count``; fresh boxes are empty). One thread per used slot."""
    t = wp.tid()
    if t >= boxes.used_count[0]:
        return
    s = boxes.used[t]
    boxes.lower[s] = wp.vec3(FAR)
    boxes.upper[s] = wp.vec3(-FAR)
    boxes.first[s] = 2147483647
    boxes.last[s] = -2147483647
    boxes.count[s] = 0


@wp.kernel
def fragment_boxes(active: wp.array(dtype=int), x: wp.array(dtype=wp.vec3), particle_fragment: wp.array(dtype=int),
                   boxes: FragmentBoxes):
    """Every live particle into the box and id range of its fragment's slot (atomic minima and
    maxima, exact in any order); the first particle of a slot appends it to ``boxes.used``.
    (CUDA; the CPU runs `fragment_runs` and `merge_fragment_runs`, which split.)"""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    f = particle_fragment[p]
    s = group_slot(f, boxes.count.shape[0])
    xp = x[p]
    wp.atomic_min(boxes.lower, s, xp)
    wp.atomic_max(boxes.upper, s, xp)
    wp.atomic_min(boxes.first, s, f)
    wp.atomic_max(boxes.last, s, f)
    if wp.atomic_add(boxes.count, s, 1) == 0:
        boxes.used[wp.atomic_add(boxes.used_count, 0, 1)] = s


#: Particles per chunk of `fragment_runs` (the CPU's fragment boxes).
BOX_CHUNK = wp.constant(256)


@wp.struct
class FragmentRuns:
    """The CPU's fragment boxes in two passes (`fragment_runs`, `merge_fragment_runs`): runs of
    consecutive particles (in id order, within a chunk of `BOX_CHUNK`) of one fragment slot,
    stored from row ``chunk * BOX_CHUNK`` of the arrays [particle capacity]: the run's `slot`,
    the box [`lower`, `upper`] [m] of its positions, its smallest and largest fragment id
    (`first`, `last`) and its particles (`count`); `runs` [chunks] the runs of each chunk."""

    slot: wp.array(dtype=int)
    lower: wp.array(dtype=wp.vec3)
    upper: wp.array(dtype=wp.vec3)
    first: wp.array(dtype=int)
    last: wp.array(dtype=int)
    count: wp.array(dtype=int)
    runs: wp.array(dtype=int)


@wp.func
def store_run(runs: FragmentRuns, k: int, s: int, lo: wp.vec3, hi: wp.vec3, first: int, last: int, count: int):
    runs.slot[k] = s
    runs.lower[k] = lo
    runs.upper[k] = hi
    runs.first[k] = first
    runs.last[k] = last
    runs.count[k] = count


@wp.kernel
def fragment_runs(active: wp.array(dtype=int), x: wp.array(dtype=wp.vec3), particle_fragment: wp.array(dtype=int),
                  slots: int, runs: FragmentRuns):
    """CPU fragment boxes, first pass (split over the host threads), one row per chunk of
    `BOX_CHUNK` live particles: the chunk's runs of one slot (`FragmentRuns`; `slots`: the
    slots of the boxes). A run's box and ids are those of its particles taken in id order with
    the same minima and maxima as `fragment_boxes` (which keep the first of equal values), so
    merging the runs in order gives its boxes bit for bit."""
    chunk = wp.tid()
    n = active[PARTICLES]
    if chunk >= (n + BOX_CHUNK - 1) // BOX_CHUNK:
        return
    start = chunk * BOX_CHUNK
    k = start
    s = int(-1)
    lo = wp.vec3(FAR)
    hi = wp.vec3(-FAR)
    first = int(0)
    last = int(0)
    count = int(0)
    for p in range(start, wp.min(n, start + BOX_CHUNK)):
        f = particle_fragment[p]
        sp = group_slot(f, slots)
        xp = x[p]
        if sp != s:
            if count > 0:
                store_run(runs, k, s, lo, hi, first, last, count)
                k += 1
            s = sp
            lo = xp
            hi = xp
            first = f
            last = f
            count = 1
        else:
            lo = wp.min(lo, xp)
            hi = wp.max(hi, xp)
            first = wp.min(first, f)
            last = wp.max(last, f)
            count += 1
    if count > 0:
        store_run(runs, k, s, lo, hi, first, last, count)
        k += 1
    runs.runs[chunk] = k - start


@wp.kernel
def merge_fragment_runs(active: wp.array(dtype=int), runs: FragmentRuns, boxes: FragmentBoxes):
    """CPU fragment boxes, second pass (one thread): every chunk's runs, in chunk order, into
    the boxes, as `fragment_boxes` takes the particles (the first run of a slot appends it to
    ``boxes.used``): the same boxes, ids, counts and order of ``boxes.used``."""
    chunks = (active[PARTICLES] + BOX_CHUNK - 1) // BOX_CHUNK
    for chunk in range(chunks):
        start = chunk * BOX_CHUNK
        for k in range(start, start + runs.runs[chunk]):
            s = runs.slot[k]
            boxes.lower[s] = wp.min(boxes.lower[s], runs.lower[k])
            boxes.upper[s] = wp.max(boxes.upper[s], runs.upper[k])
            boxes.first[s] = wp.min(boxes.first[s], runs.first[k])
            boxes.last[s] = wp.max(boxes.last[s], runs.last[k])
            if boxes.count[s] == 0:
                boxes.used[boxes.used_count[0]] = s
                boxes.used_count[0] = boxes.used_count[0] + 1
            boxes.count[s] = boxes.count[s] + runs.count[k]


@wp.kernel
def fragment_regions(boxes: FragmentBoxes, reach: float,
                     # outputs
                     keep_lower: wp.array(dtype=wp.vec3), keep_upper: wp.array(dtype=wp.vec3)):
    """For every used slot s, the box [`keep_lower[s]`, `keep_upper[s]`] [m] that holds each of
    its particles within `reach` [m] of another fragment: the bounding box of the parts of its
    box within `reach` of another slot's box (empty where none is). A particle outside it is
    farther than `reach` from every particle of another fragment (it lies in its own box), so a
    pair of pieces closer than `reach` has both its particles inside. The whole space for a
    slot of two fragments, and for every slot beyond `FRAGMENT_REGION_LIMIT` slots. One thread
    per used slot (a loop over the others)."""
    t = wp.tid()
    if t >= boxes.used_count[0]:
        return
    s = boxes.used[t]
    n = boxes.used_count[0]
    if n > FRAGMENT_REGION_LIMIT or boxes.first[s] != boxes.last[s]:
        keep_lower[s] = wp.vec3(-FAR)
        keep_upper[s] = wp.vec3(FAR)
        return
    own_lo = boxes.lower[s]
    own_hi = boxes.upper[s]
    lo = wp.vec3(FAR)
    hi = wp.vec3(-FAR)
    for u in range(n):
        other = boxes.used[u]
        if other == s:
            continue
        a = wp.max(own_lo, boxes.lower[other] - wp.vec3(reach))
        b = wp.min(own_hi, boxes.upper[other] + wp.vec3(reach))
        if a[0] <= b[0] and a[1] <= b[1] and a[2] <= b[2]:
            lo = wp.min(lo, a)
            hi = wp.max(hi, b)
    keep_lower[s] = lo
    keep_upper[s] = hi


@wp.func
def rest_near(cells: CellRanges, key: int, rest: wp.vec3, ri: float, self_gap: float):
    """Whether the rest box of the occupied cell `key` (`cell_pieces`) lies wholly within
    ``self_gap (ri + radius_min)`` of `rest` [m]: then a particle with that rest position and
    collision radius `ri` [m] can touch no particle of its own fragment there (a pair of one
    fragment collides only at least `self_gap` contact distances apart at rest). Exact: every
    pair it rules out the pair rules would skip."""
    a = cells.rest_min[key] - rest
    b = cells.rest_max[key] - rest
    far = wp.vec3(wp.max(wp.abs(a[0]), wp.abs(b[0])), wp.max(wp.abs(a[1]), wp.abs(b[1])),
                  wp.max(wp.abs(a[2]), wp.abs(b[2])))
    gap = self_gap * (ri + cells.radius_min[key])
    return wp.dot(far, far) < gap * gap


@wp.kernel
def mean_velocity(
    active: wp.array(dtype=int),
    v: wp.array(dtype=wp.vec3),
    # output
    velocity: wp.array(dtype=wp.vec3),
):
    """The mean particle velocity u [m/s] into ``velocity[0]``, the frame the speeds of the
    speculative reach are measured in (``|v_i - v_j| <= |v_i - u| + |v_j - u|``: small for
    pieces that move together). One block, its lanes strided over the particles (on the CPU
    one lane walks them all; it must stay on one thread)."""
    i, lane = wp.tid()
    count = active[PARTICLES]
    total = wp.vec3(0.0)
    p = lane
    while p < count:
        total += v[p]
        p += wp.block_dim()
    total = block_sum(total)
    if lane == 0:
        velocity[0] = total / float(wp.max(count, 1))


@wp.struct
class SpeedClasses:
    """What the broad phase's speed classes read: the step row (the substep length h), the gap
    (`collisions.SLOW_GAP`, in contact distances per two substeps) below which a particle is
    slow, the largest particle radius [m] and the speculative margin [m]."""

    step: wp.array(dtype=StepRow)
    slow_gap: float
    max_radius: float
    margin: float


@wp.func
def slow_speed(classes: SpeedClasses):
    """The speed [m/s] up to which a particle is in class 0: the slow gap over two substeps."""
    return classes.slow_gap * 2.0 * classes.max_radius / (2.0 * classes.step[0][SUB_H])


@wp.func
def speed_level(speed: float, classes: SpeedClasses):
    """Speed class of a particle moving at `speed` [m/s] relative to the mean velocity: 0 up
    to `slow_speed` [m/s], else the smallest k <= `SPEED_LEVELS` with speed <= slow * 2**k."""
    k = int(0)
    bound = slow_speed(classes)
    while speed > bound and k < SPEED_LEVELS:
        k += 1
        bound *= 2.0
    return k


@wp.func
def speculative_reach(level: int, classes: SpeedClasses):
    """How much farther [m] than the contact distance a particle of speed class `level` looks
    for contacts: twice what its class's bound speed closes in a substep h [s] (a pair closes
    at most at the sum of its two speeds, at most twice the faster one's), at most the margin;
    nothing for class -1 (no other body in reach: pieces of one body only touch)."""
    if level < 0:
        return 0.0
    bound = slow_speed(classes)
    for _k in range(level):
        bound *= 2.0
    return wp.min(2.0 * classes.step[0][SUB_H] * bound, classes.margin)


@wp.func
def cell_gap2(grid: ParticleGrid, x: wp.vec3, ca: int, cb: int, cc: int):
    """Squared distance [m^2] from x to the cell with unwrapped coordinates (ca, cb, cc)."""
    w = 1.0 / grid.inv_width
    x = x - grid.lower[0]
    dx = wp.max(wp.max(float(ca) * w - x[0], x[0] - float(ca + 1) * w), 0.0)
    dy = wp.max(wp.max(float(cb) * w - x[1], x[1] - float(cb + 1) * w), 0.0)
    dz = wp.max(wp.max(float(cc) * w - x[2], x[2] - float(cc + 1) * w), 0.0)
    return dx * dx + dy * dy + dz * dz


@wp.func
def axis_gap2(u: float, c: int):
    """Squared distance [cells^2] along one axis from the coordinate `u` [cells] to the cell
    `c` (the interval [c, c + 1])."""
    e = wp.max(wp.max(float(c) - u, u - float(c + 1)), 0.0)
    return e * e


@wp.func
def box_cell(grid: ParticleGrid, lo: wp.vec3i, span: wp.vec3i, t: int):
    """Cell t (x-major) of the box of ``span`` cells a side from the cell `lo` (unwrapped
    coordinates): (its key, its unwrapped coordinates). The broad-phase walks loop t over
    ``span[0] span[1] span[2]`` cells."""
    a = t / (span[1] * span[2])
    b = (t / span[2]) % span[1]
    home = wp.vec3i(lo[0] + a, lo[1] + b, lo[2] + t % span[2])
    return cell_key(grid, home), home


@wp.func
def body_in_reach(grid: ParticleGrid, xi: wp.vec3, bi: int, r: float, cells: CellRanges):
    """The broad phase's walk between bodies: whether a cell within `r` [m] of a particle at
    xi [m] of body bi holds another body, reading only cell ranges; stops at the first."""
    lo = cell_of(grid, xi - wp.vec3(r))
    span = cell_of(grid, xi + wp.vec3(r)) - lo + wp.vec3i(1, 1, 1)
    prune = span[0] > 3 or span[1] > 3 or span[2] > 3
    for t in range(span[0] * span[1] * span[2]):
        key, home = box_cell(grid, lo, span, t)
        if cell_counts(grid, key, home, cells):
            cb = cells.body[key]
            if cb[0] != bi or cb[1] != bi:
                # (a box of at most 3 cells a side: every cell counts)
                if not prune or cell_gap2(grid, xi, home[0], home[1], home[2]) < r * r:
                    return True
    return False


@wp.func
def pieces_touch(dist2: float, ri: float, rj: float, rest_i: wp.vec3, rest_j: wp.vec3, piece_scale: float):
    """The pair rule of two particles of different fragments of one body (`collide_particles`),
    `dist2` [m^2] apart, of collision radii ri, rj [m] and rest positions rest_i, rest_j [m]:
    closer than ``min(piece_scale (ri + rj), |rest_i - rest_j|)``, and not clones (closer
    than ``CLONE_GAP (ri + rj)`` at rest: made by a split, they never touch). Symmetric."""
    dmin = ri + rj
    rest_dist = wp.length(rest_i - rest_j)
    if rest_dist < CLONE_GAP * dmin:
        return False
    dmin = wp.min(piece_scale * dmin, rest_dist)
    return dist2 < dmin * dmin


@wp.func
def touching_partner(grid: ParticleGrid, k: int, xi: wp.vec3, fi: int, ri: float, rest_i: wp.vec3, bound2: float,
                     particle_radius: wp.array(dtype=float), particle_fragment: wp.array(dtype=int),
                     rest_positions: wp.array(dtype=wp.vec3), piece_scale: float):
    """The particle in grid slot k if it is of another fragment than fi and touches the
    particle at xi [m] (radius ri [m], rest position rest_i [m]) by `pieces_touch`, else -1;
    `bound2` [m^2]: the rule's bound for any partner radius, tested first on the slot's
    position alone (the particle's id is read only within it)."""
    d = xi - grid.positions[k]
    dist2 = wp.dot(d, d)
    if dist2 >= bound2:
        return -1
    j = grid.particles[k]
    if particle_fragment[j] == fi:
        return -1
    if pieces_touch(dist2, ri, particle_radius[j], rest_i, rest_positions[j], piece_scale):
        return j
    return -1


@wp.func
def touches_another_piece(
    grid: ParticleGrid,
    xi: wp.vec3,
    fi: int,
    ri: float,
    rest_i: wp.vec3,
    reach: float,
    particle_radius: wp.array(dtype=float),
    particle_fragment: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    piece_scale: float,
    cells: CellRanges,
):
    """Whether a particle at xi [m] of fragment fi (collision radius ri [m], rest position
    rest_i [m]) touches a particle of another fragment of its body by the pair rules of
    `collide_particles` (closer than ``min(piece_scale (r_i + r_j), |rest_i - rest_j|)``,
    not a clone). `reach` [m]: ``piece_scale (r_i + max_radius)``, less than a cell, so at
    most 2 cells a side are looked at; a cell of fragment fi alone is skipped without reading
    its particles, and the walk stops at the first partner. The rule is symmetric: its
    partner finds it."""
    lo = cell_of(grid, xi - wp.vec3(reach))
    span = cell_of(grid, xi + wp.vec3(reach)) - lo + wp.vec3i(1, 1, 1)
    reach2 = reach * reach
    for t in range(span[0] * span[1] * span[2]):
        key, home = box_cell(grid, lo, span, t)
        if cell_counts(grid, key, home, cells):
            cp = cells.piece[key]
            if cp[0] != fi or cp[1] != fi:
                for k in range(grid.start[key], grid.start[key] + grid.count[key]):
                    if touching_partner(grid, k, xi, fi, ri, rest_i, reach2, particle_radius, particle_fragment,
                                        rest_positions, piece_scale) >= 0:
                        return True  # (never the particle itself: it is of fragment fi)
    return False


@wp.func
def flag_touching_pairs(
    grid: ParticleGrid,
    a_first: int,
    a_end: int,
    b_start: int,
    b_end: int,
    same: int,
    particle_radius: wp.array(dtype=float),
    particle_fragment: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    max_radius: float,
    piece_scale: float,
    # outputs
    particle_near: wp.array(dtype=int),
    particle_reach: wp.array(dtype=float),
):
    """Flag both particles of every pair of pieces that touch (`pieces_touch`) between the grid
    slots [a_first, a_end) and [b_start, b_end) (`same` 1: the slots of one cell, each pair
    once); the first test, on the distance alone, is the rule's bound for any partner radius
    (``piece_scale (r_i + max_radius)``). 1 if it flagged any."""
    found = int(0)
    s = a_first
    while s < a_end:
        xi = grid.positions[s]
        i = grid.particles[s]
        ri = particle_radius[i]
        bound = piece_scale * (ri + max_radius)
        bound2 = bound * bound
        fi = particle_fragment[i]
        rest_i = rest_positions[i]
        k = b_start
        if same != 0:
            k = s + 1
        while k < b_end:
            j = touching_partner(grid, k, xi, fi, ri, rest_i, bound2, particle_radius, particle_fragment,
                                 rest_positions, piece_scale)
            k += 1
            if j >= 0:
                particle_near[i] = 1
                particle_reach[i] = ri + max_radius
                particle_near[j] = 1
                particle_reach[j] = particle_radius[j] + max_radius
                found = 1
        s += 1
    return found


#: `compare_neighbour_cells` modes: mark the mixed cells (a scene of several bodies), or flag the
#: particles of the pairs of pieces that touch (a scene of one body).
CELLS_MIXED = wp.constant(0)
CELLS_PIECE_PAIRS = wp.constant(1)


@wp.kernel
def compare_neighbour_cells(
    used: wp.array(dtype=int),
    grid: ParticleGrid,
    particle_radius: wp.array(dtype=float),
    particle_fragment: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    max_radius: float,
    piece_scale: float,
    mode: int,
    per_slot: int,
    # in and out, outputs
    cells: CellRanges,
    particle_near: wp.array(dtype=int),
    particle_reach: wp.array(dtype=float),
    near_any: wp.array(dtype=int),
):
    """Every occupied cell against itself and its 13 forward neighbours (those after it in
    x-major order: every pair of neighbouring cells is one cell and one of its forward
    neighbours), by their fragment ranges (`cell_pieces`; bodies are fragments too). A
    neighbour counts whichever copy of a wrapped cell it is (a grid that wraps compares more
    cells than it needs: a little more work, the same result). Writes only 1s (and the reach
    of flagged particles) to other rows.

    `CELLS_MIXED` (a scene of several bodies; one thread per occupied cell, ``grid.occupied``):
    1 in ``cells.mixed`` for every occupied cell whose 27 cells may hold more than one
    fragment: a slow particle, whose reach stays within one cell width, in a cell left 0
    cannot touch another piece (`flag_contact_particles`).
    `cell_pieces` wrote 1 for the cells of several fragments and 0 for the others; here both
    cells of a neighbouring pair of different ranges are marked.

    `CELLS_PIECE_PAIRS` (a scene of one body: pieces only touch, no speed classes, no marks):
    the broad phase itself, 1 in `particle_near` for the particles that touch another
    fragment by the pair rule (`pieces_touch`), so the contact pass runs for the particles of
    piece contacts only, not for every particle along a crack, with search reach
    ``r_i + max_radius`` [m] (`particle_reach`: a flagged particle's contacts with its own
    fragment are found too), `near_any` 1 if any (the caller zeroes `particle_near`). A pair
    touches closer than a cell width (the contact distance), so it lies in one cell or in
    two neighbouring ones: a cell tests the pairs within itself where it holds several
    fragments, and those with each neighbour unless both hold one and the same fragment, so
    the particle pairs read are those across the cracks (`flag_touching_pairs`; wrapped
    copies only add candidates, which the distance rejects). `per_slot` 1 (this mode on a
    GPU): one thread per grid slot (a particle, `grid_slots`), its pairs with the later slots
    of its cell and with the slots of the forward neighbours, so the pair tests of a crowded
    cell run side by side; 0: one thread per occupied cell, which decides each neighbour once
    for all its particles (the CPU's rows run one after another). Both flag the same."""
    t = wp.tid()
    items = wp.where(per_slot != 0, grid_slots(grid), used[0])
    if t >= items:
        return
    key = int(0)
    if per_slot != 0:
        key = grid.keys[grid.particles[t]]
    else:
        key = grid.occupied[t]
    n = grid.shape[0]
    own = cells.piece[key]
    several = own[0] != own[1]
    first = grid.start[key]
    end = first + grid.count[key]
    a_first = first  # (the slots whose pairs this thread tests: the cell's, or one particle's)
    a_end = end
    if per_slot != 0:
        a_first = t
        a_end = t + 1
    found = int(0)
    if several and mode == CELLS_PIECE_PAIRS:
        found = flag_touching_pairs(grid, a_first, a_end, first, end, 1, particle_radius, particle_fragment,
                                    rest_positions, max_radius, piece_scale, particle_near, particle_reach)
    w2 = key % n[2]
    w1 = (key / n[2]) % n[1]
    w0 = key / (n[2] * n[1])
    for a in range(2):
        wa = wrap_step(grid, w0, a, 0)
        for b in range(3):
            if a == 0 and b == 0:
                continue  # (the row (0, -1, *) is behind)
            wb = w1
            if b == 0:
                wb = wrap_step(grid, w1, n[1] - 1, 1)
            elif b == 2:
                wb = wrap_step(grid, w1, 1, 1)
            wc = wrap_step(grid, w2, n[2] - 1, 2)
            row = cell_index(grid, wa, wb, 0)
            for c in range(3):
                if a == 0 and b == 1 and c < 2:
                    wc = wrap_step(grid, wc, 1, 2)
                    continue  # ((0, 0, +1) only in this row: (0, 0, -1) is behind)
                other = row + wc
                wc = wrap_step(grid, wc, 1, 2)
                there = cells.piece[other]
                differs = there[0] != own[0] or there[1] != own[1]
                if not differs and not (several and mode == CELLS_PIECE_PAIRS):
                    continue  # (one and the same fragment in both: no pair of pieces)
                count = grid.count[other]
                if count == 0:
                    continue
                if mode == CELLS_MIXED:
                    found = 1
                    cells.mixed[other] = 1
                else:
                    start = grid.start[other]
                    if flag_touching_pairs(grid, a_first, a_end, start, start + count, 0, particle_radius,
                                           particle_fragment, rest_positions, max_radius, piece_scale, particle_near,
                                           particle_reach) != 0:
                        found = 1
    if found != 0:
        if mode == CELLS_MIXED:
            cells.mixed[key] = 1
        else:
            near_any[0] = 1


@wp.kernel
def flag_contact_particles(
    active: wp.array(dtype=int),
    grid: ParticleGrid,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    particle_radius: wp.array(dtype=float),
    particle_fragment: wp.array(dtype=int),
    particle_body: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    cells: CellRanges,
    velocity: wp.array(dtype=wp.vec3),
    classes: SpeedClasses,
    piece_scale: float,
    # outputs
    broad_near: wp.array(dtype=int),
    broad_level: wp.array(dtype=int),
):
    """Broad phase between bodies (a scene of several; one body: `compare_neighbour_cells`): 1 in
    `broad_near` for particles with a cell of another body within their reach
    ``r_i + max_radius + speculative_reach`` [m] of their speed class (`body_in_reach`: cells
    only, not particles), or else touching another fragment of their body
    (`touches_another_piece`), else 0; `broad_level` the class the particle searches with (-1
    unless another body is near). A slow particle in a cell of one piece all around
    (`compare_neighbour_cells`) is done at once. `mark_fast_partners` adds the particles a faster one
    can reach, `merge_marks` writes who takes part."""
    i = wp.tid()
    if i >= active[PARTICLES]:
        return
    max_radius = classes.max_radius
    level = speed_level(wp.length(v[i] - velocity[0]), classes)
    if level <= 0 and cells.mixed[grid.keys[i]] == 0:
        broad_near[i] = 0  # slow, and one piece all around (`compare_neighbour_cells`)
        broad_level[i] = -1
        return
    ri = particle_radius[i]
    base = ri + max_radius
    near = int(0)
    if body_in_reach(grid, x[i], particle_body[i], base + speculative_reach(level, classes), cells):
        near = 1
    else:
        level = -1
        if touches_another_piece(grid, x[i], particle_fragment[i], ri, rest_positions[i], piece_scale * base,
                                 particle_radius, particle_fragment, rest_positions, piece_scale, cells):
            near = 1
    broad_near[i] = near
    broad_level[i] = level


@wp.kernel
def mark_fast_partners(
    active: wp.array(dtype=int),
    grid: ParticleGrid,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    particle_radius: wp.array(dtype=float),
    particle_fragment: wp.array(dtype=int),
    particle_body: wp.array(dtype=int),
    cells: CellRanges,
    broad_near: wp.array(dtype=int),
    broad_level: wp.array(dtype=int),
    classes: SpeedClasses,
    # output
    marks: wp.array2d(dtype=int),
):
    """Every flagged particle faster than `slow` with another body in reach marks, in row
    ``k - 1`` of `marks` [SPEED_LEVELS, N] (zeroed by the caller), the particles of other bodies
    within its reach (k its search class, `broad_level`): they may be its speculative contacts,
    so they must take part and look as far (`merge_marks`). Writes only 1s (any thread order
    gives the same marks)."""
    i = wp.tid()
    if i >= active[PARTICLES] or broad_near[i] == 0:
        return
    level = broad_level[i]
    if level <= 0:
        return
    max_radius = classes.max_radius
    xi = x[i]
    fi = particle_fragment[i]
    bi = particle_body[i]
    base = particle_radius[i] + max_radius
    r = base + speculative_reach(level, classes)
    lo = cell_of(grid, xi - wp.vec3(r))
    span = cell_of(grid, xi + wp.vec3(r)) - lo + wp.vec3i(1, 1, 1)
    for t in range(span[0] * span[1] * span[2]):
        key, home = box_cell(grid, lo, span, t)
        k = grid.start[key]
        end = k + grid.count[key]
        if end > k and ((cells.piece[key][0] == fi and cells.piece[key][1] == fi)
                        or cell_gap2(grid, xi, home[0], home[1], home[2]) >= r * r):
            end = k  # only its own fragment there, or out of reach
        while k < end:
            d = xi - grid.positions[k]
            dist2 = wp.dot(d, d)
            if dist2 < r * r:
                j = grid.particles[k]
                if particle_body[j] != bi:
                    marks[level - 1, j] = 1
            k += 1


@wp.kernel
def merge_marks(
    active: wp.array(dtype=int),
    particle_radius: wp.array(dtype=float),
    broad_near: wp.array(dtype=int),
    broad_level: wp.array(dtype=int),
    marks: wp.array2d(dtype=int),
    classes: SpeedClasses,
    # outputs
    particle_near: wp.array(dtype=int),
    particle_reach: wp.array(dtype=float),
    near_any: wp.array(dtype=int),
):
    """The particles that take part in contacts (flagged by the broad phase or marked by a
    faster one) and their search reach [m]: ``r_i + max_radius + speculative_reach`` of the
    highest search class among their own (if flagged) and their marks'. Every pair that can touch within
    the substep is then within the reach of both its particles."""
    i = wp.tid()
    if i >= active[PARTICLES]:
        return
    max_radius = classes.max_radius
    near = broad_near[i]
    level = int(-1)
    if near != 0:
        level = broad_level[i]
    for k in range(SPEED_LEVELS):
        if marks[k, i] != 0:
            near = 1
            level = wp.max(level, k + 1)
    particle_near[i] = near
    if near != 0:
        particle_reach[i] = particle_radius[i] + max_radius + speculative_reach(level, classes)
        near_any[0] = 1


@wp.func
def contact_weight_of(change: float, vn: float):
    """Weight of a contact in the mass splitting: the fraction of the approach speed -vn
    [m/s] its relative velocity change [m/s] removes, at most 1 (1 if not approaching)."""
    if vn >= 0.0:
        return 1.0
    return wp.min(change / (-vn), 1.0)


@wp.func
def pair_inverse_mass(n: wp.vec3, rotational: wp.mat33, linear: float):
    """A particle's effective inverse mass [1/kg] along the contact normal n (`contact_mass`)."""
    return linear + wp.max(wp.dot(n, rotational @ n), -0.5 * linear)


@wp.kernel
def collide_particles(
    active: wp.array(dtype=int),
    grid: ParticleGrid,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    rest_positions: wp.array(dtype=wp.vec3),
    particle_radius: wp.array(dtype=float),
    particle_mass: wp.array(dtype=float),
    particle_fragment: wp.array(dtype=int),
    particle_body: wp.array(dtype=int),
    particle_flags: wp.array(dtype=int),
    particle_near: wp.array(dtype=int),
    cells: CellRanges,
    inv_mass_eff: wp.array(dtype=wp.mat33),
    inv_mass_linear: wp.array(dtype=float),
    particle_reach: wp.array(dtype=float),
    fragment_support: wp.array(dtype=float),
    fragment_ground: wp.array(dtype=float),
    sim_time: wp.array(dtype=float),
    support_memory: float,
    rest_substeps: float,
    max_radius: float,
    self_gap: float,
    piece_scale: float,
    step: wp.array(dtype=StepRow),
    first: int,
    last_inv_h: wp.array(dtype=float),
    margin: float,
    max_push: float,
    separation: float,
    shift_rate: float,
    rest_depth: float,
    own_share: float,
    mode: int,
    # outputs
    contact_weight: wp.array(dtype=float),
    body_contact: wp.array(dtype=int),
    dv_out: wp.array(dtype=wp.vec3),
    dx_out: wp.array(dtype=wp.vec3),
    dv_own: wp.array(dtype=wp.vec3),
    dx_own: wp.array(dtype=wp.vec3),
    capped: wp.array(dtype=int),
    support_next: wp.array(dtype=float),
):
    """One Jacobi pass of particle contacts over the particles the broad phase flagged, each
    looking within its `particle_reach` [m] (the module docstring has the model). `mode`
    `CONTACTS_COUNT`: each particle's summed contact weight `contact_weight` (touching or
    speculative contacts, `contact_weight_of`); `CONTACTS_IMPULSE`: from the pair impulses with
    the effective inverse masses (`inv_mass_linear` [1/kg] and the rotational tensor
    `inv_mass_eff`, `contact_mass`) the velocity change dv_out [m/s] and position change
    dx_out [m] (moving the clusters, no velocity) to be applied through its clusters, and the
    change the particle keeps from contacts with pieces of its body, dv_own [m/s] and dx_own
    [m]; `capped[0]` set to 1 where an overlap beyond `max_push` contact distances was
    limited; `support_next` stamped with the time for the fragments that rest on a supported
    piece; a resting particle's vertical overlap with a supported piece beyond `rest_depth`
    contact distances added to `dx_own` (its own position, no velocity). Both passes find the same pairs from the same inputs.

    One block per particle (`CONTACT_LANES` lanes on CUDA): the lanes share the grid cells
    around it and their sums are reduced block-wide (a thread walking all the cells alone
    leaves the GPU waiting on memory); on the CPU one lane walks them in order.

    From the step row: h, friction, restitution, the velocity length of the substep
    (`step_row.substep_inv_h_vel`; `first`: the step's first substep), gravity: `up` (against it) and
    the resting speed ``rest_substeps g h`` (an approach slower than what gravity adds in that
    many substeps rests)."""
    i, lane = wp.tid()
    if i >= active[PARTICLES]:
        return
    if particle_near[i] == 0:
        return
    row = step[0]
    h = row[SUB_H]
    friction = row[FRICTION]
    restitution = row[RESTITUTION]
    inv_h_vel = substep_inv_h_vel(row, first, last_inv_h)
    gravity = row_gravity(row)
    g = wp.length(gravity)
    up = wp.vec3(0.0)
    if g > 0.0:
        up = -gravity / g
    rest_speed = rest_substeps * g * h
    if mode == CONTACTS_IMPULSE and body_contact[i] == 0:
        return  # (no contact with another body: the counting pass did the pieces)
    xi = x[i]
    if (particle_flags[i] & 1) != 0:  # kinematic: its partners see it, it does not move
        if lane == 0:
            contact_weight[i] = 0.0
            body_contact[i] = 0
            dv_out[i] = wp.vec3(0.0)
            dx_out[i] = wp.vec3(0.0)
            dv_own[i] = wp.vec3(0.0)
            dx_own[i] = wp.vec3(0.0)
        return
    vi = v[i]
    ri = particle_radius[i]
    mi = particle_mass[i]
    fi = particle_fragment[i]
    bi = particle_body[i]
    rsi = rest_positions[i]
    wi = inv_mass_eff[i]
    li = inv_mass_linear[i]
    nsupport = fragment_support.shape[0]
    now = sim_time[0] + h
    rests = int(0)
    dv = wp.vec3(0.0)
    dx = wp.vec3(0.0)
    own = wp.vec3(0.0)
    own_dx = wp.vec3(0.0)
    weight = float(0.0)
    bodies_touched = int(0)
    lift = float(0.0)
    r = particle_reach[i]
    reach2 = r * r
    lo = cell_of(grid, xi - wp.vec3(r))
    hi = cell_of(grid, xi + wp.vec3(r))
    # the pair rules of one body reach less far: the cells within reach of pairs of one
    # fragment and of other fragments (with a thousandth of a cell of slack against round-off)
    self_reach = ri + max_radius
    piece_reach = piece_scale * self_reach
    self_cells2 = (self_reach * grid.inv_width + 1.0e-3) * (self_reach * grid.inv_width + 1.0e-3)
    piece_cells2 = (piece_reach * grid.inv_width + 1.0e-3) * (piece_reach * grid.inv_width + 1.0e-3)
    ny = hi[1] - lo[1] + 1
    nz = hi[2] - lo[2] + 1
    box_cells = (hi[0] - lo[0] + 1) * ny * nz
    # (with at most 3 cells a side every cell of the box has points in reach: no test)
    prune = hi[0] - lo[0] > 2 or ny > 3 or nz > 3
    # xi in cells from the box's corner, and (at most 3 cells a side) the squared distances to
    # the box's cells per axis [cells^2], which cost more computed per cell than the cell's loads
    du = (xi - grid.lower[0]) * grid.inv_width - wp.vec3(float(lo[0]), float(lo[1]), float(lo[2]))
    gap_x = wp.vec3(axis_gap2(du[0], 0), axis_gap2(du[0], 1), axis_gap2(du[0], 2))
    gap_y = wp.vec3(axis_gap2(du[1], 0), axis_gap2(du[1], 1), axis_gap2(du[1], 2))
    gap_z = wp.vec3(axis_gap2(du[2], 0), axis_gap2(du[2], 1), axis_gap2(du[2], 2))
    # cell t of the box in x-major order, as box coordinates (a, b, c) advanced by the lane
    # stride with carries: no integer division or modulo inside the loop (on one CPU lane they
    # cost more than the distance tests)
    stride = wp.block_dim()
    sa, sb, sc = stride / (ny * nz), (stride / nz) % ny, stride % nz
    a, b, c = lane / (ny * nz), (lane / nz) % ny, lane % nz
    w0, w1, w2 = wrap(grid, lo[0], 0), wrap(grid, lo[1], 1), wrap(grid, lo[2], 2)
    t = lane
    while t < box_cells:
        key = cell_index(grid, wrap_step(grid, w0, a, 0), wrap_step(grid, w1, b, 1), wrap_step(grid, w2, c, 2))
        ca, cb, cc = a, b, c
        t += stride
        c += sc
        if c >= nz:
            c -= nz
            b += 1
        b += sb
        if b >= ny:
            b -= ny
            a += 1
        a += sa
        k = grid.start[key]
        end = k + grid.count[key]
        cell_reach2 = reach2
        if end > k:
            cbody = cells.body[key]
            if cbody[0] == bi and cbody[1] == bi:
                # a cell of its own body alone holds only pairs of the pair rules of one body,
                # looked for as far as they reach: other fragments within `piece_reach`, its
                # own fragment within `self_reach` where not all too near at rest (`rest_near`:
                # most of the cells a particle along a crack walks hold nothing it can touch)
                cell_r = float(0.0)
                gap2 = float(0.0)  # (from xi to the cell [cells^2])
                if prune:
                    gap2 = axis_gap2(du[0], ca) + axis_gap2(du[1], cb) + axis_gap2(du[2], cc)
                else:
                    gap2 = gap_x[ca] + gap_y[cb] + gap_z[cc]
                if gap2 < self_cells2:
                    piece = cells.piece[key]
                    near_piece = gap2 < piece_cells2
                    if piece[0] > fi or piece[1] < fi:  # (its own fragment is not there)
                        if near_piece:
                            cell_r = piece_reach
                    elif not rest_near(cells, key, rsi, ri, self_gap):
                        cell_r = self_reach
                    elif near_piece and (piece[0] != fi or piece[1] != fi):
                        cell_r = piece_reach
                if cell_r <= 0.0:
                    end = k
                else:
                    cell_r = wp.min(cell_r, r)
                    cell_reach2 = cell_r * cell_r
            elif prune and cell_gap2(grid, xi, lo[0] + ca, lo[1] + cb, lo[2] + cc) >= reach2:
                end = k  # the cell lies out of reach (a corner of a box of 4 or more cells a side)
        while k < end:  # (a while loop: cheaper than range() with run-time bounds)
            d = xi - grid.positions[k]  # (the cell's positions are contiguous: the build copied them)
            k += 1
            dist2 = wp.dot(d, d)
            if dist2 >= cell_reach2:  # out of reach (most candidates): nothing else to load
                continue
            j = grid.particles[k - 1]
            if j == i or particle_near[j] == 0 or dist2 < 1.0e-24:
                continue
            dmin = ri + particle_radius[j]
            fj = particle_fragment[j]
            same_body = particle_body[j] == bi
            if same_body:
                if dist2 >= dmin * dmin:
                    continue  # (pieces of one body touch at most at the contact distance)
                if fj == fi:
                    rd = rsi - rest_positions[j]
                    if wp.dot(rd, rd) < (self_gap * dmin) * (self_gap * dmin):
                        continue
                else:
                    # pieces of one body touch at `piece_scale` of the contact distance and
                    # never closer than their rest distance (a crack opens freely and closes
                    # back to where it was); clones made by a split, whose rest distance is a
                    # fraction of the contact distance, never touch
                    rest_dist = wp.length(rsi - rest_positions[j])
                    if rest_dist < CLONE_GAP * dmin:
                        continue
                    dmin = wp.min(piece_scale * dmin, rest_dist)
                if dist2 >= dmin * dmin:
                    continue
                if mode == CONTACTS_IMPULSE:
                    continue  # (done in the counting pass)
                # pieces of one body: as position-based dynamics, mostly the particles (shape
                # matching spreads it): the overlap pushed out in the ratio of the masses and
                # turned into velocity, at least the approach removed, `own_share` of it kept
                # by the particle (`dv_own`, `dx_own`) and the rest applied through its
                # clusters with the particle's own mass; a crack whose faces press after a
                # split would be kicked open at once, and torn further, by the mass-split
                # impulses of bodies, which move the clusters
                dist = wp.sqrt(dist2)
                n = d / dist
                vr = vi - v[j]
                vn = wp.dot(vr, n)
                share = particle_mass[j] / (mi + particle_mass[j])
                if (particle_flags[j] & 1) != 0:
                    share = 1.0
                overlap = dmin - dist
                if overlap > max_push * dmin:
                    overlap = max_push * dmin
                    capped[0] = 1
                push = share * overlap
                own_dx += push * n
                pbd = wp.max(push * inv_h_vel, -share * (1.0 + restitution) * vn) * n
                if vn < 0.0:  # friction: that fraction of the sliding velocity
                    pbd -= (share * friction) * (vr - vn * n)
                own += own_share * pbd
                dv += (1.0 - own_share) * pbd  # (through the clusters, with the particle's mass)
                weight += 1.0
                continue
            if dist2 >= (dmin + margin) * (dmin + margin):
                continue
            dist = wp.sqrt(dist2)
            n = d / dist
            vr = vi - v[j]
            vn = wp.dot(vr, n)
            gap = dist - dmin
            if gap >= wp.min(h * wp.max(-vn, 0.0), margin):
                continue  # apart and not closing the gap within the substep
            # shock propagation: a particle resting on a supported piece (one that rests on the
            # ground, directly or through others: `fragment_support`, from the last substep)
            # sees that piece as immovable: the pair impulse is computed without the lower
            # particle's inverse mass and the lower one takes only its horizontal part (the
            # ground takes the vertical one), so a stack is held in one pass instead of a pass
            # per body; the only pairs whose impulse is not equal and opposite (horizontally
            # it is: gravity is vertical)
            upward = wp.dot(n, up)
            supported = int(0)  # 1: j supports i; -1: i supports j
            # (a piece supported only through others supports a resting pair, not an impact: a
            # body falling onto a soft one meets it as a body that gives)
            resting = -vn <= rest_speed
            if upward > SUPPORT_SLOPE and (supported_at(fragment_ground[fj % nsupport], now, support_memory) or (
                    resting and supported_at(fragment_support[fj % nsupport], now, support_memory))):
                supported = 1
                rests = 1
            elif -upward > SUPPORT_SLOPE and (supported_at(fragment_ground[fi % nsupport], now, support_memory) or (
                    resting and supported_at(fragment_support[fi % nsupport], now, support_memory))):
                supported = -1
            if supported != 0:
                n = float(supported) * up
                vn = wp.dot(vr, n)
                gap = wp.dot(d, n) - dmin * upward * float(supported)
            change = -gap / h - vn  # speculative: close exactly the gap in the next substep
            shift = float(0.0)
            if gap < 0.0:
                overlap = -gap
                if overlap > max_push * dmin:
                    overlap = max_push * dmin
                    capped[0] = 1
                change = wp.max(separation * overlap * inv_h_vel, -(1.0 + restitution) * vn)
                shift = shift_rate * overlap
            if change <= 0.0 and shift <= 0.0:
                continue
            if mode == CONTACTS_COUNT:
                # the pair's weight in the mass splitting: the fraction of the approach it
                # removes (1 for touching pairs; a speculative pair far behind the front of a
                # fast impact needs little and takes little of the cluster's mass)
                weight += contact_weight_of(change, vn)
                bodies_touched = 1
                continue
            if supported > 0 and gap < -rest_depth * dmin:  # (resting depth: the particle alone)
                lift = wp.max(lift, -gap - rest_depth * dmin)
            wj = pair_inverse_mass(n, inv_mass_eff[j], inv_mass_linear[j])
            wo = pair_inverse_mass(n, wi, li)
            if supported > 0:
                wj = 0.0
            elif supported < 0:
                wo = 0.0
            w = wo + wj
            if w <= 0.0:
                continue
            if shift > 0.0:
                ds = (shift / w) * n
                if supported < 0:
                    ds -= wp.dot(ds, up) * up
                dx += ds / mi
            if change <= 0.0:
                continue
            impulse = change / w
            vt = vr - vn * n
            slide = wp.length(vt)
            dp = impulse * n
            if slide > 0.0:
                dp -= (wp.min(slide / w, friction * impulse) / slide) * vt
            if supported < 0:
                dp -= wp.dot(dp, up) * up
            dv += dp / mi
    if mode == CONTACTS_COUNT:
        weight = block_sum(weight)
        bodies_touched = block_sum(bodies_touched)
        dv = block_sum(dv)
        own = block_sum(own)
        own_dx = block_sum(own_dx)
        if lane == 0:
            contact_weight[i] = weight
            body_contact[i] = bodies_touched
            # the pieces' parts: through the clusters (`dv_out`, completed by the impulse pass)
            # and kept (the summed push capped at one collision radius per substep)
            dv_out[i] = dv
            dx_out[i] = wp.vec3(0.0)
            push = wp.length(own_dx)
            if push > ri:
                own_dx *= ri / push
            dv_own[i] = own
            dx_own[i] = own_dx
        return
    dv = block_sum(dv)
    dx = block_sum(dx)
    rests = block_sum(rests)
    lift = block_max(lift)
    if lane == 0:
        dv_out[i] = dv_out[i] + dv
        dx_out[i] = dx
        if lift > 0.0:
            dx_own[i] = dx_own[i] + lift * up
        if rests > 0:
            support_next[fi % nsupport] = now


@wp.kernel
def flag_contact_clusters(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    particle_near: wp.array(dtype=int),
    contact_weight: wp.array(dtype=float),
    # output
    cluster_near: wp.array(dtype=int),
):
    """1 into `cluster_near` (zeroed by the caller) for every cluster of a particle with
    contacts: the clusters whose rigid response the contact impulses drive."""
    p = wp.tid()
    if p >= active[PARTICLES] or particle_near[p] == 0 or contact_weight[p] <= 0.0:
        return
    for k in range(particle_offsets[p], particle_offsets[p + 1]):
        cluster_near[member_cluster[particle_members[k]]] = 1


@wp.kernel
def cluster_contact_load(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    member_share: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_near: wp.array(dtype=int),
    particle_near: wp.array(dtype=int),
    contact_weight: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    # outputs
    rigid: ContactClusters,
):
    """Rigid-body data of the clusters with a member in contact: K_c, the share-weighted
    contact count of their members (the contacts that split the cluster's mass), the centre
    `rigid.com` [m] of the effective masses and the inverse inertia tensor [1/(kg m^2)] about
    it (regularised for flat or collinear clusters; zero for a massless one) and the mean lever
    `rigid.lever` [m] of its contacts (their count-weighted centroid minus the centre). One block per
    cluster; the others return at once (their values are never read)."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS] or cluster_near[c] == 0:
        return
    com = cluster_mean(c, lane, cluster_offsets, member_particle, member_mass, cluster_mass64, x)
    load = float(0.0)
    lever = wp.vec3(0.0)
    inertia = wp.mat33(0.0)
    m = cluster_offsets[c] + lane
    while m < cluster_offsets[c + 1]:
        p = member_particle[m]
        r = x[p] - com
        if particle_near[p] != 0:
            k = member_share[m] * contact_weight[p]
            load += k
            lever += k * r
        inertia += member_mass[m] * (wp.dot(r, r) * wp.identity(n=3, dtype=float) - wp.outer(r, r))
        m += wp.block_dim()
    load = block_sum(load)
    lever = block_sum(lever)
    inertia = block_sum(inertia)
    if lane != 0:
        return
    rigid.load[c] = load
    rigid.com[c] = com
    rigid.lever[c] = lever / wp.max(load, 1.0e-12)
    trace = inertia[0, 0] + inertia[1, 1] + inertia[2, 2]
    if trace <= 0.0:
        rigid.inv_inertia[c] = wp.mat33(0.0)
    else:
        rigid.inv_inertia[c] = wp.inverse(inertia + (1.0e-6 * trace) * wp.identity(n=3, dtype=float))


@wp.func
def cross_matrix(r: wp.vec3):
    """[r]x: the matrix of the cross product r x ."""
    return wp.mat33(0.0, -r[2], r[1], r[2], 0.0, -r[0], -r[1], r[0], 0.0)


@wp.kernel
def contact_mass(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    cluster_mass: wp.array(dtype=float),
    particle_flags: wp.array(dtype=int),
    particle_near: wp.array(dtype=int),
    contact_weight: wp.array(dtype=float),
    body_contact: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    rigid: ContactClusters,
    # outputs
    inv_mass_eff: wp.array(dtype=wp.mat33),
    inv_mass_linear: wp.array(dtype=float),
):
    """Effective inverse mass of every flagged particle in its contacts: the velocity change of
    the particle per unit impulse when every contact on its clusters pushes alike, the
    clusters moving as rigid bodies (the row sum of the contacts' coupling, which splits a
    cluster's mass among its K_c contacts): `inv_mass_linear` [1/kg] sum_c s_ic K_c / M_c and
    the rotational tensor `inv_mass_eff` [1/kg] sum_c s_ic K_c [r]x^T I_c^-1 [rbar_c]x,
    r = x_p - com_c, rbar_c the mean lever of the cluster's contacts (`cluster_contact_load`);
    a pair along n uses the linear part plus n^T W n, at least half the linear part. Zero for
    kinematic particles and those without contacts; not written for those without a contact
    with another body (only those impulses read it)."""
    p = wp.tid()
    if p >= active[PARTICLES] or particle_near[p] == 0 or body_contact[p] == 0:
        return
    w = wp.mat33(0.0)
    linear = float(0.0)
    if contact_weight[p] > 0.0 and (particle_flags[p] & 1) == 0:
        xp = x[p]
        for k in range(particle_offsets[p], particle_offsets[p + 1]):
            m = particle_members[k]
            c = member_cluster[m]
            total = cluster_mass[c]
            if total > 0.0:
                load = member_share[m] * rigid.load[c]
                linear += load / total
                w += load * (wp.transpose(cross_matrix(xp - rigid.com[c])) @ rigid.inv_inertia[c]
                             @ cross_matrix(rigid.lever[c]))
    inv_mass_eff[p] = w
    inv_mass_linear[p] = linear


@wp.kernel
def cluster_contact_impulses(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_near: wp.array(dtype=int),
    particle_near: wp.array(dtype=int),
    contact_weight: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    dv: wp.array(dtype=wp.vec3),
    dx: wp.array(dtype=wp.vec3),
    rigid: ContactClusters,
    # output
    response: ClusterResponse,
):
    """The rigid-body response of every cluster with a member in contact to its members'
    contact velocity changes (members without contacts add nothing, so `dv` is read only
    where `contact_weight` > 0): the linear change [m/s] (their total momentum over the
    cluster mass) and the angular change [rad/s] (their angular momentum about the centre
    `rigid.com` [m], through the inverse inertia of `cluster_contact_load`), so the response
    carries the members' momentum and angular momentum exactly. Member masses are the
    effective ones (w_ic-shared). One block per cluster."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS] or cluster_near[c] == 0:
        return
    com = rigid.com[c]
    momentum = wp.vec3(0.0)
    spin = wp.vec3(0.0)
    moved = wp.vec3(0.0)
    turned = wp.vec3(0.0)
    m = cluster_offsets[c] + lane
    while m < cluster_offsets[c + 1]:
        p = member_particle[m]
        if particle_near[p] != 0 and contact_weight[p] > 0.0:
            w = member_mass[m]
            r = x[p] - com
            momentum += w * dv[p]
            spin += w * wp.cross(r, dv[p])
            moved += w * dx[p]
            turned += w * wp.cross(r, dx[p])
        m += wp.block_dim()
    momentum = block_sum(momentum)
    spin = block_sum(spin)
    moved = block_sum(moved)
    turned = block_sum(turned)
    if lane != 0:
        return
    total = float(cluster_mass64[c])
    if total <= 0.0:
        response.dv[c] = wp.vec3(0.0)
        response.dw[c] = wp.vec3(0.0)
        response.dx[c] = wp.vec3(0.0)
        response.dtheta[c] = wp.vec3(0.0)
        return
    response.dv[c] = momentum / total
    response.dw[c] = rigid.inv_inertia[c] @ spin
    response.dx[c] = moved / total
    response.dtheta[c] = rigid.inv_inertia[c] @ turned


@wp.kernel
def flag_hit_particles(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    cluster_near: wp.array(dtype=int),
    # output
    particle_hit: wp.array(dtype=int),
):
    """1 into `particle_hit` (zeroed by the caller) for every member of a cluster with contacts:
    the particles the rigid responses move. One block per cluster; the others return at once."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS] or cluster_near[c] == 0:
        return
    m = cluster_offsets[c] + lane
    while m < cluster_offsets[c + 1]:
        particle_hit[member_particle[m]] = 1
        m += wp.block_dim()


@wp.kernel
def apply_contact_impulses(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    particle_hit: wp.array(dtype=int),
    particle_near: wp.array(dtype=int),
    contact_weight: wp.array(dtype=float),
    dv_own: wp.array(dtype=wp.vec3),
    dx_own: wp.array(dtype=wp.vec3),
    cluster_near: wp.array(dtype=int),
    response: ClusterResponse,
    rigid: ContactClusters,
    particle_flags: wp.array(dtype=int),
    particle_fragment: wp.array(dtype=int),
    particle_radius: wp.array(dtype=float),
    sim_time: wp.array(dtype=float),
    step: wp.array(dtype=StepRow),
    planes: PlaneTable,
    several_bodies: int,
    # state (in/out) and outputs
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    support_next: wp.array(dtype=float),
    ground_next: wp.array(dtype=float),
):
    """Take the contact-pushed position (of the particles that took part) and add the blended
    rigid response of the particle's clusters, sum_c (w_ic / W_i) (dv_c + dw_c x (x_p - com_c))
    (`cluster_contact_impulses`): a contact impulse moves and turns the whole cluster it hits,
    as a rigid body, instead of only the touching surface particles, whose change shape
    matching would pull straight back. Conserves momentum and angular momentum: summed over
    particles, the responses of a cluster carry exactly its members' momentum and angular
    momentum (the centre is the effective-mass centre). Then the planes again (at sim_time + h).
    A particle with contacts with pieces of its own body adds the change it keeps (`dv_own`,
    `dx_own`); particles in no cluster with contacts (`particle_hit` 0) are left as they are.
    With gravity and `several_bodies` (shock propagation, `collide_particles`), every particle
    on a plane (or kinematic) stamps the time into its fragment's `support_next` and
    `ground_next`. h, friction, restitution and gravity from the step row."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    flags = particle_flags[p]
    if several_bodies != 0:
        row = step[0]
        h = row[SUB_H]
        if wp.length_sq(row_gravity(row)) > 0.0:
            if (flags & 1) != 0 or on_plane(x[p], particle_radius[p], sim_time[0] + h, planes) != 0:
                support_next[particle_fragment[p] % support_next.shape[0]] = sim_time[0] + h
                ground_next[particle_fragment[p] % ground_next.shape[0]] = sim_time[0] + h
    if (flags & 1) != 0:
        return
    own = particle_near[p] != 0 and contact_weight[p] > 0.0
    if particle_hit[p] == 0 and not own:
        return  # (no contact moved it: as it was, planes included)
    row = step[0]
    h = row[SUB_H]
    friction = row[FRICTION]
    restitution = row[RESTITUTION]
    dv = wp.vec3(0.0)
    dx = wp.vec3(0.0)
    xp = x[p]
    for k in range(particle_offsets[p], particle_offsets[p + 1]):
        m = particle_members[k]
        c = member_cluster[m]
        if cluster_near[c] != 0:
            r = xp - rigid.com[c]
            dv += member_share[m] * (response.dv[c] + wp.cross(response.dw[c], r))
            dx += member_share[m] * (response.dx[c] + wp.cross(response.dtheta[c], r))
    if own:
        dv += dv_own[p]  # (its contacts with other pieces of its body)
        dx += dx_own[p]
    xn, vn = plane_contacts(CSM, xp + dx, v[p] + dv, flags, sim_time[0] + h, planes, friction, restitution)
    x[p] = xn
    v[p] = vn
