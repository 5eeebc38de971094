"""Impulses: a velocity change within a radius, applied between steps (node `impulse` topic)."""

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
