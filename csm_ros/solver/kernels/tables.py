"""Device views of the interaction tables (packed by `solver/commands/interactions.py`), as Warp structs
so every kernel takes a table as one argument. Kernels loop over ``count`` rows."""

import warp as wp


@wp.struct
class GripTable:
    """Grips: kind (interactions.GRIP_KINDS), unit normal, offset [m], speed [m/s or rad/s],
    rotation axis, a point on it [m], alive while start <= t <= end [s]."""

    kind: wp.array(dtype=wp.int32)
    normal: wp.array(dtype=wp.vec3)
    offset: wp.array(dtype=float)
    speed: wp.array(dtype=float)
    axis: wp.array(dtype=wp.vec3)
    center: wp.array(dtype=wp.vec3)
    start: wp.array(dtype=float)
    end: wp.array(dtype=float)
    count: int


@wp.struct
class PlaneTable:
    """Planes: unit normal, offset [m] at time `start`, velocity [m/s], alive while
    start <= t <= end [s], skip_grip (particles held by that grip ignore the plane; -1: none)."""

    normal: wp.array(dtype=wp.vec3)
    offset: wp.array(dtype=float)
    velocity: wp.array(dtype=wp.vec3)
    start: wp.array(dtype=float)
    end: wp.array(dtype=float)
    skip_grip: wp.array(dtype=wp.int32)
    count: int


@wp.struct
class CylinderTable:
    """Infinite cylinders: unit axis, a point on the axis [m], radius [m]."""

    axis: wp.array(dtype=wp.vec3)
    support: wp.array(dtype=wp.vec3)
    radius: wp.array(dtype=float)
    count: int


@wp.struct
class ProjectileTable:
    """Spheres: centre `start` [m] at time `birth` [s], velocity [m/s], radius [m], momentum scale [1]."""

    start: wp.array(dtype=wp.vec3)
    velocity: wp.array(dtype=wp.vec3)
    radius: wp.array(dtype=float)
    scale: wp.array(dtype=float)
    birth: wp.array(dtype=float)
    count: int
