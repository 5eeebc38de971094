"""Cluster-proxy self-collision of the 2016 reference (ALGORITHM.md 10.8), profile
``reference_2016`` only (`kernels/profile.py`; this project's contacts are particle-based,
between pieces: `collisions.py`).

Every cluster d is a proxy in its rest space: the sphere of radius rho (the body's clustering
radius) around its proxy centre s_d, cut by its half-spaces {y: n_k . y + d_k < 0}
(`ProxyPlanes`; a split adds the plane through the old rest centre of mass to both halves,
§9.2, `add_proxy_plane`). The centre and the planes are in absolute rest coordinates and
travel with the cluster: a half keeps the sphere centre of the cluster it came from.

A particle i of a cluster c that is not a neighbour of d, with |xbar_c - xbar_d| < h_c + h_d
and |x_i - xbar_d| < h_d (h: rest radii), is mapped to d's rest space with
y = rbar_d + A_d^-1 (x_i - xbar_d) (A_d = A_pq A_qq^-1, no plastic factor, rbar_d the rest
centre of mass). No contact if |y - s_d| >= rho or y is on the outer side of a plane
(n_k . y + d_k >= 0); else y* is the radial projection onto the sphere, or the projection onto
the plane of smallest depth when that is shallower. x_i moves towards the closer of
z = xbar_d + A_d (y* - rbar_d) and z' = xbar_d + h_d (x_i - xbar_d)/|x_i - xbar_d|:
x_i <- beta z + (1 - beta) x_i. Positions only: the solver runs it after the velocity update,
so the move never becomes velocity.

Neighbours (never tested against each other): two clusters holding particles of one lineage
(`particle_lineage`: a clone keeps its parent's, the reference's particle id, so the pieces
of a crack keep their old neighbours), and the two halves of a cluster's last split as long as
neither has split again (`cluster_sibling` pointing at each other; §9.4). A pair (c, d) is
skipped when the one of larger index has fewer than `MIN_PROXY_MEMBERS` members, in both
directions (the reference tests the second cluster of its sorted pair).

The reference walks the candidate cluster pairs (i < j, sorted) and moves particles in place;
the cluster data stay those of the start of the pass, so a particle's result depends only on
the order of its own corrections: here every particle applies them in the same pair order.
"""

import warp as wp

from .active import CLUSTERS, PARTICLES
from .shape_matching import centred_frame

#: Clusters with fewer members are not used as proxies (the reference's limit).
MIN_PROXY_MEMBERS = 10
#: Half-spaces a proxy holds (one per split in its cluster's lineage); a split of a cluster
#: whose proxy is full adds none (counted, `topology_change.PLANES_DROPPED`).
MAX_PROXY_PLANES = 16

#: The half-spaces of one proxy: rows (n_x, n_y, n_z, d), rest space [1, 1, 1, m].
ProxyPlanes = wp.types.matrix(shape=(MAX_PROXY_PLANES, 4), dtype=float)


@wp.func
def add_proxy_plane(planes: ProxyPlanes, count: int, n: wp.vec3, offset: float):
    """`planes` with the half-space (n, offset) appended as row `count` -> (planes, count + 1);
    unchanged when full."""
    if count >= MAX_PROXY_PLANES:
        return planes, count
    out = planes
    out[count, 0] = n[0]
    out[count, 1] = n[1]
    out[count, 2] = n[2]
    out[count, 3] = offset
    return out, count + 1


@wp.kernel
def reference_cluster_transforms(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_aqq_inv: wp.array(dtype=wp.mat33),
    rest_positions: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    # outputs
    cluster_com: wp.array(dtype=wp.vec3d),
    cluster_rest_com: wp.array(dtype=wp.vec3d),
    cluster_transform: wp.array(dtype=wp.mat33),
    cluster_transform_inv: wp.array(dtype=wp.mat33),
):
    """Per cluster (one block): centre of mass [m], rest centre of mass [m], A = A_pq A_qq^-1
    and its inverse (zero when singular: the proxy then touches nothing; the reference's
    inverse of a flattened cluster maps every point far outside its sphere) from the current
    positions (S11), with the reference's arithmetic (`centred_frame`)."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    com, apq, rest_com = centred_frame(c, lane, cluster_offsets, member_particle, member_mass, cluster_mass64,
                                       rest_positions, x)
    if lane != 0:
        return
    a = apq @ cluster_aqq_inv[c]
    inv = wp.mat33(0.0)
    if wp.determinant(a) != 0.0:
        inv = wp.inverse(a)
    cluster_com[c] = com
    cluster_rest_com[c] = rest_com
    cluster_transform[c] = a
    cluster_transform_inv[c] = inv


@wp.kernel
def lineage_count(active: wp.array(dtype=int), lineage: wp.array(dtype=int), counts: wp.array(dtype=int)):
    """counts[L] = number of live particles of lineage L (`counts` zeroed by the caller)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    wp.atomic_add(counts, lineage[p], 1)


@wp.kernel
def lineage_fill(active: wp.array(dtype=int), lineage: wp.array(dtype=int), starts: wp.array(dtype=int),
                 cursor: wp.array(dtype=int), order: wp.array(dtype=int)):
    """order[starts[L] ...] = the particles of lineage L (in any order: only the set is read;
    `cursor` zeroed by the caller)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    lin = lineage[p]
    k = wp.atomic_add(cursor, lin, 1)
    order[starts[lin] + k] = p


@wp.kernel
def lineage_neighbours(
    active: wp.array(dtype=int),
    lineage: wp.array(dtype=int),
    starts: wp.array(dtype=int),
    counts: wp.array(dtype=int),
    order: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    stride: int,
    # output (zeroed by the caller)
    neighbours: wp.array(dtype=int),
):
    """neighbours[a * stride + b] = 1 for every cluster a of particle p and every cluster b
    of a particle of p's lineage (p included), a != b."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    lin = lineage[p]
    for g in range(starts[lin], starts[lin] + counts[lin]):
        q = order[g]
        for j in range(particle_offsets[p], particle_offsets[p + 1]):
            a = member_cluster[particle_members[j]]
            for k in range(particle_offsets[q], particle_offsets[q + 1]):
                b = member_cluster[particle_members[k]]
                if a != b:
                    neighbours[a * stride + b] = 1


@wp.func
def proxy_pair(
    c: int,
    d: int,
    cluster_offsets: wp.array(dtype=int),
    cluster_width: wp.array(dtype=float),
    cluster_sibling: wp.array(dtype=int),
    cluster_com: wp.array(dtype=wp.vec3d),
    neighbours: wp.array(dtype=int),
    stride: int,
):
    """Whether members of cluster c are tested against the proxy of d: not neighbours (no
    common lineage, not the two halves of a split), the one of larger index has
    `MIN_PROXY_MEMBERS` members, |xbar_c - xbar_d| < h_c + h_d."""
    if d == c or neighbours[c * stride + d] != 0:
        return False
    if cluster_sibling[c] == d and cluster_sibling[d] == c:
        return False
    e = wp.max(c, d)
    if cluster_offsets[e + 1] - cluster_offsets[e] < MIN_PROXY_MEMBERS:
        return False
    return wp.length(wp.vec3(cluster_com[c] - cluster_com[d])) < cluster_width[c] + cluster_width[d]


@wp.kernel
def proxy_partners(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    cluster_width: wp.array(dtype=float),
    cluster_sibling: wp.array(dtype=int),
    cluster_com: wp.array(dtype=wp.vec3d),
    neighbours: wp.array(dtype=int),
    stride: int,
    # outputs
    partners: wp.array(dtype=int),
    partner_count: wp.array(dtype=int),
):
    """Every cluster c's proxy partners (`proxy_pair`, a symmetric relation), ascending:
    ``partners[c * stride + k]`` for k < ``partner_count[c]``. For a fixed c the pair key
    ``min(c, d) * stride + max(c, d)`` grows with d, so the list is also in key order: a
    particle's corrections walk its clusters' lists merged (`reference_self_collide`) instead
    of testing every cluster for every pair. One thread per cluster."""
    c = wp.tid()
    n_clusters = active[CLUSTERS]
    if c >= n_clusters:
        return
    count = int(0)
    for d in range(n_clusters):
        if proxy_pair(c, d, cluster_offsets, cluster_width, cluster_sibling, cluster_com, neighbours, stride):
            partners[c * stride + count] = d
            count += 1
    partner_count[c] = count


@wp.func
def pair_key(c: int, d: int, stride: int):
    """The reference's order of cluster pairs: (smaller index, larger index) ascending."""
    return wp.min(c, d) * stride + wp.max(c, d)


@wp.func
def next_partner(c: int, last: int, partners: wp.array(dtype=int), partner_count: wp.array(dtype=int),
                 stride: int):
    """Index into `partners` of cluster c's first partner whose pair key exceeds `last`
    (``c * stride + partner_count[c]`` when none): a binary search of its key-ordered list."""
    lo = c * stride
    hi = lo + partner_count[c]
    while lo < hi:
        mid = (lo + hi) / 2
        if pair_key(c, partners[mid], stride) > last:
            hi = mid
        else:
            lo = mid + 1
    return lo


@wp.kernel
def reference_self_collide(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    cluster_width: wp.array(dtype=float),
    cluster_body: wp.array(dtype=int),
    proxy_centre: wp.array(dtype=wp.vec3),
    proxy_planes: wp.array(dtype=ProxyPlanes),
    proxy_plane_count: wp.array(dtype=int),
    cluster_com: wp.array(dtype=wp.vec3d),
    cluster_rest_com: wp.array(dtype=wp.vec3d),
    cluster_transform: wp.array(dtype=wp.mat33),
    cluster_transform_inv: wp.array(dtype=wp.mat33),
    partners: wp.array(dtype=int),
    partner_count: wp.array(dtype=int),
    stride: int,
    body_proxy_radius: wp.array(dtype=float),
    blend: float,
    # state (in/out: a particle reads only its own position)
    x: wp.array(dtype=wp.vec3),
):
    """The corrections of particle p against every proxy it may touch (module docstring), in
    the reference's order: by the cluster pair (smaller index, larger index) ascending, the
    next pair found among the key-ordered partner lists of p's clusters (`proxy_partners`;
    the two clusters of a pair never both hold p: they would be neighbours).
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
            k = next_partner(c, last, partners, partner_count, stride)
            if k < c * stride + partner_count[c]:
                d = partners[k]
                key = pair_key(c, d, stride)
                if key < best:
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
        # rest space, relative to the rest centre of mass rbar_d
        inv = cluster_transform_inv[d]
        if wp.determinant(inv) == 0.0:
            continue
        y = inv @ rel
        rbar = wp.vec3(cluster_rest_com[d])
        centre = proxy_centre[d] - rbar
        rho = body_proxy_radius[cluster_body[d]]
        off = y - centre
        olen = wp.length(off)
        if olen >= rho or olen <= 0.0:
            continue
        target = centre + off * (rho / olen)
        depth = rho - olen
        inside = int(1)
        planes = proxy_planes[d]
        for k in range(proxy_plane_count[d]):
            n = wp.vec3(planes[k, 0], planes[k, 1], planes[k, 2])
            side = wp.dot(n, y) + planes[k, 3] + wp.dot(n, rbar)
            if side >= 0.0:
                inside = 0
                break
            if -side < depth:
                depth = -side
                target = y - side * n
        if inside == 0:
            continue
        z = com_d + cluster_transform[d] @ target
        z2 = com_d + rel * (h_d / dist)
        if wp.length_sq(z2 - xp) < wp.length_sq(z - xp):
            z = z2
        xp = blend * z + (1.0 - blend) * xp
        moved = 1
    if moved != 0:
        x[p] = xp
