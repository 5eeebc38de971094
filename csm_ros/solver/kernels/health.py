"""The step's health check: is the state still finite?"""

import warp as wp

from .active import PARTICLES


@wp.kernel
def flag_nonfinite(
    active: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    # output
    nonfinite: wp.array(dtype=int),
):
    """Set ``nonfinite[0] = 1`` when a live particle's position [m] or velocity [m/s] holds an
    inf or NaN (every offending thread stores the same value; nothing clears it but the host)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    a = x[p]
    b = v[p]
    s = a[0] + a[1] + a[2] + b[0] + b[1] + b[2]
    if not wp.isfinite(s):
        nonfinite[0] = 1
