"""Cluster-proxy self-collision of the 2016 reference (ALGORITHM.md 10.8), profile
``reference_2016`` only (`kernels/profile.py`; this project's contacts are particle-based,
between pieces: `collisions.py`).

Every cluster d is a proxy in its rest space: the sphere of radius rho (the body's clustering
radius) around its rest centre. A particle i of a cluster c that does not share a particle with
d (no common member: not neighbours), with |xbar_c - xbar_d| < h_c + h_d and |x_i - xbar_d| < h_d
(h: rest radii), is mapped to d's rest space with y = A_d^-1 (x_i - xbar_d) (A_d = A_pq A_qq^-1,
no plastic factor); if |y| < rho it is moved towards the closer of z = xbar_d + A_d rho y/|y|
and z' = xbar_d + h_d (x_i - xbar_d)/|x_i - xbar_d|: x_i <- beta z + (1 - beta) x_i. Positions
only: the solver runs it after the velocity update, so the move never becomes velocity.

The reference walks the candidate cluster pairs (i < j, sorted) and moves particles in place;
the cluster data stay those of the start of the pass, so a particle's result depends only on
the order of its own corrections: here every particle applies them in the same pair order.
Where this differs from the reference (docs/PROFILES.md): pairs with a cluster that has
split are skipped (the reference keeps split halves and their former neighbours as neighbours
through particle lineage and adds half-spaces to the proxies, neither of which is stored
here), and a proxy d needs at least `MIN_PROXY_MEMBERS` members (the reference tests only the
second cluster of a pair).
"""

import warp as wp

from .active import CLUSTERS, PARTICLES
from .shape_matching import cluster_frame

#: Clusters with fewer members are not used as proxies (the reference's limit).
MIN_PROXY_MEMBERS = 10


@wp.kernel
def reference_cluster_transforms(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    member_rest_offset: wp.array(dtype=wp.vec3),
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_mq: wp.array(dtype=wp.vec3d),
    cluster_aqq_inv: wp.array(dtype=wp.mat33),
    x: wp.array(dtype=wp.vec3),
    # outputs
    cluster_com: wp.array(dtype=wp.vec3d),
    cluster_transform: wp.array(dtype=wp.mat33),
    cluster_transform_inv: wp.array(dtype=wp.mat33),
):
    """Per cluster (one block): centre of mass [m], A = A_pq A_qq^-1 and its inverse (zero
    when singular) from the current positions (S11)."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    com, apq, qbar = cluster_frame(c, lane, cluster_offsets, member_particle, member_mass, member_rest_offset,
                                   cluster_mass64, cluster_mq, x)
    if lane != 0:
        return
    a = apq @ cluster_aqq_inv[c]
    inv = wp.mat33(0.0)
    if wp.abs(wp.determinant(a)) > 1.0e-12:
        inv = wp.inverse(a)
    cluster_com[c] = com
    cluster_transform[c] = a
    cluster_transform_inv[c] = inv


@wp.kernel
def reference_neighbours(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    stride: int,
    # output (zeroed by the caller)
    neighbours: wp.array(dtype=int),
):
    """neighbours[a * stride + b] = 1 for every pair of clusters a, b sharing a particle."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    start = particle_offsets[p]
    end = particle_offsets[p + 1]
    for j in range(start, end):
        a = member_cluster[particle_members[j]]
        for k in range(j + 1, end):
            b = member_cluster[particle_members[k]]
            neighbours[a * stride + b] = 1
            neighbours[b * stride + a] = 1


@wp.func
def proxy_pair(
    c: int,
    d: int,
    cluster_offsets: wp.array(dtype=int),
    cluster_width: wp.array(dtype=float),
    cluster_clock: wp.array(dtype=float),
    cluster_com: wp.array(dtype=wp.vec3d),
    neighbours: wp.array(dtype=int),
    stride: int,
):
    """Whether members of cluster c are tested against the proxy of d: not neighbours,
    neither has split, d has `MIN_PROXY_MEMBERS` members, |xbar_c - xbar_d| < h_c + h_d."""
    if d == c or neighbours[c * stride + d] != 0 or cluster_clock[c] < 1.0e30 or cluster_clock[d] < 1.0e30:
        return False
    if cluster_offsets[d + 1] - cluster_offsets[d] < MIN_PROXY_MEMBERS:
        return False
    return wp.length(wp.vec3(cluster_com[c] - cluster_com[d])) < cluster_width[c] + cluster_width[d]


@wp.kernel
def reference_self_collide(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    cluster_width: wp.array(dtype=float),
    cluster_body: wp.array(dtype=int),
    cluster_clock: wp.array(dtype=float),
    cluster_com: wp.array(dtype=wp.vec3d),
    cluster_transform: wp.array(dtype=wp.mat33),
    cluster_transform_inv: wp.array(dtype=wp.mat33),
    neighbours: wp.array(dtype=int),
    stride: int,
    body_proxy_radius: wp.array(dtype=float),
    blend: float,
    # state (in/out: a particle reads only its own position)
    x: wp.array(dtype=wp.vec3),
):
    """The corrections of particle p against every proxy it may touch (module docstring), in
    the reference's order: by the cluster pair (smaller index, larger index) ascending.
    body_proxy_radius [m] per body, blend = beta (collisionRestitution)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    n_clusters = active[CLUSTERS]
    start = particle_offsets[p]
    end = particle_offsets[p + 1]
    xp = x[p]
    moved = int(0)
    last = int(-1)
    none = n_clusters * stride + n_clusters
    while True:
        # the next pair (c of p, proxy d) in key order
        best = none
        best_d = int(-1)
        for j in range(start, end):
            c = member_cluster[particle_members[j]]
            for d in range(n_clusters):
                key = wp.min(c, d) * stride + wp.max(c, d)
                if key > last and key < best:
                    if proxy_pair(c, d, cluster_offsets, cluster_width, cluster_clock, cluster_com, neighbours,
                                  stride):
                        best = key
                        best_d = d
        if best_d < 0:
            break
        last = best
        d = best_d
        com_d = wp.vec3(cluster_com[d])
        h_d = cluster_width[d]
        rel = xp - com_d
        dist = wp.length(rel)
        if dist >= h_d or dist <= 0.0:
            continue
        y = cluster_transform_inv[d] @ rel
        ylen = wp.length(y)
        rho = body_proxy_radius[cluster_body[d]]
        if ylen >= rho or ylen <= 0.0:
            continue
        z = com_d + cluster_transform[d] @ (y * (rho / ylen))
        z2 = com_d + rel * (h_d / dist)
        if wp.length_sq(z2 - xp) < wp.length_sq(z - xp):
            z = z2
        xp = blend * z + (1.0 - blend) * xp
        moved = 1
    if moved != 0:
        x[p] = xp
