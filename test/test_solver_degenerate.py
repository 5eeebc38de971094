"""Degenerate, inverted and tiny clusters stay finite and use proper rotations."""

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.kernels.linalg import polar_rotation, signed_svd
from csm_ros.spec.scene import BodySpec, ClusterSet, SceneSpec

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


@wp.kernel
def _polar(a: wp.array(dtype=wp.mat33), r: wp.array(dtype=wp.mat33), s: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    u, sigma, v = signed_svd(a[i])
    r[i] = polar_rotation(a[i])
    s[i] = sigma


def _run_polar(mats, device):
    a = wp.array(mats.astype(np.float32), dtype=wp.mat33, device=device)
    r = wp.zeros(len(mats), dtype=wp.mat33, device=device)
    s = wp.zeros(len(mats), dtype=wp.vec3, device=device)
    wp.launch(_polar, len(mats), inputs=[a], outputs=[r, s], device=device)
    return r.numpy().astype(np.float64), s.numpy().astype(np.float64)


@pytest.mark.parametrize("device", DEVICES)
def test_polar_decomposition_small_inverted_and_singular(device):
    rng = np.random.default_rng(0)
    rot = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    mats = np.stack([
        rot @ np.diag([1.2, 0.9, 0.8]) * 1e-7,  # tiny magnitude (small cluster A_pq)
        rot @ np.diag([1.0, 1.0, -1.0]),         # mirrored (inverted)
        rot @ np.diag([1.0, 0.5, 0.0]),          # coplanar
        rot @ np.diag([1.0, 0.0, 0.0]),          # collinear
        np.zeros((3, 3)),                        # empty
        rot * 1e6,                               # huge
    ])
    r, s = _run_polar(mats, device)
    assert np.all(np.isfinite(r)) and np.all(np.isfinite(s))
    for k in range(len(mats)):
        assert np.allclose(r[k] @ r[k].T, np.eye(3), atol=1e-5), k
        assert abs(np.linalg.det(r[k]) - 1.0) < 1e-5, k
    assert np.allclose(r[0], rot, atol=1e-5), "tiny matrices keep their rotation (normalised SVD)"
    assert np.allclose(r[5], rot, atol=1e-5)
    assert s[1][2] < 0, "an inverted matrix shows up as a negative smallest singular value"


def _scene(points, clusters):
    body = BodySpec("b", np.asarray(points, float), np.full(len(points), 0.01), clusters=clusters)
    return SceneSpec("degenerate", [body])


def _cs(members):
    offsets = np.cumsum([0] + [len(m) for m in members])
    parts = np.concatenate([np.asarray(m) for m in members])
    return ClusterSet(offsets.astype(np.int64), parts.astype(np.int64), np.ones(len(parts)))


CASES = {
    "coplanar": (np.c_[np.random.default_rng(1).uniform(-1, 1, (40, 2)), np.zeros(40)], [range(0, 25), range(15, 40)]),
    "collinear": (np.c_[np.linspace(0, 1, 20), np.zeros(20), np.zeros(20)], [range(0, 12), range(8, 20)]),
    "one_to_three_members": (np.random.default_rng(2).uniform(-0.1, 0.1, (6, 3)), [[0], [1, 2], [3, 4, 5], [0, 1, 2, 3, 4, 5]]),
    "coincident": (np.zeros((10, 3)) + 0.5, [range(0, 6), range(4, 10)]),
    "tiny": (np.random.default_rng(3).uniform(-1e-4, 1e-4, (30, 3)), [range(0, 20), range(10, 30)]),
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("plastic", [False, True])
def test_degenerate_clusters_stay_finite(case, plastic, device):
    points, members = CASES[case]
    over = {"solver.device": device, "solver.gravity": (0.0, -9.81, 0.0)}
    if plastic:
        over.update({"material.yield": 0.0, "material.flow_rate": 1.0})
    scene = _scene(points, _cs(members))
    sim = Simulation(scene, scene_params(scene, overrides=over))
    rng = np.random.default_rng(4)
    x = sim.positions().astype(np.float64)
    cap = sim.model.particle_capacity
    full = np.zeros((cap, 3), np.float32)
    full[: len(x)] = x + 0.01 * rng.standard_normal(x.shape)
    sim.state.particle_q.assign(full)
    for _ in range(60):
        sim.step()
    x, v = sim.positions(), sim.velocities()
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
    assert np.abs(v).max() < 50.0, "no energy blow-up"
    fp = sim.state.cluster_fp.numpy()[: sim.cluster_count]
    assert np.all(np.isfinite(fp))
    assert np.all(np.linalg.det(fp) > 0)


@pytest.mark.parametrize("device", DEVICES)
def test_inverted_body_recovers(device):
    """A mirrored start (every cluster inverted) leaves no cluster inverted: the goals use proper
    rotations (decision 2), so the reflection is undone instead of kept."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-0.2, 0.2, (200, 3))
    centres = pts[:4]
    d = np.linalg.norm(pts[:, None] - centres[None], axis=2)
    members = [np.flatnonzero(d[:, c] < 0.25) for c in range(4)]
    scene = _scene(pts, _cs(members))
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": device, "solver.gravity": (0, 0, 0),
                                                              "material.damping": 0.3}))
    full = np.zeros((sim.model.particle_capacity, 3), np.float32)
    full[:200] = pts * np.array([-1.0, 1.0, 1.0])
    sim.state.particle_q.assign(full)
    for _ in range(400):
        sim.step()
    x = sim.positions().astype(np.float64)
    assert np.all(np.isfinite(x))
    topo = sim.state.topology.host()
    for c in range(topo.cluster_count):
        sl = slice(topo.cluster_offsets[c], topo.cluster_offsets[c + 1])
        idx, mu, q = topo.member_particle[sl], topo.member_mass[sl], topo.member_rest_offset[sl]
        xc = x[idx] - (mu @ x[idx]) / mu.sum()
        apq = (mu[:, None] * xc).T @ q
        assert np.linalg.det(apq) > 0, f"cluster {c} is still inverted"
