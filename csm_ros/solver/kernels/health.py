"""The step's health check: is the state still finite, and not running away?"""

import warp as wp

from .active import PARTICLES

#: A live particle faster than this [m/s] is a runaway state (an unstable step that has not
#: reached inf yet: with 4 substeps, switching solver.dt between its bounds every step took the
#: bar's kinetic energy to 1e78 J while every value stayed finite); far beyond any speed the
#: scenes' interactions give (projectiles and grips: metres to tens of metres per second).
MAX_SPEED = 1.0e4
#: A live particle farther than this from the origin [m] is a runaway state (the bound of every
#: command's coordinates, `control.MAX_MAGNITUDE`).
MAX_DISTANCE = 1.0e6
_MAX_SPEED_SQ = wp.constant(MAX_SPEED * MAX_SPEED)
_MAX_DISTANCE_SQ = wp.constant(MAX_DISTANCE * MAX_DISTANCE)


@wp.kernel
def flag_nonfinite(
    active: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    # output
    nonfinite: wp.array(dtype=int),
):
    """Set ``nonfinite[0] = 1`` when a live particle's position [m] or velocity [m/s] holds an
    inf or NaN, or the particle runs away (faster than `MAX_SPEED`, farther than `MAX_DISTANCE`
    from the origin); every offending thread stores the same value; nothing clears it but the host."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    a = x[p]
    b = v[p]
    s = a[0] + a[1] + a[2] + b[0] + b[1] + b[2]
    if not wp.isfinite(s) or wp.dot(b, b) > _MAX_SPEED_SQ or wp.dot(a, a) > _MAX_DISTANCE_SQ:
        nonfinite[0] = 1


@wp.kernel
def write_mirror_row(
    nonfinite: wp.array(dtype=int),
    counters: wp.array(dtype=int),
    counter_count: int,
    # outputs
    step_counter: wp.array(dtype=int),
    ring: wp.array2d(dtype=int),
):
    """The end of a step (one thread): count it and write its row of the host mirror's ring
    [rows, width], ``ring[step % rows]`` = step, the non-finite flag, `counter_count` counters
    (the fracture stage's), step again (`mirror.StepMirror`)."""
    step = step_counter[0] + 1
    step_counter[0] = step
    r = step % ring.shape[0]
    ring[r, 0] = step
    ring[r, 1] = nonfinite[0]
    for k in range(counter_count):
        ring[r, 2 + k] = counters[k]
    ring[r, ring.shape[1] - 1] = step
