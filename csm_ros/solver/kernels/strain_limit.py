"""Strain limiting (ALGORITHM.md section 8): Jacobi iterations pulling each particle back
within `max_stretch` x cluster rest radius of its per-cluster goal.

One iteration = a cluster part (one block per cluster: goal transform of every cluster from
the current positions, the mass-weighted mean of its members' corrections, and a count of the
clusters where the limit binds) followed, only if that count is not zero, by a particle part
(`particle_limit`: blend of the per-cluster corrections, each less its cluster's rigid part:
the mass-weighted mean shift and the small rotation with the same angular impulse). The
correction is then internal to every cluster: it neither moves a cluster's centre of mass nor
turns it, so strain limiting conserves linear and angular momentum (the reference's does
neither). The angular impulse is taken about the positions at the start of the substep,
x - x_correction - h v, not the predicted ones: the velocity update turns the correction into
v + dx / h, whose angular momentum sum m x_start x dv is what a step conserves; measured about
the predicted positions, the pull of a fast-spinning cluster (whose linear prediction reads as
stretch) removed spin every substep (83 % of a body's angular momentum in 2 s at 50 rad/s).
An iteration that finds nothing beyond the limit changes nothing, so the following iterations
of the substep are skipped too: their kernels return at once when the count of the iteration
before is 0 (`conditional.run_if` with ``graph_node=False``).

Launches (issue 21: on a GPU a step costs what its launches cost): n iterations take n + 1,
not 2 n. `strain_limit_iteration` k (k >= 1) runs the particle part of iteration k - 1 for the
members of its cluster (every block computes the same value for a particle it shares with
another, from the same inputs, so the duplicate writes agree bit for bit), then the cluster
part of iteration k on them (k = 0: the cluster part alone); `strain_limit_finish` runs the
particle part of the last iteration, or moves the result of the last one that ran into place.
The positions and corrections alternate between two buffers (`SL_A`, `SL_B`: iteration k
reads one and writes the other), and so do the cluster quantities, so no block reads what
another overwrites in the same launch; the result is the same, bit for bit, as one launch per
part.

Profile ``reference_2016`` (`kernels/profile.py`): the goal rotation is the polar factor
(reflection-corrected) of F^e = A_pq A_qq^-1 (F^p)^-1, the corrections are blended as they are
(no rigid part removed) and gripped particles are limited too, as in the reference.
"""

import warp as wp

from .material_row import MAX_STRETCH, MaterialRow
from .active import CLUSTERS, PARTICLES
from .linalg import polar_rotation, safe_inverse
from .profile import REFERENCE_2016
from .reductions import block_max, block_sum
from .shape_matching import cluster_frame, offset_from


@wp.func
def limit_displacement(goal_offset: wp.vec3, width: float, max_stretch: float):
    """Displacement [m] pulling a particle onto the sphere of radius max_stretch * width around
    its goal, given goal_offset = goal - x [m]; exactly zero when it is inside the sphere."""
    dz = wp.vec3(0.0)
    if width > 0.0:
        d = -goal_offset
        rho = wp.length(d) / width
        if rho > max_stretch:
            dz = (max_stretch / rho - 1.0) * d
    return dz


@wp.func
def member_inertia(mass: float, p: wp.vec3):
    """Inertia tensor [kg m^2] of a point mass at offset p [m] from the centre,
    m (|p|^2 I - p p^T), in float64."""
    q = wp.vec3d(p)
    return wp.float64(mass) * (wp.dot(q, q) * wp.identity(n=3, dtype=wp.float64) - wp.outer(q, q))


@wp.struct
class LimitClusters:
    """The cluster part of a strain-limiting iteration: per cluster the rigid part of its
    members' corrections (mean shift [m], spin [rad]) and whether the limit binds (1) or not
    (0); per membership (cluster CSR order) the limit displacement dz [m] (zero where the member
    is inside its sphere). Two of them alternate (buffers `SL_A`, `SL_B`)."""

    shift: wp.array(dtype=wp.vec3)
    spin: wp.array(dtype=wp.vec3)
    binds: wp.array(dtype=int)
    displacement: wp.array(dtype=wp.vec3)


@wp.struct
class LimitStart:
    """What a substep's strain limiting takes from its start positions x_start = x -
    x_correction - h v (computed by its first iteration; they do not change between
    iterations): per membership the start offset p = x_start - xbar_start [m] from the
    cluster's start centre, per cluster the map from torque to spin, I^-1 [1 / (kg m^2)] of the
    inertia tensor I about xbar_start (zero for a degenerate cluster: no spin)."""

    offset: wp.array(dtype=wp.vec3)
    spin_map: wp.array(dtype=wp.mat33)


@wp.func
def particle_limit(
    p: int,
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    clusters: LimitClusters,
    start: LimitStart,
    particle_flags: wp.array(dtype=int),
    relaxation: float,
    profile: int,
    x_in: wp.array(dtype=wp.vec3),
    x_correction_in: wp.array(dtype=wp.vec3),
):
    """Particle p after the particle part of an iteration: (position [m], position correction
    of the substep so far [m]) from its position and correction before it and the cluster part
    of the iteration (each membership's displacement less its cluster's rigid part, shift +
    spin x p, blended by share); see `strain_limit_finish`."""
    xp = x_in[p]
    rigid_part = profile != REFERENCE_2016
    if (particle_flags[p] & 1) != 0 and rigid_part:
        return xp, x_correction_in[p]
    acc = wp.vec3(0.0)
    for k in range(particle_offsets[p], particle_offsets[p + 1]):
        m = particle_members[k]
        c = member_cluster[m]
        if clusters.binds[c] == 0:
            continue
        d = clusters.displacement[m]
        if rigid_part:
            d = d - clusters.shift[c] - wp.cross(clusters.spin[c], start.offset[m])
        acc += member_share[m] * d
    dx = relaxation * acc
    return xp + dx, x_correction_in[p] + dx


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
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    # state
    cluster_width: wp.array(dtype=float),
    v: wp.array(dtype=wp.vec3),
    h: float,
    cluster_fp: wp.array(dtype=wp.mat33),
    plastic: int,
    particle_flags: wp.array(dtype=int),
    cluster_body: wp.array(dtype=int),
    material: wp.array(dtype=MaterialRow),
    relaxation: float,
    iteration: int,
    first: int,
    profile: int,
    # iteration >= 1: the cluster part of iteration - 1, the positions / corrections before its particle part
    clusters_in: LimitClusters,
    x_in: wp.array(dtype=wp.vec3),
    x_correction_in: wp.array(dtype=wp.vec3),
    # outputs: the positions / corrections after it (iteration 0: read), this iteration's cluster part
    x: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
    clusters: LimitClusters,
    start: LimitStart,
    binding: wp.array(dtype=int),
):
    """Goal transform of every cluster, each member's limit displacement
    ``clusters.displacement`` [m] and the rigid part of the members' corrections: the
    mass-weighted mean ``clusters.shift`` [m] and the rotation ``clusters.spin`` [rad] with
    I spin = sum mu p x dz, about the substep's start positions (p = x_start - xbar_start,
    x_start = x - x_correction - h v; I: the cluster's inertia tensor there; v [m/s] the
    substep's velocities, h [s] its length). ``first`` = 1 (the substep's first iteration;
    profile csm) computes ``start`` (p per membership, I^-1 per cluster) first; later
    iterations read it (x_start does not change between the iterations of a substep: x and
    x_correction move by the same corrections). ``clusters.binds[c]`` (out) is 1 where a
    member is beyond the limit, else 0 (then every correction of the cluster is exactly zero);
    `binding[iteration]` (zeroed by the caller) counts those clusters, so when it stays 0
    nothing moves in this iteration, and the pass of the next iteration returns at once (as
    does this one when ``binding[iteration - 1]`` is 0: an iteration after one that moved
    nothing finds the same).

    Two member loops: the frame (centre, A_pq) and the limit (displacement, shift, torque);
    the first iteration adds two for the start positions (their centre; p and I).

    Iteration >= 1 first runs the particle part of iteration - 1 for the cluster's members
    (x_in, x_correction_in [m] -> x, x_correction, from `clusters_in`; x must not
    be x_in), then the cluster part on the new positions. Iteration 0 has no particle part
    before it: it reads x and x_correction (the *_in arguments are not read)."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    start_m = cluster_offsets[c]
    end_m = cluster_offsets[c + 1]
    if iteration > 0:
        if binding[iteration - 1] == 0:
            return
        m = start_m + lane
        while m < end_m:
            p = member_particle[m]
            xp, xc = particle_limit(p, particle_offsets, particle_members, member_cluster, member_share,
                                    clusters_in, start, particle_flags, relaxation, profile, x_in, x_correction_in)
            x[p] = xp
            x_correction[p] = xc
            m += wp.block_dim()
        # (a reduction: also the barrier after which every lane reads what the others wrote)
        block_max(float(0.0))
    rigid_part = profile != REFERENCE_2016
    spin_map = wp.mat33(0.0)
    if first != 0 and rigid_part:
        # the start positions: their centre, then each member's offset from it and the inertia
        start_sum = wp.vec3d(0.0)
        m = start_m + lane
        while m < end_m:
            p = member_particle[m]
            start_sum += wp.float64(member_mass[m]) * wp.vec3d(x[p] - x_correction[p] - h * v[p])
            m += wp.block_dim()
        start_sum = block_sum(start_sum)
        start_com = wp.vec3d(0.0)
        if cluster_mass64[c] > wp.float64(0.0):
            start_com = start_sum / cluster_mass64[c]
        inertia = wp.mat33d(0.0)
        m = start_m + lane
        while m < end_m:
            p = member_particle[m]
            pk = wp.vec3(wp.vec3d(x[p] - x_correction[p] - h * v[p]) - start_com)
            start.offset[m] = pk
            inertia += member_inertia(member_mass[m], pk)
            m += wp.block_dim()
        inertia = block_sum(inertia)
        tr = wp.trace(inertia)
        if tr > wp.float64(0.0) and wp.determinant(inertia) > wp.float64(1.0e-4) * tr * tr * tr:
            spin_map = wp.mat33(wp.inverse(inertia))
        if lane == 0:
            start.spin_map[c] = spin_map
    elif rigid_part:
        spin_map = start.spin_map[c]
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
    max_stretch = material[cluster_body[c]][MAX_STRETCH]
    # (members well inside the sphere skip the square root: |offset|^2 below this)
    inside = float(0.0)
    if width > 0.0:
        inside = (1.0 - 1.0e-4) * (max_stretch * width) * (max_stretch * width)
    shift = wp.vec3d(0.0)
    torque = wp.vec3d(0.0)
    beyond = float(0.0)
    m = start_m + lane
    while m < end_m:
        offset = t @ (member_rest_offset[m] - qbar) + offset_from(com, x[member_particle[m]])
        dz = wp.vec3(0.0)
        if width > 0.0 and wp.length_sq(offset) > inside:
            dz = limit_displacement(offset, width, max_stretch)
            if wp.length_sq(dz) > 0.0:
                beyond = 1.0
                d = member_mass[m] * dz
                shift += wp.vec3d(d)
                if rigid_part:
                    torque += wp.vec3d(wp.cross(start.offset[m], d))
        clusters.displacement[m] = dz
        m += wp.block_dim()
    beyond = block_max(beyond)
    spin = wp.vec3(0.0)
    if beyond > 0.0 and rigid_part:  # the same in every lane; otherwise every dz is zero: no shift, no spin
        shift = block_sum(shift)
        spin = spin_map @ wp.vec3(block_sum(torque))
    else:
        shift = wp.vec3d(0.0)
    if lane != 0:
        return
    clusters.binds[c] = 0
    if beyond > 0.0:
        clusters.binds[c] = 1
        wp.atomic_add(binding, iteration, 1)
        shift = shift / cluster_mass64[c]
    clusters.shift[c] = wp.vec3(shift)
    clusters.spin[c] = spin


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
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    # the cluster part of the last iteration and the substep's start offsets
    clusters: LimitClusters,
    start: LimitStart,
    binding: wp.array(dtype=int),
    iterations: int,
    particle_flags: wp.array(dtype=int),
    relaxation: float,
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
    `clusters` of iteration n - 1; x_in may be x); L < n copies buffer L % 2 (the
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
        xp, xc = particle_limit(p, particle_offsets, particle_members, member_cluster, member_share, clusters,
                                start, particle_flags, relaxation, profile, x_in, x_correction_in)
        x[p] = xp
        x_correction[p] = xc
    elif lead > 0 and lead % 2 == SL_B:
        x[p] = x_b[p]
        x_correction[p] = x_correction_b[p]
