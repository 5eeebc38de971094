"""Shape matching: the per-cluster matching pass and the per-particle goal gather.

Cluster kernels run one thread block per cluster (`reductions.launch_per_cluster`) and read
their members through the cluster CSR (`cluster_offsets`, `member_*`), the lanes sharing the
members; particle kernels run one thread per particle and gather through the particle CSR
(`particle_offsets`, `particle_members`). No float atomics: the results are deterministic on
CPU and CUDA.
"""

import warp as wp

from .material_row import DAMPING, FLOW_RATE, HARDENING, STIFFNESS, YIELD, MaterialRow
from .active import CLUSTERS, PARTICLES
from .linalg import polar_rotation, safe_inverse, signed_svd
from .plasticity import plastic_update
from .profile import REFERENCE_2016
from .reductions import block_sum
from .step_row import DT_RATIO, SUB_H, StepRow, row_gravity


@wp.kernel
def cluster_rest_sums(
    cluster_offsets: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    # outputs
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_mq: wp.array(dtype=wp.vec3d),
):
    """The position-independent sums of a cluster, computed once per topology (at upload): its
    mass M = sum mu [kg] as the float64 sum of the members' float32 effective masses, and
    sum mu q [kg m] (zero up to round-off). One block per cluster, the same member walk and
    block sums the per-step kernels used, so they read bit for bit what they summed before."""
    c, lane = wp.tid()
    sum_m = wp.float64(0.0)
    sum_mq = wp.vec3d(0.0)
    m = cluster_offsets[c] + lane
    while m < cluster_offsets[c + 1]:
        mu = wp.float64(member_mass[m])
        sum_m += mu
        sum_mq += mu * wp.vec3d(member_rest_offset[m])
        m += wp.block_dim()
    sum_m = block_sum(sum_m)
    sum_mq = block_sum(sum_mq)
    if lane == 0:
        cluster_mass64[c] = sum_m
        cluster_mq[c] = sum_mq


@wp.func
def cluster_frame(
    c: int,
    lane: int,
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_mq: wp.array(dtype=wp.vec3d),
    x: wp.array(dtype=wp.vec3),
):
    """Centre of mass xbar [m] (float64), A_pq = sum mu (x - xbar) q^T [kg m^2] and the rest
    offsets' mass-weighted mean qbar [m] (zero up to round-off) of cluster c, reduced over the
    lanes of the block (every lane gets the result).

    One pass, shifted by the first member's position; the cluster mass (the float64 sum of the
    members' float32 effective masses, as stored) and sum mu q come from `cluster_rest_sums`.
    xbar is accumulated and returned in float64 (and qbar too) so that sum_i mu_i (xbar - x_i)
    and sum_i mu_i (q_i - qbar) vanish to double precision: the shape-matching forces of a
    cluster then sum to zero and linear momentum is conserved in float32 storage.
    """
    start = cluster_offsets[c]
    end = cluster_offsets[c + 1]
    x0 = wp.vec3(0.0)
    if end > start:
        x0 = x[member_particle[start]]
    sum_mx = wp.vec3d(0.0)
    apq = wp.mat33(0.0)
    m = start + lane
    while m < end:
        mu = member_mass[m]
        d = x[member_particle[m]] - x0
        sum_mx += wp.float64(mu) * wp.vec3d(d)
        apq += mu * wp.outer(d, member_rest_offset[m])
        m += wp.block_dim()
    sum_mx = block_sum(sum_mx)
    apq = block_sum(apq)
    sum_m = cluster_mass64[c]
    sum_mq = cluster_mq[c]
    if sum_m <= wp.float64(0.0):
        return wp.vec3d(x0), wp.mat33(0.0), wp.vec3(0.0)
    rel = sum_mx / sum_m
    apq -= wp.outer(wp.vec3(rel), wp.vec3(sum_mq))
    return wp.vec3d(x0) + rel, apq, wp.vec3(sum_mq / sum_m)


@wp.func
def offset_from(com: wp.vec3d, xp: wp.vec3):
    """com - xp [m], subtracted in float64 and rounded once."""
    return wp.vec3(com - wp.vec3d(xp))


@wp.func
def centred_frame(
    c: int,
    lane: int,
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    rest_positions: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
):
    """Centre of mass xbar [m], A_pq [kg m^2] and rest centre of mass rbar [m] (both float64)
    of cluster c with the 2016 reference's arithmetic (profile reference_2016): the centres
    first, then A_pq = sum (mu (x - xbar)) (r - rbar)^T, in member order (block-wide).

    The same as `cluster_frame` but for round-off, and that round-off decides a tie: when
    every member of a cluster lies on a plane at one height (pushed onto a static plane),
    that row of A_pq is only the rounding of xbar times sum mu (r - rbar), about 1e-30, and
    its sign makes the goal U V^T a rotation or a reflection. The shifted sums of
    `cluster_frame` give exactly 0 there; these give the reference's residue (fracturingBall's
    shell after its impact follows the reference to 1e-13 through such a cluster)."""
    start = cluster_offsets[c]
    end = cluster_offsets[c + 1]
    sx = wp.vec3d(0.0)
    sr = wp.vec3d(0.0)
    m = start + lane
    while m < end:
        mu = wp.float64(member_mass[m])
        p = member_particle[m]
        sx += mu * wp.vec3d(x[p])
        sr += mu * wp.vec3d(rest_positions[p])
        m += wp.block_dim()
    sx = block_sum(sx)
    sr = block_sum(sr)
    mass = cluster_mass64[c]
    if mass <= wp.float64(0.0):
        return wp.vec3d(0.0), wp.mat33(0.0), wp.vec3d(0.0)
    com = sx / mass
    rest_com = sr / mass
    apq = wp.mat33(0.0)
    m = start + lane
    while m < end:
        p = member_particle[m]
        d = wp.vec3(wp.vec3d(x[p]) - com)
        q = wp.vec3(wp.vec3d(rest_positions[p]) - rest_com)
        apq += wp.outer(member_mass[m] * d, q)
        m += wp.block_dim()
    apq = block_sum(apq)
    return com, apq, rest_com


@wp.func
def cluster_mean(
    c: int,
    lane: int,
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    v: wp.array(dtype=wp.vec3),
):
    """Effective-mass-weighted mean of a per-particle vector over cluster c (block-wide)."""
    acc = wp.vec3d(0.0)
    m = cluster_offsets[c] + lane
    while m < cluster_offsets[c + 1]:
        acc += wp.float64(member_mass[m]) * wp.vec3d(v[member_particle[m]])
        m += wp.block_dim()
    acc = block_sum(acc)
    total = cluster_mass64[c]
    if total <= wp.float64(0.0):
        return wp.vec3(0.0)
    return wp.vec3(acc / total)


@wp.func
def reference_goal_rotation(u: wp.mat33, sigma: wp.vec3, v: wp.mat33):
    """U V^T of an unsigned SVD of F^e (the 2016 reference's goal rotation, no reflection fix),
    from its signed SVD (U, sigma, V proper): U diag(1, 1, sign sigma_2) V^T."""
    s = float(1.0)
    if sigma[2] < 0.0:
        s = -1.0
    return u @ wp.diag(wp.vec3(1.0, 1.0, s)) @ wp.transpose(v)


@wp.kernel
def match_clusters(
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
    # state
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    cluster_fp: wp.array(dtype=wp.mat33),
    cluster_hardening: wp.array(dtype=float),
    rest_positions: wp.array(dtype=wp.vec3),
    # parameters
    cluster_body: wp.array(dtype=int),
    material: wp.array(dtype=MaterialRow),
    plastic: int,
    step: wp.array(dtype=StepRow),
    profile: int,
    # outputs
    cluster_com: wp.array(dtype=wp.vec3d),
    cluster_qbar: wp.array(dtype=wp.vec3),
    cluster_vel: wp.array(dtype=wp.vec3),
    cluster_transform: wp.array(dtype=wp.mat33),
    cluster_fp_new: wp.array(dtype=wp.mat33),
    cluster_hardening_new: wp.array(dtype=float),
    cluster_stretch: wp.array(dtype=float),
    cluster_stretch_dir: wp.array(dtype=wp.vec3),
    substep_counters: wp.array(dtype=int),
):
    """S3 of ALGORITHM.md: centre, velocity, goal transform, plastic update (with the material of
    the cluster's body), largest stretch. Cluster 0 also zeroes `substep_counters` (the
    strain-limiting counts of the substep, counted by later launches: no memset of their own). Stretch, flow and fracture use the elastic deformation
    F^e = A_pq A_qq^-1 (F^p)^-1; the goal rotation is that of the polar decomposition of
    A_pq (F^p)^T (the best match of the plastic rest shape), so the goal forces of a cluster
    exert no torque and angular momentum is conserved (the reference rotates by the polar
    factor of F^e, which does not for anisotropic clusters).

    Profile ``reference_2016``: the goal rotation is U V^T of the SVD of F^e without the
    reflection fix (a reflection for an inverted cluster), times F^p; the stretch direction
    (fracture normal) is the right singular vector V_1, as the reference uses it."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    com = wp.vec3d(0.0)
    apq = wp.mat33(0.0)
    qbar = wp.vec3(0.0)
    if profile == REFERENCE_2016:
        com, apq, rest_com = centred_frame(c, lane, cluster_offsets, member_particle, member_mass, cluster_mass64,
                                           rest_positions, x)
        if cluster_mass64[c] > wp.float64(0.0):
            qbar = wp.vec3(cluster_mq[c] / cluster_mass64[c])
    else:
        com, apq, qbar = cluster_frame(c, lane, cluster_offsets, member_particle, member_mass, member_rest_offset,
                                       cluster_mass64, cluster_mq, x)
    vel = cluster_mean(c, lane, cluster_offsets, member_particle, member_mass, cluster_mass64, v)
    if lane != 0:
        return
    if c == 0:
        for i in range(substep_counters.shape[0]):
            substep_counters[i] = 0
    f = apq @ cluster_aqq_inv[c]
    fp = cluster_fp[c]
    if plastic != 0:
        f = f @ safe_inverse(fp)
    u, sigma, vv = signed_svd(f)
    r = wp.identity(n=3, dtype=float)
    if profile == REFERENCE_2016:
        r = reference_goal_rotation(u, sigma, vv)
    elif plastic != 0:
        r = polar_rotation(apq @ wp.transpose(fp))
    else:
        r = polar_rotation(apq)
    if plastic != 0:
        mat = material[cluster_body[c]]
        fp_new, h_new = plastic_update(sigma, vv, fp, cluster_hardening[c], mat[YIELD], mat[FLOW_RATE],
                                       mat[HARDENING], step[0][DT_RATIO], profile)
        cluster_transform[c] = r @ fp
        cluster_fp_new[c] = fp_new
        cluster_hardening_new[c] = h_new
    else:
        cluster_transform[c] = r
    cluster_com[c] = com
    cluster_qbar[c] = qbar
    cluster_vel[c] = vel
    cluster_stretch[c] = sigma[0]
    if profile == REFERENCE_2016:
        cluster_stretch_dir[c] = wp.vec3(vv[0, 0], vv[1, 0], vv[2, 0])
    else:
        cluster_stretch_dir[c] = wp.vec3(u[0, 0], u[1, 0], u[2, 0])


@wp.kernel
def integrate_goals(
    active: wp.array(dtype=int),
    # model
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    particle_mass: wp.array(dtype=float),
    cluster_com: wp.array(dtype=wp.vec3d),
    cluster_qbar: wp.array(dtype=wp.vec3),
    cluster_vel: wp.array(dtype=wp.vec3),
    cluster_transform: wp.array(dtype=wp.mat33),
    particle_flags: wp.array(dtype=int),
    # parameters
    particle_body: wp.array(dtype=int),
    material: wp.array(dtype=MaterialRow),
    step: wp.array(dtype=StepRow),
    # state (in/out) and outputs
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
):
    """S4: blend the cluster goals, turn the goal offset into velocity, advance positions.

    The goal offset g - x is accumulated in float64 per cluster as T (q - qbar) + (xbar - x),
    which sums to zero over a cluster's effective masses (momentum conservation; the two terms
    nearly cancel, so float32 accumulation would lose the balance); `x_correction` (the strain-limiting displacement of
    this substep) is reset."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    row = step[0]
    h = row[SUB_H]
    gravity = row_gravity(row)
    xp = x[p]
    vp = v[p]
    start = particle_offsets[p]
    end = particle_offsets[p + 1]
    if end > start and (particle_flags[p] & 1) == 0:
        g = wp.vec3d(0.0)
        u = wp.vec3(0.0)
        xd = wp.vec3d(xp)
        inv_mass = wp.float64(1.0) / wp.float64(particle_mass[p])
        for k in range(start, end):
            m = particle_members[k]
            c = member_cluster[m]
            s = wp.float64(member_mass[m]) * inv_mass
            rotated = wp.vec3d(cluster_transform[c] @ (member_rest_offset[m] - cluster_qbar[c]))
            g += s * (rotated + (cluster_com[c] - xd))
            u += float(s) * cluster_vel[c]
        mat = material[particle_body[p]]
        vp = vp + h * gravity + (mat[STIFFNESS] / h) * wp.vec3(g) + mat[DAMPING] * (u - vp)
    elif (particle_flags[p] & 1) == 0:
        vp = vp + h * gravity
    x_correction[p] = wp.vec3(0.0)
    v[p] = vp
    x[p] = xp + h * vp
