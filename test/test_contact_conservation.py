"""Contacts between bodies and fragments conserve momentum (`kernels/collision.py`): pair
impulses equal and opposite, capped alike, and applied through the clusters as rigid-body
responses."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.spec.scene import BodySpec, SceneSpec
from factories import lattice_box, range_clusters

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def _box(size, spacing, center, seed, name) -> BodySpec:
    pts = lattice_box(size, spacing, 0.2, seed) + np.asarray(center, np.float64)
    centres = pts[np.random.default_rng(seed).choice(len(pts), 6, replace=False)]
    return BodySpec(name=name, positions=pts, masses=np.full(len(pts), 1000.0 * spacing ** 3),
                    clusters=range_clusters(pts, centres, 0.2))


def overlapping_boxes(device: str, friction: float = 0.6) -> Simulation:
    """Two 0.4 m boxes of different particle spacing (5 and 8 cm, so different collision radii
    and masses) overlapping by 7 cm, at rest, no gravity: the start the issue measured."""
    scene = SceneSpec("overlap", [_box((0.4,) * 3, 0.05, (0, 0, 0), 0, "a"), _box((0.4,) * 3, 0.08, (0.33, 0.05, 0.02), 1, "b")],
                      params={"solver.device": device, "solver.gravity": (0.0, 0.0, 0.0), "contact.friction": friction})
    return Simulation(scene, scene_params(scene))


def host(sim):
    n = sim.particle_count
    m = sim.state.topology.particle_mass.numpy()[:n].astype(np.float64)
    return m, sim.positions().astype(np.float64), sim.velocities().astype(np.float64)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("friction", [0.0, 0.6])
def test_a_contact_pass_conserves_momentum_and_angular_momentum(device, friction):
    """One contact pass at a time (the collision stage alone) on deeply overlapping bodies:
    the momentum it exchanges sums to zero within 1e-6 of the momentum moved; without friction
    the angular momentum too; friction acts between particle centres a contact distance apart,
    a couple of at most a tenth of the angular momentum moved (measured up to 5.5 %). The first
    passes hit the push cap, so the pair-wise rescaled pass runs."""
    sim = overlapping_boxes(device, friction)
    sim.step()
    solver, state = sim.solver, sim.state
    capped = []
    for _ in range(4):
        m, x0, v0 = host(sim)
        solver.collisions.run(solver, state)
        capped.append(int(solver.collisions.capped.numpy()[0]))
        _, _, v1 = host(sim)
        dv = v1 - v0
        moved = float((m * np.linalg.norm(dv, axis=1)).sum())
        assert moved > 0.0
        momentum = np.abs((m[:, None] * dv).sum(0)).max()
        assert momentum <= 1e-6 * moved, (momentum, moved)
        lever = float((m * np.linalg.norm(x0 - x0.mean(0), axis=1) * np.linalg.norm(dv, axis=1)).sum())
        spin = np.abs((m[:, None] * np.cross(x0, dv)).sum(0)).max()
        assert spin <= (1e-5 if friction == 0.0 else 0.1) * lever, (spin, lever)
    assert capped[0] > 0


def test_bodies_pushed_apart_keep_zero_total_momentum():
    """The issue's case: two boxes of different spacing pushed apart at the start gained net
    momentum (the cap scaled each particle's sum on its own, 4 % of the momentum moved); now
    the total stays zero within float32 round-off while they fly apart."""
    sim = overlapping_boxes("cpu")
    for _ in range(120):
        sim.step()
    m, _, v = host(sim)
    total = np.abs((m[:, None] * v).sum(0)).max()
    moving = float((m * np.linalg.norm(v, axis=1)).sum())
    assert moving > 10.0  # they did fly apart
    assert total <= 1e-5 * moving, (total, moving)
