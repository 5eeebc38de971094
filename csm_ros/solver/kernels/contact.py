"""Obstacle contacts (ALGORITHM.md 10.1, 10.2 back side, 10.5, 10.6 with decisions 7 and 8).

Each contact projects the particle out of the obstacle and changes its velocity relative to
the obstacle's surface velocity u: the approaching normal part is reflected with
`restitution` (0: removed) and a `friction` fraction of the tangential part is removed.
"""

import warp as wp

from .active import PARTICLES
from .tables import CylinderTable, PlaneTable, ProjectileTable


@wp.func
def contact_velocity(v: wp.vec3, u: wp.vec3, n: wp.vec3, friction: float, restitution: float):
    """Velocity after contact with a surface of normal n moving at u [m/s]."""
    vr = v - u
    vn = wp.dot(vr, n)
    vt = vr - vn * n
    if vn < 0.0:
        vn = -restitution * vn
    return u + (1.0 - friction) * vt + vn * n


@wp.func
def plane_contacts(
    xp: wp.vec3,
    vp: wp.vec3,
    flags: int,
    time: float,
    planes: PlaneTable,
    friction: float,
    restitution: float,
):
    """Every live plane in order, `planes.count` sweeps (a corner needs more than one);
    planes whose `skip_grip` holds the particle (flags >> 1 == grip + 1) are skipped.
    Returns the new position [m] and velocity [m/s]."""
    grip = (flags >> 1) - 1
    for _sweep in range(planes.count):
        for k in range(planes.count):
            if time < planes.start[k] or time > planes.end[k] or (grip >= 0 and planes.skip_grip[k] == grip):
                continue
            n = planes.normal[k]
            u = planes.velocity[k]
            gap = wp.dot(n, xp) - (planes.offset[k] + wp.dot(n, u) * (time - planes.start[k]))
            if gap < 0.0:
                xp = xp - gap * n
                vp = contact_velocity(vp, u, n, friction, restitution)
    return xp, vp


@wp.func
def cylinder_contacts(
    xp: wp.vec3,
    vp: wp.vec3,
    cylinders: CylinderTable,
    friction: float,
    restitution: float,
):
    """Infinite static cylinders: project onto the surface radially (no velocity kick)."""
    for k in range(cylinders.count):
        a = cylinders.axis[k]
        s = cylinders.support[k]
        d = xp - s
        d = d - wp.dot(d, a) * a
        dist = wp.length(d)
        radius = cylinders.radius[k]
        if dist < radius:
            n = wp.vec3(0.0, 1.0, 0.0)
            if dist > 0.0:
                n = d / dist
            n = wp.normalize(n - wp.dot(n, a) * a + 1.0e-12 * wp.vec3(1.0, 0.0, 0.0))
            xp = xp + (radius - dist) * n
            vp = contact_velocity(vp, wp.vec3(0.0), n, friction, restitution)
    return xp, vp


@wp.kernel
def push_out_of_projectiles(
    active: wp.array(dtype=int),
    projectiles: ProjectileTable,
    sim_time: wp.array(dtype=float),
    h: float,
    dt_ratio: float,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Sphere projectiles moving at constant velocity (centre at the end of the substep):
    particles inside are moved to the surface, lose their velocity into the sphere relative to
    it, and gain momentum_scale x velocity per reference step of contact (10.5, decision 8)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    xp = x[p]
    vp = v[p]
    time = sim_time[0] + h
    for k in range(projectiles.count):
        w = projectiles.velocity[k]
        c = projectiles.start[k] + (time - projectiles.birth[k]) * w
        d = xp - c
        dist = wp.length(d)
        radius = projectiles.radius[k]
        if dist < radius:
            n = wp.vec3(0.0, 1.0, 0.0)
            if dist > 0.0:
                n = d / dist
            xp = c + radius * n
            rel = wp.dot(vp - w, n)
            if rel < 0.0:
                vp = vp - rel * n
            vp = vp + projectiles.scale[k] * dt_ratio * w
    x[p] = xp
    v[p] = vp
