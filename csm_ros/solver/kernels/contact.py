"""Obstacle contacts (ALGORITHM.md 10.1, 10.2 back side, 10.5, 10.6 with decisions 7 and 8).

Each contact projects the particle out of the obstacle and changes its velocity relative to
the obstacle's surface velocity u: the approaching normal part is reflected with
`restitution` (0: removed) and a `friction` fraction of the tangential part is removed.

Profile ``reference_2016`` (`kernels/profile.py`), as the reference code (ALGORITHM.md 10.1,
10.2, 10.5, 10.6): a plane contact pushes the particle 1e-5 m past a static plane (onto a
moving plane's back side), removes its whole normal velocity (approaching or not) and keeps
(1 - friction) of the rest, in the world frame; a cylinder adds 2 m/s outwards; a projectile
only adds momentum_scale x its velocity per step.
"""

import warp as wp

from .active import PARTICLES
from .profile import REFERENCE_2016
from .step_row import DT_RATIO, SUB_H, StepRow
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


#: Distance [m] a reference_2016 contact pushes a particle past a static plane.
REFERENCE_PLANE_EPSILON = 1.0e-5
#: Outward speed [m/s] a reference_2016 cylinder contact adds.
REFERENCE_CYLINDER_KICK = 2.0


@wp.func
def plane_sweep(
    profile: int,
    xp: wp.vec3,
    vp: wp.vec3,
    grip: int,
    time: float,
    planes: PlaneTable,
    friction: float,
    restitution: float,
):
    """One sweep of `plane_contacts`: every live plane in order, except those whose
    `skip_grip` is `grip` (the particle's holding grip, -1: none). Returns the new position
    [m], velocity [m/s] and 1 if a plane acted (else 0: the point was outside every one)."""
    acted = int(0)
    for k in range(planes.count):
        if time < planes.start[k] or time > planes.end[k] or (grip >= 0 and planes.skip_grip[k] == grip):
            continue
        n = planes.normal[k]
        u = planes.velocity[k]
        gap = wp.dot(n, xp) - (planes.offset[k] + wp.dot(n, u) * (time - planes.start[k]))
        if gap < 0.0:
            acted = 1
            if profile == REFERENCE_2016:
                push = float(0.0)
                if planes.skip_grip[k] < 0:
                    push = REFERENCE_PLANE_EPSILON
                xp = xp + (push - gap) * n
                vp = (1.0 - friction) * (vp - wp.dot(vp, n) * n)
            else:
                xp = xp - gap * n
                vp = contact_velocity(vp, u, n, friction, restitution)
    return xp, vp, acted


@wp.func
def plane_contacts(
    profile: int,
    xp: wp.vec3,
    vp: wp.vec3,
    flags: int,
    time: float,
    planes: PlaneTable,
    friction: float,
    restitution: float,
):
    """Up to `planes.count` sweeps of every live plane (`plane_sweep`; a corner needs more than
    one; a sweep in which no plane acted ends them: the next would see the same point); planes
    whose `skip_grip` holds the particle (flags >> 1 == grip + 1) are skipped. Returns the new
    position [m] and velocity [m/s]."""
    grip = (flags >> 1) - 1
    for _sweep in range(planes.count):
        acted = int(0)
        xp, vp, acted = plane_sweep(profile, xp, vp, grip, time, planes, friction, restitution)
        if acted == 0:
            break
    return xp, vp


@wp.func
def cylinder_contacts(
    xp: wp.vec3,
    vp: wp.vec3,
    cylinders: CylinderTable,
    friction: float,
    restitution: float,
    profile: int,
):
    """Infinite static cylinders: project onto the surface radially (no velocity kick; profile
    reference_2016: the velocity gains `REFERENCE_CYLINDER_KICK` outwards instead)."""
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
            if profile == REFERENCE_2016:
                vp = vp + REFERENCE_CYLINDER_KICK * n
            else:
                vp = contact_velocity(vp, wp.vec3(0.0), n, friction, restitution)
    return xp, vp


@wp.kernel
def push_out_of_projectiles(
    active: wp.array(dtype=int),
    projectiles: ProjectileTable,
    sim_time: wp.array(dtype=float),
    step: wp.array(dtype=StepRow),
    profile: int,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Sphere projectiles moving at constant velocity (centre at the end of the substep):
    particles inside are moved to the surface, lose their velocity into the sphere relative to
    it, and gain momentum_scale x velocity per reference step of contact (10.5, decision 8).
    Profile reference_2016: the centre at the start of the step, and no velocity is removed."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    xp = x[p]
    vp = v[p]
    dt_ratio = step[0][DT_RATIO]
    time = sim_time[0] + step[0][SUB_H]
    if profile == REFERENCE_2016:
        time = sim_time[0]
    for k in range(projectiles.count):
        w = projectiles.velocity[k]
        c = projectiles.start[k] + (time - projectiles.birth[k]) * w
        d = xp - c
        radius = projectiles.radius[k]
        if wp.dot(d, d) > 1.00001 * (radius * radius):
            continue  # (certainly outside: no square root)
        dist = wp.length(d)
        if dist < radius:
            n = wp.vec3(0.0, 1.0, 0.0)
            if dist > 0.0:
                n = d / dist
            xp = c + radius * n
            rel = wp.dot(vp - w, n)
            if rel < 0.0 and profile != REFERENCE_2016:
                vp = vp - rel * n
            vp = vp + projectiles.scale[k] * dt_ratio * w
    x[p] = xp
    v[p] = vp
