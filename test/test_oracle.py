"""Self-consistency tests of the NumPy float64 oracle step (csm_ros.solver.oracles.step)."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.solver.oracles.step import (  # noqa: E402
    OracleState,
    cluster_frames,
    oracle_step,
    signed_svd,
)
from csm_ros.solver.topology.topology import Topology  # noqa: E402
from csm_ros.spec.params import REFERENCE_DT, SimParams  # noqa: E402


def make_topology(n: int = 80, n_clusters: int = 5, seed: int = 0, extra_free: int = 0) -> Topology:
    """Random cloud in a 1 m box, overlapping clusters (radius 0.55 m, smooth weights).

    Every cloud point is in at least its nearest cluster; `extra_free` additional particles
    are in no cluster.
    """
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0.0, 1.0, size=(n, 3))
    centres = pts[rng.choice(n, n_clusters, replace=False)]
    d = np.linalg.norm(pts[:, None, :] - centres[None, :, :], axis=2)  # [n, C]
    radius = 0.55
    nearest = np.argmin(d, axis=1)
    offsets, members, weights = [0], [], []
    for c in range(n_clusters):
        inside = np.nonzero((d[:, c] < radius) | (nearest == c))[0]
        w = np.maximum(1.0 - (d[inside, c] / (2 * radius)) ** 2, 0.05)
        members.extend(inside.tolist())
        weights.extend(w.tolist())
        offsets.append(len(members))
    if extra_free:
        pts = np.vstack([pts, rng.uniform(2.0, 3.0, size=(extra_free, 3))])
    m = rng.uniform(0.5, 2.0, size=len(pts))
    return Topology(
        rest_positions=pts,
        masses=m,
        particle_body=np.zeros(len(pts), np.int32),
        cluster_offsets=np.array(offsets, np.int64),
        member_particle=np.array(members, np.int64),
        member_weight=np.array(weights, np.float64),
    ).derive()


def single_cluster(n: int = 30, seed: int = 1) -> Topology:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.5, 0.5, size=(n, 3))
    return Topology(
        rest_positions=pts,
        masses=rng.uniform(0.5, 2.0, size=n),
        particle_body=np.zeros(n, np.int32),
        cluster_offsets=np.array([0, n], np.int64),
        member_particle=np.arange(n, dtype=np.int64),
        member_weight=np.ones(n),
    ).derive()


def rotation(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def params(**kv):
    base = dict(solver_gravity=(0.0, 0.0, 0.0))
    base.update(kv)
    return SimParams().replace(**base)


# ----------------------------------------------------------------------------- tests

def test_signed_svd_proper_and_reconstructs():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 3, 3))
    u, s, v = signed_svd(a)
    np.testing.assert_allclose(np.linalg.det(u), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(v), 1.0, atol=1e-12)
    np.testing.assert_allclose((u * s[:, None, :]) @ np.swapaxes(v, 1, 2), a, atol=1e-12)
    assert np.all(s[:, 0] >= s[:, 1]) and np.all(s[:, 1] >= np.abs(s[:, 2]))
    assert np.all(np.sign(s[:, 2]) == np.sign(np.linalg.det(a)))


@pytest.mark.parametrize("substeps", [1, 3])
def test_rest_without_gravity_stays(substeps):
    topo = make_topology(extra_free=3)
    s = OracleState.initial(topo)
    p = params(solver_substeps=substeps)
    out = oracle_step(topo, s, p)
    np.testing.assert_allclose(out.x, topo.rest_positions, atol=1e-12)
    np.testing.assert_allclose(out.v, 0.0, atol=1e-10)
    np.testing.assert_allclose(out.fp, s.fp)


def test_rigid_motion_is_its_own_goal():
    topo = make_topology(seed=4)
    R = rotation([1.0, 2.0, -0.5], 0.9)
    t = np.array([0.3, -1.2, 2.0])
    x = topo.rest_positions @ R.T + t
    s = OracleState.initial(topo, x=x)
    fr = cluster_frames(topo, x, s.fp, plastic=False)
    np.testing.assert_allclose(fr.R, np.broadcast_to(R, fr.R.shape), atol=1e-10)
    out = oracle_step(topo, s, params(material_stiffness=1.0, solver_substeps=2))
    np.testing.assert_allclose(out.x, x, atol=1e-10)
    np.testing.assert_allclose(out.v, 0.0, atol=1e-8)


@pytest.mark.parametrize("substeps", [1, 4])
def test_free_flight_symplectic_euler(substeps):
    topo = make_topology(seed=5, extra_free=2)
    g = np.array([0.5, -9.81, 1.0])
    p = params(solver_gravity=tuple(g), material_stiffness=0.0, material_damping=0.0,
               solver_constraint_iterations=0, solver_substeps=substeps, solver_dt=0.01)
    rng = np.random.default_rng(6)
    v0 = rng.normal(size=(topo.particle_count, 3))
    s = OracleState.initial(topo, v=v0)
    x0 = s.x.copy()
    steps = 5
    for _ in range(steps):
        s = oracle_step(topo, s, p)
    n = steps * substeps
    h = p.solver_dt / substeps
    np.testing.assert_allclose(s.v, v0 + n * h * g, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s.x, x0 + n * h * v0 + h * h * g * n * (n + 1) / 2, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("iterations,max_stretch", [(0, 0.1), (3, 10.0)])
def test_momentum_conserved(iterations, max_stretch):
    topo = make_topology(seed=7, extra_free=2)
    rng = np.random.default_rng(8)
    x = topo.rest_positions + 0.1 * rng.normal(size=topo.rest_positions.shape)
    v = rng.normal(size=x.shape)
    s = OracleState.initial(topo, x=x, v=v)
    p = params(material_stiffness=0.7, material_damping=0.0, solver_constraint_iterations=iterations,
               material_max_stretch=max_stretch, solver_substeps=2)
    m = topo.masses[:, None]
    p0 = (m * s.v).sum(axis=0)
    for _ in range(3):
        s = oracle_step(topo, s, p)
        p1 = (m * s.v).sum(axis=0)
        np.testing.assert_allclose(p1, p0, rtol=1e-10, atol=1e-10 * np.abs(p0).max())


def test_damping_conserves_momentum_and_reduces_relative_velocity():
    topo = single_cluster()
    rng = np.random.default_rng(9)
    v = rng.normal(size=(topo.particle_count, 3))
    s = OracleState.initial(topo, v=v)
    p = params(material_stiffness=0.0, material_damping=0.5, solver_constraint_iterations=0)
    out = oracle_step(topo, s, p)
    m = topo.masses[:, None]
    np.testing.assert_allclose((m * out.v).sum(0), (m * v).sum(0), rtol=1e-12)
    vbar = (m * v).sum(0) / m.sum()
    np.testing.assert_allclose(out.v - vbar, 0.5 * (v - vbar), atol=1e-12)


def test_inverted_cluster_gives_proper_rotation():
    topo = make_topology(seed=10)
    mirror = np.diag([1.0, 1.0, -1.0])
    x = topo.rest_positions @ mirror.T
    s = OracleState.initial(topo, x=x)
    fr = cluster_frames(topo, x, s.fp, plastic=False)
    assert np.all(np.linalg.det(fr.Fe) < 0)
    np.testing.assert_allclose(np.linalg.det(fr.T), 1.0, atol=1e-10)
    assert np.all(fr.sigma[:, 2] < 0)
    p = params(material_stiffness=1.0, material_yield=0.1, material_flow_rate=0.5)
    out = oracle_step(topo, s, p)
    for a in (out.x, out.v, out.fp, out.hardening):
        assert np.all(np.isfinite(a))
    np.testing.assert_allclose(out.fp, s.fp)  # sigma3 < 1e-4: no flow


def _stretched(topo, a):
    x = topo.rest_positions @ a.T
    return OracleState.initial(topo, x=x)


@pytest.mark.parametrize("yield_", [0.05, 0.5])
def test_plastic_flow_only_above_yield(yield_):
    topo = single_cluster()
    k = 1.2
    a = np.diag([k, k ** -0.5, k ** -0.5])  # isochoric: fhat = sigma
    sigma = np.array([k, k ** -0.5, k ** -0.5])
    eps = np.linalg.norm(sigma - 1.0)
    assert 0.05 < eps < 0.5
    s = _stretched(topo, a)
    nu = 0.3
    p = params(material_stiffness=0.0, solver_constraint_iterations=0, material_yield=yield_,
               material_flow_rate=nu, material_hardening=0.0, solver_dt=REFERENCE_DT, solver_substeps=1)
    out = oracle_step(topo, s, p)
    np.testing.assert_allclose(out.hardening, eps, rtol=1e-10)
    if eps > yield_:
        gamma = min(1.0, nu * (eps - yield_) / eps)
        np.testing.assert_allclose(out.fp[0], np.diag(sigma ** gamma), atol=1e-10)
        np.testing.assert_allclose(np.linalg.det(out.fp[0]), 1.0, atol=1e-10)
    else:
        np.testing.assert_allclose(out.fp, s.fp)


def test_full_plastic_flow_makes_deformed_shape_the_goal():
    topo = single_cluster()
    k = 1.3
    a = np.diag([k ** -0.5, k, k ** -0.5])
    s = _stretched(topo, a)
    p = params(material_stiffness=0.0, solver_constraint_iterations=0, material_yield=0.0,
               material_flow_rate=100.0)
    out = oracle_step(topo, s, p)
    np.testing.assert_allclose(out.fp[0], a, atol=1e-10)
    # With F^p = a, the stretched configuration is now the goal: stiffness 1 keeps it still.
    s2 = OracleState(x=s.x, v=s.v, fp=out.fp, hardening=out.hardening)
    p2 = p.replace(material_stiffness=1.0, solver_constraint_iterations=2, material_yield=10.0)
    out2 = oracle_step(topo, s2, p2)
    np.testing.assert_allclose(out2.x, s.x, atol=1e-10)


def test_hardening_scales_with_substep_and_raises_yield():
    topo = single_cluster()
    k = 1.2
    s = _stretched(topo, np.diag([k, k ** -0.5, k ** -0.5]))
    eps = np.linalg.norm(np.array([k, k ** -0.5, k ** -0.5]) - 1.0)
    p = params(material_stiffness=0.0, solver_constraint_iterations=0, material_yield=0.01,
               material_flow_rate=0.2, material_hardening=10.0, solver_dt=REFERENCE_DT / 2)
    s.hardening[:] = eps  # lambda_e = 0.01 + 10 eps > eps: no flow
    out = oracle_step(topo, s, p)
    np.testing.assert_allclose(out.fp, s.fp)
    np.testing.assert_allclose(out.hardening, eps + 0.5 * eps, rtol=1e-10)


def test_ground_plane_pushes_out_and_removes_approach():
    topo = make_topology(seed=11, extra_free=1)
    n = np.array([0.0, 1.0, 0.0])
    x = topo.rest_positions.copy()
    x[:, 1] += 0.2
    x[0] = [0.4, -0.3, 0.4]
    x[-1] = [2.5, -0.1, 2.5]  # free particle below ground
    v = np.zeros_like(x)
    v[-1] = [1.0, -2.0, 0.0]
    s = OracleState.initial(topo, x=x, v=v)
    p = params(solver_gravity=(0.0, -9.81, 0.0), contact_friction=0.25, contact_restitution=0.0,
               material_stiffness=0.0, solver_constraint_iterations=0)
    out = oracle_step(topo, s, p, planes=[(n, 0.0)])
    assert np.all(out.x @ n >= -1e-12)
    for i in (0, -1):
        assert abs(out.x[i] @ n) < 1e-12 and abs(out.v[i] @ n) < 1e-12
    np.testing.assert_allclose(out.v[0], [0.0, 0.0, 0.0], atol=1e-12)
    # The free particle: v before contact = (1, -2 - 9.81 dt, 0); tangential kept x(1-0.25).
    np.testing.assert_allclose(out.v[-1], [0.75, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out.x[-1, 1], 0.0, atol=1e-12)


def test_restitution_and_two_planes():
    topo = make_topology(seed=12, extra_free=1)
    x = topo.rest_positions + np.array([0.0, 0.5, 0.0])
    x[-1] = [-0.1, -0.2, 0.0]
    v = np.zeros_like(x)
    v[-1] = [-1.0, -1.0, 0.0]
    s = OracleState.initial(topo, x=x, v=v)
    p = params(contact_friction=0.0, contact_restitution=0.5)
    planes = [(np.array([0.0, 1.0, 0.0]), 0.0), (np.array([1.0, 0.0, 0.0]), 0.0)]
    out = oracle_step(topo, s, p, planes=planes)
    np.testing.assert_allclose(out.x[-1, :2], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out.v[-1], [0.5, 0.5, 0.0], atol=1e-12)


def test_kinematic_particles_keep_velocity_in_integration():
    topo = make_topology(seed=13)
    kin = np.zeros(topo.particle_count, bool)
    kin[:5] = True
    v = np.zeros((topo.particle_count, 3))
    v[kin] = [0.0, 0.0, 1.0]
    s = OracleState.initial(topo, v=v)
    p = params(solver_gravity=(0.0, -9.81, 0.0), solver_constraint_iterations=0)
    out = oracle_step(topo, s, p, kinematic=kin)
    np.testing.assert_allclose(out.v[kin], v[kin], atol=1e-12)
    np.testing.assert_allclose(out.x[kin], s.x[kin] + p.solver_dt * v[kin], atol=1e-12)


def test_strain_limiting_bounds_deviation_single_cluster():
    topo = single_cluster()
    rng = np.random.default_rng(14)
    x = topo.rest_positions + 0.3 * rng.normal(size=topo.rest_positions.shape)
    s = OracleState.initial(topo, x=x)
    gam = 0.05
    p = params(material_stiffness=0.0, solver_constraint_iterations=1, material_max_stretch=gam)
    out = oracle_step(topo, s, p)
    # One cluster: after one full-relaxation iteration every particle is on or inside the sphere
    # of radius gamma h_c around the goal computed from the pre-iteration positions, less the
    # rigid part of the corrections (mean shift and rotation: momentum conservation).
    fr = cluster_frames(topo, s.x, s.fp, plastic=False)
    y = topo.member_rest_offset @ fr.T[0].T + fr.com[0]
    hc = topo.cluster_width[0]
    d = s.x - y
    rho = np.linalg.norm(d, axis=1) / hc
    z_raw = np.where((rho > gam)[:, None], y + (gam / np.maximum(rho, 1e-30))[:, None] * d, s.x)
    m = topo.masses
    shift = m @ (z_raw - s.x) / m.sum()
    # ... and the rotation with the same angular impulse (the correction turns no cluster)
    p_ = s.x - fr.com[0]
    torque = (m[:, None] * np.cross(p_, z_raw - s.x)).sum(0)
    inertia = (m[:, None, None] * ((p_ * p_).sum(1)[:, None, None] * np.eye(3) - p_[:, :, None] * p_[:, None, :])).sum(0)
    spin = np.linalg.solve(inertia, torque)
    rigid = shift + np.cross(spin, p_)
    assert np.linalg.norm(shift) > 1e-3 and np.linalg.norm(spin) > 1e-3  # both are real here
    np.testing.assert_allclose(out.x, z_raw - rigid, atol=1e-12)
    dev = np.linalg.norm(out.x + rigid - y, axis=1) / hc
    assert np.all(dev <= gam + 1e-12)
    # linear and angular momentum of the correction vanish
    d = out.x - s.x
    np.testing.assert_allclose(m @ d, 0.0, atol=1e-12)
    np.testing.assert_allclose((m[:, None] * np.cross(p_, d)).sum(0), 0.0, atol=1e-12)


def test_does_not_mutate_input_and_handles_5k():
    topo = make_topology(n=5000, n_clusters=60, seed=15)
    rng = np.random.default_rng(16)
    x = topo.rest_positions + 0.01 * rng.normal(size=topo.rest_positions.shape)
    s = OracleState.initial(topo, x=x)
    before = s.copy()
    p = params(solver_gravity=(0.0, -9.81, 0.0), material_yield=0.01, material_flow_rate=0.5,
               solver_substeps=2)
    out = oracle_step(topo, s, p, planes=[(np.array([0.0, 1.0, 0.0]), 0.1)])
    for a, b in zip((s.x, s.v, s.fp, s.hardening), (before.x, before.v, before.fp, before.hardening)):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.isfinite(out.x)) and np.all(np.isfinite(out.fp))
