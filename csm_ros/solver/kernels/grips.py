"""Grips (ALGORITHM.md 10.2-10.4, 10.7 with decision 7): moving, twisting, tilting and
constraint planes that hold the particles beyond them.

`drive_grips` runs at the start of every substep: a particle whose rest position lies beyond a
live grip (``dot(n, r) > offset``, the first such grip wins) becomes kinematic and gets the
grip's velocity; every other particle is released. Flags: bit 0 kinematic, bits 1.. the index
of the holding grip plus one (0: none), so contact planes can skip a grip's own particles.

Profile ``reference_2016`` (`kernels/profile.py`): the reference sets a grip's velocity at the
end of a step (S13), after the positions it then advances in the next step's integration, so
the solver launches `drive_grips` twice per substep: at the start with `GRIP_FLAGS_ONLY` (which
particles are held) and at the end with `GRIP_TANGENT` (the velocities, twisting and tilting
as the tangent omega a x (x - c) of the rotation, which drifts outwards as the reference's does).
"""

import warp as wp

from .active import PARTICLES
from .step_row import SUB_H, StepRow
from .tables import GripTable

GRIP_MOVING = wp.constant(0)
GRIP_TWISTING = wp.constant(1)
GRIP_TILTING = wp.constant(2)
GRIP_CONSTRAINT = wp.constant(3)

#: `drive_grips` modes: flags and the exact-chord velocity (csm); flags only; flags and the
#: tangent velocity (the last two: profile reference_2016).
GRIP_CHORD = wp.constant(0)
GRIP_FLAGS_ONLY = wp.constant(1)
GRIP_TANGENT = wp.constant(2)


@wp.func
def holding_grip(r: wp.vec3, time: float, grips: GripTable):
    """Index of the first live grip holding rest position r [m], or -1."""
    return holding_grip_as(r, time, grips, 0)


@wp.func
def holding_grip_as(r: wp.vec3, time: float, grips: GripTable, keep_moving: int):
    """`holding_grip`; with `keep_moving`, a moving plane past its lifetime still holds (the
    reference never releases them, ALGORITHM.md pitfall 13)."""
    for k in range(grips.count):
        live = time >= grips.start[k] and time <= grips.end[k]
        if keep_moving != 0 and grips.kind[k] == GRIP_MOVING and time >= grips.start[k]:
            live = True
        if live and wp.dot(grips.normal[k], r) > grips.offset[k]:
            return k
    return -1


@wp.func
def grip_motion(k: int, grips: GripTable, r: wp.vec3, xp: wp.vec3, h: float, mode: int):
    """(position [m], velocity [m/s]) of a particle held by grip k (see `drive_grips`)."""
    kind = grips.kind[k]
    if kind == GRIP_MOVING:
        return xp, grips.speed[k] * grips.normal[k]
    if kind == GRIP_CONSTRAINT:
        return r, wp.vec3(0.0)
    c = grips.center[k]
    if mode == GRIP_TANGENT:
        return xp, grips.speed[k] * wp.cross(grips.axis[k], xp - c)
    q = wp.quat_from_axis_angle(grips.axis[k], grips.speed[k] * h)
    return xp, (c + wp.quat_rotate(q, xp - c) - xp) / h


@wp.kernel
def drive_grips(
    active: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    grips: GripTable,
    sim_time: wp.array(dtype=float),
    step: wp.array(dtype=StepRow),
    mode: int,
    # state (in/out)
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    particle_flags: wp.array(dtype=int),
):
    """Velocity [m/s] of held particles for the substep of length h [s] (the step row's): moving planes V n;
    twisting/tilting the chord (R(omega h) (x - c) + c - x) / h of the exact rotation about the
    axis through c (mode `GRIP_TANGENT`: omega a x (x - c)); constraint planes pin x to its rest
    position with v = 0. Mode `GRIP_FLAGS_ONLY` sets only the flags, and keeps the particles of
    a moving plane past its lifetime kinematic (they coast: no velocity is set any more)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    h = step[0][SUB_H]
    r = rest_positions[p]
    if mode == GRIP_TANGENT:  # the end of a reference_2016 step: velocities of live grips only
        k = holding_grip(r, sim_time[0], grips)
        if k >= 0:
            xp, vp = grip_motion(k, grips, r, x[p], h, mode)
            x[p] = xp
            v[p] = vp
        return
    keep = 0
    if mode == GRIP_FLAGS_ONLY:
        keep = 1
    k = holding_grip_as(r, sim_time[0], grips, keep)
    if k < 0:
        particle_flags[p] = 0
        return
    particle_flags[p] = 1 | ((k + 1) << 1)
    if mode == GRIP_CHORD:
        xp, vp = grip_motion(k, grips, r, x[p], h, mode)
        x[p] = xp
        v[p] = vp


@wp.kernel
def grip_toughness_scale(
    cluster_offsets: wp.array(dtype=int),
    member_particle: wp.array(dtype=int),
    rest_positions: wp.array(dtype=wp.vec3),
    grips: GripTable,
    time: float,
    scale: float,
    # output
    cluster_toughness_scale: wp.array(dtype=float),
):
    """Toughness multiplier `scale` for clusters with members on both sides of a grip (held and
    free), 1 otherwise (ALGORITHM.md section 3 step 8, decision 4)."""
    c = wp.tid()
    held = int(0)
    free = int(0)
    for m in range(cluster_offsets[c], cluster_offsets[c + 1]):
        if holding_grip(rest_positions[member_particle[m]], time, grips) >= 0:
            held = 1
        else:
            free = 1
    if held != 0 and free != 0:
        cluster_toughness_scale[c] = scale
    else:
        cluster_toughness_scale[c] = 1.0
