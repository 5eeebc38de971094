"""End of a substep: velocities from the corrected positions, plane contacts, plastic commit."""

import warp as wp


@wp.kernel
def finish_substep(
    x_src: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
    inv_h: float,
    plane_normal: wp.array(dtype=wp.vec3),
    plane_offset: wp.array(dtype=float),
    plane_count: int,
    friction: float,
    restitution: float,
    # outputs
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """S7 + static planes (decision 8): v += (strain-limiting displacement)/h, which equals
    (x - x_old)/h without its float32 round-off; then every plane in order,
    `plane_count` passes: project out, remove approaching normal velocity (restitution),
    remove a `friction` fraction of the tangential velocity."""
    p = wp.tid()
    xp = x_src[p]
    vp = v[p] + x_correction[p] * inv_h
    for _sweep in range(plane_count):
        for k in range(plane_count):
            n = plane_normal[k]
            gap = wp.dot(n, xp) - plane_offset[k]
            if gap < 0.0:
                xp = xp - gap * n
                vn = wp.dot(vp, n)
                vt = vp - vn * n
                if vn < 0.0:
                    vn = -restitution * vn
                vp = (1.0 - friction) * vt + vn * n
    x[p] = xp
    v[p] = vp


@wp.kernel
def commit_plastic(
    fp_new: wp.array(dtype=wp.mat33),
    hardening_new: wp.array(dtype=float),
    fp: wp.array(dtype=wp.mat33),
    hardening_state: wp.array(dtype=float),
):
    """S14: F^p and the hardening variable take the values computed in the matching pass."""
    c = wp.tid()
    fp[c] = fp_new[c]
    hardening_state[c] = hardening_new[c]
