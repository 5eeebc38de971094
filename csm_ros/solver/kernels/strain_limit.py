"""Strain limiting (ALGORITHM.md section 8): Jacobi iterations pulling each particle back
within `max_stretch` x cluster rest radius of its per-cluster goal.

One iteration = a cluster part (one block per cluster, `strain_limit_iteration`) followed,
only if some cluster binds, by a particle part (`particle_limit`). The cluster part computes
the goal transform from the current positions, each member's limit displacement dz (zero
inside the sphere), the rigid part of those displacements (the mass-weighted mean shift and the
small rotation with the same angular impulse) and stores, per membership, the correction
share (dz - shift - spin x p) (`member_correction`, cluster CSR order); the particle part only
sums a particle's corrections over its memberships. The correction is then internal to every
cluster: it neither moves a cluster's centre of mass nor turns it, so strain limiting conserves
linear and angular momentum (the reference's does neither). The angular impulse is taken about
the positions at the start of the substep, x_start = x - x_correction - h v, not the predicted
ones: the velocity update turns the correction into v + dx / h, whose angular momentum sum
m x_start x dv is what a step conserves; measured about the predicted positions, the pull of a
fast-spinning cluster (whose linear prediction reads as stretch) removed spin every substep
(83 % of a body's angular momentum in 2 s at 50 rad/s). x_start does not change between the
iterations of a substep (x and x_correction move by the same corrections), so its offsets p
and each cluster's inverse inertia are computed once per substep, where the cluster first binds.
An iteration that finds nothing beyond the limit changes nothing, so the following iterations
of the substep are skipped too: their kernels return at once when the count of the iteration
before is 0 (`conditional.run_if` with ``graph_node=False``).

Cost (issue 21; on the CPU the work is compute bound, one membership at a time): per iteration
the cluster part walks its members four times, each walk short so that the processor overlaps
many members: the frame (centre and A_pq, `cluster_frame`), the limit (goal offset, in float32
relative to the cluster's first member, and dz: a square root and a division, no branch), the
sums for the rigid part (mass-weighted dz and its torque, float64: the torque about the start
centre is the torque about the first member's start position less r x shift, so p needs no
per-member subtraction) and the removal of the rigid part; the particle part reads one vec3 per
membership. The first iteration of a substep where a cluster binds adds one walk for its start
offsets (their centre and inertia from float64 sums of mu y and mu y y^T about the first
member, parallel axes); a substep where the limit never binds computes none.

Launches (issue 21: on a GPU a step costs what its launches cost): n iterations take n + 1,
not 2 n. `strain_limit_iteration` k (k >= 1) runs the particle part of iteration k - 1 for the
members of its cluster (every block computes the same value for a particle it shares with
another, from the same inputs, so the duplicate writes agree bit for bit), then the cluster
part of iteration k on them (k = 0: the cluster part alone); `strain_limit_finish` runs the
particle part of the last iteration, or moves the result of the last one that ran into place.
The positions and corrections alternate between two buffers (`SL_A`, `SL_B`: iteration k
reads one and writes the other), and so do the member corrections, so no block reads what
another overwrites in the same launch; the result is the same, bit for bit, as one launch per
part (the CPU's form, `substep.StrainLimit`).

Sparse iterations (the per-iteration form, the CPU's; issue 21). In iteration k >= 1 only a
cluster that bound where it was last computed, or has a member that moved since, can give a
non-zero correction: one whose members did not move computes exactly what it computed before,
and if it did not bind then, every correction is exactly zero (`limit_factor`). An iteration
after one where the limit bound in some clusters and left more than an eighth of them unbound
is *sparse* (`limit_mode`, which `strain_limit_iteration` with ``sparse`` 1 evaluates per
cluster from the counts): its cluster part returns at once for a cluster with ``bound[c]`` 0
and no member flagged in ``moved`` (``select``: where the iteration before was sparse too, so
that both are current; else it computes every cluster), records ``bound[c]`` and marks the
members of the clusters that bind (``touched``); its particle part, `strain_limit_touched`,
sums the corrections of the marked particles only (an unmarked one adds +0: the bits of the
sum of its zero corrections), clears the marks and flags in ``moved`` the particles whose
position or correction changed. Other iterations are *dense*: nothing skipped, nothing
recorded, and `strain_limit_finish` as the particle part (where every cluster binds,
ref:fracturingBall, the marks and flags would cost about 4 % of the stage: the particle part
reads and writes two more words per particle, the cluster part one per membership). The
first cluster records the mode (``modes``), which picks the particle part (two conditional
launches: three launches per iteration on the CPU, each about 0.1 us in a replayed graph).
Iteration 0 is sparse when iteration 0 of the substep before left more than an eighth of the
clusters unbound (``hint``, written after it by `strain_limit_hint`), so a substep of one
iteration (broken_heart) sums only the corrections of the members of clusters that bind. The result is the dense one bit for bit for finite positions (a cluster
with a NaN member and no binding has NaN corrections, which a dense particle part sums into
its members and a sparse one does not; the step's non-finite check reports both).

Profile ``reference_2016`` (`kernels/profile.py`): the goal rotation is the polar factor
(reflection-corrected) of F^e = A_pq A_qq^-1 (F^p)^-1, the corrections are blended as they are
(share dz, no rigid part removed, no start offsets) and gripped particles are limited too, as
in the reference.
"""

import warp as wp

from .material_row import MAX_STRETCH, MaterialRow
from .active import CLUSTERS, PARTICLES
from .linalg import polar_rotation, safe_inverse
from .profile import REFERENCE_2016
from .reductions import block_max, block_sum
from .shape_matching import cluster_frame, offset_from
from .step_row import RELAXATION, SUB_H, StepRow


@wp.func
def limit_factor(length: float, radius: float):
    """f with limit displacement f * (goal - x) [m] pulling a particle at distance `length` [m]
    from its goal onto the sphere of `radius` [m] around it: 1 - radius / length beyond the
    sphere, exactly zero on or inside it (a select, not a branch: members inside and outside
    alternate unpredictably)."""
    return wp.where(length > radius, 1.0 - radius / length, 0.0)


@wp.func
def particle_limit(
    p: int,
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_correction: wp.array(dtype=wp.vec3),
    particle_flags: wp.array(dtype=int),
    relaxation: float,
    profile: int,
    x_in: wp.array(dtype=wp.vec3),
    x_correction_in: wp.array(dtype=wp.vec3),
):
    """Particle p after the particle part of an iteration: (position [m], position correction
    of the substep so far [m]) from its position and correction before it and the iteration's
    `member_correction` [m] (cluster CSR order; share-weighted, rigid part removed), summed
    over p's memberships; see `strain_limit_finish`."""
    xp = x_in[p]
    if (particle_flags[p] & 1) != 0 and profile != REFERENCE_2016:
        return xp, x_correction_in[p]
    acc = wp.vec3(0.0)
    for k in range(particle_offsets[p], particle_offsets[p + 1]):
        acc += member_correction[particle_members[k]]
    dx = relaxation * acc
    return xp + dx, x_correction_in[p] + dx


@wp.func
def unchanged(a: wp.vec3, b: wp.vec3):
    """Whether vectors `a` and `b` are equal in every component (a NaN: not)."""
    return a[0] == b[0] and a[1] == b[1] and a[2] == b[2]


@wp.func
def start_offsets(
    c: int,
    lane: int,
    start: int,
    end: int,
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    v: wp.array(dtype=wp.vec3),
    h: float,
    x: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
    start_offset: wp.array(dtype=wp.vec3),
):
    """Cluster c's start positions x_start = x - x_correction - h v in one member walk: writes
    each member's offset y = x_start - x_start[first member] [m] to ``start_offset`` and returns
    (I^-1 [1 / (kg m^2)], zero for a degenerate cluster; r [m]), the inertia tensor about the
    start centre x_start[first member] + r, r = sum mu y / M, from float64 sums of mu y and
    mu y y^T (parallel axes: |y| is at most the cluster's size and r lies within it, so little
    cancels). Block-wide: every lane gets the result."""
    x_ref = wp.vec3(0.0)
    if end > start:
        first_p = member_particle[start]
        x_ref = x[first_p] - x_correction[first_p] - h * v[first_p]
    sum_y = wp.vec3d(0.0)
    sum_yy = wp.mat33d(0.0)
    m = start + lane
    while m < end:
        p = member_particle[m]
        y = x[p] - x_correction[p] - h * v[p] - x_ref
        start_offset[m] = y
        mu_y = wp.float64(member_mass[m]) * wp.vec3d(y)
        sum_y += mu_y
        sum_yy += wp.outer(mu_y, wp.vec3d(y))
        m += wp.block_dim()
    sum_y = block_sum(sum_y)
    sum_yy = block_sum(sum_yy)
    turn = wp.mat33(0.0)
    lever = wp.vec3(0.0)
    mass = cluster_mass64[c]
    if mass > wp.float64(0.0):
        r = sum_y / mass
        spread = sum_yy - mass * wp.outer(r, r)
        inertia = wp.trace(spread) * wp.identity(n=3, dtype=wp.float64) - spread
        tr = wp.trace(inertia)
        if tr > wp.float64(0.0) and wp.determinant(inertia) > wp.float64(1.0e-4) * tr * tr * tr:
            turn = wp.mat33(wp.inverse(inertia))
        lever = wp.vec3(r)
    return turn, lever


#: The modes of the per-iteration form's iterations (`limit_mode`): for iteration k,
#: ``modes[MODES * k + j]``, j = `MODE_DENSE` / `MODE_SPARSE` (1 for the one of its two particle
#: parts that runs: `strain_limit_finish` / `strain_limit_touched`) and `MODE_SELECT` (whether
#: it skipped the clusters that cannot bind).
MODES = 3
MODE_DENSE = 0
MODE_SPARSE = 1
MODE_SELECT = 2


@wp.func
def few_bound(count: int, active: wp.array(dtype=int)):
    """Whether `count` clusters binding leave more than an eighth of the live ones unbound:
    then a sparse iteration skips enough to pay for its marks and flags (where 95 % bind,
    fracturing_ball, it skips almost nothing and its stage took 2 % longer)."""
    return 8 * count < 7 * active[CLUSTERS]


@wp.func
def limit_mode(k: int, counts: wp.array(dtype=int), active: wp.array(dtype=int), hint: wp.array(dtype=int),
               modes: wp.array(dtype=int)):
    """(sparse, select) of iteration k of the per-iteration form: sparse after an iteration
    where the limit bound in some clusters and left more than an eighth unbound (0 <
    ``counts[k - 1]``, `few_bound`), else dense (every cluster computed, every particle summing
    its corrections: nothing to skip, nothing to record); select, whether a sparse iteration
    skips the clusters that cannot bind: where the iteration before was sparse too (``modes``
    of k - 1, recorded by it), so that its moved flags and each cluster's ``bound`` are
    current. Iteration 0 is sparse as ``hint[0]`` says: whether iteration 0 of the substep
    before left more than an eighth unbound (`strain_limit_hint`). Both modes give the same
    result, bit for bit, so a count that lost an increment (host threads,
    `host_threads.FLAG_ATOMIC_KERNELS`) only picks the other."""
    if k == 0:
        return hint[0], 0
    count = counts[k - 1]
    if count > 0 and few_bound(count, active):
        return 1, modes[MODES * (k - 1) + MODE_SPARSE]
    return 0, 0


@wp.kernel
def strain_limit_hint(active: wp.array(dtype=int), counts: wp.array(dtype=int), hint: wp.array(dtype=int)):
    """After iteration 0 of the per-iteration form (one thread): ``hint[0]``, whether the next
    substep's iteration 0 is sparse (`limit_mode`): whether this one left more than an eighth
    of the clusters unbound."""
    hint[0] = wp.where(few_bound(counts[0], active), 1, 0)


@wp.kernel
def strain_limit_iteration(
    active: wp.array(dtype=int),
    # model
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    cluster_mass: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_mq: wp.array(dtype=wp.vec3d),
    cluster_aqq_inv: wp.array(dtype=wp.mat33),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    # state
    cluster_width: wp.array(dtype=float),
    v: wp.array(dtype=wp.vec3),
    step: wp.array(dtype=StepRow),
    cluster_fp: wp.array(dtype=wp.mat33),
    plastic: int,
    particle_flags: wp.array(dtype=int),
    cluster_body: wp.array(dtype=int),
    material: wp.array(dtype=MaterialRow),
    iteration: int,
    first: int,
    profile: int,
    # sparse != 0: the per-iteration form (iteration 0) deciding on the device whether this, the substep's
    # iteration nth, is sparse (`limit_mode`; from the counts of the substep's iterations, the hint and the
    # modes, which the first cluster records); whether the particle part before moved each particle, whether
    # each cluster bound where it was last computed (written) and the members of the clusters that bind (set)
    sparse: int,
    nth: int,
    counts: wp.array(dtype=int),
    hint: wp.array(dtype=int),
    modes: wp.array(dtype=int),
    moved: wp.array(dtype=int),
    bound: wp.array(dtype=int),
    touched: wp.array(dtype=int),
    # iteration >= 1: the member corrections of iteration - 1, the positions / corrections before its particle part
    member_correction_in: wp.array(dtype=wp.vec3),
    x_in: wp.array(dtype=wp.vec3),
    x_correction_in: wp.array(dtype=wp.vec3),
    # outputs: the positions / corrections after it (iteration 0: read), this iteration's member corrections
    x: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
    member_correction: wp.array(dtype=wp.vec3),
    # the substep's start offsets y [m] (per membership), torque-to-spin maps I^-1 [1 / (kg m^2)],
    # start centres r [m] relative to the first member and whether they are set (per cluster)
    start_offset: wp.array(dtype=wp.vec3),
    spin_map: wp.array(dtype=wp.mat33),
    start_lever: wp.array(dtype=wp.vec3),
    start_ready: wp.array(dtype=int),
    binding: wp.array(dtype=int),
):
    """The cluster part of an iteration: goal transform of every cluster, each member's limit
    displacement dz [m] and the share-weighted correction ``member_correction[m]`` = share
    (dz - shift - spin x p) [m] that the particle part sums, less the rigid part of the
    cluster's displacements: their mass-weighted mean (shift [m]) and the rotation (spin [rad])
    with I spin = sum mu p x dz, about the substep's start positions (p = x_start - xbar_start,
    x_start = x - x_correction - h v; I: the cluster's inertia tensor there; v [m/s] the
    substep's velocities, h [s] its length). Profile reference_2016: share dz (no rigid part).

    The start offsets y = x_start - x_start[first member] (``start_offset``; p = y - r), r
    (``start_lever``) and ``spin_map`` = I^-1 (zero for a degenerate cluster) are computed
    where a cluster first binds in the substep (`start_offsets`; ``start_ready[c]`` = 1 from
    then on, reset by the substep's first iteration, ``first`` = 1), and read by its later
    iterations: x_start does not change between the iterations of a substep (x and
    x_correction move by the same corrections). reference_2016 needs none of them.

    Member loops: the frame (centre, A_pq), the limit (dz), and where the limit binds the sums
    (mean, torque) and the rigid part's removal (and, the first time in the substep, the start
    offsets).

    `binding[iteration]` (zeroed by the caller) counts the clusters where a member is beyond
    the limit (elsewhere every correction is exactly zero), so when it stays 0 nothing moves in
    this iteration, and the pass of the next iteration returns at once (as does this one when
    ``binding[iteration - 1]`` is 0: an iteration after one that moved nothing finds the same).

    Iteration >= 1 first runs the particle part of iteration - 1 for the cluster's members
    (x_in, x_correction_in [m] -> x, x_correction, from `member_correction_in`; x must not be
    x_in), then the cluster part on the new positions. Iteration 0 has no particle part before
    it: it reads x and x_correction (the *_in arguments are not read). The substep length h and
    the relaxation come from the step row (`step_row.py`)."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    h = step[0][SUB_H]
    relaxation = step[0][RELAXATION]
    start = cluster_offsets[c]
    end = cluster_offsets[c + 1]
    mode = int(0)
    select = int(0)
    if sparse != 0:
        mode, select = limit_mode(nth, counts, active, hint, modes)
        if c == 0 and lane == 0:  # (read by the run_if of the particle part and by the next iteration)
            modes[MODES * nth + MODE_DENSE] = 1 - mode
            modes[MODES * nth + MODE_SPARSE] = mode
            modes[MODES * nth + MODE_SELECT] = select
    if iteration > 0:
        if binding[iteration - 1] == 0:
            return
        m = start + lane
        while m < end:
            p = member_particle[m]
            xp, xc = particle_limit(p, particle_offsets, particle_members, member_correction_in, particle_flags,
                                    relaxation, profile, x_in, x_correction_in)
            x[p] = xp
            x_correction[p] = xc
            m += wp.block_dim()
        # (a reduction: also the barrier after which every lane reads what the others wrote)
        block_max(float(0.0))
    elif select != 0 and bound[c] == 0:
        # it did not bind where it was last computed and none of its members moved since: it
        # would compute the same, all zero corrections (they are in member_correction already)
        stirred = float(0.0)
        m = start + lane
        while m < end:
            if moved[member_particle[m]] != 0:
                stirred = 1.0
                break
            m += wp.block_dim()
        if block_max(stirred) == 0.0:
            return
    rigid_part = profile != REFERENCE_2016
    # (the start offsets of this substep: computed when the cluster first binds in it)
    ready = int(0)
    if first == 0:
        ready = start_ready[c]
    com, apq, qbar = cluster_frame(c, lane, cluster_offsets, member_particle, member_mass, member_rest_offset,
                                   cluster_mass64, cluster_mq, x)
    fp = cluster_fp[c]
    t = wp.identity(n=3, dtype=float)
    if profile == REFERENCE_2016:
        f = apq @ cluster_aqq_inv[c]
        if plastic != 0:
            t = polar_rotation(f @ safe_inverse(fp)) @ fp
        else:
            t = polar_rotation(f)
    elif plastic != 0:
        t = polar_rotation(apq @ wp.transpose(fp)) @ fp
    else:
        t = polar_rotation(apq)
    width = cluster_width[c]
    radius = material[cluster_body[c]][MAX_STRETCH] * width
    if width <= 0.0:
        radius = float(1.0e30)  # no limit
    # goal - x = T q + g - (x - x0), g = (xbar - x0) - T qbar, in float32 relative to the first
    # member x0 (cluster_frame's shift): the rigid part removed below makes the corrections
    # balance whatever their rounding, so no float64 is needed here
    x0 = wp.vec3(0.0)
    if end > start:
        x0 = x[member_particle[start]]
    g = wp.vec3(com - wp.vec3d(x0)) - t @ qbar
    shift = wp.vec3d(0.0)
    torque = wp.vec3d(0.0)
    beyond = float(0.0)
    m = start + lane
    while m < end:
        offset = t @ member_rest_offset[m] + g - (x[member_particle[m]] - x0)
        pull = limit_factor(wp.length(offset), radius)
        beyond = wp.max(beyond, pull)
        member_correction[m] = pull * offset
        m += wp.block_dim()
    beyond = block_max(beyond)
    turn = wp.mat33(0.0)
    lever = wp.vec3(0.0)
    if beyond > 0.0 and rigid_part:  # the same in every lane; otherwise every dz is zero: no shift, no spin
        if ready != 0:
            turn = spin_map[c]
            lever = start_lever[c]
        else:
            turn, lever = start_offsets(c, lane, start, end, member_particle, member_mass, cluster_mass64, v, h, x,
                                        x_correction, start_offset)
        # (a walk of its own: short dependency chains, see the module docstring)
        m = start + lane
        while m < end:
            d = member_mass[m] * member_correction[m]
            shift += wp.vec3d(d)
            torque += wp.vec3d(wp.cross(start_offset[m], d))
            m += wp.block_dim()
        shift = block_sum(shift)
        mean = wp.vec3(shift / cluster_mass64[c])
        # the torque about the start centre x_ref + r: sum mu (y - r) x dz
        spin = turn @ wp.vec3(block_sum(torque) - wp.cross(wp.vec3d(lever), shift))
        # share (dz - mean - spin x (y - r))
        rigid = mean - wp.cross(spin, lever)
        m = start + lane
        while m < end:
            member_correction[m] = member_share[m] * (member_correction[m] - rigid - wp.cross(spin, start_offset[m]))
            m += wp.block_dim()
    elif beyond > 0.0:
        m = start + lane
        while m < end:
            member_correction[m] = member_share[m] * member_correction[m]
            m += wp.block_dim()
    if beyond > 0.0 and mode != 0:
        m = start + lane
        while m < end:
            touched[member_particle[m]] = 1
            m += wp.block_dim()
    if lane == 0:
        if beyond > 0.0:
            wp.atomic_add(binding, iteration, 1)
            if rigid_part and ready == 0:
                spin_map[c] = turn
                start_lever[c] = lever
                ready = 1
        start_ready[c] = ready
        if mode != 0:
            bound[c] = wp.where(beyond > 0.0, 1, 0)


#: Which of the two buffers iteration k's particle part writes: `SL_B` for even k, `SL_A` for
#: odd (`SL_A`: the state's positions and the substep's corrections; the cluster part of
#: iteration k writes the cluster quantities of buffer k % 2).
SL_A = 0
SL_B = 1


@wp.kernel
def strain_limit_finish(
    active: wp.array(dtype=int),
    # model
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    # the member corrections of the last iteration
    member_correction: wp.array(dtype=wp.vec3),
    binding: wp.array(dtype=int),
    iterations: int,
    particle_flags: wp.array(dtype=int),
    step: wp.array(dtype=StepRow),
    profile: int,
    # the positions / corrections before the last particle part (buffer (iterations - 1) % 2)
    x_in: wp.array(dtype=wp.vec3),
    x_correction_in: wp.array(dtype=wp.vec3),
    # buffer SL_B
    x_b: wp.array(dtype=wp.vec3),
    x_correction_b: wp.array(dtype=wp.vec3),
    # outputs: buffer SL_A
    x: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
):
    """The end of strain limiting for particle p: x, x_correction [m] (buffer `SL_A`) become
    the positions and corrections after the last particle part that ran. With ``n =
    iterations`` and j the iterations whose count ``binding[j]`` is not 0 (a prefix 0..L-1):
    L = n runs the particle part of iteration n - 1 (from x_in, x_correction_in and the
    `member_correction` of iteration n - 1; x_in may be x); L < n copies buffer L % 2 (the
    output of iteration L - 1) when it is `SL_B`. Particles of no cluster were not moved."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    if particle_offsets[p + 1] == particle_offsets[p]:
        return
    lead = int(0)
    for j in range(iterations):
        if binding[j] != 0 and lead == j:
            lead = j + 1
    if lead == iterations:
        xp, xc = particle_limit(p, particle_offsets, particle_members, member_correction, particle_flags,
                                step[0][RELAXATION], profile, x_in, x_correction_in)
        x[p] = xp
        x_correction[p] = xc
    elif lead > 0 and lead % 2 == SL_B:
        x[p] = x_b[p]
        x_correction[p] = x_correction_b[p]


@wp.kernel
def strain_limit_touched(
    active: wp.array(dtype=int),
    # model
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    # the iteration's member corrections and count
    member_correction: wp.array(dtype=wp.vec3),
    binding: wp.array(dtype=int),
    particle_flags: wp.array(dtype=int),
    step: wp.array(dtype=StepRow),
    profile: int,
    # the members of the clusters that bound in the iteration (marked by them; cleared here)
    touched: wp.array(dtype=int),
    # outputs (in place): positions and corrections [m]; whether p moved (x or x_correction changed)
    x: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
    moved: wp.array(dtype=int),
):
    """The particle part of a sparse iteration of the per-iteration form (`limit_mode`;
    the same result as `strain_limit_finish` of that one iteration, bit for bit): a particle
    that no binding cluster marked has only zero corrections, so it adds +0 without reading
    them (`particle_limit`'s sum over no membership). Also records whether p moved, which the
    next iteration's cluster part reads. Nothing when the iteration's count is 0."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    if particle_offsets[p + 1] == particle_offsets[p] or binding[0] == 0:
        return
    xo = x[p]
    co = x_correction[p]
    xp = xo
    xc = co
    if touched[p] != 0:
        touched[p] = 0
        xp, xc = particle_limit(p, particle_offsets, particle_members, member_correction, particle_flags,
                                step[0][RELAXATION], profile, x, x_correction)
    elif (particle_flags[p] & 1) == 0 or profile == REFERENCE_2016:
        dx = step[0][RELAXATION] * wp.vec3(0.0)
        xp = xo + dx
        xc = co + dx
    x[p] = xp
    x_correction[p] = xc
    moved[p] = wp.where(unchanged(xp, xo) and unchanged(xc, co), 0, 1)
