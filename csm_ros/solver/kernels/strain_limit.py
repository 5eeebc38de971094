"""Strain limiting (ALGORITHM.md section 8): Jacobi iterations pulling each particle back
within `max_stretch` x cluster rest radius of its per-cluster goal.

One iteration = `strain_limit_clusters` (goal transform of every cluster from the current
positions) followed by `strain_limit_particles` (blend of the per-cluster corrections).
"""

import warp as wp

from .linalg import rotation_of, safe_inverse, signed_svd
from .shape_matching import cluster_frame


@wp.kernel
def strain_limit_clusters(
    # model
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    cluster_mass: wp.array(dtype=float),
    cluster_aqq_inv: wp.array(dtype=wp.mat33),
    # state
    x: wp.array(dtype=wp.vec3),
    cluster_fp: wp.array(dtype=wp.mat33),
    plastic: int,
    # outputs
    cluster_com: wp.array(dtype=wp.vec3),
    cluster_transform: wp.array(dtype=wp.mat33),
):
    c = wp.tid()
    com, apq = cluster_frame(c, cluster_offsets, member_particle, member_mass, member_rest_offset, cluster_mass[c], x)
    f = apq @ cluster_aqq_inv[c]
    fp = cluster_fp[c]
    if plastic != 0:
        f = f @ safe_inverse(fp)
    u, sigma, vv = signed_svd(f)
    t = rotation_of(u, vv)
    if plastic != 0:
        t = t @ fp
    cluster_com[c] = com
    cluster_transform[c] = t


@wp.kernel
def strain_limit_particles(
    # model
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    cluster_width: wp.array(dtype=float),
    cluster_com: wp.array(dtype=wp.vec3),
    cluster_transform: wp.array(dtype=wp.mat33),
    # parameters
    max_stretch: float,
    relaxation: float,
    # state
    x_in: wp.array(dtype=wp.vec3),
    # outputs
    x_out: wp.array(dtype=wp.vec3),
):
    p = wp.tid()
    xp = x_in[p]
    start = particle_offsets[p]
    end = particle_offsets[p + 1]
    if end == start:
        x_out[p] = xp
        return
    acc = wp.vec3(0.0)
    for k in range(start, end):
        m = particle_members[k]
        c = member_cluster[m]
        y = cluster_transform[c] @ member_rest_offset[m] + cluster_com[c]
        z = xp
        width = cluster_width[c]
        if width > 0.0:
            d = xp - y
            rho = wp.length(d) / width
            if rho > max_stretch:
                z = y + (max_stretch / rho) * d
        acc += member_share[m] * z
    x_out[p] = relaxation * acc + (1.0 - relaxation) * xp
