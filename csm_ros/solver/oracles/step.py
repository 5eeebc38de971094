"""Reference (oracle) implementation of one solver time step in NumPy float64, no fracture.

This module is deliberately simple and direct: it is the specification the Warp kernels are
tested against (to about 1e-5 relative). It follows ALGORITHM.md sections 5-8 with the
project's decisions of section 17 (reflection-corrected rotations everywhere, time-step
independent plasticity, velocity-changing plane contacts).

Per substep of length h = dt / substeps:
    1. cluster pass from the start-of-substep state (centres, velocities, rotations, plastic
       flow computed but not committed);
    2. blended goal positions and velocities;
    3. symplectic-Euler integration towards the goals;
    4. Jacobi strain limiting;
    5. velocities from the position change;
    6. static plane contacts;
    7. commit of the plastic state.

With ``solver.profile`` = ``reference_2016`` it follows the 2016 reference code instead
(ALGORITHM.md sections 6-8 and 10.1 as written there, docs/PROFILES.md): goal rotation U V^T of
the SVD of F^e without reflection fix, strain-limiting rotation the polar factor of F^e,
strain-limiting corrections blended as they are, plastic flow diag(fhat^gamma) V^T F^p with
per-step rates, plane contacts 1e-5 m past the plane with the whole normal velocity removed.

Shapes: N particles, C clusters, K memberships (see `Topology`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from csm_ros.spec.params import plasticity_enabled

#: How far [m] a reference_2016 plane contact pushes a particle past the plane (ALGORITHM.md 10.1).
REFERENCE_PLANE_EPSILON = 1e-5


def is_reference(params) -> bool:
    """Whether `params` select the reference_2016 profile."""
    return params.solver_profile == "reference_2016"
from csm_ros.solver.topology.topology import Topology

#: Smallest signed singular value of F^e for which plastic flow is computed (ALGORITHM.md §7).
PLASTIC_MIN_SINGULAR_VALUE = 1e-4


@dataclass
class OracleState:
    """Simulation state advanced by `oracle_step`.

    Attributes:
        x: float64 [N, 3] particle positions [m].
        v: float64 [N, 3] particle velocities [m/s].
        fp: float64 [C, 3, 3] plastic deformation F^p_c per cluster [1] (identity initially).
        hardening: float64 [C] accumulated plastic strain alpha_c per cluster [1].
    """

    x: np.ndarray
    v: np.ndarray
    fp: np.ndarray
    hardening: np.ndarray

    @staticmethod
    def initial(topo: Topology, x: np.ndarray | None = None, v: np.ndarray | None = None) -> "OracleState":
        """State at rest positions (or `x` [N,3] m), zero (or `v` [N,3] m/s) velocity, F^p = I, alpha = 0."""
        n, c = topo.particle_count, topo.cluster_count
        xs = np.array(topo.rest_positions if x is None else x, dtype=np.float64).reshape(n, 3)
        vs = np.zeros((n, 3)) if v is None else np.array(v, dtype=np.float64).reshape(n, 3)
        return OracleState(x=xs, v=vs, fp=np.tile(np.eye(3), (c, 1, 1)), hardening=np.zeros(c))

    def copy(self) -> "OracleState":
        return OracleState(self.x.copy(), self.v.copy(), self.fp.copy(), self.hardening.copy())


@dataclass
class ClusterFrame:
    """Per-cluster quantities of one cluster pass (all float64).

    Attributes:
        com: [C, 3] centre of mass xbar_c [m].
        F: [C, 3, 3] deformation gradient A_pq P_c [1] (no plastic factor).
        Fe: [C, 3, 3] elastic deformation F (F^p)^-1 if plastic, else F [1].
        U, V: [C, 3, 3] proper rotations of the signed SVD Fe = U diag(sigma) V^T.
        sigma: [C, 3] signed singular values, sigma1 >= sigma2 >= |sigma3|, sign(det Fe) on sigma3.
        R: [C, 3, 3] goal rotation: the rotation of the polar decomposition of A_pq (F^p)^T (of
            A_pq when not plastic), i.e. the rotation that best matches the (plastic) rest shape,
            which makes the goal forces of every cluster torque-free (det +1); reference_2016:
            U V^T of an SVD of F^e with singular values >= 0 (a reflection when det F^e < 0).
        T: [C, 3, 3] goal transform R F^p if plastic, else R.
        T_limit: [C, 3, 3] strain-limiting transform: T; reference_2016: the polar rotation of
            F^e (det +1), times F^p if plastic.
    """

    com: np.ndarray
    F: np.ndarray
    Fe: np.ndarray
    U: np.ndarray
    sigma: np.ndarray
    V: np.ndarray
    R: np.ndarray
    T: np.ndarray
    T_limit: np.ndarray


# ----------------------------------------------------------------------------- helpers

def _segment_sum(values: np.ndarray, segment: np.ndarray, count: int) -> np.ndarray:
    """Sum rows of `values` [K, ...] into `count` bins given by `segment` [K] -> [count, ...]."""
    flat = values.reshape(len(values), -1)
    out = np.empty((count, flat.shape[1]))
    for k in range(flat.shape[1]):
        out[:, k] = np.bincount(segment, weights=flat[:, k], minlength=count)
    return out.reshape((count,) + values.shape[1:])


def signed_svd(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed SVD of a batch of 3x3 matrices: a = U diag(s) V^T with det U = det V = +1.

    s1 >= s2 >= |s3|; s3 carries the sign of det(a). a: [C, 3, 3].
    Returns (U [C,3,3], s [C,3], V [C,3,3]).
    """
    u, s, vh = np.linalg.svd(a)
    u = u.copy()
    s = s.copy()
    v = np.swapaxes(vh, 1, 2).copy()
    flip_u = np.linalg.det(u) < 0.0
    u[flip_u, :, 2] *= -1.0
    s[flip_u, 2] *= -1.0
    flip_v = np.linalg.det(v) < 0.0
    v[flip_v, :, 2] *= -1.0
    s[flip_v, 2] *= -1.0
    return u, s, v


def cluster_centres(topo: Topology, x: np.ndarray) -> np.ndarray:
    """Mass-weighted centres xbar_c = sum mu_ic x_i / M_c [C, 3] m (0 for massless clusters)."""
    mu = topo.member_mass
    M = topo.cluster_mass
    s = _segment_sum(mu[:, None] * x[topo.member_particle], topo.member_cluster, topo.cluster_count)
    return s / np.where(M > 0.0, M, 1.0)[:, None]


def cluster_frames(topo: Topology, x: np.ndarray, fp: np.ndarray, plastic: bool, reference: bool = False
                   ) -> ClusterFrame:
    """Centres, deformation gradients and goal transforms of every cluster for positions x [N,3] m.

    fp: [C, 3, 3] plastic deformation used when `plastic` (ignored otherwise); reference: the
    reference_2016 rotations (see `ClusterFrame`).
    """
    C = topo.cluster_count
    com = cluster_centres(topo, x)
    mu = topo.member_mass
    q = topo.member_rest_offset
    d = x[topo.member_particle] - com[topo.member_cluster]
    apq = _segment_sum(mu[:, None, None] * d[:, :, None] * q[:, None, :], topo.member_cluster, C)
    F = apq @ topo.cluster_aqq_inv
    Fe = F @ np.linalg.inv(fp) if plastic else F
    U, sigma, V = signed_svd(Fe)
    if reference:
        u, _, vh = np.linalg.svd(Fe)  # singular values >= 0, no reflection fix
        R = u @ vh
        polar = U @ np.swapaxes(V, 1, 2)
        T_limit = polar @ fp if plastic else polar
    else:
        Ur, _, Vr = signed_svd(apq @ np.swapaxes(fp, 1, 2) if plastic else apq)
        R = Ur @ np.swapaxes(Vr, 1, 2)
    T = R @ fp if plastic else R
    if not reference:
        T_limit = T
    return ClusterFrame(com=com, F=F, Fe=Fe, U=U, sigma=sigma, V=V, R=R, T=T, T_limit=T_limit)


def plastic_update(frame: ClusterFrame, fp: np.ndarray, hardening: np.ndarray, params, h: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """New plastic deformation [C,3,3] and accumulated strain [C] after one substep of h seconds.

    Flow (sigma3 >= 1e-4 and eps > yield + K alpha): F^p <- V diag(fhat^gamma) V^T F^p with
    fhat = sigma / cbrt(sigma1 sigma2 sigma3), eps = |fhat - 1|,
    gamma = min(1, nu (h / dt0) (eps - lambda_e) / eps). Always alpha += |sigma - 1| h / dt0
    (dt0 = ``material.rate_step``). reference_2016: F^p <- diag(fhat^gamma) V^T F^p and h / dt0
    replaced by 1 (per step).
    """
    reference = is_reference(params)
    scale = 1.0 if reference else h / params.material_rate_step
    sigma, V = frame.sigma, frame.V
    fp_new = fp.copy()
    ok = sigma[:, 2] >= PLASTIC_MIN_SINGULAR_VALUE
    if np.any(ok):
        s = sigma[ok]
        fhat = s / np.cbrt(np.prod(s, axis=1))[:, None]
        eps = np.linalg.norm(fhat - 1.0, axis=1)
        lam = params.material_yield + params.material_hardening * hardening[ok]
        flow = eps > lam
        if np.any(flow):
            idx = np.nonzero(ok)[0][flow]
            e, l = eps[flow], lam[flow]
            gamma = np.minimum(1.0, params.material_flow_rate * scale * (e - l) / e)
            stretch = fhat[flow] ** gamma[:, None]
            Vf = V[idx]
            flow_t = stretch[:, :, None] * np.swapaxes(Vf, 1, 2)  # diag(fhat^gamma) V^T
            fp_new[idx] = (flow_t if reference else Vf @ flow_t) @ fp[idx]
    hard_new = hardening + np.linalg.norm(sigma - 1.0, axis=1) * scale
    return fp_new, hard_new


def material_per_substep(params, h: float) -> tuple[float, float]:
    """Stiffness and damping for a substep of h seconds from their values per rate step dt0.

    The undamped goal pull with stiffness a per step is a discrete oscillator turning by
    2 asin(sqrt(a) / 2) per step; a substep of h keeps its angular frequency (and turns by at
    most a quarter period); the damping leaves the same fraction (1 - d) of relative velocity
    per dt0."""
    r = h / params.material_rate_step
    a = min(params.material_stiffness, 2.0)
    turn = min(r * 2.0 * np.arcsin(np.sqrt(a) / 2.0), np.pi / 2.0)
    d = params.material_damping
    return 4.0 * np.sin(turn / 2.0) ** 2, (1.0 if d >= 1.0 else 1.0 - (1.0 - d) ** r)


def _unclustered(topo: Topology) -> np.ndarray:
    """bool [N]: particles with no membership (or zero total weight)."""
    counts = np.diff(topo.particle_offsets)
    return (counts == 0) | ~(topo.particle_total_weight > 0.0)


def member_limit_corrections(topo: Topology, x: np.ndarray, fp: np.ndarray, params, plastic: bool,
                             x_start: np.ndarray | None = None) -> np.ndarray:
    """Each membership's strain-limiting correction z - x_i [K, 3] m (cluster CSR order) of one
    Jacobi iteration from positions x [N, 3] m: the pull onto the sphere of radius gamma h_c
    around the member's goal, less its cluster's rigid part (the effective-mass-weighted mean
    and the rotation with the same angular impulse about the substep's start positions
    `x_start` [N, 3] m, default x), so it moves and turns no cluster (reference_2016: as they
    are, no rigid part removed)."""
    reference = is_reference(params)
    fr = cluster_frames(topo, x, fp, plastic, reference)
    c = topo.member_cluster
    xi = x[topo.member_particle]
    y = np.einsum("kij,kj->ki", fr.T_limit[c], topo.member_rest_offset) + fr.com[c]
    hc = topo.cluster_width[c]
    dist = np.linalg.norm(y - xi, axis=1)
    rho = np.where(hc > 0.0, dist / np.where(hc > 0.0, hc, 1.0), 0.0)
    gam = params.material_max_stretch
    pull = (hc > 0.0) & (rho > gam)
    factor = np.where(pull, gam / np.where(pull, rho, 1.0), 1.0)
    z = np.where(pull[:, None], y + factor[:, None] * (xi - y), xi)
    if not reference:
        z = _without_rigid_part(topo, xi, z, (x if x_start is None else x_start)[topo.member_particle])
    return z - xi


def strain_limit_iteration(topo: Topology, x: np.ndarray, fp: np.ndarray, params, plastic: bool,
                           x_start: np.ndarray | None = None) -> np.ndarray:
    """One Jacobi strain-limiting iteration; returns new positions [N, 3] m (x is not modified).

    Each particle moves by the share-weighted blend of its memberships' corrections
    (`member_limit_corrections`: each cluster's lose their rigid part, so the iteration moves
    and turns no cluster and conserves linear and angular momentum; reference_2016: blended as
    they are), times the relaxation.
    """
    N = topo.particle_count
    dz = member_limit_corrections(topo, x, fp, params, plastic, x_start)
    ghat = x + _segment_sum(topo.member_share[:, None] * dz, topo.member_particle, N)
    free = _unclustered(topo)
    ghat[free] = x[free]
    w = params.solver_relaxation
    return w * ghat + (1.0 - w) * x


def _without_rigid_part(topo: Topology, xi: np.ndarray, z: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Strain-limited member positions z [K, 3] m less each cluster's rigid part of z - xi, the
    rotation taken about the members' start positions x0 [K, 3] m."""
    c = topo.member_cluster
    # momentum-conserving correction: remove each cluster's rigid part of the displacements,
    # the mass-weighted mean shift and the rotation with the same angular impulse
    mu = topo.member_mass
    dz = z - xi
    C = topo.cluster_count
    mean = _segment_sum(mu[:, None] * dz, c, C)
    m_c = topo.cluster_mass
    mean = mean / np.where(m_c > 0, m_c, 1.0)[:, None]
    com0 = _segment_sum(mu[:, None] * x0, c, C) / np.where(m_c > 0, m_c, 1.0)[:, None]
    p = x0 - com0[c]
    torque = _segment_sum(mu[:, None] * np.cross(p, dz), c, C)
    pp = np.einsum("ki,kj->kij", p, p)
    inertia = _segment_sum(mu[:, None, None] * (np.einsum("ki,ki->k", p, p)[:, None, None] * np.eye(3) - pp), c, C)
    tr = np.trace(inertia, axis1=1, axis2=2)
    ok = (tr > 0) & (np.linalg.det(inertia) > 1e-4 * tr ** 3)
    spin = np.zeros((C, 3))
    spin[ok] = np.linalg.solve(inertia[ok], torque[ok][:, :, None])[:, :, 0]
    return z - mean[c] - np.cross(spin[c], p)


def apply_planes(x: np.ndarray, v: np.ndarray, planes: Sequence, params) -> None:
    """Project particles out of static planes (n.x >= d allowed) and fix velocities, in place.

    len(planes) passes (at least one); per pass, planes in order. Approaching normal velocity is
    reflected with the restitution coefficient, tangential velocity scaled by (1 - friction).
    reference_2016: pushed `REFERENCE_PLANE_EPSILON` past the plane, the whole normal velocity
    removed. x, v: [N, 3] in m and m/s.
    """
    reference = is_reference(params)
    if len(planes) == 0:
        return
    e = params.contact_restitution
    mu = params.contact_friction
    for _ in range(max(1, len(planes))):
        for normal, offset in planes:
            n = np.asarray(normal, dtype=np.float64).reshape(3)
            d = float(offset)
            dist = x @ n
            hit = dist < d
            if not np.any(hit):
                continue
            x[hit] += ((REFERENCE_PLANE_EPSILON if reference else 0.0) + d - dist[hit])[:, None] * n
            vh = v[hit]
            vn = vh @ n
            vt = vh - vn[:, None] * n
            if reference:
                vn = np.zeros_like(vn)
            else:
                vn = np.where(vn < 0.0, -e * vn, vn)
            vt = (1.0 - mu) * vt
            v[hit] = vt + vn[:, None] * n


# ----------------------------------------------------------------------------- step

def oracle_substep(topo: Topology, s: OracleState, params, h: float, planes: Sequence = (),
                   kinematic: np.ndarray | None = None) -> OracleState:
    """One substep of h seconds; returns a new state (s is not modified)."""
    N = topo.particle_count
    plastic = plasticity_enabled(params)
    x0, v0 = s.x, s.v
    c, p = topo.member_cluster, topo.member_particle
    share = topo.member_share
    q = topo.member_rest_offset

    # 1. cluster pass (start-of-substep state)
    fr = cluster_frames(topo, x0, s.fp, plastic, is_reference(params))
    M = topo.cluster_mass
    vbar = _segment_sum(topo.member_mass[:, None] * v0[p], c, topo.cluster_count)
    vbar /= np.where(M > 0.0, M, 1.0)[:, None]
    if plastic:
        fp_new, hard_new = plastic_update(fr, s.fp, s.hardening, params, h)
    else:
        fp_new, hard_new = s.fp.copy(), s.hardening.copy()

    # 2. goals
    goal_m = np.einsum("kij,kj->ki", fr.T[c], q) + fr.com[c]
    g = _segment_sum(share[:, None] * goal_m, p, N)
    u = _segment_sum(share[:, None] * vbar[c], p, N)
    free = _unclustered(topo)
    g[free] = x0[free]
    u[free] = v0[free]

    # 3. integrate
    grav = np.asarray(params.solver_gravity, dtype=np.float64)
    alpha, damping = material_per_substep(params, h)
    v_new = v0 + h * grav + (alpha / h) * (g - x0) + damping * (u - v0)
    v = v0.copy()
    dyn = np.ones(N, dtype=bool) if kinematic is None else ~np.asarray(kinematic, dtype=bool)
    v[dyn] = v_new[dyn]
    x_old = x0.copy()
    x = x0 + h * v

    # 4. strain limiting (old plastic state)
    for _ in range(int(params.solver_constraint_iterations)):
        x = strain_limit_iteration(topo, x, s.fp, params, plastic, x_start=x_old)

    # 5. velocities from positions
    v = (x - x_old) / h

    # 6. static planes
    apply_planes(x, v, planes, params)

    # 7. commit
    return OracleState(x=x, v=v, fp=fp_new, hardening=hard_new)


def oracle_step(topo: Topology, s: OracleState, params, planes: Sequence = (),
                kinematic: np.ndarray | None = None) -> OracleState:
    """Advance `s` by params.solver_dt seconds in params.solver_substeps substeps (no fracture).

    Args:
        topo: derived `Topology` (membership CSR both ways).
        s: state at the start of the step; not modified.
        params: `SimParams`.
        planes: static planes as (unit normal [3], offset d [m]); allowed side n.x >= d.
        kinematic: optional bool [N]; kinematic particles keep their velocity in the integration
            (they still move with it and take part in strain limiting and contacts).
    Returns:
        New `OracleState`.
    """
    n_sub = int(params.solver_substeps)
    h = float(params.solver_dt) / n_sub
    state = s
    for _ in range(n_sub):
        state = oracle_substep(topo, state, params, h, planes, kinematic)
    if state is s:
        state = s.copy()
    return state
