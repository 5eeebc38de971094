"""Particle collisions between separate pieces (ALGORITHM.md 10.8, replaced; see below).

The reference projects particles into the collision proxies of non-neighbouring clusters. Here
contacts are particle-particle through a uniform grid (`kernels/particle_grid.py`), which handles separate
bodies, the fragments of one body and a body folding onto itself alike:

* particles i and j touch when ``|x_i - x_j| < r_i + r_j`` (collision radii);
* broad phase: only particles of clusters whose bounding spheres come near a cluster of another
  fragment look for contacts (`flag_clusters_near_other_pieces`), so a torn body pays only
  along its cracks;
* a pair of *different* fragments collides unless the two were (nearly) the same point at rest
  (clones made by a split share their rest position);
* a pair of the *same* fragment collides only when it was at least `self_gap` contact distances
  apart at rest, so shape-matching neighbours never push each other;
* the overlap is removed in the ratio of the masses (kinematic particles do not move) and the
  push also becomes a velocity change (push / h, as position-based dynamics does); an
  approaching pair also gets `restitution` of its normal velocity back and loses a `friction`
  fraction of its sliding velocity. Corrections from several contacts add up (Jacobi), the
  total push capped at one collision radius per substep, so overlapping starts separate without
  exploding;
* every pair's momentum exchange is equal and opposite (the reduced mass), so a pass conserves
  momentum; the cap applies to the pair terms of both particles alike (`collide_particles`);
* the velocity change is applied through the particle's clusters (`cluster_contact_impulses`,
  `apply_contact_impulses`): each cluster takes the rigid-body response (linear and angular) to
  its members' changes and every member the blend of its clusters' responses, which keeps the
  momentum and angular momentum of the changes. The impulse then moves the clusters it hits,
  as it would a rigid body, instead of only the touching surface particles, whose change the
  next shape-matching pass would pull straight back (bodies resting on each other then sink);
* the planes are applied again, so no contact pushes a particle through the ground.
"""

import warp as wp

from .active import CLUSTERS, PARTICLES
from .contact import plane_contacts
from .particle_grid import ParticleGrid, cell_index, cell_of, wrap, wrap_step
from .profile import CSM
from .reductions import block_max, block_sum
from .shape_matching import cluster_mean
from .tables import PlaneTable


@wp.kernel
def cluster_bounds(
    active: wp.array(dtype=int),
    pieces_apart: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    particle_fragment: wp.array(dtype=int),
    # outputs
    bound_center: wp.array(dtype=wp.vec3),
    bound_radius: wp.array(dtype=float),
    cluster_piece: wp.array(dtype=int),
    near_count: wp.array(dtype=int),
):
    """Bounding sphere [m] of every cluster's members (centred on their mean) and the fragment
    the cluster belongs to; radius -1 for an empty cluster. One block per cluster. Clears
    `near_count`; does nothing while ``pieces_apart[0] == 0`` (a single piece: nothing can
    collide, so the broad phase flags nothing either)."""
    c, lane = wp.tid()
    if c == 0 and lane == 0:
        near_count[0] = 0
    if c >= active[CLUSTERS] or pieces_apart[0] == 0:
        return
    start = cluster_offsets[c]
    end = cluster_offsets[c + 1]
    center = wp.vec3(0.0)
    m = start + lane
    while m < end:
        center += x[member_particle[m]]
        m += wp.block_dim()
    center = block_sum(center) / float(wp.max(end - start, 1))
    radius = float(0.0)
    m = start + lane
    while m < end:
        radius = wp.max(radius, wp.length(x[member_particle[m]] - center))
        m += wp.block_dim()
    radius = block_max(radius)
    if lane != 0:
        return
    if end <= start:
        bound_center[c] = wp.vec3(0.0)
        bound_radius[c] = -1.0
        cluster_piece[c] = -1
        return
    bound_center[c] = center
    bound_radius[c] = radius
    cluster_piece[c] = particle_fragment[member_particle[start]]


@wp.kernel
def flag_clusters_near_other_pieces(
    active: wp.array(dtype=int),
    pieces_apart: wp.array(dtype=int),
    bound_center: wp.array(dtype=wp.vec3),
    bound_radius: wp.array(dtype=float),
    cluster_piece: wp.array(dtype=int),
    margin: float,
    # outputs
    cluster_near: wp.array(dtype=int),
    near_count: wp.array(dtype=int),
):
    """Broad phase: 1 for clusters whose bounding sphere (grown by `margin` [m]) overlaps a
    cluster of another fragment, else 0; `near_count[0]` (zeroed by the caller) counts the
    flagged clusters. Only particles of flagged clusters look for contacts. One block per
    cluster; its lanes share the other clusters. Nothing while ``pieces_apart[0] == 0``."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS] or pieces_apart[0] == 0:
        return
    near = float(0.0)
    rc = bound_radius[c]
    pc = cluster_piece[c]
    xc = bound_center[c]
    cluster_count = active[CLUSTERS]
    d = lane
    while d < cluster_count and rc >= 0.0 and near == 0.0:
        if cluster_piece[d] != pc and bound_radius[d] >= 0.0:
            reach = rc + bound_radius[d] + margin
            dd = xc - bound_center[d]
            if wp.dot(dd, dd) < reach * reach:
                near = 1.0
        d += wp.block_dim()
    near = block_max(near)
    if lane == 0:
        cluster_near[c] = int(near)
        if near > 0.0:
            wp.atomic_add(near_count, 0, 1)


#: `collide_particles` modes: the unscaled pass, marking the contacts of particles over the push
#: cap, the pair-wise rescaled pass of the marked particles.
CONTACTS_UNSCALED = wp.constant(0)
CONTACTS_MARK = wp.constant(1)
CONTACTS_RESCALED = wp.constant(2)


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
    max_radius: float,
    self_gap: float,
    piece_scale: float,
    friction: float,
    restitution: float,
    inv_h: float,
    max_push: float,
    mode: int,
    # outputs
    x_out: wp.array(dtype=wp.vec3),
    dv_out: wp.array(dtype=wp.vec3),
    push_scale: wp.array(dtype=float),
    capped: wp.array(dtype=int),
    rescale: wp.array(dtype=int),
):
    """One Jacobi pass of particle contacts: corrected positions x_out [m] and each particle's
    contact velocity change dv_out [m/s] (applied through its clusters by
    `apply_contact_impulses`). One block per particle (`CONTACT_LANES` lanes on CUDA): the
    lanes share the up to 27 grid cells around it and their sums are reduced block-wide (a
    thread walking all the cells alone leaves the GPU waiting on memory); on the CPU one lane
    walks them in order.

    Every pair term is equal and opposite in momentum (m_i share_i = m_j share_j, the reduced
    mass), so a pass conserves linear momentum exactly up to round-off, provided both
    particles of a pair take part (`particle_near` is tested for both) and are scaled alike.
    `mode` (`CONTACTS_UNSCALED`, `CONTACTS_MARK`, `CONTACTS_RESCALED`): unscaled terms, with
    each particle's cap factor (its summed push limited to `max_push` collision radii) in
    `push_scale` and the particles over the cap counted in `capped[0]`; then, only when some
    are, every particle over the cap marks itself and its contacts in `rescale`, and the marked
    ones are computed again with every pair scaled by the smaller factor of its two particles
    (the others keep their unscaled result, which that gives too): the cost of the cap stays
    with the few particles that reach it."""
    i, lane = wp.tid()
    if i >= active[PARTICLES] or (mode != CONTACTS_UNSCALED and capped[0] == 0):  # (nothing over the cap)
        return
    if (mode == CONTACTS_MARK and push_scale[i] >= 1.0) or (mode == CONTACTS_RESCALED and rescale[i] == 0):
        return
    if mode == CONTACTS_MARK and lane == 0:
        rescale[i] = 1
    xi = x[i]
    flags = particle_flags[i]
    if (flags & 1) != 0 or particle_near[i] == 0:
        if lane == 0:
            dv_out[i] = wp.vec3(0.0)
            x_out[i] = xi
            if mode == CONTACTS_UNSCALED:
                push_scale[i] = 1.0
        return
    vi = v[i]
    ri = particle_radius[i]
    mi = particle_mass[i]
    fi = particle_fragment[i]
    bi = particle_body[i]
    rsi = rest_positions[i]
    dx = wp.vec3(0.0)
    dv = wp.vec3(0.0)
    reach = wp.vec3(ri + max_radius)
    reach2 = (ri + max_radius) * (ri + max_radius)
    lo = cell_of(grid, xi - reach)
    hi = cell_of(grid, xi + reach)
    ny = hi[1] - lo[1] + 1
    nz = hi[2] - lo[2] + 1
    cells = (hi[0] - lo[0] + 1) * ny * nz
    # cell t of the box in x-major order, as box coordinates (a, b, c) advanced by the lane
    # stride with carries: no integer division or modulo inside the loop (on one CPU lane they
    # cost more than the distance tests)
    stride = wp.block_dim()
    sa, sb, sc = stride / (ny * nz), (stride / nz) % ny, stride % nz
    a, b, c = lane / (ny * nz), (lane / nz) % ny, lane % nz
    w0, w1, w2 = wrap(grid, lo[0]), wrap(grid, lo[1]), wrap(grid, lo[2])
    t = lane
    while t < cells:
        key = cell_index(grid, wrap_step(grid, w0, a), wrap_step(grid, w1, b), wrap_step(grid, w2, c))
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
        while k < end:  # (a while loop: cheaper than range() with run-time bounds)
            d = xi - grid.positions[k]  # (the cell's positions are contiguous: the build copied them)
            k += 1
            dist2 = wp.dot(d, d)
            if dist2 >= reach2:  # out of reach of any particle (most candidates): nothing else to load
                continue
            j = grid.particles[k - 1]
            if j == i or particle_near[j] == 0:
                continue
            dmin = ri + particle_radius[j]
            if dist2 >= dmin * dmin or dist2 < 1.0e-24:
                continue
            if particle_body[j] == bi:
                rest_dist = wp.length(rsi - rest_positions[j])
                if particle_fragment[j] == fi:
                    if rest_dist < self_gap * dmin:
                        continue
                else:
                    # pieces of one body touch at `piece_scale` of the body contact distance
                    # and never closer than their rest distance (a crack opens freely and
                    # closes back to where it was; clones made by the split never collide
                    # with each other)
                    dmin = wp.min(piece_scale * dmin, rest_dist)
                    if dist2 >= dmin * dmin:
                        continue
            if mode == CONTACTS_MARK:
                rescale[j] = 1  # (every marking thread stores the same value)
                continue
            dist = wp.sqrt(dist2)
            n = d / dist
            share = particle_mass[j] / (mi + particle_mass[j])
            if (particle_flags[j] & 1) != 0:
                share = 1.0
            if mode == CONTACTS_RESCALED:
                share *= wp.min(push_scale[i], push_scale[j])
            push = share * wp.min(dmin - dist, 0.5 * dmin)
            dx += push * n
            vr = vi - v[j]
            vn = wp.dot(vr, n)
            # the push becomes velocity (position-based contact: it carries the momentum
            # exchange into the bodies), plus restitution of the approach and friction on
            # the sliding part
            dv += (push * inv_h) * n
            if vn < 0.0:
                dv += share * (-restitution * vn * n - friction * (vr - vn * n))
    if mode == CONTACTS_MARK:
        return  # (every lane of the block: the mode is the block's)
    dx = block_sum(dx)
    dv = block_sum(dv)
    if lane != 0:
        return
    # contacts add up (a particle resting in a hollow is held by all of them); the total push
    # is capped at `max_push` collision radii per substep: the position at once, the velocity
    # (which carries momentum) by the pair-wise rescaled pass
    push = wp.length(dx)
    scale = float(1.0)
    if push > max_push * ri:
        scale = max_push * ri / push
    x_out[i] = xi + scale * dx
    dv_out[i] = dv
    if mode == CONTACTS_UNSCALED:
        push_scale[i] = scale
        if scale < 1.0:
            wp.atomic_add(capped, 0, 1)


@wp.kernel
def flag_particles_near(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    cluster_near: wp.array(dtype=int),
    # output
    particle_near: wp.array(dtype=int),
):
    """1 for particles in a cluster the broad phase flagged, else 0: the particles that take
    part in contacts (both of a pair must, or the pair's impulse would be one-sided)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    near = int(0)
    for k in range(particle_offsets[p], particle_offsets[p + 1]):
        near = near | cluster_near[member_cluster[particle_members[k]]]
    particle_near[p] = near


@wp.kernel
def cluster_contact_impulses(
    active: wp.array(dtype=int),
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    member_mass: wp.array(dtype=float),
    cluster_mass64: wp.array(dtype=wp.float64),
    cluster_near: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    dv: wp.array(dtype=wp.vec3),
    # outputs
    cluster_dv: wp.array(dtype=wp.vec3),
    cluster_dw: wp.array(dtype=wp.vec3),
    cluster_com: wp.array(dtype=wp.vec3),
):
    """The rigid-body response of every cluster to its members' contact velocity changes
    (zero for clusters the broad phase did not flag): the linear change [m/s] (their total
    momentum over the cluster mass) and the angular change [rad/s] (their angular momentum
    about the centre `cluster_com` [m], through the cluster's inertia tensor, regularised for
    flat or collinear clusters), so the response carries the members' momentum and angular
    momentum exactly. Member masses are the effective ones (w_ic-shared). One block per cluster."""
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    if cluster_near[c] == 0:
        if lane == 0:
            cluster_dv[c] = wp.vec3(0.0)
            cluster_dw[c] = wp.vec3(0.0)
        return
    com = cluster_mean(c, lane, cluster_offsets, member_particle, member_mass, cluster_mass64, x)
    momentum = wp.vec3(0.0)
    spin = wp.vec3(0.0)
    inertia = wp.mat33(0.0)
    m = cluster_offsets[c] + lane
    while m < cluster_offsets[c + 1]:
        p = member_particle[m]
        w = member_mass[m]
        r = x[p] - com
        momentum += w * dv[p]
        spin += w * wp.cross(r, dv[p])
        inertia += w * (wp.dot(r, r) * wp.identity(n=3, dtype=float) - wp.outer(r, r))
        m += wp.block_dim()
    momentum = block_sum(momentum)
    spin = block_sum(spin)
    inertia = block_sum(inertia)
    if lane != 0:
        return
    total = float(cluster_mass64[c])
    cluster_com[c] = com
    if total <= 0.0:
        cluster_dv[c] = wp.vec3(0.0)
        cluster_dw[c] = wp.vec3(0.0)
        return
    cluster_dv[c] = momentum / total
    trace = inertia[0, 0] + inertia[1, 1] + inertia[2, 2]
    if trace <= 0.0:
        cluster_dw[c] = wp.vec3(0.0)
        return
    cluster_dw[c] = wp.inverse(inertia + (1.0e-6 * trace) * wp.identity(n=3, dtype=float)) @ spin


@wp.kernel
def apply_contact_impulses(
    active: wp.array(dtype=int),
    particle_offsets: wp.array(dtype=int),
    particle_members: wp.array(dtype=int),
    member_cluster: wp.array(dtype=int),
    member_share: wp.array(dtype=float),
    particle_near: wp.array(dtype=int),
    cluster_dv: wp.array(dtype=wp.vec3),
    cluster_dw: wp.array(dtype=wp.vec3),
    cluster_com: wp.array(dtype=wp.vec3),
    own_dv: wp.array(dtype=wp.vec3),
    own_share: float,
    particle_flags: wp.array(dtype=int),
    x_contact: wp.array(dtype=wp.vec3),
    sim_time: wp.array(dtype=float),
    h: float,
    planes: PlaneTable,
    friction: float,
    restitution: float,
    # state (in/out)
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Take the contact-corrected position and add the blended rigid response of the particle's
    clusters, sum_c (w_ic / W_i) (dv_c + dw_c x (x_p - com_c)) (`cluster_contact_impulses`): a
    contact impulse moves and turns the whole cluster it hits, as a rigid body, instead of
    only the touching surface particles, whose change shape matching would pull straight back.
    Conserves momentum and angular momentum: summed over particles, the responses of a
    cluster carry exactly its members' momentum and angular momentum (the centre is the
    effective-mass centre). Then the planes again (at sim_time + h)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    flags = particle_flags[p]
    if particle_near[p] == 0 or (flags & 1) != 0:
        return
    dv = wp.vec3(0.0)
    xp = x[p]
    for k in range(particle_offsets[p], particle_offsets[p + 1]):
        m = particle_members[k]
        c = member_cluster[m]
        dv += member_share[m] * (cluster_dv[c] + wp.cross(cluster_dw[c], xp - cluster_com[c]))
    dv = own_share * own_dv[p] + (1.0 - own_share) * dv
    xn, vn = plane_contacts(CSM, x_contact[p], v[p] + dv, flags, sim_time[0] + h, planes, friction, restitution)
    x[p] = xn
    v[p] = vn
