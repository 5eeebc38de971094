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
def member_inertia(mass: float, p: wp.vec3d):
    """Inertia tensor [kg m^2] of a point mass at offset p from the centre: m (|p|^2 I - p p^T)."""
    return wp.float64(mass) * (wp.dot(p, p) * wp.identity(n=3, dtype=wp.float64) - wp.outer(p, p))


@wp.struct
class LimitClusters:
    """The cluster part of a strain-limiting iteration, one row per cluster: centre xbar [m]
    (float64), rest-offset mean qbar [m], goal transform, the rigid part of the members'
    corrections (mean shift [m], spin [rad], about the start centre [m], float64) and whether
    the limit binds (1) or not (0). Two of them alternate (buffers `SL_A`, `SL_B`)."""

    com: wp.array(dtype=wp.vec3d)
    qbar: wp.array(dtype=wp.vec3)
    transform: wp.array(dtype=wp.mat33)
    shift: wp.array(dtype=wp.vec3)
    spin: wp.array(dtype=wp.vec3)
    start_com: wp.array(dtype=wp.vec3d)
    binds: wp.array(dtype=int)


@wp.func
def particle_limit(
    p: int,
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    cluster_width: wp.array(dtype=float),
    clusters: LimitClusters,
    particle_flags: wp.array(dtype=int),
    v: wp.array(dtype=wp.vec3),
    h: float,
    cluster_body: wp.array(dtype=int),
    material: wp.array(dtype=MaterialRow),
    relaxation: float,
    profile: int,
    x_in: wp.array(dtype=wp.vec3),
    x_correction_in: wp.array(dtype=wp.vec3),
):
    """Particle p after the particle part of an iteration: (position [m], position correction
    of the substep so far [m]) from its position and correction before it and the cluster
    quantities of the iteration's cluster part; see `strain_limit_finish`."""
    xp = x_in[p]
    if (particle_flags[p] & 1) != 0 and profile != REFERENCE_2016:
        return xp, x_correction_in[p]
    start = particle_offsets[p]
    end = particle_offsets[p + 1]
    acc = wp.vec3(0.0)
    x_start = xp - x_correction_in[p] - h * v[p]
    for k in range(start, end):
        m = particle_members[k]
        c = member_cluster[m]
        if clusters.binds[c] == 0:
            continue
        offset = clusters.transform[c] @ (member_rest_offset[m] - clusters.qbar[c]) + offset_from(clusters.com[c], xp)
        gamma = material[cluster_body[c]][MAX_STRETCH]
        # shift + spin x p_start (zero for reference_2016)
        rigid = clusters.shift[c] - wp.cross(clusters.spin[c], offset_from(clusters.start_com[c], x_start))
        acc += member_share[m] * (limit_displacement(offset, cluster_width[c], gamma) - rigid)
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
    profile: int,
    # iteration >= 1: the cluster part of iteration - 1, the positions / corrections before its particle part
    clusters_in: LimitClusters,
    x_in: wp.array(dtype=wp.vec3),
    x_correction_in: wp.array(dtype=wp.vec3),
    # outputs: the positions / corrections after it (iteration 0: read), this iteration's cluster part
    x: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
    clusters: LimitClusters,
    binding: wp.array(dtype=int),
):
    """Goal transform of every cluster and the rigid part of its members' corrections: the
    mass-weighted mean ``clusters.shift`` [m] and the rotation ``clusters.spin`` [rad] with
    I spin = sum mu p x d, about the substep's start positions (p = x_start - xbar_start,
    x_start = x - x_correction - h v; I: the cluster's inertia tensor there, xbar_start
    ``clusters.start_com`` [m]; v [m/s] the substep's velocities, h [s] its length).
    ``clusters.binds[c]`` (out) is 1 where a member is beyond the
    limit, else 0 (then every correction of the cluster is exactly zero); `binding[iteration]`
    (zeroed by the caller) counts those clusters, so when it stays 0 nothing moves in this
    iteration, and the pass of the next iteration returns at once (as does this one when
    ``binding[iteration - 1]`` is 0: an iteration after one that moved nothing finds the same).

    Iteration >= 1 first runs the particle part of iteration - 1 for the cluster's members
    (x_in, x_correction_in [m] -> x, x_correction, from `clusters_in`; x must not
    be x_in), then the cluster part on the new positions. Iteration 0 has no particle part
    before it: it reads x and x_correction (the *_in arguments are not read)."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    if iteration > 0:
        if binding[iteration - 1] == 0:
            return
        start = cluster_offsets[c]
        end = cluster_offsets[c + 1]
        m = start + lane
        while m < end:
            p = member_particle[m]
            xp, xc = particle_limit(p, particle_offsets, particle_members, member_cluster, member_share,
                                    member_rest_offset, cluster_width, clusters_in, particle_flags, v, h, cluster_body,
                                    material, relaxation, profile, x_in, x_correction_in)
            x[p] = xp
            x_correction[p] = xc
            m += wp.block_dim()
        # (a reduction: also the barrier after which every lane reads what the others wrote)
        block_max(float(0.0))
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
    rigid_part = profile != REFERENCE_2016
    width = cluster_width[c]
    max_stretch = material[cluster_body[c]][MAX_STRETCH]
    shift = wp.vec3(0.0)
    start_sum = wp.vec3d(0.0)
    beyond = float(0.0)
    start = cluster_offsets[c]
    end = cluster_offsets[c + 1]
    m = start + lane
    while m < end:
        p = member_particle[m]
        offset = t @ (member_rest_offset[m] - qbar) + offset_from(com, x[p])
        dz = limit_displacement(offset, width, max_stretch)
        if wp.length_sq(dz) > 0.0:
            beyond = 1.0
        shift += member_mass[m] * dz
        start_sum += wp.float64(member_mass[m]) * wp.vec3d(x[p] - x_correction[p] - h * v[p])
        m += wp.block_dim()
    beyond = block_max(beyond)
    spin = wp.vec3(0.0)
    start_com = com
    if not rigid_part:
        shift = wp.vec3(0.0)
    if beyond > 0.0 and rigid_part:  # the same in every lane; otherwise every d is zero: no shift, no spin
        # (only where the limit binds: the angular impulse about the start positions, a second pass)
        shift = block_sum(shift)
        start_com = block_sum(start_sum) / cluster_mass64[c]
        torque = wp.vec3d(0.0)
        inertia = wp.mat33d(0.0)
        m = start + lane
        while m < end:
            p = member_particle[m]
            offset = t @ (member_rest_offset[m] - qbar) + offset_from(com, x[p])
            d = member_mass[m] * limit_displacement(offset, width, max_stretch)
            pk = wp.vec3d(x[p] - x_correction[p] - h * v[p]) - start_com
            torque += wp.cross(pk, wp.vec3d(d))
            inertia += member_inertia(member_mass[m], pk)
            m += wp.block_dim()
        torque = block_sum(torque)
        inertia = block_sum(inertia)
        tr = wp.trace(inertia)
        if tr > wp.float64(0.0) and wp.determinant(inertia) > wp.float64(1.0e-4) * tr * tr * tr:
            spin = wp.vec3(wp.inverse(inertia) @ torque)
    if lane != 0:
        return
    clusters.binds[c] = 0
    if beyond > 0.0:
        clusters.binds[c] = 1
        wp.atomic_add(binding, iteration, 1)
    clusters.com[c] = com
    clusters.qbar[c] = qbar
    clusters.transform[c] = t
    clusters.shift[c] = shift / cluster_mass[c]
    clusters.spin[c] = spin
    clusters.start_com[c] = start_com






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
    member_rest_offset: wp.array(dtype=wp.vec3),
    cluster_width: wp.array(dtype=float),
    # the cluster part of the last iteration
    clusters: LimitClusters,
    binding: wp.array(dtype=int),
    iterations: int,
    particle_flags: wp.array(dtype=int),
    v: wp.array(dtype=wp.vec3),
    h: float,
    cluster_body: wp.array(dtype=int),
    material: wp.array(dtype=MaterialRow),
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
        xp, xc = particle_limit(p, particle_offsets, particle_members, member_cluster, member_share,
                                member_rest_offset, cluster_width, clusters, particle_flags, v, h, cluster_body,
                                material, relaxation, profile, x_in, x_correction_in)
        x[p] = xp
        x_correction[p] = xc
    elif lead > 0 and lead % 2 == SL_B:
        x[p] = x_b[p]
        x_correction[p] = x_correction_b[p]
