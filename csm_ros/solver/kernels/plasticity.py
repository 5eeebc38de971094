"""Plastic flow of one cluster (ALGORITHM.md section 7 with decision 5).

F^e = U diag(sigma) V^T is the elastic deformation; the volume-preserving part
fhat = sigma / (sigma0 sigma1 sigma2)^(1/3) flows into F^p at rate `flow_rate` per
reference step once its deviation from identity exceeds the (hardened) yield:

    F^p_new = V diag(fhat^gamma) V^T F^p,   gamma = min(1, nu dt/dt0 (eps - yield_eff) / eps)

(V on the left as well: the same goal transform R^e F^p as the reference's
det(V) diag(.) V^T F^p, with F^p staying in the rest frame.) The hardening variable grows
by |sigma - 1| dt/dt0.

The ``reference_2016`` profile (`kernels/profile.py`) keeps the reference's left factor,
F^p_new = diag(fhat^gamma) V^T F^p (det V = 1 here), which leaves R^e F^p unchanged but sets
the intermediate frame, and so the right singular vectors the reference uses as fracture
normals; the caller passes dt_ratio = 1 (per step, as the reference).
"""

import warp as wp

from .profile import REFERENCE_2016

#: Clusters flatter than this smallest singular value skip the flow update.
FLAT_SIGMA = 1.0e-4


@wp.func
def reference_right_vectors(v: wp.mat33):
    """V with each column's largest-magnitude entry made positive: the sign convention of the
    reference's SVD (Eigen's Jacobi SVD accumulates V from the identity and then sorts its
    columns, so a nearly diagonal F^e gives a permutation with positive entries; det may be -1).
    The proper V of `signed_svd` differs from it by column signs."""
    out = v
    for j in range(3):
        big = v[0, j]
        for i in range(1, 3):
            if wp.abs(v[i, j]) > wp.abs(big):
                big = v[i, j]
        if big < 0.0:
            for i in range(3):
                out[i, j] = -v[i, j]
    return out


@wp.func
def plastic_update(
    sigma: wp.vec3,
    v: wp.mat33,
    fp: wp.mat33,
    hardening_state: float,
    yield_strain: float,
    flow_rate: float,
    hardening: float,
    dt_ratio: float,
    profile: int,
):
    """Return (F^p_new, hardening_state_new) for one cluster.

    sigma: signed singular values of F^e; v: its right singular vectors; fp: current F^p;
    dt_ratio: substep / reference step (1/60 s); profile: `kernels/profile.py` code.
    """
    fp_new = fp
    if sigma[2] >= FLAT_SIGMA:
        vol = wp.pow(sigma[0] * sigma[1] * sigma[2], 1.0 / 3.0)
        fhat = sigma / vol
        dev = fhat - wp.vec3(1.0)
        eps = wp.length(dev)
        yield_eff = yield_strain + hardening * hardening_state
        if eps > yield_eff and eps > 0.0:
            gamma = wp.min(1.0, flow_rate * dt_ratio * (eps - yield_eff) / eps)
            d = wp.vec3(wp.pow(fhat[0], gamma), wp.pow(fhat[1], gamma), wp.pow(fhat[2], gamma))
            if profile == REFERENCE_2016:
                ve = reference_right_vectors(v)
                fp_new = wp.determinant(ve) * (wp.diag(d) @ wp.transpose(ve) @ fp)
            else:
                fp_new = v @ wp.diag(d) @ wp.transpose(v) @ fp
    strain = wp.length(sigma - wp.vec3(1.0))
    return fp_new, hardening_state + strain * dt_ratio
