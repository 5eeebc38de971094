"""Commands applied to particles: impulses (between steps) and projectiles (every substep)."""

import warp as wp


@wp.kernel
def apply_impulse(
    x: wp.array(dtype=wp.vec3),
    center: wp.vec3,
    radius: float,
    linear: wp.vec3,
    angular: wp.vec3,
    v: wp.array(dtype=wp.vec3),
):
    """Velocity change linear + angular x (x - center) [m/s] for particles within `radius` [m]."""
    p = wp.tid()
    r = x[p] - center
    if wp.length(r) <= radius:
        v[p] = v[p] + linear + wp.cross(angular, r)


@wp.kernel
def push_out_of_projectiles(
    proj_start: wp.array(dtype=wp.vec3),
    proj_velocity: wp.array(dtype=wp.vec3),
    proj_radius: wp.array(dtype=float),
    proj_momentum_scale: wp.array(dtype=float),
    proj_birth: wp.array(dtype=float),
    proj_count: int,
    sim_time: wp.array(dtype=float),
    dt_ratio: float,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Sphere projectiles moving at constant velocity: particles inside are moved to the surface,
    lose their velocity into the sphere relative to it, and gain momentum_scale x velocity per
    reference step of contact (ALGORITHM.md 10.5 with decisions 5 and 8)."""
    p = wp.tid()
    xp = x[p]
    vp = v[p]
    time = sim_time[0]
    for k in range(proj_count):
        w = proj_velocity[k]
        c = proj_start[k] + (time - proj_birth[k]) * w
        d = xp - c
        dist = wp.length(d)
        radius = proj_radius[k]
        if dist < radius:
            n = wp.vec3(0.0, 1.0, 0.0)
            if dist > 0.0:
                n = d / dist
            xp = c + radius * n
            rel = wp.dot(vp - w, n)
            if rel < 0.0:
                vp = vp - rel * n
            vp = vp + proj_momentum_scale[k] * dt_ratio * w
    x[p] = xp
    v[p] = vp
