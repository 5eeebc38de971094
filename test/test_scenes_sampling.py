"""Particle sampling of procedural shapes and meshes (csm_ros.scenes.sampling / shapes)."""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.scenes import sampling, shapes  # noqa: E402
from csm_ros.scenes.mesh_inside import MeshInsideTest  # noqa: E402


def _sample(shape, **kw):
    return sampling.sample_volume(shape.inside, shape.bounds_min, shape.bounds_max, **kw)


def _volume(shape, n=400_000):
    rng = np.random.default_rng(1)
    lo, hi = np.asarray(shape.bounds_min), np.asarray(shape.bounds_max)
    p = lo + (hi - lo) * rng.random((n, 3))
    return shape.inside(p).mean() * np.prod(hi - lo)


@pytest.mark.parametrize("shape, spacing", [
    (shapes.box((1.0, 0.5, 0.4)), 0.03),
    (shapes.sphere(0.5), 0.04),
    (shapes.shell(0.35, 0.5), 0.03),
    (shapes.plate((1.0, 0.6), 0.06), 0.02),
    (shapes.heart(), 0.03),
])
def test_spacing_gives_density_and_min_distance(shape, spacing):
    p = _sample(shape, spacing=spacing, seed=3)
    expected = _volume(shape) / spacing**3
    assert abs(len(p) - expected) < 0.05 * expected + 5
    assert np.all(shape.inside(p))
    nn = sampling.nearest_neighbor_distances(p, 2 * spacing)
    assert nn.min() >= 0.5 * spacing
    # evenly spaced: the median nearest-neighbour distance is close to the spacing
    assert 0.75 * spacing < np.median(nn) < 1.05 * spacing


@pytest.mark.parametrize("count", [1, 50, 3000])
def test_count_is_exact(count):
    shape = shapes.sphere(0.3)
    p = _sample(shape, count=count, seed=0)
    assert p.shape == (count, 3)
    assert np.all(shape.inside(p))


def test_deterministic_for_seed_and_varies_with_seed():
    shape = shapes.shell(0.2, 0.4)
    a = _sample(shape, spacing=0.04, seed=7)
    b = _sample(shape, spacing=0.04, seed=7)
    c = _sample(shape, spacing=0.04, seed=8)
    assert np.array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_20k_particles_fast():
    shape = shapes.heart()
    t0 = time.perf_counter()
    p = _sample(shape, count=20_000)
    elapsed = time.perf_counter() - t0
    assert len(p) == 20_000
    assert elapsed < 2.0, f"took {elapsed:.2f} s"


def test_heart_matches_reference_heart_extent():
    p = _sample(shapes.heart(), count=20132)
    lo, hi = p.min(axis=0), p.max(axis=0)
    # reference heart-bn.txt spans [-0.5,0.5] x [-0.45,0.45] x [-0.12,0.12]; lobes up (+y)
    assert np.allclose(hi - lo, [1.0, 0.9, 0.24], atol=0.03)
    top = p[p[:, 1] > 0.3]
    assert np.abs(top[:, 0]).max() > 0.4 and abs(top[:, 0].mean()) < 0.02  # two lobes
    bottom = p[p[:, 1] < -0.38]
    assert np.abs(bottom[:, 0]).max() < 0.1  # the tip


def test_heart_has_the_reference_notch_and_a_rounded_rim():
    """The outline's top notch lies 0.14 of the height below the lobes (at y = 0.324 m of 0.45 m);
    the heart is 0.24 m deep in the middle and thins towards its outline."""
    inside = shapes.heart().inside

    def depth(x, y):
        z = np.linspace(0.0, 0.12, 241)
        return 2.0 * z[inside(np.stack([np.full_like(z, x), np.full_like(z, y), z], axis=1))].max(initial=0.0)

    at = lambda *p: inside(np.array(p, dtype=np.float64))  # noqa: E731
    assert at((0.0, 0.31, 0.0), (0.25, 0.44, 0.0)).all() and not at((0.0, 0.34, 0.0)).any()
    assert depth(0.0, 0.0) == pytest.approx(0.24) and depth(-0.2, 0.2) > 0.23  # near-constant depth
    assert 0.1 < depth(0.45, 0.2) < 0.18 and depth(0.0, 0.3) < 0.15  # the rim is rounded


def test_bad_arguments():
    shape = shapes.sphere(0.5)
    with pytest.raises(ValueError, match="exactly one"):
        _sample(shape)
    with pytest.raises(ValueError, match="exactly one"):
        _sample(shape, spacing=0.1, count=10)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            _sample(shape, spacing=bad)
    with pytest.raises(ValueError, match="too small"):
        _sample(shape, spacing=1e-4)
    with pytest.raises(ValueError):
        _sample(shape, count=0)
    with pytest.raises(ValueError, match="no particle"):
        sampling.sample_volume(lambda p: np.zeros(len(p), bool), (0, 0, 0), (1, 1, 1), spacing=0.1)
    with pytest.raises(ValueError):
        shapes.shell(0.5, 0.4)
    with pytest.raises(ValueError):
        shapes.box((1.0, -1.0, 1.0))


@pytest.mark.parametrize("suffix", ["obj", "stl", "ply", "glb"])
@pytest.mark.parametrize("kind", ["icosphere", "box"])
def test_mesh_sampling_formats(tmp_path, suffix, kind):
    path = shapes.write_test_mesh(tmp_path / f"m.{suffix}", kind, size=1.0)
    spacing = 0.06
    p = sampling.sample_mesh(path, spacing=spacing, seed=1)
    volume = 1.0 if kind == "box" else 4.0 / 3.0 * np.pi * 0.5**3 * 0.97  # icosphere < sphere
    assert abs(len(p) - volume / spacing**3) < 0.06 * volume / spacing**3
    assert np.all(np.abs(p) <= 0.5 + 1e-9)
    assert sampling.nearest_neighbor_distances(p, 2 * spacing).min() >= 0.5 * spacing
    q = sampling.sample_mesh(path, count=1000, seed=1)
    assert q.shape == (1000, 3)


def test_mesh_not_watertight_and_unreadable(tmp_path):
    path = shapes.write_test_mesh(tmp_path / "open.obj", "open")
    with pytest.raises(ValueError, match="watertight"):
        sampling.sample_mesh(path, spacing=0.1)
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"\x00\x01garbage")
    with pytest.raises(ValueError):
        sampling.sample_mesh(bad, spacing=0.1)
    with pytest.raises(ValueError):
        sampling.sample_mesh(tmp_path / "missing.obj", spacing=0.1)


def test_mesh_inside_test_matches_analytic_sphere():
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    test = MeshInsideTest(mesh.vertices, mesh.faces)
    p = np.random.default_rng(0).uniform(-1.2, 1.2, (30_000, 3))
    r = np.linalg.norm(p, axis=1)
    inside = test(p)
    assert np.all(inside[r < 0.98]) and not np.any(inside[r > 1.0])
    torus = trimesh.creation.torus(0.6, 0.2)
    t = MeshInsideTest(torus.vertices, torus.faces)
    assert not t(np.zeros((1, 3)))[0] and t(np.array([[0.6, 0.0, 0.0]]))[0]


def test_mesh_inside_test_on_symmetry_planes():
    import trimesh

    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    test = MeshInsideTest(mesh.vertices, mesh.faces)
    g = np.linspace(-0.6, 0.6, 5)  # includes points on the box's symmetry planes and diagonals
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    assert np.array_equal(test(p), np.all(np.abs(p) < 0.5, axis=1))
